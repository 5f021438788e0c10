"""The closed loop over topics: simulator, controller and a probe node in one process and one executor.

No launch files: the fixture builds the three nodes itself, on the test's own ROS context, in lockstep
(the simulator advances one control period only when the force command answering the latest state has
arrived; the controller runs on sim time), so every run is deterministic and independent of machine
speed.  The plant and node parameters are the ``lab`` preset's, with the simulator publishing at the
controller's rate (200 Hz, 5 physics steps per period) so that the control period is the state period.

References are independent of the topic plumbing: the closed loop of the controllers library stepped with
the model library's RK4 (``rk4_step``) and zero-order hold; the swing-up criterion is the project's one
(``cartpend_control.metrics.time_to_upright``); figures of merit are the physics ones
(|q2 - pi|, |q3| small, the cart within the rail, the applied force within the limit).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cartpend_control.metrics import time_to_upright

from _support.figures import HELD_BY_TOPIC_TESTS, record
from _support.topic import lab_flat, parameter_overrides

pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]   # lockstep: bounded by work, not time

RATE = 200.0             # Hz: simulator publish rate = controller control rate
DT = 1.0 / RATE          # s
PHYSICS_RATE = 1000.0    # Hz
UPRIGHT_TOL = 0.05       # rad


def wrap(a):
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def upright_error(x):
    x = np.atleast_2d(x)
    return np.maximum(np.abs(wrap(x[:, 1] - np.pi)), np.abs(wrap(x[:, 2])))


class System:
    """Simulator + controller + probe on one executor; the probe keeps everything it sees."""

    def __init__(self, rtc, controller: str, x0, *, command_timeout: float = 5.0, sim_extra=None,
                 ctrl_extra=None, ctrl_remap=None, ctrl_after_s: float = 0.0):
        from cartpend_msgs.msg import ControllerStatus, ForceCommand, SimulatorStatus
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState

        from cartpend_control.nodes.controller import ControllerNode
        from cartpend_sim.nodes.simulator import Simulator

        self.rtc = rtc
        self.flat = lab_flat()
        sim_params = dict(self.flat, mode="lockstep", publish_rate=RATE, physics_rate=PHYSICS_RATE,
                          initial_state=[float(v) for v in x0], command_timeout=command_timeout)
        ctrl_params = dict(self.flat, controller=controller, control_rate=RATE, use_sim_time=True)
        sim_params.update(sim_extra or {})
        ctrl_params.update(ctrl_extra or {})
        self.sim = Simulator(context=rtc.context, parameter_overrides=parameter_overrides(sim_params))
        self.probe = rtc.make_node("probe")
        self.states, self.commands, self.ctrl_status, self.sim_status, self.diags = [], [], [], [], []
        p = self.probe
        self.repeated_states = []
        p.create_subscription(JointState, "joint_states", self._on_state, 1000)
        p.create_subscription(ForceCommand, "force_command", self.commands.append, 1000)
        p.create_subscription(ControllerStatus, "controller/status", self.ctrl_status.append, 1000)
        p.create_subscription(SimulatorStatus, "simulator/status", self.sim_status.append, 100)
        p.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, 100)
        from rclpy.experimental import EventsExecutor
        self.executor = EventsExecutor(context=rtc.context)
        self.executor.add_node(self.sim)
        if ctrl_after_s > 0.0:
            # the controller starts late (a slow start on a busy machine): the simulator waits meanwhile
            self.executor.add_node(self.probe)
            self.spin_wall(ctrl_after_s)
        remap = ["--ros-args"] + [a for k, v in (ctrl_remap or {}).items() for a in ("-r", f"{k}:={v}")]
        self.ctrl = ControllerNode(context=rtc.context, parameter_overrides=parameter_overrides(ctrl_params),
                                 cli_args=remap if ctrl_remap else None)
        self.executor.add_node(self.ctrl)
        if ctrl_after_s <= 0.0:
            self.executor.add_node(self.probe)

    def _on_state(self, msg) -> None:
        # a lockstep simulator sends the state that waits for the first answer again, unchanged, for late
        # subscribers (docs/driver-contract.md); on a busy machine the controller can take longer than the
        # repeat interval to start. Kept apart, so that every other stamp must come once.
        last = self.states[-1] if self.states else None
        if (last is not None and msg.header.stamp == last.header.stamp and list(msg.position) == list(last.position)
                and list(msg.velocity) == list(last.velocity) and list(msg.effort) == list(last.effort)):
            self.repeated_states.append(msg)
        else:
            self.states.append(msg)

    # ---- running
    def t_last(self) -> float:
        if not self.states:
            return -math.inf
        s = self.states[-1].header.stamp
        return s.sec + 1e-9 * s.nanosec

    def run_until(self, t_sim: float, wall_timeout: float = 400.0) -> None:
        # the wall limit only bounds a failure: lockstep runs as fast as the machine allows
        ok = self.rtc.spin_until(self.executor, lambda: self.t_last() >= t_sim - 1e-9,
                                 timeout_sec=wall_timeout, max_iterations=10**7, spin_timeout_sec=0.05)
        assert ok, f"the loop stalled at t = {self.t_last():.4f} s (wanted {t_sim} s)"

    def spin_wall(self, seconds: float) -> None:
        import time
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def call(self, srv_type, name: str, request):
        client = self.probe.create_client(srv_type, name)
        assert self.rtc.spin_until(self.executor, client.service_is_ready, timeout_sec=10.0), name
        future = client.call_async(request)
        assert self.rtc.spin_until(self.executor, future.done, timeout_sec=30.0), f"no answer from {name}"
        return future.result()

    # ---- data
    def arrays(self, since: float = -math.inf):
        """(t, x, effort) of the probe's joint_states with t >= since."""
        rows = []
        for m in self.states:
            t = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
            if t >= since:
                rows.append([t, *m.position, *m.velocity, m.effort[0]])
        a = np.array(rows)
        return a[:, 0], a[:, 1:7], a[:, 7]

    def command_stamps(self):
        return [(c.header.stamp.sec, c.header.stamp.nanosec) for c in self.commands]

    def state_stamps(self):
        return [(s.header.stamp.sec, s.header.stamp.nanosec) for s in self.states]

    def close(self) -> None:
        self.executor.shutdown()
        for node in (self.ctrl, self.sim):
            try:
                node.destroy_node()
            except Exception:
                pass


