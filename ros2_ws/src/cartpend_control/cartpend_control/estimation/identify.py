r"""Online identification of the plant's lumped constants during a swing-up (prediction error).

The equations of motion (:mod:`cartpend_sim.model.equations`) depend on the plant only through
twelve lumped constants k = (M, P1, P2, J1, J2, X, G, beta_C, beta_A, beta_B, k_A, k_B).  A
controller that predicts with the design plant's k while the rig's arms are a few per cent longer
loses a fast swing-up in its last, fastest part (docs/swingup.md); this module estimates the first
ten from the motion as it happens (the joint springs, zero on lab, are taken as designed).

Method: windows of ``window`` control periods.  Each compares the measured state at its end with
the model's prediction from the measured state at its start under the forces that acted (RK4 steps
over the sample intervals, CasADi, with the Jacobian S in the constants): e = x_b - Phi(x_a, u; k)
= S dk to first order, the sensor noise additive.  Gauss-Newton under a Gaussian prior at the design
plant with relative standard deviation ``prior`` (a constant that is zero in the design stays
zero); directions the motion has not excited stay at the prior.

* **Re-linearised windows.**  The last ``max_windows`` windows are kept and re-linearised at the
  running estimate, two of them per sample (so each once per window, and each new estimate is a
  full Gauss-Newton step over all of them); an older window stays in the normal equations at its
  last linearisation.  A recursive form that linearises each window once, at the estimate of its
  time, was tried first: the early windows, linearised at estimates 10-25 % off, then bias the end
  (measured on a Monte Carlo plant, noise-free: 9 % off in every arm constant; re-linearised, 0.1 %).
* **The loop's delay** (``delay``, optional).  The force handed in with a sample is then the one
  *commanded* over the interval before it, and it acts tau later (transport, a solve, a driver
  that applies a command at its next physics step).  The mean force over an interval [a, b] is
  (U(b - tau) - U(a - tau)) / (b - a), U the integral of the command schedule, and its derivative in
  tau is (u(a - tau) - u(b - tau)) / (b - a): tau joins the constants as an eleventh unknown, with a
  Gaussian prior (mean ``delay``, sd ``delay_sd``) within [0, ``delay_max``].  Near the force limit
  the estimate needs it: a swing-up switches between +-40 N within a period, and an unmodelled
  period of delay there is explained by wrong constants (the Monte Carlo of the tracker with the
  constants identified but the delay neither known nor estimated: 13 %).  The first window after a
  restart only starts the command schedule (the commands before it are unknown).
* **Plausible range.**  Each constant is held within [0.5, 2] of the design (a constant that would
  leave it stays on the bound and the others are solved again; the joint frictions, 2e-4 N m s on
  lab, are barely excited and leave it first); an estimate whose mass matrix is not positive
  definite on a grid of arm angles is refused (the previous one stays).

Cost: one window's prediction with its Jacobians, 0.1 ms compiled (``compiled``: C code
generated and cached like ``nmpc_rti``'s), 0.6 ms in CasADi's virtual machine; two per sample.

Why not the linear regression in the generalised momentum (p(t_b) - p(t_a) = int of the
generalised forces, linear in the constants with gravity folded in, no accelerations): tried here
first, and biased by the rates' noise.  The arm rows have no right-hand side, so noise in their
regressors shrinks every arm constant together; measured on lab, the bench's 5 mm/s of cart-rate
noise alone took 10 % off each.  The prediction error has the noise on its left-hand side only.
No rclpy.
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from cartpend_sim.integrate.stepper import rk4
from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams

from ..numerics.casadi_model import casadi_model
from ..numerics.codegen import Buffered, compile_function, fzeros

__all__ = ["PredictionErrorEstimator", "THETA_NAMES", "bounded_solve", "mass_matrix_is_definite"]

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


def bounded_solve(A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin of x'Ax/2 - b'x (A positive definite) with the unknowns that leave [lo, hi] held on
    the bound they crossed and the others solved again (an active set that only grows: at most one
    pass per unknown)."""
    n = b.size
    x = np.zeros(n)
    free = np.ones(n, dtype=bool)
    for _ in range(n):
        held = ~free
        x[free] = np.linalg.solve(A[np.ix_(free, free)], b[free] - A[np.ix_(free, held)] @ x[held])
        out = free & ((x < lo) | (x > hi))
        if not out.any():
            break
        x[out] = np.clip(x[out], lo[out], hi[out])
        free &= ~out
    return x


