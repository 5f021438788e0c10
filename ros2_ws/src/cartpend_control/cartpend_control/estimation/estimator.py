r"""State estimator for drivers that publish positions only (or noisy velocities), at any rate.

An extended Kalman filter on the nonlinear model of the plant (the controller's nominal model, the
full equations of :mod:`cartpend_sim.model.dynamics`, no end stops), with the force that acts on the
cart as its input:

* **Time update** from the previous sample (t_k, x_k) to the new stamp t: the mean by the compiled RK4
  flow of :mod:`cartpend_control.predict` under the piecewise-constant force schedule (steps <= 1 ms,
  landing on every force switch); its Jacobian Phi = d x(t) / d x_k by central differences of the
  flow (12 extra flows, with steps of up to ``JACOBIAN_MAX_STEP`` = 5 ms: the Jacobian of the
  discrete map, with no linearisation error of a continuous A frozen over the interval);
  P <- Phi P Phi^T + Q(dt).
* **Process noise**: white acceleration noise on each joint, spectral densities
  ``cart_accel_noise``^2 and ``angular_accel_noise``^2 (the model error: parameters, friction,
  the force actually applied), discretised as for a double integrator,
  Q_i = s_i^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] for the (q_i, q_i') pair.
* **Measurement update** with the positions (std ``cart_position_std``, ``angle_std``) and, if the
  sample has them and ``velocity_source`` is not ``estimate``, the velocities (std
  ``cart_velocity_std``, ``angular_velocity_std``); angle innovations are wrapped into [-pi, pi)
  (a driver may wrap its angles), and the estimate is moved by whole turns to the measured branch,
  so its angles follow the driver's convention. Joseph form (P stays symmetric positive definite).

The intervals between samples may be irregular (jitter, dropped samples: the time update simply
covers the longer interval).  Stamps: a repeated stamp (a lockstep simulator re-sending the state
that waits for its command) changes nothing; a stamp that goes backwards raises :class:`StampError`
(the caller resets); a gap longer than ``max_gap`` or a position innovation larger than
``jump_threshold`` (a reset or re-homed driver) re-initialises the filter at that sample, counted in
``resets`` and named in ``last_reset_reason``.  Before the first sample, ``update`` initialises at it.

Times are kept relative to the first reset, so absolute ROS stamps (1.7e9 s) lose nothing more than
their own float resolution (0.24 us).

Parameters are a declarative table, :data:`StateEstimator.PARAMS` (:class:`cartpend_control.base.Param`,
prefix ``estimator.``), so the controller node can declare them; docs/estimator.md lists them.

Never imports rclpy.
"""
from __future__ import annotations

import math
import numbers
from typing import Any, Mapping

import numpy as np
from numba import njit

from cartpend_sim.model import fast
from cartpend_sim.model.jit_cache import ensure_writable
from cartpend_sim.model.params import PlantParams

from ..base import Param, parse_params
from .predict import MAX_SCHEDULE, MAX_STEPS, Predictor, flow6, flow_into

ensure_writable(__file__)     # numba's cache: usable, or one line (jit_cache)

__all__ = ["StateEstimator", "StampError", "ESTIMATOR_PARAMS", "warm_up"]

_TWO_PI = 2.0 * math.pi

