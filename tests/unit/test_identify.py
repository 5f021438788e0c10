"""Online identification of the lumped constants (cartpend_control.identify).

The data come from an independent solution: the sympy Lagrangian of the mass points
(tests/_support/reference_model.py) integrated by scipy's DOP853 under a known force held over each
control period, for a plant whose arms, masses and gravity differ from the design the estimator
starts from.  The truth is that plant's constants (``PlantParams.lumped``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_sim.model.params import PlantParams

from cartpend_control.estimation.identify import (PredictionErrorEstimator, THETA_NAMES, bounded_solve,
                                                  mass_matrix_is_definite)
from _support import reference_model as ref

LAB = PlantParams(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)
#: a plant of the Monte Carlo's kind that the design model loses: arms 8 and 7 % long, gravity 5 %
#: low, bob 5 % heavy, cart 7 % light
TRUE = dataclasses.replace(LAB, link1_length=0.324, link2_length=0.2675, gravity=9.3195,
                           bob_mass=0.105, cart_mass=1.116)
DT = 0.005
SIGMA = np.array([0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3])      # the bench's sensor noise


def _force(t):
    """A rich open-loop excitation from hanging at rest: square wave plus a faster sine, N."""
    return 15.0 * math.copysign(1.0, math.sin(2 * math.pi * 1.5 * t)) + 8.0 * math.sin(2 * math.pi * 4.0 * t)


@pytest.fixture(scope="module")
def data():
    """States at t_k = k dt (DOP853 on the sympy model of TRUE) and the force held over each period."""
    K = 160
    xs, us = [np.zeros(6)], []
    for k in range(K):
        u = _force(k * DT)
        sol = solve_ivp(lambda t, y: ref.state_derivative(TRUE, y, u), (0.0, DT), xs[-1],
                        method="DOP853", rtol=1e-10, atol=1e-10)
        xs.append(sol.y[:, -1])
        us.append(u)
    xs = np.array(xs)
    assert np.max(np.abs(xs[:, 4:])) > 5.0          # the arms really swing
    return xs, np.array(us)


def _run(est, xs, us, noise=None):
    for k in range(len(xs)):
        x = xs[k] if noise is None else xs[k] + noise[k]
        est.add(k * DT, x, 0.0 if k == 0 else us[k - 1])
    return est.constants()


def _errors(k):
    truth = np.array(TRUE.lumped)
    return np.abs(k[:7] / truth[:7] - 1.0)


def test_noise_free_data_give_the_true_constants(data):
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=3.0, window=10)
    k = _run(est, *data)
    nominal = _errors(np.array(LAB.lumped))
    assert nominal.max() > 0.10                      # the design is > 10 % off in some constant
    # M, P1, P2, J1, J2, X, G within 0.5 %; the springs stay the design's (zero)
    assert _errors(k).max() < 5e-3, dict(zip(THETA_NAMES, _errors(k)))
    assert k[10] == k[11] == 0.0
    assert est.windows == 16 and est.refused == 0


def test_noisy_data_move_every_constant_towards_the_truth(data):
    """With the bench's sensor noise: the estimate is closer to the truth than the design in every
    one of M, P1, P2, J1, J2, X, G, and within 4 % of it (seeded)."""
    rng = np.random.default_rng(11)
    noise = rng.normal(size=data[0].shape) * SIGMA
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=0.3, window=10)
    k = _run(est, *data, noise=noise)
    e, nominal = _errors(k), _errors(np.array(LAB.lumped))
    assert np.all(e < nominal), dict(zip(THETA_NAMES, zip(e, nominal)))
    assert e.max() < 0.04, dict(zip(THETA_NAMES, e))


def test_samples_at_a_driver_rate_off_the_control_grid_identify_too():
    """States every 2 or 3 ms (a 500 Hz driver, jittered), the force held over each interval: the
    prediction steps over each interval as it was; noise-free, within 1 % of the truth."""
    xs, us, ts = [np.zeros(6)], [], [0.0]
    for hk in [0.002, 0.003] * 160:                        # 0.8 s, as the data fixture
        u = _force(ts[-1])
        sol = solve_ivp(lambda t, y: ref.state_derivative(TRUE, y, u), (0.0, hk), xs[-1],
                        method="DOP853", rtol=1e-10, atol=1e-10)
        xs.append(sol.y[:, -1])
        us.append(u)
        ts.append(ts[-1] + hk)
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=3.0, window=10)
    for k in range(len(xs)):
        est.add(ts[k], xs[k], 0.0 if k == 0 else us[k - 1])
    assert est.windows == 32 and est.gaps == 0
    assert _errors(est.constants()).max() < 0.01, dict(zip(THETA_NAMES, _errors(est.constants())))


def _delayed_loop(tau, steps):
    """States at the sample times (DOP853 on the sympy model of TRUE) when the command over each
    sample interval acts ``tau`` s later; the commands, and the times."""
    ts = np.r_[0.0, np.cumsum(steps)]
    cmds = np.array([_force(t) for t in ts[:-1]])              # command j over (t_j, t_j+1]
    acts = [(t + tau, c) for t, c in zip(ts[:-1], cmds)]         # and when it acts
    edges = sorted({*ts, *(a for a, _ in acts if a < ts[-1])})
    x, xs = np.zeros(6), [np.zeros(6)]
    for a, b in zip(edges[:-1], edges[1:]):
        u = next((c for s, c in reversed(acts) if s <= a + 1e-12), cmds[0])
        x = solve_ivp(lambda t, y: ref.state_derivative(TRUE, y, u), (a, b), x, method="DOP853",
                      rtol=1e-10, atol=1e-10).y[:, -1]
        if np.isclose(b, ts[len(xs)], rtol=0.0, atol=1e-12):
            xs.append(x)
    return ts, np.array(xs), cmds


@pytest.mark.parametrize("tau, steps", [(0.005, [DT] * 160),               # one period, offline
                                        (0.0023, [0.002, 0.003] * 160),    # a driver at 500 Hz
                                        (0.0, [DT] * 160)])
def test_the_loops_delay_is_identified_with_the_constants(tau, steps):
    """Commands that act tau later than they are handed in (one period of transport; a driver that
    applies them at its next physics step): from a prior at half a period, the delay within 0.1 ms
    and the constants within 1 % (noise-free; the design is up to 15 % off), the one-period delay on
    the bound of the range.  The first window only starts the command schedule."""
    ts, xs, cmds = _delayed_loop(tau, steps)
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=0.3, window=10, delay=0.0025,
                                   delay_max=DT)
    for k in range(len(xs)):
        est.add(ts[k], xs[k], cmds[0] if k == 0 else cmds[k - 1])
    assert est.delay == pytest.approx(tau, abs=1e-4)
    assert _errors(est.constants()).max() < 0.01, dict(zip(THETA_NAMES, _errors(est.constants())))


def test_an_unmodelled_delay_biases_the_constants():
    """The reason the delay is estimated: the same one-period data with the delay taken as zero
    (the forces handed in as if they acted at once) put some constant more than 5 % off."""
    ts, xs, cmds = _delayed_loop(0.005, [DT] * 160)
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=0.3, window=10)
    for k in range(len(xs)):
        est.add(ts[k], xs[k], cmds[0] if k == 0 else cmds[k - 1])
    assert _errors(est.constants()).max() > 0.05


def test_a_gap_or_a_non_finite_sample_restarts_the_window(data):
    xs, us = data
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, window=10)
    for k in range(9):
        assert not est.add(k * DT, xs[k], 0.0 if k == 0 else us[k - 1])
    assert not est.add(9 * DT, np.full(6, np.nan), us[8])       # refused, nothing integrated
    assert not est.add(20 * DT, xs[20], us[19])                 # after the gap: a new start
    for k in range(21, 30):
        assert not est.add(k * DT, xs[k], us[k - 1])
    assert est.add(30 * DT, xs[30], us[29]) and est.windows == 1 and est.gaps == 1
    est.reset()
    assert est.windows == 0 and np.array_equal(est.constants(), np.array(LAB.lumped))


def test_an_estimate_beyond_the_plausible_range_is_held_on_its_bounds(data):
    """Forces 5 times too large: the constants that would explain them lie beyond [0.5, 2] of the
    design; those are held on the bound they cross, the others solved again, and nothing leaves
    the range."""
    xs, us = data
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA * 1e-3, prior=10.0, window=10)
    for k in range(11):
        est.add(k * DT, xs[k], 0.0 if k == 0 else 5.0 * us[k - 1])
    ratio = est.theta / est.theta0
    assert est.refused == 0 and est.windows == 1
    assert np.all(ratio >= 0.5) and np.all(ratio <= 2.0)
    assert np.sum(ratio == 2.0) >= 3                    # measured: P1, P2, J1, X, G, beta_C, beta_B


def test_an_estimate_with_an_indefinite_mass_matrix_is_refused(data):
    """Forces 100 times too large: held on their bounds the constants give a mass matrix that is
    not positive definite (X on its upper bound with J2 lower); refused, the previous estimate
    stays."""
    xs, us = data
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA * 1e-3, prior=10.0, window=10)
    before = est.constants()
    for k in range(11):
        est.add(k * DT, xs[k], 0.0 if k == 0 else 100.0 * us[k - 1])
    assert est.refused == 1 and np.array_equal(est.constants(), before)


def test_bounded_solve_holds_the_unknowns_that_cross_and_solves_the_rest():
    """The active set of ``_bounded_solve``: the result lies in the box, and its free unknowns are
    the unconstrained minimum given the held ones (a random positive definite problem)."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        Q = rng.normal(size=(6, 6))
        A = Q @ Q.T + 0.1 * np.eye(6)
        b = rng.normal(size=6) * 3.0
        lo, hi = -np.ones(6), np.ones(6)
        x = bounded_solve(A, b, lo, hi)
        assert np.all(x >= lo) and np.all(x <= hi)
        free = (x > lo) & (x < hi)
        assert np.allclose((A @ x - b)[free], 0.0, atol=1e-9)


