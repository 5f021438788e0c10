"""nmpc_rti: nmpc's problem by real-time iteration (one Gauss-Newton SQP step per period).

References independent of the code under test: IPOPT on the same problem (``nmpc``, the exact
Hessian, tol 1e-10) for the RTI's fixed point; the TVLQR of the nominal (a separate Riccati design,
tests/unit/test_trajopt.py checks it) for the feedback near the nominal; scipy DOP853 for the
prediction; the project's simulator (RK4 at 1 kHz with the end stops, ZOH) for the closed loop.
Timing is not asserted here (bench/bench_nmpc.py measures it).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import ParameterError, PlantParams

from cartpend_sim.model.angles import state_error

from cartpend_control import registry
from cartpend_control.controllers import nmpc_rti as rti_module
from cartpend_control.controllers.nmpc_rti import NMPCRTI
from cartpend_control.numerics import codegen
from _support.controllers import build
from cartpend_control.metrics import time_to_upright as swingup_time

from _support.controllers import swing_up_counting_sqp_steps

LAB = PlantParams(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)
RAIL, FORCE, DT = 1.0, 40.0, 0.005
KW = dict(dt=DT, force_limit=FORCE, rail_length=RAIL)
UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def rti():
    return build("nmpc_rti", LAB, {}, **KW)


@pytest.fixture(scope="module")
def ipopt():
    return build("nmpc", LAB, {"nmpc.tol": 1e-10}, **KW)


def _frozen(c, t, x, calls):
    """`calls` calls at the same (t, x): SQP iterations on one problem (reset at x: near upright
    that is the balance)."""
    c.reset(0.0, x)
    for _ in range(calls):
        u = c(t, x)
    return u


def test_registered():
    assert "nmpc_rti" in registry.CONTROLLERS
    c = registry.make_controller("nmpc_rti", {"nmpc_rti.compiled": False}, LAB, **KW)
    assert isinstance(c, NMPCRTI) and c.status().controller == "nmpc_rti"


@pytest.mark.parametrize("step, e", [
    (60, [0.01, 0.05, -0.05, 0.0, 0.2, -0.2]),
    (200, [-0.02, -0.1, 0.08, 0.1, -0.5, 0.3]),
    (330, [0.0, 0.03, -0.02, 0.0, 0.1, 0.0]),
])
def test_fixed_point_is_the_ipopt_solution(rti, ipopt, step, e):
    # iterated at a frozen state, the Gauss-Newton SQP converges to the optimum of nmpc's problem
    # (at a minimum with a zero-residual-free cost GN and Newton share the fixed point: the KKT
    # conditions do not involve the Hessian)
    x = rti.reference.plan.x[step] + np.array(e)
    u = _frozen(rti, step * DT, x, 25)
    assert rti.last_solve.ok and rti.last_solve.step < 1e-9
    ipopt.reset(0.0, x)
    u_ip = ipopt(step * DT, x)
    assert ipopt.last_solve.status == "Solve_Succeeded"
    assert u == pytest.approx(u_ip, abs=1e-6)
    assert np.max(np.abs(rti.plan - ipopt.plan)) < 1e-6
    assert np.max(np.abs(rti.prediction - ipopt.prediction)) < 1e-7


def test_fixed_point_with_the_rail_active_is_the_ipopt_solution():
    # balancing 0.38 m off centre with 0.1 m of margin: the predicted cart runs into the usable
    # rail (0.40 m), the slacks and the L1 penalty are active
    kw = {"rail_margin": 0.1}
    c = build("nmpc_rti", LAB, {f"nmpc_rti.{k}": v for k, v in kw.items()}, **KW)
    ip = build("nmpc", LAB, {**{f"nmpc.{k}": v for k, v in kw.items()}, "nmpc.tol": 1e-10}, **KW)
    x = UPRIGHT + [0.38, 0.03, -0.02, 0.3, 0.0, 0.0]
    u = _frozen(c, 0.0, x, 30)
    assert c.status().phase == "balance"
    ip.reset(0.0, x)
    u_ip = ip(0.0, x)
    assert ip.last_solve.status == "Solve_Succeeded"
    assert np.max(ip.prediction[1:, 0]) > 0.4 - 1e-6          # the rail binds
    assert u == pytest.approx(u_ip, abs=1e-5)
    assert np.max(np.abs(c.prediction - ip.prediction)) < 1e-6


def test_daqp_reaches_the_same_solution(rti):
    c = build("nmpc_rti", LAB, {"nmpc_rti.qp_solver": "daqp"}, **KW)
    x = rti.reference.plan.x[150] + [0.02, 0.1, -0.1, 0.0, 0.3, 0.0]
    u = _frozen(c, 150 * DT, x, 25)
    assert u == pytest.approx(_frozen(rti, 150 * DT, x, 25), abs=1e-6)
    # and with the rail slacks active
    c = build("nmpc_rti", LAB, {"nmpc_rti.qp_solver": "daqp", "nmpc_rti.rail_margin": 0.1}, **KW)
    q = build("nmpc_rti", LAB, {"nmpc_rti.rail_margin": 0.1}, **KW)
    x = UPRIGHT + [0.38, 0.03, -0.02, 0.3, 0.0, 0.0]
    assert _frozen(c, 0.0, x, 30) == pytest.approx(_frozen(q, 0.0, x, 30), abs=1e-6)
    assert np.max(np.abs(c.prediction - q.prediction)) < 1e-7


@pytest.mark.parametrize("step", [60, 200, 330])
def test_one_rti_step_near_the_nominal_gives_the_tvlqr_feedback(step):
    # intervals of one period: the condensed QP's feedback law is the TVLQR's.  One real-time step
    # from the solution prepared at the previous period (the shifted, converged solution along the
    # nominal): the central difference (u(x* + e) - u(x* - e)) / 2 against -K_j e
    c = build("nmpc_rti", LAB, {"nmpc_rti.interval": DT, "nmpc_rti.intervals": 12,
                      "nmpc_rti.compiled": False}, **KW)
    plan = c.reference.plan
    rng = np.random.default_rng(step)
    for _ in range(2):
        e = rng.normal(scale=[1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])
        u = []
        for sign in (1.0, -1.0):
            c.reset(0.0, np.zeros(6))
            c((step - 1) * DT, plan.x[step - 1])            # cold start: converged, then prepared
            u.append(c(step * DT, plan.x[step] + sign * e))
            assert c.last_solve.iterations == 1 and c.status().phase == "swingup"
        du = 0.5 * (u[0] - u[1])
        ke = plan.K[step][0] * e
        assert abs(du + ke.sum()) <= 5e-3 * np.abs(ke).sum(), (du, -ke.sum())


def test_small_deviation_from_upright_gives_the_upright_lqr_force():
    c = build("nmpc_rti", LAB, {"nmpc_rti.interval": DT, "nmpc_rti.intervals": 12,
                      "nmpc_rti.compiled": False}, **KW)
    K = c.reference.plan.K_final
    for e in ([1e-3, 2e-3, -1e-3, 0.0, 1e-2, 0.0], [0.0, -1e-3, 1e-3, 1e-3, 0.0, -1e-2]):
        e = np.array(e)
        c.reset(0.0, UPRIGHT)
        assert c.status().phase == "balance"
        c(0.0, UPRIGHT)
        u = c(DT, UPRIGHT + e)                 # one real-time step from the prepared upright
        u_lqr = float(-(K @ e)[0])
        assert abs(u - u_lqr) <= 1e-3 * abs(u_lqr) + 1e-6


def test_compiled_and_virtual_machine_agree(rti):
    vm = build("nmpc_rti", LAB, {"nmpc_rti.compiled": False}, **KW)
    assert rti.compiled and not vm.compiled
    plan = rti.reference.plan
    for c in (rti, vm):
        c.reset(0.0, np.zeros(6))
    for k in range(40, 46):
        x = plan.x[k] + [0.0, 0.02, 0.0, 0.0, 0.1, 0.0]
        assert rti(k * DT, x) == pytest.approx(vm(k * DT, x), abs=1e-9)


def test_prediction_is_the_model_under_the_planned_forces(rti):
    x = rti.reference.plan.x[100] + [0.01, 0.05, -0.05, 0.0, 0.2, -0.2]
    _frozen(rti, 100 * DT, x, 25)
    pred, plan = rti.prediction, rti.plan
    assert np.all(np.abs(plan) <= FORCE + 1e-9)
    xk = x.copy()
    for k, (length, u) in enumerate(zip(rti.lengths, plan)):
        sol = solve_ivp(lambda t, y: dyn.state_derivative(LAB, y, u), (0.0, length), xk,
                        method="DOP853", rtol=1e-11, atol=1e-11)
        assert np.max(np.abs(sol.y[:, -1] - pred[k + 1])) < 1e-4 * (k + 1)
        xk = pred[k + 1]


def test_set_model_predicts_with_the_given_plant(rti):
    """After ``set_model(other.lumped)`` the prediction is the other plant's motion (DOP853 on it),
    not the design's."""
    other = dataclasses.replace(LAB, link1_length=0.33, link2_length=0.27, gravity=9.3)
    x = rti.reference.plan.x[100] + [0.01, 0.05, -0.05, 0.0, 0.2, -0.2]
    try:
        rti.set_model(other.lumped)
        _frozen(rti, 100 * DT, x, 25)
        pred, plan = rti.prediction, rti.plan
    finally:
        rti.set_model(LAB.lumped)
    for plant, close in ((other, True), (LAB, False)):
        sol = solve_ivp(lambda t, y: dyn.state_derivative(plant, y, plan[0]), (0.0, DT), x,
                        method="DOP853", rtol=1e-11, atol=1e-11)
        xk = sol.y[:, -1]
        for length, u in zip(rti.lengths[1:4], plan[1:4]):
            xk = solve_ivp(lambda t, y: dyn.state_derivative(plant, y, u), (0.0, length), xk,
                           method="DOP853", rtol=1e-11, atol=1e-11).y[:, -1]
        err = np.max(np.abs(xk - pred[4]))
        assert (err < 4e-4) if close else (err > 1e-2), (plant is other, err)
    with pytest.raises(ValueError, match="finite"):
        rti.set_model([math.nan] * 12)


