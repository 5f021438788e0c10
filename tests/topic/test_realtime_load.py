"""The realtime loop between processes with a CPU-bound neighbour, as users run it beside a build.

The ``simulator`` and ``controller`` executables run in realtime (normal scheduling, no realtime
priority) while this test keeps a CPU-bound process busy beside them (bounded in time, killed at the
end).  Asserted is what the loop guarantees, not timing figures (those are measured in
bench/bench_realtime.py): the upright LQR keeps the pendulum up, commands keep coming with no stale-state
fault, and the controller reports its timing (state age and state-to-command latency) in
``controller/status``.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest

from _support.topic import executable, lab_flat

pytestmark = [pytest.mark.ros, pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]

HOG = "import time\nend = time.monotonic() + 60\nwhile time.monotonic() < end:\n    pass\n"


def test_realtime_balance_between_processes_beside_a_cpu_bound_neighbour(multiproc_env, probe_context, tmp_path):
    import rclpy
    from cartpend_msgs.msg import ControllerStatus
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from cartpend_bringup.presets import preset_path

    x0 = "[0.0, 3.19, -0.04, 0.0, 0.0, 0.0]"
    common = ["--ros-args", "--params-file", str(preset_path("lab"))]
    procs = []
    node = rclpy.create_node("load_probe", context=probe_context)
    states, status = [], []
    node.create_subscription(JointState, "joint_states", states.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    node.create_subscription(ControllerStatus, "controller/status", status.append, 100)
    ex = EventsExecutor(context=probe_context)
    ex.add_node(node)
    try:
        procs.append(subprocess.Popen([sys.executable, "-c", HOG]))
        # the controller first (its start-up is slow on a loaded machine), then the plant starts near upright
        procs.append(subprocess.Popen([executable("cartpend_control", "controller"), *common,
                                       "-p", "controller:=lqr_upright"], env=multiproc_env,
                                      stdout=open(tmp_path / "ctrl.log", "w"), stderr=subprocess.STDOUT))
        end = time.monotonic() + 90
        while not status and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert status, "the controller did not come up: " + (tmp_path / "ctrl.log").read_text()[-2000:]
        procs.append(subprocess.Popen([executable("cartpend_sim", "simulator"), *common, "-p", "mode:=realtime",
                                       "-p", f"initial_state:={x0}"], env=multiproc_env,
                                      stdout=open(tmp_path / "sim.log", "w"), stderr=subprocess.STDOUT))
        # the pendulum falls while discovery connects the processes: once the controller hears the plant,
        # put the plant back near upright (a reset the controller sees as a jump, and balances from)
        end = time.monotonic() + 90
        while not (status and status[-1].phase not in ("idle", "")
                   and "waiting" not in status[-1].message) and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        from cartpend_msgs.srv import Reset
        end = time.monotonic() + 120
        client = node.create_client(Reset, "simulator/reset")
        while not client.service_is_ready() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        future = client.call_async(Reset.Request(use_initial_state=True))
        while not future.done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert future.done() and future.result().success, "simulator/reset failed"
        end = time.monotonic() + 120
        while not (status and status[-1].phase == "balance") and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
            assert all(p.poll() is None for p in procs[1:]), (tmp_path / "sim.log").read_text()[-2000:]
        assert status and status[-1].phase == "balance", f"not balancing: {status[-1].message if status else None}"
        n0 = len(states)
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        ex.shutdown()
        node.destroy_node()
    q = np.array([m.position for m in states[n0:]])
    assert len(q) > 500, f"only {len(q)} states in 5 s"
    wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi   # noqa: E731
    assert np.max(np.abs(wrap(q[:, 1] - math.pi))) < 0.1 and np.max(np.abs(wrap(q[:, 2]))) < 0.1
    assert np.max(np.abs(q[:, 0])) < float(lab_flat()["rail_length"]) / 2
    late = [s for s in status if s.header.stamp.sec > 0][-20:]
    assert not any(s.state_stale for s in late)
    assert all(s.latency_p50_ms > 0.0 and math.isfinite(s.latency_p99_ms) for s in late[-3:])
