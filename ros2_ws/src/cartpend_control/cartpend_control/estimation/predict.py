r"""State prediction under the commands in flight, for latency compensation.

A command computed from the state stamped t0 acts only later (the evaluation, the transport, the
driver's hold).  To compute it for the time it will act, the controller predicts the state at
t1 >= t0 from the measured (or estimated) state at t0 under the force that acts in between: a
piecewise-constant *force schedule*, a short list of ``(t_start, force)`` pairs (s, N), each force
acting from its ``t_start`` until the next one starts, the last one held.  The first ``t_start`` must
be <= t0 (the force acting at t0 must be known).

The model is the controller's nominal model, the full equations of
:mod:`cartpend_sim.model.dynamics` (H, Coriolis, gravity, viscous friction, springs; no rail end
stops), integrated with classical RK4 in the compiled kernels of :mod:`cartpend_sim.model.fast`.
Every interval between two switching times (and t0, t1) is cut into the fewest equal steps no longer
than ``max_step`` (default 1 ms), so the steps land exactly on every switch and the result has the
global error O(h^4) of RK4 (measured order 4.0 in ``tests/unit/test_predict.py``; a step that
straddled a switch would make it O(h)).  A horizon of zero returns the state unchanged.

The whole prediction is one call into a compiled loop (no Python per step): about 1-2 us for a
10 ms horizon on this project's machine (``bench/bench_estimator.py``).

Never imports rclpy.

Examples
--------
>>> pred = Predictor(plant)                       # doctest: +SKIP
>>> # state stamped 10.000 s; the last command (3 N) acts until 10.004 s, the new one (5 N) after
>>> x_act = pred.predict(x, 10.000, 10.009, [(9.995, 3.0), (10.004, 5.0)])   # doctest: +SKIP
"""
from __future__ import annotations

import math
import numbers

import numpy as np
from numba import njit

from cartpend_sim.model import fast
from cartpend_sim.model.jit_cache import ensure_writable
from cartpend_sim.model.params import PlantParams

ensure_writable(__file__)     # numba's cache: usable, or one line (jit_cache)

__all__ = ["Predictor", "predict_state", "DEFAULT_MAX_STEP", "MAX_SCHEDULE", "MAX_STEPS", "flow6", "flow_into"]

#: RK4 step bound, s
DEFAULT_MAX_STEP = 1e-3
#: most (t_start, force) pairs a schedule may hold
MAX_SCHEDULE = 64
#: most RK4 steps one prediction may take (a horizon of 10 s at 1 ms); more is a mistake
MAX_STEPS = 10_000


# ---------------------------------------------------------------------------------------------
# compiled kernels (also used by cartpend_control.estimation.estimator)

@njit(cache=True, error_model="numpy")
def _n_steps(length, hmax):
    """Fewest equal steps no longer than hmax over an interval of this length (>= 1)."""
    n = int(math.ceil(length / hmax * (1.0 - 1e-12)))
    return n if n > 1 else 1


@njit(cache=True, error_model="numpy")
def flow6(c, x0, x1, x2, x3, x4, x5, t0, t1, ts, fs, n, hmax):
    """RK4 flow from (t0, x) to t1 under the schedule (ts[:n], fs[:n]); 6 scalars out.

    ts must be non-decreasing with ts[0] <= t0 (checked by the callers).
    """
    if not t1 > t0:
        return x0, x1, x2, x3, x4, x5
    # the force acting at t0: the last entry with ts[j] <= t0
    j = 0
    while j + 1 < n and ts[j + 1] <= t0:
        j += 1
    ta = t0
    while ta < t1:
        tb = t1
        if j + 1 < n and ts[j + 1] < t1:
            tb = ts[j + 1]
        f = fs[j]
        length = tb - ta
        if length > 0.0:
            k = _n_steps(length, hmax)
            h = length / k
            for _ in range(k):
                x0, x1, x2, x3, x4, x5 = fast.rk4_scalar(c, x0, x1, x2, x3, x4, x5, f, h)
        ta = tb
        if j + 1 < n and ts[j + 1] <= ta:
            j += 1
    return x0, x1, x2, x3, x4, x5


@njit(cache=True, error_model="numpy")
def flow_into(packed, x, t0, t1, ts, fs, n, hmax, out):
    c = fast.unpack(packed)
    out[0], out[1], out[2], out[3], out[4], out[5] = flow6(
        c, x[0], x[1], x[2], x[3], x[4], x[5], t0, t1, ts, fs, n, hmax)


# ---------------------------------------------------------------------------------------------

def _finite(name: str, value, unit: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) \
            or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number ({unit}), got {value!r}")
    return float(value)


