"""simulate(): accuracy of the default method, RK4 order, zero-order hold, limits, end stops, errors.

References are independent of the code under test: scipy solve_ivp runs of other methods on
dynamics.state_derivative, closed-form integrals of the force (horizontal momentum with
beta_C = 0), the exact discretisation of the linearised plant (matrix exponential), and the
contact law's energy balance.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.special
from scipy.integrate import solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.signals import Chirp, Constant, Samples, Sine, Step
from cartpend_sim.integrate.simulate import METHODS, Trajectory, simulate
from cartpend_sim.integrate.stepper import EndStops, NonFiniteStateError
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import PlantParams

X0_HANDOUT = np.array([0.0, 0.0, math.pi / 4, 0.0, 0.0, 0.0])
UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])

# the lab preset's plant (config/lab.yaml)
LAB = load_preset("lab")[0]


def reference(p, x0, t_final, force=lambda t: 0.0, method="DOP853", tol=1e-13, **kw):
    """Tight solve_ivp solution with dense output (independent of simulate)."""
    if method == "DOP853":
        kw.setdefault("max_step", 0.01)  # keeps DOP853's dense output accurate on the friction mode
    sol = solve_ivp(lambda t, x: dyn.state_derivative(p, x, force(t)), (0.0, t_final), x0,
                    method=method, rtol=tol, atol=tol, dense_output=True, **kw)
    assert sol.success
    return sol.sol


# ---------------------------------------------------------------------------
# the accurate default

@pytest.mark.parametrize("bob_mass", [2.0, 20.0])
def test_default_method_meets_1e6_positions_1e5_velocities_on_the_handout_runs(bob_mass):
    p = PlantParams(bob_mass=bob_mass)
    traj = simulate(p, X0_HANDOUT, 10.0)
    assert traj.default and traj.method == "DOP853"
    assert traj.t.shape == (1001,) and traj.t[-1] == 10.0
    # reference by a different method: Radau IIA (implicit, order 5) at 1e-9, itself accurate to
    # ~1e-9 here (checked against an RK4 / Richardson run at h = 1.25e-4)
    ref = solve_ivp(lambda t, x: dyn.state_derivative(p, x), (0.0, 10.0), X0_HANDOUT, method="Radau",
                    rtol=1e-9, atol=1e-9, t_eval=traj.t).y.T
    pos_err = np.abs(traj.x[:, :3] - ref[:, :3]).max()
    vel_err = np.abs(traj.x[:, 3:] - ref[:, 3:]).max()
    assert pos_err < 1e-6 and vel_err < 1e-5
    # and with the margin claimed in the docs (errors ~6e-10 + the reference's ~1e-9)
    assert pos_err < 2e-8 and vel_err < 2e-8, (pos_err, vel_err)
    # physics along the way: with friction and no force, the energy never increases
    energy = dyn.total_energy(p, traj.x)
    assert np.all(np.diff(energy) <= 1e-9 * abs(energy[0]))
    assert energy[-1] < energy[0] - 1.0
    # beta_C = 0 and no force: horizontal momentum stays zero
    assert np.abs(dyn.horizontal_momentum(p, traj.x)).max() < 1e-9


def test_frictionless_energy_drift_below_1e9_at_tight_tolerances():
    p = PlantParams(joint1_friction=0.0, joint2_friction=0.0)
    traj = simulate(p, X0_HANDOUT, 10.0, dt_out=0.05, rtol=1e-12, atol=1e-12)
    assert traj.rtol == traj.atol == 1e-12 and traj.default
    energy = dyn.total_energy(p, traj.x)
    swing = dyn.kinetic_energy(p, traj.x).max()  # the energy that moves around, J
    assert np.abs(energy - energy[0]).max() < 1e-9 * max(abs(energy[0]), swing)


# ---------------------------------------------------------------------------
# fixed-step RK4

@pytest.mark.parametrize("bob_mass, force", [(20.0, None), (2.0, Sine(50.0, 3.0, 0.3))],
                         ids=["heavy-unforced", "light-sine-force"])
def test_rk4_converges_at_order_four(bob_mass, force):
    p = PlantParams(bob_mass=bob_mass)
    ref = reference(p, X0_HANDOUT, 1.0, force or (lambda t: 0.0))
    errors = []
    for h in (0.004, 0.002, 0.001):
        traj = simulate(p, X0_HANDOUT, 1.0, dt_out=0.1, force=force, method="rk4", dt=h)
        assert traj.nfev == 4 * round(1.0 / h)  # output on the step grid: no extra evaluations
        errors.append(np.abs(traj.x - ref(traj.t).T).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders >= 3.8) & (orders <= 4.2)), (errors, orders)


def test_rk4_hermite_output_between_steps_and_a_shortened_last_step():
    p = PlantParams(bob_mass=2.0)
    ref = reference(p, X0_HANDOUT, 1.0)
    errs = {}
    for h in (0.004, 0.001):
        # dt_out = 0.0137 s falls between steps; 1.0 / 0.0035 is not an integer (last step shorter)
        grid = simulate(p, X0_HANDOUT, 1.0, dt_out=0.1, method="rk4", dt=h)
        off = simulate(p, X0_HANDOUT, 1.0, dt_out=0.0137, method="rk4", dt=h * 0.875)
        assert off.t[-1] == pytest.approx(72 * 0.0137) and off.t.size == 73
        e_grid = np.abs(grid.x - ref(grid.t).T).max()
        e_off = np.abs(off.x - ref(off.t).T).max()
        assert e_off < 3 * e_grid + 1e-12, (h, e_grid, e_off)  # interpolation costs no order
        errs[h] = e_off
    assert errs[0.004] / errs[0.001] > 100  # about 4^4 = 256 for an O(h^4) interpolant
    # t_final not a multiple of dt: the final sample is still right
    traj = simulate(p, X0_HANDOUT, 0.5, dt_out=0.5, method="rk4", dt=0.003)
    assert traj.t.tolist() == [0.0, 0.5]
    assert np.abs(traj.x[-1] - ref(0.5)).max() < 1e-8


# ---------------------------------------------------------------------------
# open-loop signals: with beta_C = 0, d(horizontal momentum)/dt = f exactly

def _chirp_integral(A, f0, f1, T, t):
    """int_0^t A sin(2 pi (f0 s + k s^2 / 2)) ds, k = (f1 - f0) / T, by Fresnel integrals."""
    k = (f1 - f0) / T
    c = math.pi * f0 ** 2 / k
    S0, C0 = scipy.special.fresnel(math.sqrt(2 * k) * (f0 / k))
    S1, C1 = scipy.special.fresnel(math.sqrt(2 * k) * (np.minimum(t, T) + f0 / k))
    return A * (math.cos(c) * (S1 - S0) - math.sin(c) * (C1 - C0)) / math.sqrt(2 * k)


def _samples_integral(ts, fs, t):
    """int_0^t of the held / linearly interpolated samples (exact, trapezoids)."""
    grid = np.union1d(np.concatenate([[0.0], ts]), [t])
    grid = grid[(grid >= 0) & (grid <= t)]
    vals = np.interp(grid, ts, fs)
    return float(np.sum(0.5 * (vals[1:] + vals[:-1]) * np.diff(grid)))


SIGNALS = {
    # the step sits between RK4 steps of 1 ms: only a restart there keeps RK4 accurate
    "step": (Step(30.0, 0.5005), lambda t: 30.0 * np.maximum(t - 0.5005, 0.0)),
    "sine": (Sine(20.0, 3.0, 0.4), lambda t: 20.0 * (math.cos(0.4) - np.cos(3.0 * t + 0.4)) / 3.0),
    "chirp": (Chirp(20.0, 0.2, 2.0, 1.5), lambda t: _chirp_integral(20.0, 0.2, 2.0, 1.5, t)),
    "csv": (Samples([0.2, 0.7, 1.2, 1.25], [5.0, -10.0, 8.0, 0.0]),
            lambda t: np.array([_samples_integral(np.array([0.2, 0.7, 1.2, 1.25]),
                                                  np.array([5.0, -10.0, 8.0, 0.0]), ti) for ti in t])),
}


@pytest.mark.parametrize("method", [None, "rk4"])
@pytest.mark.parametrize("name", list(SIGNALS))
def test_open_loop_signal_impulse_matches_the_momentum(name, method):
    signal, impulse = SIGNALS[name]
    p = PlantParams()  # beta_C = 0
    traj = simulate(p, np.zeros(6), 2.0, dt_out=0.01, force=signal, method=method)
    momentum = dyn.horizontal_momentum(p, traj.x)
    np.testing.assert_allclose(momentum, impulse(traj.t), rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.force, signal(traj.t), rtol=0, atol=0)


# ---------------------------------------------------------------------------
# closed loop under zero-order hold

class LinearFeedback:
    """u = -K (x - x_eq), recording its calls."""

    def __init__(self, K, x_eq):
        self.K, self.x_eq = np.asarray(K, dtype=float).ravel(), x_eq
        self.calls, self.resets = [], []

    def reset(self, t0, x0):
        self.resets.append((t0, np.array(x0)))

    def __call__(self, t, x):
        self.calls.append(t)
        return -float(self.K @ (x - self.x_eq))


def _c2d(A, B, T):
    """Exact zero-order-hold discretisation [Ad, Bd] = expm([[A, B], [0, 0]] T)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * T)
    return E[:n, :n], E[:n, n:]


