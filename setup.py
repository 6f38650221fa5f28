"""The compiled parts: the sidecar's scoring of a round (sidecar/_round.c), the log reader's
walk over a chunk's messages (logs/_chunk_decode.c) and the thin client's chunk and reply codec
(clients/_wire.c). Everything else is declared in pyproject.toml. The extensions are optional:
without a C compiler the package installs without them and the Python paths (the definitions;
see sidecar/compiled_round.py, logs/reader.py and clients/compiled_wire.py) do the work."""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildExt(build_ext):
    """GCC and Clang get ``-fno-trapping-math``: the gate nonlinearities' clamps in ``_round.c``
    then vectorize (with trapping math on, a compare-and-select may not be done speculatively).
    It changes no value: results are IEEE's either way; only floating-point exception flags,
    which nothing here reads, are no longer guaranteed."""

    def build_extensions(self) -> None:
        if self.compiler.compiler_type == "unix":
            for ext in self.extensions:
                ext.extra_compile_args = [*ext.extra_compile_args, "-fno-trapping-math"]
        super().build_extensions()


WRITERS = ["clients/_msgpack_write.h"]  # shared by the two encoders
setup(ext_modules=[Extension("actprobe.sidecar._round", ["sidecar/_round.c"], depends=WRITERS, optional=True),
                   Extension("actprobe.logs._chunk_decode", ["logs/_chunk_decode.c"], optional=True),
                   Extension("actprobe.clients._wire", ["clients/_wire.c"], depends=WRITERS, optional=True)],
      cmdclass={"build_ext": BuildExt})
