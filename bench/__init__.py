"""Speed benchmarks of DESIGN §9 and their load generator (``actprobe bench latency | throughput |
memory | offline``), apart from the serving package they measure.

Every benchmark measures its reference in the same run and prints one line per figure;
``--json OUT`` writes a list of ``{"name", "value", "unit", "reference", "ratio", "params"}``.
The model served is ``--model FOLDER`` or, by default, a tiny probe trained on synthetic episodes
in a few seconds (same network size as a real probe; the embedding is computed once per task).

- ``cli.py``: the ``bench`` command group (speed benchmarks here, detection ones in ``models``);
- ``common.py``: the figure record, common flags, the model served, /proc counters, sessions;
- ``server.py``: the server process (a sidecar plus the bare-Zenoh echo and sink references);
- ``load.py``: the load generator process (closed loop, open loop, open-only, sink);
- ``latency.py``, ``throughput.py``, ``memory.py``, ``offline.py``: one benchmark each;
- ``synthetic.py``: random-walk chunk episodes and the tiny probe (also the tests' fixtures).

Layering: imports ``clients``, ``sidecar``, ``logs`` and ``models``; nothing imports it but the
top-level CLI and the tests. Nothing is imported here, so registering the commands is cheap.
"""