@pytest.mark.parametrize("method", [None, "rk4"])
def test_zoh_closed_loop_matches_the_exact_discretisation_of_the_linearised_plant(method):
    T = 0.005  # the lab's 200 Hz
    A, B = linearize(LAB, UPRIGHT)
    Ad, Bd = _c2d(A, B, T)
    Q, R = np.diag([10.0, 100.0, 100.0, 1.0, 1.0, 1.0]), np.array([[0.1]])
    S = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    assert np.abs(np.linalg.eigvals(Ad - Bd @ K)).max() < 1.0

    errors = []
    for eps in (1e-3, 2e-3):
        dx0 = eps * np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        ctl = LinearFeedback(K, UPRIGHT)
        traj = simulate(LAB, UPRIGHT + dx0, 0.6, dt_out=T, controller=ctl, control_period=T, method=method)
        n = traj.t.size
        assert ctl.resets and ctl.resets[0][0] == 0.0 and np.array_equal(ctl.resets[0][1], UPRIGHT + dx0)
        np.testing.assert_allclose(ctl.calls, np.arange(n - 1) * T, rtol=0, atol=1e-12)
        z, Z = dx0, [dx0]
        for _ in range(n - 1):
            z = Ad @ z - Bd @ (K @ z)
            Z.append(z)
        Z = np.array(Z)
        errors.append(np.abs(traj.x - UPRIGHT - Z).max())
        # the held force at each sample is the command computed at that control instant
        np.testing.assert_allclose(traj.force[:-1], -(Z[:-1] @ K.T).ravel(), rtol=0,
                                   atol=2 * np.abs(K).sum() * errors[-1] + 1e-12)
        if eps == 1e-3:
            # a continuous-time loop with the same K is far from the ZOH samples (the test can fail)
            cont = np.array([scipy.linalg.expm((A - B @ K) * t) @ dx0 for t in traj.t])
            assert np.abs(cont - Z).max() > 100 * errors[0]
    # the remaining error is the plant's nonlinearity: odd about upright, so it scales as eps^3
    assert errors[0] < 3e-7  # for an initial elbow offset of 1e-3 rad
    assert 6.0 < errors[1] / errors[0] < 10.0, errors


