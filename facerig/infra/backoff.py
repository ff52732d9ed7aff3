"""Restart delays for something that died and is started again: a controller loop, a receive process, a
sink's thread.  A module of its own, below every stage, so that each can use it without importing another."""

from __future__ import annotations

import time

RESTART_MIN_S, RESTART_MAX_S, RESTART_RESET_S = 0.1, 5.0, 10.0


class Backoff:
    """Delays before starting again something that died: 0.1 s doubling to 5 s, back to 0.1 s once it
    has run 10 s (a controller loop, a receive process)."""

    def __init__(self) -> None:
        self._low, self._high, self._reset_s = RESTART_MIN_S, RESTART_MAX_S, RESTART_RESET_S
        self._delay = self._low
        self._since = time.monotonic()

    def started(self) -> None:
        """It (re)started now."""
        self._since = time.monotonic()

    def next(self) -> float:
        """It died: how long to wait before the next start."""
        if time.monotonic() - self._since > self._reset_s:
            self._delay = self._low
        delay, self._delay = self._delay, min(self._delay * 2, self._high)
        return delay
