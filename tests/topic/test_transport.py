"""Two nodes in one process: a ForceCommand round-trips over a topic, and a service answers."""
import pytest

pytestmark = pytest.mark.ros


def test_force_command_round_trips_exactly(ros_context):
    from builtin_interfaces.msg import Time
    from cartpend_msgs.msg import ForceCommand

    controller = ros_context.make_node("test_controller")
    plant = ros_context.make_node("test_plant")
    received = []
    plant.create_subscription(ForceCommand, "force_command", received.append, 10)
    publisher = controller.create_publisher(ForceCommand, "force_command", 10)
    executor = ros_context.make_executor(controller, plant)

    assert ros_context.spin_until(executor, lambda: publisher.get_subscription_count() == 1), \
        "the subscriber was not discovered"

    sent = ForceCommand()
    sent.header.stamp = Time(sec=1234, nanosec=567890123)
    sent.header.frame_id = "world"
    sent.force = -12.345678901234567  # a float64 with all its digits
    publisher.publish(sent)

    assert ros_context.spin_until(executor, lambda: len(received) >= 1), "no ForceCommand arrived"
    got = received[0]
    assert got.header.stamp.sec == 1234
    assert got.header.stamp.nanosec == 567890123
    assert got.header.frame_id == "world"
    assert got.force == sent.force  # exact: float64 on the wire
    assert got == sent


def test_select_controller_service_answers(ros_context):
    from cartpend_msgs.srv import SelectController

    available = ["pid_cart", "lqr_upright"]
    server_node = ros_context.make_node("test_select_server")
    client_node = ros_context.make_node("test_select_client")

    def select(request, response):
        response.available = available
        response.success = request.name in available
        response.message = "selected " + request.name if response.success else "unknown controller " + request.name
        return response

    server_node.create_service(SelectController, "controller/select", select)
    client = client_node.create_client(SelectController, "controller/select")
    executor = ros_context.make_executor(server_node, client_node)
    assert ros_context.spin_until(executor, client.service_is_ready), "the service was not discovered"

    future = client.call_async(SelectController.Request(name="lqr_upright"))
    assert ros_context.spin_until(executor, future.done), "no answer from the service"
    answer = future.result()
    assert answer.success is True
    assert answer.message == "selected lqr_upright"
    assert list(answer.available) == available

    future = client.call_async(SelectController.Request(name="no_such"))
    assert ros_context.spin_until(executor, future.done)
    assert future.result().success is False


_OUTSIDER = r"""
import sys, time
import rclpy, rclpy.node
from std_msgs.msg import String
rclpy.init()
node = rclpy.node.Node("outsider")
pub = node.create_publisher(String, "isolation_probe", 10)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    names = sorted(n for n, _ns in node.get_node_names_and_namespaces())
    print("sees " + " ".join(names), flush=True)
    pub.publish(String(data="outsider"))
    rclpy.spin_once(node, timeout_sec=0.2)
"""


