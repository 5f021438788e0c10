"""cartpend_control.metrics: the figures of one closed-loop run, against hand-computed values."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cartpend_control import metrics as M

DT = 0.005


def _run(K=1000, up_from=None, q1=None, v1=None):
    x = np.zeros((K + 1, 6))
    if up_from is not None:
        x[up_from:, 1] = math.pi + 0.01
        x[up_from:, 2] = -0.01
    if q1 is not None:
        x[:, 0] = q1
    if v1 is not None:
        x[:, 3] = v1
    return x


def test_energy_and_force_integrals_of_constant_signals():
    K = 400
    x = _run(K, v1=0.5)
    f = np.full(K, -8.0)
    # |F v| T and F^2 T, T = K dt = 2 s
    assert M.energy(x, f, DT) == pytest.approx(8.0 * 0.5 * 2.0, rel=1e-12)
    assert M.force_squared_integral(f, DT) == pytest.approx(64.0 * 2.0, rel=1e-12)
    assert M.force_smoothness(f) == 0.0
    assert M.velocity_cost(x, DT) == pytest.approx(0.25 * 2.0, rel=1e-12)


def test_force_smoothness_is_std_of_successive_changes():
    ramp = np.linspace(0.0, 10.0, 101)             # equal steps: no spread
    assert M.force_smoothness(ramp) == pytest.approx(0.0, abs=1e-12)
    alt = np.array([1.0, -1.0] * 50 + [1.0])       # 100 changes -2, +2, ...: mean 0, std 2
    assert M.force_smoothness(alt) == pytest.approx(2.0, rel=1e-12)
    assert M.force_smoothness(np.array([3.0])) == 0.0


def test_velocity_cost_sums_every_joint_rate():
    K = 200
    x = np.zeros((K + 1, 6))
    x[:, 3:6] = [0.1, 2.0, -3.0]
    assert M.velocity_cost(x, DT) == pytest.approx((0.01 + 4.0 + 9.0) * K * DT, rel=1e-12)


def test_saturation_time_counts_periods_at_the_limit():
    f = np.array([40.0, -40.0, 39.0, 0.0, 40.0 * (1 - 1e-12)])
    t, frac = M.saturation(f, DT, 40.0)
    assert t == pytest.approx(3 * DT) and frac == pytest.approx(0.6)


@pytest.mark.parametrize("up_from", [0, 137, 600, 601, None])
def test_swingup_time_is_the_first_sample_of_a_2s_upright_hold(up_from):
    """Hand-counted: upright from sample k on, with 1000 samples at 5 ms the 2 s hold needs k <= 600."""
    x = _run(1000, up_from=up_from)
    got = M.swingup_time(x, DT)
    assert got == M.time_to_upright(np.arange(x.shape[0]) * DT, x)
    if up_from == 0:
        assert got == 0.0
    if up_from is None:
        assert math.isinf(got)
    if up_from == 137:
        assert got == pytest.approx(137 * DT)
    if up_from == 600:                # samples 600..1000: 401, the 2 s hold and one
        assert got == pytest.approx(3.0)
    if up_from == 601:                # 400 samples: one short
        assert math.isinf(got)


def test_swingup_time_wraps_full_turns():
    x = _run(1000, up_from=100)
    x[:, 1] += 4 * math.pi
    x[:, 2] -= 2 * math.pi
    assert M.swingup_time(x, DT) == pytest.approx(100 * DT)


def test_success_criteria():
    x = _run(1000, up_from=300)                    # up from 1.5 s to the end (5 s)
    f = np.zeros(1000)
    m = M.run_metrics(x, f, DT, force_limit=40.0, rail_length=1.0, within=2.5)
    assert m["success"] and m["upright_at_end"] and m["swingup_time_s"] == pytest.approx(1.5)
    assert not M.run_metrics(x, f, DT, force_limit=40.0, within=1.0)["success"]
    assert M.run_metrics(x, f, DT, force_limit=40.0, criterion="final")["success"]
    # the cart reaches the end stop: never a success
    x2 = x.copy()
    x2[500, 0] = 0.5
    m2 = M.run_metrics(x2, f, DT, force_limit=40.0, rail_length=1.0, within=2.5)
    assert not m2["on_rail"] and not m2["success"]
    assert M.run_metrics(x2, f, DT, force_limit=40.0, rail_length=None)["success"]
    # falls after holding 2 s: a swing-up time, but not upright at the end
    x3 = x.copy()
    x3[-10:, 1] = 0.0
    m3 = M.run_metrics(x3, f, DT, force_limit=40.0, criterion="final")
    assert math.isfinite(m3["swingup_time_s"]) and not m3["upright_at_end"] and not m3["success"]
    assert list(m) == list(M.METRICS)


def test_travel_peak_and_bad_shapes():
    K = 100
    x = _run(K, q1=np.linspace(-0.1, 0.3, K + 1))
    f = np.linspace(-12.0, 5.0, K)
    m = M.run_metrics(x, f, DT, force_limit=40.0)
    assert m["cart_travel_m"] == pytest.approx(0.4) and m["max_abs_q1_m"] == pytest.approx(0.3)
    assert m["peak_force_N"] == pytest.approx(12.0)
    with pytest.raises(ValueError, match="f must have shape"):
        M.run_metrics(x, f[:-1], DT, force_limit=40.0)
    with pytest.raises(ValueError, match="dt must be"):
        M.run_metrics(x, f, -1.0, force_limit=40.0)
    with pytest.raises(ValueError, match="criterion"):
        M.run_metrics(x, f, DT, force_limit=40.0, criterion="sometimes")


def test_wilson_interval():
    # textbook values (Wilson 1927; e.g. Brown, Cai and DasGupta 2001): 0/10 -> [0, 0.2775]
    lo, hi = M.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = M.wilson_interval(199, 200)
    assert lo == pytest.approx(0.97222, abs=1e-4) and hi == pytest.approx(0.99912, abs=1e-4)
    lo, hi = M.wilson_interval(50, 100)            # symmetric about 1/2
    assert (lo + hi) / 2 == pytest.approx(0.5) and hi - lo == pytest.approx(2 * 0.09615, abs=1e-4)
    assert M.wilson_interval(0, 0) == (0.0, 1.0)


def _brute_time_to_upright(t, x, hold=2.0, tol=0.05):
    """Independent oracle: for each sample, look at every sample in its window."""
    up = [abs((a - math.pi + math.pi) % (2 * math.pi) - math.pi) < tol and
          abs((b + math.pi) % (2 * math.pi) - math.pi) < tol for a, b in zip(x[:, 1], x[:, 2])]
    for k in range(len(t)):
        if t[-1] < t[k] + hold - 1e-9:
            return math.inf
        if all(up[j] for j in range(k, len(t)) if t[j] <= t[k] + hold + 1e-9):
            return float(t[k])
    return math.inf


@pytest.mark.parametrize("seed", range(20))
def test_time_to_upright_on_irregular_samples_matches_a_brute_force_oracle(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 600))
    t = np.cumsum(rng.uniform(0.002, 0.03, n))
    t -= t[0]
    x = np.zeros((n, 6))
    x[:, 1] = np.pi + 2 * np.pi * rng.integers(-1, 2, n)      # whole turns are upright too
    bad = rng.random(n) < rng.uniform(0.0, 0.03)
    x[bad, 2] = 0.2
    assert M.time_to_upright(t, x) == _brute_time_to_upright(t, x)


def test_time_to_upright_needs_data_to_reach_the_end_of_the_hold():
    t = np.arange(0, 2.5, 0.01)
    x = np.tile([0.0, np.pi, 0.0, 0.0, 0.0, 0.0], (t.size, 1))
    assert M.time_to_upright(t, x) == 0.0
    assert M.time_to_upright(t, x, hold=2.6) == math.inf
    with pytest.raises(ValueError, match="one time per state"):
        M.time_to_upright(t[:-1], x)