@pytest.fixture
def system(ros_context):
    built = []

    def make(controller: str, x0, **kw) -> System:
        s = System(ros_context, controller, x0, **kw)
        built.append(s)
        return s

    yield make
    for s in built:
        s.close()


def reference_closed_loop(flat, controller: str, x0, n_periods: int):
    """The library's own closed loop: controller at t_k = k DT, RK4 at 1 kHz with the rail end stops."""
    from cartpend_control.registry import make_controller
    from cartpend_sim.integrate.stepper import EndStops, rk4_step
    from cartpend_sim.model.params import PlantParams

    plant = PlantParams.from_ros_params({k: v for k, v in flat.items() if k.startswith("plant.")})
    limit, rail = float(flat["force_limit"]), float(flat["rail_length"])
    ctrl = make_controller(controller, flat, plant, dt=DT, force_limit=limit, rail_length=rail)
    stops = EndStops.for_plant(plant, rail)
    x = np.asarray(x0, dtype=float)
    ctrl.reset(0.0, x.copy())
    xs, fs = [x.copy()], []
    sub = int(round(PHYSICS_RATE / RATE))
    for k in range(n_periods):
        f = float(np.clip(ctrl(k * DT, x), -limit, limit))
        for _ in range(sub):
            x = rk4_step(plant, x, f, 1.0 / PHYSICS_RATE, stops)
        xs.append(np.asarray(x, dtype=float).copy())
        fs.append(f)
    return np.array(xs), np.array(fs)