def _delayed(T: list, V: list, n: int, tau: float) -> tuple[list, list]:
    """The mean forces over the last ``n`` intervals of the sample times T when the command V[i]
    (over (T[i], T[i+1]]) acts tau later, and their derivatives in tau (module doc); T reaches back
    by at least tau before the first of the n intervals.  Plain floats: a dozen of them."""
    cum = [0.0]
    for i in range(len(V)):
        cum.append(cum[-1] + V[i] * (T[i + 1] - T[i]))
    last = len(V) - 1
    Us, u_at = [], []
    for t in T[-n - 1:]:
        s = t - tau
        i = min(max(bisect.bisect_right(T, s) - 1, 0), last)
        Us.append(cum[i] + V[i] * (s - T[i]))          # U(s) = int_T0^s u
        u_at.append(V[min(max(bisect.bisect_left(T, s) - 1, 0), last)])   # u(s - 0)
    ts = T[-n - 1:]
    hs = [b - a for a, b in zip(ts[:-1], ts[1:])]
    return ([(Us[i + 1] - Us[i]) / hs[i] for i in range(n)],
            [(u_at[i] - u_at[i + 1]) / hs[i] for i in range(n)])


class PredictionErrorEstimator:
    """The plant's lumped constants from measured states and the applied force (module doc).

    Parameters
    ----------
    plant : PlantParams     the design plant: the prior's mean, the model, the springs
    dt : float              s, the control period (the samples' spacing)
    sigma : (6,)            standard deviation of the measured state's noise (the weights)
    prior : float           the prior's relative standard deviation of each constant
    window : int            control periods per window
    delay : float or None   s, the prior mean of the loop's delay, estimated (None: not estimated,
                            the forces handed in are those that acted)
    delay_sd : float        s, the prior's standard deviation of the delay
    delay_max : float       s, the largest delay (the estimate is kept within [0, delay_max])
    max_windows : int       windows kept and re-linearised
    compiled : bool         generate C code of the window's prediction and compile it (cached)

    ``add(t, x, force)``: x the measured state at t, ``force`` the (mean) force that acted since the
    previous sample (with ``delay``: the force commanded since the previous sample).  Samples may
    come at any spacing from 0.1 to 2 control periods ``dt`` (offline and in lockstep one period;
    from a driver, at its rate, jittered); a window is ``window`` samples; a longer gap, a repeated
    stamp or a non-finite sample restarts it (counted in ``gaps``).
    """

    def __init__(self, plant: PlantParams, *, dt: float, sigma, prior: float = 0.1,
                 window: int = 10, delay: float | None = None, delay_sd: float | None = None,
                 delay_max: float | None = None, max_windows: int = 20, compiled: bool = False):
        import casadi as ca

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
        precision = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0) ** 2, 1e24)
        self.delay0 = None if delay is None else float(delay)
        if self.delay0 is not None:
            self.delay_max = self.dt if delay_max is None else float(delay_max)
            self.delay_sd = 0.5 * self.dt if delay_sd is None else float(delay_sd)
            if not (math.isfinite(self.delay_max) and self.delay_max >= 0):
                raise ValueError(f"delay_max must be a finite time >= 0 s, got {delay_max!r}")
            if not (math.isfinite(self.delay0) and 0 <= self.delay0 <= self.delay_max):
                raise ValueError(f"delay must be a time in [0, delay_max = {self.delay_max:g}] s, "
                                 f"got {delay!r}")
            if not (math.isfinite(self.delay_sd) and self.delay_sd > 0):
                raise ValueError(f"delay_sd must be a finite time > 0 s, got {delay_sd!r}")
            precision = np.r_[precision, 1.0 / self.delay_sd ** 2]
        self._prior_precision = precision
        self._prior_mean = self.theta0 if self.delay0 is None else np.r_[self.theta0, self.delay0]
        # the plausible range of each unknown: [0.5, 2] of the design (a zero stays zero)
        lo, hi = np.minimum(0.5 * self.theta0, 2.0 * self.theta0), np.maximum(0.5 * self.theta0, 2.0 * self.theta0)
        if self.delay0 is not None:
            lo, hi = np.r_[lo, 0.0], np.r_[hi, self.delay_max]
        self._lo, self._hi = lo, hi
        self._n = self._prior_mean.size
        self._var = sigma ** 2
        self.max_windows = int(max_windows)
        if self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1, got {max_windows!r}")
        # one RK4 step over an interval of any length with its Jacobians; a window chains them (the
        # generated code stays one step's size: it compiles in a second)
        ks, xs, us, hs = ca.SX.sym("k", 12), ca.SX.sym("x", 6), ca.SX.sym("u"), ca.SX.sym("h")
        fk = casadi_model(plant, ks)["state_derivative"]
        xn = rk4(lambda x, u: fk(x, u, ks), xs, us, hs)
        step = ca.Function("identify_step", [xs, us, hs, ks],
                           [xn, ca.jacobian(xn, xs), ca.jacobian(xn, us), ca.jacobian(xn, ks)[:, :10]])
        n, m = self.window, self._n
        X, Xb, U, dU = ca.MX.sym("xa", 6), ca.MX.sym("xb", 6), ca.MX.sym("u", n), ca.MX.sym("du", n)
        Hs, K, E = ca.MX.sym("h", n), ca.MX.sym("k", 12), ca.MX.sym("est", m)
        x, S, Su, Phi = X, ca.MX(6, 10), [], ca.MX.eye(6)
        for i in range(n):
            x, A, B, Fk = step(x, U[i], Hs[i], K)
            S = A @ S + Fk
            Su = [A @ c for c in Su] + [B]
            Phi = A @ Phi
        if self.delay0 is not None:
            S = ca.horzcat(S, ca.horzcat(*Su) @ dU)        # the delay's column: d u / d tau
        # the normal equations of the window (a small SX Function; the 6 x 6 solve by symbolic QR)
        Ss, Ps, es = ca.SX.sym("S", 6, m), ca.SX.sym("Phi", 6, 6), ca.SX.sym("e", 6)
        ests = ca.SX.sym("est", m)
        wrap = ca.vertcat(es[0], es[1:3] - 2 * math.pi * ca.floor((es[1:3] + math.pi) / (2 * math.pi)),
                          es[3:])
        z = wrap + Ss @ ests                       # pseudo-measurement: z = S (k, tau) + noise
        # the error's covariance: the end's noise and the start's carried through the flow
        var = ca.DM(self._var)
        C = ca.diag(var) + (Ps @ ca.diag(var)) @ Ps.T
        WS = ca.solve(C, Ss)
        normal = ca.Function("identify_normal", [Ss, Ps, es, ests], [Ss.T @ WS, WS.T @ z])
        Aw, bw = normal(S, Phi, Xb - x, E)
        fn = ca.Function("identify_window", [X, Xb, U, dU, Hs, K, E], [Aw, bw])
        if compiled:
            fn = compile_function(fn, "nmpc_rti")
        F = fzeros
        self._io = [F(6), F(6), F(n), F(n), F(n), F(12), F(m)]
        self._out = [F(m, m), F(m)]
        self._window_fn = Buffered(fn, self._io, self._out)
        self.reset()

    def reset(self) -> None:
        n = self._n
        # the windows kept (re-linearised at the running estimate) and the sums of the normal
        # equations of every window (those that left at their last linearisation)
        self._wins: list[dict] = []
        self._sum_A = np.zeros((n, n))
        self._sum_b = np.zeros(n)
        self._version = 0                    # estimates made; a window records the one it used
        self._start = None
        self._t_last = None
        self._u: list[float] = []
        self._h: list[float] = []
        # the command schedule (with ``delay``): sample times and the force commanded up to each
        self._sched_t: list[float] = []
        self._sched_u: list[float] = []
        self.theta = self.theta0.copy()
        self.delay = self.delay0
        self.windows = 0
        self.refused = 0
        self.gaps = 0

    def add(self, t: float, x, force: float) -> bool:
        """One sample; True when it completed a window (the estimate was updated)."""
        x = np.asarray(x, dtype=float).reshape(6)
        if not (np.all(np.isfinite(x)) and math.isfinite(force) and math.isfinite(t)):
            self._restart(None, None)
            return False
        h = t - self._t_last if self._start is not None else math.nan
        if not (_MIN_STEP * self.dt <= h <= _MAX_STEP * self.dt):
            self._restart(x, float(t))
            return False
        self._t_last = float(t)
        self._u.append(float(force))
        self._h.append(float(h))
        if self.delay0 is not None:
            self._sched_t.append(float(t))
            self._sched_u.append(float(force))
        self._refresh(2)
        if len(self._u) < self.window:
            return False
        w = {"xa": self._start, "xb": x, "h": np.array(self._h), "u": np.array(self._u)}
        if self.delay0 is not None:
            if self._sched_t[-self.window - 1] - self.delay_max < self._sched_t[0] - 1e-12:
                # the forces that acted early in this window were commanded before the schedule's
                # start (the first window after a restart): unknown, so the window only starts the
                # schedule
                self._start, self._u, self._h = x, [], []
                return False
            # the commands that can have acted in it (reaching back by delay_max)
            first = bisect.bisect_right(self._sched_t, self._sched_t[-self.window - 1]
                                        - self.delay_max) - 1
            w["T"] = self._sched_t[first:]
            w["V"] = self._sched_u[first:]
            del self._sched_t[:first], self._sched_u[:first]
        self._linearise(w)
        self._wins.append(w)
        if len(self._wins) > self.max_windows:
            self._wins.pop(0)        # stays in the sums at its last linearisation
        self._start, self._u, self._h = x, [], []
        self.windows += 1
        self._update()
        return True

    def _linearise(self, w: dict) -> None:
        """Window w's normal equations at the running estimate: the end state's prediction error
        e = x_b - Phi(x_a, u; k, tau) = S d(k, tau), as the pseudo-measurement e + S (k, tau),
        weighted by the error's covariance; kept in the running sums."""
        xa, xb, u, du, h, k, est = self._io
        xa[:], xb[:], h[:], k[:] = w["xa"], w["xb"], w["h"], self.constants()
        if self.delay0 is None:
            u[:], est[:] = w["u"], self.theta
        else:
            u[:], du[:] = _delayed(w["T"], w["V"], self.window, self.delay)
            est[:10], est[10] = self.theta, self.delay
        self._window_fn.call()
        if "A" in w:
            self._sum_A -= w["A"]
            self._sum_b -= w["b"]
        w["A"], w["b"] = self._out[0].copy(), self._out[1].copy()
        self._sum_A += w["A"]
        self._sum_b += w["b"]
        w["at"] = self._version

    def _refresh(self, count: int) -> None:
        """Re-linearise up to ``count`` kept windows whose linearisation is older than the
        estimate, the oldest first (two per sample: each once per window)."""
        for w in sorted((w for w in self._wins if w["at"] < self._version),
                        key=lambda w: w["at"])[:count]:
            self._linearise(w)

    def _restart(self, x, t) -> None:
        """A new window from the sample (x, t) (None: from the next sample): a gap, a repeated or
        non-finite sample; the command schedule starts anew at it."""
        if self._start is not None:
            self.gaps += 1
        self._start, self._t_last, self._u, self._h = x, t, [], []
        self._sched_t = [] if t is None else [t]
        self._sched_u = []

    def _update(self) -> None:
        L = self._prior_precision
        A = self._sum_A + np.diag(L)
        b = self._sum_b + L * self._prior_mean
        try:
            est = bounded_solve(A, b, self._lo, self._hi)
        except np.linalg.LinAlgError:
            self.refused += 1
            return
        theta = est[:10]
        if not (np.all(np.isfinite(est)) and mass_matrix_is_definite(theta)):
            self.refused += 1
            return
        self.theta = theta
        if self.delay0 is not None:
            self.delay = float(est[10])
        self._version += 1

    def constants(self) -> np.ndarray:
        """The twelve lumped constants of the estimate (equations.constants order)."""
        return np.r_[self.theta, self.design[10:]]