def test_latency_of_one_period_compensates_a_transport_delay():
    """One period of delay in the loop (a FIFO: the force computed from the state at t_k acts over
    [t_k+1, t_k+2]): with ``latency`` = dt the MPC predicts over it and tracks the nominal as
    closely as without a delay (measured 1.67e-3 against 1.69e-3 rad); undeclared, the largest arm
    error along the 2 s nominal doubles (3.3e-3 rad; along the minimum-time plan the swing-up is lost,
    docs/swingup.md)."""
    from cartpend_bringup.evaluate_run import closed_loop

    errors = {}
    for latency, delay in ((0.0, 0), (DT, 1), (0.0, 1)):
        c = build("nmpc_rti", LAB, {"nmpc_rti.latency": latency}, **KW)
        n = c.reference.plan.n_steps
        x, f = closed_loop(LAB, c, n * DT + 1.0, dt=DT, substeps=5, force_limit=FORCE, rail=RAIL,
                           delay=delay)
        e = np.abs(state_error_rows(x[:n], c.reference.plan.x[:n])[:, 1:3])
        errors[(latency, delay)] = float(e.max())
        assert swingup_time(np.arange(len(x)) * DT, x, hold=0.5) < math.inf
    assert errors[(DT, 1)] < 2.0 * errors[(0.0, 0)] + 1e-3, errors
    assert errors[(0.0, 1)] > 1.6 * errors[(DT, 1)], errors


