# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Both install everything into .venv from this project's own files first.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo test bench-paper clean

install: $(VENV)/.installed

# torch first and pinned: on these machines 2.13.0 is a local CPU wheel; a loose requirement
# would let pip pick a multi-GB CUDA build.
# The sim policy's weights are a distribution of their own (sim-policy/, required by the `sim`
# extra): installed from this folder first, pip finds it satisfied instead of looking it up.
$(VENV)/.installed: pyproject.toml sim-policy/pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ./sim-policy
	$(BIN)/pip install -q -e '.[all]'
	touch $@

# The main job on its embedded defaults: sidecar + simulated robots, nothing else to start.
demo: install
	$(BIN)/actprobe sim run --robots 2 --episodes 6

test: install
	$(BIN)/python -m pytest -q

bench-paper: install
	$(BIN)/actprobe bench paper ../shared/data/actprobe-ref/pi0_libero --seeds 0 1 2 --json out/paper.json --plots docs/img

clean:
	rm -rf $(VENV) build *.egg-info
