r"""Angles of the state: wrapping, and the state error about a reference.

The arm angles q2 (shoulder, from the downward vertical) and q3 (elbow, relative to arm 1) are
defined modulo 2 pi: a whole turn of an arm is the same configuration.  Every comparison of a state
with a target (a controller's error, a swing-up criterion, a plot of the error) wraps them with
:func:`wrap_angle` into [-pi, pi).  The cart position q1 and the rates are not wrapped.

Used by the controllers, the metrics, the command line and the tests alike: the one definition.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["TWO_PI", "UPRIGHT", "HANGING", "wrap_angle", "state_error"]

TWO_PI = 2.0 * math.pi
#: the upright equilibrium at rest, cart at 0: x = [0, pi, 0, 0, 0, 0]
UPRIGHT = (0.0, math.pi, 0.0, 0.0, 0.0, 0.0)
#: hanging at rest, cart at 0: x = 0
HANGING = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def wrap_angle(a):
    """Angle(s) ``a`` (rad) wrapped into [-pi, pi).

    A Python float gives a float (``math``: the controllers' scalar fast paths), anything else a
    numpy array of the same shape.
    """
    if isinstance(a, float):
        return (a + math.pi) % TWO_PI - math.pi
    return (np.asarray(a, dtype=float) + math.pi) % TWO_PI - math.pi


def state_error(x, x_ref) -> np.ndarray:
    """``x - x_ref`` (..., 6) with the two arm-angle entries wrapped into [-pi, pi) (m, rad, rad,
    m/s, rad/s, rad/s); ``x`` and ``x_ref`` broadcast."""
    e = np.asarray(x, dtype=float) - np.asarray(x_ref, dtype=float)
    e[..., 1:3] = (e[..., 1:3] + math.pi) % TWO_PI - math.pi
    return e
