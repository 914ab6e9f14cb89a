"""Logging set-up for the services and a rate-limited logger for per-message problems."""

from __future__ import annotations

import logging
import os
import sys
import threading
import time


def setup(role: str, level: str | None = None) -> logging.Logger:
    """Log to stderr at ``level`` (default ``$MINTRL_LOG``, else INFO); a ValueError naming the
    levels for any other value."""
    name = (level or os.environ.get("MINTRL_LOG", "") or "INFO").upper()
    if not isinstance(logging.getLevelName(name), int):  # its names: WARN and FATAL too
        raise ValueError(f"MINTRL_LOG={name!r} is not a log level: DEBUG, INFO, WARNING, "
                         "ERROR or CRITICAL")
    logging.basicConfig(level=name, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s")
    return logging.getLogger(f"mintrl.{role}")


class RateLimited:
    """Log at most one message per ``key`` every ``interval`` seconds, counting the rest."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0) -> None:
        self._log = logger
        self._interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e18) < self._interval:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            skipped = self._suppressed.pop(key, 0)
        suffix = f" ({skipped} similar suppressed)" if skipped else ""
        self._log.warning(message + suffix, *args)
