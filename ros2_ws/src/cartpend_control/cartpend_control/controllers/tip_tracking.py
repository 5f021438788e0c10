r"""``tip_tracking``: the tip B follows a path in the plane while the arms hang.

What an underactuated cart can track
------------------------------------
The cart force is the only input; the arms are passive pendula.  With the
arms hanging, the tip's height is not controllable at low frequency: held
still, both arms hang straight down and the tip sits at y = -(L1 + L2) below
the cart; moving, they lean along the effective gravity of the accelerated
cart frame, and the tip rises only by L (1 - cos theta), second order in the
lean theta.  What can be tracked is the tip's horizontal position x_B(t), on
paths slow against the lowest pendulum mode (omega_1 = 4.8 rad/s on lab).
A "line" (horizontal, at the hanging tip height) is therefore the trackable
path; the y-part of a "circle" or "lissajous" path is reported, not tracked
(the status message says so).

Reference (from the inverse kinematics)
---------------------------------------
For the path's x_d(t) the arms are taken straight and leaning at the angle
of a point mass on a rigid pendulum whose tip follows x_d (for that model the
tip is a flat output; Fliess, Levine, Martin & Rouchon 1995)::

    tan theta = -x_d'' / G,     tip_ref = (x_d, -L cos theta),     L = L1 + L2
    cart_ref  = x_d - L sin theta

and the reference configuration is the inverse position kinematics of that
tip point from that cart position, q_ref = ik_position(tip_ref, cart_ref)
(= [cart_ref, theta, 0]).  The reference joint velocities are the inverse
velocity kinematics ``ik_velocity`` of the reference tip velocity (with the
lean's rate as the null-space preference, which fixes the redundant
direction), and the reference accelerations are their central difference
over +-h, h = dt / 2.

Tracking law
------------
Discrete LQR about hanging at rest (ZOH at dt) on the error, plus the cart row
of the inverse dynamics of the reference (computed-torque feed-forward)::

    u = [H q_ref'' + C q_ref' + B q_ref' + K q_ref - f(q_ref)]_1 - K_lqr (x - x_ref)

Measured figures: docs/controllers.md ("tip_tracking").  No rclpy.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import state_error
from cartpend_sim.model.kinematics import ik_position, ik_velocity, tip_position
from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import ParameterError, PlantParams

from ..base import Controller, Param
from ..design.lti import c2d_zoh, dlqr

__all__ = ["TipTracking", "path_point"]

PATHS = ("line", "circle", "lissajous")


def _smoothstep(s):
    """Smooth 0 -> 1 on s in [0, 1] (the regularised incomplete beta function I_s(5, 5), a
    9th-degree polynomial with zero derivatives of orders 1 to 4 at both ends, so that the
    lean, which follows the path's acceleration, has a continuous second derivative), and its
    first two derivatives with respect to s."""
    s = np.clip(s, 0.0, 1.0)
    e = sum(math.comb(9, j) * s**j * (1 - s) ** (9 - j) for j in range(5, 10))
    de = 630.0 * s**4 * (1 - s) ** 4
    dde = 2520.0 * s**3 * (1 - s) ** 3 * (1 - 2 * s)
    return e, de, dde


def path_point(kind: str, t, centre, amplitude, period: float, ramp: float):
    """Target tip position and its first two time derivatives.

    Parameters
    ----------
    kind : "line" | "circle" | "lissajous"
        line:      x = cx + ax sin(w t),  y = cy
        circle:    x = cx + ax sin(w t),  y = cy + ay (1 - cos(w t))  (an ellipse; a circle
                   of radius a for ax = ay, lowest point at the centre)
        lissajous: x = cx + ax sin(w t),  y = cy + ay sin(2 w t)
    t : array_like    time since the start, s
    centre : (2,)     (cx, cy) in ``world``, m
    amplitude : (2,)  (ax, ay), m
    period : float    2 pi / w, s
    ramp : float      the amplitudes grow from 0 with a smooth step over this time, s

    Returns
    -------
    r, r', r'' : ndarray (..., 2)   m, m/s, m/s^2
    """
    t = np.asarray(t, dtype=float)
    w = 2.0 * math.pi / period
    cx, cy = centre
    ax, ay = amplitude
    if ramp > 0:
        e, de, dde = _smoothstep(t / ramp)
        de, dde = de / ramp, dde / ramp**2
    else:
        e, de, dde = np.ones_like(t), np.zeros_like(t), np.zeros_like(t)

    def modulated(g, dg, ddg):  # (e g)'' = e'' g + 2 e' g' + e g''
        return e * g, de * g + e * dg, dde * g + 2 * de * dg + e * ddg

    sx, cxw = np.sin(w * t), np.cos(w * t)
    x = modulated(ax * sx, ax * w * cxw, -ax * w * w * sx)
    if kind == "line":
        y = (np.zeros_like(t),) * 3
    elif kind == "circle":
        y = modulated(ay * (1 - cxw), ay * w * sx, ay * w * w * cxw)
    elif kind == "lissajous":
        s2, c2 = np.sin(2 * w * t), np.cos(2 * w * t)
        y = modulated(ay * s2, 2 * ay * w * c2, -4 * ay * w * w * s2)
    else:
        raise ValueError(f"path must be one of {', '.join(PATHS)}, got {kind!r}")
    r = np.stack([cx + x[0], cy + y[0]], axis=-1)
    return r, np.stack([x[1], y[1]], axis=-1), np.stack([x[2], y[2]], axis=-1)


def _default_centre(plant: PlantParams, dt: float):
    return [0.0, -plant.reach]


def _default_q(plant: PlantParams, dt: float):
    # Bryson, 1 / e_max^2: 1 cm of cart, 0.02 rad of each arm, 0.1 m/s, 0.2 rad/s
    return [1e4, 2500.0, 2500.0, 100.0, 25.0, 25.0]


def _default_r(plant: PlantParams, dt: float):
    # f_max = the force that accelerates the whole plant at G / 4
    return 1.0 / (plant.mass.M * plant.gravity / 4.0) ** 2


class TipTracking(Controller):
    """The tip B follows a slow path below the rail with the arms hanging.

    See the module docstring for what is trackable and how the reference is
    built.  Phase ``tracking``; ``fault`` (zero force, latched until reset) if
    an arm leans more than ``max_deviation`` from its reference.  The path is
    timed from ``reset``'s t0; before the first reset, from the first call.

    Raises
    ------
    ParameterError
        If the path needs the cart beyond the rail (rail_length / 2), or the
        arms to lean more than 0.5 rad (not a slow path).
    """

    name = "tip_tracking"
    PARAMS = {
        "path": Param("line", "", "target path of the tip", kind="str", choices=PATHS),
        "centre": Param(_default_centre, "m", "path centre (x, y) in world (default: the "
                        "hanging tip, (0, -(L1 + L2)))", kind="vector", length=2),
        "amplitude": Param([0.15, 0.0], "m", "path amplitudes (ax, ay)", kind="vector",
                           length=2, low=0.0),
        "period": Param(4.0, "s", "path period", low=0.0, low_open=True),
        "ramp": Param(4.0, "s", "the amplitudes grow smoothly from zero over this time",
                      low=0.0),
        "q": Param(_default_q, "", "LQR (about hanging) state weights diag(Q), SI units",
                   kind="vector", length=6, low=0.0),
        "r": Param(_default_r, "1/N^2", "LQR force weight R", low=0.0, low_open=True),
        "feedforward": Param(True, "", "add the inverse-dynamics cart force of the reference",
                             kind="bool"),
        "max_deviation": Param(0.8, "rad", "fault if an arm is further than this from its "
                               "reference", low=0.0, low_open=True),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
        p = self.params
        self._kw = dict(kind=p["path"], centre=tuple(p["centre"]), amplitude=tuple(p["amplitude"]),
                        period=p["period"], ramp=p["ramp"])
        A, B = linearize(plant, np.zeros(6), 0.0)
        Ad, Bd = c2d_zoh(A, B, self.dt)
        self.K, self.P, _ = dlqr(Ad, Bd, np.diag(p["q"]), np.array([[p["r"]]]))
        # check the whole path once (ramp + two periods): lean and cart travel
        t = np.linspace(0.0, p["ramp"] + 2 * p["period"], 2001)
        _, _, acc = path_point(t=t, **self._kw)
        lean = np.max(np.abs(np.arctan(acc[:, 0] / plant.gravity)))
        if lean > 0.5:
            raise ParameterError(
                f"tip_tracking path too fast: the arms would lean {lean:.3g} rad (allowed 0.5 rad) "
                f"with period {p['period']:g} s and amplitude {p['amplitude'][0]:g} m; use a longer "
                f"tip_tracking.period or a smaller tip_tracking.amplitude")
        cart = self.reference(t)[0][:, 0]
        if rail_length is not None and np.max(np.abs(cart)) > rail_length / 2:
            raise ParameterError(
                f"tip_tracking path needs the cart at {np.max(np.abs(cart)):.3g} m, beyond the rail "
                f"(+-{rail_length / 2:g} m); move tip_tracking.centre or reduce tip_tracking.amplitude")
        r, _, _ = path_point(t=t, **self._kw)
        self.height_span = float(np.max(np.abs(r[:, 1] + plant.reach)))
        self._t0 = None

    # -- reference ------------------------------------------------------------------------
    def _lean(self, t):
        """Lean theta(t) of the straight arms (rad) and the tip reference (..., 2)."""
        r, _, acc = path_point(t=t, **self._kw)
        theta = -np.arctan2(acc[..., 0], self.plant.gravity)
        L = self.plant.reach
        tip = np.stack([r[..., 0], -L * np.cos(theta)], axis=-1)
        return theta, tip

    def reference_configuration(self, t) -> np.ndarray:
        """q_ref(t) (..., 3) by the inverse position kinematics of the tip reference."""
        theta, tip = self._lean(t)
        cart = tip[..., 0] - self.plant.reach * np.sin(theta)
        # exactly on the full-reach circle: ik_position gives straight arms (q3 = 0)
        return ik_position(self.plant, tip, cart, elbow=+1)

    def reference(self, t):
        """Reference state x_ref (..., 6) and acceleration q_ref'' (..., 3) at times t (s).

        Velocities: ``ik_velocity`` of the tip reference's velocity (central difference of
        the tip reference over +-h, h = dt / 2), with the lean's rate as the null-space
        preference; accelerations: the central difference of those velocities over +-h.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        h = 0.5 * self.dt
        offsets = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * h
        q = self.reference_configuration(t[:, None] + offsets[None, :])       # (n, 5, 3)
        tip = tip_position(self.plant, q)                                      # (n, 5, 2)
        x = np.empty((t.size, 6))
        qdd = np.empty((t.size, 3))
        for i in range(t.size):
            v = []
            for j in (1, 2, 3):             # velocities at t - h, t, t + h
                v_tip = (tip[i, j + 1] - tip[i, j - 1]) / (2 * h)
                preferred = (q[i, j + 1] - q[i, j - 1]) / (2 * h)
                v.append(ik_velocity(self.plant, q[i, j], v_tip, qd_null=preferred).qd)
            x[i, :3], x[i, 3:] = q[i, 2], v[1]
            qdd[i] = (v[2] - v[0]) / (2 * h)
        return x, qdd

    # -- controller -----------------------------------------------------------------------
    def reset(self, t0: float, x0: np.ndarray) -> None:
        self._t0 = float(t0)
        self._phase = "tracking"
        self._message = ""
        if self.height_span > 1e-3:
            self._message = (f"the path's height varies by {self.height_span:.3g} m: with passive "
                             "hanging arms only the tip's x is tracked")

    def _control(self, t: float, x: np.ndarray) -> float:
        if self._t0 is None:
            self.reset(t, x)
        if self._phase == "fault":
            return 0.0
        xr, qdd = self.reference(t - self._t0)
        xr, qdd = xr[0], qdd[0]
        e = state_error(x, xr)
        lim = self.params["max_deviation"]
        if np.max(np.abs(e[1:3])) > lim:
            self._phase = "fault"
            self._message = (f"arm {np.max(np.abs(e[1:3])):.3g} rad from its reference exceeds "
                             f"max_deviation {lim:g} rad; zero force until reset")
            return 0.0
        u_ff = 0.0
        if self.params["feedforward"]:
            u_ff = float(dyn.inverse_dynamics(self.plant, xr[:3], xr[3:], qdd)[0])
        return u_ff - float((self.K @ e)[0])
