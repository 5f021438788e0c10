r"""Online identification of the plant's lumped constants during a swing-up (prediction error).

The equations of motion (:mod:`cartpend_sim.model.equations`) depend on the plant only through
twelve lumped constants k = (M, P1, P2, J1, J2, X, G, beta_C, beta_A, beta_B, k_A, k_B).  A
controller that predicts with the design plant's k while the rig's arms are a few per cent longer
loses a fast swing-up in its last, fastest part (docs/planner.md); this module estimates the first
ten from the motion as it happens (the joint springs, zero on lab, are taken as designed).

Method: windows of ``window`` control periods.  Each compares the measured state at its end with
the model's prediction from the measured state at its start under the forces that acted (RK4 steps
of one period, CasADi, with the Jacobian S in the constants): e = x_b - Phi(x_a, u; k) = S dk to
first order, the sensor noise additive.  Recursive Gauss-Newton about the running estimate (the
pseudo-measurement e + S k accumulated as normal equations, so an update costs the same at any
time) under a Gaussian prior at the design plant with relative standard deviation ``prior``; a
constant that is zero in the design stays zero.  Directions the motion has not excited stay at the
prior.  An estimate outside [0.5, 2] of the design, or whose mass matrix is not positive definite on
a grid of arm angles, is refused (the previous one stays).

Why not the linear regression in the generalised momentum (p(t_b) - p(t_a) = int of the
generalised forces, linear in the constants with gravity folded in, no accelerations): tried here
first, and biased by the rates' noise.  The arm rows have no right-hand side, so noise in their
regressors shrinks every arm constant together; measured on lab, the bench's 5 mm/s of cart-rate
noise alone took 10 % off each.  The prediction error has the noise on its left-hand side only.
No rclpy.
"""
from __future__ import annotations

import math

import numpy as np

from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams

__all__ = ["PredictionErrorEstimator", "THETA_NAMES", "mass_matrix_is_definite"]

#: the estimated constants, in this order (equations.constants' first ten)
THETA_NAMES = ("M", "P1", "P2", "J1", "J2", "X", "G", "beta_C", "beta_A", "beta_B")
#: sample intervals outside [_MIN_STEP, _MAX_STEP] x dt start a new window (a gap, a repeated or
#: out-of-order stamp); within, the prediction takes one RK4 step over each interval as it was
#: (a driver at 500 Hz, states that arrive off the control grid)
_MIN_STEP, _MAX_STEP = 0.1, 2.0
#: arm angles (shoulder, elbow) at which an estimate's mass matrix must be positive definite
_GRID = np.linspace(-math.pi, math.pi, 9)


def mass_matrix_is_definite(theta: np.ndarray) -> bool:
    """H(q) of the constants theta positive definite at every (q2, q3) of a 9 x 9 grid."""
    a, b = np.meshgrid(_GRID, _GRID)
    d1, h12, h13, h22, h23, h33 = eq.mass_matrix(theta, np.cos(a), np.cos(b), np.cos(a + b))
    d2 = h22 - h12 * h12 / d1
    l32 = (h23 - h13 * h12 / d1) / np.where(d2 > 0, d2, 1.0)
    d3 = h33 - h13 * h13 / d1 - l32 * l32 * d2
    return bool(d1 > 0 and np.all(d2 > 0) and np.all(d3 > 0))


