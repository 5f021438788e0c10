r"""``nmpc``: nonlinear model predictive control of the swing-up and the balance, with the limits.

Reference (``reference``): the swing-up nominal of ``trajopt_swingup`` (the same trajectory
optimisation, configured by the ``trajopt_swingup.*`` parameters and read from the same cache) or the
minimum-time plan of ``replan_swingup`` (``mintime``), sampled at the control period, and its
time-varying LQR (:mod:`cartpend_control.design.tvlqr`: stage weights Q, R and cost-to-go P_k);
after the nominal's end the reference is upright at rest and P the upright discrete LQR's.  The
registry builds the plan and passes it in; the problem, its grid and phases are
:mod:`cartpend_control.mpc.tracking`'s.

At every control period the controller solves, from the measured state x at reference step j, the
optimal control problem (direct multiple shooting, CasADi + IPOPT)::

    min   sum_k  w_k ((x_k - x*_k)' Q (x_k - x*_k) + R (u_k - u*_k)^2)  +  e_N' P_{j+n_N} e_N
          + rho sum_k s_k
    s.t.  x_0 = x,   x_{k+1} = Phi_k(x_k, u_k)               (the nonlinear model)
          |u_k| <= force_limit
          |q1_k| <= rail_length / 2 - rail_margin + s_k,   s_k >= 0      (k >= 1)

on N intervals: the first is the control period dt (its force u_0 is the one applied, held for dt),
the other N - 1 are ``interval`` long; x*_k is the reference at the interval's start, u*_k the
mean feed-forward over it, e_N = x_N - x*_N, and ``w_k = length_k / dt`` makes the stage cost the
TVLQR's per-period cost whatever the interval lengths, so that the terminal weight, the TVLQR
cost-to-go P at the horizon's end, is the cost of the rest of the swing-up.  ``Phi_k`` integrates
the project model (the closed-form equations of :mod:`cartpend_sim.model.dynamics` in CasADi
symbols, :func:`cartpend_control.numerics.casadi_model.casadi_model`) with the force held, by RK4 steps of at
most 12.5 ms.

Consequence, tested: with ``interval = dt`` and a small deviation from the reference the force is
the TVLQR's u*_j - K_j e (the finite-horizon problem with the exact cost-to-go is the
infinite-horizon one, up to the linearisation); where the limits bind it is not, and that is the
point: the force limit and the rail are constraints over the horizon, and the prediction is the
nonlinear model, not its linearisation along the nominal.

The rail constraint is soft (slacks with an exact L1 penalty ``rho``) so that the problem is
feasible from any state, including one already past the usable rail; the force bound is hard.
IPOPT is warm-started from the previous solution shifted by one period.

A solve that IPOPT does not end with ``Solve_Succeeded`` or ``Solved_To_Acceptable_Level`` is
counted and reported (``status().message``, ``solver_failures``); the force is then the previous
solution's next one (it was computed for this very period) and, after ``max_failures`` failures in a
row, zero (phase ``fault``) until a solve succeeds.  An arm further than ``max_deviation`` from the
reference also gives zero force and phase ``fault``, latched until ``reset``, as in
``trajopt_swingup``.  Phases: ``swingup`` (while the reference moves), ``balance``, ``fault``.  A
reset near upright goes straight to ``balance``.

Latency (``nmpc.latency``, s, default 0): in real time the force computed from the state stamped t
acts only from t + latency (the solve, the transport).  The problem then starts from the state
predicted at t + latency (RK4 of the model under the force commanded last, which acts until then)
at the reference step of t + latency.  It must be at most the control period; equal to it, it
compensates one period of transport delay (a force computed from the state at t_k acts over
[t_k+1, t_k+2], the Monte Carlo's delay: the force commanded last acts until t + dt).

Cost: one IPOPT solve per period (bench/bench_trajopt.py ``nmpc``: milliseconds to tens of ms on
the development machine); at the default 200 Hz that can exceed the period, so in real time run the
node at a lower ``control_rate`` (the reference and the NMPC follow it) with ``nmpc.latency`` set
(measured: 50 Hz and 12 ms swing up over topics in real time), or use ``nmpc_rti`` (the same
problem by real-time iteration, :mod:`cartpend_control.nmpc_rti`, well under a millisecond) or
``trajopt_swingup``.
In lockstep the simulator waits for the force and the loop is exact.  No rclpy.
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping, NamedTuple

import numpy as np

from cartpend_sim.model.params import PlantParams

from ..base import Param
from ..mpc.tracking import PROBLEM_PARAMS, TrackingMPC
from ..numerics.casadi_model import rk4_flow
from ..planning.plan import Reference

__all__ = ["NMPC", "SolveInfo"]

_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class SolveInfo(NamedTuple):
    """What the last IPOPT solve did."""

    status: str         # IPOPT return status
    iterations: int
    solve_time: float   # wall time, s
    cost: float         # optimal objective value


class NMPC(TrackingMPC):
    """Nonlinear MPC along the ``trajopt_swingup`` nominal, then about upright (module doc),
    solved by IPOPT to convergence every period.

    Attributes (besides :class:`TrackingMPC`'s)
    ----------
    last_solve : SolveInfo       of the last solve, with its wall time (None before the first)

    The reference is passed in (``reference=``, a planning Reference) as for every tracking MPC.
    """

    name = "nmpc"
    PARAMS = {
        **PROBLEM_PARAMS,
        "max_iter": Param(50, "", "IPOPT iteration limit per solve", kind="int", low=1),
        "tol": Param(1.0e-6, "", "IPOPT tolerance", low=0.0, low_open=True),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None, reference: Reference):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length,
                         reference=reference)
        import casadi as ca

        pr = self.params
        N, Q, R = self._N, self._Q, self._R
        xs, us = ca.SX.sym("x", 6), ca.SX.sym("u")
        design = ca.DM(self.model_constants)          # IPOPT's problem keeps the design model

        def f(x, u):
            return self._fk(x, u, design)

        flows = {length: ca.Function("flow", [xs, us], [rk4_flow(f, xs, us, length)])
                 for length in set(self.lengths.tolist())}
        X = ca.SX.sym("X", 6, N + 1)
        U = ca.SX.sym("U", N)
        S = ca.SX.sym("S", N)
        Xr = ca.SX.sym("Xr", 6, N + 1)      # parameters: reference states at the knots,
        Ur = ca.SX.sym("Ur", N)             # mean feed-forward per interval,
        Pt = ca.SX.sym("Pt", 6, 6)          # terminal cost-to-go
        Qd = ca.DM(Q)
        J = 0
        g = []
        for k in range(N):
            e = X[:, k] - Xr[:, k]
            w = self.lengths[k] / self.dt
            J += w * (ca.dot(e, ca.mtimes(Qd, e)) + R * (U[k] - Ur[k]) ** 2)
            g.append(X[:, k + 1] - flows[float(self.lengths[k])](X[:, k], U[k]))
        eN = X[:, N] - Xr[:, N]
        J += ca.dot(eN, ca.mtimes(Pt, eN))
        rail = math.isfinite(self.rail_half)
        if rail:
            J += pr["rail_penalty"] * ca.sum1(S)
            g += [X[0, 1:].T - S, X[0, 1:].T + S]
        w_all = ca.vertcat(ca.vec(X), U, S)
        p_all = ca.vertcat(ca.vec(Xr), Ur, ca.vec(Pt))
        self._nx = 6 * (N + 1)
        n_w = int(w_all.shape[0])
        self._lbx = np.full(n_w, -np.inf)
        self._ubx = np.full(n_w, np.inf)
        self._lbx[self._nx:self._nx + N] = -self.force_limit
        self._ubx[self._nx:self._nx + N] = self.force_limit
        self._lbx[self._nx + N:] = 0.0
        if not rail:
            self._ubx[self._nx + N:] = 0.0
        self._lbg = np.zeros(6 * N)
        self._ubg = np.zeros(6 * N)
        if rail:
            self._lbg = np.r_[self._lbg, np.full(N, -np.inf), np.full(N, -self.rail_half)]
            self._ubg = np.r_[self._ubg, np.full(N, self.rail_half), np.full(N, np.inf)]
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": int(pr["max_iter"]), "ipopt.tol": float(pr["tol"])}
        self._solver = ca.nlpsol("nmpc", "ipopt",
                                 {"x": w_all, "p": p_all, "f": J, "g": ca.vertcat(*g)}, opts)
        self.reset(0.0, np.zeros(6))
        self._t0 = None          # until reset() is called, the first call resets at its own t and x

    def _reset_solver(self) -> None:
        self._w = None
        self.last_solve: SolveInfo | None = None

    # -- the optimisation ----------------------------------------------
    def _initial_guess(self, x0: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> np.ndarray:
        N, nx = self._N, self._nx
        if self._w is None:          # the reference, from the measured state
            X = xr.T.copy()
            X[:, 0] = x0
            return np.r_[X.ravel(order="F"), np.clip(ur, -self.force_limit, self.force_limit),
                         np.zeros(N)]
        # the previous solution shifted by one period (knots move by dt along its prediction)
        X_prev = self._w[:nx].reshape(6, N + 1, order="F")
        U_prev = self._w[nx:nx + N]
        t_prev = np.r_[0.0, np.cumsum(self.lengths)]
        t_new = t_prev + self.dt
        X = np.stack([np.interp(t_new, t_prev, X_prev[i]) for i in range(6)])
        X[:, 0] = x0
        idx = np.clip(np.searchsorted(t_prev, t_new[:-1], side="right") - 1, 0, N - 1)
        return np.r_[X.ravel(order="F"), U_prev[idx], np.zeros(N)]

    def _solve(self, x0, xr, ur, P, s: float) -> float:
        N, nx = self._N, self._nx
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[:6] = ubx[:6] = x0
        w0 = self._initial_guess(x0, xr, ur)
        p = np.r_[xr.T.ravel(order="F"), ur, P.ravel(order="F")]
        started = time.perf_counter()
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        elapsed = time.perf_counter() - started
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        self.last_solve = SolveInfo(status, int(stats.get("iter_count", -1)), elapsed,
                                    float(sol["f"]))
        if status in _ACCEPTED:
            w = np.asarray(sol["x"], dtype=float).ravel()
            self._w = w
            self._failures_in_row = 0
            self.prediction = w[:nx].reshape(6, N + 1, order="F").T.copy()
            self.plan = w[nx:nx + N].copy()
            self._message = ""
            return float(self.plan[0])
        self.solver_failures += 1
        self._failures_in_row += 1
        if self._w is None or self._failures_in_row >= self.params["max_failures"]:
            self._w = None
            self._phase = "fault"
            self._message = (f"IPOPT: {status} ({self._failures_in_row} failed solve(s) in a row, "
                             f"nmpc.max_failures = {self.params['max_failures']}): 0 N")
            return 0.0
        self._message = (f"IPOPT: {status}: the previous solution's force for this period "
                         f"({self._failures_in_row} failed solve(s) in a row)")
        self._w = w0
        return float(w0[nx])
