r"""``lqr_hanging`` and ``lqr_upright``: discrete-time LQR about an equilibrium.

Design (both): the plant library's analytic linearisation at the equilibrium,
``A, B = linearize(plant, x_eq)``, discretised exactly under zero-order hold at
the control period dt (``c2d_zoh``), and the discrete LQR ``dlqr(Ad, Bd, Q, R)``
(scipy's discrete Riccati solver, :mod:`cartpend_control.design.lti`).  The controller applies

    u_k = -K e_k,   e = [q1 - r, wrap(q2 - q2_eq), wrap(q3), q1', q2', q3']

with angles wrapped into [-pi, pi) so that a full turn of an arm is not an error.

Default weights follow Bryson's rule (Q = diag(1 / e_max^2), R = 1 / f_max^2)
with maxima scaled to the preset: reach L = L1 + L2 and M the total mass,

    lqr_hanging:  q1: 0.1 L,  angles: 0.05 rad,  q1': 0.2 sqrt(G L),  rates: 0.1 sqrt(G / L),     f: M G / 2
    lqr_upright:  q1: 0.1 L,  angles: 0.05 rad,  q1': 0.1 sqrt(G L),  rates: 0.0316 sqrt(G / L),  f: M G / 6

The upright weights damp the rates more and use less force than a plain
Bryson choice: that is what keeps the closed loop inside the rail under
+-10 % model error, sensor noise and one sample of delay (bench/bench_controllers.py;
with the hanging maxima the Monte Carlo success was 92.5 %, with these 100 %).

``lqr_upright`` can add integral action on the cart position: the augmented
state z_{k+1} = z_k + dt (q1_k - r) (m s) with weight ``lqr_upright.q_integral``;
the integrator is held while the actuator saturates (conditional integration).
"""
from __future__ import annotations

import math

import numpy as np

from cartpend_sim.model import linearize as lin
from cartpend_sim.model.angles import wrap_angle
from cartpend_sim.model.params import PlantParams

from ..base import Controller, Param, ParameterError
from ..design.energy import arm_terms, upright_energy
from ..design.lti import c2d_zoh, dlqr

__all__ = ["LQRHanging", "LQRUpright", "default_q", "default_r"]


def default_q(p: PlantParams, dt: float = 0.0, *, upright: bool = False) -> list[float]:
    """Bryson weights on [q1, q2, q3, q1', q2', q3'] scaled to the preset (see module doc)."""
    L, g = p.reach, max(p.gravity, 1e-9)
    v_cart = (0.1 if upright else 0.2) * math.sqrt(g * L)
    rate = (0.0316 if upright else 0.1) * math.sqrt(g / L)
    maxima = [0.1 * L, 0.05, 0.05, v_cart, rate, rate]
    return [1.0 / v**2 for v in maxima]


def default_r(p: PlantParams, dt: float = 0.0, *, upright: bool = False) -> float:
    """Bryson weight on the force, 1 / f_max^2 (1/N^2), f_max = M G / 2 (hanging) or M G / 6 (upright)."""
    f = p.mass.M * max(p.gravity, 1e-9) / (6.0 if upright else 2.0)
    return 1.0 / f**2


def _q_param(upright: bool):
    return Param(lambda p, dt: default_q(p, dt, upright=upright), "",
                 "diagonal of Q on [q1 q2 q3 q1' q2' q3'] (SI units^-2); default Bryson's rule, "
                 "see docs", kind="vector", length=6, low=0.0)


def _r_param(upright: bool):
    return Param(lambda p, dt: default_r(p, dt, upright=upright), "1/N^2",
                 f"weight R on the force; default 1 / (M G / {6 if upright else 2})^2",
                 low=0.0, low_open=True)


