"""The compiled fast path (cartpend_sim.model.fast) against the numpy reference model.

The numpy model (cartpend_sim.model.dynamics, cartpend_sim.integrate.stepper) is checked against
independent physics in its own tests; here the numba kernels must reproduce it to rounding
(~1e-12 relative; the differences are ~1e-15) on random states: handout and massive-arm plants,
with and without springs, friction and rail end stops (in and out of contact, both directions of
the contact velocity).  The batch kernels' own sin/cos is checked against numpy's.
"""
from __future__ import annotations

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.stepper import EndStops, plant_rhs, rk4_step
from cartpend_sim.model import fast
from cartpend_sim.model.params import PlantParams

PLANTS = {
    "handout": PlantParams(),
    "handout_heavy": PlantParams(bob_mass=20.0),
    "lab": load_preset("lab")[0],
    # heavy arms, unequal lengths, springs and friction on every joint
    "massive_arms_springs": PlantParams(cart_mass=3.0, bob_mass=0.5, link1_length=0.7, link2_length=0.4,
                                        bob_inertia=0.0, gravity=9.81, cart_friction=2.5,
                                        joint1_friction=0.3, joint2_friction=0.1, joint1_stiffness=4.0,
                                        joint2_stiffness=1.5, link1_mass=1.5, link1_com=0.3,
                                        link1_inertia=0.06, link2_mass=0.9, link2_com=0.25,
                                        link2_inertia=0.012),
}
STOPS = {"no_stops": None, "stops": "stops"}


def end_stops_for(p, kind):
    # half length 0.5 m; see random_states for how many states are in contact
    return None if kind is None else EndStops.for_plant(p, rail_length=1.0)


def random_states(rng, n):
    x = np.empty((n, 6))
    x[:, 0] = rng.uniform(-0.8, 0.8, n)
    # a third just past a stop (0.5 m), where the stop's damping can outweigh its spring
    near = rng.random(n) < 1 / 3
    x[near, 0] = rng.choice([-1.0, 1.0], near.sum()) * (0.5 + rng.uniform(0.0, 5e-3, near.sum()))
    x[:, 1:3] = rng.uniform(-2 * np.pi, 2 * np.pi, (n, 2))
    x[:, 3] = rng.normal(0.0, 2.0, n)
    x[:, 4:6] = rng.normal(0.0, 4.0, (n, 2))
    return x


def assert_close(actual, reference, rtol=1e-12):
    """|a - r| <= rtol (|r| + max over the sample of |r| in that component)."""
    actual, reference = np.asarray(actual), np.asarray(reference)
    scale = np.abs(reference) + np.abs(reference).reshape(-1, reference.shape[-1]).max(axis=0)
    err = np.abs(actual - reference)
    assert np.all(err <= rtol * scale), \
        f"max relative difference {np.max(err / scale):.3e} exceeds {rtol:g}"


@pytest.mark.parametrize("stops", STOPS.values(), ids=STOPS.keys())
@pytest.mark.parametrize("name", PLANTS)
def test_rhs_matches_numpy_state_derivative(name, stops):
    p = PLANTS[name]
    es = end_stops_for(p, stops)
    rng = np.random.default_rng(11)
    X = random_states(rng, 300)
    F = rng.normal(0.0, 20.0, 300)
    packed = fast.pack(p, es)
    out = np.empty(6)
    got = np.empty_like(X)
    for i in range(len(X)):
        fast.rhs(packed, X[i], F[i], out)
        got[i] = out
    assert_close(got, plant_rhs(p, X, F, es))
    if es is not None:   # the sample exercises contact, both pushing and releasing
        d = np.abs(X[:, 0]) - es.half_length
        rate = np.sign(X[:, 0]) * X[:, 3]
        assert np.any((d > 0) & (es.stiffness * d + es.damping * rate > 0))
        assert np.any((d > 0) & (es.stiffness * d + es.damping * rate < 0))


@pytest.mark.parametrize("stops", STOPS.values(), ids=STOPS.keys())
@pytest.mark.parametrize("name", PLANTS)
def test_rk4_step_matches_numpy_stepper(name, stops):
    p = PLANTS[name]
    es = end_stops_for(p, stops)
    rng = np.random.default_rng(12)
    X = random_states(rng, 200)
    F = rng.normal(0.0, 20.0, 200)
    packed = fast.pack(p, es)
    for h in (1e-3, 1e-2):
        got = np.array([fast.rk4_step(packed, X[i], F[i], h) for i in range(len(X))])
        assert_close(got, rk4_step(p, X, F, h, es))


