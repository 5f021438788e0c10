r"""``nmpc``: nonlinear model predictive control of the swing-up and the balance, with the limits.

Reference: the swing-up nominal of ``trajopt_swingup`` (the same trajectory optimisation, configured
by the ``trajopt_swingup.*`` parameters and read from the same cache), sampled at the control period,
and its time-varying LQR (:mod:`cartpend_control.tvlqr`: stage weights Q, R and cost-to-go P_k);
after the nominal's end the reference is upright at rest and P the upright discrete LQR's.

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
symbols, :func:`cartpend_control.trajopt.casadi_model`) with the force held, by RK4 steps of at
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

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import PlantParams

from .base import Controller, Param, ParameterError
from .tvlqr import state_error

__all__ = ["MintimeReference", "NMPC", "PROBLEM_PARAMS", "SolveInfo", "TrackingMPC", "rk4_flow",
           "rk4_step"]

_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: s, the longest RK4 step of the prediction (the fastest upright mode of lab is 16.7 1/s:
#: h lambda = 0.21, well inside the stability and accuracy of RK4)
_RK4_STEP = 0.0125


class SolveInfo(NamedTuple):
    """What the last IPOPT solve did."""

    status: str         # IPOPT return status
    iterations: int
    solve_time: float   # wall time, s
    cost: float         # optimal objective value


def rk4_step(f, x, u, h):
    """One classical RK4 step of x' = f(x, u) over h with u held (CasADi expressions; h may be a
    symbol)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_flow(f, x, u, length: float):
    """CasADi expression of the state after ``length`` s from x under the force u held, by RK4
    steps of at most :data:`_RK4_STEP` (f: the model's ``state_derivative`` Function)."""
    steps = max(1, int(math.ceil(length / _RK4_STEP - 1e-9)))
    h = length / steps
    for _ in range(steps):
        x = rk4_step(f, x, u, h)
    return x


def _fzeros(*shape) -> np.ndarray:
    """A column-major array of zeros: an argument or result bound to a :class:`_Buffered` call."""
    return np.zeros(shape, order="F")


class _Buffered:
    """A CasADi Function called through its zero-copy buffer on numpy arrays (one per argument and
    result, column-major), so that a call costs microseconds."""

    def __init__(self, fn, args: list[np.ndarray], results: list[np.ndarray]):
        self.fn = fn
        self.buffer, self.call = fn.buffer()
        for i, a in enumerate(args):
            assert a.flags["F_CONTIGUOUS"] and a.size == fn.nnz_in(i), (fn.name(), i)
            self.buffer.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, r in enumerate(results):
            assert r.flags["F_CONTIGUOUS"] and r.size == fn.nnz_out(i), (fn.name(), i)
            self.buffer.set_res(i, memoryview(r.reshape(-1, order="F")))
        self._keep = (args, results)


#: the parameters of the problem, shared by ``nmpc`` (IPOPT) and ``nmpc_rti`` (real-time iteration)
PROBLEM_PARAMS = {
    "intervals": Param(10, "", "N, prediction intervals (the first is one control period)",
                       kind="int", low=2, high=200),
    "interval": Param(lambda p, dt: dt * max(1, round(0.025 / dt)), "s",
                      "length of intervals 2..N, a multiple of the control period (default: "
                      "the multiple nearest 25 ms)", low=0.0, low_open=True),
    "rail_margin": Param(0.05, "m", "rail kept free at each end by the prediction", low=0.0),
    "rail_penalty": Param(1.0e4, "1/m", "rho, exact L1 penalty on a predicted rail excess "
                          "(cost units per m)", low=0.0, low_open=True),
    "max_deviation": Param(1.0, "rad", "fault if an arm is further than this from the "
                           "reference: 0 N until reset", low=0.0, low_open=True),
    "max_failures": Param(5, "", "failed solves in a row after which the force is 0 "
                          "(phase fault) until a solve succeeds", kind="int", low=1),
    "latency": Param(0.0, "s", "time from a state's stamp to its force acting (the solve, "
                     "transport): the problem starts from the state predicted that far ahead "
                     "under the force already acting; 0 in lockstep; <= the control period (= "
                     "it: a loop with one period of transport delay)",
                     low=0.0),
    "reference": Param("trajopt", "", "the nominal tracked: trajopt (trajopt_swingup's, configured by "
                       "trajopt_swingup.*) or mintime (replan_swingup's minimum-time plan from hanging "
                       "at rest, configured by replan_swingup.*: force_fraction, rail_margin, cart_end, "
                       "...)", kind="str", choices=("trajopt", "mintime")),
}


