"""trajopt_swingup and tvlqr: the CasADi model, the collocation solution, TVLQR, the closed loop, the cache.

References are independent of the code under test: the numpy model (cartpend_sim.model.dynamics) for
the CasADi expressions and for the collocation defects, an accurate integration of the model
(cartpend_sim.integrate.simulate) for the nominal trajectory and for the closed loop, the algebraic
Riccati equation and Van Loan's series for the discrete LQR pieces.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import state_error
from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import PlantParams

from cartpend_control.design.lti import c2d_zoh, dlqr
from cartpend_control.design.tvlqr import tvlqr
from cartpend_control.numerics.cache import cache_key
from cartpend_control.numerics.casadi_model import casadi_model
from cartpend_control.planning.collocation import solve_count, solve_swingup
from cartpend_control.planning.plan import TrajectoryOptimizationError
from cartpend_control.planning.references import TRAJOPT_CODE, TRAJOPT_SOLVE_SETTINGS
from _support.controllers import build
from cartpend_control.metrics import time_to_upright as swingup_time

LAB = PlantParams(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)
RAIL = 1.0        # m
FORCE = 40.0      # N
DT = 0.005        # s (200 Hz)


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    """CARTPEND_CACHE_DIR -> a fresh directory for this module (restored afterwards)."""
    path = tmp_path_factory.mktemp("cartpend_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CARTPEND_CACHE_DIR", str(path))
        yield path


@pytest.fixture(scope="module")
def ctrl(cache_env):
    """The default trajopt_swingup on lab, solved once (fresh cache) for the whole module."""
    before = solve_count()
    c = build("trajopt_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    assert not c.loaded_from_cache
    assert solve_count() > before
    return c


# ---- the CasADi model against the numpy model ------------------------------------------------------

@pytest.mark.parametrize("plant", [
    LAB,
    PlantParams(),                                              # handout: massless arms
    LAB.replace(joint1_stiffness=0.7, joint2_stiffness=0.3),    # springs on
], ids=["lab", "handout", "lab+springs"])
def test_casadi_model_matches_numpy(plant):
    rng = np.random.default_rng(42)
    fn = casadi_model(plant)
    for _ in range(50):
        q = rng.uniform([-0.5, -np.pi, -np.pi], [0.5, np.pi, np.pi])
        qd = rng.uniform(-8.0, 8.0, 3)
        u = float(rng.uniform(-50.0, 50.0))
        x = np.r_[q, qd]
        pairs = [
            (fn["mass_matrix"](q), dyn.mass_matrix(plant, q)),
            (fn["coriolis_vector"](q, qd), dyn.coriolis_vector(plant, q, qd)),
            (fn["gravity_vector"](q), dyn.gravity_vector(plant, q)),
            (fn["friction_spring"](q, qd),
             dyn.friction_matrix(plant) @ qd + dyn.stiffness_matrix(plant) @ q),
            (fn["forward_dynamics"](q, qd, u), dyn.forward_dynamics(plant, q, qd, u)),
            (fn["state_derivative"](x, u), dyn.state_derivative(plant, x, u)),
        ]
        for got, want in pairs:
            got = np.asarray(got, dtype=float).reshape(np.shape(want))
            scale = max(1.0, float(np.max(np.abs(want))))
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale)


# ---- the solved trajectory ------------------------------------------------------------------------

def test_solution_meets_boundary_conditions_and_limits(ctrl):
    sol = ctrl.solution
    p = ctrl.params
    u_bound = p["force_fraction"] * FORCE
    q1_bound = RAIL / 2 - p["rail_margin"]
    np.testing.assert_allclose(sol.x[0], np.zeros(6), atol=1e-9)
    np.testing.assert_allclose(sol.x[-1], [0.0, math.pi, 0.0, 0.0, 0.0, 0.0], atol=1e-9)
    assert sol.duration == pytest.approx(p["horizon"])
    assert np.max(np.abs(np.r_[sol.u, sol.u_mid])) <= u_bound + 1e-6
    # the interpolated force and cart position between the collocation points, on a fine grid
    t = np.linspace(0.0, sol.duration, 4001)
    assert np.max(np.abs(sol.force(t))) <= FORCE
    assert np.max(np.abs(sol.x[:, 0])) <= q1_bound + 1e-6
    assert np.max(np.abs(sol.state(t)[:, 0])) <= q1_bound + 2e-3
    # the cubic interpolant reproduces the knots and their derivatives (Hermite conditions)
    np.testing.assert_allclose(sol.state(sol.t), sol.x, atol=1e-12)
    np.testing.assert_allclose(sol.xdot, dyn.state_derivative(LAB, sol.x, sol.u), atol=1e-9)


def test_collocation_defects_with_numpy_model(ctrl):
    """Hermite-Simpson conditions recomputed here with the numpy model (not the CasADi one)."""
    sol = ctrl.solution
    h = sol.duration / sol.intervals
    f = dyn.state_derivative(LAB, sol.x, sol.u)
    xm = 0.5 * (sol.x[:-1] + sol.x[1:]) + h / 8 * (f[:-1] - f[1:])
    fm = dyn.state_derivative(LAB, xm, sol.u_mid)
    defect = sol.x[1:] - sol.x[:-1] - h / 6 * (f[:-1] + 4 * fm + f[1:])
    assert np.max(np.abs(defect)) < 1e-7
    # the midpoint of the cubic interpolant is the collocation midpoint
    np.testing.assert_allclose(sol.state(sol.t[:-1] + h / 2), xm, atol=1e-12)


def test_nominal_is_a_solution_of_the_model(ctrl):
    """Open loop: the nominal force applied to the accurate model reproduces the nominal state.

    Over the first 0.3 s (arms near hanging, where the open loop does not amplify errors) the
    difference is the collocation's discretisation error, O(h^4) for Hermite-Simpson: halving
    the intervals must increase it by well over a factor 4.
    """
    sol = ctrl.solution
    tr = simulate(LAB, sol.x[0], 0.3, dt_out=0.01, force=sol.force)
    err80 = np.max(np.abs(tr.x[:, :3] - sol.state(tr.t)[:, :3]))
    assert err80 < 2e-3      # m, rad
    coarse = solve_swingup(LAB, force_limit=FORCE, rail_length=RAIL, horizon=sol.duration,
                           intervals=sol.intervals // 2)
    tr = simulate(LAB, coarse.x[0], 0.3, dt_out=0.01, force=coarse.force)
    err40 = np.max(np.abs(tr.x[:, :3] - coarse.state(tr.t)[:, :3]))
    assert err40 > 4.0 * err80


# ---- TVLQR pieces ---------------------------------------------------------------------------------

def test_zoh_discretize_matches_integration():
    A, B = linearize(LAB, [0.1, 2.0, -0.3, 0.5, 1.0, -2.0], 3.0)
    dt = 0.005
    Ad, Bd = c2d_zoh(A, B, dt)
    np.testing.assert_allclose(Ad, scipy.linalg.expm(A * dt), rtol=1e-12, atol=1e-14)
    # Bd = int_0^dt e^{A s} ds B: integrate Phi' = A Phi and Gamma' = Phi B
    sol = solve_ivp(lambda t, z: np.r_[(A @ z[:36].reshape(6, 6)).ravel(),
                                         (z[:36].reshape(6, 6) @ B).ravel()],
                    (0, dt), np.r_[np.eye(6).ravel(), np.zeros(6)], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd.ravel(), sol.y[36:, -1], rtol=1e-9, atol=1e-13)


def test_dlqr_solves_the_riccati_equation_and_stabilises():
    A, B = linearize(LAB, [0, math.pi, 0, 0, 0, 0], 0.0)
    Ad, Bd = c2d_zoh(A, B, DT)
    Q, R = np.diag([500, 3000, 3000, 10, 1, 1.0]), np.array([[0.03]])
    K, P, E = dlqr(Ad, Bd, Q, R)
    residual = Ad.T @ P @ Ad - P - Ad.T @ P @ Bd @ np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad) + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(P))
    assert np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))) < 1.0
    assert np.max(np.abs(E)) < 1.0
    # time-invariant data with the stationary terminal cost: the recursion stays at the DARE
    Kt, Pt = tvlqr(np.repeat(Ad[None], 30, 0), np.repeat(Bd[None], 30, 0), Q, R, P)
    np.testing.assert_allclose(Kt, np.repeat(K[None], 30, 0), rtol=1e-7, atol=1e-9 * np.abs(K).max())
    # and from a zero terminal cost it converges to it backwards
    Kz, _ = tvlqr(np.repeat(Ad[None], 3000, 0), np.repeat(Bd[None], 3000, 0), Q, R, np.zeros((6, 6)))
    np.testing.assert_allclose(Kz[0], K, rtol=1e-6, atol=1e-9 * np.abs(K).max())


def test_plan_samples_the_nominal(ctrl):
    plan, sol = ctrl.plan, ctrl.solution
    assert plan.dt == DT
    assert plan.n_steps == int(math.ceil(sol.duration / DT - 1e-9))
    np.testing.assert_allclose(plan.x[:-1], sol.state(plan.t[:-1]), atol=1e-12)
    np.testing.assert_allclose(plan.x[-1], sol.x[-1], atol=1e-12)
    # feed-forward = mean of u*(t) over each period (trapezoid on a fine grid as reference)
    for k in (0, 57, plan.n_steps // 2, plan.n_steps - 1):
        tt = np.linspace(plan.t[k], plan.t[k] + DT, 2001)
        assert plan.u[k] == pytest.approx(np.trapezoid(sol.force(tt), tt) / DT, abs=1e-6)
    assert ctrl.t is plan.t and ctrl.x is plan.x and ctrl.u is plan.u


# ---- closed loop ----------------------------------------------------------------------------------

def test_closed_loop_swings_up_on_lab(ctrl):
    T = ctrl.solution.duration
    tr = simulate(LAB, np.zeros(6), T + 2.5, dt_out=DT, controller=ctrl, control_period=DT,
                  force_limit=FORCE, method="rk4", dt=1e-3, end_stops=EndStops.for_plant(LAB, RAIL))
    ts = swingup_time(tr.t, tr.x)
    assert ts <= 2.5                                     # the target on lab
    assert np.max(np.abs(tr.x[:, 0])) < RAIL / 2         # never reaches the end stops
    assert np.max(np.abs(tr.force)) <= FORCE
    final = tr.t >= tr.t[-1] - 2.0
    assert np.max(np.abs(state_error(tr.x[final], [0, math.pi, 0, 0, 0, 0])[:, 1:3])) < 0.05
    assert np.max(np.abs(tr.x[final, 0])) < 0.05         # cart back near the rail centre
    assert ctrl.status().phase == "balance"
    assert ctrl.status().controller == "trajopt_swingup"


def test_phases_and_fault(ctrl):
    ctrl.reset(0.0, np.zeros(6))
    assert ctrl.status().phase == "swingup"
    ctrl(0.0, np.zeros(6))
    assert ctrl.status().phase == "swingup"
    # with recovery: latch, an arm 1.2 rad away from the nominal (max_deviation 1 rad): fault, zero
    # force, latched until reset
    latch = build("trajopt_swingup", LAB, {"trajopt_swingup.recovery": "latch"}, dt=DT, force_limit=FORCE,
                       rail_length=RAIL)
    assert latch.loaded_from_cache               # the recovery setting is not part of the plan
    latch.reset(0.0, np.zeros(6))
    assert latch(0.1, np.array([0.0, 1.2, 0.0, 0.0, 0.0, 0.0]) + latch.plan.x[20]) == 0.0
    st = latch.status()
    assert st.phase == "fault" and "max_deviation" in st.message
    assert latch(0.105, latch.plan.x[21]) == 0.0 and latch.status().phase == "fault"
    # reset near upright: balance directly, a force that pushes back under the arm
    ctrl.reset(0.0, np.array([0.0, math.pi + 0.05, 0.0, 0.0, 0.0, 0.0]))
    assert ctrl.status().phase == "balance"
    ctrl.reset(0.0, np.zeros(6))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["restart", "push"])
def test_a_swing_up_that_cannot_continue_recovers_and_balances(ctrl, case):
    """recovery: replan (the default).  A controller started on swinging arms (as after a restart
    mid-swing) and a kick that takes the arms more than max_deviation off the nominal mid-swing both
    hand over to replan_swingup, which plans from the state, swings up and balances: upright for the
    last 2 s, within the rail and the force limit, never phase fault (lab, RK4 1 kHz with the end
    stops, 200 Hz)."""
    c = build("trajopt_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    phases, messages = [], []
    t0 = [0.0]

    def law(t, x):                       # a plain function: simulate() does not reset it
        u = c(t + t0[0], x)
        phases.append(c.status().phase)
        messages.append(c.status().message)
        return u

    def run(x0, t_final):
        return simulate(LAB, x0, t_final, dt_out=DT, controller=law, control_period=DT, force_limit=FORCE,
                        method="rk4", dt=1e-3, end_stops=EndStops.for_plant(LAB, RAIL))

    if case == "restart":
        x0 = np.array([0.05, 1.0, -0.6, 0.0, 1.5, -1.0])
        c.reset(0.0, x0)
        assert c.status().message.startswith("recovering (start away")
    else:
        c.reset(0.0, np.zeros(6))
        before = run(np.zeros(6), 0.6)
        assert set(phases) == {"swingup"}
        x0 = before.x[-1] + np.array([0.0, 0.0, 0.0, 0.0, 6.0, -6.0])     # the kick, on the plant
        t0[0] = float(before.t[-1])
    tr = run(x0, 9.0)
    assert any(m.startswith("recovering") for m in messages)
    assert "fault" not in phases, messages[phases.index("fault")] if "fault" in phases else ""
    final = tr.t >= tr.t[-1] - 2.0
    assert np.max(np.abs(state_error(tr.x[final], [0, math.pi, 0, 0, 0, 0])[:, 1:3])) < 0.05
    assert np.max(np.abs(tr.x[:, 0])) < RAIL / 2 and np.max(np.abs(tr.force)) <= FORCE
    assert c.status().phase == "balance"


# ---- cache ----------------------------------------------------------------------------------------

def test_cache_round_trip(ctrl, cache_env):
    assert ctrl.cache_path is not None and ctrl.cache_path.parent == cache_env
    assert ctrl.cache_path.exists()
    assert not any(p.name.endswith(".tmp") for p in cache_env.iterdir())   # written atomically
    before = solve_count()
    again = build("trajopt_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    assert again.loaded_from_cache
    assert solve_count() == before
    np.testing.assert_array_equal(again.solution.x, ctrl.solution.x)
    np.testing.assert_array_equal(again.plan.K, ctrl.plan.K)
    # anything the trajectory depends on changes the key
    solve = {n: ctrl.params[n] for n in TRAJOPT_SOLVE_SETTINGS}
    key = cache_key(TRAJOPT_CODE, LAB, FORCE, RAIL, DT, solve)
    assert again.cache_path.name == f"trajopt_swingup-{key[:32]}.npz"
    assert cache_key(TRAJOPT_CODE, LAB.replace(cart_mass=1.3), FORCE, RAIL, DT, solve) != key
    assert cache_key(TRAJOPT_CODE, LAB, 41.0, RAIL, DT, solve) != key
    assert cache_key(TRAJOPT_CODE, LAB, FORCE, 1.1, DT, solve) != key
    assert cache_key(TRAJOPT_CODE, LAB, FORCE, RAIL, 0.01, solve) != key
    for name, value in (("horizon", 2.1), ("intervals", 81), ("objective", "time"),
                        ("force_fraction", 0.7), ("rail_margin", 0.05)):
        assert cache_key(TRAJOPT_CODE, LAB, FORCE, RAIL, DT, {**solve, name: value}) != key
    # new TVLQR weights reuse the stored trajectory (the gains are recomputed)
    before = solve_count()
    reweighted = build("trajopt_swingup", LAB, {"trajopt_swingup.r": 0.1}, dt=DT, force_limit=FORCE,
                       rail_length=RAIL)
    assert reweighted.loaded_from_cache and solve_count() == before
    assert not np.allclose(reweighted.plan.K, ctrl.plan.K)


def test_cache_disabled_and_corrupt_file(cache_env, ctrl):
    # a corrupt cache file is not trusted: it is solved again and rewritten
    ctrl.cache_path.write_bytes(b"not an npz")
    before = solve_count()
    c = build("trajopt_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    assert not c.loaded_from_cache and solve_count() > before
    assert build("trajopt_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL).loaded_from_cache


# ---- failure is an error --------------------------------------------------------------------------

def test_infeasible_problem_raises(cache_env):
    """0.4 N (0.8 x 0.5 N) for 1 s cannot swing the lab arms up.

    Raising them needs 2 G (P1 + P2) = 2.0 J; with |f| <= 0.4 N the cart (1.48 kg in all)
    accelerates at about 0.27 m/s^2 and moves about 0.14 m in 1 s, so the force does
    about 0.05 J of work.
    """
    files = set(cache_env.iterdir())
    with pytest.raises(TrajectoryOptimizationError) as info:
        build("trajopt_swingup", LAB, {"trajopt_swingup.horizon": 1.0}, dt=DT, force_limit=0.5,
                       rail_length=RAIL)
    err = info.value
    assert err.status and err.status in str(err)
    assert "Solve_Succeeded" not in err.status
    assert set(cache_env.iterdir()) == files            # nothing cached for a failed solve


def test_invalid_parameters_are_rejected():
    with pytest.raises(ValueError, match="trajopt_swingup.objective"):
        build("trajopt_swingup", LAB, {"trajopt_swingup.objective": "fast"}, dt=DT, force_limit=FORCE)
    with pytest.raises(ValueError, match="valid names"):
        build("trajopt_swingup", LAB, {"trajopt_swingup.horizn": 2.0}, dt=DT, force_limit=FORCE)
    with pytest.raises(ValueError, match="rail_margin"):
        solve_swingup(LAB, force_limit=FORCE, rail_length=0.2, rail_margin=0.1)


def test_minimum_time_objective():
    """Free final time: shorter than the fixed-horizon solution and bang-bang at the force bound."""
    sol = solve_swingup(LAB, force_limit=FORCE, rail_length=RAIL, objective="time", horizon=2.0)
    assert 0.3 <= sol.duration < 2.0
    bound = 0.8 * FORCE
    assert np.max(np.abs(np.r_[sol.u, sol.u_mid])) == pytest.approx(bound, rel=1e-4)
    np.testing.assert_allclose(sol.x[-1], [0, math.pi, 0, 0, 0, 0], atol=1e-9)
