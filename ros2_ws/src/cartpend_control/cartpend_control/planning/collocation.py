r"""The optimal swing-up by direct collocation (CasADi + IPOPT): fixed horizon, least effort or time.

Formulation (docs/swingup.md has the derivation and the measured figures)
-------------------------------------------------------------------------
Hermite-Simpson collocation in its compressed form (Hargraves & Paris 1987;
Kelly, *An Introduction to Trajectory Optimization*, SIAM Review 59, 2017) on
N equal intervals of h = T / N.  Decision variables: the knot states x_k
(k = 0..N), the knot forces u_k and the interval-midpoint forces u_{k+1/2},
the forces scaled by u_max = force_fraction * force_limit.  With f the plant's
state derivative written in CasADi symbols from the one body of the equations
(:func:`cartpend_control.numerics.casadi_model.casadi_model`)::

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

``trajopt_swingup`` tracks the solution with a TVLQR; its cached plan is
:func:`cartpend_control.planning.references.trajopt_reference`.  No rclpy.
"""
from __future__ import annotations

import math
import time

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import HANGING, UPRIGHT
from cartpend_sim.model.params import PlantParams
from cartpend_sim.schema import positive

from ..numerics.casadi_model import casadi_model
from .plan import SwingupSolution, TrajectoryOptimizationError, hermite_simpson_defects

__all__ = ["solve_swingup", "solve_count"]

_SOLVES = 0


def solve_count() -> int:
    """Number of IPOPT solves :func:`solve_swingup` has run in this process."""
    return _SOLVES


def _upright(cart_x: float) -> np.ndarray:
    x = np.array(UPRIGHT)
    x[0] = cart_x
    return x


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
    x0 = np.array(HANGING) if x0 is None else np.asarray(x0, dtype=float).reshape(6)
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


