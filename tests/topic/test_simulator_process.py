"""The ``simulator`` executable as a process: start-up errors, and lockstep across two processes.

Every subprocess runs with the ``multiproc_env`` fixture's environment (LOCALHOST discovery, a domain id
of the test's own).
"""
from __future__ import annotations

import shutil
import signal
import subprocess

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.multiproc]


def _simulator_exe() -> str:
    exe = shutil.which("simulator")
    assert exe, "the simulator executable is not on PATH: run the tests after '. ./env.sh'"
    return exe


@pytest.mark.parametrize("ros_args, message", [
    (["-p", "physics_rate:=-1"], "physics_rate must be within [10, 100000] Hz, got -1"),
    (["-p", "plant.bob_mas:=1.0"], "unknown plant parameter(s) plant.bob_mas; valid names: "),
    (["-p", "initial_state:=[0.0, 1.0]"], "initial_state must be 6 numbers (m, rad, rad, m/s, rad/s, rad/s), got 2"),
    # issue 12 item 2: these gave a traceback and exit 1 (round(inf), timers of 1e12 s)
    (["-p", "command_delay:=1e308"], "command_delay must be within [0, 5] s, got 1e+308"),
    (["-p", "status_rate:=1e-12"], "status_rate must be within [0.1, 1000] Hz, got 1e-12"),
    (["-p", "diagnostics_rate:=1e-300"], "diagnostics_rate must be within [0.1, 1000] Hz, got 1e-300"),
    (["-p", "sensor_noise_std:=1e308"], "sensor_noise_std must be within [0, 10] state units"),
])
def test_invalid_start_up_parameters_give_one_line_and_a_non_zero_exit(multiproc_env, ros_args, message):
    proc = subprocess.run([_simulator_exe(), "--ros-args", *ros_args], env=multiproc_env, capture_output=True,
                          text=True, timeout=60)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    assert proc.returncode == 2, lines
    assert len(lines) == 1 and message in lines[0], lines
    assert "Traceback" not in proc.stderr


def test_unknown_plant_parameter_in_a_params_file_is_an_error(multiproc_env, tmp_path):
    params = tmp_path / "bad.yaml"
    params.write_text("simulator:\n  ros__parameters:\n    mode: lockstep\n    plant:\n      cart_mas: 1.0\n")
    proc = subprocess.run([_simulator_exe(), "--ros-args", "--params-file", str(params)], env=multiproc_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "unknown plant parameter(s) plant.cart_mas" in proc.stderr


def test_a_params_file_that_is_not_yaml_gives_one_error_line(multiproc_env, tmp_path):
    params = tmp_path / "broken.yaml"
    params.write_text("simulator:\n  ros__parameters: [mode: lockstep\n  - : :\n")
    proc = subprocess.run([_simulator_exe(), "--ros-args", "--params-file", str(params)], env=multiproc_env,
                          capture_output=True, text=True, timeout=60)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    assert proc.returncode == 2, lines
    assert len(lines) == 1, lines          # not rcl's "[ERROR] [rcl]: Failed to parse global arguments" too
    assert lines[0].startswith("[simulator] error: ") and "params file" in lines[0], lines


# 1.0: paced to the wall clock, with its pacing thread; SIGINT (Ctrl-C) and SIGTERM (what launch and
# systemd send) both end the process cleanly, with exit status 0
@pytest.mark.parametrize("max_rtf, stop_signal", [(0.0, signal.SIGINT), (1.0, signal.SIGTERM)])
def test_lockstep_across_two_processes_and_a_clean_exit_on_a_stop_signal(multiproc_env, max_rtf, stop_signal):
    import rclpy
    import rclpy.context
    from cartpend_msgs.msg import ForceCommand
    from sensor_msgs.msg import JointState

    from _support.ros import spin_until

    sim = subprocess.Popen([_simulator_exe(), "--ros-args", "-p", "mode:=lockstep", "-p", "command_timeout:=2.0",
                            "-p", "force_limit:=3.0", "-p", f"max_realtime_factor:={max_rtf}"], env=multiproc_env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(multiproc_env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("probe", context=ctx)
    executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    states = []
    pub = node.create_publisher(ForceCommand, "force_command", 10)

    def answer(msg):
        states.append(msg)
        if len(states) <= 60:
            pub.publish(ForceCommand(header=msg.header, force=5.0))
    node.create_subscription(JointState, "joint_states", answer, 10)
    try:
        assert spin_until(executor, lambda: len(states) >= 61, timeout_sec=45.0, max_iterations=10**6), \
            f"only {len(states)} states from the simulator process"
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states]
        distinct = sorted(set(stamps))     # a waiting state may be repeated for late subscribers
        assert distinct == [k * 2_000_000 for k in range(len(distinct))]
        assert all(m.effort[0] == 3.0 for m in states if m.header.stamp.sec * 10**9 + m.header.stamp.nanosec > 0)
    finally:
        executor.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
        sim.send_signal(stop_signal)
        try:
            out, _ = sim.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            sim.kill()
            out, _ = sim.communicate()
            pytest.fail(f"the simulator did not exit on {stop_signal.name}:\n{out}")
    assert sim.returncode == 0, out
    assert "Traceback" not in out