class MintimeReference:
    """The minimum-time plan from hanging at rest of ``replan_swingup`` (its cached rest plan and
    TVLQR, :mod:`cartpend_control.replan`) with the interface of ``trajopt_swingup`` that
    :class:`TrackingMPC` uses: ``plan``, ``solution``, ``params`` (``q``, ``r``), ``reset``,
    ``status`` (phase ``balance`` when reset near upright, else ``swingup``)."""

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None):
        from .replan import ReplanSwingup

        self._init_from(ReplanSwingup(plant, {**params, "replan_swingup.tracker": "tvlqr"}, dt=dt,
                                      force_limit=force_limit, rail_length=rail_length))

    @classmethod
    def of(cls, source) -> "MintimeReference":
        """The rest plan of an existing ``ReplanSwingup`` (its own tracker's reference)."""
        self = cls.__new__(cls)
        self._init_from(source)
        return self

    def _init_from(self, source) -> None:
        self.source = source
        self.params = self.source.params
        self.solution = self.source.rest_solution
        self.plan = self.source.rest_plan
        self.loaded_from_cache = self.source.loaded_from_cache
        self.x_final = self.solution.x[-1].copy()
        self._phase, self._message = "swingup", ""

    def reset(self, t0: float, x0: np.ndarray) -> None:
        e_up = state_error(np.asarray(x0, dtype=float), self.x_final)
        if np.all(np.abs(e_up[1:3]) < 0.2) and np.all(np.abs(e_up[3:]) < 0.5):
            self._phase, self._message = "balance", "started near upright: balancing"
            return
        self._phase, self._message = "swingup", ""
        e0 = state_error(x0, self.plan.x[0])
        if np.max(np.abs(e0)) > 0.05:
            self._message = (f"x0 differs from the minimum-time plan's start (hanging at rest) by up "
                             f"to {np.max(np.abs(e0)):.3g} (m, rad, m/s, rad/s)")

    def status(self):
        from .base import ControllerStatus
        return ControllerStatus("replan_swingup", self._phase, 0.0, False, self._message)


