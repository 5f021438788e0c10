r"""What the tracking MPCs (``nmpc``, ``nmpc_rti``) share: the problem, its reference and its grid.

The optimal control problem (``docs/swingup.md`` has the derivation and the figures), from the measured
state x at reference step j::

    min   sum_k  w_k ((x_k - x*_k)' Q (x_k - x*_k) + R (u_k - u*_k)^2)  +  e_N' P_{j+n_N} e_N
          + rho sum_k s_k
    s.t.  x_0 = x,   x_{k+1} = Phi_k(x_k, u_k)               (the nonlinear model)
          |u_k| <= force_limit
          |q1_k| <= rail_length / 2 - rail_margin + s_k,   s_k >= 0      (k >= 1)

on N intervals: the first is the control period dt (its force u_0 is the one applied, held for dt),
the other N - 1 are ``interval`` long; x*_k is the reference at the interval's start, u*_k the mean
feed-forward over it, e_N = x_N - x*_N, and ``w_k = length_k / dt`` makes the stage cost the TVLQR's
per-period cost whatever the interval lengths, so that the terminal weight, the TVLQR cost-to-go P at
the horizon's end, is the cost of the rest of the swing-up.  ``Phi_k`` integrates the project model
(:func:`cartpend_control.numerics.casadi_model.casadi_model`) with the force held, by RK4 steps of at
most 12.5 ms.  The reference is a plan as data (:class:`cartpend_control.planning.plan.Reference`:
the nominal at the control period with its TVLQR cost-to-go, then upright at rest with the upright
LQR's P); the registry passes ``trajopt_swingup``'s or ``replan_swingup``'s rest plan.

:class:`TrackingMPC` holds the reference, the horizon's grid, the phases (``swingup`` while the
reference moves, ``balance`` after it or when reset near upright, ``fault``), the deviation fault
(an arm further than ``max_deviation`` from the reference: 0 N, latched until ``reset``) and the
latency prediction: with ``latency`` > 0 the problem starts from the state predicted that far ahead
under the force already acting (at most one control period: equal to it, it compensates one period
of transport delay).  The solvers are its subclasses: ``nmpc`` (IPOPT to convergence every period)
and ``nmpc_rti`` (one real-time SQP iteration).  No rclpy.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import state_error
from cartpend_sim.model.params import PlantParams

from ..base import Controller, Param, ParameterError
from ..numerics.casadi_model import RK4_STEP, casadi_model, rk4_flow
from ..numerics.codegen import Buffered, fzeros
from ..planning.plan import Reference

__all__ = ["PROBLEM_PARAMS", "TrackingMPC"]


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


class TrackingMPC(Controller):
    """What ``nmpc`` and ``nmpc_rti`` share (module doc).  Subclasses implement
    ``_solve(x0, xr, ur, P, s)`` (the force for this period).

    Parameters (besides :class:`~cartpend_control.base.Controller`'s)
    ----------
    reference : Reference        the plan tracked (the registry passes ``trajopt_swingup``'s or
                                 ``replan_swingup``'s, per the ``reference`` parameter)

    Attributes
    ----------
    reference : Reference        the nominal, its TVLQR (``reference.plan``) and its cache state
    lengths : (N,)               interval lengths, s (lengths[0] = dt)
    solver_failures : int        solves not accepted since construction
    prediction : (N + 1, 6)      the last predicted states
    plan : (N,)                  the last optimal forces, N
    """

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None, reference: Reference):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        import casadi as ca

        if not isinstance(reference, Reference):
            raise TypeError(f"{self.name}: reference must be a planning Reference, got "
                            f"{type(reference).__name__}")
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
        self.reference = reference
        self._Q = np.asarray(reference.Q, dtype=float)
        self._R = float(reference.R)
        N = int(pr["intervals"])
        self._N = N
        self.lengths = np.r_[self.dt, np.full(N - 1, pr["interval"])]
        #: reference step of each knot, relative to the current step
        self._offsets = np.r_[0, 1 + self._stride * np.arange(N)]
        self._spans = np.diff(self._offsets).astype(float)
        # the reference (with one period of padding past the end: upright, zero force, P_final)
        plan = reference.plan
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
            steps = max(1, int(math.ceil(longest / RK4_STEP - 1e-9)))
            xe = rk4_flow(lambda x, u: self._fk(x, u, self._ks), xs, us, ls, steps=steps)
            F = fzeros
            self._lat_io = [F(6), F(1), F(12), F(1)]
            self._lat_x = F(6)
            self._latency_flow = Buffered(ca.Function("latency_flow", [xs, us, self._ks, ls], [xe]),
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
        self._t0 = float(t0)
        self._u_acting = 0.0
        self._failures_in_row = 0
        self.prediction = None
        self.plan = None
        self._saturated = False
        x0 = np.asarray(x0, dtype=float)
        e_up = state_error(x0, self.reference.x_final)
        if np.all(np.abs(e_up[1:3]) < 0.2) and np.all(np.abs(e_up[3:]) < 0.5):
            self._phase, self._message = "balance", "started near upright: balancing"
        else:
            self._phase, self._message = "swingup", ""
            e0 = np.max(np.abs(state_error(x0, self.reference.plan.x[0])))
            if e0 > 0.05:
                self._message = (f"x0 differs from the reference's start by up to {e0:.3g} "
                                 "(m, rad, m/s, rad/s)")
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
