r"""``energy_swingup``: energy-based swing-up with a hybrid switch to ``lqr_upright``.

Swing-up law (phase ``swingup``)
--------------------------------
The input is the cart acceleration a; the force that produces it is computed
by the collocated partial feedback linearisation of the model
(:func:`~cartpend_control.design.energy.collocated_force`, Spong 1994).  The arms'
energy in the cart frame, E_p (:func:`~cartpend_control.design.energy.pendulum_energy`),
obeys dE_p/dt = -a w - beta_A q2'^2 - beta_B q3'^2 with w = H12 q2' + H13 q3'
(the arms' horizontal momentum relative to the cart), so the law

    a_E = -a_max sat(k_E (E* - E_p)) tanh(w / w_ref)        (E* = E_up + offset)

pumps energy in while E_p < E* and takes it out above (Astrom and Furuta,
Automatica 36, 2000, generalised from the single pendulum to the double
pendulum through w; cf. Zhong and Rock, IEEE CCA 2001).  At rest w = 0; the
law then kicks with tanh(.) replaced by +1.  A centring term keeps the cart
near the middle, and a braking envelope keeps it on the rail:

    a = a_E - k_el q3' - k_x q1 - k_v q1'
    a <= (v_max(q1) - q1') / tau,   v_max(q1) = sqrt(2 a_b (h - m - q1))   (and mirrored)

with h half the rail, m the rail margin and a_b = brake_fraction a_max; finally
a is clipped into the accelerations reachable within +-force_limit at the
current state (:func:`~cartpend_control.design.energy.acceleration_bounds`), so the
force limit is respected exactly on the model.

Elbow damping: the energy term alone lets the elbow fold and the arms spin
through the top bent.  The term -k_el q3' (``elbow_damping``) adds, through the
coupling q3'' = ... - u3(q) a (u3 = (H_pp^-1 h_p1)_3, -5.5 1/m at hanging on
lab), a damping of the relative arm motion, so that the arms rise closer to
aligned.

Catch (phases ``catch`` -> ``balance``)
----------------------------------------
The catching controller is the discrete LQR of ``lqr_upright`` (same
parameters, ``lqr_upright.*``; the registry builds it and passes it in as
``catch``), u = -K e.  Two estimates of its region of attraction decide when it
takes over:

* the sublevel set V(e) = e'Se < c_in of that controller's Riccati matrix S
  (its cost-to-go, a Lyapunov function of the discrete closed loop); c is
  estimated at construction by :func:`~cartpend_control.design.roa.estimate_roa_level`
  (sampling inside and on the ellipsoid, simulating, bisection on c; cached per
  design), c_in = catch_scale c;
* a predicted membership test (``catch_horizon`` > 0): wherever
  V < catch_cost_max c, the nonlinear, saturated, sampled closed loop of the
  LQR on the nominal model (RK4, 2 steps per period, optionally with
  ``catch_delay`` periods of input delay) is simulated from the current state
  for ``catch_horizon`` s; the state is in the region if that run ends with
  both arms within 0.02 rad of upright and both arm rates below 0.5 rad/s, the
  cart staying within half the rail less half the rail margin.  The
  ellipsoid is a small, correlated subset of the region the swing-up passes
  through (lab, nominal: caught at V = 170 c, the shoulder still 2.3 rad
  from upright and rising); the prediction is the estimate that the swing-up
  can actually reach.

Fall-back (hysteresis): a period counts as inside if V < c_out =
fallback_scale c or the prediction converges; after ``fallback_steps``
consecutive periods outside, control returns to the swing-up law.  Phase
``balance`` once both arms are within 0.05 rad of upright.  The prediction runs
in a compiled (numba) loop on the plant kernels of :mod:`cartpend_sim.model.fast`.

The measured success rates are in docs/controllers.md.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from cartpend_sim.model import fast
from cartpend_sim.model.jit_cache import ensure_writable
from cartpend_sim.model.params import PlantParams

from ..base import Controller, Param
from ..design.energy import arm_terms, pendulum_energy, upright_energy
from ..design.roa import estimate_roa_level, simulate_batch

ensure_writable(__file__)     # numba's cache: usable, or one line (jit_cache)

__all__ = ["EnergySwingup", "estimate_catch_level", "lqr_rollout", "BALANCED_ANGLE", "PREDICT_ANGLE",
           "PREDICT_RATE"]

#: rad, both arms within this of upright counts as balanced (phase ``balance``)
BALANCED_ANGLE = 0.05

_ROA_CACHE: dict[Any, float] = {}

#: rad and rad/s: a predicted catch must end with both arm errors and both arm rates below these
PREDICT_ANGLE = 0.02
PREDICT_RATE = 0.5


@njit(cache=True)
def lqr_rollout(packed, x0, K, dt, substeps, steps, flim, half, u_prev, delay):
    """The predicted catch test (module doc): does the saturated discrete LQR u = -K e, sampled at
    dt (with ``delay`` periods of input delay, 0 or 1; ``u_prev`` the force acting first), caught
    from x0 on the nominal model (RK4, ``substeps`` per period) for ``steps`` periods, keep the cart
    within +-``half`` and end with both arms within PREDICT_ANGLE of upright and both arm rates below
    PREDICT_RATE?"""
    c = fast.unpack(packed)
    x0_, x1, x2, x3, x4, x5 = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5]
    h = dt / substeps
    pending = u_prev
    for _ in range(steps):
        e1 = (x1 - math.pi + math.pi) % (2.0 * math.pi) - math.pi
        e2 = (x2 + math.pi) % (2.0 * math.pi) - math.pi
        u = -(K[0] * x0_ + K[1] * e1 + K[2] * e2 + K[3] * x3 + K[4] * x4 + K[5] * x5)
        u = min(max(u, -flim), flim)
        if delay:
            ua = pending
            pending = u
        else:
            ua = u
        for _ in range(substeps):
            x0_, x1, x2, x3, x4, x5 = fast.rk4_scalar(c, x0_, x1, x2, x3, x4, x5, ua, h)
        if not (abs(x0_) <= half and math.isfinite(x0_) and math.isfinite(x1) and math.isfinite(x2)
                and math.isfinite(x3) and math.isfinite(x4) and math.isfinite(x5)):
            return False
    e1 = (x1 - math.pi + math.pi) % (2.0 * math.pi) - math.pi
    e2 = (x2 + math.pi) % (2.0 * math.pi) - math.pi
    return (abs(e1) < PREDICT_ANGLE and abs(e2) < PREDICT_ANGLE
            and abs(x4) < PREDICT_RATE and abs(x5) < PREDICT_RATE)


def _delta_e(p: PlantParams) -> float:
    """E_up - E_down, J (the energy the swing-up must supply)."""
    return upright_energy(p) - float(pendulum_energy(p, np.zeros(6)))


def _sqrt_gl(p: PlantParams) -> float:
    return math.sqrt(max(p.gravity, 1e-9) / p.reach)


def estimate_catch_level(lqr, *, samples: int = 200, horizon: float = 2.0,
                         seed: int = 0) -> float:
    """Sampled region-of-attraction level c of ``lqr`` (an ``lqr_upright`` controller, cached):
    V = e'Se < c converges.

    The closed loop simulated is the discrete LQR at its period dt with force
    saturation, RK4 physics (2 substeps per period), the nominal plant and, if
    the LQR has a rail, the rail as a hard limit.  A sample converges if after
    ``horizon`` s both arms are within 0.02 rad of upright, the cart within a
    quarter of the half rail (or 0.1 m) of the set point, and the cart never
    left the rail.  With integral action the integrator starts at 0.
    """
    half = None if lqr.rail_length is None else 0.5 * lqr.rail_length
    key = (lqr.plant, lqr.dt, lqr.force_limit, lqr.rail_length, lqr.K.tobytes(),
           float(lqr.params["setpoint"]), samples, horizon, seed)
    if key in _ROA_CACHE:
        return _ROA_CACHE[key]
    K = lqr.K[0]
    integral = lqr.K.shape[1] == 7
    steps = int(round(horizon / lqr.dt))
    tol_x = 0.25 * half if half is not None else 0.1

    def converged(de: np.ndarray) -> np.ndarray:
        x0 = lqr.x_eq + np.asarray(de)[:, :6]
        x0[:, 0] += lqr.params["setpoint"]
        z = np.zeros(len(x0))

        def policy(x, k):
            e = lqr.error(x)
            u = -(e @ K[:6])
            if integral:
                u = u - K[6] * z
                z[:] += lqr.dt * e[:, 0]
            return u

        x, left, bad = simulate_batch(lqr.plant, x0, policy, dt=lqr.dt, steps=steps,
                                      force_limit=lqr.force_limit, substeps=2, half_rail=half)
        e = lqr.error(x)
        return (~left) & (~bad) & (np.abs(e[:, 1]) < 0.02) & (np.abs(e[:, 2]) < 0.02) \
            & (np.abs(e[:, 0]) < tol_x)

    S6 = lqr.S[:6, :6]
    # upper end of the bisection: the level at which the ellipsoid reaches 3 rad on an arm
    c_max = 9.0 / max(np.linalg.inv(S6)[1, 1], np.linalg.inv(S6)[2, 2])
    c = estimate_roa_level(S6, converged, c_max=c_max, n_samples=samples, iterations=10, seed=seed)
    _ROA_CACHE[key] = c
    return c


class EnergySwingup(Controller):
    """Energy-based swing-up from hanging with a hybrid switch to ``lqr_upright``.

    Parameters (``energy_swingup.*``; the catch uses ``lqr_upright.*``): see
    :attr:`PARAMS` and docs/controllers.md.  Phases: ``swingup``, ``catch``,
    ``balance``.  ``status().energy_error`` is E_p - E_up (J).

    Parameters (besides :class:`~cartpend_control.base.Controller`'s)
    ----------
    catch : LQRUpright        the catching controller (``lqr_upright``, built by the registry)

    Attributes
    ----------
    lqr : LQRUpright          the catching controller
    catch_level : float       estimated region-of-attraction level c of lqr (V = e'Se)
    """

    name = "energy_swingup"
    PARAMS = {
        "accel_max": Param(lambda p, dt: 0.8 * p.gravity, "m/s^2",
                           "largest cart acceleration of the energy term (default 0.8 G)",
                           low=0.0, low_open=True),
        "energy_gain": Param(lambda p, dt: 1.0 / (0.025 * _delta_e(p)), "1/J",
                             "k_E in sat(k_E (E* - E_p)) (default 1 / (2.5 % of E_up - E_down))",
                             low=0.0, low_open=True),
        "energy_offset": Param(lambda p, dt: 0.025 * _delta_e(p), "J",
                               "E* - E_up, the energy target above upright (default 2.5 % of "
                               "E_up - E_down)"),
        "momentum_ref": Param(lambda p, dt: 0.02 * p.mass.P1 * math.sqrt(max(p.gravity, 1e-9) * p.reach),
                              "kg m/s", "w_ref in tanh(w / w_ref) (default 0.02 P1 sqrt(G L))",
                              low=0.0, low_open=True),
        "elbow_damping": Param(lambda p, dt: 0.43 * math.sqrt(max(p.gravity, 1e-9) * p.reach), "m/s",
                               "k_el of the elbow-damping term -k_el q3' (default 0.43 sqrt(G L))"),
        "centring_stiffness": Param(lambda p, dt: 0.17 * max(p.gravity, 1e-9) / p.reach, "1/s^2",
                                    "k_x of the centring term (default 0.17 G / L)", low=0.0),
        "centring_damping": Param(lambda p, dt: 0.47 * _sqrt_gl(p), "1/s",
                                  "k_v of the centring term (default 0.47 sqrt(G / L))", low=0.0),
        "rail_margin": Param(lambda p, dt: 0.2 * p.reach, "m",
                             "distance from the rail ends that the braking envelope keeps "
                             "free (default 0.2 L)", low=0.0),
        "brake_fraction": Param(0.5, "", "braking deceleration of the rail envelope as a fraction "
                                "of accel_max", low=0.0, low_open=True, high=1.0),
        "catch_scale": Param(1.0, "", "c_in = catch_scale c (c: estimated region of attraction level)",
                             low=0.0, low_open=True),
        "fallback_scale": Param(4.0, "", "c_out = fallback_scale c: a period with V < c_out counts "
                                "as inside the region", low=1.0),
        "catch_horizon": Param(1.5, "s", "simulated time of the predicted catch test (0: ellipsoid "
                               "only)", low=0.0),
        "catch_cost_max": Param(2000.0, "", "the predicted test runs only where V < catch_cost_max c",
                                low=0.0, low_open=True),
        "catch_delay": Param(0, "", "input delay (control periods) in the predicted test, 0 or 1",
                             kind="int", low=0, high=1),
        "fallback_steps": Param(20, "", "consecutive periods outside the region (V > c_out and no "
                                "predicted convergence) before returning to swing-up",
                                kind="int", low=1),
        "roa_samples": Param(200, "", "samples per bisection step of the region-of-attraction "
                             "estimate", kind="int", low=20),
        "roa_horizon": Param(2.0, "s", "simulated time per sample of the estimate",
                             low=0.0, low_open=True),
    }

    def __init__(self, plant, params, *, dt, force_limit, rail_length=None, catch):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        pr = self.params
        if getattr(catch, "name", None) != "lqr_upright" or catch.dt != self.dt:
            raise TypeError(f"{self.name}: catch must be an lqr_upright controller at the same period "
                            f"dt = {self.dt:g} s")
        self.lqr = catch
        self.catch_level = estimate_catch_level(self.lqr, samples=pr["roa_samples"],
                                                horizon=pr["roa_horizon"])
        self.c_in = pr["catch_scale"] * self.catch_level
        self.c_out = pr["fallback_scale"] * self.catch_level
        self.c_predict = pr["catch_cost_max"] * self.catch_level
        self._energy_up = upright_energy(plant)
        self._energy_target = self._energy_up + pr["energy_offset"]
        self._tau = 0.1 / _sqrt_gl(plant)
        self._S6 = self.lqr.S[:6, :6]
        self._K = np.ascontiguousarray(self.lqr.K[0, :6], dtype=float)
        self.catch_steps = int(round(pr["catch_horizon"] / self.dt))
        #: the predicted test keeps the cart within this of the rail's middle, m (inf: no rail)
        self.predict_half_rail = math.inf if rail_length is None else \
            0.5 * self.rail_length - 0.5 * pr["rail_margin"]
        packed = fast.pack(plant)
        self._rollout = lambda x, u_prev: bool(lqr_rollout(
            packed, np.ascontiguousarray(x, dtype=float), self._K, self.dt, 2,
            self.catch_steps, self.force_limit, self.predict_half_rail, u_prev,
            pr["catch_delay"]))
        self.reset(0.0, np.zeros(6))

    def reset(self, t0: float, x0: np.ndarray) -> None:
        self.lqr.reset(t0, x0)
        self._phase = "swingup"
        self._saturated = False
        self._message = ""
        self._catches = 0
        self._outside = 0
        self._u_prev = 0.0

    @property
    def catch_attempts(self) -> int:
        """How often the state entered the catch region since the last reset."""
        return self._catches

    def lyapunov(self, x: np.ndarray) -> float:
        """V = e'Se of the catching LQR at state x (dimensionless cost-to-go)."""
        e = self.lqr.error(x)
        return float(e @ self._S6 @ e)

    def predicted_catch(self, x: np.ndarray, u_prev: float = 0.0) -> bool:
        """The predicted membership test: does the catching LQR, simulated on the nominal model
        from x for ``catch_horizon`` s (with ``catch_delay`` periods of delay, the force held
        before being ``u_prev``), balance within the rail?  False if the test is disabled."""
        if self.catch_steps <= 0:
            return False
        return self._rollout(x, float(u_prev))

    def in_catch_region(self, x: np.ndarray, level: float) -> bool:
        """V(x) < level, or (where V < c_predict) the predicted test converges."""
        V = self.lyapunov(x)
        if V < level:
            return True
        return V < self.c_predict and self.predicted_catch(x, self._u_prev)

    # -- the swing-up law ----------------------------------------------
    def swingup_acceleration(self, x: np.ndarray) -> float:
        """Cart acceleration (m/s^2) of the swing-up law, before the force bounds."""
        pr = self.params
        e_p, w, _, _ = arm_terms(self.plant, x)
        gain = min(max(pr["energy_gain"] * (self._energy_target - e_p), -1.0), 1.0)
        direction = 1.0 if abs(w) < 1e-12 else math.tanh(w / pr["momentum_ref"])
        a = -pr["accel_max"] * gain * direction
        a -= pr["elbow_damping"] * x[5]
        a -= pr["centring_stiffness"] * x[0] + pr["centring_damping"] * x[3]
        if self.rail_length is not None:
            a_b = pr["brake_fraction"] * pr["accel_max"]
            h = 0.5 * self.rail_length - pr["rail_margin"]
            v_max = math.sqrt(2.0 * a_b * max(h - x[0], 0.0))
            v_min = -math.sqrt(2.0 * a_b * max(h + x[0], 0.0))
            a = min(a, (v_max - x[3]) / self._tau)
            a = max(a, (v_min - x[3]) / self._tau)
        return a

    def _control(self, t: float, x: np.ndarray) -> float:
        u = self._law(t, x)
        self._u_prev = min(max(u, -self.force_limit), self.force_limit)
        return u

    def _law(self, t: float, x: np.ndarray) -> float:
        e_p, _, alpha, beta = arm_terms(self.plant, x)
        self._energy_error = e_p - self._energy_up
        if self._phase == "swingup":
            if self.in_catch_region(x, self.c_in):
                self._phase = "catch"
                self._catches += 1
                self._outside = 0
                self.lqr.reset(t, x)
                self._message = (f"caught (V = {self.lyapunov(x):.3g}, c_in = {self.c_in:.3g}), "
                                 f"attempt {self._catches}")
        else:
            self._outside = 0 if self.in_catch_region(x, self.c_out) else self._outside + 1
            if self._outside >= self.params["fallback_steps"]:
                self._phase = "swingup"
                self._message = (f"lost the catch ({self._outside} periods with V > c_out = "
                                 f"{self.c_out:.3g} and no predicted convergence): swinging up again")
        if self._phase == "swingup":
            # f = alpha a + beta (collocated PFL) is increasing in a (alpha > 0), so clipping f to
            # +-force_limit (in Controller.limit) is clipping a to the reachable accelerations
            return alpha * self.swingup_acceleration(x) + beta
        e = self.lqr.error(x)
        self._phase = "balance" if max(abs(e[1]), abs(e[2])) < BALANCED_ANGLE else "catch"
        return -float(self._K @ e)