def state_error_rows(x, xr):
    return np.array([state_error(a, b) for a, b in zip(x, xr)])


def test_closed_loop_swings_up_on_lab_with_one_step_per_period(rti):
    T = rti.reference.solution.duration
    tr, steps = swing_up_counting_sqp_steps(rti, LAB, T + 2.2, DT, FORCE, RAIL)
    assert swingup_time(tr.t, tr.x) <= 2.5
    assert np.max(np.abs(tr.x[:, 0])) < RAIL / 2
    assert np.max(np.abs(tr.force)) <= FORCE
    assert rti.status().phase == "balance" and rti.solver_failures == 0
    assert steps[0] > 1 and set(steps[1:]) == {1}       # a cold start, then one SQP step a period


def test_rail_is_a_constraint_where_the_upright_lqr_overruns_it():
    c = build("nmpc_rti", LAB, {"nmpc_rti.rail_margin": 0.1}, **KW)
    K = c.reference.plan.K_final

    def lqr(t, x):
        return float(-(K @ state_error(x, UPRIGHT))[0])

    x0 = UPRIGHT + [0.38, 0.0, 0.0, 0.0, 0.0, 0.0]
    kw = dict(dt_out=DT, control_period=DT, force_limit=FORCE, method="rk4", dt=1e-3)
    ref = simulate(LAB, x0, 3.0, controller=lqr, **kw)
    tr = simulate(LAB, x0, 3.0, controller=c, **kw)
    assert np.max(ref.x[:, 0]) > 0.4 + 0.01
    assert np.max(tr.x[:, 0]) < 0.4 + 2e-3
    assert c.status().phase == "balance" and c.solver_failures == 0
    assert np.max(np.abs(state_error(tr.x[-1], UPRIGHT))) < 0.01


