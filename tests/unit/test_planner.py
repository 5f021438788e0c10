"""mintime (the minimum-time swing-up planner) and replan_swingup (swing-up from any state, re-planned).

References independent of the code under test: an accurate re-simulation of a plan's force with
scipy's DOP853 (the plan's T and end, the limits along the whole motion), the closed loop integrated
by cartpend_sim.integrate.simulate (RK4 1 kHz with the rail end stops), the swing-up criterion of
cartpend_control.metrics.  The quoted figures (T_min on lab) are asserted within the tolerance measured
for the mesh used here (docs/swingup.md).
"""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import ParameterError, PlantParams

from cartpend_control import registry
from cartpend_control.planning.mintime import MinTimePlanner, solve_min_time, upright_ends
from cartpend_control.planning.plan import TrajectoryOptimizationError
from _support.controllers import build
from cartpend_control.metrics import time_to_upright as swingup_time

from _support.controllers import swing_up_counting_sqp_steps

# IPOPT solves (the rest plan, re-plans): about 40 s in all on a quiet machine, minutes at a load of 15
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

LAB = PlantParams(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)
RAIL, FORCE, DT = 1.0, 40.0, 0.005
UP = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])


def resimulate(plant, sol):
    """The plan's force u(t) applied open loop from its x0, DOP853 at 1e-11 (steps within a mesh
    interval, where u is one quadratic); dense states at 2 ms."""
    h = sol.duration / sol.intervals
    ts = np.linspace(0.0, sol.duration, int(round(sol.duration / 0.002)) + 1)
    r = solve_ivp(lambda t, x: dyn.state_derivative(plant, x, float(sol.force(t))),
                  (0.0, sol.duration), sol.x[0], method="DOP853", rtol=1e-11, atol=1e-11,
                  t_eval=ts, max_step=h / 2)
    assert r.success
    return r.y.T


