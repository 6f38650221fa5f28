"""Log lines that a flood cannot turn into a flood of log lines: the sidecar's warnings about
what robots send, and the thin client's about what sidecars (or forgers) send."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """At most ``per_window`` lines per key (e.g. an error code) per ``window`` seconds; what was
    held back is counted and said in the next line that goes out."""

    def __init__(self, logger: logging.Logger, per_window: int = 10, window: float = 10.0) -> None:
        self.logger, self.per_window, self.window = logger, per_window, window
        self._windows: dict[str, list] = {}  # key -> [window start, lines in it, suppressed]

    def warning(self, key: str, fmt: str, *args) -> None:
        self._log(logging.WARNING, False, key, fmt, args)

    def exception(self, key: str, fmt: str, *args) -> None:
        """An error line with the current exception's traceback: a bug that some input triggers
        must still be seen, but a flood of that input must not write a traceback per message
        (one robot's 2,000 messages a second had written 30 MB of them in 15 s)."""
        self._log(logging.ERROR, True, key, fmt, args)

    def _log(self, level: int, exc_info: bool, key: str, fmt: str, args: tuple) -> None:
        now = time.monotonic()
        w = self._windows.get(key)
        if w is None or now - w[0] >= self.window:
            suppressed = w[2] if w is not None else 0
            w = self._windows[key] = [now, 0, 0]
            if suppressed:
                self.logger.warning("(%d more [%s] lines in the last %.0f s were not shown)", suppressed, key, self.window)
        if w[1] >= self.per_window:
            w[2] += 1
            return
        w[1] += 1
        self.logger.log(level, fmt, *args, exc_info=exc_info, stacklevel=3)