def _at_step_100(rti):
    """rti reset at hanging and run at step 100 of its nominal: (the nominal, the plan solved there)."""
    plan = rti.reference.plan
    rti.reset(0.0, np.zeros(6))
    rti(100 * DT, plan.x[100])
    return plan, rti.plan.copy()


def test_a_failed_qp_uses_the_previous_solution_then_faults(rti, monkeypatch):
    plan, previous = _at_step_100(rti)
    real = rti._feedback.call

    def failing():
        real()
        rti._ok[0] = 0.0                    # as a QP that returns no feasible point

    with monkeypatch.context() as m:
        m.setattr(rti._feedback, "call", failing)
        u = rti(101 * DT, plan.x[101])
        assert u == pytest.approx(previous[1])  # the previous plan's force for this period
        assert "previous solution" in rti.status().message and rti.status().phase == "swingup"
        for k in range(2, rti.params["max_failures"] + 1):
            u = rti((100 + k) * DT, plan.x[100 + k])
        assert u == 0.0 and rti.status().phase == "fault" and "QP" in rti.status().message
        assert rti.solver_failures == rti.params["max_failures"]
    u = rti(106 * DT, plan.x[106])            # a cold start that succeeds: control resumes
    assert rti.status().phase == "swingup" and u != 0.0 and rti.last_solve.iterations > 1
    rti.solver_failures = 0


def test_an_ill_posed_qp_is_a_failed_solve_not_an_exception(rti, monkeypatch):
    # a diverged linearisation point gives non-finite QP data, which the QP solver refuses with an
    # exception (seen in the Monte Carlo): counted as a failed solve, the previous plan's force
    plan, previous = _at_step_100(rti)

    def ill_posed():
        raise RuntimeError("Ill-posed problem detected: LBA[8] <= UBA[8] was violated")

    failures = rti.solver_failures
    with monkeypatch.context() as m:
        m.setattr(rti._feedback, "call", ill_posed)
        assert rti(101 * DT, plan.x[101]) == pytest.approx(previous[1])
        assert rti.solver_failures == failures + 1 and "failed" in rti.status().message
    rti.solver_failures = failures


