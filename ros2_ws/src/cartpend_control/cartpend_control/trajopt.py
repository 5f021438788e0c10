r"""Optimal swing-up by direct collocation (CasADi + IPOPT), tracked by time-varying LQR.

Formulation (docs/trajopt.md has the derivation and the measured figures)
-------------------------------------------------------------------------
Hermite-Simpson collocation in its compressed form (Hargraves & Paris 1987;
Kelly, *An Introduction to Trajectory Optimization*, SIAM Review 59, 2017) on
N equal intervals of h = T / N.  Decision variables: the knot states x_k
(k = 0..N), the knot forces u_k and the interval-midpoint forces u_{k+1/2},
the forces scaled by u_max = force_fraction * force_limit.  With f the plant's
state derivative written in CasADi symbols from the one body of the equations
(:mod:`cartpend_sim.model.equations`, shared with :mod:`cartpend_sim.model.dynamics`)::

    x_{k+1/2} = (x_k + x_{k+1}) / 2 + h (f_k - f_{k+1}) / 8
    0 = x_{k+1} - x_k - h (f_k + 4 f_{k+1/2} + f_{k+1}) / 6          (defects)

Constraints: x_0 = hanging at rest, x_N = upright at rest (q2 = pi, q3 = 0,
cart at ``x_final[0]``), u_0 = u_N = 0, |u| <= u_max at knots and midpoints,
|q1| <= rail_length / 2 - rail_margin at knots and midpoints.

Objectives (``objective``):

* ``"effort"`` (default): fixed duration T = ``horizon``, minimise
  int (u / u_max)^2 dt (Simpson's rule, exact for the quadratic u(t)).
* ``"time"``: free T in [min_horizon, horizon], minimise
  T + effort_weight int (u / u_max)^2 dt (the small effort term regularises
  the otherwise bang-bang, non-unique optimum).

Between knots the state is the cubic Hermite interpolant of (x_k, f_k,
x_{k+1}, f_{k+1}) and the force the quadratic through u_k, u_{k+1/2},
u_{k+1}: the representation the collocation conditions make consistent.

A solve that IPOPT does not report as ``Solve_Succeeded`` raises
:class:`TrajectoryOptimizationError` naming the solver status; so does a
solution whose defects, recomputed with the numpy model, exceed 1e-6.  There
is no fallback.

Tracking: :mod:`cartpend_control.tvlqr`.  The solution is cached on disk
(``CARTPEND_CACHE_DIR`` or ``~/.cache/cartpend``), keyed by a SHA-256 of the
plant parameters, force limit, rail length, control period, the controller's
parameters that shape the trajectory and :data:`CODE_VERSION`.  No rclpy.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams
from cartpend_sim.schema import positive

from .base import Controller, Param, parse_params, rail_danger
from .tvlqr import TVLQRPlan, design_tvlqr, state_error

__all__ = [
    "CODE_VERSION",
    "TrajectoryOptimizationError",
    "SwingupSolution",
    "casadi_model",
    "solve_swingup",
    "hermite_simpson_defects",
    "cache_dir",
    "TrajoptSwingup",
    "solve_count",
]

#: bump when the formulation changes: it is part of the cache key
CODE_VERSION = "trajopt_swingup/1"

HANGING_AT_REST = np.zeros(6)

_SOLVES = 0


def solve_count() -> int:
    """Number of IPOPT solves :func:`solve_swingup` has run in this process."""
    return _SOLVES


class TrajectoryOptimizationError(RuntimeError):
    """The swing-up optimisation did not produce a valid trajectory.

    Attributes
    ----------
    status : str   IPOPT's return status (or the name of the failed check)
    """

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


# ----------------------------------------------------------------------------
# the model in CasADi symbols
def casadi_model(plant: PlantParams, constants=None):
    """The plant's equations of motion as CasADi functions (SX).

    ``constants``: None (the plant's twelve lumped constants, ``plant.lumped``, as numbers) or
    twelve CasADi SX symbols (or an SX 12-vector) in the order of
    :func:`cartpend_sim.model.equations.constants`: then every Function below takes them as a last
    argument ``k`` (a model whose parameters change at run time without a rebuild; the plant only
    fixes nothing but the default).

    Built from the one body of the equations (:mod:`cartpend_sim.model.equations`, the same
    expressions as :mod:`cartpend_sim.model.dynamics` and the compiled kernels) on SX symbols:
    lumped mass properties, Christoffel Coriolis vector, LDL^T solve of H q'' = rhs, no inverse.

    Returns
    -------
    dict of ``casadi.Function``:
        ``mass_matrix(q) -> H (3x3)``, ``coriolis_vector(q, qd) -> C q'``,
        ``gravity_vector(q) -> f(q)``, ``friction_spring(q, qd) -> B q' + K q``,
        ``forward_dynamics(q, qd, u) -> q''``, ``state_derivative(x, u) -> x'``.
    """
    import casadi as ca

    if constants is None:
        k, extra, names = plant.lumped, [], []
    else:
        ksym = constants if isinstance(constants, ca.SX) else ca.vertcat(*constants)
        if ksym.numel() != 12 or not ksym.is_valid_input():
            raise ValueError("casadi_model: constants must be twelve SX symbols")
        k, extra, names = [ksym[i] for i in range(12)], [ksym], ["k"]
    q = ca.SX.sym("q", 3)
    qd = ca.SX.sym("qd", 3)
    u = ca.SX.sym("u")
    s2, c2, s3, c3 = ca.sin(q[1]), ca.cos(q[1]), ca.sin(q[2]), ca.cos(q[2])
    s23, c23 = ca.sin(q[1] + q[2]), ca.cos(q[1] + q[2])
    h11, h12, h13, h22, h23, h33 = eq.mass_matrix(k, c2, c3, c23)
    H = ca.vertcat(ca.horzcat(h11, h12, h13), ca.horzcat(h12, h22, h23), ca.horzcat(h13, h23, h33))
    cor = ca.vertcat(*eq.coriolis_vector(k, s2, s3, s23, qd[1], qd[2]))
    grav = ca.vertcat(*eq.gravity_vector(k, s2, s23))
    fric = ca.vertcat(*eq.friction_spring(k, q[1], q[2], qd[0], qd[1], qd[2]))
    qdd = ca.vertcat(*eq.accel(k, q[1], q[2], s2, c2, s3, c3, s23, c23, qd[0], qd[1], qd[2], u))

    x = ca.SX.sym("x", 6)
    fd = ca.Function("forward_dynamics", [q, qd, u] + extra, [qdd], ["q", "qd", "u"] + names, ["qdd"])
    xdot = ca.vertcat(x[3:], fd(x[:3], x[3:], u, *extra))
    return {
        "mass_matrix": ca.Function("mass_matrix", [q] + extra, [H], ["q"] + names, ["H"]),
        "coriolis_vector": ca.Function("coriolis_vector", [q, qd] + extra, [cor], ["q", "qd"] + names,
                                       ["c"]),
        "gravity_vector": ca.Function("gravity_vector", [q] + extra, [grav], ["q"] + names, ["f"]),
        "friction_spring": ca.Function("friction_spring", [q, qd] + extra, [fric],
                                       ["q", "qd"] + names, ["d"]),
        "forward_dynamics": fd,
        "state_derivative": ca.Function("state_derivative", [x, u] + extra, [xdot],
                                        ["x", "u"] + names, ["xdot"]),
    }


# ----------------------------------------------------------------------------
# the solution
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


def _upright(cart_x: float) -> np.ndarray:
    return np.array([cart_x, np.pi, 0.0, 0.0, 0.0, 0.0])


def _warm_starts(x0, x_final, N: int, T: float):
    """Initial guesses (name, X (6, N+1)) for IPOPT, zero force in each.

    1. "straight": the straight line from x0 to x_final, constant rates;
    2. "pre-swing": the same with q2 first swung back, q2 += -sin(2 pi s), the
       shape of a swing-up that gains energy in a counter-swing.
    """
    s = np.linspace(0.0, 1.0, N + 1)
    h = T / N
    out = []
    for name, bump in (("straight", 0.0), ("pre-swing", -1.0)):
        X = x0[:, None] + (x_final - x0)[:, None] * s[None, :]
        X[1] += bump * np.sin(2.0 * np.pi * s)
        X[3:] = np.gradient(X[:3], h, axis=1)
        X[3:, 0], X[3:, -1] = x0[3:], x_final[3:]
        out.append((name, X))
    return out


def solve_swingup(plant: PlantParams, *, force_limit: float, rail_length: float | None = None,
                  horizon: float = 2.0, intervals: int = 80, objective: str = "effort",
                  force_fraction: float = 0.8, rail_margin: float = 0.1,
                  effort_weight: float = 0.05, min_horizon: float = 0.3,
                  x0=None, x_final=None, warm_starts: int = 2,
                  initial_guess: "SwingupSolution | None" = None, max_iter: int = 1000,
                  tol: float = 1e-8,
                  verbose: bool = False) -> SwingupSolution:
    """Optimal swing-up from x0 (default: hanging at rest) to upright at rest.

    Parameters
    ----------
    plant : PlantParams        the model
    force_limit : float        actuator limit, N; the trajectory uses at most
                               ``force_fraction * force_limit`` (headroom for feedback)
    rail_length : float|None   total rail travel, m; the cart stays within
                               +-(rail_length / 2 - rail_margin); None: no rail
    horizon : float            s: the duration ("effort") or its upper bound ("time")
    intervals : int            N, collocation intervals
    objective : {"effort", "time"}   see the module docstring
    force_fraction : float     in (0, 1]
    rail_margin : float        m, kept free at each end of the rail
    effort_weight : float      weight of the effort term in the "time" objective, s
    min_horizon : float        lower bound on T for "time", s
    x0, x_final : (6,)         start and end states (default hanging / upright at rest, cart at 0)
    warm_starts : int          1 or 2: IPOPT is started from this many initial guesses (a
                               straight line; a counter-swing) and the converged solution of
                               least cost is kept
    initial_guess : SwingupSolution, optional
                               a previous solution (e.g. of a neighbouring problem, for a
                               continuation), resampled on the new mesh and tried first
    max_iter, tol              IPOPT's iteration limit and tolerance
    verbose : bool             print IPOPT's log

    Returns
    -------
    SwingupSolution

    Raises
    ------
    TrajectoryOptimizationError
        IPOPT did not converge (the message names its return status), or the
        solution fails the independent defect check.
    ValueError
        For invalid arguments (the message says what is allowed).
    """
    global _SOLVES
    import casadi as ca

    if objective not in ("effort", "time"):
        raise ValueError(f"objective must be 'effort' or 'time', got {objective!r}")
    for name, val, unit in (("force_limit", force_limit, "N"), ("horizon", horizon, "s"),
                            ("min_horizon", min_horizon, "s")):
        positive(name, val, unit)
    if not 0.0 < force_fraction <= 1.0:
        raise ValueError(f"force_fraction must be in (0, 1], got {force_fraction!r}")
    if warm_starts not in (1, 2):
        raise ValueError(f"warm_starts must be 1 or 2, got {warm_starts!r}")
    if int(intervals) != intervals or intervals < 4:
        raise ValueError(f"intervals must be an integer >= 4, got {intervals!r}")
    if objective == "time" and min_horizon >= horizon:
        raise ValueError(f"min_horizon ({min_horizon} s) must be < horizon ({horizon} s)")
    N = int(intervals)
    x0 = HANGING_AT_REST.copy() if x0 is None else np.asarray(x0, dtype=float).reshape(6)
    x_final = _upright(0.0) if x_final is None else np.asarray(x_final, dtype=float).reshape(6)
    u_max = force_fraction * force_limit
    rail_half = math.inf
    if rail_length is not None:
        rail_half = rail_length / 2.0 - rail_margin
        if not rail_half > 0:
            raise ValueError(f"rail_margin ({rail_margin} m) must be < rail_length / 2 = {rail_length / 2} m")
        for name, xx in (("x0", x0), ("x_final", x_final)):
            if abs(xx[0]) > rail_half:
                raise ValueError(f"{name} cart position {xx[0]:g} m is outside the usable rail "
                                 f"+-{rail_half:g} m (rail_length / 2 - rail_margin)")

    f = casadi_model(plant)["state_derivative"]
    X = ca.SX.sym("X", 6, N + 1)
    V = ca.SX.sym("V", 1, N + 1)        # u / u_max at the knots
    Vm = ca.SX.sym("Vm", 1, N)          # u / u_max at the midpoints
    T = ca.SX.sym("T") if objective == "time" else horizon
    h = T / N
    fk = f.map(N + 1)(X, u_max * V)
    Xm = 0.5 * (X[:, :-1] + X[:, 1:]) + h / 8.0 * (fk[:, :-1] - fk[:, 1:])
    fm = f.map(N)(Xm, u_max * Vm)
    defects = X[:, 1:] - X[:, :-1] - h / 6.0 * (fk[:, :-1] + 4.0 * fm + fk[:, 1:])
    effort = ca.sum2(h / 6.0 * (V[:, :-1] ** 2 + 4.0 * Vm**2 + V[:, 1:] ** 2))
    J = T + effort_weight * effort if objective == "time" else effort
    w = ca.vertcat(ca.vec(X), ca.vec(V), ca.vec(Vm))
    if objective == "time":
        w = ca.vertcat(w, T)
    g = ca.vertcat(ca.vec(defects), ca.vec(Xm[0, :]))
    lbg = np.r_[np.zeros(6 * N), np.full(N, -rail_half)]
    ubg = np.r_[np.zeros(6 * N), np.full(N, rail_half)]

    nx = 6 * (N + 1)
    lbx = np.full(w.shape[0], -np.inf)
    ubx = np.full(w.shape[0], np.inf)
    Xl = np.full((6, N + 1), -np.inf)
    Xu = np.full((6, N + 1), np.inf)
    Xl[0], Xu[0] = -rail_half, rail_half
    Xl[:, 0] = Xu[:, 0] = x0
    Xl[:, -1] = Xu[:, -1] = x_final
    lbx[:nx], ubx[:nx] = Xl.ravel(order="F"), Xu.ravel(order="F")
    lbx[nx:nx + 2 * N + 1], ubx[nx:nx + 2 * N + 1] = -1.0, 1.0
    lbx[nx] = ubx[nx] = 0.0              # u_0 = 0
    lbx[nx + N] = ubx[nx + N] = 0.0      # u_N = 0: the upright equilibrium's force
    if objective == "time":
        lbx[-1], ubx[-1] = min_horizon, horizon

    opts = {"ipopt.print_level": 5 if verbose else 0, "print_time": bool(verbose),
            "ipopt.sb": "yes", "ipopt.max_iter": int(max_iter), "ipopt.tol": float(tol)}
    solver = ca.nlpsol("trajopt_swingup", "ipopt", {"x": w, "f": J, "g": g}, opts)
    problem = (f"swing-up on {N} intervals, objective {objective!r}, horizon {horizon:g} s, "
               f"|u| <= {u_max:g} N ({force_fraction:g} x force_limit {force_limit:g} N), "
               f"|q1| <= {rail_half:g} m")
    best, tried = None, []
    started = time.perf_counter()
    starts = [(name, Xg, np.zeros(2 * N + 1))
              for name, Xg in _warm_starts(x0, x_final, N, horizon)[:warm_starts]]
    if initial_guess is not None:
        tt = np.linspace(0.0, initial_guess.duration, N + 1)
        tm = tt[:-1] + 0.5 * (tt[1] - tt[0])
        ug = np.clip(np.r_[initial_guess.force(tt), initial_guess.force(tm)] / u_max, -1.0, 1.0)
        starts.insert(0, ("initial_guess", initial_guess.state(tt).T, ug))
    for name, Xg, Vg in starts:
        w0 = np.r_[Xg.ravel(order="F"), Vg]
        if objective == "time":
            w0 = np.r_[w0, horizon]
        sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        _SOLVES += 1
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", -1))
        tried.append(f"{name}: {status} after {iterations} iterations")
        if status == "Solve_Succeeded" and (best is None or float(sol["f"]) < best[0]):
            best = (float(sol["f"]), np.asarray(sol["x"], dtype=float).ravel(), status, iterations)
    solve_time = time.perf_counter() - started
    if best is None:
        statuses = sorted({t.split(": ")[1].split(" after")[0] for t in tried})
        raise TrajectoryOptimizationError(
            f"trajectory optimisation failed: IPOPT did not converge from any warm start "
            f"({'; '.join(tried)}) for the {problem}; a longer horizon, a larger force_limit or a "
            f"longer rail may make the swing-up feasible", ", ".join(statuses))
    cost, wo, status, iterations = best
    duration = float(wo[-1]) if objective == "time" else float(horizon)
    xk = wo[:nx].reshape(6, N + 1, order="F").T.copy()
    uk = u_max * wo[nx:nx + N + 1]
    um = u_max * wo[nx + N + 1:nx + 2 * N + 1]
    tk = np.linspace(0.0, duration, N + 1)
    # independent check of the result with the numpy model
    d = hermite_simpson_defects(plant, tk, xk, uk, um)
    dmax = float(np.max(np.abs(d)))
    if not dmax <= 1e-6:
        raise TrajectoryOptimizationError(
            f"trajectory optimisation failed: the collocation defects recomputed with the numpy "
            f"model reach {dmax:.3g} (allowed 1e-6) ({problem})", "defect_check")
    settings = {"force_bound": u_max, "rail_bound": rail_half if math.isfinite(rail_half) else None,
                "intervals": N, "horizon": float(horizon), "x0": x0.tolist(),
                "x_final": x_final.tolist()}
    return SwingupSolution(t=tk, x=xk, u=uk, u_mid=um, xdot=dyn.state_derivative(plant, xk, uk),
                           duration=duration, objective=objective, cost=cost,
                           status=status, iterations=iterations, solve_time=solve_time,
                           settings=settings)


# ----------------------------------------------------------------------------
# cache
def cache_dir() -> Path:
    """``$CARTPEND_CACHE_DIR`` if set, else ``~/.cache/cartpend``."""
    env = os.environ.get("CARTPEND_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "cartpend"


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [float(a) for a in v.ravel()]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def cache_key(plant: PlantParams, force_limit: float, rail_length: float | None, dt: float,
              params: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of everything the solved trajectory depends on."""
    blob = json.dumps({"code": CODE_VERSION, "plant": plant.to_ros_params(),
                       "force_limit": float(force_limit),
                       "rail_length": None if rail_length is None else float(rail_length),
                       "dt": float(dt), "params": {k: _jsonable(v) for k, v in params.items()}},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _save_atomic(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _load(path: Path, key: str) -> SwingupSolution | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                return None
            return SwingupSolution.from_arrays(data)
    except (OSError, ValueError, KeyError, json.JSONDecodeError):
        return None


# ----------------------------------------------------------------------------
# the controller
def _default_q(plant: PlantParams, dt: float):
    # Bryson's rule, 1 / x_max^2: 4.5 cm of cart, 0.018 rad (1 deg) of each arm, 0.32 m/s,
    # 1 rad/s; chosen by Monte Carlo on the lab preset (docs/trajopt.md)
    return [500.0, 3000.0, 3000.0, 10.0, 1.0, 1.0]


def _default_r(plant: PlantParams, dt: float):
    # Bryson's rule on the force, 1 / f_ref^2, f_ref = the force that accelerates the whole
    # plant at 3.9 m/s^2 (5.8 N on lab: R = 0.03 1/N^2)
    return 1.0 / (3.9 * plant.mass.M) ** 2


#: the parameters the solved trajectory depends on (the cache key); the others (weights, fault
#: threshold) only change the TVLQR, which is recomputed on load
_SOLVE_PARAMS = ("horizon", "intervals", "objective", "force_fraction", "rail_margin",
                 "effort_weight", "warm_starts", "max_iter")


#: a start further than this from the nominal's first state (m, rad, rad, m/s, rad/s, rad/s) goes to the
#: recovery at once (recovery: replan): the cart may sit off centre, the arms must be near hanging at rest
_START_TOLERANCE = np.array([0.1, 0.2, 0.2, 0.3, 1.0, 1.0])


class TrajoptSwingup(Controller):
    """Swing-up along an optimal trajectory, tracked by TVLQR, then upright LQR.

    The trajectory is solved by :func:`solve_swingup` at construction (or
    loaded from the cache); the time-varying discrete LQR of
    :func:`cartpend_control.tvlqr.design_tvlqr` tracks it from ``reset``'s t0,
    and after the nominal's end the upright discrete LQR balances (its P is
    the TVLQR's terminal cost).

    Phases: ``swingup`` (tracking), ``balance``, ``fault``.  When the swing-up
    cannot continue (an arm more than ``max_deviation`` from the nominal, or
    from upright while balancing; a start neither near the nominal's nor near
    upright, as after a restart mid-swing), ``recovery: replan`` (the default)
    hands over to :class:`cartpend_control.replan.ReplanSwingup`, which holds,
    plans from the state the plant is in, catches and balances (its parameters:
    ``replan_swingup.*``), until ``reset``; ``recovery: latch`` gives zero force,
    phase ``fault``, until ``reset``.  The recovery's own latched stop (the cart
    at a rail end) is the only one left with ``replan``.

    Attributes
    ----------
    solution : SwingupSolution     the collocation solution
    plan : TVLQRPlan               nominal sampled at dt, gains
    t, x, u : ndarray              the nominal at the control period: plan.t, plan.x, plan.u
    loaded_from_cache : bool       the solution came from the cache (no solve)
    cache_path : Path or None      the cache file (None with ``cache`` false)

    Raises
    ------
    TrajectoryOptimizationError
        If the swing-up cannot be solved (no fallback).
    """

    name = "trajopt_swingup"
    PARAMS = {
        "horizon": Param(2.0, "s", "swing-up duration (objective effort) or its upper bound (time)",
                         low=0.1, low_open=True),
        "intervals": Param(80, "", "collocation intervals N", kind="int", low=4, high=1000),
        "objective": Param("effort", "", "effort: fixed horizon, min int u^2; time: min T + effort",
                           kind="str", choices=("effort", "time")),
        "force_fraction": Param(0.8, "", "the nominal uses at most this fraction of force_limit",
                                low=0.0, low_open=True, high=1.0),
        "rail_margin": Param(0.1, "m", "rail kept free at each end by the nominal", low=0.0),
        "effort_weight": Param(0.05, "s", "weight of int (u/u_max)^2 in the time objective", low=0.0),
        "q": Param(_default_q, "", "TVLQR / upright LQR state weights diag(Q), SI units",
                   kind="vector", length=6, low=0.0),
        "r": Param(_default_r, "1/N^2", "TVLQR / upright LQR force weight R",
                   low=0.0, low_open=True),
        "max_deviation": Param(1.0, "rad", "fault if an arm angle is further than this from the "
                               "nominal (swing-up) or upright (balance)", low=0.0, low_open=True),
        "cache": Param(True, "", "load/store the solved trajectory in the cache directory",
                       kind="bool"),
        "warm_starts": Param(2, "", "initial guesses tried (1: straight line, 2: also a "
                             "counter-swing); the converged one of least cost is kept",
                             kind="int", low=1, high=2),
        "max_iter": Param(1000, "", "IPOPT iteration limit", kind="int", low=1),
        "recovery": Param("replan", "", "when the swing-up cannot continue (an arm beyond "
                          "max_deviation, a start away from the nominal's): replan (hand over to "
                          "replan_swingup, configured by replan_swingup.*: hold, plan from the state, "
                          "catch and balance) or latch (0 N, phase fault, until reset)",
                          kind="str", choices=("replan", "latch")),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        p = self.params
        self._all_params = dict(params)          # the recovery's (replan_swingup.*) among them
        self._recovery = None                    # the ReplanSwingup, built at the first need
        self._recovering = False
        self._realtime = (False, 0)
        self._rail_half = math.inf if self.rail_length is None else 0.5 * self.rail_length
        if p["recovery"] == "replan":
            # the recovery's settings are checked now (not at the first recovery, on the control path);
            # its rail_guard is also when this controller hands over
            from .replan import ReplanSwingup        # replan imports this module
            self._rail_guard = parse_params(ReplanSwingup.name, ReplanSwingup.PARAMS, params, plant,
                                            self.dt)["rail_guard"]
        self.loaded_from_cache = False
        self.cache_path = None
        key = cache_key(plant, self.force_limit, self.rail_length, self.dt,
                        {n: p[n] for n in _SOLVE_PARAMS})
        solution = None
        if p["cache"]:
            self.cache_path = cache_dir() / f"trajopt_swingup-{key[:32]}.npz"
            if self.cache_path.exists():
                solution = _load(self.cache_path, key)
                self.loaded_from_cache = solution is not None
        if solution is None:
            solution = solve_swingup(
                plant, force_limit=self.force_limit, rail_length=self.rail_length,
                horizon=p["horizon"], intervals=p["intervals"], objective=p["objective"],
                force_fraction=p["force_fraction"], rail_margin=p["rail_margin"],
                effort_weight=p["effort_weight"], warm_starts=p["warm_starts"],
                max_iter=p["max_iter"])
            if self.cache_path is not None:
                _save_atomic(self.cache_path, {**solution.to_arrays(), "key": np.array(key)})
        self.solution = solution
        Q = np.diag(p["q"])
        R = np.array([[p["r"]]])
        self.plan: TVLQRPlan = design_tvlqr(plant, solution.state, solution.force, solution.duration,
                                            self.dt, Q, R, x_final=solution.x[-1])
        self.x_final = solution.x[-1].copy()
        self._target_energy = float(dyn.total_energy(plant, self.x_final))
        self._t0 = None

    # nominal at the control period (the brief's t, x, u)
    @property
    def t(self) -> np.ndarray:
        return self.plan.t

    @property
    def x(self) -> np.ndarray:
        return self.plan.x

    @property
    def u(self) -> np.ndarray:
        return self.plan.u

    def reset(self, t0: float, x0: np.ndarray) -> None:
        x0 = np.asarray(x0, dtype=float)
        self._t0 = float(t0)
        self._message = ""
        self._recovering = False
        e_up = state_error(x0, self.x_final)
        if np.all(np.abs(e_up[1:3]) < 0.2) and np.all(np.abs(e_up[3:]) < 0.5):
            self._phase = "balance"
            self._message = "started near upright: balancing"
            return
        self._phase = "swingup"
        e0 = state_error(x0, self.plan.x[0])
        if self.params["recovery"] == "replan" and np.any(np.abs(e0) > _START_TOLERANCE):
            # a start the nominal cannot be tracked from (a controller restarted mid-swing, a reset
            # to a swinging state): the recovery plans from it (measured: tracking from arms 0.3 rad
            # or 1 rad/s off faulted in most tries)
            self._recover(t0, x0, "start away from the nominal's (up to "
                          f"{np.max(np.abs(e0)):.3g} m, rad, m/s, rad/s)")
            return
        if np.max(np.abs(e0)) > 0.05:
            self._message = (f"x0 differs from the nominal start by up to {np.max(np.abs(e0)):.3g} "
                             "(m, rad, m/s, rad/s)")

    def set_realtime(self, flag: bool, priority: int = 0) -> None:
        """In real time the recovery is built now (its planner process started and warmed up), so that
        a recovery never waits for it on the control path."""
        self._realtime = (bool(flag), int(priority))
        if flag and self.params["recovery"] == "replan":
            self._recovery_controller().set_realtime(True, priority)
        elif self._recovery is not None:
            self._recovery.set_realtime(bool(flag), priority)

    def _recovery_controller(self):
        if self._recovery is None:
            from .replan import ReplanSwingup        # replan imports this module
            self._recovery = ReplanSwingup(self.plant, self._all_params, dt=self.dt,
                                           force_limit=self.force_limit, rail_length=self.rail_length)
            if self._realtime[0]:
                self._recovery.set_realtime(*self._realtime)
        return self._recovery

    def _recover(self, t: float, x: np.ndarray, why: str) -> float:
        """Hand over to the recovery (replan_swingup) from state x at time t."""
        rec = self._recovery_controller()
        rec.reset(t, x)
        self._recovering = True
        self._why = why
        return self._recovered(t, x)

    def _recovered(self, t: float, x: np.ndarray) -> float:
        u = self._recovery._control(t, x)
        st = self._recovery.status()
        self._energy_of = None          # the recovery's figure, not this controller's own
        self._phase, self._energy_error = st.phase, st.energy_error
        self._message = f"recovering ({self._why}): {st.message}"
        return u

    def _control(self, t: float, x: np.ndarray) -> float:
        if self._t0 is None:
            self.reset(t, x)
        if self._recovering:
            return self._recovered(t, x)
        self._energy_error_at(x, self._target_energy)
        if self._phase == "fault":
            return 0.0
        s = (t - self._t0) / self.dt
        k = int(math.floor(s + 1e-9))
        frac = s - k
        if frac < 1e-6 or frac > 1.0 - 1e-6:         # on the control grid (offline, lockstep at the rate)
            return self._feedback(int(round(s)), x, t)
        return self._feedback(k, x, t, frac)

    def _feedback(self, k: int, x: np.ndarray, t: float, frac: float = 0.0) -> float:
        """TVLQR about the nominal at step k, or, for a time between steps k and k + 1 (a realtime state
        stamped off the grid, or one predicted over a latency), about the nominal interpolated there:
        compared with the nominal of the nearest step instead, the state is up to dt/2 out of time with
        it, which the large swing-up gains turn into force chatter (+-4 N seen over topics)."""
        lim = self.params["max_deviation"]
        if self.params["recovery"] == "replan":
            # hand over before the cart reaches a rail end (the recovery's rail_guard), not only on an
            # arm error: after a kick mid-swing the TVLQR ran the cart into the end stop before the
            # arms were max_deviation off (4 of 6 kicks tried), and at the end stop nothing recovers
            why = rail_danger(x, self._rail_half, self._rail_guard, self.force_limit / self.plant.mass.M,
                              self._phase == "swingup" and k < self.plan.n_steps)
            if why:
                return self._fault(f"{why} at t = {t - self._t0:.3f} s", t, x)
        if self._phase == "swingup" and k < self.plan.n_steps:
            k = max(k, 0)
            x_nom, u_nom = self.plan.x[k], self.plan.u[k]
            if frac > 0.0 and k + 1 < self.plan.n_steps:
                x_nom = x_nom + frac * (self.plan.x[k + 1] - x_nom)
                u_nom = u_nom + frac * (self.plan.u[k + 1] - u_nom)
            e = state_error(x, x_nom)
            if np.max(np.abs(e[1:3])) > lim:
                return self._fault(f"tracking error {np.max(np.abs(e[1:3])):.3g} rad exceeds "
                                   f"max_deviation {lim:g} rad at t = {t - self._t0:.3f} s", t, x)
            return float(u_nom - (self.plan.K[k] @ e)[0])
        self._phase = "balance"
        e = state_error(x, self.x_final)
        if np.max(np.abs(e[1:3])) > lim:
            return self._fault(f"arm angle {np.max(np.abs(e[1:3])):.3g} rad from upright exceeds "
                               f"max_deviation {lim:g} rad at t = {t - self._t0:.3f} s", t, x)
        return float(-(self.plan.K_final @ e)[0])

    def _fault(self, message: str, t: float, x: np.ndarray) -> float:
        if self.params["recovery"] == "replan":
            return self._recover(t, x, message)
        self._phase = "fault"
        self._message = message + "; zero force until reset"
        return 0.0
