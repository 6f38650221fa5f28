"""The one compiled part: the sidecar's scoring of a round (sidecar/_round.c). Everything else is
declared in pyproject.toml. The extension is optional: without a C compiler the package installs
without it and the sidecar serves through the Python path (the definition; see
sidecar/compiled_round.py)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("actprobe.sidecar._round", ["sidecar/_round.c"], optional=True)])
