"""cartpend_control.estimator: the EKF against exact solutions of the lab plant.

The truth is an accurate integration (scipy DOP853, rtol = atol = 1e-11, restarted at every force
switch) of the lab preset under a known piecewise-constant force; the estimator sees only its
positions (exact, or with 0.5 mm / 1 mrad of Gaussian noise from a fixed seed) at 200 Hz, regular or
with jitter and a dropped sample.  Figures in the assertions are measured (docs/estimator.md describes them).
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_sim.model import fast
from cartpend_sim.model.params import ParameterError

from cartpend_control.estimation.estimator import StampError, StateEstimator
from cartpend_control.estimation.predict import Predictor

LAB = load_preset("lab")[0]
DT = 0.005
X0 = np.array([0.0, 0.6, -0.3, 0.1, 1.0, 0.5])       # swinging; the filter starts without its rates
NOISE = np.array([5e-4, 1e-3, 1e-3])                 # m, rad, rad
DOC = Path(__file__).resolve().parents[2] / "docs" / "parameters.md"


def force_signal(t):
    """The known force, N: two sines (from X0 the cart travels 0.73 m on a rail without stops, the
    arms swing up to 1.6 rad at up to 13 and 36 rad/s: a hard case)."""
    return 8.0 * math.sin(2 * math.pi * 0.8 * t) + 4.0 * math.sin(2 * math.pi * 2.3 * t + 1.0)


def truth(times, switches, forces, x0=X0, p=LAB):
    """States at `times` under force forces[i] from switches[i] (switches[0] <= times[0])."""
    fp = fast.FastPlant(p)
    cuts = np.unique(np.concatenate([times, [s for s in switches if times[0] < s < times[-1]]]))
    out = {float(times[0]): np.array(x0, dtype=float)}
    y = np.array(x0, dtype=float)
    for a, b in zip(cuts[:-1], cuts[1:]):
        f = forces[np.searchsorted(switches, a, side="right") - 1]
        sol = solve_ivp(lambda t, z: fp.rhs(z, f), (a, b), y, method="DOP853", rtol=1e-11, atol=1e-11)
        assert sol.success
        y = sol.y[:, -1]
        out[float(b)] = y
    return np.array([out[float(t)] for t in times])


def run_filter(est, times, X, forces_over, noise=None, velocities=None):
    """Feed the samples; forces_over[k] = force over (t_{k-1}, t_k] (None: use the schedule)."""
    n = len(times)
    q = X[:, :3] + (0.0 if noise is None else noise)
    out = np.empty((n, 6))
    covs = []
    for k in range(n):
        qd = None if velocities is None else velocities[k]
        f = None if forces_over is None or k == 0 else forces_over[k]
        out[k] = est.update(times[k], q[k], qd, force=f)
        covs.append(est.covariance)
    return out, np.array(covs)


@pytest.fixture(scope="module")
def regular():
    """2.5 s at 200 Hz, the force held over each sample interval (a zero-order-hold controller)."""
    times = np.round(np.arange(0.0, 2.5 + 1e-9, DT), 12)
    forces = np.array([force_signal(t) for t in times])
    X = truth(times, times, forces)
    return times, forces, X


@pytest.fixture(scope="module")
def jittered():
    """2.5 s, sample intervals uniform in [3, 7] ms, sample 200 dropped; force held per interval."""
    rng = np.random.default_rng(7)
    steps = rng.uniform(0.003, 0.007, 520)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    times = times[times <= 2.5]
    forces = np.array([force_signal(t) for t in times])
    X = truth(times, times, forces)
    keep = np.ones(len(times), bool)
    keep[200] = False                       # dropped: the next interval is two long
    return times, forces, X, keep


def noise(n, seed=3):
    return np.random.default_rng(seed).standard_normal((n, 3)) * NOISE


# ---- convergence on exact data -------------------------------------------------------------

def test_noise_free_position_only_converges_to_the_true_velocities(regular):
    times, forces, X = regular
    est = StateEstimator(LAB)
    over = np.concatenate([[0.0], forces[:-1]])         # force over (t_{k-1}, t_k]
    xh, _ = run_filter(est, times, X, over)
    err = np.abs(xh - X)
    assert np.max(err[0, 3:]) > 0.09                    # it starts with the rates unknown (0)
    settled = times >= 0.1                              # settling time 0.1 s (20 samples)
    # measured: 3.5e-7 m/s, 5.3e-6 rad/s after 0.1 s (1.2e-4 rad/s after 0.05 s); positions 2e-8
    assert np.max(err[settled, 3]) < 1e-6, np.max(err[settled, 3])
    assert np.max(err[settled, 4:6]) < 1e-4, np.max(err[settled, 4:6])
    assert np.max(err[settled, :3]) < 1e-6


def test_jitter_and_a_dropped_sample_still_converge(jittered):
    times, forces, X, keep = jittered
    est = StateEstimator(LAB)
    # the filter gets the force schedule (each force from its switch time), as a controller that
    # knows its own commands does: so the dropped sample's interval has a switch inside it
    for k in np.flatnonzero(keep):
        if k > 0:
            prev = np.flatnonzero(keep[:k])[-1]
            for j in range(prev, k):
                est.set_force(times[j], forces[j])
        else:
            est.reset(times[0], X[0, :3], force=forces[0])
            continue
        xh = est.update(times[k], X[k, :3])
        if times[k] >= 0.1:
            e = np.abs(xh - X[k])
            assert np.max(e[3]) < 1e-6 and np.max(e[4:]) < 1e-4, (k, times[k], e)
    assert est.resets == 0


def test_force_switch_inside_the_interval_latency(regular):
    """Commands act 2 ms after the sample (transport, hold); set_force tells the filter when."""
    times = regular[0][:300]
    forces = regular[1][:300]
    lat = 0.002
    switches = np.concatenate([[-1.0], times + lat])
    fvals = np.concatenate([[0.0], forces])
    X = truth(times, switches, fvals)
    errs = {}
    for label, shift in (("told", lat), ("wrong timing", 0.0)):
        est = StateEstimator(LAB)
        est.reset(times[0], X[0, :3], force=0.0)
        worst = 0.0
        for k in range(len(times)):
            if k:
                xh = est.update(times[k], X[k, :3])
                if times[k] >= 0.1:
                    worst = max(worst, float(np.max(np.abs(xh - X[k])[3:])))
            est.set_force(times[k] + shift, forces[k])
        errs[label] = worst
    assert errs["told"] < 1e-4, errs
    assert errs["wrong timing"] > 30 * errs["told"], errs


# ---- noise --------------------------------------------------------------------------------

def finite_difference_rms(times, X, q_noisy, start):
    """RMS error of the backward difference (q_k - q_{k-1}) / dt against the true rates at t_k."""
    fd = np.diff(q_noisy, axis=0) / np.diff(times)[:, None]
    e = fd - X[1:, 3:]
    return np.sqrt(np.mean(e[start - 1:] ** 2, axis=0))


def test_noisy_positions_velocity_rms_beats_finite_differences(regular):
    times, forces, X = regular
    nz = noise(len(times))
    est = StateEstimator(LAB)
    over = np.concatenate([[0.0], forces[:-1]])
    xh, covs = run_filter(est, times, X, over, noise=nz)
    start = int(round(0.5 / DT))
    rms = np.sqrt(np.mean((xh[start:, 3:] - X[start:, 3:]) ** 2, axis=0))
    fd = finite_difference_rms(times, X, X[:, :3] + nz, start)
    # measured with the defaults (seed 3)
    assert rms[0] < 0.015 and np.all(rms[1:] < 0.06), rms
    assert np.all(rms < 0.25 * fd), (rms, fd)
    # the positions are filtered too: better than the raw measurement
    prms = np.sqrt(np.mean((xh[start:, :3] - X[start:, :3]) ** 2, axis=0))
    assert np.all(prms < NOISE), prms
    # consistency: the error stays within 3 standard deviations nearly always (the process noise
    # is set for model errors, so on the exact model the filter is cautious)
    std = np.sqrt(np.einsum("kii->ki", covs))
    inside = np.abs(xh - X)[start:] < 3 * std[start:]
    assert inside.mean() > 0.97, inside.mean(axis=0)


def test_noisy_jittered_with_a_dropped_sample(jittered):
    times, forces, X, keep = jittered
    nz = noise(len(times), seed=11)
    est = StateEstimator(LAB)
    xs = []
    for k in np.flatnonzero(keep):
        if k == 0:
            est.reset(times[0], X[0, :3] + nz[0], force=forces[0])
            xs.append(est.x)
            continue
        prev = np.flatnonzero(keep[:k])[-1]
        for j in range(prev, k):
            est.set_force(times[j], forces[j])
        xs.append(est.update(times[k], X[k, :3] + nz[k]))
    xh = np.array(xs)
    Xk = X[keep]
    late = times[keep] >= 0.5
    rms = np.sqrt(np.mean((xh[late, 3:] - Xk[late, 3:]) ** 2, axis=0))
    assert rms[0] < 0.015 and np.all(rms[1:] < 0.06), rms


def test_covariance_stays_symmetric_positive_definite(regular):
    times, forces, X = regular
    est = StateEstimator(LAB)
    over = np.concatenate([[0.0], forces[:-1]])
    _, covs = run_filter(est, times, X, over, noise=noise(len(times), seed=5))
    assert np.array_equal(covs, np.transpose(covs, (0, 2, 1)))
    assert np.min(np.linalg.eigvalsh(covs)) > 0.0
    # and it settles: the steady-state velocity std is far below the initial 1 m/s, 10 rad/s
    assert np.all(np.sqrt(np.diagonal(covs[-1])[3:]) < [0.05, 0.2, 0.2])


# ---- measured velocities ----------------------------------------------------------------------

@pytest.mark.parametrize("source", ["fuse", "pass", "estimate"])
def test_measured_velocities(regular, source):
    times, forces, X = regular
    times, forces, X = times[:200], forces[:200], X[:200]
    rng = np.random.default_rng(2)
    vstd = np.array([0.01, 0.02, 0.02])
    vel = X[:, 3:] + rng.standard_normal((len(times), 3)) * vstd
    nz = noise(len(times), seed=4)
    est = StateEstimator(LAB, velocity_source=source)
    over = np.concatenate([[0.0], forces[:-1]])
    xh, _ = run_filter(est, times, X, over, noise=nz, velocities=vel)
    late = slice(40, None)
    rms = np.sqrt(np.mean((xh[late, 3:] - X[late, 3:]) ** 2, axis=0))
    ref, _ = run_filter(StateEstimator(LAB), times, X, over, noise=nz)     # position-only
    rms_ref = np.sqrt(np.mean((ref[late, 3:] - X[late, 3:]) ** 2, axis=0))
    if source == "pass":
        np.testing.assert_array_equal(xh[:, 3:], vel)
        np.testing.assert_array_equal(xh[:, :3], X[:, :3] + nz)
    elif source == "fuse":
        # better than either source alone: the measured rates and the position-only estimate
        # (measured: [0.0074, 0.019, 0.018] against vstd [0.01, 0.02, 0.02], position-only ~0.05)
        assert np.all(rms < vstd) and np.all(rms < 0.8 * rms_ref), (rms, rms_ref)
    else:
        np.testing.assert_array_equal(xh, ref)                 # ignored: position-only


# ---- predict, set_force, stamps ------------------------------------------------------------------

def test_predict_does_not_change_the_filter(regular):
    times, forces, X = regular
    est = StateEstimator(LAB)
    est.reset(0.0, X[0, :3], X[0, 3:])
    for k in range(1, 30):
        est.update(times[k], X[k, :3], force=forces[k - 1])
    est.set_force(times[29] + 0.002, 7.0)
    x, P, t = est.x, est.covariance, est.t
    np.testing.assert_array_equal(est.predict(t), x)
    y = est.predict(t + 0.008)
    ref = Predictor(LAB).predict(x, t, t + 0.008, [(t, forces[28]), (t + 0.002, 7.0)])
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-12)
    assert np.array_equal(est.x, x) and np.array_equal(est.covariance, P) and est.t == t
    with pytest.raises(ValueError, match="before"):
        est.predict(t - 0.001)


def test_stamps_repeat_backwards_gap_and_jump():
    est = StateEstimator(LAB)
    q = np.array([0.01, 0.2, -0.1])
    x0 = est.update(10.0, q)                                   # first sample initialises
    assert est.initialised and est.t == 10.0 and est.last_reset_reason == "first sample"
    np.testing.assert_array_equal(x0[:3], q)
    x1 = est.update(10.005, q)
    # a repeated stamp (lockstep re-send) changes nothing
    assert np.array_equal(est.update(10.005, q), x1) and est.repeats == 1
    # backwards: StampError (a ValueError), nothing changed
    P = est.covariance
    with pytest.raises(StampError, match="backwards"):
        est.update(10.001, q)
    assert est.t == 10.005 and np.array_equal(est.covariance, P) and est.resets == 0
    # a gap beyond max_gap (0.1 s) re-initialises at the sample
    est.update(10.2, q)
    assert est.resets == 1 and "gap" in est.last_reset_reason and est.t == 10.2
    # a jump of the positions (simulator reset) re-initialises too
    est.update(10.205, q)
    x = est.update(10.21, q + [0.2, 0.0, 0.0])
    assert est.resets == 2 and "jump_threshold" in est.last_reset_reason
    np.testing.assert_array_equal(x[:3], q + [0.2, 0.0, 0.0])


def test_wrapped_angles_follow_the_driver_without_a_velocity_spike():
    """A driver that wraps q2 into [-pi, pi): the arm spins through pi; rates stay continuous."""
    x0 = np.array([0.0, math.pi - 0.3, 0.0, 0.0, 6.0, 0.0])   # arm 1 swinging over the top
    times = np.round(np.arange(0.0, 0.3 + 1e-9, DT), 12)
    X = truth(times, [0.0], [0.0], x0=x0)
    wrapped = X[:, :3].copy()
    wrapped[:, 1:] = (wrapped[:, 1:] + math.pi) % (2 * math.pi) - math.pi
    assert np.ptp(wrapped[:, 1]) > 6.0                         # it does wrap
    est = StateEstimator(LAB)
    est.reset(0.0, wrapped[0], X[0, 3:])
    for k in range(1, len(times)):
        xh = est.update(times[k], wrapped[k])
        assert abs(xh[1] - wrapped[k, 1]) < 1e-3                # the driver's branch
        assert abs(xh[4] - X[k, 4]) < 1e-3                      # no spike at the wrap


# ---- input checking and parameters -----------------------------------------------------------------

@pytest.mark.parametrize("call, match", [
    (lambda e: e.update(0.01, [0.0, 0.0]), "q must have shape"),
    (lambda e: e.update(0.01, [0.0, math.nan, 0.0]), "q must be finite"),
    (lambda e: e.update(0.01, "abc"), "q must be 3 finite numbers"),
    (lambda e: e.update(0.01, [0.0, 0.0, 0.0], [0.0, 0.0]), "qd must have shape"),
    (lambda e: e.update(0.01, [0.0, 0.0, 0.0], [0.0, math.inf, 0.0]), "qd must be finite"),
    (lambda e: e.update(math.nan, [0.0, 0.0, 0.0]), "t must be a finite"),
    (lambda e: e.update(0.01, [0.0, 0.0, 0.0], force=math.nan), "force must be a finite"),
    (lambda e: e.set_force(0.01, math.inf), "force must be a finite"),
    (lambda e: e.set_force(None, 1.0), "t must be a finite"),
    (lambda e: e.reset(0.0, [0.0, 0.0, 0.0, 0.0]), "q must have shape"),
    (lambda e: e.predict(math.inf), "t must be a finite"),
])
def test_bad_input_raises_value_error_and_changes_nothing(call, match):
    est = StateEstimator(LAB)
    est.reset(0.0, [0.0, 0.1, 0.0])
    x, P, t = est.x, est.covariance, est.t
    with pytest.raises(ValueError, match=match):
        call(est)
    assert np.array_equal(est.x, x) and np.array_equal(est.covariance, P) and est.t == t


def test_parameters_validated_with_name_and_rule():
    with pytest.raises(ParameterError, match=r"estimator\.angle_std must be > 0 rad"):
        StateEstimator(LAB, angle_std=0.0)
    with pytest.raises(ParameterError, match="unknown estimator parameter"):
        StateEstimator(LAB, {"estimator.nosuch": 1.0})
    with pytest.raises(ParameterError, match=r"velocity_source must be one of estimate \| fuse \| pass"):
        StateEstimator(LAB, velocity_source="bypass")
    est = StateEstimator(LAB, {"estimator.max_gap": 0.5, "lqr_upright.q": [1, 2], "plant.x": 1},
                         angle_std=2e-3)
    assert est.params["max_gap"] == 0.5 and est.params["angle_std"] == 2e-3
    with pytest.raises(TypeError):
        StateEstimator({"cart_mass": 1.0})
    with pytest.raises(RuntimeError, match="before the first"):
        est.predict(0.0)


def test_parameter_table_is_documented():
    """docs/parameters.md (generated) has a row per parameter with the unit and the default of the code."""
    text = DOC.read_text()
    defaults = StateEstimator.default_params(LAB)
    for name, spec in StateEstimator.PARAMS.items():
        row = re.search(rf"^\| `estimator\.{name}` \|([^|]*)\|([^|]*)\|([^|]*)\|", text, re.M)
        assert row, f"docs/parameters.md lacks a row for estimator.{name}"
        default, unit = row.group(2).strip().strip("`").strip("'"), row.group(3).strip()
        assert unit == (spec.unit or ""), (name, unit, spec.unit)
        value = defaults[f"estimator.{name}"]
        assert (default == value) if isinstance(value, str) else (float(default) == value), (name, default, value)


def test_set_force_in_the_past_counts_from_the_estimate(regular):
    times, forces, X = regular
    a, b = StateEstimator(LAB), StateEstimator(LAB)
    for e in (a, b):
        e.reset(times[0], X[0, :3], X[0, 3:], force=forces[0])
        e.update(times[1], X[1, :3])
    a.set_force(times[1] - 0.003, 5.0)           # before the estimate's time: from est.t on
    b.set_force(times[1], 5.0)
    np.testing.assert_array_equal(a.update(times[2], X[2, :3]), b.update(times[2], X[2, :3]))
    # a newer command replaces the ones planned at or after its start
    a.set_force(times[2] + 0.004, 9.0)
    a.set_force(times[2] + 0.002, -3.0)
    b.set_force(times[2] + 0.002, -3.0)
    np.testing.assert_array_equal(a.predict(times[3]), b.predict(times[3]))


class _NoisyPositionsLoop:
    """lqr_upright fed from noisy positions at 200 Hz: through the estimator, or finite differences."""

    def __init__(self, ctrl, use_estimator, seed):
        self.ctrl, self.use_estimator = ctrl, use_estimator
        self.rng = np.random.default_rng(seed)
        self.est = StateEstimator(LAB)

    def _q(self, x):
        return np.asarray(x[:3]) + self.rng.standard_normal(3) * NOISE

    def reset(self, t0, x0):
        q = self._q(x0)
        self.u, self.q_prev = 0.0, q
        xh = self.est.reset(t0, q, force=0.0) if self.use_estimator else np.r_[q, 0.0, 0.0, 0.0]
        self.ctrl.reset(t0, xh)

    def __call__(self, t, x):
        q = self._q(x)
        if self.use_estimator:
            xh = self.est.update(t, q, force=self.u)
        else:
            xh = np.r_[q, (q - self.q_prev) / DT]
            self.q_prev = q
        self.u = self.ctrl(t, xh)
        return self.u


def test_closed_loop_balance_from_noisy_positions_only():
    """The upright LQR balances from 0.1 rad on the estimate of noisy positions (no velocities).

    Measured (seeds 0-2): within 4-7 mrad of upright after 3 s, rates in balance up to 0.37-0.45
    rad/s; with finite differences 11-15 mrad and 1.0-1.3 rad/s.  (The swing-up with the estimator
    in the loop is measured in bench/bench_estimator.py: it needs the trajectory optimisation.)
    """
    from cartpend_control.registry import make_controller
    from cartpend_sim.integrate.simulate import simulate
    from cartpend_sim.integrate.stepper import EndStops

    x0 = np.array([0.0, math.pi + 0.1, -0.1, 0.0, 0.0, 0.0])
    res = {}
    for use in (True, False):
        ctrl = make_controller("lqr_upright", {}, LAB, dt=DT, force_limit=40.0, rail_length=1.0)
        tr = simulate(LAB, x0, 4.0, dt_out=DT, controller=_NoisyPositionsLoop(ctrl, use, seed=0),
                      control_period=DT, force_limit=40.0, method="rk4", dt=1e-3,
                      end_stops=EndStops.for_plant(LAB, 1.0))
        late = tr.t >= 3.0
        res[use] = (max(np.max(np.abs(tr.x[late, 1] - math.pi)), np.max(np.abs(tr.x[late, 2]))),
                    np.max(np.abs(tr.x[late, 3:])), np.max(np.abs(tr.x[:, 0])))
    angle, rate, cart = res[True]
    assert angle < 0.01 and cart < 0.1, res
    assert angle < 0.6 * res[False][0] and rate < 0.5 * res[False][1], res


def test_samples_at_100_hz_with_control_at_200_hz_predict_fills_the_gaps(regular):
    """Positions every 10 ms, commands every 5 ms (set_force): the predictions at the control ticks
    between samples converge to the true states too (measured: 4.8e-6 m/s, 2.7e-5 rad/s, positions
    1.3e-7 after 0.1 s)."""
    times, forces, X = regular
    est = StateEstimator(LAB)
    est.reset(times[0], X[0, :3], force=forces[0])
    worst = np.zeros(6)
    for k in range(1, len(times)):
        xh = est.update(times[k], X[k, :3]) if k % 2 == 0 else est.predict(times[k])
        if times[k] >= 0.1:
            worst = np.maximum(worst, np.abs(xh - X[k]))
        est.set_force(times[k], forces[k])
    assert np.all(worst[:3] < 1e-6) and worst[3] < 2e-5 and np.all(worst[4:] < 1e-4), worst


def test_set_force_before_the_first_sample_is_kept(regular):
    times, forces, X = regular
    a, b, c = StateEstimator(LAB), StateEstimator(LAB), StateEstimator(LAB)
    a.set_force(-1.0, 6.0)
    a.update(times[0], X[0, :3])
    b.update(times[0], X[0, :3], force=6.0)
    c.update(times[0], X[0, :3])                                  # no force known: 0 N
    np.testing.assert_array_equal(a.predict(times[1]), b.predict(times[1]))
    assert np.max(np.abs(a.predict(times[1]) - c.predict(times[1]))) > 1e-3


def test_re_homed_driver_reinitialises_and_converges_again(regular):
    """At sample 100 the driver's cart coordinate jumps by 0.2 m (re-homed; the motion is the same,
    and the model does not depend on q1): one reset, then the rates converge again within 0.1 s."""
    times, forces, X = regular
    est = StateEstimator(LAB)
    shift = np.where(np.arange(len(times))[:, None] >= 100, [0.2, 0.0, 0.0, 0.0, 0.0, 0.0], 0.0)
    Xs = X + shift
    over = np.concatenate([[0.0], forces[:-1]])
    xh, _ = run_filter(est, times, Xs, over)
    assert est.resets == 1 and "jump_threshold" in est.last_reset_reason
    assert np.max(np.abs(xh[100, 3:] - Xs[100, 3:])) > 0.05          # rates unknown at the reset
    after = times >= times[100] + 0.1
    assert np.max(np.abs(xh[after] - Xs[after])[:, 3:]) < 1e-4


class _DelayedLoop:
    """Commands act `steps` control periods after the sample they answer (a latency), noisy positions
    only; the controller gets the estimate at the sample, or (compensated) the estimator's prediction
    at the time its command will act, under the commands still in flight (set_force)."""

    def __init__(self, ctrl, steps, compensated, seed):
        self.ctrl, self.steps, self.compensated = ctrl, steps, compensated
        self.rng = np.random.default_rng(seed)
        self.est = StateEstimator(LAB)

    def reset(self, t0, x0):
        q = np.asarray(x0[:3]) + self.rng.standard_normal(3) * NOISE
        self.queue = [0.0] * self.steps
        self.ctrl.reset(t0, self.est.reset(t0, q, force=0.0))

    def __call__(self, t, x):
        q = np.asarray(x[:3]) + self.rng.standard_normal(3) * NOISE
        xh = self.est.update(t, q)
        delay = self.steps * DT
        if self.compensated:
            u = self.ctrl(t + delay, self.est.predict(t + delay))
        else:
            u = self.ctrl(t, xh)
        self.est.set_force(t + delay, u)
        self.queue.append(u)
        return self.queue.pop(0)


def test_latency_compensation_in_the_loop_keeps_balance_that_is_lost_without_it():
    """30 ms of command delay (6 periods) from 0.1 rad: the upright LQR on the estimate falls
    (measured: 24 rad), on the prediction to when its command acts it balances (measured: 6 mrad
    after 3 s; 20 ms: 0.1 rad oscillation against 5 mrad)."""
    from cartpend_control.registry import make_controller
    from cartpend_sim.integrate.simulate import simulate
    from cartpend_sim.integrate.stepper import EndStops

    x0 = np.array([0.0, math.pi + 0.1, -0.1, 0.0, 0.0, 0.0])
    worst = {}
    for compensated in (False, True):
        ctrl = make_controller("lqr_upright", {}, LAB, dt=DT, force_limit=40.0, rail_length=1.0)
        tr = simulate(LAB, x0, 4.0, dt_out=DT, controller=_DelayedLoop(ctrl, 6, compensated, seed=0),
                      control_period=DT, force_limit=40.0, method="rk4", dt=1e-3,
                      end_stops=EndStops.for_plant(LAB, 1.0))
        late = tr.t >= 3.0
        worst[compensated] = max(np.max(np.abs(tr.x[late, 1] - math.pi)),
                                 np.max(np.abs(tr.x[late, 2])))
    assert worst[True] < 0.01 and worst[False] > 0.5, worst


def test_absolute_ros_stamps(regular):
    """Stamps of a real clock (1.7e9 s, float resolution 0.24 us): the estimates equal those with
    stamps from 0 up to the effect of the stamps' own rounding (measured: 2.1e-4 rad/s, 1.9e-6 rad;
    the stamps are off by up to 0.11 us, at rates up to 13 and 36 rad/s)."""
    times, forces, X = regular
    over = np.concatenate([[0.0], forces[:-1]])
    t_abs = 1.7e9 + times
    a, _ = run_filter(StateEstimator(LAB), times, X, over)
    b, _ = run_filter(StateEstimator(LAB), t_abs, X, over)
    assert np.max(np.abs(a - b)[:, :3]) < 1e-5 and np.max(np.abs(a - b)[20:, 3:]) < 1e-3
    est = StateEstimator(LAB)
    est.update(t_abs[0], X[0, :3])
    assert est.t == t_abs[0]


def test_reported_force_replaces_the_interval_and_keeps_later_commands(regular):
    times, forces, X = regular
    est = StateEstimator(LAB)
    est.reset(times[0], X[0, :3], X[0, 3:], force=1.0)
    est.set_force(times[0] + 0.001, 2.0)          # within (t0, t1]: replaced by the reported force
    est.set_force(times[1] + 0.002, 5.0)          # after t1: a command still in flight, kept
    ref = Predictor(LAB).predict(X[0], times[0], times[1], 3.0)
    twin = StateEstimator(LAB)
    twin.reset(times[0], X[0, :3], X[0, 3:], force=3.0)
    np.testing.assert_array_equal(est.update(times[1], ref[:3], force=3.0),
                                  twin.update(times[1], ref[:3]))
    t = est.t
    np.testing.assert_allclose(est.predict(t + 0.004),
                               Predictor(LAB).predict(est.x, t, t + 0.004, [(t, 3.0), (t + 0.002, 5.0)]),
                               rtol=0, atol=1e-12)


WARM_UP_PROBE = """
import json
import numba.core.dispatcher as nd
import numpy as np
from cartpend_bringup.presets import load_preset
from cartpend_control.estimation import estimator, predict
from cartpend_sim.model import fast