def test_diverged_qp_data_never_reach_the_qp_solver(rti, monkeypatch):
    # data beyond _DIVERGED (a blown-up prediction) fail the solve before the QP solver sees them
    # (qpOASES stopped writing any result after 1e18, for the rest of the process); a feedback
    # Function that writes nothing is replaced, and control resumes
    plan, previous = _at_step_100(rti)
    failures = rti.solver_failures
    calls = []
    real = rti._feedback.call
    rti._feedback.call = lambda: calls.append(1) or real()
    monkeypatch.setattr(rti_module, "DIVERGED", 1.0)
    assert rti(101 * DT, plan.x[101]) == pytest.approx(previous[1])
    assert calls == [] and rti.solver_failures == failures + 1
    monkeypatch.setattr(rti_module, "DIVERGED", 1e12)
    rti._feedback.call = lambda: None                       # a Function that no longer runs
    rti(102 * DT, plan.x[102])
    assert rti.solver_failures == failures + 2
    assert rti._feedback.call is not None and rti._feedback.fn is not None
    u = rti(103 * DT, plan.x[103])                            # the new Function: a good solve
    assert rti.last_solve.ok and math.isfinite(u) and rti.solver_failures == failures + 2
    rti.solver_failures = failures


def test_deviation_fault_is_latched_until_reset(rti):
    rti.reset(0.0, np.zeros(6))
    x = rti.reference.plan.x[50] + [0.0, 1.5, 0.0, 0.0, 0.0, 0.0]
    assert rti(50 * DT, x) == 0.0
    assert rti.status().phase == "fault" and "nmpc_rti.max_deviation" in rti.status().message
    assert rti(51 * DT, rti.reference.plan.x[51]) == 0.0
    rti.reset(0.0, np.zeros(6))
    assert rti.status().phase == "swingup"


@pytest.mark.parametrize("params, words", [
    ({"nmpc_rti.qp_solver": "gurobi"}, "nmpc_rti.qp_solver must be one of qpoases.*daqp"),
    ({"nmpc_rti.interval": 0.007}, "multiple of the control period"),
    ({"nmpc_rti.iterations": 0}, "nmpc_rti.iterations must be an integer.*1"),
    ({"nmpc_rti.compiled": "yes"}, "nmpc_rti.compiled must be"),
    ({"nmpc_rti.latency": 1.5 * DT}, "must be <= the control period"),
    ({"nmpc_rti.tol": 1e-6}, "valid names"),
])
def test_invalid_parameters_are_rejected(params, words):
    with pytest.raises(ParameterError, match=words):
        build("nmpc_rti", LAB, params, **KW)


def test_no_c_compiler_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(codegen, "c_compiler", lambda: None)
    with pytest.raises(ParameterError, match="nmpc_rti.compiled: true needs a C compiler"):
        build("nmpc_rti", LAB, {}, **KW)


def test_states_off_the_control_grid_give_no_force_chatter(rti):
    # the realtime node calls at the state's stamp plus a varying latency, so (t - t0) / dt is not
    # an integer: the reference is taken at that time (interpolated) and the prepared QP corrected
    # for it.  With the nearest step's reference instead, a state up to dt / 2 out of time with the
    # reference is a tracking error the swing-up gains turn into +-5 N of chatter.  Compared here:
    # the successive force changes of the same swing-up called on the grid and 0..4 ms off it
    # (the state predicted to the call time by the plant itself)
    from cartpend_sim.integrate.stepper import rk4_step

    stops = EndStops.for_plant(LAB, RAIL)
    rng = np.random.default_rng(7)

    def run(jitter):
        x, us = np.zeros(6), [0.0]
        rti.reset(0.0, x.copy())
        for k in range(240):                  # the first 1.2 s of the swing-up, its fastest part
            h = rng.uniform(0.0, 0.004) if jitter else 0.0
            xp = rk4_step(LAB, x, us[-1], h, stops) if h > 0 else x
            us.append(rti(k * DT + h, xp))
            x = rk4_step(LAB, rk4_step(LAB, x, us[-1], DT / 2, stops), us[-1], DT / 2, stops)
        return np.std(np.diff(us[2:])), x

    smooth, _ = run(False)
    jittered, x_end = run(True)
    assert rti.status().phase == "swingup" and rti.solver_failures == 0
    assert jittered < 1.3 * smooth, (jittered, smooth)
