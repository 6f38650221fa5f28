"""ActProbe: runtime failure detection for generative robot policies from their action chunks."""

__version__ = "0.1.0"
