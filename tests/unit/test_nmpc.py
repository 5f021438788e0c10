"""nmpc: the tracking NMPC along the trajopt_swingup nominal.

References independent of the code under test: the TVLQR of the same nominal (a separate design,
tests/unit/test_trajopt.py checks it against the Riccati equation) for the small-deviation limit,
an accurate integration of the numpy model (scipy DOP853) for the predicted trajectory, and the
project's simulator (RK4 at 1 kHz with the rail end stops, ZOH at the control period) for the
closed loop.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import ParameterError, PlantParams

from cartpend_control import registry
from cartpend_control.controllers.nmpc import NMPC
from cartpend_sim.model.angles import state_error
from cartpend_control.metrics import time_to_upright as swingup_time
from _support.controllers import build

LAB = PlantParams(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)
RAIL, FORCE, DT = 1.0, 40.0, 0.005
KW = dict(dt=DT, force_limit=FORCE, rail_length=RAIL)
UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def ctrl():
    return build("nmpc", LAB, {}, **KW)


def test_registered():
    assert "nmpc" in registry.CONTROLLERS
    assert isinstance(registry.make_controller("nmpc", {}, LAB, **KW), NMPC)


@pytest.mark.parametrize("step", [60, 200, 330])
def test_small_deviation_gives_the_tvlqr_feedback(step):
    # intervals of one period: the finite horizon with the TVLQR cost-to-go as terminal cost is
    # the TVLQR problem itself, up to the linearisation.  The feedback parts are compared: the
    # central difference (u(x* + e) - u(x* - e)) / 2, free of the second-order terms, against
    # -K e.  (On the nominal itself the two differ by up to 0.4 N: the collocation solution is
    # not exactly a trajectory of the RK4 / zero-order-hold model the NMPC predicts with.)
    c = build("nmpc", LAB, {"nmpc.interval": DT, "nmpc.intervals": 12, "nmpc.tol": 1e-10}, **KW)
    plan = c.reference.plan
    rng = np.random.default_rng(step)
    for _ in range(3):
        e = rng.normal(scale=[1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])
        u = []
        for sign in (1.0, -1.0):
            c.reset(0.0, np.zeros(6))
            u.append(c(step * DT, plan.x[step] + sign * e))
            assert c.status().phase == "swingup"
        du = 0.5 * (u[0] - u[1])
        ke = plan.K[step][0] * e
        assert abs(du + ke.sum()) <= 5e-3 * np.abs(ke).sum(), (du, -ke.sum())


def test_small_deviation_from_upright_gives_the_upright_lqr_force():
    c = build("nmpc", LAB, {"nmpc.interval": DT, "nmpc.intervals": 12}, **KW)
    K = c.reference.plan.K_final
    for e in ([1e-3, 2e-3, -1e-3, 0.0, 1e-2, 0.0], [0.0, -1e-3, 1e-3, 1e-3, 0.0, -1e-2]):
        e = np.array(e)
        c.reset(0.0, UPRIGHT + e)
        assert c.status().phase == "balance"
        u = c(0.0, UPRIGHT + e)
        u_lqr = float(-(K @ e)[0])
        assert abs(u - u_lqr) <= 1e-3 * abs(u_lqr) + 1e-6


def test_prediction_is_the_model_under_the_planned_forces(ctrl):
    ctrl.reset(0.0, np.zeros(6))
    x = ctrl.reference.plan.x[100] + [0.01, 0.05, -0.05, 0.0, 0.2, -0.2]
    ctrl(100 * DT, x)
    assert ctrl.last_solve.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    pred, plan = ctrl.prediction, ctrl.plan
    assert np.all(np.abs(plan) <= FORCE + 1e-9)
    xk = x.copy()
    for k, (length, u) in enumerate(zip(ctrl.lengths, plan)):
        sol = solve_ivp(lambda t, y: dyn.state_derivative(LAB, y, u), (0.0, length), xk,
                        method="DOP853", rtol=1e-11, atol=1e-11)
        xk = sol.y[:, -1]
        # RK4 steps of at most 12.5 ms: about 1e-6 per interval on lab
        assert np.max(np.abs(xk - pred[k + 1])) < 1e-4 * (k + 1)
        xk = pred[k + 1]              # the shooting nodes restart from the prediction


def test_rail_is_a_constraint_where_the_upright_lqr_overruns_it():
    # balancing with the cart at rest 0.38 m from the centre: returning it, the upright LQR (the
    # same Q, R) first runs outwards (the non-minimum-phase cart) to 0.41 m; with 0.1 m of margin
    # the NMPC's usable rail ends at 0.40 m, and it stays there
    c = build("nmpc", LAB, {"nmpc.rail_margin": 0.1}, **KW)
    rail_half = RAIL / 2 - 0.1
    K = c.reference.plan.K_final

    def lqr(t, x):
        return float(-(K @ state_error(x, UPRIGHT))[0])

    x0 = UPRIGHT + [0.38, 0.0, 0.0, 0.0, 0.0, 0.0]
    kw = dict(dt_out=DT, control_period=DT, force_limit=FORCE, method="rk4", dt=1e-3)
    ref = simulate(LAB, x0, 3.0, controller=lqr, **kw)
    tr = simulate(LAB, x0, 3.0, controller=c, **kw)
    assert np.max(ref.x[:, 0]) > rail_half + 0.01
    assert np.max(tr.x[:, 0]) < rail_half + 2e-3
    assert c.status().phase == "balance" and c.solver_failures == 0
    assert np.max(np.abs(state_error(tr.x[-1], UPRIGHT))) < 0.01


def test_closed_loop_swings_up_on_lab(ctrl):
    T = ctrl.reference.solution.duration
    tr = simulate(LAB, np.zeros(6), T + 2.2, dt_out=DT, controller=ctrl, control_period=DT,
                  force_limit=FORCE, method="rk4", dt=1e-3, end_stops=EndStops.for_plant(LAB, RAIL))
    assert swingup_time(tr.t, tr.x) <= 2.5
    assert np.max(np.abs(tr.x[:, 0])) < RAIL / 2
    assert np.max(np.abs(tr.force)) <= FORCE
    assert ctrl.status().phase == "balance" and ctrl.status().controller == "nmpc"
    assert ctrl.solver_failures == 0


def test_a_failed_solve_uses_the_previous_solution_then_faults():
    good = build("nmpc", LAB, {}, **KW)
    bad = build("nmpc", LAB, {"nmpc.max_iter": 1}, **KW)
    x = good.reference.plan.x[100] + [0.0, 0.05, -0.05, 0.0, 0.3, -0.3]
    good.reset(0.0, np.zeros(6))
    good(100 * DT, x)
    previous = good.plan.copy()
    real = good._solver
    good._solver = bad._solver             # the same problem, stopped after one iteration
    u = good(101 * DT, x + [0.0, 0.02, 0.0, 0.0, 0.5, 0.0])
    assert good.last_solve.status == "Maximum_Iterations_Exceeded"
    assert u == pytest.approx(previous[1])  # the previous plan's force for this period
    assert "previous solution" in good.status().message and good.status().phase == "swingup"
    for k in range(2, good.params["max_failures"] + 1):
        u = good(100 * DT + k * DT, x)
    assert u == 0.0 and good.status().phase == "fault"
    assert "Maximum_Iterations_Exceeded" in good.status().message
    assert good.solver_failures == good.params["max_failures"]
    good._solver = real                     # a solve succeeds again: control resumes
    u = good(100 * DT + 6 * DT, x)
    assert good.status().phase == "swingup" and u != 0.0


def test_no_previous_solution_and_a_failed_solve_is_a_fault():
    bad = build("nmpc", LAB, {"nmpc.max_iter": 1}, **KW)
    bad.reset(0.0, np.zeros(6))
    x = bad.reference.plan.x[100] + [0.0, 0.1, 0.0, 0.0, 0.5, 0.0]
    assert bad(100 * DT, x) == 0.0
    assert bad.status().phase == "fault" and "IPOPT" in bad.status().message


def test_deviation_fault_is_latched_until_reset(ctrl):
    ctrl.reset(0.0, np.zeros(6))
    x = ctrl.reference.plan.x[50] + [0.0, 1.5, 0.0, 0.0, 0.0, 0.0]
    assert ctrl(50 * DT, x) == 0.0
    assert ctrl.status().phase == "fault" and "max_deviation" in ctrl.status().message
    assert ctrl(51 * DT, ctrl.reference.plan.x[51]) == 0.0    # latched
    ctrl.reset(0.0, np.zeros(6))
    assert ctrl.status().phase == "swingup"


@pytest.mark.parametrize("params, words", [
    ({"nmpc.interval": 0.007}, "multiple of the control period"),
    ({"nmpc.rail_margin": 0.6}, "rail_margin"),
    ({"nmpc.intervals": 1}, "nmpc.intervals must be an integer.*2"),
    ({"nmpc.tol": 0.0}, "> 0"),
    ({"nmpc.horizon": 1.0}, "valid names"),
    ({"nmpc.latency": 1.5 * DT}, "must be <= the control period"),
    ({"nmpc.latency": -0.001}, ">= 0"),
])
def test_invalid_parameters_are_rejected(params, words):
    with pytest.raises(ParameterError, match=words):
        build("nmpc", LAB, params, **KW)


def test_default_interval_is_the_multiple_of_the_period_nearest_25_ms():
    for dt, interval in ((0.01, 0.02), (0.04, 0.04)):          # (0.005: 0.025, the fixture)
        c = build("nmpc", LAB, {}, dt=dt, force_limit=FORCE, rail_length=RAIL)
        assert c.params["interval"] == pytest.approx(interval)
        assert c.lengths[0] == dt and np.allclose(c.lengths[1:], interval)


def test_latency_starts_from_the_state_predicted_under_the_acting_force():
    # the answer to x at t is the latency-free answer to the state that the model (scipy DOP853
    # here) predicts at t + latency under the force acting until then
    lat = 0.004
    c_lat = build("nmpc", LAB, {"nmpc.latency": lat}, **KW)
    c0 = build("nmpc", LAB, {}, **KW)
    plan = c0.reference.plan
    x = plan.x[100] + [0.0, 0.03, -0.02, 0.0, 0.1, 0.0]
    for c in (c_lat, c0):
        c.reset(0.0, np.zeros(6))
    for u_acting in (0.0, 7.5):
        c_lat._u_acting = u_acting            # the force commanded last, acting until t + latency
        u = c_lat(100 * DT, x)
        pred = solve_ivp(lambda t, y: dyn.state_derivative(LAB, y, u_acting), (0.0, lat), x,
                         method="DOP853", rtol=1e-11, atol=1e-11).y[:, -1]
        c0.reset(0.0, np.zeros(6))
        c_lat.reset(0.0, np.zeros(6))
        assert u == pytest.approx(c0(100 * DT + lat, pred), abs=2e-3)


def _run_with_latency(ctrl, dt, latency):
    """1 kHz RK4 with end stops; the controller at 1/dt, each force acting `latency` after its state."""
    from cartpend_sim.integrate.stepper import rk4_step
    stops = EndStops.for_plant(LAB, RAIL)
    x, u_now, pending, xs = np.zeros(6), 0.0, [], []
    ctrl.reset(0.0, x.copy())
    every, delay = int(round(dt / 1e-3)), int(round(latency / 1e-3))
    for ms in range(4600):
        if ms % every == 0:
            pending.append((ms + delay, float(np.clip(ctrl(ms * 1e-3, x.copy()), -FORCE, FORCE))))
        while pending and pending[0][0] <= ms:
            u_now = pending.pop(0)[1]
        x = rk4_step(LAB, x, u_now, 1e-3, stops)
        xs.append(x)
    xs = np.array(xs)
    return swingup_time(np.arange(len(xs)) * 1e-3, xs), np.max(np.abs(xs[:, 0]))


def test_latency_compensation_keeps_the_swing_up_at_50_hz_with_10_ms_of_latency():
    # the realtime node at 50 Hz: the solve (about 9 ms here) and transport delay every force; without
    # the prediction the swing-up is lost (as it is for trajopt_swingup), with it it is not
    kw = dict(dt=0.02, force_limit=FORCE, rail_length=RAIL)
    t_plain, _ = _run_with_latency(build("nmpc", LAB, {}, **kw), 0.02, 0.010)
    t_comp, q1 = _run_with_latency(build("nmpc", LAB, {"nmpc.latency": 0.010}, **kw), 0.02, 0.010)
    assert t_plain == math.inf
    assert t_comp <= 2.5 and q1 < RAIL / 2
