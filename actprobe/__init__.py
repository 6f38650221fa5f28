"""ActProbe: runtime failure detection for generative robot policies from their action chunks."""

import sys as _sys

try:  # TOML configs (serve --config, secure init) are read with tomllib, Python 3.11+
    import tomllib as _tomllib  # noqa: F401
except ModuleNotFoundError:  # Python 3.10: tomli, tomllib's origin with the same API (a dependency there)
    import tomli as _tomli

    _sys.modules["tomllib"] = _tomli  # one fallback for every `import tomllib` of the package

__version__ = "0.1.0"