def assert_every_state_answered_once(s: System, t_from=-math.inf, t_to=math.inf):
    def inside(st):
        t = st[0] + 1e-9 * st[1]
        return t_from - 1e-12 <= t <= t_to + 1e-12

    waiting = s.state_stamps()[0]
    assert all((m.header.stamp.sec, m.header.stamp.nanosec) == waiting for m in s.repeated_states), \
        "a state other than the one waiting for the first answer was sent again"
    states = [st for st in s.state_stamps() if inside(st)]
    cmds = [c for c in s.command_stamps() if inside(c)]
    assert len(set(states)) == len(states), "a state stamp was published twice"
    # a copy of the waiting state that reached the controller is answered too (the simulator uses the first)
    extra = [c for c in cmds if c == waiting][1:]
    assert len(extra) <= len(s.repeated_states)
    for c in extra:
        cmds.remove(c)
    assert sorted(cmds) == sorted(states), "force commands do not answer every state exactly once"


# ------------------------------------------------------------------------------------------------
def run_as_the_library(s: System, x0, T: float):
    """Run lqr_upright to T: the states come on the grid and equal the library's closed loop (RK4 + ZOH)
    to 1e-9. Returns (t, x, effort, n periods, the library's forces)."""
    s.run_until(T)
    t, x, effort = s.arrays()
    n = int(round(T / DT))
    assert np.allclose(t[: n + 1], np.arange(n + 1) * DT, atol=1e-9)
    x_ref, f_ref = reference_closed_loop(s.flat, "lqr_upright", x0, n)
    assert np.max(np.abs(x[: n + 1] - x_ref)) < 1e-9
    return t, x, effort, n, f_ref


def test_balance_over_topics_is_the_library_closed_loop(system):
    """lqr_upright from a 0.1 rad perturbation of both arms: the topic loop reproduces the library's
    closed loop (RK4 + ZOH) state for state, and balances."""
    x0 = [0.0, math.pi + 0.1, -0.1, 0.0, 0.0, 0.0]
    s = system("lqr_upright", x0)
    t, x, effort, n, f_ref = run_as_the_library(s, x0, 3.0)
    # effort[0] of state k+1 is the force applied over period k, within the force limit
    assert np.max(np.abs(effort[1: n + 1] - f_ref)) < 1e-9
    assert np.max(np.abs(effort)) <= float(s.flat["force_limit"]) + 1e-12
    assert upright_error(x[n])[0] < 0.01 and abs(x[n, 0]) < float(s.flat["rail_length"]) / 2
    assert_every_state_answered_once(s, t_to=t[n - 1])
    forces = {(c.header.stamp.sec, c.header.stamp.nanosec): c.force for c in s.commands}
    assert forces[s.state_stamps()[0]] == pytest.approx(f_ref[0], abs=1e-12)


def test_a_late_controller_gets_the_waiting_state_and_the_same_closed_loop(system):
    """The controller starts 2.5 s after the simulator: the simulator repeats the state that waits for the
    first answer (unchanged), sim time does not move meanwhile, and the closed loop is the library's, state
    for state, with every state answered once."""
    x0 = [0.0, math.pi + 0.1, -0.1, 0.0, 0.0, 0.0]
    s = system("lqr_upright", x0, ctrl_after_s=2.5)
    assert len(s.states) == 1 and s.repeated_states, "the waiting state was not repeated"
    t, _, _, n, _ = run_as_the_library(s, x0, 0.5)
    assert_every_state_answered_once(s, t_to=t[n - 1])


