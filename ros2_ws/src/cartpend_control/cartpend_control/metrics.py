"""Figures of one closed-loop run: pure functions of the sampled states and the applied forces.

The criteria of the RealAIGym double-pendulum leaderboards (swing-up success, swing-up time, energy,
torque cost, torque smoothness, velocity cost; https://github.com/dfki-ric-underactuated-lab/
real_ai_gym_leaderboard), written for the cart (the actuated coordinate is the cart, its "torque" the
cart force F), plus the figures this project reports for its rig: peak force, cart travel, time in
saturation, rail contact.

Conventions (those of the project's closed loops: ``cartpend_bringup.evaluate_run.closed_loop`` and
the benchmarks):

* ``x`` (K+1, 6): the plant state ``[q1 q2 q3 q1' q2' q3']`` at ``t_k = k dt``, k = 0..K;
* ``f`` (K,): the force applied on ``[t_k, t_k+1)`` (N, after every limit: zero-order hold);
* ``dt``: the sample (control) period, s.

Integrals are the left Riemann sums of the sampled signals, ``sum_k g(x_k, f_k) dt``: exact for the
force terms under the zero-order hold, and the same rule as the benchmarks' ``energy_used_J``.

Swing-up criterion (the project's one, :func:`time_to_upright`, used by the benchmarks, the command line
and the tests): the swing-up time is the first sample time from which ``|wrap(q2 - pi)|`` and
``|wrap(q3)|`` stay below ``tol`` (0.05 rad) for ``hold`` (2 s) (inf if never).  The leaderboards' own
criterion is a height threshold on the bob that must hold to the end; :func:`run_metrics` reports both
ways of ending upright: ``upright_at_end`` (the last ``hold`` seconds upright) next to the swing-up time.

Success (``success``): ``criterion="within"``: swung up (the time above) no later than ``within``
seconds and the cart never at an end stop (``max |q1| < rail_length / 2``); ``criterion="final"``:
upright for the last ``hold`` seconds of the run and never at an end stop. bench_trajopt / bench_nmpc
use the first with ``within = 2.5``, bench_controllers the second.

Every function takes plain numpy arrays and returns Python floats/bools; none simulates.
"""
from __future__ import annotations

import math

import numpy as np

from cartpend_sim.model.angles import wrap_angle

#: metric names returned by :func:`run_metrics`, in order, with their units
METRICS = {
    "success": "-",
    "swingup_time_s": "s",
    "upright_at_end": "-",
    "on_rail": "-",
    "energy_J": "J",
    "force_squared_integral_N2s": "N^2 s",
    "force_smoothness_N": "N",
    "velocity_cost": "SI^2 s",
    "peak_force_N": "N",
    "cart_travel_m": "m",
    "max_abs_q1_m": "m",
    "saturation_time_s": "s",
    "saturation_fraction": "-",
}


def _check(x, f, dt):
    x = np.asarray(x, dtype=float)
    f = np.asarray(f, dtype=float)
    if x.ndim != 2 or x.shape[1] != 6 or x.shape[0] < 2:
        raise ValueError(f"x must have shape (K+1, 6) with K >= 1, got {x.shape}")
    if f.shape != (x.shape[0] - 1,):
        raise ValueError(f"f must have shape (K,) = ({x.shape[0] - 1},) for x of shape {x.shape}, "
                         f"got {f.shape}")
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 s, got {dt!r}")
    return x, f, float(dt)


def upright_mask(x, tol: float = 0.05) -> np.ndarray:
    """(K+1,) bool: both arms within ``tol`` rad of upright (q2 = pi, q3 = 0), angles wrapped."""
    x = np.asarray(x, dtype=float)
    return (np.abs(wrap_angle(x[:, 1] - math.pi)) < tol) & (np.abs(wrap_angle(x[:, 2])) < tol)


def time_to_upright(t, x, hold: float = 2.0, tol: float = 0.05) -> float:
    """The swing-up criterion: the first sample time ``t_k`` from which every sample in
    ``[t_k, t_k + hold]`` has both arms within ``tol`` rad of upright (:func:`upright_mask`) and the
    data reach ``t_k + hold``; ``inf`` if there is none.

    ``t`` (n,) increasing sample times, s (any spacing: a recorded bag, a resampled run); ``x`` (n, 6)
    the states there.  The window's end is taken with a tolerance of 1e-9 of ``hold`` so that equally
    spaced samples ``t_k = k dt`` close it at sample ``k + round(hold / dt)``.
    """
    t = np.asarray(t, dtype=float)
    ok = upright_mask(x, tol)
    if t.shape != ok.shape:
        raise ValueError(f"t must have one time per state: {t.shape} times, {ok.shape[0]} states")
    slack = 1e-9 * max(hold, 1.0)
    # the window of sample k ends at the last sample within t_k + hold; it must reach t_k + hold
    end = np.searchsorted(t, t + hold + slack, side="right")
    reaches = t[-1] >= t + hold - slack if t.size else np.zeros(0, dtype=bool)
    count = np.concatenate(([0], np.cumsum(ok, dtype=np.int64)))
    full = ok & reaches & (count[end] - count[np.arange(t.size)] == end - np.arange(t.size))
    k = np.flatnonzero(full)
    return float(t[k[0]]) if k.size else math.inf