def test_windows_beyond_max_windows_keep_counting(data):
    """With two windows kept the older ones stay in the normal equations at their last
    linearisation: noise-free, the constants still within 1 %."""
    est = PredictionErrorEstimator(LAB, dt=DT, sigma=SIGMA, prior=3.0, window=10, max_windows=2)
    k = _run(est, *data)
    assert len(est._wins) == 2 and est.windows == 16
    assert _errors(k).max() < 0.01, dict(zip(THETA_NAMES, _errors(k)))


def test_mass_matrix_check():
    theta = np.array(LAB.lumped[:10])
    assert mass_matrix_is_definite(theta)
    bad = theta.copy()
    bad[5] = 1.01 * math.sqrt(theta[3] * theta[4])               # X^2 > J1 J2
    assert not mass_matrix_is_definite(bad)


@pytest.mark.parametrize("kw, words", [
    (dict(sigma=[0.1] * 5), "sigma must be six"),
    (dict(sigma=[0.0] * 6), "sigma must be six"),
    (dict(sigma=SIGMA, prior=0.0), "prior must be"),
    (dict(sigma=SIGMA, window=0), "window must be"),
    (dict(sigma=SIGMA, dt=0.0), "dt must be"),
    (dict(sigma=SIGMA, delay=-0.001), "delay must be a time in"),
    (dict(sigma=SIGMA, delay=0.006), "delay must be a time in"),
    (dict(sigma=SIGMA, delay=0.001, delay_sd=0.0), "delay_sd must be"),
    (dict(sigma=SIGMA, delay=0.001, delay_max=math.nan), "delay_max must be"),
    (dict(sigma=SIGMA, max_windows=0), "max_windows must be"),
])
def test_invalid_arguments_are_rejected(kw, words):
    kw = {"dt": DT, **kw}
    with pytest.raises(ValueError, match=words):
        PredictionErrorEstimator(LAB, **kw)