@pytest.mark.parametrize("controller", ["trajopt_swingup", "nmpc", "nmpc_rti"])
def test_swingup_over_topics_is_the_library_closed_loop(system, controller):
    """From hanging at rest the topic loop is the library's closed loop (RK4 + ZOH, the same controller
    built by the registry) state for state (trajopt_swingup, nmpc_rti), so it swings up at the library's
    time: its figure of record, within 0.01 s (all three), within 2.5 s, and
    stays upright within the rail and the force limit; every state is answered once."""
    T = 5.0                  # the 2.5 s bound and the 2 s hold, with 0.5 s to spare
    s = system(controller, [0.0] * 6)
    s.run_until(T)
    t, x, effort = s.arrays()
    n = int(round(T / DT))
    tu = time_to_upright(t[: n + 1], x[: n + 1])
    assert math.isfinite(tu), f"{controller}: not upright for 2 s; final error {upright_error(x[-1])[0]:.3f} rad"
    assert tu < 2.5
    if controller != "nmpc":      # nmpc (IPOPT every period) is held by its figure alone: half a minute less
        x_ref, f_ref = reference_closed_loop(s.flat, controller, [0.0] * 6, n)
        err = np.max(np.abs(x[: n + 1] - x_ref), axis=0)
        assert np.all(err < 1e-6), f"{controller}: topic loop departs from the library's by {err}"
        assert np.max(np.abs(effort[1: n + 1] - f_ref)) < 1e-6
        assert tu == time_to_upright(t[: n + 1], x_ref)
    key = f"{controller}.nominal_swingup_s"            # the figure of record, held here
    assert key in HELD_BY_TOPIC_TESTS
    assert abs(tu - record(key)["value"]) <= 0.01, f"{key}: {tu} s over topics, recorded {record(key)['value']} s"
    assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    assert np.max(np.abs(effort)) <= float(s.flat["force_limit"]) + 1e-12
    assert s.ctrl_status[-1].phase == "balance"
    assert_every_state_answered_once(s, t_to=t[-2])


def test_energy_swingup_over_topics_swings_up_and_balances(system):
    """energy_swingup from hanging at rest over topics (lockstep, deterministic): energy pumping with
    elbow damping, the predicted catch, then lqr_upright; upright (both arms within 0.05 rad) for 2 s
    from at most 5 s on (library nominal: 4.3 s), the cart within the rail, the force within the limit,
    and the arms' energy at the upright energy at the end."""
    s = system("energy_swingup", [0.0] * 6)
    s.run_until(7.0)
    t, x, effort = s.arrays()
    tu = time_to_upright(t, x)
    assert math.isfinite(tu) and tu < 5.0, f"not upright for 2 s; final error {upright_error(x[-1])[0]:.3f} rad"
    assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    assert np.max(np.abs(effort)) <= float(s.flat["force_limit"]) + 1e-12
    assert s.ctrl_status[-1].phase == "balance"
    errors = np.array([st.energy_error for st in s.ctrl_status if np.isfinite(st.energy_error) and st.phase != "idle"])
    assert errors[0] < -1.0 and abs(errors[-1]) < 0.01
    assert_every_state_answered_once(s, t_to=t[-2])


def test_controller_switch_mid_run(system):
    """pid_cart holds the cart at rest; an unknown name is rejected with the valid names; switching to
    trajopt_swingup at t = 0.5 s builds it while pid_cart keeps answering (the plant never waits for the
    build), then it takes over at a state and swings the pendulum up.  No state goes unanswered across
    the switch.  (This is the demo's sequence; the demo itself is run in tests/topic/test_demo.py.)"""
    from cartpend_msgs.srv import SelectController

    from cartpend_control import registry

    s = system("pid_cart", [0.0] * 6)
    s.run_until(0.5)
    bad = s.call(SelectController, "controller/select", SelectController.Request(name="no_such"))
    assert bad.success is False
    assert "no_such" in bad.message and list(bad.available) == list(registry.CONTROLLERS)
    assert s.ctrl.ctrl.name == "pid_cart"
    t_request = s.t_last()
    ok = s.call(SelectController, "controller/select", SelectController.Request(name="trajopt_swingup"))
    assert ok.success is True, ok.message
    assert s.ctrl.get_parameter("controller").value == "trajopt_swingup"
    assert s.rtc.spin_until(s.executor, lambda: s.ctrl.ctrl.name == "trajopt_swingup", timeout_sec=120.0,
                            max_iterations=10**8, spin_timeout_sec=0.05)
    s.run_until(s.t_last() + 0.05)
    t_switch = s.ctrl.core._grid0          # the state at which the new controller was reset
    assert t_switch >= t_request
    s.run_until(t_switch + 6.0)
    t, x, _ = s.arrays()
    assert upright_error(x[:1])[0] > 3.0                       # it started hanging
    hanging = x[(t >= t_request) & (t <= t_switch)]
    assert np.all(upright_error(hanging) > 3.0)                # pid_cart held it hanging during the build
    tu = time_to_upright(t, x)
    assert math.isfinite(tu) and tu > t_switch
    assert {m.controller for m in s.ctrl_status if m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
            > t_switch + 0.1} == {"trajopt_swingup"}
    assert_every_state_answered_once(s, t_to=t[-2])


