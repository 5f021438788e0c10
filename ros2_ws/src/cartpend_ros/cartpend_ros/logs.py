"""Log lines of a node by level name, and throttled per key, cheaply.

rclpy's logger ties each line of code that logs to the severity it first logged at (a second severity from
the same line raises ValueError), and its ``throttle_duration_sec`` inspects the caller's frame (source
file included) on every call, a few ms each: too much for a flood of bad commands.  :func:`log_at` logs at
a level given by name, each level from a line of its own; :class:`ThrottledLog` lets a line through at
most once per period per key and says how many it held back.
"""
from __future__ import annotations

import math
import time
from typing import Callable

__all__ = ["LEVELS", "ThrottledLog", "log_at"]

LEVELS = ("debug", "info", "warn", "error")


def log_at(logger, level: str, text: str) -> None:
    """``text`` on the rclpy ``logger`` at ``level``, one of :data:`LEVELS`."""
    if level == "error":
        logger.error(text)
    elif level == "warn":
        logger.warn(text)
    elif level == "info":
        logger.info(text)
    elif level == "debug":
        logger.debug(text)
    else:
        raise ValueError(f"level must be one of {', '.join(LEVELS)}, got {level!r}")


class ThrottledLog:
    """``log(key, level, text)`` logs ``text`` at most once per ``period_s`` (s of ``clock``) for ``key``,
    adding how many lines of that key it left out since the last one."""

    def __init__(self, logger, period_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.logger, self.period_s, self.clock = logger, float(period_s), clock
        self._gate: dict[str, tuple[float, int]] = {}     # key -> (last logged, left out since)

    def __call__(self, key: str, level: str, text: str) -> None:
        now = self.clock()
        last, skipped = self._gate.get(key, (-math.inf, 0))
        if now - last < self.period_s:
            self._gate[key] = (last, skipped + 1)
            return
        self._gate[key] = (now, 0)
        log_at(self.logger, level, text + (f" ({skipped} more like it in the last {now - last:.3g} s)"
                                           if skipped else ""))