def test_force_limit_clips_closed_and_open_loop():
    p = PlantParams()  # beta_C = 0: the horizontal momentum is the integral of the force
    limit = 50.0
    for method in (None, "rk4"):
        traj = simulate(p, np.zeros(6), 1.0, controller=lambda t, x: 1e6, control_period=0.01,
                        force_limit=limit, method=method)
        assert np.all(traj.force == limit)
        np.testing.assert_allclose(dyn.horizontal_momentum(p, traj.x), limit * traj.t, rtol=0, atol=1e-8)
        traj = simulate(p, np.zeros(6), 1.0, force=Constant(-1e6), force_limit=limit, method=method)
        assert np.all(traj.force == -limit)
        np.testing.assert_allclose(dyn.horizontal_momentum(p, traj.x), -limit * traj.t, rtol=0, atol=1e-8)


# ---------------------------------------------------------------------------
# end stops

def test_end_stop_force_in_a_fixed_contact_phase_is_the_spring_damper_law():
    """EndStops.force(x, side) against F = -s max(0, k d + c d') written out by hand, with s = side and
    d = s q1 - half_length (any sign); for states beyond a stop it equals the state-keyed law."""
    k, c, half = 2.0e3, 30.0, 0.5
    stops = EndStops(half_length=half, stiffness=k, damping=c)
    rng = np.random.default_rng(7)
    xs = rng.uniform([-0.6, -1, -1, -2, -1, -1], [0.6, 1, 1, 2, 1, 1], size=(200, 6))
    for side in (-1, 1):
        by_hand = [-side * max(0.0, k * (side * x[0] - half) + c * side * x[3]) for x in xs]
        np.testing.assert_allclose([stops.force(x, side) for x in xs], by_hand, rtol=1e-15, atol=0)
        np.testing.assert_allclose(stops.force(xs, side), by_hand, rtol=1e-15, atol=0)
        beyond = side * xs[:, 0] > half
        assert beyond.any() and (~beyond).any()
        np.testing.assert_allclose(stops.force(xs[beyond], side), stops.force(xs[beyond]), rtol=1e-15, atol=0)
    assert stops.force(xs[0], 0) == 0.0 and np.all(stops.force(xs, 0) == 0.0)
    with pytest.raises(ValueError, match="-1 .*0 .*\\+1"):
        stops.force(xs[0], 2)


