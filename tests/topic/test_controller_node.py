"""The controller node against a probe that plays the plant (and, on sim time, the clock).

The probe publishes hand-made JointState messages and checks what comes back: one ForceCommand per state
with the state's stamp (lockstep), the force the controllers library gives for that state and time, the
sample-and-hold on the control grid, rejection of malformed states, the stale-state fault with zero force
(on sim time and on the wall clock), the select service, and the jump detection that resets the controller.
"""
from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest

from _support.topic import lab_flat, parameter_overrides

pytestmark = pytest.mark.ros

NAMES = ["cart_slider", "shoulder", "elbow"]


def _time(t: float):
    from builtin_interfaces.msg import Time
    ns = int(round(t * 1e9))
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def joint_state(t, x, names=NAMES):
    from sensor_msgs.msg import JointState
    msg = JointState(name=list(names), position=[float(v) for v in x[:3]], velocity=[float(v) for v in x[3:]],
                     effort=[0.0, 0.0, 0.0])
    msg.header.stamp = _time(t)
    return msg


class _OwnLoop:
    """An executor as the ``controller`` executable spins it: the node's periodic tasks (``run_due``)
    before each ``spin_once``, whose wait ends when the next is due."""

    def __init__(self, executor, node):
        self.executor, self.node = executor, node

    def spin_once(self, timeout_sec=None):
        wait = self.node.run_due()
        self.executor.spin_once(timeout_sec=wait if timeout_sec is None else min(wait, timeout_sec))


class Bench:
    """Controller node + probe (plant and clock) on one executor."""

    def __init__(self, rtc, own_loop=False, **params):
        from cartpend_msgs.msg import ControllerStatus, ForceCommand
        from diagnostic_msgs.msg import DiagnosticArray
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        from cartpend_control.nodes.controller import ControllerNode

        self.rtc = rtc
        self.flat = dict(lab_flat(), **params)
        self.node = ControllerNode(context=rtc.context, parameter_overrides=parameter_overrides(self.flat),
                                 own_loop=own_loop)
        self.probe = rtc.make_node("plant_probe")
        self.commands, self.status, self.diags = [], [], []
        self.probe.create_subscription(ForceCommand, "force_command", self.commands.append, 1000)
        self.probe.create_subscription(ControllerStatus, "controller/status", self.status.append, 1000)
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, 100)
        self.js = self.probe.create_publisher(JointState, "joint_states", 1000)
        self.clock = self.probe.create_publisher(Clock, "/clock", 10)
        self.executor = rtc.make_executor(self.node, self.probe)
        if own_loop:
            assert not list(self.node.timers), "own_loop: the periodic work must not be on timers"
            self.executor = _OwnLoop(self.executor, self.node)
        assert rtc.spin_until(self.executor, lambda: self.js.get_subscription_count() >= 1 and
                              self.node.pub_force.get_subscription_count() >= 1)

    def set_clock(self, t):
        from rosgraph_msgs.msg import Clock
        self.clock.publish(Clock(clock=_time(t)))
        target = int(round(t * 1e9))
        assert self.rtc.spin_until(self.executor, lambda: self.node.get_clock().now().nanoseconds == target)

    def send(self, t, x, **kw):
        """Publish a state; return the command answering it (lockstep), or None if none comes."""
        n = len(self.commands)
        self.js.publish(joint_state(t, x, **kw))
        ok = self.rtc.spin_until(self.executor, lambda: len(self.commands) > n, timeout_sec=1.0)
        return self.commands[-1] if ok else None

    def close(self):
        self.node.destroy_node()


@pytest.fixture
def bench(ros_context):
    made = []

    def make(**params):
        b = Bench(ros_context, **params)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def _library_controller(flat, name, dt):
    from cartpend_control.registry import make_controller
    from cartpend_sim.model.params import PlantParams

    plant = PlantParams.from_ros_params({k: v for k, v in flat.items() if k.startswith("plant.")})
    return make_controller(name, flat, plant, dt=dt, force_limit=float(flat["force_limit"]),
                           rail_length=float(flat["rail_length"]))