class _DiscreteLQR(Controller):
    """Discrete LQR about the equilibrium with the shoulder at ``Q2_EQ`` (rad)."""

    Q2_EQ: float = 0.0

    def __init__(self, plant, params, *, dt, force_limit, rail_length=None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        pr = self.params
        if self.rail_length is not None and abs(pr["setpoint"]) > 0.5 * self.rail_length:
            raise ParameterError(
                f"{self.name}.setpoint must lie on the rail, |setpoint| <= {0.5 * self.rail_length:g} m, "
                f"got {pr['setpoint']:g}")
        self.x_eq = np.array([0.0, self.Q2_EQ, 0.0, 0.0, 0.0, 0.0])
        #: continuous-time linearisation at the equilibrium (6x6, 6x1)
        self.A, self.B = lin.linearize(plant, self.x_eq)
        #: its zero-order-hold discretisation at dt
        self.Ad, self.Bd = c2d_zoh(self.A, self.B, self.dt)
        Ad, Bd, Q = self.Ad, self.Bd, np.diag(pr["q"])
        if self._integral_enabled():
            n = 6
            Ad = np.zeros((n + 1, n + 1))
            Ad[:n, :n] = self.Ad
            Ad[n, 0] = self.dt
            Ad[n, n] = 1.0
            Bd = np.vstack([self.Bd, [[0.0]]])
            Q = np.zeros((n + 1, n + 1))
            Q[:n, :n] = np.diag(pr["q"])
            Q[n, n] = pr["q_integral"]
        try:
            K, S, E = dlqr(Ad, Bd, Q, [[pr["r"]]])
        except Exception as exc:  # e.g. no stabilising solution for these weights
            raise ParameterError(
                f"{self.name}: the discrete LQR design failed for q = {list(pr['q'])}, r = {pr['r']:g} "
                f"({type(exc).__name__}: {exc})") from exc
        radius = float(np.abs(E).max())
        if not radius < 1.0 - 1e-9:
            raise ParameterError(
                f"{self.name}: the LQR design for q = {list(pr['q'])} leaves a closed-loop pole on or "
                f"outside the unit circle (|z| = {radius:.12g}): every mode that is not asymptotically "
                "stable must be weighted in q; the cart position q1 is a free integrator, so q[0] "
                "must be > 0")
        #: gain (1 x n), Riccati solution (n x n, the Lyapunov matrix of the closed loop),
        #: closed-loop eigenvalues (discrete, |z| < 1)
        self.K, self.S, self.poles = K, S, E
        self._energy_up = upright_energy(plant)
        self.reset(0.0, self.x_eq)

    def _integral_enabled(self) -> bool:
        return False

    def error(self, x) -> np.ndarray:
        """Deviation e (..., 6) from the target state, angles wrapped to [-pi, pi)."""
        e = np.array(x, dtype=float, copy=True)
        e[..., 0] -= self.params["setpoint"]
        e[..., 1] = wrap_angle(e[..., 1] - self.Q2_EQ)
        e[..., 2] = wrap_angle(e[..., 2])
        return e

    def reset(self, t0: float, x0: np.ndarray) -> None:
        self._z = 0.0
        self._phase = self._nominal_phase()
        self._saturated = False
        self._message = ""

    def _nominal_phase(self) -> str:
        return "tracking"

    def _control(self, t: float, x: np.ndarray) -> float:
        e = self.error(x)
        return -float(self.K[0, :6] @ e)


class LQRHanging(_DiscreteLQR):
    """Crane problem: move the cart to ``lqr_hanging.setpoint`` (m) with the arms
    hanging, suppressing the sway.  Phase: ``tracking``."""

    name = "lqr_hanging"
    Q2_EQ = 0.0
    PARAMS = {
        "setpoint": Param(0.0, "m", "cart position set point"),
        "q": _q_param(False),
        "r": _r_param(False),
    }


class LQRUpright(_DiscreteLQR):
    """Balance both arms upright (q2 = pi, q3 = 0) with the cart at
    ``lqr_upright.setpoint`` (m).

    Phases: ``balance``; ``fault`` while |wrap(q2 - pi)| or |wrap(q3)| exceeds
    ``lqr_upright.fault_angle`` (the output is then 0 N and the integrator is
    cleared; balancing resumes when the state is back inside).
    """

    name = "lqr_upright"
    Q2_EQ = math.pi
    PARAMS = {
        "setpoint": Param(0.0, "m", "cart position set point"),
        "q": _q_param(True),
        "r": _r_param(True),
        "integral": Param(False, "", "integral action on the cart position error", kind="bool"),
        "q_integral": Param(lambda p, dt: 1.0 / (0.1 * p.reach) ** 2, "1/(m s)^2",
                            "weight on the integral of the cart position error "
                            "(default 1 / (0.1 L)^2)", low=0.0, low_open=True),
        "fault_angle": Param(0.8, "rad", "beyond this deviation of either arm from upright the "
                             "linear controller gives up (0 N, phase fault)", low=0.0, low_open=True,
                             high=math.pi),
    }

    def _integral_enabled(self) -> bool:
        return bool(self.params["integral"])

    def _nominal_phase(self) -> str:
        return "balance"

    def gain_and_error(self, x, z: float = 0.0):
        """(K, e) with e the (augmented) deviation, for analysis of the closed loop."""
        e = self.error(x)
        if self._integral_enabled():
            e = np.concatenate([e, [z]])
        return self.K[0], e

    def _control(self, t: float, x: np.ndarray) -> float:
        e = self.error(x)
        self._energy_error = arm_terms(self.plant, x)[0] - self._energy_up
        lim = self.params["fault_angle"]
        if abs(e[1]) > lim or abs(e[2]) > lim:
            self._phase = "fault"
            self._message = (f"arms {e[1]:+.2f}, {e[2]:+.2f} rad from upright, beyond "
                             f"lqr_upright.fault_angle = {lim:g} rad: no balancing force")
            self._z = 0.0
            return 0.0
        self._phase, self._message = "balance", ""
        u = -float(self.K[0, :6] @ e)
        if self._integral_enabled():
            u -= float(self.K[0, 6]) * self._z
            # conditional integration: hold z while the force saturates in the direction
            # that integrating would push further
            if abs(u) <= self.force_limit or np.sign(u) != np.sign(-self.K[0, 6] * e[0]):
                self._z += self.dt * e[0]
        return u