def test_controller_stopping_mid_swing_watchdog_zeroes_force(system):
    """The controller node goes away mid-swing: the simulator's watchdog zeroes the force (effort[0] == 0
    exactly) and keeps publishing, and says so in its status and diagnostics."""
    s = system("trajopt_swingup", [0.0] * 6, command_timeout=0.2)
    s.run_until(0.6)
    t_stop = s.t_last()
    _, x_mid, eff_mid = s.arrays(since=t_stop - 0.1)
    assert np.max(np.abs(eff_mid)) > 1.0                      # it was swinging
    s.executor.remove_node(s.ctrl)
    s.ctrl.destroy_node()
    n_before = len(s.states)
    s.spin_wall(1.0)
    assert len(s.states) > n_before + 10, "the simulator stopped publishing without a controller"
    t, x, effort = s.arrays(since=t_stop + 1.5 * DT)
    assert len(effort) > 10 and np.all(effort == 0.0)
    assert s.sim_status[-1].watchdog_tripped is True
    watchdog = [st for d in s.diags for st in d.status if st.name.endswith("watchdog")]
    assert watchdog and watchdog[-1].level == watchdog[-1].WARN


def test_simulator_reset_while_controller_runs(system):
    """Balanced after a swing-up, the simulator is reset to hanging at rest: the controller sees the jump,
    resets itself at the new state and swings up again."""
    from cartpend_msgs.srv import Reset

    s = system("trajopt_swingup", [0.0] * 6)
    s.run_until(4.0)
    assert upright_error(s.arrays()[1][-1])[0] < UPRIGHT_TOL
    resets_before = s.ctrl.counts["resets"]
    r = s.call(Reset, "simulator/reset", Reset.Request(use_initial_state=True))
    assert r.success, r.message
    t_reset = s.t_last()
    _, x_after, _ = s.arrays(since=t_reset)
    assert np.allclose(x_after[0], 0.0)
    s.run_until(t_reset + 6.0)
    assert s.ctrl.counts["resets"] == resets_before + 1
    t, x, _ = s.arrays(since=t_reset)
    tu = time_to_upright(t, x)
    assert math.isfinite(tu), f"no second swing-up; final error {upright_error(x[-1])[0]:.3f} rad"
    phases = [m.phase for m in s.ctrl_status if m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec > t_reset]
    assert phases[0] == "swingup" and phases[-1] == "balance"
    assert_every_state_answered_once(s, t_from=t_reset, t_to=t[-2])