def test_lockstep_answers_each_state_once_with_its_stamp_and_the_library_force(bench):
    """States at 500 Hz, control at 200 Hz: each state is answered once with its stamp; the force is the
    library controller's, evaluated on the 5 ms grid of stamps and held in between."""
    b = bench(controller="lqr_upright", control_rate=200.0, use_sim_time=True)
    ref = _library_controller(b.flat, "lqr_upright", 0.005)
    rng = np.random.default_rng(1)
    t0 = 10.0
    b.set_clock(t0)
    x = np.array([0.01, math.pi + 0.02, -0.01, 0.0, 0.0, 0.0])
    ref.reset(t0, x.copy())
    held, next_eval = None, t0
    for k in range(25):
        t = t0 + 0.002 * k
        x = x + rng.normal(0, 1e-4, 6)
        b.set_clock(t)
        cmd = b.send(t, x)
        assert cmd is not None, f"state {k} not answered"
        assert (cmd.header.stamp.sec, cmd.header.stamp.nanosec) == (_time(t).sec, _time(t).nanosec)
        if t >= next_eval - 1e-9:
            held = ref(t, x)
            next_eval += 0.005 * max(1, math.floor((t - next_eval) / 0.005 + 1e-6) + 1)
        assert cmd.force == pytest.approx(held, abs=1e-12), f"state {k} at t = {t:.3f} s"
    assert len(b.commands) == 25


def test_force_is_limited(bench):
    b = bench(controller="lqr_upright", use_sim_time=True, force_limit=3.0)
    b.set_clock(1.0)
    cmd = b.send(1.0, [0.3, math.pi + 0.3, 0.3, 1.0, 1.0, 1.0])
    assert abs(cmd.force) == 3.0
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].saturated)


@pytest.mark.parametrize("bad", [
    dict(names=["cart", "shoulder", "elbow"]),
    dict(names=["cart_slider", "shoulder"]),
    dict(nan=True),
])
def test_malformed_states_are_rejected_and_counted(bench, bad):
    b = bench(controller="lqr_upright", use_sim_time=True, diagnostics_period=0.1)
    b.set_clock(2.0)
    x = [0.0, math.pi, 0.0, 0.0, 0.0, 0.0]
    if bad.get("nan"):
        assert b.send(2.0, [0.0, math.nan, 0.0, 0.0, 0.0, 0.0]) is None
    else:
        names = bad["names"]
        from sensor_msgs.msg import JointState
        msg = JointState(name=names, position=[0.0] * 3, velocity=[0.0] * 3)
        msg.header.stamp = _time(2.0)
        n = len(b.commands)
        b.js.publish(msg)
        assert not b.rtc.spin_until(b.executor, lambda: len(b.commands) > n, timeout_sec=0.5)
    assert b.node.counts["rejected"] == 1

    def rejected_in_diagnostics():
        values = [{kv.key: kv.value for kv in st.values} for d in b.diags for st in d.status]
        return any(v.get("states_rejected") == "1" for v in values)
    assert b.rtc.spin_until(b.executor, rejected_in_diagnostics, timeout_sec=5.0)
    assert b.send(2.002, x) is not None                     # a good state is answered afterwards


def test_stale_state_on_sim_time_gives_zero_force_and_fault(bench):
    b = bench(controller="lqr_upright", use_sim_time=True, state_timeout=0.1)
    x = [0.0, math.pi + 0.05, 0.0, 0.0, 0.0, 0.0]
    b.set_clock(5.0)
    fresh = b.send(5.0, x)
    assert fresh.force != 0.0
    b.set_clock(5.5)
    old = b.send(5.3, x)                                    # 0.2 s old > state_timeout
    assert old.force == 0.0
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].phase == "fault")
    assert b.status[-1].state_stale is True and b.status[-1].force == 0.0
    again = b.send(5.5, x)                                  # fresh again
    assert again.force == pytest.approx(fresh.force, rel=1e-9)
    assert b.rtc.spin_until(b.executor, lambda: b.status[-1].phase != "fault")