def swingup_time(x, dt: float, hold: float = 2.0, tol: float = 0.05) -> float:
    """:func:`time_to_upright` of states sampled at ``t_k = k dt``."""
    x = np.asarray(x, dtype=float)
    return time_to_upright(np.arange(x.shape[0]) * float(dt), x, hold, tol)


def upright_at_end(x, dt: float, hold: float = 2.0, tol: float = 0.05) -> bool:
    """Both arms within ``tol`` of upright at each of the last ``hold / dt`` samples."""
    n = int(round(hold / dt))
    return bool(upright_mask(np.asarray(x)[-n:], tol).all())


def upright_through_end(t, x, hold: float = 2.0, tol: float = 0.05) -> bool:
    """:func:`upright_at_end` for samples at any times ``t`` (n,): both arms within ``tol`` of upright
    at every sample of the last ``hold`` seconds, and the data cover them."""
    t = np.asarray(t, dtype=float)
    if t.size == 0 or t[-1] - t[0] < hold - 1e-9 * max(hold, 1.0):
        return False
    tail = t >= t[-1] - hold - 1e-9 * max(hold, 1.0)
    return bool(upright_mask(np.asarray(x, dtype=float)[tail], tol).all())


def energy(x, f, dt: float) -> float:
    """Mechanical energy the actuator spent, ``sum |f_k q1'_k| dt`` (J): the leaderboards' energy
    criterion (there ``sum |tau dq| dt`` over the actuated joint)."""
    x, f, dt = _check(x, f, dt)
    return float(np.sum(np.abs(f * x[:-1, 3])) * dt)


def force_squared_integral(f, dt: float) -> float:
    """``int F^2 dt = sum f_k^2 dt`` (N^2 s): the leaderboards' torque cost ``u'Ru`` with R = 1,
    integrated over time (exact under the zero-order hold)."""
    f = np.asarray(f, dtype=float)
    return float(np.sum(f * f) * dt)


def force_smoothness(f) -> float:
    """Standard deviation of the successive force changes ``f_{k+1} - f_k`` (N; the leaderboards'
    torque smoothness); 0 for fewer than two samples."""
    f = np.asarray(f, dtype=float)
    return float(np.std(np.diff(f))) if f.size >= 2 else 0.0


def velocity_cost(x, dt: float) -> float:
    """``sum q'_k' Q q'_k dt`` with Q = identity on ``[q1' q2' q3']`` (m^2/s and rad^2/s summed, as
    the leaderboards' velocity cost sums every joint rate squared), over the samples k = 0..K-1."""
    x = np.asarray(x, dtype=float)
    v = x[:-1, 3:6]
    return float(np.sum(v * v) * dt)


def saturation(f, dt: float, force_limit: float, rel_tol: float = 1e-9) -> tuple[float, float]:
    """(time, fraction) of the periods whose applied force is at the limit, ``|f| >= force_limit``
    less a relative ``rel_tol`` (s, -)."""
    f = np.asarray(f, dtype=float)
    at = np.abs(f) >= force_limit * (1.0 - rel_tol)
    return float(np.count_nonzero(at) * dt), float(at.mean()) if f.size else 0.0


def wilson_interval(successes: int, runs: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (default 95 %): (low, high); (0, 1) for 0 runs."""
    if runs <= 0:
        return 0.0, 1.0
    p = successes / runs
    d = 1.0 + z * z / runs
    centre = (p + z * z / (2 * runs)) / d
    half = z * math.sqrt(p * (1.0 - p) / runs + z * z / (4 * runs * runs)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def run_metrics(x, f, dt: float, *, force_limit: float, rail_length: float | None = None,
                hold: float = 2.0, tol: float = 0.05, within: float | None = None,
                criterion: str = "within") -> dict:
    """Every figure of one run (the keys of :data:`METRICS`), see the module docstring.

    x (K+1, 6) states at k dt, f (K,) applied forces (N), dt (s); ``force_limit`` (N) for the time in
    saturation; ``rail_length`` (m, total; None: no rail) for ``on_rail``; ``hold``/``tol`` the
    swing-up criterion; ``criterion`` "within" (swing-up no later than ``within`` s, None: at any time)
    or "final" (upright for the last ``hold`` s).
    """
    x, f, dt = _check(x, f, dt)
    if criterion not in ("within", "final"):
        raise ValueError(f"criterion must be 'within' or 'final', got {criterion!r}")
    ts = swingup_time(x, dt, hold, tol)
    end = upright_at_end(x, dt, hold, tol)
    q1 = x[:, 0]
    max_q1 = float(np.max(np.abs(q1)))
    on_rail = bool(rail_length is None or max_q1 < rail_length / 2.0)
    if criterion == "within":
        success = bool(math.isfinite(ts) and (within is None or ts <= within) and on_rail)
    else:
        success = bool(end and on_rail)
    sat_t, sat_frac = saturation(f, dt, force_limit)
    return {
        "success": success,
        "swingup_time_s": ts,
        "upright_at_end": end,
        "on_rail": on_rail,
        "energy_J": energy(x, f, dt),
        "force_squared_integral_N2s": force_squared_integral(f, dt),
        "force_smoothness_N": force_smoothness(f),
        "velocity_cost": velocity_cost(x, dt),
        "peak_force_N": float(np.max(np.abs(f))),
        "cart_travel_m": float(q1.max() - q1.min()),
        "max_abs_q1_m": max_q1,
        "saturation_time_s": sat_t,
        "saturation_fraction": sat_frac,
    }