class TrackingMPC(Controller):
    """What ``nmpc`` and ``nmpc_rti`` share: the reference (the ``trajopt_swingup`` nominal and its
    TVLQR, then upright), the horizon's grid, the phases, the deviation fault and the latency
    prediction.  Subclasses implement ``_solve(x0, xr, ur, P, s)`` (the force for this period).

    Attributes
    ----------
    reference : TrajoptSwingup   the nominal, its TVLQR (``reference.plan``) and its cache state
    lengths : (N,)               interval lengths, s (lengths[0] = dt)
    solver_failures : int        solves not accepted since construction
    prediction : (N + 1, 6)      the last predicted states
    plan : (N,)                  the last optimal forces, N
    """

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None, reference=None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        import casadi as ca

        from .trajopt import TrajoptSwingup, casadi_model

        pr = self.params
        ratio = pr["interval"] / self.dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ParameterError(f"{self.name}.interval must be a multiple of the control period "
                                 f"{self.dt:g} s, got {pr['interval']:g} s")
        self._stride = int(round(ratio))
        if not pr["latency"] <= self.dt * (1.0 + 1e-9):
            raise ParameterError(
                f"{self.name}.latency ({pr['latency']:g} s) must be <= the control period "
                f"{self.dt:g} s: the prediction assumes that the force of the last period acts "
                "until t + latency; lower control_rate")
        self.rail_half = math.inf
        if self.rail_length is not None:
            self.rail_half = 0.5 * self.rail_length - pr["rail_margin"]
            if not self.rail_half > 0:
                raise ParameterError(f"{self.name}.rail_margin ({pr['rail_margin']:g} m) must be "
                                     f"< rail_length / 2 = {0.5 * self.rail_length:g} m")
        if reference is None:       # else a reference object given (replan_swingup's own plan)
            source = MintimeReference if pr["reference"] == "mintime" else TrajoptSwingup
            reference = source(plant, params, dt=self.dt, force_limit=self.force_limit,
                               rail_length=self.rail_length)
        self.reference = reference
        ref = self.reference
        self._Q = np.diag(ref.params["q"])
        self._R = float(ref.params["r"])
        N = int(pr["intervals"])
        self._N = N
        self.lengths = np.r_[self.dt, np.full(N - 1, pr["interval"])]
        #: reference step of each knot, relative to the current step
        self._offsets = np.r_[0, 1 + self._stride * np.arange(N)]
        self._spans = np.diff(self._offsets).astype(float)
        # the reference (with one period of padding past the end: upright, zero force, P_final)
        plan = ref.plan
        n = plan.n_steps
        pad = int(self._offsets[-1]) + 1
        self._x_ref = np.vstack([plan.x, np.repeat(plan.x[-1:], pad, axis=0)])
        self._u_ref = np.r_[plan.u, np.zeros(pad + 1)]
        self._u_cum = np.r_[0.0, np.cumsum(self._u_ref)]
        self._P_ref = np.concatenate([plan.P, np.repeat(plan.P[-1:], pad, axis=0)])
        self._n_steps = n
        self._target_energy = float(dyn.total_energy(plant, plan.x[-1]))
        #: the prediction model's twelve lumped constants (equations.constants order): the design
        #: plant's; ``set_model`` replaces them (an identified plant) where a subclass passes them
        #: at run time; ``self._fk`` is the model with the constants as its last argument
        self.model_constants = np.array(plant.lumped, dtype=float)
        self._ks = ca.SX.sym("k", 12)
        self._fk = casadi_model(plant, self._ks)["state_derivative"]
        #: s, the latency the problem starts at (``latency``; ``set_latency`` changes it)
        self.latency = float(pr["latency"])
        self._latency_flow = None
        longest = self.dt if self._variable_latency() else self.latency
        if longest > 0:
            # RK4 steps of at most _RK4_STEP over the longest latency, the length an argument
            xs, us, ls = ca.SX.sym("x", 6), ca.SX.sym("u"), ca.SX.sym("latency")
            steps = max(1, int(math.ceil(longest / _RK4_STEP - 1e-9)))
            xe = xs
            for _ in range(steps):
                xe = rk4_step(lambda x, u: self._fk(x, u, self._ks), xe, us, ls / steps)
            F = _fzeros
            self._lat_io = [F(6), F(1), F(12), F(1)]
            self._lat_x = F(6)
            self._latency_flow = _Buffered(ca.Function("latency_flow", [xs, us, self._ks, ls], [xe]),
                                           self._lat_io, [self._lat_x])
        self.solver_failures = 0

    def _variable_latency(self) -> bool:
        """Can ``set_latency`` change the latency at run time (an identified delay)?"""
        return False

    def set_latency(self, latency: float) -> None:
        """Start the problem ``latency`` s after the state's stamp from now on (0 to one period)."""
        L = float(latency)
        if not 0.0 <= L <= self.dt * (1.0 + 1e-9):
            raise ValueError(f"{self.name}: latency must be in [0, {self.dt:g}] s, got {latency!r}")
        if L > 0 and self._latency_flow is None:
            raise ValueError(f"{self.name}: built without a latency prediction (latency 0)")
        self.latency = L

    # -- the interface -------------------------------------------------
    def reset(self, t0: float, x0: np.ndarray) -> None:
        self.reference.reset(t0, x0)
        self._t0 = float(t0)
        self._u_acting = 0.0
        self._failures_in_row = 0
        self.prediction = None
        self.plan = None
        self._saturated = False
        self._phase = self.reference.status().phase
        self._message = self.reference.status().message
        self._balancing = self._phase == "balance"
        self._latched = False
        self._reset_solver()

    def _reset_solver(self) -> None:
        """Forget the warm start (subclasses)."""

    def _observe(self, t: float, x: np.ndarray) -> None:
        """The measured state at t, before the force of this period (subclasses: identification)."""

    def reference_at(self, j: int, frac: float = 0.0):
        """(x*, u*, P) of the problem at reference step j (+ frac of a step, 0 <= frac < 1: a state
        off the control grid): knot states (N + 1, 6), interval forces (N,), terminal cost (6, 6),
        linear in time between the steps; past the nominal's end, upright at rest."""
        if self._balancing:
            j, frac = self._n_steps, 0.0
        j = min(max(int(j), 0), self._n_steps)
        idx = j + self._offsets
        xr = self._x_ref[idx]
        ur = (self._u_cum[idx[1:]] - self._u_cum[idx[:-1]]) / self._spans
        P = self._P_ref[idx[-1]]
        if frac > 0.0 and j < self._n_steps:
            # compared with the nearest step's reference, a state up to dt / 2 out of time with it
            # is a tracking error that the swing-up's large gains turn into force chatter
            xr = xr + frac * (self._x_ref[idx + 1] - xr)
            ur = ur + frac * ((self._u_cum[idx[1:] + 1] - self._u_cum[idx[:-1] + 1]) / self._spans - ur)
            P = P + frac * (self._P_ref[idx[-1] + 1] - P)
        return xr, ur, P

    def _control(self, t: float, x: np.ndarray) -> float:
        if self._t0 is None:
            self.reset(t, x)
        self._energy_error_at(x, self._target_energy)
        if self._latched:
            self._u_acting = 0.0
            return 0.0
        self._observe(t, x)
        latency = self.latency
        if latency > 0:
            # the force computed now acts from t + latency: start from the state predicted there,
            # under the force acting until then
            xs, us, ks, ls = self._lat_io
            xs[:], us[0], ks[:], ls[0] = x, self._u_acting, self.model_constants, latency
            self._latency_flow.call()
            x = self._lat_x.copy()
            if not np.all(np.isfinite(x)):
                raise FloatingPointError(f"{self.name}: the latency prediction is not finite")
        s = (t + latency - self._t0) / self.dt           # time in control periods
        j = int(math.floor(s + 1e-9))
        frac = s - j
        if frac < 1e-6 or frac > 1.0 - 1e-6:             # on the grid (offline, lockstep)
            j, frac = int(round(s)), 0.0
            s = float(j)
        if j >= self._n_steps:
            self._balancing = True
        xr, ur, P = self.reference_at(j, frac)
        e = state_error(x, xr[0])
        lim = self.params["max_deviation"]
        if np.max(np.abs(e[1:3])) > lim:
            where = "upright" if self._balancing else "the reference"
            self._phase, self._latched = "fault", True
            self._message = (f"arm {np.max(np.abs(e[1:3])):.3g} rad from {where}, beyond "
                             f"{self.name}.max_deviation = {lim:g} rad at t = "
                             f"{t - self._t0:.3f} s; zero force until reset")
            self._u_acting = 0.0
            return 0.0
        self._phase = "balance" if self._balancing else "swingup"
        self._u_acting = self._solve(xr[0] + e, xr, ur, P, s)
        return self._u_acting

    def _solve(self, x0, xr, ur, P, s: float) -> float:
        """The force for this period from x0 (unwrapped to the reference), the reference
        (``reference_at``) and the time s in control periods since reset (an integer on the
        grid)."""
        raise NotImplementedError


class NMPC(TrackingMPC):
    """Nonlinear MPC along the ``trajopt_swingup`` nominal, then about upright (module doc),
    solved by IPOPT to convergence every period.

    Attributes (besides :class:`TrackingMPC`'s)
    ----------
    last_solve : SolveInfo       of the last solve, with its wall time (None before the first)

    Raises
    ------
    TrajectoryOptimizationError
        If the nominal cannot be solved (no fallback), as ``trajopt_swingup``.
    """

    name = "nmpc"
    PARAMS = {
        **PROBLEM_PARAMS,
        "max_iter": Param(50, "", "IPOPT iteration limit per solve", kind="int", low=1),
        "tol": Param(1.0e-6, "", "IPOPT tolerance", low=0.0, low_open=True),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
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