LAB = load_preset("lab")[0]

def signatures():
    return {f"{d.py_func.__module__}.{d.py_func.__qualname__}": len(d.signatures) for m in (estimator, predict, fast)
            for d in vars(m).values() if isinstance(d, nd.Dispatcher)}

before = signatures()
estimator.warm_up(LAB)
warm = signatures()
# what the controller node does with it (controller_core): reset and updates from the positions of
# joint_states (lists), with the force that acted, a force schedule, rates when given, and predictions
est = estimator.StateEstimator(LAB)
t = 12.345
est.reset(t, [0.01, 0.2, -0.1], force=0.5)
for k in range(1, 6):
    t += 0.005
    est.set_force(t - 0.002, 2.0 * k)
    est.update(t, np.array([0.01, 0.2, -0.1]) + 1e-3 * k, force=1.5)
est.update(t + 0.005, [0.02, 0.21, -0.1], [0.1, 0.2, 0.3], force=0.0)
est.predict(t + 0.02)
predict.Predictor(LAB).predict(est.x, t, t + 0.01, [(t, 1.0), (t + 0.005, 2.0)])
print(json.dumps({"before": before, "warm": warm, "used": signatures()}))
"""


def test_warm_up_compiles_every_kernel_so_the_filter_then_compiles_nothing():
    """In a fresh interpreter (no kernel compiled yet): after warm_up, the node's own calls of the filter
    and the predictor add no numba signature, i.e. nothing compiles in the control loop; and warm_up is
    what compiled them (every kernel they use had no signature before it)."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", WARM_UP_PROBE], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    sig = json.loads(out.stdout.strip().splitlines()[-1])
    used = {k for k, n in sig["used"].items() if n > sig["before"][k]}
    # the kernels called from Python (the others are compiled into them)
    assert {"cartpend_control.estimation.estimator.ekf_step",
            "cartpend_control.estimation.predict.flow_into"} <= used, sig
    assert all(sig["before"][k] == 0 for k in used), sig
    assert sig["used"] == sig["warm"], {k: (sig["warm"][k], n) for k, n in sig["used"].items() if n != sig["warm"][k]}
