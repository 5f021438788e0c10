r"""Plans as data: a solved swing-up (:class:`SwingupSolution`), a plan ready to be tracked
(:class:`Reference`: the solution sampled at the control period with its TVLQR), and the error a
planner raises.

A plan is plain data that any tracker reads (the TVLQR of ``trajopt_swingup`` and ``replan_swingup``,
the MPCs ``nmpc`` and ``nmpc_rti``): nobody builds a controller to read its plan.  The planners that
make them are :mod:`cartpend_control.planning.collocation` (fixed-horizon effort or time),
:mod:`cartpend_control.planning.mintime` (minimum time from any state) and
:mod:`cartpend_control.planning.references` (the cached plans the controllers start from).  No rclpy.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import PlantParams

from ..design.tvlqr import TVLQRPlan

__all__ = ["TrajectoryOptimizationError", "SwingupSolution", "Reference", "hermite_simpson_defects"]


class TrajectoryOptimizationError(RuntimeError):
    """The swing-up optimisation did not produce a valid trajectory.

    Attributes
    ----------
    status : str   IPOPT's return status (or the name of the failed check)
    """

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


@dataclass
class SwingupSolution:
    """A solved swing-up: knot values of the Hermite-Simpson collocation.

    Attributes
    ----------
    t : (N + 1,)       knot times, s (t[0] = 0, t[-1] = duration)
    x : (N + 1, 6)     knot states [m, rad, rad, m/s, rad/s, rad/s]
    u : (N + 1,)       knot forces, N
    u_mid : (N,)       interval-midpoint forces, N
    xdot : (N + 1, 6)  state derivatives at the knots (numpy model)
    duration : float   T, s
    objective : str    "effort" or "time"
    cost : float       optimal objective value
    status : str       IPOPT return status
    iterations : int   IPOPT iterations
    solve_time : float wall time of the solve, s (not part of the result's identity)
    settings : dict    the problem settings (force bound, rail bound, ...)
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_mid: np.ndarray
    xdot: np.ndarray
    duration: float
    objective: str
    cost: float
    status: str
    iterations: int
    solve_time: float
    settings: dict = field(default_factory=dict)

    @property
    def intervals(self) -> int:
        return int(self.u_mid.shape[0])

    @property
    def x_mid(self) -> np.ndarray:
        """Interval-midpoint states (N, 6) of the collocation."""
        h = self.duration / self.intervals
        return 0.5 * (self.x[:-1] + self.x[1:]) + h / 8.0 * (self.xdot[:-1] - self.xdot[1:])

    def _locate(self, t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        h = self.duration / self.intervals
        k = np.clip(np.floor(t / h).astype(int), 0, self.intervals - 1)
        return k, (t - k * h) / h, h

    def state(self, t) -> np.ndarray:
        """Nominal state x*(t) (..., 6) by cubic Hermite interpolation; t clipped to [0, T]."""
        k, s, h = self._locate(t)
        s = s[..., None]
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        return h00 * self.x[k] + h10 * h * self.xdot[k] + h01 * self.x[k + 1] + h11 * h * self.xdot[k + 1]

    def force(self, t) -> np.ndarray:
        """Nominal force u*(t) (...), N: the quadratic through u_k, u_{k+1/2}, u_{k+1}.

        The collocation bounds the force only at the knots and midpoints: for a bang-bang
        (minimum-time) plan with a switch inside an interval the quadratic overshoots the
        bound between them (up to 39.96 N against a 32 N bound on the lab plan).  It is kept
        unclipped: it is the force the Hermite-Simpson conditions are consistent with (an
        accurate re-simulation of the clipped force ends 0.49 rad off upright on the lab T_min
        plan, the unclipped one within 0.02 rad).
        """
        k, s, _ = self._locate(t)
        return 2 * (s - 0.5) * (s - 1) * self.u[k] - 4 * s * (s - 1) * self.u_mid[k] \
            + 2 * s * (s - 0.5) * self.u[k + 1]

    # -- (de)serialisation for the cache --------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        meta = {"duration": self.duration, "objective": self.objective, "cost": self.cost,
                "status": self.status, "iterations": self.iterations,
                "solve_time": self.solve_time, "settings": self.settings}
        return {"t": self.t, "x": self.x, "u": self.u, "u_mid": self.u_mid, "xdot": self.xdot,
                "meta": np.array(json.dumps(meta, sort_keys=True))}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "SwingupSolution":
        meta = json.loads(str(arrays["meta"]))
        return cls(t=np.array(arrays["t"]), x=np.array(arrays["x"]), u=np.array(arrays["u"]),
                   u_mid=np.array(arrays["u_mid"]), xdot=np.array(arrays["xdot"]),
                   duration=float(meta["duration"]), objective=str(meta["objective"]),
                   cost=float(meta["cost"]), status=str(meta["status"]),
                   iterations=int(meta["iterations"]), solve_time=float(meta["solve_time"]),
                   settings=dict(meta["settings"]))


def hermite_simpson_defects(plant: PlantParams, t, x, u, u_mid) -> np.ndarray:
    """Hermite-Simpson defects (N, 6) of knot data, with the numpy model.

    d_k = x_{k+1} - x_k - h/6 (f_k + 4 f_{k+1/2} + f_{k+1}), f from
    :func:`cartpend_sim.model.dynamics.state_derivative`; zero for an exact
    collocation solution.  Units of the state (m, rad, m/s, rad/s).
    """
    t, x, u, u_mid = (np.asarray(a, dtype=float) for a in (t, x, u, u_mid))
    h = np.diff(t)[:, None]
    f = dyn.state_derivative(plant, x, u)
    xm = 0.5 * (x[:-1] + x[1:]) + h / 8.0 * (f[:-1] - f[1:])
    fm = dyn.state_derivative(plant, xm, u_mid)
    return x[1:] - x[:-1] - h / 6.0 * (f[:-1] + 4.0 * fm + f[1:])


@dataclass(frozen=True)
class Reference:
    """A swing-up plan ready to be tracked: the solution, sampled at the control period with its
    time-varying LQR (gains and cost-to-go), and the weights the TVLQR was designed with.

    Attributes
    ----------
    solution : SwingupSolution   the collocation solution (continuous in time)
    plan : TVLQRPlan             the nominal at the control period dt, gains K_k, cost-to-go P_k
    Q : (6, 6)                   TVLQR / upright LQR state weight
    R : float                    TVLQR / upright LQR force weight, 1/N^2
    source : str                 whose settings made it (``trajopt_swingup``, ``replan_swingup``)
    loaded_from_cache : bool     the solution came from the on-disk cache
    cache_path : Path or None    its cache file (None: not cached)
    """

    solution: SwingupSolution
    plan: TVLQRPlan
    Q: np.ndarray
    R: float
    source: str
    loaded_from_cache: bool = False
    cache_path: Path | None = None

    @property
    def x_final(self) -> np.ndarray:
        """The plan's end state (upright at rest), (6,)."""
        return self.solution.x[-1].copy()
