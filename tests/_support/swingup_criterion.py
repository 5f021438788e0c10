"""The issue's swing-up criterion, shared by the swing-up tests (energy_swingup, trajopt_swingup, nmpc)."""
from __future__ import annotations

import math

import numpy as np


def swingup_time(t, x, hold: float = 2.0, tol: float = 0.05) -> float:
    """First time from which |q2 - pi| and |q3| (wrapped) stay below `tol` rad for `hold` s; inf if never.

    t : (K,) equally spaced sample times, s;  x : (K, 6) states at t.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    wrap = lambda a: (a + math.pi) % (2.0 * math.pi) - math.pi  # noqa: E731
    up = (np.abs(wrap(x[:, 1] - math.pi)) < tol) & (np.abs(wrap(x[:, 2])) < tol)
    n = int(round(hold / (t[1] - t[0])))
    run = 0
    for k, ok in enumerate(up):
        run = run + 1 if ok else 0
        if run > n:
            return float(t[k - n])
    return math.inf