@pytest.mark.parametrize("stops", STOPS.values(), ids=STOPS.keys())
@pytest.mark.parametrize("name", ["handout", "massive_arms_springs"])
def test_batch_equals_per_item(name, stops):
    p = PLANTS[name]
    es = end_stops_for(p, stops)
    rng = np.random.default_rng(13)
    n = 1001                                  # several blocks and a partial one
    X = random_states(rng, n)
    big = np.zeros(n, dtype=bool)             # some rows beyond TRIG_LIMIT: the libm fallback
    big[::97] = big[5::101] = True
    X[::97, 1] += 3.0e6
    X[5::101, 2] -= 2.0e6
    F = rng.normal(0.0, 20.0, n)
    packed = fast.pack(p, es)
    h = 2e-3
    per_item = np.array([fast.rk4_step(packed, X[i], F[i], h) for i in range(n)])
    out = np.empty_like(X)
    fast.rk4_step_batch(packed, X, F, h, out)
    # a row of the batch is the one-state step up to the ~1 ulp of the batch's own sin/cos; the
    # fallback rows are computed by the one-state code itself
    assert_close(out[~big], per_item[~big], rtol=1e-13)
    np.testing.assert_array_equal(out[big], per_item[big])
    serial = np.empty_like(X)
    fast.rk4_step_batch_serial(packed, X, F, h, serial)
    np.testing.assert_array_equal(serial, out)          # the same code on one thread
    inplace = X.copy()
    fast.rk4_step_batch(packed, inplace, F, h, inplace)  # out aliasing the input is allowed
    np.testing.assert_array_equal(inplace, out)
    # and the batch agrees with numpy (not on the huge angles, where numpy's q2 + q3 is itself
    # rounded to ~1e-9 rad)
    assert_close(out[~big], rk4_step(p, X[~big], F[~big], h, es))

    rhs_rows = np.empty((n, 6))
    one = np.empty(6)
    for i in range(n):
        fast.rhs(packed, X[i], F[i], one)
        rhs_rows[i] = one
    rhs_b = np.empty_like(X)
    fast.rhs_batch(packed, X, F, rhs_b)
    rhs_s = np.empty_like(X)
    fast.rhs_batch_serial(packed, X, F, rhs_s)
    np.testing.assert_array_equal(rhs_s, rhs_b)
    assert_close(rhs_b[~big], rhs_rows[~big], rtol=1e-13)
    np.testing.assert_array_equal(rhs_b[big], rhs_rows[big])
    assert_close(rhs_b[~big], plant_rhs(p, X[~big], F[~big], es))


def test_batch_sincos_against_numpy():
    rng = np.random.default_rng(15)
    x = np.concatenate([
        rng.uniform(-1.0, 1.0, 20000),
        rng.uniform(-10.0, 10.0, 20000),
        rng.uniform(-fast.TRIG_LIMIT, fast.TRIG_LIMIT, 20000),
        np.arange(-4000, 4001) * (np.pi / 4),                 # the reduction's boundaries
        np.nextafter(np.arange(-4000, 4001) * (np.pi / 4), np.inf),
        [0.0, -0.0, 1e-300, -5e-324, 1e-8],
        rng.uniform(fast.TRIG_LIMIT, 1e12, 100),              # beyond the range: libm
    ])
    s, c = np.empty_like(x), np.empty_like(x)
    fast.sincos_batch(x, s, c)
    one = 2.0 ** -52
    assert np.max(np.abs(s - np.sin(x))) <= one and np.max(np.abs(c - np.cos(x))) <= one
    small = np.abs(x) < 1.0                                   # relative accuracy near 0 (sin x ~ x)
    nz = small & (x != 0.0)
    assert np.all(np.abs(s[nz] - np.sin(x[nz])) <= 2 * one * np.abs(np.sin(x[nz])))
    bad = np.array([np.nan, np.inf, -np.inf])
    s, c = np.empty(3), np.empty(3)
    fast.sincos_batch(bad, s, c)
    assert np.all(np.isnan(s)) and np.all(np.isnan(c))


