"""cartpend_control.predict: the latency-compensation predictor against an accurate integration.

The reference is scipy's DOP853 at rtol = atol = 1e-12 on the numpy model (cartpend_sim.model.dynamics),
restarted at every force switch, independent of the compiled RK4 under test.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model import fast
from cartpend_sim.model.params import PlantParams

from cartpend_control.estimation.predict import Predictor, predict_state

LAB = load_preset("lab")[0]
X_SWING = np.array([0.05, 2.5, -0.8, 0.3, 1.0, -2.0])      # a fast swinging state
X_UP = np.array([0.02, math.pi - 0.1, 0.15, -0.2, 0.8, -1.5])


def reference(p, x, t0, t1, schedule):
    """DOP853 (rtol 1e-12) of the numpy model under the piecewise-constant schedule."""
    ts = [s for s, _ in schedule]
    fs = [f for _, f in schedule]
    cuts = sorted({t0, t1, *[s for s in ts if t0 < s < t1]})
    y = np.array(x, dtype=float)
    for a, b in zip(cuts[:-1], cuts[1:]):
        j = max(i for i, s in enumerate(ts) if s <= a)
        f = fs[j]
        sol = solve_ivp(lambda t, z: dyn.state_derivative(p, z, f), (a, b), y, method="DOP853",
                        rtol=1e-12, atol=1e-12)
        assert sol.success
        y = sol.y[:, -1]
    return y


def test_zero_horizon_is_exact():
    pr = Predictor(LAB)
    for x in (X_SWING, X_UP):
        y = pr.predict(x, 3.0, 3.0, [(2.99, 7.0)])
        assert np.array_equal(y, x)
        assert y is not x


def test_constant_force_equals_the_fast_rk4_trajectory():
    # 10 ms with max_step 1 ms is ten 1 ms steps: bit for bit the compiled trajectory
    pr = Predictor(LAB, max_step=1e-3)
    y = pr.predict(X_SWING, 0.0, 0.01, 4.0)
    ref = fast.rk4_trajectory(fast.pack(LAB), X_SWING, 4.0, 1e-3, 10)[-1]
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-14)


@pytest.mark.parametrize("x", [X_SWING, X_UP])
def test_10ms_with_switches_against_dop853(x):
    # the last command acts until 4.3 ms after the stamp, the new one from there (a latency case)
    sched = [(-0.0021, 3.0), (0.0043, -12.5), (0.0081, 20.0)]
    y = predict_state(LAB, x, 0.0, 0.01, sched)
    ref = reference(LAB, x, 0.0, 0.01, sched)
    # RK4 with h <= 1 ms on a 10 ms horizon: the error is ~1e-10 (position) ... 1e-8 (rates)
    err = np.abs(y - ref)
    assert np.max(err[:3]) < 1e-9, err
    assert np.max(err[3:]) < 1e-7, err
    # and the force matters: without the switches the prediction is far off
    y_wrong = predict_state(LAB, x, 0.0, 0.01, 3.0)
    assert np.max(np.abs(y_wrong - ref)[3:]) > 1e-2


def test_convergence_order_four_with_switches_off_the_grid():
    """Global error O(h^4): halving max_step divides the error by ~16.

    The switches are at times that no step grid hits unless the steps are cut there; a step that
    straddled a switch would give O(h) (ratio ~2).  Horizon 0.2 s (longer than in use, so that the
    error is well above the reference's).
    """
    sched = [(0.0, 5.0), (0.0317, -15.0), (0.1093, 25.0), (0.1511, 0.0)]
    ref = reference(LAB, X_SWING, 0.0, 0.2, sched)
    hs = [8e-3, 4e-3, 2e-3, 1e-3]
    errs = [np.max(np.abs(Predictor(LAB, max_step=h).predict(X_SWING, 0.0, 0.2, sched) - ref))
            for h in hs]
    orders = [math.log2(a / b) for a, b in zip(errs[:-1], errs[1:])]
    assert all(3.6 < o < 4.4 for o in orders), (errs, orders)


def test_switch_exactly_at_t0_and_t1_and_repeated_starts():
    # a switch at t0 takes effect at once; one at t1 has no effect; equal starts: the last one wins
    a = predict_state(LAB, X_UP, 1.0, 1.006, [(0.9, 1.0), (1.0, -6.0), (1.006, 99.0)])
    b = predict_state(LAB, X_UP, 1.0, 1.006, -6.0)
    np.testing.assert_array_equal(a, b)
    c = predict_state(LAB, X_UP, 1.0, 1.006, [(0.9, 1.0), (1.003, 50.0), (1.003, 2.0)])
    ref = reference(LAB, X_UP, 1.0, 1.006, [(0.9, 1.0), (1.003, 2.0)])
    assert np.max(np.abs(c - ref)) < 1e-8


def test_friction_is_in_the_model():
    # on a frictionless twin the prediction differs (the cart friction is 4 N s/m on lab)
    twin = LAB.replace(cart_friction=0.0)
    y = predict_state(LAB, X_SWING, 0.0, 0.01, 0.0)
    y0 = predict_state(twin, X_SWING, 0.0, 0.01, 0.0)
    ref = reference(LAB, X_SWING, 0.0, 0.01, [(0.0, 0.0)])
    assert np.max(np.abs(y - ref)) < 1e-8
    assert np.max(np.abs(y0 - ref)) > 1e-4


@pytest.mark.parametrize("args, match", [
    ((np.zeros(5), 0.0, 0.01, 0.0), "shape"),
    ((np.array([0, 0, np.nan, 0, 0, 0]), 0.0, 0.01, 0.0), "finite"),
    (("abc", 0.0, 0.01, 0.0), "state"),
    ((X_UP, 0.0, -0.01, 0.0), "t1"),
    ((X_UP, math.inf, 0.01, 0.0), "t0"),
    ((X_UP, 0.0, 0.01, math.nan), "force"),
    ((X_UP, 0.0, 0.01, [(0.001, 1.0)]), "after t0"),
    ((X_UP, 0.0, 0.01, [(0.0, 1.0), (-0.001, 2.0)]), "non-decreasing"),
    ((X_UP, 0.0, 0.01, [(0.0, 1.0, 3.0)]), "pair"),
    ((X_UP, 0.0, 0.01, [(0.0, math.inf)]), "finite"),
    ((X_UP, 0.0, 0.01, []), "0 pairs"),
    ((X_UP, 0.0, 0.01, "3 N"), "force_schedule"),
    ((X_UP, 0.0, 100.0, 0.0), "exceeds"),
])
def test_bad_input_raises_value_error(args, match):
    with pytest.raises(ValueError, match=match):
        Predictor(LAB).predict(*args)


def test_bad_construction():
    with pytest.raises(TypeError):
        Predictor({"cart_mass": 1.0})
    for h in (0.0, -1e-3, 0.1, math.nan):
        with pytest.raises(ValueError, match="max_step"):
            Predictor(LAB, max_step=h)


def test_handout_plant_too():
    p = PlantParams()
    sched = [(0.0, 100.0), (0.004, -300.0)]
    x = np.array([0.0, 0.3, -0.2, 0.1, 0.5, -0.4])
    y = predict_state(p, x, 0.0, 0.009, sched)
    err = np.abs(y - reference(p, x, 0.0, 0.009, sched))
    # its joint friction decays at 59 1/s: RK4 at 1 ms is less accurate there (h lambda = 0.06)
    assert np.max(err[:3]) < 1e-9 and np.max(err[3:]) < 1e-7, err