@pytest.mark.parametrize("own_loop", [False, True], ids=["timers", "own_loop"])
def test_stale_state_on_the_wall_clock_gives_zero_force_and_fault(bench, own_loop):
    """Realtime mode: commands at control_rate from the latest state; when states stop for longer than
    state_timeout, the commands go to exactly zero and the phase to 'fault'; fresh states end it. The same
    with the periodic work on ROS timers (a node in someone's executor) and in the node's own loop (the
    ``controller`` executable)."""
    b = bench(controller="lqr_upright", use_sim_time=False, mode="realtime", control_rate=100.0,
              state_timeout=0.1, own_loop=own_loop)
    x = [0.0, math.pi + 0.05, 0.0, 0.0, 0.0, 0.0]
    now = b.node.get_clock().now().nanoseconds * 1e-9
    b.js.publish(joint_state(now, x))
    assert b.rtc.spin_until(b.executor, lambda: len(b.commands) >= 3)
    assert b.commands[0].force != 0.0
    assert all(c.header.stamp == b.commands[0].header.stamp for c in b.commands)
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].phase == "fault", timeout_sec=5.0)
    n = len(b.commands)
    assert b.rtc.spin_until(b.executor, lambda: len(b.commands) >= n + 2)
    assert all(c.force == 0.0 for c in b.commands[n:])
    now = b.node.get_clock().now().nanoseconds * 1e-9
    b.js.publish(joint_state(now, x))
    assert b.rtc.spin_until(b.executor, lambda: b.commands[-1].force != 0.0, timeout_sec=5.0)
    assert b.rtc.spin_until(b.executor, lambda: b.status[-1].phase != "fault", timeout_sec=5.0)


