r"""``pid_cart``: PID control of the cart position; the baseline that ignores the sway.

Control law (sampled every dt, derivative on the measurement so that a set
point step gives no derivative kick)::

    e_k = r - q1_k
    P_k = kp e_k
    D_k = Tf / (Tf + dt) D_{k-1} - kd / (Tf + dt) (q1_k - q1_{k-1})     (first-order filtered derivative)
    v_k = P_k + I_k + D_k,   u_k = sat(v_k)                              (sat: +-force_limit)
    I_{k+1} = I_k + ki dt e_k + dt / Tt (u_k - v_k)                      (back-calculation anti-windup)

D is the backward-Euler discretisation of kd s / (Tf s + 1) acting on -q1;
the back-calculation term bleeds the integrator while the actuator saturates,
with tracking time constant Tt (Astrom and Hagglund, *Advanced PID Control*,
2006, sec. 3.5).

Default gains treat the cart as a mass M (all bodies, kg) with viscous
friction beta_C and place the three closed-loop poles of
M s^3 + (beta_C + kd) s^2 + kp s + ki at s = -w0 (w0 = 3 rad/s):
kp = 3 M w0^2, ki = M w0^3, kd = max(3 M w0 - beta_C, 0).  They scale with
the preset (lab: M = 1.48 kg; handout: M = 202 kg).  The arms are ignored:
the pendulum is left swinging after a move (see docs/controllers.md).
"""
from __future__ import annotations

import math

import numpy as np

from ..base import Controller, Param, ParameterError

__all__ = ["PIDCart", "PID_BANDWIDTH"]

#: rad/s, the closed-loop pole (triple) that the default gains place
PID_BANDWIDTH = 3.0


def _kp(p, dt):
    return 3.0 * p.mass.M * PID_BANDWIDTH**2


def _ki(p, dt):
    return p.mass.M * PID_BANDWIDTH**3


def _kd(p, dt):
    return max(3.0 * p.mass.M * PID_BANDWIDTH - p.cart_friction, 0.0)


def _tt(p, dt):
    kd, ki, kp = _kd(p, dt), _ki(p, dt), _kp(p, dt)
    # Tt = sqrt(Ti Td) (Astrom and Hagglund's rule of thumb), Ti = kp/ki, Td = kd/kp
    return math.sqrt(kd / ki) if kd > 0 else kp / ki


class PIDCart(Controller):
    """PID on the cart position q1 (m) to ``pid_cart.setpoint``.

    Parameters (``pid_cart.*``): see :attr:`PARAMS` and docs/controllers.md.
    Phase: ``tracking``.
    """

    name = "pid_cart"
    PARAMS = {
        "setpoint": Param(0.0, "m", "cart position set point"),
        "kp": Param(_kp, "N/m", "proportional gain (default 3 M w0^2, w0 = 3 rad/s)", low=0.0),
        "ki": Param(_ki, "N/(m s)", "integral gain (default M w0^3)", low=0.0),
        "kd": Param(_kd, "N s/m", "derivative gain (default 3 M w0 - beta_C)", low=0.0),
        "derivative_filter": Param(0.03, "s", "time constant Tf of the derivative's first-order filter",
                                   low=0.0, low_open=True),
        "tracking_time": Param(_tt, "s", "back-calculation anti-windup time constant Tt "
                               "(default sqrt(Ti Td)); a large value disables anti-windup",
                               low=0.0, low_open=True),
    }

    def __init__(self, plant, params, *, dt, force_limit, rail_length=None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        if self.rail_length is not None and abs(self.params["setpoint"]) > 0.5 * self.rail_length:
            raise ParameterError(
                f"pid_cart.setpoint must lie on the rail, |setpoint| <= {0.5 * self.rail_length:g} m, "
                f"got {self.params['setpoint']:g}")
        self.reset(0.0, np.zeros(6))

    def reset(self, t0: float, x0: np.ndarray) -> None:
        self._integral = 0.0
        self._deriv = 0.0
        self._q1_prev = float(np.asarray(x0, dtype=float)[0])
        self._phase = "tracking"
        self._saturated = False
        self._message = ""

    def _control(self, t: float, x: np.ndarray) -> float:
        pr = self.params
        q1 = x[0]
        e = pr["setpoint"] - q1
        tf, dt = pr["derivative_filter"], self.dt
        self._deriv = (tf * self._deriv - pr["kd"] * (q1 - self._q1_prev)) / (tf + dt)
        self._q1_prev = q1
        v = pr["kp"] * e + self._integral + self._deriv
        u = min(max(v, -self.force_limit), self.force_limit)
        self._integral += pr["ki"] * dt * e + dt / pr["tracking_time"] * (u - v)
        return v