#: the estimator's settings (names without the ``estimator.`` prefix)
ESTIMATOR_PARAMS: dict[str, Param] = {
    "cart_position_std": Param(5e-4, "m", "standard deviation of the measured cart position q1",
                               low=0.0, low_open=True, high=0.1),
    "angle_std": Param(1e-3, "rad", "standard deviation of the measured angles q2, q3",
                       low=0.0, low_open=True, high=0.5),
    "cart_velocity_std": Param(0.01, "m/s", "standard deviation of a measured cart velocity "
                               "(velocity_source fuse/pass)", low=0.0, low_open=True, high=10.0),
    "angular_velocity_std": Param(0.02, "rad/s", "standard deviation of a measured joint rate "
                                  "(velocity_source fuse/pass)", low=0.0, low_open=True, high=50.0),
    "cart_accel_noise": Param(0.2, "m/s^1.5", "process noise: square root of the spectral density of "
                              "an unmodelled cart acceleration", low=0.0, low_open=True, high=1e3),
    "angular_accel_noise": Param(1.0, "rad/s^1.5", "process noise: square root of the spectral "
                                 "density of an unmodelled joint acceleration", low=0.0,
                                 low_open=True, high=1e4),
    "initial_cart_velocity_std": Param(1.0, "m/s", "standard deviation of the cart velocity at a "
                                       "reset without a measured velocity", low=0.0, low_open=True,
                                       high=100.0),
    "initial_angular_velocity_std": Param(10.0, "rad/s", "standard deviation of the joint rates at a "
                                          "reset without measured velocities", low=0.0,
                                          low_open=True, high=1000.0),
    "velocity_source": Param("fuse", "", "measured velocities: estimate (ignored), fuse "
                             "(measurements of the filter), pass (fused, and a complete sample is "
                             "returned unchanged)",
                             kind="str", choices=("estimate", "fuse", "pass")),
    "max_gap": Param(0.1, "s", "a longer interval between samples re-initialises the filter",
                     low=0.0, low_open=True, high=10.0),
    "jump_threshold": Param(0.05, "m or rad", "a position innovation larger than this re-initialises "
                            "the filter (a reset or re-homed driver)", low=0.0, low_open=True),
    "max_step": Param(1e-3, "s", "RK4 step bound of the time update and of predict()",
                      low=0.0, low_open=True, high=0.01),
}


class StampError(ValueError):
    """A sample stamp that goes backwards (the caller decides: reset, or drop the sample)."""


# ---------------------------------------------------------------------------------------------
# compiled EKF step

# layout of the per-step input vector of ekf_step
_T0, _T1, _N, _M, _Z, _R, _NIS = 0, 1, 2, 3, 4, 10, 16
_STEP_SIZE = 17
# layout of the configuration vector
_HMAX, _JUMP, _QC, _HJAC = 0, 1, 2, 5
_CFG_SIZE = 6
#: RK4 step bound of the flows whose differences give the Jacobian Phi, s.  Phi only propagates the
#: covariance; one RK4 step over a 5 ms interval gives it to 9e-8 relative at a swinging lab state
#: and 1.5e-6 at 15 rad/s (against 0.1 ms steps), far below what matters there, at a quarter of the
#: cost of 1 ms steps.
JACOBIAN_MAX_STEP = 5e-3