def _state6(x) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"state must be 6 finite numbers [q1 q2 q3 q1' q2' q3'], got {x!r}") from None
    if arr.shape != (6,):
        raise ValueError(f"state must have shape (6,) = [q1 q2 q3 q1' q2' q3'], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"state must be finite, got {arr}")
    return np.ascontiguousarray(arr)


class Predictor:
    """Predicts the plant state under a piecewise-constant force (RK4, compiled).

    Parameters
    ----------
    plant : PlantParams
        The nominal model (the controller's).
    max_step : float
        Upper bound of the RK4 step, s (0 < max_step <= 0.01; default 1 ms).

    Notes
    -----
    The instance keeps its schedule buffers and output array preallocated, so a prediction
    allocates one (6,) result.  Not thread-safe (one instance per thread).
    """

    def __init__(self, plant: PlantParams, max_step: float = DEFAULT_MAX_STEP):
        if not isinstance(plant, PlantParams):
            raise TypeError(f"plant must be a PlantParams, got {type(plant).__name__}")
        max_step = _finite("max_step", max_step, "s")
        if not 0.0 < max_step <= 0.01:
            raise ValueError(f"max_step must be in (0, 0.01] s, got {max_step!r}")
        self.plant = plant
        self.max_step = max_step
        self.packed = fast.pack(plant)          # no end stops: the nominal model
        self._ts = np.zeros(MAX_SCHEDULE)
        self._fs = np.zeros(MAX_SCHEDULE)
        self._out = np.zeros(6)

    def _load_schedule(self, t0: float, schedule) -> int:
        """Validate the schedule into the buffers; returns its length.

        A plain Python loop: for the few pairs of a schedule it is several times cheaper than
        numpy's checks (this runs every control period).
        """
        if isinstance(schedule, numbers.Real) and not isinstance(schedule, (bool, np.bool_)):
            self._ts[0] = t0
            self._fs[0] = _finite("force", schedule, "N")
            return 1

        def bad(why: str):
            return ValueError("force_schedule must be a force (N) or a list of 1 to "
                              f"{MAX_SCHEDULE} (t_start s, force N) pairs with finite values and "
                              f"non-decreasing t_start: {why}, got {schedule!r}")

        try:
            n = len(schedule)
        except TypeError:
            raise bad("not a sequence") from None
        if not 1 <= n <= MAX_SCHEDULE:
            raise bad(f"{n} pairs")
        ts, fs = self._ts, self._fs
        prev = -math.inf
        for i in range(n):
            try:
                ta, fa = schedule[i]
                ta, fa = float(ta), float(fa)
            except (TypeError, ValueError):
                raise bad(f"entry {i} is not a (t_start, force) pair") from None
            if not (math.isfinite(ta) and math.isfinite(fa)):
                raise bad(f"entry {i} is not finite")
            if ta < prev:
                raise bad(f"t_start of entry {i} ({ta!r} s) is before that of entry {i - 1}")
            ts[i] = prev = ta
            fs[i] = fa
        if ts[0] > t0:
            raise ValueError(f"force_schedule starts at {ts[0]!r} s, after t0 = {t0!r} s: the force "
                             "acting at t0 must be given (its start may be any time <= t0)")
        return n

    def predict(self, x, t0: float, t1: float, force_schedule) -> np.ndarray:
        """The state at t1 from state x at t0 under ``force_schedule``.

        Parameters
        ----------
        x : array_like (6,)
            State at t0 [m, rad, rad, m/s, rad/s, rad/s].
        t0, t1 : float
            Times, s, with t1 >= t0 (t1 - t0 at most MAX_STEPS * max_step).
        force_schedule : float or sequence of (t_start, force)
            A constant force (N), or (t_start s, force N) pairs with non-decreasing t_start,
            the first <= t0; each force acts from its t_start until the next, the last is held.

        Returns
        -------
        numpy.ndarray (6,)
            A new array; x itself (a copy) when t1 == t0.

        Raises
        ------
        ValueError
            Non-finite or malformed input, t1 < t0, a schedule that starts after t0.
        FloatingPointError
            If the prediction is not finite (a state far outside the model's range).
        """
        x = _state6(x)
        t0 = _finite("t0", t0, "s")
        t1 = _finite("t1", t1, "s")
        if t1 < t0:
            raise ValueError(f"t1 = {t1!r} s must be >= t0 = {t0!r} s (no prediction backwards)")
        if (t1 - t0) > MAX_STEPS * self.max_step:
            raise ValueError(f"horizon t1 - t0 = {t1 - t0:g} s exceeds {MAX_STEPS} steps of "
                             f"{self.max_step:g} s")
        n = self._load_schedule(t0, force_schedule)
        if t1 == t0:
            return x.copy()
        flow_into(self.packed, x, t0, t1, self._ts, self._fs, n, self.max_step, self._out)
        if not np.all(np.isfinite(self._out)):
            raise FloatingPointError(f"the prediction from {x} over {t1 - t0:g} s is not finite")
        return self._out.copy()

    __call__ = predict


def predict_state(plant: PlantParams, x, t0: float, t1: float, force_schedule,
                  max_step: float = DEFAULT_MAX_STEP) -> np.ndarray:
    """One-off :meth:`Predictor.predict` (builds a Predictor each call; keep one in a loop)."""
    return Predictor(plant, max_step).predict(x, t0, t1, force_schedule)