@pytest.mark.parametrize("method", [None, "rk4"])
def test_cart_driven_into_the_end_stop_stops_and_loses_energy(method):
    stops = EndStops.for_plant(LAB, rail_length=1.0)
    F = 10.0
    traj = simulate(LAB, np.zeros(6), 2.0, dt_out=0.001, force=F, end_stops=stops, method=method)
    q1, v1 = traj.x[:, 0], traj.x[:, 3]
    assert traj.contact is not None and traj.contact.any()
    np.testing.assert_array_equal(traj.contact, np.abs(q1) > 0.5)
    first = int(np.argmax(traj.contact))
    assert traj.contact_onsets and traj.t[first - 1] < traj.contact_onsets[0] <= traj.t[first] + 1e-12
    # penetration: a few mm, below the undamped bound for the impact speed plus twice the static F/k
    depth = (q1 - 0.5).max()
    v_impact = v1[first]
    omega = math.sqrt(stops.stiffness / LAB.mass.M)
    assert 0.0 < depth < min(5e-3, v_impact / omega + 2 * F / stops.stiffness), (depth, v_impact)
    assert q1.max() < 0.505 and q1[-1] > 0.49  # it stays at the wall, pushed by F
    # W = plant energy + energy stored in the stop - work of F: never increases (friction and the
    # stop's damping dissipate; the clamp max(0, k d + c d') can only withhold push)
    W = dyn.total_energy(LAB, traj.x) + 0.5 * stops.stiffness * np.maximum(np.abs(q1) - 0.5, 0.0) ** 2 - F * q1
    assert np.all(np.diff(W) <= 1e-9), np.diff(W).max()
    # across the contact, some of it goes into the stop's damping
    loss_contact = W[first - 1] - W[first + 200]
    loss_free = W[first - 201] - W[first - 1]  # friction alone, over the same time before
    assert loss_contact > loss_free


def test_contact_onset_is_resolved_by_the_adaptive_methods():
    """The default and LSODA (a different method) agree through impact and bounce.

    (A fixed step cannot: the stop's damping force jumps at onset, so rk4 is first order there.)"""
    stops = EndStops.for_plant(LAB, rail_length=1.0)
    a = simulate(LAB, np.zeros(6), 1.0, dt_out=0.01, force=10.0, end_stops=stops)
    b = simulate(LAB, np.zeros(6), 1.0, dt_out=0.01, force=10.0, end_stops=stops, method="LSODA",
                 rtol=1e-11, atol=1e-11)
    assert len(a.contact_onsets) == len(b.contact_onsets) == 2  # impact, bounce, second impact
    np.testing.assert_allclose(a.contact_onsets, b.contact_onsets, rtol=0, atol=1e-9)
    assert np.abs(a.x - b.x).max() < 1e-6


# ---------------------------------------------------------------------------
# errors and bookkeeping

@pytest.mark.parametrize("method", [None, "rk4", "RK45"])
def test_non_finite_state_raises_naming_the_time(method):
    # 1e308 N from t = 0.5 s: the joint rates overflow within a step or two
    with pytest.raises(NonFiniteStateError) as info:
        simulate(PlantParams(), X0_HANDOUT, 1.0, force=Step(1e308, 0.5), method=method)
    assert 0.5 <= info.value.time <= 0.6
    assert f"t = {info.value.time:.6g} s" in str(info.value)