class PredictionErrorEstimator:
    """The plant's lumped constants from measured states and the applied force (module doc).

    Parameters
    ----------
    plant : PlantParams     the design plant: the prior's mean, the model, the springs
    dt : float              s, the control period (the samples' spacing)
    sigma : (6,)            standard deviation of the measured state's noise (the weights)
    prior : float           the prior's relative standard deviation of each constant
    window : int            control periods per window

    ``add(t, x, force)``: x the measured state at t, ``force`` the (mean) force that acted since the
    previous sample.  Samples may come at any spacing from 0.1 to 2 control periods ``dt`` (offline
    and in lockstep one period; from a driver, at its rate, jittered); a window is ``window``
    samples; a longer gap, a repeated stamp or a non-finite sample restarts it (counted in
    ``gaps``).
    """

    def __init__(self, plant: PlantParams, *, dt: float, sigma, prior: float = 0.1,
                 window: int = 10):
        import casadi as ca

        from .nmpc import rk4_step
        from .trajopt import casadi_model

        self.design = np.array(plant.lumped, dtype=float)
        self.theta0 = self.design[:10].copy()
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a control period > 0 s, got {dt!r}")
        self.dt, self.window = float(dt), int(window)
        if self.window < 1:
            raise ValueError(f"window must be >= 1 period, got {window!r}")
        if not (math.isfinite(prior) and prior > 0):
            raise ValueError(f"prior must be a finite relative deviation > 0, got {prior!r}")
        sigma = np.asarray(sigma, dtype=float).ravel()
        if sigma.size != 6 or not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise ValueError(f"sigma must be six finite state deviations > 0, got {sigma}")
        scale = np.abs(self.theta0) * prior
        self._prior_precision = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0) ** 2, 1e24)
        # the start's noise propagates roughly unchanged over a short window: both ends count
        self._weight = 1.0 / (2.0 * sigma ** 2)
        ks = ca.SX.sym("k", 12)
        fk = casadi_model(plant, ks)["state_derivative"]
        xs, us, hs = ca.SX.sym("x", 6), ca.SX.sym("u", self.window), ca.SX.sym("h", self.window)
        xe = xs
        for i in range(self.window):       # one RK4 step per sample interval (of any length)
            xe = rk4_step(lambda x, u: fk(x, u, ks), xe, us[i], hs[i])
        self._flow = ca.Function("window_flow", [xs, us, hs, ks], [xe, ca.jacobian(xe, ks)[:, :10]])
        self.reset()

    def reset(self) -> None:
        self._A = np.zeros((10, 10))
        self._b = np.zeros(10)
        self._start = None
        self._t_last = None
        self._u: list[float] = []
        self._h: list[float] = []
        self.theta = self.theta0.copy()
        self.windows = 0
        self.refused = 0
        self.gaps = 0

    def add(self, t: float, x, force: float) -> bool:
        """One sample; True when it completed a window (the estimate was updated)."""
        x = np.asarray(x, dtype=float).reshape(6)
        if not (np.all(np.isfinite(x)) and math.isfinite(force) and math.isfinite(t)):
            if self._start is not None:
                self.gaps += 1
            self._start, self._u, self._h = None, [], []
            return False
        h = t - self._t_last if self._start is not None else math.nan
        if not (_MIN_STEP * self.dt <= h <= _MAX_STEP * self.dt):
            if self._start is not None:
                self.gaps += 1
            self._start, self._t_last, self._u, self._h = x, float(t), [], []
            return False
        self._t_last = float(t)
        self._u.append(float(force))
        self._h.append(float(h))
        if len(self._u) < self.window:
            return False
        k = self.constants()
        pred, S = self._flow(self._start, np.array(self._u), np.array(self._h), k)
        pred, S = np.asarray(pred).ravel(), np.asarray(S)
        e = x - pred
        e[1:3] = (e[1:3] + math.pi) % (2.0 * math.pi) - math.pi
        z = e + S @ self.theta                     # pseudo-measurement: z = S theta + noise
        W = self._weight
        self._A += S.T @ (W[:, None] * S)
        self._b += S.T @ (W * z)
        self._start, self._u, self._h = x, [], []
        self.windows += 1
        self._update()
        return True

    def _update(self) -> None:
        L = self._prior_precision
        try:
            theta = np.linalg.solve(self._A + np.diag(L), self._b + L * self.theta0)
        except np.linalg.LinAlgError:
            self.refused += 1
            return
        ratio = theta / np.where(self.theta0 != 0, self.theta0, 1.0)
        ok = (np.all(np.isfinite(theta)) and np.all(ratio[self.theta0 != 0] > 0.5)
              and np.all(ratio[self.theta0 != 0] < 2.0) and mass_matrix_is_definite(theta))
        if not ok:
            self.refused += 1
            return
        self.theta = theta

    def constants(self) -> np.ndarray:
        """The twelve lumped constants of the estimate (equations.constants order)."""
        return np.r_[self.theta, self.design[10:]]