def test_stale_state_fault_and_zero_force(system):
    """The plant stops (simulator paused) while sim time goes on: the controller reports phase 'fault'
    and answers an old state with exactly zero force; when states flow again it balances on."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    from std_srvs.srv import SetBool

    x0 = [0.0, math.pi + 0.05, 0.0, 0.0, 0.0, 0.0]
    s = system("lqr_upright", x0)
    s.run_until(1.0)
    assert s.call(SetBool, "simulator/pause", SetBool.Request(data=True)).success
    last = s.states[-1]
    t_last = s.t_last()
    clock_pub = s.probe.create_publisher(Clock, "/clock", 10)
    js_pub = s.probe.create_publisher(type(last), "joint_states", 10)
    later = t_last + 0.5                                        # > state_timeout = 0.1 s
    clock_pub.publish(Clock(clock=Time(sec=int(later), nanosec=int(round((later % 1) * 1e9)))))
    assert s.rtc.spin_until(s.executor, lambda: s.ctrl_status and s.ctrl_status[-1].phase == "fault",
                            timeout_sec=10.0)
    assert s.ctrl_status[-1].state_stale is True
    n = len(s.commands)
    js_pub.publish(last)                                        # the old state again
    assert s.rtc.spin_until(s.executor, lambda: len(s.commands) > n, timeout_sec=10.0)
    answer = s.commands[-1]
    assert (answer.header.stamp.sec, answer.header.stamp.nanosec) == (last.header.stamp.sec,
                                                                      last.header.stamp.nanosec)
    assert answer.force == 0.0
    assert s.call(SetBool, "simulator/pause", SetBool.Request(data=False)).success
    s.run_until(t_last + 2.0)
    assert s.ctrl_status[-1].phase != "fault" and s.ctrl_status[-1].state_stale is False
    assert upright_error(s.arrays()[1][-1])[0] < 0.01


# ---- recovery (degrade, don't latch) -------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_controller_restarted_mid_swing_swings_up_again(system):
    """The controller node dies mid-swing and a new one starts (a crash and a restart): the new
    replan_swingup starts from the swinging state it finds, plans from there and balances.

    Between the two the plant runs 0.25 s at 0 N, answered by the probe in lockstep, so the state the new
    controller finds is the same in every run (a wall-clock free-run by the simulator's watchdog made it
    depend on the machine's speed, and some of those states were not recovered within the run)."""
    from cartpend_msgs.msg import ForceCommand

    from cartpend_control.nodes.controller import ControllerNode

    s = system("replan_swingup", [0.0] * 6)
    s.run_until(0.45)
    assert np.max(np.abs(s.arrays(since=0.3)[2])) > 1.0         # it was swinging up
    s.executor.remove_node(s.ctrl)
    s.ctrl.destroy_node()
    zero = s.probe.create_publisher(ForceCommand, "force_command", 10)
    answered = set()

    def zero_force_until(t_end):
        m = s.states[-1]
        if (m.header.stamp.sec, m.header.stamp.nanosec) not in answered:
            answered.add((m.header.stamp.sec, m.header.stamp.nanosec))
            zero.publish(ForceCommand(header=m.header, force=0.0))
        return s.t_last() >= t_end - 1e-9

    t_stop = s.t_last()
    assert s.rtc.spin_until(s.executor, lambda: zero_force_until(t_stop + 0.25), timeout_sec=120.0,
                            max_iterations=10**6)
    t_restart = s.t_last()
    flat = dict(s.flat, controller="replan_swingup", control_rate=200.0, use_sim_time=True)
    s.ctrl = ControllerNode(context=s.rtc.context, parameter_overrides=parameter_overrides(flat))
    s.executor.add_node(s.ctrl)
    s.run_until(t_restart + 6.0)
    t, x, effort = s.arrays(since=t_restart)
    assert upright_error(x[:1])[0] > 0.5                       # it restarted far from upright
    tu = time_to_upright(t, x)
    assert math.isfinite(tu) and tu - t_restart < 4.0, f"final error {upright_error(x[-1])[0]:.3f} rad"
    assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    assert "fault" not in {m.phase for m in s.ctrl_status[-20:]}


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("state", [[0.05, 0.8, 0.3, 0.5, -3.0, 2.0], [0.0, math.pi - 0.4, 0.6, 0.3, 0.0, 0.0]])
def test_simulator_reset_to_a_moving_state_mid_swing_is_recovered(system, state):
    """Mid-swing the simulator is reset to a state the plan knows nothing of (arms anywhere, moving):
    the controller sees the jump and re-plans (or catches) from there instead of latching a fault."""
    from cartpend_msgs.srv import Reset

    s = system("replan_swingup", [0.0] * 6)
    s.run_until(0.5)
    r = s.call(Reset, "simulator/reset", Reset.Request(use_initial_state=False, state=[float(v) for v in state]))
    assert r.success, r.message
    t_reset = s.t_last()
    s.run_until(t_reset + 6.0)
    assert s.ctrl.counts["jumps"] >= 1
    t, x, _ = s.arrays(since=t_reset)
    tu = time_to_upright(t, x)
    assert math.isfinite(tu) and tu - t_reset < 4.0, f"final error {upright_error(x[-1])[0]:.3f} rad"
    assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    assert_every_state_answered_once(s, t_from=t_reset, t_to=t[-2])