@pytest.mark.parametrize("kwargs, words", [
    (dict(x0=[0, 0, 0]), "six numbers"),
    (dict(x0=[0, 0, 0, 0, 0, math.nan]), "finite"),
    (dict(t_final=0.0), "t_final must be > 0 s"),
    (dict(t_final=math.inf), "t_final must be finite"),
    (dict(dt_out=-0.1), "dt_out must be > 0 s"),
    (dict(method="rk4", dt=0.0), "dt must be > 0 s"),
    (dict(method="euler"), "allowed: rk4, RK45, RK23, DOP853, Radau, BDF, LSODA"),
    (dict(method="rk4", rtol=1e-6), "rtol/atol apply to the adaptive methods"),
    (dict(method="RK45", dt=1e-3), "dt is the step of method='rk4'"),
    (dict(rtol=-1.0), "rtol must be > 0"),
    (dict(rtol=1e-17), "rtol must be >="),
    (dict(controller=lambda t, x: 0.0), "control_period"),
    (dict(control_period=0.01), "only used with a controller"),
    (dict(force=1.0, controller=lambda t, x: 0.0, control_period=0.01), "not both"),
    (dict(force_limit=0.0), "force_limit must be > 0 N"),
    (dict(force="1 N"), "callable"),
])
def test_invalid_input_is_a_clear_value_error(kwargs, words):
    args = dict(p=PlantParams(), x0=X0_HANDOUT, t_final=0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=words):
        simulate(args.pop("p"), args.pop("x0"), args.pop("t_final"), **args)


def test_non_finite_force_or_command_is_an_error_naming_the_time():
    with pytest.raises(ValueError, match="force signal returned nan at t = "):
        simulate(PlantParams(), X0_HANDOUT, 0.1, force=lambda t: math.nan)
    with pytest.raises(ValueError, match="controller returned a non-finite force"):
        simulate(PlantParams(), X0_HANDOUT, 0.1, controller=lambda t, x: math.inf, control_period=0.01)


def test_method_names_and_tolerances():
    p, x0 = PlantParams(), X0_HANDOUT
    assert set(METHODS) == {"rk4", "RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA"}
    named = simulate(p, x0, 0.2, method="rk45")  # case-insensitive; scipy's (ode45's) defaults
    assert named.method == "RK45" and (named.rtol, named.atol) == (1e-3, 1e-6) and not named.default
    tight = simulate(p, x0, 0.2, rtol=1e-12)  # without a method: tightens the default, atol follows
    assert tight.method == "DOP853" and tight.default and (tight.rtol, tight.atol) == (1e-12, 1e-12)
    assert tight.nfev > simulate(p, x0, 0.2).nfev
    by_step = simulate(p, x0, 0.2, dt=0.01)  # dt alone selects rk4
    assert by_step.method == "rk4" and by_step.dt == 0.01 and by_step.nfev == 80
    ref = reference(p, x0, 0.2)
    for m in ("RK23", "Radau", "BDF", "LSODA"):
        traj = simulate(p, x0, 0.2, method=m, rtol=1e-8, atol=1e-10)
        assert np.abs(traj.x - ref(traj.t).T).max() < 1e-5, m


def test_output_grid_and_csv(tmp_path):
    traj = simulate(PlantParams(), X0_HANDOUT, 0.3, dt_out=0.1)
    assert isinstance(traj, Trajectory)
    assert traj.t.tolist() == [0.0, 0.1, 0.2, 0.3]  # every multiple of dt_out, t_final included
    assert traj.x.shape == (4, 6) and traj.force.shape == (4,) and traj.contact is None
    path = tmp_path / "out.csv"
    traj.to_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == "t,q1,q2,q3,q1d,q2d,q3d" and len(lines) == 5
    back = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert np.array_equal(back[:, 0], traj.t) and np.array_equal(back[:, 1:], traj.x)  # full precision
    assert simulate(PlantParams(), X0_HANDOUT, 0.35, dt_out=0.1).t[-1] == pytest.approx(0.3)


def test_compiled_and_numpy_right_hand_sides_give_the_same_trajectory(monkeypatch):
    """simulate() uses model.fast when numba is there; the numpy path (model.dynamics, stepper) is the
    reference and must give the same trajectories (to tolerance-level differences of the step sequence)."""
    import cartpend_sim.integrate.simulate as sim_module

    p = PlantParams()
    stops = EndStops.for_plant(p, rail_length=0.1)  # the cart (q1 up to 0.012 m here) reaches the wall
    runs = {}
    for compiled in (True, False):
        monkeypatch.setattr(sim_module, "USE_COMPILED", compiled)
        runs[compiled] = [simulate(p, X0_HANDOUT, 1.0, force=Sine(2000.0, 4.0), end_stops=stops, method=m)
                          for m in (None, "rk4")]
    for a, b in zip(runs[True], runs[False]):
        assert a.contact.any()
        assert np.abs(a.x - b.x).max() < 1e-8, a.method
