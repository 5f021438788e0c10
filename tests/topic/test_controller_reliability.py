"""Issue 12 at the controller node: lost states reported where an operator looks, and start-up refusals.

* ``states_missed`` (joint_states missing from the stream, counted from gaps in the stamps) is not only a
  counter of the core: the node reports it in ``controller/status`` and in ``/diagnostics`` (the total as a
  value, and a WARN naming how many were missed since the last report).
* ``control_rate:=1e-12`` is refused naming control_rate (it was once reported as "LQR design failed").
* A params file that is not YAML gives one error line and exit status 2 (not rcl's line and ours).
"""
from __future__ import annotations

import subprocess

import pytest

from _support.topic import lab_flat, parameter_overrides

pytestmark = pytest.mark.ros

NAMES = ["cart_slider", "shoulder", "elbow"]


def _time(t: float):
    from builtin_interfaces.msg import Time
    ns = int(round(t * 1e9))
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def test_missed_states_are_reported_in_controller_status_and_diagnostics(ros_context):
    """States one control period apart (the lab's 200 Hz), then 7 of them left out: the node counts 7 missed
    and says so in controller/status (states_missed) and /diagnostics (states_missed = 7, a WARN "7
    joint_states missed"); a later report with no new gap is no longer a WARN for it."""
    from cartpend_msgs.msg import ControllerStatus, ForceCommand
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from cartpend_control.nodes.controller import ControllerNode

    flat = dict(lab_flat(), controller="lqr_hanging", use_sim_time=True, diagnostics_period=0.05)
    period = 1.0 / float(flat["control_rate"])
    node = ControllerNode(context=ros_context.context, parameter_overrides=parameter_overrides(flat))
    probe = ros_context.make_node("missed_probe")
    commands, status, diags = [], [], []
    probe.create_subscription(ForceCommand, "force_command", commands.append, 1000)
    probe.create_subscription(ControllerStatus, "controller/status", status.append, 1000)
    probe.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 1000)
    js = probe.create_publisher(JointState, "joint_states", 1000)
    clock = probe.create_publisher(Clock, "/clock", 10)
    executor = ros_context.make_executor(node, probe)
    assert ros_context.spin_until(executor, lambda: js.get_subscription_count() >= 1
                                  and node.pub_force.get_subscription_count() >= 1)
    clock.publish(Clock(clock=_time(3.0)))
    assert ros_context.spin_until(executor, lambda: node.get_clock().now().nanoseconds == 3_000_000_000)

    def send(k):
        msg = JointState(name=NAMES, position=[0.0, 0.0, 0.0], velocity=[0.0, 0.0, 0.0], effort=[0.0, 0.0, 0.0])
        msg.header.stamp = _time(3.0 + k * period)
        n = len(commands)
        js.publish(msg)
        assert ros_context.spin_until(executor, lambda: len(commands) > n, timeout_sec=10.0)

    for k in range(4):
        send(k)
    assert node.counts["missed"] == 0
    for k in range(11, 14):          # the states 4, 5, ..., 10 are left out: 7 missed
        send(k)
    missed = 7
    assert node.counts["missed"] == missed

    def values(d):
        return [({kv.key: kv.value for kv in st.values}, st) for st in d.status]

    def warned():
        return any(v.get("states_missed") == str(missed) and st.level == DiagnosticStatus.WARN
                   and f"{missed} joint_states missed" in st.message
                   for d in diags for v, st in values(d))
    assert ros_context.spin_until(executor, lambda: any(s.states_missed == missed for s in status), timeout_sec=30.0)
    assert ros_context.spin_until(executor, warned, timeout_sec=30.0), [
        st.message for d in diags for _, st in values(d)]
    assert all(s.states_missed in (0, missed) for s in status)
    # the level describes the time since the last report: a report with no new gap is not a WARN for it
    n = len(diags)
    send(14)
    assert ros_context.spin_until(executor, lambda: any(
        st.level == DiagnosticStatus.OK and v.get("states_missed") == str(missed)
        for d in diags[n:] for v, st in values(d)), timeout_sec=30.0)
    node.destroy_node()


def _controller(multiproc_env, *args):
    from cartpend_bringup.cli import node_executable

    exe = node_executable("cartpend_control", "controller")
    assert exe, "the controller executable is not installed"
    p = subprocess.run([exe, "--ros-args", *args], env=multiproc_env, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    assert "Traceback" not in p.stdout + p.stderr
    return p.returncode, lines


@pytest.mark.multiproc
def test_control_rate_1e_12_is_refused_naming_control_rate(multiproc_env):
    rc, lines = _controller(multiproc_env, "-p", "control_rate:=1e-12")
    assert rc == 2 and len(lines) == 1, lines
    assert "control_rate must be within [1, 2000] Hz, got 1e-12" in lines[0]
    assert "LQR" not in lines[0]


@pytest.mark.multiproc
def test_a_controller_params_file_that_is_not_yaml_gives_one_error_line(multiproc_env, tmp_path):
    params = tmp_path / "broken.yaml"
    params.write_text("controller:\n  ros__parameters: [mode: lockstep\n  - : :\n")
    rc, lines = _controller(multiproc_env, "--params-file", str(params))
    assert rc == 2, lines
    assert len(lines) == 1, lines          # not rcl's "[ERROR] [rcl]: Failed to parse global arguments" too
    assert lines[0].startswith("controller: error: ") and "params file" in lines[0], lines