class _SlowClock:
    """Stands in for the controller module's ``time``: every perf_counter() call advances 6 ms, so each
    controller evaluation (two calls) takes 6 ms > the 5 ms period, deterministically."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        self.now += 0.006
        return self.now


def _diag_values(b):
    return [({kv.key: kv.value for kv in st.values}, st) for d in b.diags for st in d.status]


def test_evaluations_longer_than_the_period_are_counted_and_warned_in_realtime(bench, monkeypatch):
    """A controller slower than its period (nmpc at 200 Hz) is reported: counted in lockstep (harmless
    there: the plant waits), counted and a WARN naming the remedy in realtime (the forces come late)."""
    from diagnostic_msgs.msg import DiagnosticStatus

    import cartpend_control.controller_core as core_module
    monkeypatch.setattr(core_module, "time", _SlowClock())
    b = bench(controller="lqr_upright", use_sim_time=True, control_rate=200.0, diagnostics_period=0.1)
    b.set_clock(3.0)
    x = [0.0, math.pi + 0.05, 0.0, 0.0, 0.0, 0.0]
    for k in range(3):
        assert b.send(3.0 + 0.005 * k, x) is not None
    assert b.node.counts["over_period"] == 3
    assert b.rtc.spin_until(b.executor, lambda: any(
        v.get("evaluations_over_period") == "3" for v, _ in _diag_values(b)), timeout_sec=5.0)
    v, st = [(v, st) for v, st in _diag_values(b) if v.get("evaluations_over_period") == "3"][-1]
    assert float(v["evaluation_ms_max"]) == pytest.approx(6.0)
    assert st.level == DiagnosticStatus.OK, (st.level, st.message)

    r = bench(controller="lqr_upright", use_sim_time=False, mode="realtime", control_rate=200.0,
              diagnostics_period=0.1)
    now = r.node.get_clock().now().nanoseconds * 1e-9
    r.js.publish(joint_state(now, x))

    def warned():
        return any(st.level == DiagnosticStatus.WARN and "longer than the control period" in st.message
                   and "lower control_rate" in st.message for _, st in _diag_values(r))
    assert r.rtc.spin_until(r.executor, warned, timeout_sec=5.0)


def test_select_service_switches_and_rejects_unknown_names(bench):
    from cartpend_msgs.srv import SelectController

    from cartpend_control import registry

    b = bench(controller="lqr_upright", use_sim_time=True)
    client = b.probe.create_client(SelectController, "controller/select")
    assert b.rtc.spin_until(b.executor, client.service_is_ready)

    def call(name):
        fut = client.call_async(SelectController.Request(name=name))
        assert b.rtc.spin_until(b.executor, fut.done)
        return fut.result()

    r = call("lqr_sideways")
    assert not r.success and "lqr_sideways" in r.message
    assert list(r.available) == list(registry.CONTROLLERS)
    for name in registry.CONTROLLERS[:2]:
        assert name in r.message
    assert b.node.ctrl.name == "lqr_upright"
    r = call("lqr_hanging")
    assert r.success, r.message
    # a quick design is answered with its result; a slow one would be "accepted" and switch later
    assert b.rtc.spin_until(b.executor, lambda: b.node.ctrl.name == "lqr_hanging")
    assert b.node.get_parameter("controller").value == "lqr_hanging"
    b.set_clock(1.0)
    b.send(1.0, [0.0] * 6)
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].controller == "lqr_hanging")


def test_state_jump_resets_the_controller(bench):
    b = bench(controller="lqr_upright", use_sim_time=True)
    x = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])
    b.set_clock(1.0)
    b.send(1.0, x)
    assert b.node.counts["resets"] == 1                     # the first state
    b.send(1.005, x + [0.0, 0.01, 0.0, 0.0, 2.0, 0.0])      # consistent with q2' (trapezoid): no jump
    assert b.node.counts["resets"] == 1 and b.node.counts["jumps"] == 0
    b.send(1.010, x + [0.2, 0.0, 0.0, 0.0, 0.0, 0.0])       # 0.2 m in 5 ms at rest: a jump
    assert b.node.counts["jumps"] == 1 and b.node.counts["resets"] == 2
    b.send(1.015, x + [0.2, 2 * math.pi, 0.0, 0.0, 0.0, 0.0])   # a wrapped angle is not a jump
    assert b.node.counts["jumps"] == 1


@pytest.mark.multiproc
@pytest.mark.parametrize("args, expected", [
    (["-p", "control_rate:=-5.0"], "control_rate must be within [1, 2000] Hz"),
    (["-p", "controller:=no_such"], "unknown controller 'no_such'"),
    (["-p", "plant.bob_mass:=-1.0"], "plant.bob_mass"),
    # issue 12: rates and periods need bounds that make sense, not just "finite and > 0"
    (["-p", "diagnostics_period:=1e300"], "diagnostics_period must be within [0.01, 3600] s"),
    (["-p", "control_rate:=1e-10"], "control_rate must be within [1, 2000] Hz"),
    (["-p", "status_rate:=1e-12"], "status_rate must be within [0.1, 1000] Hz"),
    (["-p", "latency_extra:=5.0"], "latency_extra must be within [0, 0.1] s"),
    (["-p", "estimator:=maybe"], "estimator must be one of auto | on | off"),
    (["-p", "realtime_priority:=200"], "realtime_priority must be an integer in 0..99"),
    (["-p", "estimator.angle_std:=-1.0"], "estimator.angle_std"),
])
def test_invalid_parameters_one_line_and_exit_2(multiproc_env, args, expected):
    """Every invalid start-up value: exactly one line on stderr naming the rule, exit status 2."""
    from cartpend_bringup.cli import node_executable

    exe = node_executable("cartpend_control", "controller")
    assert exe, "the controller executable is not installed"
    p = subprocess.run([exe, "--ros-args", *args], env=multiproc_env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    err = [line for line in p.stderr.splitlines() if line.strip()]
    assert len(err) == 1 and expected in err[0], p.stderr
    assert "Traceback" not in p.stderr + p.stdout


def test_realtime_start_up_holds_zero_while_a_slow_controller_builds_then_switches_to_it(bench):
    """In real time a controller that takes seconds to build (here trajopt_swingup) is built after the
    node is up: ``hold`` answers meanwhile (0 N, its status names the build), then the configured
    controller takes over; in lockstep it is built before the node answers anything."""
    b = bench(controller="trajopt_swingup", mode="realtime", **{"trajopt_swingup.recovery": "latch"})
    assert b.node.ctrl.name == "hold"
    assert b.node.get_parameter("controller").value == "trajopt_swingup"
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].controller == "hold")
    assert "trajopt_swingup" in b.status[-1].message
    assert b.rtc.spin_until(b.executor, lambda: b.node.ctrl.name == "trajopt_swingup", timeout_sec=120.0)
    assert b.rtc.spin_until(b.executor, lambda: b.status and b.status[-1].controller == "trajopt_swingup")
    lock = bench(controller="trajopt_swingup", use_sim_time=True, **{"trajopt_swingup.recovery": "latch"})
    assert lock.node.ctrl.name == "trajopt_swingup"
