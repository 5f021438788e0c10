r"""``replan_swingup``: a swing-up that plans from the state the plant is in, and re-plans.

What it does (docs/swingup.md has the figures)
-----------------------------------------------
* From hanging at rest it follows the minimum-time swing-up of
  :mod:`cartpend_control.planning.mintime` under the headroom ``force_fraction`` x force_limit and
  ``rail_margin`` (solved over every upright end and several guesses, cached on disk:
  :meth:`cartpend_control.planning.references.Replanner.rest_reference`), tracked by ``nmpc_rti``
  along it (``tracker: nmpc_rti``, the default: the MPC predicts with the plant's lumped constants
  and the loop's delay identified during the swing-up, ``identify``), which then balances; or
  (``tracker: tvlqr``) by the time-varying LQR of :mod:`cartpend_control.design.tvlqr`, then the
  upright discrete LQR (its terminal cost).  The registry builds the planner and the tracker and
  passes them in.
* From any other state (a reset mid-swing, a restarted controller, a push, a state gap) it
  plans a minimum-time swing-up from where the plant will be: the plan is requested at t_r
  from the state x(t_r) predicted ``planning_latency`` ahead with the nominal model under
  the hold law, solved off the control path (:class:`cartpend_control.planning.worker.PlanWorker`:
  a thread offline, a process in real time), and adopted at
  t_a = t_r + planning_latency (rounded up to the control grid), time-indexed from t_a.
  Meanwhile the *hold* acts (``hold_law``): offline, a cart-centring PD within ``hold_force`` x
  force_limit (the arms swing freely) while the first plan is awaited, and after a failed plan a
  discrete LQR about hanging at rest within the same bound, which takes energy out of the arms;
  in real time always the damping LQR, so that the state a plan starts from is predicted better
  however long the solve takes.  Both keep the cart off the rail ends.  Should the hold bring
  the plant within ``rest_entry`` of hanging at rest before a plan is ready, the cached rest plan
  starts at once.  In real time the first plan is planned ``planning_latency_rt`` ahead, the
  worker stops trying once its plan could only be late, and a plan ready more than ``late_drop``
  after its adoption time is dropped and re-planned for 1.5 x the time the planner took.
* If the state is in the upright LQR's catch region (predicted: the saturated discrete
  closed loop on the nominal model, ``catch_horizon`` s, ends upright within the rail) it
  catches and balances at once, without a plan.
* A tracking error larger than ``replan_deviation`` (an arm further from the plan), or an
  arm further than ``balance_exit`` from upright while balancing, starts a re-plan from the
  current state (or a catch); a plan that fails is retried from the state at that time.
  Nothing latches except the unsafe: the cart at a rail end stop (|q1| >= rail_length / 2):
  phase ``fault``, 0 N until ``reset``, and the message says so.  Non-finite states are
  refused by :meth:`Controller.__call__` (ValueError) as for every controller.

Determinism.  Offline simulation, tests and lockstep runs must not depend on the wall clock,
so the adoption time is a function of controller time only.  By default (``set_realtime(False)``)
a call at t >= t_a waits for the worker if the plan is not ready: the closed loop is exactly
reproducible.  With ``set_realtime(True)`` (the controller node in real time) the call never
waits: until the plan is ready the hold continues, and a late plan is adopted when it arrives,
indexed from t_a (the steps already past are skipped).

Phases: ``swingup`` (holding for a plan, or tracking one), ``catch`` (balancing, not yet within
0.1 rad of upright), ``balance``, ``fault`` (the rail only).  No rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model import linearize as lin
from cartpend_sim.model.angles import UPRIGHT, state_error, wrap_angle
from cartpend_sim.model.fast import FastPlant
from cartpend_sim.model.params import PlantParams

from ..base import Controller, Param, ParameterError, rail_danger
from ..design.lti import c2d_zoh, dlqr, upright_dlqr
from ..design.tvlqr import TVLQRPlan
from ..planning.plan import SwingupSolution, TrajectoryOptimizationError
from ..planning.references import Replanner
from ..planning.worker import PlanWorker

__all__ = ["ReplanSwingup", "PlanRecord"]

#: rad, rad/s: a predicted catch must end with both arm errors / rates below these
_CATCH_ANGLE, _CATCH_RATE = 0.05, 0.3
#: rad: "balance" rather than "catch" once both arms are this close to upright
_BALANCED = 0.1


@dataclass(frozen=True)
class PlanRecord:
    """One planning request and its outcome (``ReplanSwingup.plans``)."""

    requested: float        # controller time of the request, s
    adopt_at: float         # t_a, s
    x_start: np.ndarray     # the predicted state at t_a the plan starts from
    duration: float         # plan T, s (nan: failed)
    solve_time: float       # wall time of the solve and the TVLQR design, s
    adopted: float          # controller time of the adoption, s (nan: dropped or failed)
    status: str             # "ok", or the reason it failed


def _default_q(plant, dt):
    return [500.0, 3000.0, 3000.0, 10.0, 1.0, 1.0]


def _default_r(plant, dt):
    return 1.0 / (3.9 * plant.mass.M) ** 2


def _hold_kp(plant, dt):
    # cart centring PD on the whole mass M: natural frequency 2 rad/s, damping ratio 1
    return 4.0 * plant.mass.M


def _hold_kd(plant, dt):
    return max(4.0 * plant.mass.M - plant.cart_friction, 0.0)


def _hold_q(plant, dt):
    # the hanging LQR of the damping hold: the arm rates weigh most (what is to be removed), the
    # cart position enough to keep it near the centre; tuned on lab (docs/realtime.md, "Recovery")
    return [10.0, 50.0, 50.0, 1.0, 5.0, 5.0]


def _hold_r(plant, dt):
    # force scale 1.4 M g (20 N on lab, half its force limit)
    return 1.0 / (1.4 * plant.mass.M * max(plant.gravity, 1e-9)) ** 2


class ReplanSwingup(Controller):
    """Minimum-time swing-up from any state, re-planned on a tracking error (module doc).

    Parameters (besides :class:`~cartpend_control.base.Controller`'s)
    ----------
    replanner : Replanner             the planning for these settings (rest plan, re-plans)
    tracker : NMPCRTI or None         the MPC along the rest plan (``tracker: nmpc_rti``)

    Attributes
    ----------
    replanner : Replanner             its planning; ``worker``: the PlanWorker that runs re-plans
    rest_solution : SwingupSolution   the cached plan from hanging at rest
    rest_plan : TVLQRPlan             its TVLQR at dt
    plan : TVLQRPlan or None          the plan being tracked
    solution : SwingupSolution|None   its collocation solution
    plans : list[PlanRecord]          every planning request since construction
    loaded_from_cache : bool          the rest plan came from the cache
    """

    name = "replan_swingup"
    PARAMS = {
        "force_fraction": Param(0.8, "", "plans use at most this fraction of force_limit",
                                low=0.0, low_open=True, high=1.0),
        "rail_margin": Param(0.1, "m", "rail kept free at each end by the plans", low=0.0),
        "cart_end": Param("free", "", "where plans end the cart: centre (q1 = 0) or free "
                          "(anywhere on the usable rail)", kind="str", choices=("centre", "free")),
        "end_margin": Param(0.2, "m", "with cart_end free: the plan's end keeps the cart this "
                            "far from the rail ends (room to balance)", low=0.0),
        "elbow_turns": Param(True, "", "plans may end with the elbow a whole turn round",
                             kind="bool"),
        "intervals": Param(40, "", "collocation intervals of a plan", kind="int", low=8, high=400),
        "replan_intervals": Param(40, "", "collocation intervals of a re-plan", kind="int",
                                  low=8, high=400),
        "replan_max_iter": Param(100, "", "IPOPT iterations per re-plan try", kind="int", low=1),
        "rail_guard": Param(0.05, "m", "tracking or balancing with the cart closer than this to "
                            "a rail end, or too fast to stop 1 cm before it: re-plan (the hold "
                            "brakes)", low=0.0),
        "effort_weight": Param(0.01, "s", "weight of int (u / force_limit)^2 dt in the "
                               "minimum-time objective", low=0.0),
        "max_time": Param(4.0, "s", "longest plan", low=0.1, low_open=True),
        "planning_latency": Param(0.3, "s", "controller time from a plan request to its "
                                  "adoption; the plan starts from the state predicted there",
                                  low=0.0),
        "replan_deviation": Param(0.6, "rad", "re-plan when an arm is further than this from "
                                  "the plan", low=0.0, low_open=True),
        "balance_exit": Param(0.6, "rad", "re-plan when balancing and an arm is further than "
                              "this from upright", low=0.0, low_open=True),
        "catch_horizon": Param(1.5, "s", "simulated time of the predicted catch test (0: off)",
                               low=0.0),
        "hold_force": Param(0.5, "", "the hold uses at most this fraction of force_limit",
                            low=0.0, high=1.0),
        "hold_law": Param("auto", "", "the hold while a plan is pending: damp (the discrete LQR about "
                          "hanging at rest, within hold_force: the arms calm down, so the state a plan "
                          "starts from is predicted well however long the solve), centre (a cart-"
                          "centring PD; the arms swing freely), or auto (damp in real time; offline, "
                          "centre while the first plan after a disturbance is awaited, damp once a "
                          "plan failed)",
                          kind="str", choices=("auto", "damp", "centre")),
        "hold_q": Param(_hold_q, "", "damping hold: LQR state weights diag(Q) about hanging, SI units",
                        kind="vector", length=6, low=0.0),
        "hold_r": Param(_hold_r, "1/N^2", "damping hold: LQR force weight R", low=0.0, low_open=True),
        "rest_entry": Param([0.03, 0.05, 0.1, 0.2], "m, rad, m/s, rad/s", "a state within these of hanging "
                            "at rest (|q1|, each arm angle, |q1'|, each arm rate) starts the cached rest "
                            "plan at once (also while a plan is pending)", kind="vector", length=4, low=0.0),
        "planning_latency_max": Param(1.5, "s", "in real time, the longest latency a re-plan is "
                                      "planned for (1.5 x the last solve time, at least "
                                      "planning_latency)", low=0.0),
        "planning_latency_rt": Param(1.0, "s", "in real time, the latency a re-plan is planned for "
                                     "before the planner has shown a solve time (the first after "
                                     "start-up)", low=0.0),
        "late_drop": Param(0.05, "s", "in real time, a plan ready more than this after its adoption time "
                           "is dropped (its start is stale) and re-planned with the latency the planner "
                           "has shown", low=0.0),
        "hold_kp": Param(_hold_kp, "N/m", "cart-centring gain of the hold", low=0.0),
        "hold_kd": Param(_hold_kd, "N s/m", "cart damping of the hold", low=0.0),
        "q": Param(_default_q, "", "TVLQR / upright LQR state weights diag(Q), SI units",
                   kind="vector", length=6, low=0.0),
        "r": Param(_default_r, "1/N^2", "TVLQR / upright LQR force weight R",
                   low=0.0, low_open=True),
        "rest_rollouts": Param(4, "", "bang-bang rollout guesses for the rest plan's elbow-turn "
                               "search (0: only q3 -> 0)", kind="int", low=0, high=20),
        "plan_tries": Param(1, "", "a re-plan keeps the shortest of the first this many "
                            "converged (end, guess) tries", kind="int", low=1, high=12),
        "cache": Param(True, "", "load/store the rest plan in the cache directory", kind="bool"),
        "tracker": Param("nmpc_rti", "", "what tracks the rest plan (from hanging at rest): nmpc_rti "
                         "(the real-time-iteration MPC along it, configured by nmpc_rti.*) or tvlqr "
                         "(the time-varying LQR); re-plans are tracked by the TVLQR",
                         kind="str", choices=("nmpc_rti", "tvlqr")),
        "identify": Param(True, "", "tracker nmpc_rti: identify the plant's lumped constants during "
                          "the swing-up and predict with them (sets nmpc_rti.identify)", kind="bool"),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None, replanner: Replanner,
                 tracker: Controller | None = None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        p = self.params
        self.rail_half = math.inf if self.rail_length is None else 0.5 * self.rail_length
        if self.rail_length is not None and not p["rail_margin"] < self.rail_half:
            raise ParameterError(f"{self.name}.rail_margin ({p['rail_margin']:g} m) must be < "
                                 f"rail_length / 2 = {self.rail_half:g} m")
        if not isinstance(replanner, Replanner):
            raise TypeError(f"{self.name}: replanner must be a planning Replanner, got "
                            f"{type(replanner).__name__}")
        if (p["tracker"] == "nmpc_rti") != (tracker is not None):
            raise TypeError(f"{self.name}: tracker {p['tracker']!r} needs "
                            f"{'the nmpc_rti tracker (the registry builds it)' if tracker is None else 'no tracker'}")
        self.replanner = replanner
        self.worker = PlanWorker(replanner)
        self._Q = np.diag(p["q"])
        self._R = np.array([[p["r"]]])
        self.K_up, _, _ = upright_dlqr(plant, self.dt, self._Q, self._R)
        Ad, Bd = c2d_zoh(*lin.linearize(plant, np.zeros(6)), self.dt)
        self.K_hold = np.asarray(dlqr(Ad, Bd, np.diag(p["hold_q"]), np.array([[p["hold_r"]]]))[0],
                                 dtype=float).reshape(6)
        self._n_latency = int(math.ceil(p["planning_latency"] / self.dt - 1e-9))
        self._target_energy = float(dyn.total_energy(plant, np.array(UPRIGHT)))
        self._fast = FastPlant(plant)
        rest = replanner.rest_reference()
        self.rest_solution = rest.solution
        self.rest_plan = rest.plan
        self.loaded_from_cache = rest.loaded_from_cache
        #: the MPC along the rest plan (tracker nmpc_rti), None with the TVLQR
        self.tracker = tracker
        self._realtime = False
        self._solve_wall = None
        self.plans: list[PlanRecord] = []
        self._t0 = None
        self._reset_state()

    # -- the hook for the node -------------------------------------------------------------
    def set_realtime(self, flag: bool, priority: int = 0) -> None:
        """True: never wait for the planner (adopt a plan when it is ready); False (default):
        a call at the adoption time waits for the plan (deterministic closed loop).

        In real time the planner runs in a worker *process* (:class:`~cartpend_control.planning.
        worker.PlanWorker`, started and warmed up here, at the SCHED_FIFO ``priority`` the node
        gives, below its control path); offline the worker is a thread (same results, tested).
        """
        self._realtime = bool(flag)
        why = self.worker.set_realtime(flag, priority)
        if why:
            self._message = why

    # -- planning ----------------------------------------------------------------------------
    def _request(self, k: int, x: np.ndarray, why: str) -> None:
        """Request a plan at step k from state x; hold until step k + n_latency."""
        n_lat = self._n_latency
        if self._realtime and self._solve_wall is None:
            n_lat = max(n_lat, int(math.ceil(self.params["planning_latency_rt"] / self.dt - 1e-9)))
        elif self._realtime:
            # in real time, plan for the latency the worker has shown (1.5 x its last solve), up to
            # planning_latency_max: further ahead the prediction of swinging arms is worth little (the
            # damping hold and rest_entry take over), and predicting costs the state path time
            n_lat = max(n_lat, min(int(math.ceil(1.5 * self._solve_wall / self.dt)),
                                   int(math.ceil(self.params["planning_latency_max"] / self.dt - 1e-9))))
        if self._realtime and self.params["hold_law"] == "auto":
            # in real time the plan takes long enough for the arms' swing to matter: damp it from
            # the start (measured in an emulation of real-time plans from 24 restart and random
            # states: 17/24 upright within 5 s with the centring hold first, 21/24 with damping)
            self._damping = True
        x_start = self._predict_hold(x, n_lat)
        # in real time the worker stops trying once the plan could only be late (it would be dropped)
        budget = n_lat * self.dt + self.params["late_drop"] if self._realtime else None
        self._future = self.worker.submit(x_start, budget)
        self._k_request, self._k_adopt, self._x_start = k, k + n_lat, x_start
        self._mode = "hold"
        self._why = why

    def _predict_hold(self, x: np.ndarray, n: int) -> np.ndarray:
        """x after n control periods of the hold law on the nominal model (RK4, 2 steps/period)."""
        x = np.array(x, dtype=float)
        h = 0.5 * self.dt
        for _ in range(n):
            u = self._hold_force(x)
            for _ in range(2):
                x = self._step(x, u, h)
        return x

    def _step(self, x, u, h):
        return self._fast.step(x, u, h)

    def _hold_force(self, x: np.ndarray) -> float:
        """The hold law (``hold_law``: the damping LQR about hanging, or the cart-centring PD)
        within hold_force x force_limit; full force against a cart that
        would otherwise not stop 2 cm before a rail end (deceleration taken as 0.6 force_limit
        / M: the arms' reaction takes part of the force)."""
        p = self.params
        damp = p["hold_law"] == "damp" or (p["hold_law"] == "auto" and self._damping)
        if damp:
            # arms already calm (within twice rest_entry) and only the cart away from the centre: the
            # gentle centring PD, not the LQR's hard cart action, which swings the arms up again (seen:
            # from q1 = 0.43 m with the arms hanging still, the LQR ran the cart into the far rail guard)
            damp = not self._arms_calm(x, 2.0)
        if damp:
            K = self.K_hold
            u = -(K[0] * x[0] + K[1] * wrap_angle(x[1]) + K[2] * wrap_angle(x[2])
                  + K[3] * x[3] + K[4] * x[4] + K[5] * x[5])
        else:
            u = -p["hold_kp"] * x[0] - p["hold_kd"] * x[3]
        lim = p["hold_force"] * self.force_limit
        u = min(max(u, -lim), lim)
        if math.isfinite(self.rail_half) and x[0] * x[3] > 0.0:
            room = self.rail_half - abs(x[0]) - 0.02
            a = 0.6 * self.force_limit / self.plant.mass.M
            if x[3] * x[3] >= 2.0 * a * max(room, 0.0):
                u = -math.copysign(self.force_limit, x[3])
        return u

    def predicted_catch(self, x: np.ndarray) -> bool:
        """Does the upright discrete LQR (cart set point 0), saturated, sampled at dt, caught on
        the nominal model from x for ``catch_horizon`` s, end upright and still within the rail?"""
        steps = int(round(self.params["catch_horizon"] / self.dt))
        e = state_error(x, np.array(UPRIGHT))
        if steps == 0:
            return bool(np.all(np.abs(e[1:3]) < 0.2) and np.all(np.abs(e[4:]) < 0.5))
        if np.max(np.abs(e[1:3])) > 1.0:
            return False
        xs = np.array(x, dtype=float)
        K = self.K_up[0]
        h = 0.5 * self.dt
        edge = self.rail_half - 0.02
        for _ in range(steps):
            e = state_error(xs, np.array(UPRIGHT))
            u = min(max(-float(K @ e), -self.force_limit), self.force_limit)
            for _ in range(2):
                xs = self._step(xs, u, h)
            if not np.all(np.isfinite(xs)) or abs(xs[0]) > edge or np.max(np.abs(e[1:3])) > 1.5:
                return False
        e = state_error(xs, np.array(UPRIGHT))
        return bool(np.all(np.abs(e[1:3]) < _CATCH_ANGLE) and np.all(np.abs(e[4:]) < _CATCH_RATE))

    # -- the interface ---------------------------------------------------------------------
    def _reset_state(self):
        self._mode = "hold"
        self._future = None
        self._k_request = self._k_adopt = 0
        self._x_start = None
        self._why = ""
        self.plan = None
        self.solution = None
        self._k_plan = 0
        self._x_final = np.array(UPRIGHT)
        self._K_final = self.K_up
        self._phase = "swingup"
        self._message = ""
        self._damping = False        # hold_law auto: a plan came too late or failed since the last adoption
        self._mpc_on = False         # the tracker (nmpc_rti) tracks the rest plan
        self._mpc_fresh = False      # ... and must be reset at its first call

    def reset(self, t0: float, x0: np.ndarray) -> None:
        x0 = np.asarray(x0, dtype=float)
        self._t0 = float(t0)
        self._reset_state()
        self._start(0, x0, "reset")

    def _start(self, k: int, x: np.ndarray, why: str) -> None:
        """Choose what to do from state x at step k: catch, the rest plan, or a new plan."""
        if self.predicted_catch(x):
            self._mode = "balance"
            self._x_final = np.array(UPRIGHT)
            self._K_final = self.K_up
            self._message = f"{why}: in the upright catch region: balancing"
            return
        if self._at_rest(x):
            self._adopt(k, self.rest_solution, self.rest_plan)
            self._message = f"{why}: at rest hanging: the cached minimum-time plan " \
                            f"({self.rest_solution.duration:.3f} s)"
            return
        self._request(k, x, why)
        self._message = (f"{why}: planning from the state predicted at "
                         f"t + {(self._k_adopt - self._k_request) * self.dt:.3f} s; holding "
                         f"({'damping the arms' if self._damping else 'cart centring'})")

    def _at_rest(self, x: np.ndarray) -> bool:
        """Is x within ``rest_entry`` of hanging at rest (where the cached rest plan starts)?"""
        dq1, _, dv, _ = self.params["rest_entry"]
        return abs(x[0]) < dq1 and abs(x[3]) < dv and self._arms_calm(x, 1.0)

    def _arms_calm(self, x: np.ndarray, scale: float) -> bool:
        """Are both arm angles and rates within ``scale`` x their ``rest_entry`` bounds?"""
        _, da, _, dw = self.params["rest_entry"]
        da, dw = scale * da, scale * dw
        return abs(wrap_angle(x[1])) < da and abs(wrap_angle(x[2])) < da and abs(x[4]) < dw and abs(x[5]) < dw

    def _adopt(self, k_from: int, sol: SwingupSolution, plan: TVLQRPlan) -> None:
        self._mode = "track"
        self._damping = False
        self._mpc_on = self._mpc_fresh = self.tracker is not None and sol is self.rest_solution
        self.solution, self.plan = sol, plan
        self._k_plan = k_from
        self._x_final = sol.x[-1].copy()
        self._K_final = plan.K_final

    def _control(self, t: float, x: np.ndarray) -> float:
        if self._t0 is None:
            self.reset(t, x)
        self._energy_error_at(x, self._target_energy)
        if self._mode == "fault":
            return 0.0
        if self.rail_length is not None and abs(x[0]) >= self.rail_half:
            self._mode, self._phase = "fault", "fault"
            self._message = (f"cart at the rail end stop (q1 = {x[0]:+.3f} m, rail +-"
                             f"{self.rail_half:g} m) at t = {t - self._t0:.3f} s: unsafe, "
                             "zero force until reset")
            return 0.0
        k = int(round((t - self._t0) / self.dt))
        if self._mode in ("track", "balance"):
            # the MPC predicts the rail over its horizon and brakes the cart itself: only the
            # guard band then (the stopping-distance test, made for the TVLQR, fired on the
            # cart_end free plan at 3.5 m/s 0.26 m short of the end, which the MPC stops in time)
            a_max = math.inf if self._mpc_on else self.force_limit / self.plant.mass.M
            why = rail_danger(x, self.rail_half, self.params["rail_guard"], a_max,
                              self._mode == "track")
            if why:
                return self._lost(k, x, f"{why} at t = {t - self._t0:.3f} s")
        if self._mode == "hold":
            u = self._hold(k, t, x)
            if u is not None:
                return u
        if self._mode == "track" and self._mpc_on:
            return self._track_mpc(k, t, x)
        if self._mode == "track":
            j = k - self._k_plan
            if j < self.plan.n_steps:
                j = max(j, 0)
                e = state_error(x, self.plan.x[j])
                dev = float(np.max(np.abs(e[1:3])))
                if dev <= self.params["replan_deviation"]:
                    self._phase = "swingup"
                    return float(self.plan.u[j] - (self.plan.K[j] @ e)[0])
                return self._lost(k, x, f"tracking error {dev:.3g} rad > replan_deviation "
                                  f"{self.params['replan_deviation']:g} rad at t = "
                                  f"{t - self._t0:.3f} s")
            self._mode = "balance"
        # balance
        e = state_error(x, self._x_final)
        dev = float(np.max(np.abs(e[1:3])))
        if dev > self.params["balance_exit"]:
            return self._lost(k, x, f"arm {dev:.3g} rad from upright > balance_exit "
                              f"{self.params['balance_exit']:g} rad at t = {t - self._t0:.3f} s")
        self._phase = "balance" if dev < _BALANCED else "catch"
        return float(-(self._K_final @ e)[0])

    def _track_mpc(self, k: int, t: float, x: np.ndarray) -> float:
        """The rest plan tracked by the MPC (tracker nmpc_rti), then its balance; the same re-plan
        triggers as the TVLQR's (``replan_deviation`` along the plan, ``balance_exit`` after it),
        and an MPC fault (its max_deviation, failed QPs) re-plans too."""
        if self._mpc_fresh:
            self.tracker.reset(self._t0 + self._k_plan * self.dt, x)
            self._mpc_fresh = False
        j = k - self._k_plan
        along = j < self.plan.n_steps
        e = state_error(x, self.plan.x[max(j, 0)] if along else self._x_final)
        dev = float(np.max(np.abs(e[1:3])))
        limit = self.params["replan_deviation" if along else "balance_exit"]
        if dev > limit:
            what = "tracking error" if along else "arm from upright"
            return self._lost(k, x, f"{what} {dev:.3g} rad > "
                              f"{'replan_deviation' if along else 'balance_exit'} {limit:g} rad at "
                              f"t = {t - self._t0:.3f} s")
        u = self.tracker(t, x)
        status = self.tracker.status()
        if status.phase == "fault":
            return self._lost(k, x, f"nmpc_rti: {status.message}")
        self._phase = "swingup" if along else ("balance" if dev < _BALANCED else "catch")
        return float(u)

    def _lost(self, k: int, x: np.ndarray, why: str) -> float:
        self._mpc_on = False
        self._start(k, x, why)
        if self._mode == "balance":
            self._phase = "catch"
            e = state_error(x, self._x_final)
            return float(-(self._K_final @ e)[0])
        self._phase = "swingup"
        return self._hold_force(x)

    def _hold(self, k: int, t: float, x: np.ndarray):
        """The hold while a plan is pending; None once a plan is adopted (track it now)."""
        self._phase = "swingup"
        if self._at_rest(x):
            # calmed down to hanging at rest (the damping hold's aim): the cached plan starts now;
            # a pending plan's result is not waited for (a worker process finishes it unseen)
            self._future = None
            self._adopt(k, self.rest_solution, self.rest_plan)
            self._message = (f"{self._why}: at rest hanging at t = {t - self._t0:.3f} s: the cached "
                             f"minimum-time plan ({self.rest_solution.duration:.3f} s)")
            return None
        if k >= self._k_adopt and self._future is not None and \
                (not self._realtime or self._future.done()):
            fut, self._future = self._future, None
            t_req = self._t0 + self._k_request * self.dt
            t_ad = self._t0 + self._k_adopt * self.dt
            try:
                sol, plan, wall = fut.result()
            except TrajectoryOptimizationError as exc:
                self.plans.append(PlanRecord(t_req, t_ad, self._x_start, math.nan, math.nan,
                                             math.nan, f"failed: {exc.status}"))
                if self._realtime and getattr(exc, "wall", 0.0) > 0.0:
                    self._solve_wall = exc.wall     # plan the next one for the time this one took
                self._damping = True
                self._request(k, x, "re-plan after a failed plan")
                self._message = (f"plan from t = {t_req - self._t0:.3f} s failed "
                                 f"({exc.status}); re-planning from t = {t - self._t0:.3f} s, "
                                 "holding")
                return self._hold_force(x)
            self._solve_wall = wall
            late_s = (k - self._k_adopt) * self.dt
            if self._realtime and late_s > self.params["late_drop"]:
                # the plant has followed the hold past the plan's start: re-plan, now planning for
                # the latency this solve has shown (_request)
                self.plans.append(PlanRecord(t_req, t_ad, self._x_start, sol.duration, wall, math.nan,
                                             f"dropped: {late_s:.3f} s late"))
                self._damping = True
                self._request(k, x, self._why)
                self._message = (f"{self._why}: a plan ready {late_s:.3f} s after its start was "
                                 f"dropped; re-planning from t = {t - self._t0:.3f} s, holding")
                return self._hold_force(x)
            self.plans.append(PlanRecord(t_req, t_ad, self._x_start, sol.duration, wall, t, "ok"))
            self._adopt(self._k_adopt, sol, plan)
            late = k - self._k_adopt
            self._message = (f"{self._why}: adopted a {sol.duration:.3f} s plan (solved in "
                             f"{wall * 1e3:.0f} ms{f', {late} periods late' if late else ''})")
            return None
        return self._hold_force(x)
