"""cartpend_ros.logs (pure Python): log lines by level name, throttled per key, on a made-up clock and logger."""
from __future__ import annotations

import pytest

from cartpend_ros.logs import ThrottledLog, log_at


class Logger:
    def __init__(self):
        self.lines = []

    def __getattr__(self, level):
        return lambda text: self.lines.append((level, text))


def test_a_throttled_log_lets_one_line_per_key_through_each_period_and_counts_the_rest():
    logger, now = Logger(), [0.0]
    log = ThrottledLog(logger, period_s=1.0, clock=lambda: now[0])
    for t in (0.0, 0.2, 0.5, 0.9):
        now[0] = t
        log("refused", "warn", "no")
        log("nonfinite", "error", "nan")
    now[0] = 1.5
    log("refused", "warn", "no")
    assert logger.lines == [("warn", "no"), ("error", "nan"), ("warn", "no (3 more like it in the last 1.5 s)")]


def test_log_at_takes_the_level_by_name():
    logger = Logger()
    for level in ("debug", "info", "warn", "error"):
        log_at(logger, level, level)
    assert logger.lines == [(lv, lv) for lv in ("debug", "info", "warn", "error")]
    with pytest.raises(ValueError, match="level must be one of debug, info, warn, error, got 'fatal'"):
        log_at(logger, "fatal", "x")