def wrapped(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# ---- the planner -----------------------------------------------------------------------------

def test_upright_ends_are_the_upright_equivalents_nearest_the_start():
    ends = upright_ends([0.0, 0.0, 0.0, 0, 0, 0])
    assert len(ends) == 6
    for q2f, q3f in ends:
        assert abs(wrapped(q2f - math.pi)) < 1e-12 and abs(wrapped(q3f)) < 1e-12   # upright
        assert abs(q2f) == pytest.approx(math.pi) and abs(q3f) <= 2 * math.pi + 1e-12
    assert ends[0][1] == 0.0                     # the elbow without a turn is the nearest
    x = [0.0, 7.0, -6.0, 0, 0, 0]                # arm 1 past a full turn, elbow near -2 pi
    e = upright_ends(x, elbow_turns=False)
    assert sorted(q2 for q2, _ in e) == pytest.approx([math.pi, 3 * math.pi])
    assert all(q3 == pytest.approx(-2 * math.pi) for _, q3 in e)


def test_minimum_time_with_the_elbow_turn_is_the_quoted_limit_and_resimulates():
    """Lab, 40 N, rail +-0.5 m, cart end free: the issue's independent T_min = 0.679 s (elbow one
    turn round). Measured here (N = 40): 0.6793 s; the plan meets the limits and an accurate
    re-simulation of its force ends upright."""
    planner = MinTimePlanner(LAB, force_limit=FORCE, intervals=40, effort_weight=0.01)
    sol = planner.solve(np.zeros(6), rail_length=RAIL, ends=[(math.pi, -2 * math.pi)],
                        guesses=(), rollouts=2, rollout_samples=512)
    rep = sol.settings["report"]
    assert sol.duration == pytest.approx(0.679, abs=0.005)
    assert rep["force_bound"] == FORCE and rep["rail_bound"] == 0.5 and rep["force_margin"] == 0
    assert rep["peak_force"] <= FORCE + 1e-6
    assert np.mean(np.abs(np.r_[sol.u, sol.u_mid]) > 0.95 * FORCE) > 0.8      # bang-bang
    xs = resimulate(LAB, sol)
    assert np.max(np.abs(xs[:, 0])) <= 0.5 + 2e-3
    end = xs[-1]
    assert abs(end[1] - math.pi) < 0.02 and abs(end[2] + 2 * math.pi) < 0.02   # the turn
    assert np.max(np.abs(end[3:])) < 0.2
    assert np.max(np.abs(end - sol.x[-1])) < 0.2


def test_minimum_time_with_margins_and_the_elbow_straight():
    """q3(T) = 0: 1.013 s (issue; measured 1.0135 s at N = 60, here N = 40); under the trajopt's
    margins (32 N, +-0.4 m, cart back at 0) 1.12 s (issue; measured 1.1197 s)."""
    planner = MinTimePlanner(LAB, force_limit=FORCE, intervals=40, effort_weight=1e-3)
    s1 = planner.solve(np.zeros(6), rail_length=RAIL, ends=[(math.pi, 0.0)], guesses=("swing-",))
    assert s1.duration == pytest.approx(1.013, abs=0.01)
    s2 = planner.solve(np.zeros(6), rail_length=RAIL, ends=[(math.pi, 0.0)], guesses=("swing-",),
                       force_fraction=0.8, rail_margin=0.1, cart_final=0.0)
    rep = s2.settings["report"]
    assert s2.duration == pytest.approx(1.12, abs=0.01)
    assert rep["force_bound"] == pytest.approx(32.0) and rep["force_margin"] == pytest.approx(8.0)
    assert rep["rail_bound"] == pytest.approx(0.4) and rep["rail_margin"] == pytest.approx(0.1)
    assert rep["peak_force"] <= 32.0 + 1e-6 and rep["peak_cart"] <= 0.4 + 1e-6
    assert s2.x[-1, 0] == pytest.approx(0.0, abs=1e-9)
    # open loop, the upright's unstable modes (16 1/s) amplify the mesh error over the last
    # 0.4 s (measured end error 0.48 rad at N = 40, 0.13 rad at N = 80): compare the first half
    xs = resimulate(LAB, s2)
    ts = np.linspace(0.0, s2.duration, len(xs))
    half = ts <= 0.5 * s2.duration
    assert np.max(np.abs(xs[half, :3] - s2.state(ts[half])[:, :3])) < 0.02   # measured 0.008


def test_planner_refuses_what_cannot_be_planned():
    with pytest.raises(ValueError, match="outside the usable rail"):
        solve_min_time(LAB, force_limit=FORCE, rail_length=RAIL, x0=[0.45, 0, 0, 0, 0, 0],
                       rail_margin=0.1, intervals=8)
    with pytest.raises(ValueError, match="force_fraction"):
        solve_min_time(LAB, force_limit=FORCE, rail_length=RAIL, force_fraction=1.5, intervals=8)
    # 0.5 N cannot raise the arms (2 J) within 1 s on the rail
    with pytest.raises(TrajectoryOptimizationError) as err:
        solve_min_time(LAB, force_limit=0.5, rail_length=RAIL, max_time=1.0, intervals=20,
                       ends=[(math.pi, 0.0)], guesses=("straight",))
    assert "did not converge" in str(err.value)


# ---- replan_swingup ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rest_cache(tmp_path_factory):
    """The cache directory that holds the default rest plan once ``ctrl`` is built."""
    return tmp_path_factory.mktemp("replan_cache")


@pytest.fixture(scope="module")
def ctrl(rest_cache):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CARTPEND_CACHE_DIR", str(rest_cache))
        c = build("replan_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
        assert not c.loaded_from_cache
        again = build("replan_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
        assert again.loaded_from_cache
        assert again.rest_solution.duration == c.rest_solution.duration
    return c


def closed_loop(ctrl, x0, t_final):
    return simulate(LAB, x0, t_final, dt_out=DT, controller=ctrl, control_period=DT,
                    force_limit=FORCE, method="rk4", dt=1e-3,
                    end_stops=EndStops.for_plant(LAB, RAIL))


def test_registered_and_every_controller_has_the_realtime_hook():
    assert "replan_swingup" in registry.CONTROLLERS
    for name in ("pid_cart", "lqr_upright"):
        c = registry.make_controller(name, {}, LAB, dt=DT, force_limit=FORCE, rail_length=RAIL)
        assert c.set_realtime(True) is None          # the base class's no-op
    with pytest.raises(ParameterError, match="replan_swingup.nope"):
        build("replan_swingup", LAB, {"replan_swingup.nope": 1}, dt=DT, force_limit=FORCE, rail_length=RAIL)


def test_swing_up_from_rest_along_the_cached_minimum_time_plan(ctrl):
    T = ctrl.rest_solution.duration
    rep = ctrl.rest_solution.settings["report"]
    assert rep["force_bound"] == pytest.approx(32.0) and rep["rail_bound"] == pytest.approx(0.4)
    assert T < 1.0                                  # measured 0.831 s (the elbow a turn round)
    ctrl.plans.clear()
    tr = closed_loop(ctrl, np.zeros(6), T + 2.6)
    ts = swingup_time(tr.t, tr.x)
    assert ts <= T + 0.05                           # measured 0.81 s
    assert np.max(np.abs(tr.x[:, 0])) < 0.45 and np.max(np.abs(tr.force)) <= FORCE
    assert ctrl.status().phase == "balance" and ctrl.plans == []


def test_the_time_varying_lqr_still_tracks_the_rest_plan(rest_cache, monkeypatch):
    """``tracker: tvlqr`` (the TVLQR along the rest plan, the tracker before nmpc_rti)."""
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(rest_cache))
    c = build("replan_swingup", LAB, {"replan_swingup.tracker": "tvlqr"}, dt=DT, force_limit=FORCE,
                      rail_length=RAIL)
    assert c.loaded_from_cache and c.tracker is None
    T = c.rest_solution.duration
    tr = closed_loop(c, np.zeros(6), T + 2.6)
    assert swingup_time(tr.t, tr.x) <= T + 0.05                     # measured 0.81 s
    assert c.status().phase == "balance" and c.plans == []


def test_nmpc_rti_tracks_the_minimum_time_rest_plan_within_the_force_limit(ctrl, rest_cache,
                                                                          monkeypatch):
    """nmpc_rti with ``reference: mintime``: its nominal is replan_swingup's rest plan (the same
    TVLQR samples and cost-to-go), and on the nominal plant (RK4 1 kHz, end stops) it swings up
    along it (criterion: cartpend_control.metrics) within the hard force bound, one SQP step a period."""

    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(rest_cache))     # the rest plan ctrl solved
    c = build("nmpc_rti", LAB, {"nmpc_rti.reference": "mintime", "nmpc_rti.compiled": False}, dt=DT,
                force_limit=FORCE, rail_length=RAIL)
    assert c.reference.loaded_from_cache
    assert np.array_equal(c.reference.plan.x, ctrl.rest_plan.x)
    assert np.array_equal(c.reference.plan.P, ctrl.rest_plan.P)
    T = ctrl.rest_solution.duration
    tr, steps = swing_up_counting_sqp_steps(c, LAB, T + 2.2, DT, FORCE, RAIL)
    assert swingup_time(tr.t, tr.x) <= T + 0.05                     # measured 0.81 s (T 0.831 s)
    assert np.max(np.abs(tr.force)) <= FORCE and np.max(np.abs(tr.x[:, 0])) < 0.45
    assert c.status().phase == "balance" and c.solver_failures == 0
    assert set(steps[1:]) == {1}
    with pytest.raises(ParameterError, match="nmpc_rti.reference must be one of trajopt.*mintime"):
        build("nmpc_rti", LAB, {"nmpc_rti.reference": "plan"}, dt=DT, force_limit=FORCE, rail_length=RAIL)


#: a Monte Carlo plant that the design model loses near the force limit: arms 8 and 7 % long,
#: gravity 5 % low, bob 5 % heavy, cart 7 % light (tests/unit/test_identify.py identifies it)
LONG_ARMS = PlantParams(
    cart_mass=1.116, link1_length=0.324, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.2675, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.105,
    bob_inertia=9.0e-6, gravity=9.3195, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4)


@pytest.mark.parametrize("identify", [True, False])
def test_identification_rescues_the_fast_swing_up_of_a_plant_with_long_arms(ctrl, rest_cache,
                                                                            monkeypatch, identify):
    """The default tracker (nmpc_rti along the rest plan) with one period of transport delay in the
    loop, declared (``nmpc_rti.latency`` = dt): identifying the plant during the swing-up it swings
    up LONG_ARMS in the nominal's time, its prediction model within 1 % of the plant's constants;
    with the design model it loses that plant (re-plans, not upright within 3.5 s)."""
    from cartpend_bringup.evaluate_run import closed_loop as delayed_loop

    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(rest_cache))     # the rest plan ctrl solved
    c = build("replan_swingup", LAB, {"nmpc_rti.latency": DT, "replan_swingup.identify": identify},
                      dt=DT, force_limit=FORCE, rail_length=RAIL)
    assert c.loaded_from_cache and c.tracker is not None
    x, f = delayed_loop(LONG_ARMS, c, 3.5, dt=DT, substeps=5, force_limit=FORCE, rail=RAIL, delay=1)
    ts = swingup_time(np.arange(len(x)) * DT, x, hold=1.0)
    model = c.tracker.model_constants[:7] / np.array(LONG_ARMS.lumped[:7]) - 1.0
    if identify:
        assert ts <= c.rest_solution.duration + 0.05          # measured 0.81 s (plan 0.831 s)
        assert c.plans == [] and c.status().phase == "balance"
        assert np.max(np.abs(model)) < 0.01                   # measured 0.6 %
    else:
        assert ts == math.inf and len(c.plans) >= 1          # measured: 5 re-plans
        assert np.max(np.abs(model)) > 0.1                    # the design's constants