def test_in_process_contexts_are_unreachable_from_other_processes(ros_context, tmp_path):
    """The fixture's context (discovery OFF, as every context this process makes outside a multiproc_env
    test) and another process in the same domain with LOCALHOST do not see each other, while a LOCALHOST
    context of this process in that domain (the control) sees the other process and is seen by it."""
    import os
    import subprocess
    import sys

    from _support.ros import open_ros_context

    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "OFF"
    domain = ros_context.domain_id
    assert domain != 0
    inside = ros_context.make_node("insider_off")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain),
               PYTHONUNBUFFERED="1")
    outsider = subprocess.Popen([sys.executable, "-c", _OUTSIDER, "60"], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    names_off = set()
    try:
        with open_ros_context(discovery="LOCALHOST", domain_id=domain) as control:
            seen_by_control = control.make_node("insider_localhost")
            ex = control.make_executor(seen_by_control)
            assert control.spin_until(ex, lambda: "outsider" in
                                      [n for n, _ in seen_by_control.get_node_names_and_namespaces()],
                                      timeout_sec=60.0), "the control context never saw the other process"
            # from here on, longer than Fast DDS's periodic announcements (3 s) for a reachable node to show
            ex_off = ros_context.make_executor(inside)
            ros_context.spin_until(ex_off, lambda: names_off.update(
                n for n, _ in inside.get_node_names_and_namespaces()) and False, timeout_sec=6.0)
            ex.spin_once(timeout_sec=0.1)
    finally:
        outsider.kill()
        seen, _ = outsider.communicate(timeout=10)
    assert names_off == {"insider_off"}, sorted(names_off)  # OFF: not even the LOCALHOST context's node
    assert "insider_localhost" in seen, seen[-2000:]        # the control: the other process sees it
    assert "insider_off" not in seen, seen[-2000:]


_TRY_LOCKS = r"""
import fcntl, os, sys
held = []
for d in sys.argv[2:]:
    fd = os.open(os.path.join(sys.argv[1], d + ".lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.append(d)
    except OSError:
        pass
    os.close(fd)
print(" ".join(held))
"""


def test_reserved_domain_ids_are_distinct_nonzero_and_locked_against_other_processes():
    """30 reservations at once: distinct, never 0 nor the caller's ROS_DOMAIN_ID, and another process
    cannot take any of them while they are held; released, it can."""
    import subprocess
    import sys

    from _support import isolation

    held = [isolation.reserve_domain_id(check_graph=False) for _ in range(30)]
    ids = [r.domain_id for r in held]
    try:
        assert len(set(ids)) == 30 and 0 not in ids and isolation._CALLER_DOMAIN not in ids
        assert all(1 <= d <= 232 for d in ids)
        probe = [sys.executable, "-c", _TRY_LOCKS, str(isolation.LOCK_DIR), *map(str, ids)]
        assert subprocess.run(probe, capture_output=True, text=True, timeout=60).stdout.split() == []
    finally:
        for r in held:
            r.release()
    taken = subprocess.run(probe, capture_output=True, text=True, timeout=60).stdout.split()
    # (a concurrent test run on this machine may just have taken one or two of them)
    assert set(map(int, taken)) <= set(ids) and len(taken) >= 25


@pytest.mark.parametrize("executor_kind", ["single_threaded", "events"])
def test_a_draining_subscription_takes_what_waits_behind_its_sample(ros_context, executor_kind):
    """Both nodes subscribe through ``subscribe_draining``: one dispatch of the executor takes the sample
    it was called for and then those waiting behind it, in order, up to the limit; without it, one
    dispatch is one sample, and rclpy's EventsExecutor queues an event per sample without bound (a
    flood beside a parameter storm grew the simulator by 11 MB a minute; docs/realtime.md)."""
    from cartpend_msgs.msg import ForceCommand
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from cartpend_ros.cdr import decode_force_command
    from cartpend_ros.executor import make_executor
    from cartpend_ros.subscriptions import subscribe_draining

    qos = QoSProfile(depth=500, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    sender = ros_context.make_node("test_flood")
    reader = ros_context.make_node("test_drained")
    got, dispatches = [], []
    sub = subscribe_draining(reader, ForceCommand, "force_command",
                             lambda data: got.append(decode_force_command(data)[1]), qos, limit=100)
    outer = sub.callback
    sub.callback = lambda data: (dispatches.append(1), outer(data))
    pub = sender.create_publisher(ForceCommand, "force_command", qos)
    if executor_kind == "events":
        executor = make_executor(ros_context.context)
        executor.add_node(sender)
        executor.add_node(reader)
        ros_context._executors.append(executor)      # shut down after the test, whatever happens
    else:
        executor = ros_context.make_executor(sender, reader)
    assert ros_context.spin_until(executor, lambda: pub.get_subscription_count() == 1)
    for i in range(250):
        pub.publish(ForceCommand(force=float(i)))
    # acknowledged: all 250 are in the reader's history before the executor takes any
    assert pub.wait_for_all_acked(Duration(seconds=30))
    executor.spin_once(timeout_sec=5.0)
    if executor_kind == "events":
        # one event can stand for several samples: the executor then takes the rest itself, each take
        # (and drain) after the one before; plain subscriptions would see 250 dispatches here
        assert 1 <= len(dispatches) <= 3
    else:
        assert len(dispatches) == 1
        assert got == [float(i) for i in range(101)]   # the dispatched sample and 100 behind it
    assert ros_context.spin_until(executor, lambda: len(got) == 250)
    assert got == [float(i) for i in range(250)]        # nothing lost, nothing twice, in order
    assert len(dispatches) <= 3
