r"""``trajopt_swingup``: the swing-up along an optimal trajectory, tracked by time-varying LQR.

The plan is the collocation swing-up of :mod:`cartpend_control.planning.collocation` (least effort
over ``horizon``, or least time up to it; docs/swingup.md has the derivation and the measured
figures), solved once per plant and settings and cached on disk
(:func:`cartpend_control.planning.references.trajopt_reference`; the registry builds it and passes it
in).  The controller tracks it with its TVLQR (:mod:`cartpend_control.design.tvlqr`), then balances
with the upright LQR, and hands over to its recovery (``replan_swingup``, passed in as a factory)
when the swing-up cannot continue.  No rclpy.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import state_error
from cartpend_sim.model.params import PlantParams

from ..base import Controller, Param, rail_danger
from ..design.tvlqr import TVLQRPlan
from ..planning.plan import Reference

__all__ = ["TrajoptSwingup"]


def _default_q(plant: PlantParams, dt: float):
    # Bryson's rule, 1 / x_max^2: 4.5 cm of cart, 0.018 rad (1 deg) of each arm, 0.32 m/s,
    # 1 rad/s; chosen by Monte Carlo on the lab preset (docs/swingup.md)
    return [500.0, 3000.0, 3000.0, 10.0, 1.0, 1.0]


def _default_r(plant: PlantParams, dt: float):
    # Bryson's rule on the force, 1 / f_ref^2, f_ref = the force that accelerates the whole
    # plant at 3.9 m/s^2 (5.8 N on lab: R = 0.03 1/N^2)
    return 1.0 / (3.9 * plant.mass.M) ** 2


#: a start further than this from the nominal's first state (m, rad, rad, m/s, rad/s, rad/s) goes to the
#: recovery at once (recovery: replan): the cart may sit off centre, the arms must be near hanging at rest
_START_TOLERANCE = np.array([0.1, 0.2, 0.2, 0.3, 1.0, 1.0])


class TrajoptSwingup(Controller):
    """Swing-up along an optimal trajectory, tracked by TVLQR, then upright LQR.

    The trajectory is the plan ``reference`` (solved by
    :func:`cartpend_control.planning.collocation.solve_swingup` or loaded from the cache,
    :func:`cartpend_control.planning.references.trajopt_reference`, by the registry); its
    time-varying discrete LQR tracks it from ``reset``'s t0, and after the nominal's end the
    upright discrete LQR balances (its P is the TVLQR's terminal cost).

    Phases: ``swingup`` (tracking), ``balance``, ``fault``.  When the swing-up
    cannot continue (an arm more than ``max_deviation`` from the nominal, or
    from upright while balancing; a start neither near the nominal's nor near
    upright, as after a restart mid-swing), ``recovery: replan`` (the default)
    hands over to ``replan_swingup`` (built when first needed by ``recovery``, the registry's
    factory), which holds, plans from the state the plant is in, catches and balances (its
    parameters: ``replan_swingup.*``), until ``reset``; ``recovery: latch`` gives zero force,
    phase ``fault``, until ``reset``.  The recovery's own latched stop (the cart
    at a rail end) is the only one left with ``replan``.

    Parameters (besides :class:`~cartpend_control.base.Controller`'s)
    ----------
    reference : Reference          the plan (solution and TVLQR at dt)
    recovery : callable or None    () -> the recovery controller (``recovery: replan``)
    rail_guard : float             m, the recovery's ``rail_guard`` (when to hand over near a rail end)

    Attributes
    ----------
    reference : Reference          the plan
    solution : SwingupSolution     the collocation solution
    plan : TVLQRPlan               nominal sampled at dt, gains
    t, x, u : ndarray              the nominal at the control period: plan.t, plan.x, plan.u
    loaded_from_cache : bool       the solution came from the cache (no solve)
    cache_path : Path or None      the cache file (None with ``cache`` false)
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
                 force_limit: float, rail_length: float | None = None, reference: Reference,
                 recovery: Callable[[], Controller] | None = None, rail_guard: float = 0.0):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        if not isinstance(reference, Reference):
            raise TypeError(f"{self.name}: reference must be a planning Reference, got "
                            f"{type(reference).__name__}")
        if self.params["recovery"] == "replan" and recovery is None:
            raise TypeError(f"{self.name}: recovery 'replan' needs the recovery factory (the registry's)")
        self._make_recovery = recovery
        self._recovery = None                    # the recovery controller, built at the first need
        self._recovering = False
        self._realtime = (False, 0)
        self._rail_half = math.inf if self.rail_length is None else 0.5 * self.rail_length
        self._rail_guard = float(rail_guard)
        self.reference = reference
        self.solution = reference.solution
        self.plan: TVLQRPlan = reference.plan
        self.loaded_from_cache = reference.loaded_from_cache
        self.cache_path = reference.cache_path
        self.x_final = self.solution.x[-1].copy()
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
            self._recovery = self._make_recovery()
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
        u = self._recovery(t, x)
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
