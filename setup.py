"""The compiled parts: the sidecar's scoring of a round (sidecar/_round.c) and the log reader's
walk over a chunk's messages (logs/_chunk_decode.c). Everything else is declared in
pyproject.toml. Both extensions are optional: without a C compiler the package installs without
them and the Python paths (the definitions; see sidecar/compiled_round.py and logs/reader.py)
do the work."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("actprobe.sidecar._round", ["sidecar/_round.c"], optional=True),
                   Extension("actprobe.logs._chunk_decode", ["logs/_chunk_decode.c"], optional=True)])