@pytest.mark.parametrize("case", ["handout_sine", "lab_into_stop"])
def test_trajectory_matches_repeated_numpy_steps(case):
    if case == "handout_sine":
        # the handout's initial state, a sine force held per step, 2 s at 1 ms
        p, es, h, n = PLANTS["handout"], None, 1e-3, 2000
        x0 = np.array([0.0, 0.0, np.pi / 4, 0.0, 0.0, 0.0])
        force = 50.0 * np.sin(3.0 * h * np.arange(n))
    else:
        # the lab rig pushed at a constant 10 N from rest: it hits the +0.5 m stop within 1.5 s
        p, h, n = PLANTS["lab"], 1e-3, 1500
        es = EndStops.for_plant(p, rail_length=1.0)
        x0 = np.array([0.0, 0.3, -0.2, 0.0, 0.0, 0.0])
        force = 10.0
    traj = fast.rk4_trajectory(fast.pack(p, es), x0, force, h, n)
    assert traj.shape == (n + 1, 6)
    ref = np.empty((n + 1, 6))
    ref[0] = x = x0
    for k in range(n):
        x = rk4_step(p, x, force if np.ndim(force) == 0 else force[k], h, es)
        ref[k + 1] = x
    if es is not None:
        assert np.any(ref[:, 0] > es.half_length), "the case must reach the end stop"
    # rounding differences grow along the trajectory; 1e-10 of each component's range
    scale = np.abs(ref).max(axis=0)
    assert np.all(np.abs(traj - ref) <= 1e-10 * scale), \
        f"max difference / range {np.max(np.abs(traj - ref) / scale):.3e}"
    np.testing.assert_array_equal(traj[0], x0)


def test_fastplant_wrapper_agrees_with_kernels_and_numpy():
    p = PLANTS["lab"]
    es = EndStops.for_plant(p, rail_length=1.0)
    fp = fast.FastPlant(p, end_stops=es)
    rng = np.random.default_rng(14)
    X = random_states(rng, 50)
    assert_close(fp.rhs(X[0], 3.0), plant_rhs(p, X[0], 3.0, es))
    assert_close(fp.rhs_batch(X, 3.0), plant_rhs(p, X, 3.0, es))
    np.testing.assert_array_equal(fast.FastPlant(p, es, serial_below=0).rhs_batch(X, 3.0),
                                  fp.rhs_batch(X, 3.0))
    assert_close(fp.step(X[0], -2.0, 1e-3), rk4_step(p, X[0], -2.0, 1e-3, es))
    small = fp.step_batch(X, 1.5, 1e-3)                           # serial below the threshold
    big = fast.FastPlant(p, end_stops=es, serial_below=0).step_batch(X, 1.5, 1e-3)
    np.testing.assert_array_equal(small, big)
    Xc = X.copy()
    assert fp.step_batch(Xc, 1.5, 1e-3, out=Xc) is Xc
    np.testing.assert_array_equal(Xc, small)
    assert_close(small, rk4_step(p, X, 1.5, 1e-3, es))
    traj = fp.trajectory(X[0], 0.0, 1e-3, 5)
    assert_close(traj[-1], fast.rk4_trajectory(fast.pack(p, es), X[0], 0.0, 1e-3, 5)[-1], rtol=0)


def test_invalid_inputs_are_clear_errors():
    fp = fast.FastPlant(PlantParams())
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        fp.step(np.zeros(5), 0.0, 1e-3)
    with pytest.raises(ValueError, match=r"shape \(N, 6\)"):
        fp.step_batch(np.zeros((4, 5)), 0.0, 1e-3)
    with pytest.raises(ValueError, match=r"forces must be a scalar or have shape \(4,\)"):
        fp.step_batch(np.zeros((4, 6)), np.zeros(3), 1e-3)
    with pytest.raises(ValueError, match="out must be"):
        fp.step_batch(np.zeros((4, 6)), 0.0, 1e-3, out=np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"force must be a scalar or have shape \(10,\)"):
        fp.trajectory(np.zeros(6), np.zeros(9), 1e-3, 10)
    with pytest.raises(ValueError, match="n_steps must be >= 0"):
        fp.trajectory(np.zeros(6), 0.0, 1e-3, -1)
    with pytest.raises(ValueError, match="packed constants must have shape"):
        fast.rk4_step(np.zeros(3), np.zeros(6), 0.0, 1e-3)
    with pytest.raises(ValueError, match=r"X and out must have shape \(N, 6\)"):
        fast.rk4_step_batch(fp.packed, np.zeros((4, 6)), np.zeros(4), 1e-3, np.zeros((5, 6)))
    with pytest.raises(TypeError, match="PlantParams"):
        fast.pack({"cart_mass": 1.0})

    class BadStops:
        half_length, stiffness, damping = 0.5, -1.0, 1.0

    with pytest.raises(ValueError, match=r"end_stops.stiffness must be a finite number > 0, got -1.0"):
        fast.pack(PlantParams(), BadStops())
