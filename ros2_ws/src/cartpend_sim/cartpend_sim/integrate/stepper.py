"""Fixed-step stepping of the plant, with optional rail end stops.

This is the stepping core that the simulator node and the batch benchmarks
use; ``simulate`` builds trajectories on top of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model import dynamics as dyn
from ..model.params import PlantParams
from ..schema import positive

__all__ = ["EndStops", "plant_rhs", "rk4", "rk4_step", "NonFiniteStateError"]


class NonFiniteStateError(FloatingPointError):
    """The state became NaN or infinite; ``time`` says when (s)."""

    def __init__(self, time: float, state):
        self.time = float(time)
        self.state = np.asarray(state, dtype=float)
        super().__init__(
            f"the state became non-finite at t = {self.time:.6g} s: {np.array2string(self.state, precision=4)}")


@dataclass(frozen=True)
class EndStops:
    """Rail end stops at q1 = +-half_length (m), as a unilateral spring-damper.

    Contact law: with penetration d = |q1| - half_length > 0 and its rate
    d' = sign(q1) q1', the stop pushes the cart back with

        F = -sign(q1) max(0, k d + c d')        (N)

    so it never pulls the cart into the wall (Hunt and Crossley style
    clamping).  ``force(x, side)`` evaluates the law in a fixed contact phase.  ``for_plant`` picks k
    and c from the total mass M so that the contact rings at ``frequency_hz`` with ``damping_ratio``: k = M w^2,
    c = 2 zeta sqrt(k M).  The defaults (50 Hz, 0.7) keep the penetration at
    about 3 mm per m/s of impact speed and are resolved by RK4 at 1 kHz
    (w h = 0.31).
    """

    half_length: float
    stiffness: float
    damping: float

    def __post_init__(self):
        for name, unit in (("half_length", "m"), ("stiffness", "N/m"), ("damping", "N s/m")):
            positive(f"end stop {name}", getattr(self, name), unit)

    @classmethod
    def for_plant(cls, p: PlantParams, rail_length: float, frequency_hz: float = 50.0,
                  damping_ratio: float = 0.7) -> "EndStops":
        """End stops for a rail of total travel ``rail_length`` (m), centred on 0."""
        positive("rail_length", rail_length, "m")
        M = p.mass.M
        w = 2.0 * math.pi * frequency_hz
        k = M * w * w
        return cls(rail_length / 2.0, k, 2.0 * damping_ratio * math.sqrt(k * M))

    def force(self, x, side: int | None = None) -> np.ndarray | float:
        """Contact force on the cart (N) for state(s) x (..., 6).

        Parameters
        ----------
        x : array_like (..., 6)
            State(s) [q1 (m), q2, q3 (rad), q1' (m/s), q2', q3' (rad/s)].
        side : {None, -1, 0, +1}, optional
            None (default): the contact phase follows the state, s = sign(q1), and there is
            force only with penetration d > 0.  Given: the contact phase is fixed (+1 right
            stop, -1 left stop, 0 free, e.g. the phase a contact event located), s = side and
            F = -s max(0, k (s q1 - half_length) + c s q1') whatever the sign of d, so that
            the force is smooth within the phase (0 for side 0).

        Returns
        -------
        ndarray (...) or float
            Force on the cart along the rail (N); a float for one state with ``side`` given.
        """
        x = np.asarray(x, dtype=float)
        if side is not None:
            if side not in (-1, 0, 1):
                raise ValueError(f"end stop contact side must be -1 (left), 0 (free) or +1 (right), got {side!r}")
            if x.ndim == 1:  # one state (the integrators' right-hand side): float arithmetic, no ufuncs
                if side == 0:
                    return 0.0
                d = side * x[0] - self.half_length
                return -side * max(0.0, self.stiffness * d + self.damping * side * x[3])
        q1, v1 = x[..., 0], x[..., 3]
        if side is None:
            s = np.sign(q1)
            d = np.abs(q1) - self.half_length
            push = np.maximum(0.0, self.stiffness * d + self.damping * s * v1)
            return np.where(d > 0.0, -s * push, 0.0)
        if side == 0:
            return np.zeros_like(q1)
        d = side * q1 - self.half_length
        return -side * np.maximum(0.0, self.stiffness * d + self.damping * side * v1)

    def in_contact(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.abs(x[..., 0]) > self.half_length


def plant_rhs(p: PlantParams, x, force=0.0, end_stops: EndStops | None = None) -> np.ndarray:
    """State derivative with the actuator force (N) and optional end stops."""
    if end_stops is not None:
        force = np.asarray(force, dtype=float) + end_stops.force(x)
    return dyn.state_derivative(p, x, force)


def rk4(f, x, u, h, *, u_mid=None, u_end=None):
    """One classical Runge-Kutta step of x' = f(x, u) over h.

    The input is held at ``u`` over the step, or, for an input that varies in time, ``u`` at the
    step's start, ``u_mid`` at its middle (stages 2 and 3) and ``u_end`` at its end (stage 4).

    The one RK4 of the project's array backends: any arithmetic that has ``+`` and ``*`` -- numpy
    (one state, or a batch (..., 6) with ``h`` broadcasting against it, e.g. (M, 1) for a step of
    its own per row) and CasADi symbols (the controllers' prediction models, where ``h`` may be a
    symbol).  The compiled scalar kernel of :mod:`cartpend_sim.model.fast` is its numba twin, with
    the same operation order.
    """
    um = u if u_mid is None else u_mid
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, um)
    k3 = f(x + 0.5 * h * k2, um)
    k4 = f(x + h * k3, u if u_end is None else u_end)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step(p: PlantParams, x, force, h: float, end_stops: EndStops | None = None) -> np.ndarray:
    """One classical Runge-Kutta step of length h (s) of the numpy model, force held constant.

    Works on one state (6,) or a batch (..., 6) with force scalar or (...).
    """
    return rk4(lambda xx, u: plant_rhs(p, xx, u, end_stops), x, force, h)
