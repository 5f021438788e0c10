"""``cartpend record`` as a subprocess, checked with an independent reader.

The bags are read back with rosbags and a type store built only from the bag itself (the standard Jazzy
types plus the message definitions the bag carries for each connection), not with cartpend's own type
store: what another tool would see.  Every message must decode, the counts must equal what a probe
subscriber saw, the custom cartpend_msgs types included, and the values must be the ones published.
"""
from __future__ import annotations

import math
import os
import pathlib
import signal
import subprocess
import threading
import time

import pytest

from _support.topic import executable, spin_until

# the timeouts only bound a failure: a loaded machine starts a recorder process slowly
pytestmark = [pytest.mark.ros, pytest.mark.multiproc, pytest.mark.timeout(300)]


def cartpend() -> str:
    return executable("cartpend_bringup", "cartpend")


def read_independently(bag: pathlib.Path):
    """{topic: [decoded messages]} and {topic: msgtype}, using only the bag's own definitions."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    out, types = {}, {}
    with Reader(bag) as reader:
        extra = {}
        for conn in reader.connections:
            if conn.msgtype.startswith("cartpend_msgs/"):
                extra.update(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        store.register(extra)
        for conn in reader.connections:
            types[conn.topic] = conn.msgtype
            out.setdefault(conn.topic, [])
        for conn, _t, raw in reader.messages():
            out[conn.topic].append(store.deserialize_cdr(raw, conn.msgtype))
    return out, types


def _stop(proc, sig, timeout=60.0):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


# Under a namespace of this test's own: a process of someone else's that happens to share the ROS domain
# cannot add messages to these topics.
NS = f"/record_test_{os.getpid()}"
TOPICS = [f"{NS}/{t}" for t in ("joint_states", "force_command", "controller/status", "simulator/status",
                                "tip_position", "robot_description", "diagnostics")]


def test_record_named_topics_sigint_custom_types(tmp_path, multiproc_env, probe_context):
    """Publish N distinct messages on seven topics (four cartpend/standard types, a latched one); the bag
    written by `cartpend record ... ` and closed by SIGINT holds exactly what the probe received."""
    import rclpy.node
    from cartpend_msgs.msg import ControllerStatus, ForceCommand, SimulatorStatus
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PointStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    bag = tmp_path / "bag"
    rec = subprocess.Popen([cartpend(), "record", "-o", str(bag), *TOPICS], env=multiproc_env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    node = rclpy.node.Node("record_source", context=probe_context)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    kinds = {"joint_states": JointState, "force_command": ForceCommand, "controller/status": ControllerStatus,
             "simulator/status": SimulatorStatus, "tip_position": PointStamped, "diagnostics": DiagnosticArray}
    # a history as deep as the run: a reliable writer keeps every sample until the recorder (another
    # process, possibly slower than this loop) has acknowledged it
    pubs = {t: node.create_publisher(k, f"{NS}/{t}", 100) for t, k in kinds.items()}
    pubs["robot_description"] = node.create_publisher(String, f"{NS}/robot_description", latched)
    seen = {t: [] for t in list(kinds) + ["robot_description"]}
    for t, k in kinds.items():
        node.create_subscription(k, f"{NS}/{t}", seen[t].append, 1000)
    node.create_subscription(String, f"{NS}/robot_description", seen["robot_description"].append, latched)
    executor = SingleThreadedExecutor(context=probe_context)
    executor.add_node(node)
    try:
        assert spin_until(executor, lambda: all(p.get_subscription_count() >= 2 for p in pubs.values()), 90.0,
                          step=0.02), \
            "the recorder did not subscribe: " + str({t: p.get_subscription_count() for t, p in pubs.items()})
        N = 60
        pubs["robot_description"].publish(String(data="<robot name='cartpend'/>"))
        for k in range(N):
            stamp_ns = 1_000_000_000 + 2_000_000 * k
            js = JointState(name=["cart_slider", "shoulder", "elbow"], position=[0.001 * k, math.pi, -0.0],
                            velocity=[0.1, -0.2 * k, 1e-300], effort=[k / 3.0, 0.0, 0.0])
            js.header.stamp.sec, js.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            pubs["joint_states"].publish(js)
            fc = ForceCommand(force=-12.345678901234567 * k)
            fc.header = js.header
            pubs["force_command"].publish(fc)
            pubs["controller/status"].publish(ControllerStatus(controller="lqr_upright", phase="balance",
                                                               energy_error=math.nan if k == 7 else k * 0.5,
                                                               force=float(k), saturated=k % 2 == 0))
            pubs["simulator/status"].publish(SimulatorStatus(sim_time=k * 0.002, steps=2**40 + k,
                                                             rejected_commands=k, mode="lockstep"))
            pt = PointStamped()
            pt.header = js.header
            pt.header.frame_id = "world"
            pt.point.x, pt.point.y = 0.1 * k, -0.55
            pubs["tip_position"].publish(pt)
            pubs["diagnostics"].publish(DiagnosticArray(status=[DiagnosticStatus(name=f"n{k}", message="m")]))
            for _ in range(3):
                executor.spin_once(timeout_sec=0.001)
        assert spin_until(executor, lambda: all(len(seen[t]) == (1 if t == "robot_description" else N)
                                                for t in seen), 90.0, step=0.02)
        executor.spin_once(timeout_sec=0.5)          # the recorder is another process: let it drain
        time.sleep(0.5)
    finally:
        code, out, err = _stop(rec, signal.SIGINT)
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
    assert code == 0, err
    assert "Traceback" not in err
    assert bag.is_dir() and (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap"))
    assert not (tmp_path / "bag.partial").exists()
    msgs, types = read_independently(bag)
    msgs = {k[len(NS) + 1:]: v for k, v in msgs.items()}
    types = {k[len(NS) + 1:]: v for k, v in types.items()}
    assert types["force_command"] == "cartpend_msgs/msg/ForceCommand"
    assert types["controller/status"] == "cartpend_msgs/msg/ControllerStatus"
    assert types["simulator/status"] == "cartpend_msgs/msg/SimulatorStatus"
    assert sorted(msgs) == sorted(seen)
    for t in seen:
        assert len(msgs[t]) == len(seen[t]), f"{t}: bag {len(msgs[t])}, probe {len(seen[t])}"
    assert [m.force for m in msgs["force_command"]] == [m.force for m in seen["force_command"]]
    assert [m.header.stamp.nanosec for m in msgs["force_command"]] == \
        [m.header.stamp.nanosec for m in seen["joint_states"]]
    assert [m.steps for m in msgs["simulator/status"]] == [2**40 + k for k in range(N)]
    assert math.isnan(msgs["controller/status"][7].energy_error)
    assert [bool(m.saturated) for m in msgs["controller/status"]] == [k % 2 == 0 for k in range(N)]
    assert list(msgs["joint_states"][5].position) == list(seen["joint_states"][5].position)
    assert msgs["joint_states"][5].velocity[2] == 1e-300
    assert msgs["robot_description"][0].data == "<robot name='cartpend'/>"
    assert msgs["tip_position"][3].header.frame_id == "world"


def _timer_source(context, period, stop, sent_at=None):
    """A ForceCommand source counting 0, 1, 2, ... every ``period`` s, spun in a thread (``sent_at``, if
    given, gets the monotonic time of each publish)."""
    import rclpy.node
    from cartpend_msgs.msg import ForceCommand
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.node.Node("counting_source", context=context)
    pub = node.create_publisher(ForceCommand, f"{NS}/force_command", 10)
    sent = []

    def tick():
        if pub.get_subscription_count() >= 1:
            pub.publish(ForceCommand(force=float(len(sent))))
            if sent_at is not None:
                sent_at.append(time.monotonic())
            sent.append(len(sent))
    node.create_timer(period, tick)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin():
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.02)
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
    th = threading.Thread(target=spin, daemon=True)
    th.start()
    return th, sent


def test_record_all_topics_sigterm_complete_and_gapless(tmp_path, multiproc_env, probe_context):
    """All-topics mode (the topic is discovered from the graph), stopped by SIGTERM: the bag is complete
    and readable, and the recorded forces are a run of consecutive counts (nothing lost in between)."""
    bag = tmp_path / "all"
    rec = subprocess.Popen([cartpend(), "record", "-o", str(bag)], env=multiproc_env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    stop = threading.Event()
    th, sent = _timer_source(probe_context, 0.005, stop)
    try:
        end = time.monotonic() + 90.0
        while len(sent) < 200 and time.monotonic() < end:
            time.sleep(0.05)
        assert len(sent) >= 200, "nobody subscribed to the counting source"
    finally:
        code, out, err = _stop(rec, signal.SIGTERM)
        stop.set()
        th.join(timeout=5.0)
    assert code == 0, err
    msgs, types = read_independently(bag)
    forces = [m.force for m in msgs[f"{NS}/force_command"]]
    assert len(forces) >= 150
    assert forces == [float(k) for k in range(int(forces[0]), int(forces[0]) + len(forces))]
    assert "force_command" in err and "SIGTERM" in err


def test_killed_recorder_leaves_no_half_bag(tmp_path, multiproc_env):
    """SIGKILL cannot be handled: then DIR does not exist at all (only DIR.partial), never a broken DIR."""
    bag = tmp_path / "killed"
    rec = subprocess.Popen([cartpend(), "record", "-o", str(bag), f"{NS}/joint_states"], env=multiproc_env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    end = time.monotonic() + 90.0
    while not (tmp_path / "killed.partial").exists() and time.monotonic() < end:
        time.sleep(0.05)
    rec.kill()
    rec.communicate(timeout=10)
    assert (tmp_path / "killed.partial").exists() and not bag.exists()
    again = subprocess.run([cartpend(), "record", "-o", str(bag)], env=multiproc_env, capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 1 and "killed.partial" in again.stderr and "Traceback" not in again.stderr


def test_sigkill_then_recover_loses_at_most_the_last_second(tmp_path, multiproc_env, probe_context):
    """SIGKILL mid-recording, then `cartpend record --recover DIR.partial`: the recovered bag is complete
    (metadata.yaml, readable by an independent reader) and holds consecutive counts without a gap, at
    least up to every message published one second before the kill."""
    bag = tmp_path / "killed"
    partial = tmp_path / "killed.partial"
    rec = subprocess.Popen([cartpend(), "record", "-o", str(bag), f"{NS}/force_command", "--quiet"],
                           env=multiproc_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    stop = threading.Event()
    sent_at = []
    th, sent = _timer_source(probe_context, 0.002, stop, sent_at)
    try:
        end = time.monotonic() + 60.0
        # at least 2.5 s of publishing (five flush periods) and 600 messages
        while (len(sent) < 600 or time.monotonic() - sent_at[0] < 2.5) and time.monotonic() < end:
            time.sleep(0.05)
        assert len(sent) >= 600, "nobody subscribed to the counting source"
        t_kill = time.monotonic()
        rec.kill()
        rec.communicate(timeout=10)
    finally:
        if rec.poll() is None:
            rec.kill()
        stop.set()
        th.join(timeout=5.0)
    assert partial.is_dir() and not bag.exists()
    plot = subprocess.run([cartpend(), "plot", str(partial), "-o", str(tmp_path / "p.png")], env=multiproc_env,
                          capture_output=True, text=True, timeout=120)
    assert plot.returncode == 1 and "--recover" in plot.stderr and "Traceback" not in plot.stderr
    published_1s_before = sum(1 for t in sent_at if t <= t_kill - 1.0)
    published_at_kill = sum(1 for t in sent_at if t <= t_kill)
    done = subprocess.run([cartpend(), "record", "--recover", str(partial)], env=multiproc_env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr and "recovered" in done.stderr
    assert (bag / "metadata.yaml").is_file() and partial.is_dir()
    msgs, types = read_independently(bag)
    assert types == {f"{NS}/force_command": "cartpend_msgs/msg/ForceCommand"}
    forces = [m.force for m in msgs[f"{NS}/force_command"]]
    # the first counts may precede the recorder's match of the source (discovery matches the two sides one
    # by one: the source can see the recorder before the recorder sees the source); from the first recorded
    # count on, nothing is missing
    first = int(forces[0])
    assert forces == [float(k) for k in range(first, first + len(forces))], "a gap in the recovered counts"
    assert published_1s_before <= first + len(forces) <= published_at_kill, \
        f"recovered up to count {first + len(forces) - 1}; published {published_1s_before} until 1 s before " \
        f"the kill, {published_at_kill} in all"
    # the recovered bag is a complete bag: `cartpend record --recover` refuses to overwrite it
    again = subprocess.run([cartpend(), "record", "--recover", str(partial)], env=multiproc_env,
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 1 and "exists already" in again.stderr