@njit(cache=True, error_model="numpy")
def ekf_step(packed, cfg, x, P, ts, fs, step):
    """One EKF step in place: time update (t0 -> t1; none when t1 == t0), measurement update.

    ``step`` = [t0, t1, n (schedule length), m, z (6), r (6), nis]: z[:m] measures x[:m] (m = 3:
    positions, 6: positions and rates) with variances r[:m]; angle innovations are wrapped.
    ``cfg`` = [max_step, jump_threshold, qc (3)].  On success x, P are overwritten and the
    normalised innovation squared is written to step[NIS].  Returns 0 (ok), 1 (a position
    innovation beyond jump_threshold; x, P unchanged) or 2 (non-finite; unchanged).
    Few arguments on purpose: numba's dispatch cost grows with their number.
    """
    c = fast.unpack(packed)
    hmax = cfg[_HMAX]
    hjac = cfg[_HJAC]
    t0 = step[_T0]
    t1 = step[_T1]
    n = int(step[_N])
    m = int(step[_M])
    xp = np.empty(6)
    Pp = np.empty((6, 6))
    if t1 > t0:
        xp[0], xp[1], xp[2], xp[3], xp[4], xp[5] = flow6(
            c, x[0], x[1], x[2], x[3], x[4], x[5], t0, t1, ts, fs, n, hmax)
        Phi = np.empty((6, 6))
        xa = np.empty(6)
        for j in range(6):
            eps = 1e-6 * (1.0 + abs(x[j]))
            for i in range(6):
                xa[i] = x[i]
            xa[j] = x[j] + eps
            a0, a1, a2, a3, a4, a5 = flow6(c, xa[0], xa[1], xa[2], xa[3], xa[4], xa[5],
                                            t0, t1, ts, fs, n, hjac)
            xa[j] = x[j] - eps
            b0, b1, b2, b3, b4, b5 = flow6(c, xa[0], xa[1], xa[2], xa[3], xa[4], xa[5],
                                            t0, t1, ts, fs, n, hjac)
            s = 0.5 / eps
            Phi[0, j] = (a0 - b0) * s
            Phi[1, j] = (a1 - b1) * s
            Phi[2, j] = (a2 - b2) * s
            Phi[3, j] = (a3 - b3) * s
            Phi[4, j] = (a4 - b4) * s
            Phi[5, j] = (a5 - b5) * s
        # Pp = Phi P Phi^T + Q
        tmp = np.empty((6, 6))
        for i in range(6):
            for j in range(6):
                acc = 0.0
                for k in range(6):
                    acc += Phi[i, k] * P[k, j]
                tmp[i, j] = acc
        for i in range(6):
            for j in range(i + 1):
                acc = 0.0
                for k in range(6):
                    acc += tmp[i, k] * Phi[j, k]
                Pp[i, j] = acc
                Pp[j, i] = acc
        dt = t1 - t0
        for i in range(3):
            qc = cfg[_QC + i]
            Pp[i, i] += qc * dt * dt * dt / 3.0
            Pp[i, i + 3] += qc * dt * dt / 2.0
            Pp[i + 3, i] += qc * dt * dt / 2.0
            Pp[i + 3, i + 3] += qc * dt
    else:
        for i in range(6):
            xp[i] = x[i]
            for j in range(6):
                Pp[i, j] = P[i, j]
    for i in range(6):
        if not math.isfinite(xp[i]):
            return 2
    # innovation
    y = np.empty(m)
    jump = False
    for a in range(m):
        d = step[_Z + a] - xp[a]
        if a == 1 or a == 2:
            d = d - _TWO_PI * math.floor((d + math.pi) / _TWO_PI)
        y[a] = d
        if a < 3 and abs(d) > cfg[_JUMP]:
            jump = True
    if jump:
        return 1
    # S = H Pp H^T + R = Pp[:m, :m] + R, Cholesky S = L L^T
    L = np.zeros((m, m))
    for a in range(m):
        for b in range(a + 1):
            acc = Pp[a, b] + (step[_R + a] if a == b else 0.0)
            for k in range(b):
                acc -= L[a, k] * L[b, k]
            if a == b:
                if not acc > 0.0:
                    return 2
                L[a, a] = math.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    # K^T = S^-1 (H Pp) = S^-1 Pp[:m, :]: forward and back substitution per column
    KT = np.empty((m, 6))
    for j in range(6):
        for a in range(m):
            acc = Pp[a, j]
            for k in range(a):
                acc -= L[a, k] * KT[k, j]
            KT[a, j] = acc / L[a, a]
        for a in range(m - 1, -1, -1):
            acc = KT[a, j]
            for k in range(a + 1, m):
                acc -= L[k, a] * KT[k, j]
            KT[a, j] = acc / L[a, a]
    # normalised innovation squared y^T S^-1 y = |L^-1 y|^2
    w = np.empty(m)
    nis = 0.0
    for a in range(m):
        acc = y[a]
        for k in range(a):
            acc -= L[a, k] * w[k]
        w[a] = acc / L[a, a]
        nis += w[a] * w[a]
    xn = np.empty(6)
    for i in range(6):
        acc = xp[i]
        for a in range(m):
            acc += KT[a, i] * y[a]
        xn[i] = acc
        if not math.isfinite(acc):
            return 2
    # Joseph form: P = A Pp A^T + K R K^T with A = I - K H
    A = np.zeros((6, 6))
    for i in range(6):
        A[i, i] = 1.0
        for a in range(m):
            A[i, a] -= KT[a, i]
    tmp = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += A[i, k] * Pp[k, j]
            tmp[i, j] = acc
    for i in range(6):
        for j in range(i + 1):
            acc = 0.0
            for k in range(6):
                acc += tmp[i, k] * A[j, k]
            for a in range(m):
                acc += KT[a, i] * step[_R + a] * KT[a, j]
            P[i, j] = acc
            P[j, i] = acc
    for i in range(6):
        x[i] = xn[i]
    step[_NIS] = nis
    return 0


# ---------------------------------------------------------------------------------------------

def _finite(name: str, value, unit: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) \
            or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number ({unit}), got {value!r}")
    return float(value)


def _vec3(name: str, value, unit: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 finite numbers ({unit}), got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) [{unit}], got shape {arr.shape}")
    if not (math.isfinite(arr[0]) and math.isfinite(arr[1]) and math.isfinite(arr[2])):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