def test_the_loops_delay_need_not_be_declared(ctrl, rest_cache, monkeypatch):
    """The defaults (nothing declared) with one period of transport delay in the loop: the tracker
    estimates the delay with the constants and starts its problem after it; LONG_ARMS swings up in
    the nominal's time, the delay within 0.3 ms of the period, the model within 1 %."""
    from cartpend_bringup.evaluate_run import closed_loop as delayed_loop

    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(rest_cache))
    c = build("replan_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    assert c.tracker.params["latency"] == 0.0 and c.tracker.latency == 0.0
    x, f = delayed_loop(LONG_ARMS, c, 3.5, dt=DT, substeps=5, force_limit=FORCE, rail=RAIL, delay=1)
    ts = swingup_time(np.arange(len(x)) * DT, x, hold=1.0)
    assert ts <= c.rest_solution.duration + 0.05 and c.plans == []      # measured 0.81 s
    assert c.tracker.latency == pytest.approx(DT, abs=3e-4)             # measured 4.96 ms
    model = c.tracker.model_constants[:7] / np.array(LONG_ARMS.lumped[:7]) - 1.0
    assert np.max(np.abs(model)) < 0.01
    c.reset(0.0, np.zeros(6))             # the tracking after a reset starts from the design
    c(0.0, np.zeros(6))
    assert c.tracker.latency == 0.0
    assert np.array_equal(c.tracker.model_constants, np.array(LAB.lumped))


def _realtime_loop(ctrl, plant, t_final, *, age=2e-4, compute=7e-4, transport=2e-4, extra_tick=1,
                   burst=False):
    """The node's realtime path without a middleware: a plant stepped by RK4 at 1 kHz that
    publishes its state every 2 ms (age ``age`` on arrival), the node's ControllerCore in
    realtime mode, and each command applied at the plant's first physics tick after it arrives
    (``compute`` + ``transport`` after its state's arrival) plus ``extra_tick`` ticks (the bench's
    driver).  ``burst``: as the simulator node paces itself, the two steps of each 2 ms period are
    taken at its end with the commands that arrived by then (a command acts from the start of the
    period it arrived in, plus ``extra_tick``).  Returns the states (one per tick) and the delay
    from each command's t_act (the time the core computed it for) to the tick it acted from."""
    from cartpend_sim.integrate.stepper import rk4_step
    from cartpend_control.controller_core import ControllerCore
    from cartpend_control.controller_config import CoreConfig

    stops = EndStops.for_plant(plant, RAIL)
    now = [0.0]
    core = ControllerCore(CoreConfig(lockstep=False, control_rate=1.0 / DT), ctrl, LAB,
                          clock=lambda: now[0])
    x, force, pending, xs, delays = np.zeros(6), 0.0, [], [], []
    h = 1e-3
    for k in range(int(round(t_final / h))):
        while pending and pending[0][0] <= k:
            force = pending.pop(0)[1]
        if k % 2 == 0:
            now[0] = k * h + age
            cmd = core.on_state(2_000_000 * (k // 2), x[:3], x[3:], force, now=now[0])
            if cmd is not None and cmd.evaluated:
                arrive = (now[0] + compute + transport) / h
                if burst:
                    tick = max(2 * math.ceil(arrive / 2 - 1e-9) - 2 + extra_tick, k + 1)
                else:
                    tick = math.ceil(arrive - 1e-9) + extra_tick
                pending.append((tick, cmd.force))
                delays.append(tick * h - (k * h + core.last_horizon))
        xs.append(x)
        x = rk4_step(plant, x, force, h, stops)
    return np.array(xs), np.array(delays)


@pytest.mark.parametrize("burst, delay", [(False, 2.6e-3), (True, 0.6e-3)])
def test_the_realtime_path_identifies_the_plant_and_what_is_left_of_the_delay(ctrl, rest_cache,
                                                                               monkeypatch, burst,
                                                                               delay):
    """In the node (realtime, states at 500 Hz off the control grid, each call given the state
    predicted to when its force acts) the tracker identifies from its calls: LONG_ARMS swings up in
    the nominal's time, the model within 1 %, and the delay it estimates is what the core's
    compensation leaves (the plant applies a command at its next physics tick, plus one; or, as
    the simulator node, at the end of the 2 ms period it arrived in, from that period's start)."""
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(rest_cache))
    c = build("replan_swingup", LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    xs, delays = _realtime_loop(c, LONG_ARMS, 2.5, burst=burst)
    ts = swingup_time(np.arange(len(xs)) * 1e-3, xs, hold=1.0)
    assert ts <= c.rest_solution.duration + 0.05 and c.plans == []      # measured 0.807 s
    assert delays == pytest.approx(delay, abs=1e-9)                       # every command alike
    assert c.tracker.latency == pytest.approx(delay, abs=2e-4)
    model = c.tracker.model_constants[:7] / np.array(LONG_ARMS.lumped[:7]) - 1.0
    assert np.max(np.abs(model)) < 0.01


@pytest.fixture(scope="module")
def mid_swing(ctrl):
    """The state 0.3 s into the nominal swing-up (arms moving fast, far from upright)."""
    tr = closed_loop(ctrl, np.zeros(6), 0.3)
    x = tr.x[-1].copy()
    assert np.max(np.abs(wrapped(x[1:3] - UP[1:3]))) > 1.0 and np.max(np.abs(x[4:])) > 3.0
    return x


def test_restart_mid_swing_replans_and_balances_deterministically(ctrl, mid_swing):
    """A controller reset at a state mid-swing (a restart, a simulator reset): it holds, plans from
    the state predicted planning_latency ahead, adopts the plan exactly then, swings up and
    balances; the run is reproducible bit for bit."""
    runs = []
    for _ in range(2):
        ctrl.plans.clear()
        tr = closed_loop(ctrl, mid_swing, 4.0)
        runs.append((tr.x.copy(), [p for p in ctrl.plans]))
        assert ctrl.status().phase == "balance"
        assert swingup_time(tr.t, tr.x, hold=1.0) < 3.0
        assert np.max(np.abs(tr.x[:, 0])) < 0.5
        first = ctrl.plans[0]
        assert first.requested == 0.0 and first.adopt_at == pytest.approx(0.3)
        for rec in ctrl.plans:          # deterministic: adopted exactly planning_latency later
            if rec.status == "ok":
                assert rec.adopted == pytest.approx(rec.adopt_at)
                assert rec.adopt_at == pytest.approx(rec.requested + 0.3)
    assert np.array_equal(runs[0][0], runs[1][0])
    assert [p.duration for p in runs[0][1]] == [p.duration for p in runs[1][1]]


def test_recovers_from_a_push_while_balancing(ctrl):
    """Balancing at upright, the arms are kicked (q2' += 4 rad/s, beyond the catch): no latched
    fault, a re-plan, upright again."""
    stops = EndStops.for_plant(LAB, RAIL)
    ctrl.plans.clear()
    tr1 = closed_loop(ctrl, UP + [0, 0.05, 0, 0, 0, 0], 1.0)
    assert ctrl.status().phase == "balance" and ctrl.plans == []
    x = tr1.x[-1] + [0, 0, 0, 0, 4.0, 0]
    from cartpend_sim.integrate.stepper import rk4_step
    phases, xs = set(), [x]
    for k in range(int(4.0 / DT)):
        u = ctrl(1.0 + k * DT, x)
        phases.add(ctrl.status().phase)
        for _ in range(5):
            x = rk4_step(LAB, x, u, DT / 5, stops)
        xs.append(x)
    xs = np.array(xs)
    assert "fault" not in phases and len(ctrl.plans) >= 1
    assert swingup_time(np.arange(len(xs)) * DT, xs, hold=1.0) < 3.0
    assert ctrl.status().phase == "balance"


def test_catches_near_upright_without_a_plan(ctrl):
    ctrl.plans.clear()
    tr = closed_loop(ctrl, UP + [0.05, 0.15, -0.15, 0, 0.3, 0], 3.0)
    assert ctrl.plans == []
    assert swingup_time(tr.t, tr.x, hold=1.0) < 1.5


def test_the_rail_end_is_the_only_latched_stop_and_says_so(ctrl):
    ctrl.reset(0.0, np.zeros(6))
    assert ctrl(0.0, np.zeros(6)) != 0.0 or ctrl.status().phase == "swingup"
    assert ctrl(DT, np.array([0.5, 0.3, 0.0, 0.8, 0.0, 0.0])) == 0.0
    st = ctrl.status()
    assert st.phase == "fault" and "rail end stop" in st.message and "unsafe" in st.message
    assert ctrl(2 * DT, np.zeros(6)) == 0.0 and ctrl.status().phase == "fault"   # latched
    ctrl.reset(3 * DT, np.zeros(6))
    assert ctrl.status().phase != "fault"
    with pytest.raises(ValueError, match="finite"):
        ctrl(4 * DT, np.array([0.0, np.nan, 0, 0, 0, 0]))


def test_realtime_mode_never_waits_for_the_planner(ctrl, mid_swing, monkeypatch):
    """set_realtime(True): while the worker is busy the call returns the hold at once.  A plan ready
    within late_drop of its adoption time is adopted, indexed from that time; one ready later is
    dropped (the plant has followed the hold past the plan's start) and re-planned for 1.5 times the
    solve time it showed.  The first plan is planned planning_latency_rt ahead, and the worker's
    budget is the time after which its plan could only be dropped.  (In real time the worker is a
    process; here a thread stands in for it, gated by the test.)"""
    import concurrent.futures

    gate = threading.Event()
    budgets = []
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)

    class GatedWorker:
        """Stands in for the planner process: records each request's budget and solves once the
        gate opens, reporting a solve time of 0.4 s."""

        def set_realtime(self, flag, priority=0):
            return ""

        def submit(self, x_start, budget=None):
            budgets.append(budget)

            def work():
                gate.wait(120.0)
                sol, plan, _ = ctrl.replanner.plan_from(np.asarray(x_start, dtype=float))
                return sol, plan, 0.4
            return pool.submit(work)

    monkeypatch.setattr(ctrl, "worker", GatedWorker())
    late_drop = ctrl.params["late_drop"]
    try:
        ctrl.set_realtime(True)
        for late_steps, dropped in ((int(round(late_drop / DT)), False), (40, True)):
            ctrl._solve_wall = None     # no solve time shown yet: the latency is planning_latency_rt
            ctrl.plans.clear()
            budgets.clear()
            gate.clear()
            ctrl.reset(0.0, mid_swing)
            x = mid_swing
            n_rt = int(round(ctrl.params["planning_latency_rt"] / DT))
            k_ready = n_rt + late_steps               # t_a = planning_latency_rt, then late_steps late
            for k in range(k_ready):
                u = ctrl(k * DT, x)
                assert u == pytest.approx(ctrl._hold_force(x))
            assert ctrl.plans == [] and ctrl.status().phase == "swingup"
            # in real time the hold damps the arms while a plan is awaited (hold_law auto)
            assert ctrl._damping
            gate.set()
            ctrl._future.result(timeout=300.0)        # synchronisation, not a timing assertion
            ctrl(k_ready * DT, x)
            rec = ctrl.plans[-1]
            assert rec.adopt_at == pytest.approx(n_rt * DT)
            assert budgets[0] == pytest.approx(n_rt * DT + late_drop)
            if dropped:
                assert rec.status.startswith("dropped") and math.isnan(rec.adopted)
                assert ctrl._mode == "hold" and ctrl._future is not None
                # re-planned from now, for the latency the worker has shown
                assert ctrl._k_request == k_ready and ctrl._k_adopt == k_ready + int(math.ceil(1.5 * 0.4 / DT))
                assert budgets[1] == pytest.approx(int(math.ceil(1.5 * 0.4 / DT)) * DT + late_drop)
            else:
                assert rec.status == "ok" and rec.adopted == pytest.approx(k_ready * DT)
                assert ctrl._k_plan == n_rt               # indexed from t_a
    finally:
        gate.set()
        ctrl._realtime = False
        pool.shutdown(wait=True)


def test_a_realtime_replan_stops_trying_once_its_budget_is_spent(ctrl, mid_swing):
    """In real time the worker gets the wall time after which its plan could only be dropped: with
    that budget spent no try starts, the failure says so, and it reports the time it took."""
    with pytest.raises(TrajectoryOptimizationError, match="budget 0.000 s spent") as info:
        ctrl.replanner.plan_from(mid_swing, 0.0)
    assert info.value.status == "no_convergence" and info.value.wall >= 0.0


def test_the_damping_hold_brings_swinging_arms_to_where_the_rest_plan_starts():
    """The hold (the LQR about hanging, within hold_force) is a damper: from arms swinging 1.2 rad
    at both joints on the nominal plant, the arms' energy falls and the state enters rest_entry
    (where the cached rest plan starts, no solve needed) within 6 s, the force within its bound."""
    from cartpend_control.design.energy import pendulum_energy
    from cartpend_sim.integrate.stepper import rk4_step
    ctrl = build("replan_swingup", LAB, {"replan_swingup.hold_law": "damp"}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    x0 = np.array([0.1, 1.2, -1.2, 0.0, 0.0, 0.0])
    assert not ctrl.predicted_catch(x0) and not ctrl._at_rest(x0)
    e_rest = float(pendulum_energy(LAB, np.zeros(6)))
    e0 = float(pendulum_energy(LAB, x0)) - e_rest
    stops = EndStops.for_plant(LAB, RAIL)
    x, entered = x0.copy(), None
    lim = ctrl.params["hold_force"] * FORCE
    for k in range(int(6.0 / DT)):
        if ctrl._at_rest(x):
            entered = k * DT
            break
        u = ctrl._hold_force(x)
        assert abs(u) <= lim + 1e-12 or abs(x[3]) > 0.0 and abs(u) == FORCE   # the rail brake may use all
        for _ in range(5):
            x = rk4_step(LAB, x, u, DT / 5, stops)
    assert entered is not None, "the damping hold did not reach rest_entry within 6 s"
    assert float(pendulum_energy(LAB, x)) - e_rest < 0.01 * e0


# ---- cartpend plan ----------------------------------------------------------------------------

def test_cartpend_plan_prints_the_plan_and_writes_it(tmp_path, capsys):
    from cartpend_bringup import plan_cli
    out = tmp_path / "plan.csv"
    rc = plan_cli.main(["--preset", "lab", "--force-fraction", "0.8", "--rail-margin", "0.1",
                        "--cart-end", "centre", "--no-elbow-turns", "--intervals", "30",
                        "--rollouts", "0", "--csv", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    T = float(text.split("T = ")[1].split(" s")[0])
    assert T == pytest.approx(1.12, abs=0.02)
    assert "force bound 32 N (margin 8 N" in text and "rail bound +-0.4 m (margin 0.1 m" in text
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert open(out).readline().strip() == "t,q1,q2,q3,q1d,q2d,q3d,u"
    assert data[-1, 0] == pytest.approx(T, abs=1e-4)
    assert abs(wrapped(data[-1, 2] - math.pi)) < 1e-6 and abs(data[-1, 1]) < 1e-6
    # the bound holds where the collocation imposes it (knots and midpoints: every 2nd sample of a
    # 30-interval plan is not one, so check the plan itself); between them the quadratic may pass it
    assert float(text.split("peak ")[1].split(" N")[0]) <= 32.0 + 1e-3
    assert plan_cli.main(["--intervals", "3"]) == 2
    assert plan_cli.main(["--cart-end", "left"]) == 2
    assert "cartpend plan: error:" in capsys.readouterr().err


# ---- a small force bound: the rest plan's longer guesses ----------------------------------------

def test_rest_plan_at_16_newtons_is_found_is_slower_than_the_20_newton_limit_and_swings_up(
        tmp_path, monkeypatch):
    """force_fraction 0.4 (16 N): the 1 s guesses do not converge; the longer ones do.  Independent
    bound: at 16 N and +-0.4 m the swing-up cannot be faster than T_min at 20 N on the whole rail
    (1.106 s, the issue's independent figure; test_minimum_time_* assert the planner's 1.107 s)."""
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(tmp_path))
    c = build("replan_swingup", LAB, {"replan_swingup.force_fraction": 0.4, "replan_swingup.rest_rollouts": 0},
                      dt=DT, force_limit=FORCE, rail_length=RAIL)
    sol, rep = c.rest_solution, c.rest_solution.settings["report"]
    assert rep["force_bound"] == pytest.approx(16.0) and rep["rail_bound"] == pytest.approx(0.4)
    assert 1.106 < sol.duration < 4.0                               # measured 2.18 s
    assert np.max(np.abs(np.r_[sol.u, sol.u_mid])) <= 16.0 + 1e-6
    # (open loop the 40-interval mesh of a 1.7 s plan is too coarse to follow: DOP853 with its force
    # is 0.18 rad off within the first half; the plan is tracked in closed loop)
    # closed loop on the nominal plant (RK4 1 kHz, end stops): swung up, on the rail
    tr = closed_loop(c, np.zeros(6), sol.duration + 2.6)
    t_up = swingup_time(tr.t, tr.x)
    assert t_up <= sol.duration + 0.05
    assert np.max(np.abs(tr.x[:, 0])) < 0.45 and c.plans == []
