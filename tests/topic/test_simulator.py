"""The simulator node over its topics and services, in one process (lockstep unless said otherwise).

A probe node plays the controller: it answers every joint_states message with a ForceCommand stamped
with the state's stamp (the lockstep protocol), from a policy the test chooses.  Nothing sleeps: the
executor is spun until a predicate holds, bounded.  Physics is checked against the independent
symbolic model (tests/_support/reference_model.py) and the kinematics formula of docs/model.md.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset

pytestmark = pytest.mark.ros

# the lab rig's plant.* parameters (config/lab.yaml), so the arms move visibly within a few hundred periods
LAB = {k: v for k, v in load_preset("lab")[1].items() if k.startswith("plant.")}
PERIOD_NS = 2_000_000   # 500 Hz publish_rate: the control period


def _param(name, value):
    from rclpy.parameter import Parameter
    if isinstance(value, (list, tuple)):
        value = [float(v) for v in value]
    return Parameter(name, value=value)


def ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class Probe:
    """Test-side controller and observer of one simulator."""

    def __init__(self, rtc, name="probe"):
        from cartpend_msgs.msg import ForceCommand, SimulatorStatus
        from cartpend_msgs.srv import Reset, Step
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from std_srvs.srv import SetBool

        self.node = rtc.make_node(name)
        self.states, self.tips, self.clocks, self.diags, self.status, self.urdf = [], [], [], [], [], []
        self.policy = lambda msg: 0.0   # JointState -> force (N) or None (no answer)
        self.ForceCommand = ForceCommand
        n = self.node
        self.cmd = n.create_publisher(ForceCommand, "force_command", 10)
        n.create_subscription(JointState, "joint_states", self._on_state, 10)
        n.create_subscription(PointStamped, "tip_position", self.tips.append, 10)
        n.create_subscription(Clock, "/clock", self.clocks.append, 10)
        n.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, 10)
        n.create_subscription(SimulatorStatus, "simulator/status", self.status.append, 10)
        n.create_subscription(String, "robot_description", self.urdf.append,
                              QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.reset = n.create_client(Reset, "simulator/reset")
        self.pause = n.create_client(SetBool, "simulator/pause")
        self.step = n.create_client(Step, "simulator/step")
        self.Reset, self.Step, self.SetBool = Reset, Step, SetBool

    def _on_state(self, msg):
        self.states.append(msg)
        force = self.policy(msg)
        if force is not None:
            self.send(force, msg.header.stamp)

    def send(self, force, stamp):
        cmd = self.ForceCommand()
        cmd.header.stamp = stamp
        cmd.force = float(force)
        self.cmd.publish(cmd)


class Rig:
    """A simulator, a probe and one executor, built by the ``rig`` fixture."""

    def __init__(self, rtc, executor_kind="single"):
        self.rtc = rtc
        self.sims = []
        self.probe = Probe(rtc)
        if executor_kind == "events":
            from rclpy.experimental import EventsExecutor
            self.executor = EventsExecutor(context=rtc.context)
            rtc._executors.append(self.executor)
            self.executor.add_node(self.probe.node)
        else:
            self.executor = rtc.make_executor(self.probe.node)

    def start(self, **params):
        from cartpend_sim.nodes.simulator import Simulator
        params = {**LAB, "mode": "lockstep", **params}
        sim = Simulator(context=self.rtc.context, parameter_overrides=[_param(k, v) for k, v in params.items()])
        self.rtc._nodes.append(sim)
        self.executor.add_node(sim)
        self.sims.append(sim)
        return sim

    def spin_until(self, predicate, timeout_sec=10.0, what="the condition"):
        ok = self.rtc.spin_until(self.executor, predicate, timeout_sec=timeout_sec, max_iterations=1_000_000,
                                 spin_timeout_sec=0.01)
        assert ok, f"timed out waiting for {what}"

    def call(self, client, request):
        self.spin_until(client.service_is_ready, what=f"service {client.srv_name}")
        future = client.call_async(request)
        self.spin_until(future.done, what=f"an answer from {client.srv_name}")
        return future.result()

    def spin_for(self, seconds):
        """Spin for a while with nothing to wait for: only to check that something does NOT happen."""
        self.rtc.spin_until(self.executor, lambda: False, timeout_sec=seconds, spin_timeout_sec=0.01)

    def settle(self, sim):
        """Spin until the probe holds the simulator's latest state, unanswered (the policy must have
        stopped answering by itself, or an answer may still be in flight)."""
        self.spin_until(lambda: self.probe.states and not sim.core.answered
                        and ns(self.probe.states[-1].header.stamp) == sim.core.time_ns, what="lockstep to wait")

    def run_until_states(self, n, **kw):
        self.spin_until(lambda: len(self.probe.states) >= n, what=f"{n} joint_states", **kw)


@pytest.fixture
def rig(ros_context):
    return Rig(ros_context)


def latest_diag(probe, name):
    for array in reversed(probe.diags):
        for status in array.status:
            if status.name.endswith(": " + name):
                return status
    return None


# ============================================================================================ contract
def test_contract_names_units_stamps_effort_tip_and_clock(rig):
    from _support import reference_model as ref
    from cartpend_sim.model.params import PlantParams
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    x0 = [0.05, 0.4, -0.3, 0.0, 0.0, 0.0]
    # command_timeout: the test computes its reference between spins; the wall watchdog must not fire
    sim = rig.start(initial_state=x0, force_limit=5.0, command_timeout=60.0)
    probe = rig.probe
    probe.policy = lambda msg: 12.0            # beyond the 5 N limit: the plant gets 5 N
    rig.run_until_states(101)
    rig.spin_until(lambda: len(probe.tips) >= 101 and probe.urdf, what="tip_position and robot_description")

    states = probe.states[:101]
    for k, msg in enumerate(states):
        assert list(msg.name) == ["cart_slider", "shoulder", "elbow"]
        assert len(msg.position) == len(msg.velocity) == len(msg.effort) == 3
        assert ns(msg.header.stamp) == k * PERIOD_NS                       # t_k = k / publish_rate, exact
        assert list(msg.effort) == ([0.0] if k == 0 else [5.0]) + [0.0, 0.0]   # applied force after the limit
    assert list(states[0].position) + list(states[0].velocity) == x0

    # the physics over 100 periods (0.2 s) with 5 N applied, against the independent model
    from scipy.integrate import solve_ivp
    plant = PlantParams.from_ros_params(LAB)
    sol = solve_ivp(lambda t, y: ref.state_derivative(plant, y, 5.0), (0, 0.2), x0, method="DOP853",
                    rtol=1e-12, atol=1e-12)
    got = list(states[100].position) + list(states[100].velocity)
    np.testing.assert_allclose(got, sol.y[:, -1], atol=1e-7)

    # tip_position: B in frame world (x along the rail, y up), same stamp as the state
    L1, L2 = LAB["plant.link1_length"], LAB["plant.link2_length"]
    tips = {ns(t.header.stamp): t for t in probe.tips}
    for msg in states[::10]:
        tip = tips[ns(msg.header.stamp)]
        q1, q2, q3 = msg.position
        assert tip.header.frame_id == "world"
        assert tip.point.x == pytest.approx(q1 + L1 * math.sin(q2) + L2 * math.sin(q2 + q3), abs=1e-12)
        assert tip.point.y == pytest.approx(-(L1 * math.cos(q2) + L2 * math.cos(q2 + q3)), abs=1e-12)
        assert tip.point.z == 0.0

    # /clock: one message per state, exactly one period apart
    rig.spin_until(lambda: len(probe.clocks) >= 101, what="/clock")
    assert [ns(c.clock) for c in probe.clocks[:101]] == [k * PERIOD_NS for k in range(101)]

    # robot_description: transient local, generated from these parameters
    root = ET.fromstring(probe.urdf[-1].data)
    masses = {ln.get("name"): float(ln.find("inertial/mass").get("value"))
              for ln in root.iter("link") if ln.find("inertial") is not None}
    assert masses["bob"] == LAB["plant.bob_mass"] and masses["cart"] == LAB["plant.cart_mass"]
    info = sim.get_publishers_info_by_topic("/robot_description")[0]
    assert info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    for topic in ("/joint_states", "/tip_position", "/clock", "/simulator/status", "/diagnostics"):
        assert sim.get_publishers_info_by_topic(topic)[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
    # the streams keep 4 s of messages for the repairs of a reliable reader that fell behind (discovery
    # does not carry the depth: read from the publishers); a 500 Hz stream used to keep 20 ms
    assert sim.core.config.publish_rate == 500.0
    assert sim._pub_js.qos_profile.depth == sim._pub_tip.qos_profile.depth == 2000

    rig.spin_until(lambda: probe.status and latest_diag(probe, "force limit") is not None, what="status")
    st = probe.status[-1]
    assert st.mode == "lockstep" and st.saturated and st.applied_force == 5.0 and st.commanded_force == 12.0
    assert latest_diag(probe, "force limit").level == b"\x01"   # WARN: saturated


# ============================================================================================ watchdog
def test_lockstep_watchdog_free_runs_with_zero_force_then_recovers(rig):
    rig.start(command_timeout=0.05, initial_state=[0, 0.3, 0, 0, 0, 0])
    probe = rig.probe
    probe.policy = lambda msg: 3.0
    rig.run_until_states(20)
    probe.policy = lambda msg: None               # the controller stops answering
    n_stop = len(probe.states)
    rig.spin_until(lambda: len(probe.states) >= n_stop + 20, what="free-running states")
    free = probe.states[n_stop + 1:]
    assert all(m.effort[0] == 0.0 for m in free)
    stamps = [ns(m.header.stamp) for m in probe.states]
    assert all(b - a == PERIOD_NS for a, b in zip(stamps[:-1], stamps[1:]))   # still one period per state
    rig.spin_until(lambda: probe.status and probe.status[-1].watchdog_tripped, what="status: watchdog tripped")
    diag = latest_diag(probe, "watchdog")
    assert diag.level == b"\x01" and "zero force" in diag.message

    probe.policy = lambda msg: 3.0                # answers return: lockstep resumes with the force
    n_back = len(probe.states)
    rig.spin_until(lambda: len(probe.states) >= n_back + 30 and probe.states[-1].effort[0] == 3.0,
                   what="lockstep to resume")
    rig.spin_until(lambda: probe.status and not probe.status[-1].watchdog_tripped, what="watchdog cleared")


def test_lockstep_free_run_stops_at_a_late_answer_and_resumes(rig):
    """A controller that comes back slower than the free-run's pace answers states that are no longer
    the latest: the free-run stops at the first such answer and waits for the latest one (before, it
    went on at 0 N for as long as the answers lagged one state behind)."""
    import time as _time
    sim = rig.start(command_timeout=0.05)
    probe = rig.probe
    probe.policy = lambda msg: 3.0
    rig.run_until_states(20)
    probe.policy = lambda msg: None
    rig.spin_until(lambda: probe.status and probe.status[-1].watchdog_tripped, what="status: watchdog tripped")
    held = []                    # (state, wall time): one state behind, or 20 ms late when none follows

    def late(msg):
        if held:
            probe.send(3.0, held.pop()[0].header.stamp)
        held.append((msg, _time.monotonic()))

    def flush():
        if held and _time.monotonic() - held[0][1] > 0.02:
            probe.send(3.0, held.pop()[0].header.stamp)

    timer = probe.node.create_timer(0.005, flush)
    probe.policy = lambda msg: late(msg)
    n_back = len(probe.states)
    rig.spin_until(lambda: len(probe.states) >= n_back + 20 and probe.states[-1].effort[0] == 3.0,
                   timeout_sec=20.0, what="lockstep to resume under late answers")
    assert sim.core.counters.stale >= 1           # the late answer that stopped the free-run
    probe.node.destroy_timer(timer)


@pytest.mark.parametrize("scheduler", ["thread", "timer"])
def test_realtime_watchdog_zeroes_the_force_after_command_timeout(rig, scheduler):
    sim = rig.start(mode="realtime", command_timeout=0.05, publish_rate=250.0, realtime_scheduler=scheduler)
    probe = rig.probe
    probe.policy = lambda msg: None
    rig.run_until_states(1)
    probe.send(2.0, probe.states[-1].header.stamp)  # one command, then silence
    rig.spin_until(lambda: any(m.effort[0] == 2.0 for m in probe.states), what="the force to be applied")
    first = next(ns(m.header.stamp) for m in probe.states if m.effort[0] == 2.0)
    rig.spin_until(lambda: probe.states[-1].effort[0] == 0.0 and ns(probe.states[-1].header.stamp) > first,
                   what="the watchdog to zero the force")
    # what is guaranteed whatever the machine's load: once zero, the force stays zero (no new command), and
    # the watchdog says so; how long the command held (command_timeout of sim time) is exact in
    # tests/unit/test_sim_core.py, and the timing of realtime is measured in bench/bench_simulator.py
    zero_at = next(i for i, m in enumerate(probe.states) if ns(m.header.stamp) > first and m.effort[0] == 0.0)
    rig.spin_until(lambda: len(probe.states) >= zero_at + 10, what="states after the watchdog")
    assert all(m.effort[0] == 0.0 for m in probe.states[zero_at:])
    assert sim.core.counters.watchdog_trips == 1
    rig.spin_until(lambda: probe.status and probe.status[-1].watchdog_tripped, what="status: watchdog tripped")


# ============================================================================================ bad input
def test_non_finite_commands_are_rejected_counted_and_leave_the_force_unchanged(rig):
    sim = rig.start(command_timeout=10.0)          # the lockstep watchdog must not free-run meanwhile
    probe = rig.probe
    probe.policy = lambda msg: 4.0 if len(probe.states) < 10 else None   # answers the first 9 states
    rig.run_until_states(10)
    rig.settle(sim)
    n = len(probe.states)
    stamp = probe.states[-1].header.stamp
    for bad in (float("nan"), float("inf"), -float("inf")):
        probe.send(bad, stamp)
    rig.spin_until(lambda: sim.core.counters.rejected_nonfinite == 3, what="three rejections")
    rig.spin_for(0.05)
    assert len(probe.states) == n                  # a rejected answer does not advance lockstep
    probe.send(float("nan"), stamp)
    probe.send(-1.0, stamp)                        # the valid answer advances, with its own force
    rig.spin_until(lambda: len(probe.states) == n + 1, what="the valid answer to advance")
    assert probe.states[-1].effort[0] == -1.0
    probe.send(7.0, probe.states[-3].header.stamp)     # stale: answers an old state
    rig.spin_until(lambda: sim.core.counters.stale == 1, what="the stale command to be counted")
    rig.spin_until(lambda: probe.status and probe.status[-1].rejected_commands == 5,
                   what="status: 4 non-finite + 1 stale")
    rig.spin_until(lambda: latest_diag(probe, "input") is not None and latest_diag(probe, "input").level == b"\x01",
                   what="diagnostics: rejected input")
    values = {kv.key: kv.value for kv in latest_diag(probe, "input").values}
    assert values["rejected_nonfinite"] == "4" and values["stale"] == "1"
    assert all(math.isfinite(v) for m in probe.states for v in list(m.position) + list(m.velocity))


# ============================================================================================ services
def test_reset_service_sets_the_state_and_rejects_invalid_states(rig):
    rig.start(initial_state=[0.1, 0.2, 0.0, 0.0, 0.0, 0.0])
    probe = rig.probe
    probe.policy = lambda msg: None
    rig.run_until_states(1)
    for state, why in (([0.0] * 5, "6 numbers"), ([0, float("nan"), 0, 0, 0, 0], "finite"),
                       ([0.9, 0, 0, 0, 0, 0], "beyond the end stops")):
        answer = rig.call(probe.reset, probe.Reset.Request(use_initial_state=False, state=state))
        assert not answer.success and why in answer.message
    target = [-0.2, 3.0, -0.5, 0.1, -1.0, 2.0]
    n = len(probe.states)
    answer = rig.call(probe.reset, probe.Reset.Request(use_initial_state=False, state=target))
    assert answer.success, answer.message
    rig.run_until_states(n + 1)
    msg = probe.states[-1]
    assert list(msg.position) + list(msg.velocity) == target and msg.effort[0] == 0.0
    assert ns(msg.header.stamp) == ns(probe.states[n - 1].header.stamp) + PERIOD_NS   # a stamp of its own
    answer = rig.call(probe.reset, probe.Reset.Request(use_initial_state=True))
    assert answer.success
    rig.run_until_states(n + 2)
    assert list(probe.states[-1].position) == [0.1, 0.2, 0.0]


def test_pause_and_step_advance_exactly_the_requested_control_periods(rig):
    sim = rig.start(command_timeout=60.0)   # no wall watchdog on a busy machine
    probe = rig.probe
    probe.policy = lambda msg: 1.0
    rig.run_until_states(5)
    answer = rig.call(probe.step, probe.Step.Request(steps=3))
    assert not answer.success and "pause" in answer.message
    assert rig.call(probe.pause, probe.SetBool.Request(data=True)).success
    rig.spin_until(lambda: ns(probe.states[-1].header.stamp) == sim.core.time_ns and sim.core.answered,
                   what="the last state before the pause to be answered")
    n, t0 = len(probe.states), sim.core.time_ns
    rig.spin_for(0.2)                               # paused: an answered state does not advance
    assert len(probe.states) == n and sim.core.time_ns == t0
    probe.policy = lambda msg: None
    answer = rig.call(probe.step, probe.Step.Request(steps=7))
    assert answer.success, answer.message
    assert answer.sim_time == pytest.approx((t0 + 7 * PERIOD_NS) * 1e-9, abs=1e-12)
    rig.run_until_states(n + 7)
    assert [ns(m.header.stamp) for m in probe.states[n:]] == [t0 + (i + 1) * PERIOD_NS for i in range(7)]
    assert not rig.call(probe.step, probe.Step.Request(steps=0)).success
    probe.policy = lambda msg: 1.0
    assert rig.call(probe.pause, probe.SetBool.Request(data=False)).success
    probe.send(1.0, probe.states[-1].header.stamp)
    rig.run_until_states(n + 20)


def test_step_requests_are_bounded_and_realtime_stamps_never_run_ahead_of_ros_time(rig):
    """Issue 12, item 5: simulator/step with 100000 periods blocked the node for 15-40 s, and in realtime the
    stamps ran ~200 s ahead of ROS time for good afterwards."""
    from cartpend_sim.scheduling import MAX_STEP_PHYSICS
    # 10 Hz states, 100 physics steps each: one call may step at most 100 periods = 10 s of sim time
    sim = rig.start(mode="realtime", publish_rate=10.0)
    probe = rig.probe
    probe.policy = lambda msg: None
    rig.run_until_states(2)
    assert rig.call(probe.pause, probe.SetBool.Request(data=True)).success
    most = MAX_STEP_PHYSICS // 100
    assert sim.mode.max_step_request() == most
    answer = rig.call(probe.step, probe.Step.Request(steps=100_000))
    assert not answer.success and f"steps must be 1..{most} control periods per call" in answer.message
    answer = rig.call(probe.step, probe.Step.Request(steps=most))   # 10 s: longer than the pause so far
    assert not answer.success and "realtime stamps follow ROS time" in answer.message, answer.message
    rig.spin_for(0.25)                                              # paused 0.25 s more: 2 periods owed
    t0 = sim.core.time_ns
    answer = rig.call(probe.step, probe.Step.Request(steps=2))
    assert answer.success, answer.message
    assert sim.core.time_ns == t0 + 2 * 100_000_000
    assert rig.call(probe.pause, probe.SetBool.Request(data=False)).success
    n = len(probe.states)
    received = []
    probe.policy = lambda msg: received.append((ns(msg.header.stamp), probe.node.get_clock().now().nanoseconds))
    rig.run_until_states(n + 5)
    stamps = [ns(m.header.stamp) for m in probe.states]
    assert all(b > a for a, b in zip(stamps[:-1], stamps[1:]))          # never backwards
    assert all(stamp <= now + 1_000_000 for stamp, now in received)     # never ahead of ROS time


def test_lockstep_step_requests_up_to_the_bound_are_exact(rig):
    from cartpend_sim.scheduling import MAX_STEP_PERIODS
    sim = rig.start(command_timeout=10.0)
    probe = rig.probe
    probe.policy = lambda msg: None
    rig.run_until_states(1)
    assert rig.call(probe.pause, probe.SetBool.Request(data=True)).success
    assert sim.mode.max_step_request() == MAX_STEP_PERIODS
    t0 = sim.core.time_ns
    answer = rig.call(probe.step, probe.Step.Request(steps=MAX_STEP_PERIODS))
    assert answer.success, answer.message
    assert sim.core.time_ns == t0 + MAX_STEP_PERIODS * PERIOD_NS
    assert not rig.call(probe.step, probe.Step.Request(steps=MAX_STEP_PERIODS + 1)).success


def test_runtime_parameter_changes_are_validated_and_applied(rig):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    sim = rig.start(command_timeout=60.0)   # no wall watchdog free-running with 0 N on a busy machine
    probe = rig.probe
    probe.policy = lambda msg: 0.5
    rig.run_until_states(3)
    client = AsyncParameterClient(probe.node, "simulator")
    rig.spin_until(lambda: client.services_are_ready(), what="parameter services")

    def set_(*params):
        future = client.set_parameters(list(params))
        rig.spin_until(future.done, what="set_parameters")
        return future.result().results

    [r] = set_(Parameter("plant.bob_mass", value=0.25))
    assert r.successful
    assert sim.core.plant.bob_mass == 0.25
    rig.spin_until(lambda: 'value="0.25"' in probe.urdf[-1].data, what="the new robot_description")
    [r] = set_(Parameter("plant.bob_mass", value=-1.0))
    assert not r.successful and "plant.bob_mass must be > 0 kg" in r.reason
    [r] = set_(Parameter("mode", value="realtime"))
    assert not r.successful and "read-only" in r.reason     # start-up only: declared read_only
    [r] = set_(Parameter("physics_rate", value=2000.0))
    assert not r.successful and "read-only" in r.reason     # start-up only: declared read_only
    [r] = set_(Parameter("force_limit", value=0.2))
    assert r.successful
    n = len(probe.states)
    rig.run_until_states(n + 3)
    assert probe.states[-1].effort[0] == 0.2        # the 0.5 N command now saturates at 0.2 N
    assert sim.core.plant.bob_mass == 0.25 and sim.core.config.mode == "lockstep"


def _param_client(rig):
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(rig.probe.node, "simulator")
    rig.spin_until(lambda: client.services_are_ready(), what="parameter services")

    def set_(*params):
        future = client.set_parameters(list(params))
        rig.spin_until(future.done, what="set_parameters")
        return future.result().results
    return set_


def test_runtime_parameters_that_overflowed_or_published_inf_are_refused_naming_the_rule(rig):
    """Issue 12, items 1 and 3: command_delay = 1e308 ended the process (round(inf) in the parameter
    service); sensor_noise_std = 1e308 was accepted and then states carried inf."""
    from rclpy.parameter import Parameter
    sim = rig.start(command_timeout=10.0)
    probe = rig.probe
    probe.policy = lambda msg: 1.0
    rig.run_until_states(3)
    set_ = _param_client(rig)
    [r] = set_(Parameter("command_delay", value=1e308))
    assert not r.successful and r.reason == "command_delay must be within [0, 5] s, got 1e+308"
    [r] = set_(Parameter("sensor_noise_std", value=1e308))
    assert not r.successful and "sensor_noise_std must be within [0, 10] state units" in r.reason
    [r] = set_(Parameter("sensor_noise_std", value=[0.0, 0.0, 0.0, 0.0, 0.0, float("inf")]))
    assert not r.successful and "sensor_noise_std[5] must be finite" in r.reason
    [r] = set_(Parameter("command_timeout", value=1e300))
    assert not r.successful and "command_timeout must be within" in r.reason
    n = len(probe.states)
    rig.run_until_states(n + 20)                   # still alive and stepping
    assert sim.core.config.command_delay == 0.0 and sim.core.config.sensor_noise_std == (0.0,) * 6
    assert all(math.isfinite(v) for m in probe.states for v in list(m.position) + list(m.velocity))


def test_a_non_finite_measurement_is_never_published_but_counted(rig):
    """The last line of defence: whatever goes wrong, joint_states never carries a non-finite value."""
    sim = rig.start(command_timeout=10.0)
    probe = rig.probe
    probe.policy = lambda msg: 0.0
    rig.run_until_states(3)
    real = sim.core.measure
    sim.core.measure = lambda: np.append(real()[:5], np.inf)   # a broken sensor model
    published = sim.report.publishes.count
    rig.spin_until(lambda: sim.report.suppressed_nonfinite >= 1, what="a suppressed state")
    assert sim.report.publishes.count == published
    sim.core.measure = real
    rig.spin_until(lambda: latest_diag(probe, "integration") is not None
                   and latest_diag(probe, "integration").level == b"\x01", what="a WARN diagnostic")
    assert "non-finite" in latest_diag(probe, "integration").message
    assert all(math.isfinite(v) for m in probe.states for v in list(m.position) + list(m.velocity))


def test_a_cart_in_an_end_stop_refuses_only_rail_changes_that_leave_it_outside(rig):
    """Issue 12, item 4: every change (even force_limit) was refused while the cart rested on a stop."""
    from rclpy.parameter import Parameter
    sim = rig.start(command_timeout=10.0, initial_state=[0.45, 0, 0, 0.5, 0, 0])
    probe = rig.probe
    probe.policy = lambda msg: 30.0
    rig.spin_until(lambda: sim.core.rail_contact, what="the cart to reach the end stop")
    set_ = _param_client(rig)
    [r] = set_(Parameter("force_limit", value=35.0))
    assert r.successful, r.reason
    [r] = set_(Parameter("plant.bob_mass", value=0.2))
    assert r.successful, r.reason
    [r] = set_(Parameter("rail_length", value=0.95))
    assert not r.successful and "rail_length = 0.95 m would leave the cart" in r.reason
    [r] = set_(Parameter("rail_length", value=1.5))
    assert r.successful, r.reason
    assert sim.core.config.force_limit == 35.0 and sim.core.config.rail_length == 1.5


def test_unknown_names_strings_and_an_empty_reset(rig):
    """Issue 12, item 10: plant.foo was refused with rclpy's "Invalid access to undeclared parameter(s): []";
    a list sent as a string (ros2param does that for mixed lists) as "got 22: ['[', '0', ...]"; an empty
    reset request was refused."""
    from rclpy.parameter import Parameter
    sim = rig.start(command_timeout=10.0, initial_state=[0.1, 0.2, 0, 0, 0, 0])
    probe = rig.probe
    probe.policy = lambda msg: None
    rig.run_until_states(1)
    set_ = _param_client(rig)
    [r] = set_(Parameter("plant.foo", value=1.0))
    assert not r.successful and r.reason.startswith("unknown plant parameter plant.foo; valid names: ")
    assert "plant.bob_mass" in r.reason and "plant.link2_inertia" in r.reason
    [r] = set_(Parameter("forse_limit", value=1.0))
    assert not r.successful and "unknown parameter forse_limit" in r.reason and "force_limit" in r.reason
    [r] = set_(Parameter("initial_state", value="[0.0, 0.3, 0, 0, 0, 0]"))
    assert r.successful, r.reason
    assert sim.core.config.initial_state == (0.0, 0.3, 0.0, 0.0, 0.0, 0.0)
    [r] = set_(Parameter("initial_state", value="[0.0, 0.3"))
    assert not r.successful and "got 2: [0.0, 0.3]" in r.reason
    [r] = set_(Parameter("initial_state", value="upright"))
    assert not r.successful and "not a list of numbers" in r.reason
    n = len(probe.states)
    answer = rig.call(probe.reset, probe.Reset.Request())          # use_initial_state false, no state
    assert answer.success, answer.message
    rig.run_until_states(n + 1)
    assert list(probe.states[-1].position) == [0.0, 0.3, 0.0]


# ============================================================================================ faults
def test_non_finite_state_halts_publishes_no_nan_and_reset_recovers(rig):
    sim = rig.start()
    probe = rig.probe
    probe.policy = lambda msg: 0.0
    rig.run_until_states(3)
    n = len(probe.states)
    answer = rig.call(probe.reset, probe.Reset.Request(use_initial_state=False, state=[0, 0, 0, 0, 1e200, 0]))
    assert answer.success                           # finite, so accepted; the first step overflows
    rig.spin_until(lambda: sim.core.halted, what="the halt")
    rig.spin_until(lambda: latest_diag(probe, "integration") is not None
                   and latest_diag(probe, "integration").level == b"\x02", what="an ERROR diagnostic")
    assert "non-finite" in latest_diag(probe, "integration").message
    rig.spin_until(lambda: probe.status and probe.status[-1].halted, what="status: halted")
    assert all(math.isfinite(v) for m in probe.states for v in list(m.position) + list(m.velocity))
    assert not rig.call(probe.step, probe.Step.Request(steps=1)).success
    answer = rig.call(probe.reset, probe.Reset.Request(use_initial_state=True))
    assert answer.success and not sim.core.halted
    m = len(probe.states)
    rig.run_until_states(m + 10)
    assert all(math.isfinite(v) for msg in probe.states for v in list(msg.position) + list(msg.velocity))
    assert len(probe.states) > n


# ============================================================================================ determinism
def _closed_loop_run(rtc, kind):
    rig = Rig(rtc, executor_kind=kind)
    # command_timeout: the wall watchdog (the one thing that depends on machine speed) must not fire on a
    # busy machine; every state is answered, so the command never expires in sim time either
    rig.start(initial_state=[0.0, 2.8, -0.4, 0.0, 0.0, 0.0], sensor_noise_std=[1e-4, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2],
              noise_seed=42, command_delay=0.002, command_timeout=60.0)

    def policy(msg):   # a deterministic, nonlinear and saturating function of the measured state
        q1, q2, q3 = msg.position
        v1, v2, v3 = msg.velocity
        return 80.0 * math.sin(3.0 * q2 + q3) - 30.0 * q1 - 5.0 * v1 + 2.0 * v2
    rig.probe.policy = policy
    rig.run_until_states(301)
    return np.array([list(m.position) + list(m.velocity) + list(m.effort) for m in rig.probe.states[:301]])


def test_two_lockstep_runs_with_the_same_inputs_are_bit_identical(ros_context):
    from _support.ros import open_ros_context

    first = _closed_loop_run(ros_context, "single")
    with open_ros_context(discovery="OFF") as other:
        second = _closed_loop_run(other, "events")    # another run, on the other executor
    assert np.array_equal(first, second)
    assert np.any(np.abs(first[:, 6]) == 40.0)       # the run saturated the actuator (default 40 N)


# ============================================================================================ lost commands
def test_lockstep_states_advanced_by_the_watchdog_are_reported_missed(rig):
    """Issue 12, item 9: commands lost under load were lost silently."""
    sim = rig.start(command_timeout=0.05)
    probe = rig.probe
    probe.policy = lambda msg: 1.0
    rig.run_until_states(5)
    probe.policy = lambda msg: None                    # answers stop (lost on the way, or a dead controller)
    rig.spin_until(lambda: sim.core.counters.missed >= 10, what="missed states")
    rig.spin_until(lambda: probe.status and probe.status[-1].missed_commands >= 10, what="status: missed_commands")
    rig.spin_until(lambda: latest_diag(probe, "input") is not None and latest_diag(probe, "input").level == b"\x01"
                   and "never got their force_command" in latest_diag(probe, "input").message,
                   what="diagnostics: missed commands")
    values = {kv.key: kv.value for kv in latest_diag(probe, "input").values}
    assert int(values["missed"]) >= 10


def test_realtime_answers_lost_on_the_way_are_counted(rig):
    sim = rig.start(mode="realtime", publish_rate=250.0)
    probe = rig.probe
    sent = []

    def policy(msg):                                   # answers every state but every 5th answer is lost
        sent.append(msg)
        return None if len(sent) % 5 == 0 else 0.0
    probe.policy = policy
    rig.spin_until(lambda: sim.core.counters.missed >= 5, timeout_sec=30.0, what="missed answers")
    rig.spin_until(lambda: probe.status and probe.status[-1].missed_commands >= 5, what="status: missed_commands")


# ============================================================================================ sim time paced
def test_lockstep_paced_to_the_wall_clock_is_exact_and_never_faster_than_max_realtime_factor(rig):
    """Issue 10, item 6: lockstep with max_realtime_factor 1 (the sim_time demo): the same states as unpaced
    lockstep, bit for bit, and simulated time never ahead of wall time (plus the pacer's 20 ms slack and a
    period: a bound that a slow machine can only make easier to meet)."""
    import time

    def policy(msg):
        q1, q2, q3 = msg.position
        return 30.0 * math.sin(2.0 * q2) - 10.0 * q1 - 2.0 * msg.velocity[0]
    x0 = [0.0, 0.5, -0.2, 0.0, 0.0, 0.0]
    paced = rig.start(initial_state=x0, command_timeout=60.0, max_realtime_factor=1.0)
    probe = rig.probe
    walls = []
    probe.policy = lambda msg: walls.append(time.monotonic_ns()) or policy(msg)
    rig.run_until_states(151, timeout_sec=60.0)
    got = [list(m.position) + list(m.velocity) + list(m.effort) for m in probe.states[:151]]
    stamps = [ns(m.header.stamp) for m in probe.states[:151]]
    assert stamps == [k * PERIOD_NS for k in range(151)]
    sim_ns, wall_ns = stamps[150] - stamps[1], walls[150] - walls[1]
    assert sim_ns <= 1.0 * (wall_ns + 20_000_000) + PERIOD_NS, (sim_ns, wall_ns)
    rig.spin_until(lambda: probe.status and probe.status[-1].max_realtime_factor == 1.0, what="status")
    paced.stop_pacing()
    rig.executor.remove_node(paced)
    paced.destroy_node()
    rig.rtc._nodes.remove(paced)

    probe.states.clear()
    rig.start(initial_state=x0, command_timeout=60.0)            # unpaced, the same loop
    probe.policy = policy
    rig.run_until_states(151)
    assert [list(m.position) + list(m.velocity) + list(m.effort) for m in probe.states[:151]] == got


# ============================================================================================ real time
@pytest.mark.parametrize("scheduler", ["thread", "timer"])
def test_realtime_pacing_publishes_whole_control_periods_in_order(rig, scheduler):
    """What realtime guarantees whatever the load: states at whole control periods, stamps increasing, the
    sim time of every state on the physics grid, and the pacing thread stopped and joined.  The real-time
    factor and the jitter depend on the machine: bench/bench_simulator.py measures them."""
    sim = rig.start(mode="realtime", physics_rate=1000.0, publish_rate=250.0, realtime_scheduler=scheduler)
    probe = rig.probe
    probe.policy = lambda msg: 0.0
    rig.run_until_states(50, timeout_sec=30.0)
    stamps = np.diff([ns(m.header.stamp) for m in probe.states])
    assert np.all(stamps % 4_000_000 == 0) and np.all(stamps > 0)   # states at whole control periods
    if scheduler == "thread":       # the pacing thread stops and is joined; nothing is published afterwards
        sim.stop_pacing()
        assert not sim._pacing_thread.is_alive()
        count = sim.report.publishes.count
        rig.spin_for(0.05)
        assert sim.report.publishes.count == count