class StateEstimator:
    """Extended Kalman filter of the cart state from (noisy) positions and the applied force.

    Parameters
    ----------
    plant : PlantParams
        The nominal model.
    params : Mapping, optional
        Flat ROS-style parameters; the ``estimator.*`` keys are read (others ignored), validated
        against :data:`PARAMS` (an unknown ``estimator.*`` name or a bad value is a ParameterError,
        a ValueError).
    **settings
        The same settings by their short names (``cart_position_std=1e-3``); they override ``params``.

    Examples
    --------
    >>> est = StateEstimator(plant, angle_std=2e-3)               # doctest: +SKIP
    >>> est.reset(t0, q0)                                         # doctest: +SKIP
    >>> est.set_force(t0 + latency, f)       # each command, from when it acts   # doctest: +SKIP
    >>> x_hat = est.update(t, q)             # each sample (positions only)      # doctest: +SKIP
    >>> x_act = est.predict(t + latency)     # the state when the next command acts  # doctest: +SKIP
    """

    name = "estimator"
    PARAMS: Mapping[str, Param] = ESTIMATOR_PARAMS

    def __init__(self, plant: PlantParams, params: Mapping[str, Any] | None = None, **settings):
        if not isinstance(plant, PlantParams):
            raise TypeError(f"plant must be a PlantParams, got {type(plant).__name__}")
        flat = dict(params or {})
        flat.update({f"{self.name}.{k}": v for k, v in settings.items()})
        self.plant = plant
        self.params = parse_params(self.name, self.PARAMS, flat, plant, 0.005)
        pr = self.params
        self._predictor = Predictor(plant, pr["max_step"])
        self._packed = self._predictor.packed
        self._hmax = pr["max_step"]
        self._qc = np.array([pr["cart_accel_noise"], pr["angular_accel_noise"],
                             pr["angular_accel_noise"]]) ** 2
        self._r_pos = np.array([pr["cart_position_std"], pr["angle_std"], pr["angle_std"]]) ** 2
        self._r_vel = np.array([pr["cart_velocity_std"], pr["angular_velocity_std"],
                                pr["angular_velocity_std"]]) ** 2
        self._v0 = np.array([pr["initial_cart_velocity_std"], pr["initial_angular_velocity_std"],
                             pr["initial_angular_velocity_std"]]) ** 2
        self._jump = pr["jump_threshold"]
        self._max_gap = pr["max_gap"]
        self._source = pr["velocity_source"]
        # state (times relative to _t_ref)
        self._x = np.zeros(6)
        self._P = np.eye(6)
        self._step = np.zeros(_STEP_SIZE)
        self._cfg = np.zeros(_CFG_SIZE)
        self._cfg[_HMAX] = self._hmax
        self._cfg[_JUMP] = self._jump
        self._cfg[_QC:_QC + 3] = self._qc
        self._cfg[_HJAC] = max(JACOBIAN_MAX_STEP, self._hmax)
        self._ts = np.zeros(MAX_SCHEDULE)      # force schedule, relative times
        self._fs = np.zeros(MAX_SCHEDULE)
        self._n = 1
        self._t_ref = 0.0
        self._t = 0.0                          # relative time of the estimate
        self._initialised = False
        self._pending_force = 0.0              # set_force before the first sample
        self.resets = 0
        self.last_reset_reason = ""
        self.repeats = 0
        self.nis = math.nan

    # -- the interface ---------------------------------------------------------------------------
    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """Full parameter names (``estimator.<name>``)."""
        return tuple(f"{cls.name}.{n}" for n in cls.PARAMS)

    @classmethod
    def default_params(cls, plant: PlantParams | None = None) -> dict[str, Any]:
        """Full name -> default value (for declaring ROS parameters)."""
        return {f"{cls.name}.{n}": s.resolve_default(plant, 0.005) for n, s in cls.PARAMS.items()}

    def reset(self, t: float, q, qd=None, force: float | None = None) -> np.ndarray:
        """Start the filter at stamp t (s) from positions q (3,) and, if known, rates qd (3,).

        Without qd the rates start at 0 with ``initial_*_velocity_std``.  ``force`` (N): the force
        acting from t (default: the one acting before the reset; at the first, the last one given to
        set_force, else 0).
        Returns the estimate (6,).
        """
        t = _finite("t", t, "s")
        q = _vec3("q", q, "m, rad, rad")
        qd = None if qd is None else _vec3("qd", qd, "m/s, rad/s, rad/s")
        if force is not None:
            f = _finite("force", force, "N")
        else:
            f = self._force_at(self._t) if self._initialised else self._pending_force
        self._reset(t, q, qd, f)
        return self._output(q, qd)

    def set_force(self, t: float, force: float) -> None:
        """The force ``force`` (N) acts on the cart from stamp t (s) on, until the next one.

        Entries starting at or after t are replaced (a newer command supersedes them); a t before
        the current estimate's time counts from that time (the past is already integrated).
        Before the first sample, the force is kept as the one acting at the first reset/update.
        """
        t = _finite("t", t, "s")
        force = _finite("force", force, "N")
        if not self._initialised:
            self._pending_force = force            # the force at the first reset() / update()
            return
        tr = max(t - self._t_ref, self._t)
        self._prune(self._t)
        n = self._n
        while n > 1 and self._ts[n - 1] >= tr:
            n -= 1
        if n == 1 and self._ts[0] >= tr:
            self._ts[0], self._fs[0] = tr, force
        else:
            if n >= MAX_SCHEDULE:
                raise ValueError(f"more than {MAX_SCHEDULE} forces scheduled ahead of the estimate "
                                 f"at {self._t + self._t_ref!r} s: update() with samples, or reset()")
            self._ts[n], self._fs[n] = tr, force
            n += 1
        self._n = n

    def update(self, t: float, q, qd=None, force: float | None = None) -> np.ndarray:
        """Fuse the sample stamped t (s): positions q (3,), optionally rates qd (3,).

        ``force`` (N), if given, is the force that acted over the interval since the previous
        sample (a driver's effort[0]); it replaces the schedule there and acts on from t.  Returns
        the estimate at t (6,): [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s].

        Raises
        ------
        ValueError
            Non-finite values or wrong shapes (nothing is changed).
        StampError
            t before the previous sample's stamp (nothing is changed; call reset()).
        """
        t = _finite("t", t, "s")
        q = _vec3("q", q, "m, rad, rad")
        qd = None if qd is None else _vec3("qd", qd, "m/s, rad/s, rad/s")
        if force is not None:
            force = _finite("force", force, "N")
        if self._source == "estimate":
            qd = None                                   # measured rates are ignored
        if not self._initialised:
            self._reset(t, q, qd, self._pending_force if force is None else force)
            self.last_reset_reason = "first sample"
            return self._output(q, qd)
        tr = t - self._t_ref
        if tr < self._t:
            raise StampError(f"sample stamp {t!r} s is before the previous one "
                             f"({self._t + self._t_ref!r} s): stamps must not go backwards; reset()")
        if tr == self._t:
            self.repeats += 1
            return self._output(q, qd)
        if tr - self._t > self._max_gap:
            gap = tr - self._t
            xp = self._flow(tr) if gap <= MAX_STEPS * self._hmax else None
            qd0 = qd if qd is not None else (xp[3:] if xp is not None and np.all(np.isfinite(xp))
                                             else None)
            self._reset(t, q, qd0, self._force_at(self._t) if force is None else force,
                        measured=qd is not None)
            self.last_reset_reason = (f"gap of {gap:.4g} s between samples > max_gap "
                                      f"{self._max_gap:g} s at t = {t!r} s")
            return self._output(q, qd)
        if force is not None:
            self._prune(self._t)
            # the reported force over (t_prev, t], then on from t (later planned entries kept)
            keep = [(s, f) for s, f in zip(self._ts[:self._n], self._fs[:self._n]) if s > tr]
            self._ts[0], self._fs[0] = self._t, force
            for i, (s, f) in enumerate(keep[:MAX_SCHEDULE - 1]):
                self._ts[i + 1], self._fs[i + 1] = s, f
            self._n = 1 + len(keep[:MAX_SCHEDULE - 1])
        st = self._step
        st[_T0], st[_T1], st[_N] = self._t, tr, self._n
        st[_Z:_Z + 3] = q
        st[_R:_R + 3] = self._r_pos
        if qd is not None:
            st[_M] = 6
            st[_Z + 3:_Z + 6] = qd
            st[_R + 3:_R + 6] = self._r_vel
        else:
            st[_M] = 3
        code = ekf_step(self._packed, self._cfg, self._x, self._P, self._ts, self._fs, st)
        if code == 1:
            self._reset(t, q, qd, self._force_at(tr))
            self.last_reset_reason = (f"position innovation beyond jump_threshold "
                                      f"{self._jump:g} at t = {t!r} s (a reset or re-homed driver)")
            return self._output(q, qd)
        if code == 2:
            self._reset(t, q, qd, self._force_at(tr))
            self.last_reset_reason = f"the filter became non-finite at t = {t!r} s"
            return self._output(q, qd)
        self.nis = float(st[_NIS])
        # follow the measured branch of the angles (the driver's convention)
        for i in (1, 2):
            k = round((q[i] - self._x[i]) / _TWO_PI)
            if k:
                self._x[i] += _TWO_PI * k
        self._t = tr
        self._prune(tr)
        return self._output(q, qd)

    def predict(self, t: float) -> np.ndarray:
        """The state at stamp t (s) >= the estimate's, under the force schedule; no state change."""
        if not self._initialised:
            raise RuntimeError("predict() before the first reset() or update()")
        t = _finite("t", t, "s")
        tr = t - self._t_ref
        if tr < self._t:
            raise ValueError(f"predict({t!r}) is before the estimate's time "
                             f"{self._t + self._t_ref!r} s")
        if tr - self._t > MAX_STEPS * self._hmax:
            raise ValueError(f"predict({t!r}): horizon {tr - self._t:g} s exceeds {MAX_STEPS} steps "
                             f"of {self._hmax:g} s")
        return self._flow(tr)

    # -- read-only views -------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """The estimate (6,) at :attr:`t` (a copy)."""
        return self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """The error covariance (6, 6) of :attr:`x` (a copy)."""
        return self._P.copy()

    @property
    def std(self) -> np.ndarray:
        """Standard deviations (6,) of the estimate's components."""
        return np.sqrt(np.diag(self._P))

    @property
    def t(self) -> float:
        """Stamp (s) of the estimate (NaN before the first sample)."""
        return self._t + self._t_ref if self._initialised else math.nan

    @property
    def initialised(self) -> bool:
        return self._initialised

    # -- internals -------------------------------------------------------------------------------
    def _reset(self, t, q, qd, force, measured: bool | None = None):
        self._t_ref = t
        self._t = 0.0
        self._x[:3] = q
        self._x[3:] = 0.0 if qd is None else qd
        measured = (qd is not None) if measured is None else measured
        self._P[:] = 0.0
        self._P[[0, 1, 2], [0, 1, 2]] = self._r_pos
        self._P[[3, 4, 5], [3, 4, 5]] = self._r_vel if measured else self._v0
        self._ts[0], self._fs[0], self._n = 0.0, float(force), 1
        if self._initialised:
            self.resets += 1
        self._initialised = True
        self.nis = math.nan

    def _force_at(self, tr: float) -> float:
        j = 0
        while j + 1 < self._n and self._ts[j + 1] <= tr:
            j += 1
        return float(self._fs[j])

    def _prune(self, tr: float) -> None:
        """Drop schedule entries that ended by tr (keep the one acting at tr)."""
        j = 0
        while j + 1 < self._n and self._ts[j + 1] <= tr:
            j += 1
        if j:
            n = self._n - j
            self._ts[:n] = self._ts[j:self._n]
            self._fs[:n] = self._fs[j:self._n]
            self._n = n

    def _flow(self, tr: float) -> np.ndarray:
        out = np.empty(6)
        flow_into(self._packed, self._x, self._t, tr, self._ts, self._fs, self._n, self._hmax, out)
        return out

    def _output(self, q, qd) -> np.ndarray:
        out = self._x.copy()
        if self._source == "pass" and qd is not None:
            out[:3] = q
            out[3:] = qd
        return out


def warm_up(plant: PlantParams) -> float:
    """Compile (or load from numba's cache) every kernel the estimator and the predictor use.

    The first call of a kernel in a process compiles it (seconds on a cold cache, ~0.1 s to load a
    cached one); a node calls this at start-up, before its control loop.  Returns the wall time, s.
    """
    import time

    start = time.perf_counter()
    est = StateEstimator(plant)
    est.reset(0.0, np.zeros(3))
    est.set_force(0.002, 1.0)
    est.update(0.005, np.zeros(3))
    est.update(0.01, np.zeros(3), np.zeros(3), force=0.0)
    est.predict(0.02)
    Predictor(plant).predict(np.zeros(6), 0.0, 0.01, [(0.0, 0.0), (0.005, 1.0)])
    return time.perf_counter() - start

