#!/usr/bin/env python3
"""A position-only cart driver for the benches: republishes ``joint_states`` without velocities.

``python bench/position_relay.py [PRIORITY]`` subscribes ``joint_states`` (best effort, keep-last-1) and
publishes each state on ``driver/joint_states`` with the same stamp, names, positions and efforts and an
empty ``velocity``, as a driver that measures positions only does.  It runs in a process of its own, and
with PRIORITY > 0 on SCHED_FIFO at that priority (every thread it has after start-up, like the nodes'
``realtime_priority``), as a real driver would run: in the bench process it waited behind the bench's
CPU-bound neighbours and stalled the states for 100-300 ms now and then, which no controller survives.
Stops on SIGINT / SIGTERM.
"""
from __future__ import annotations

import signal
import sys
import threading


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    priority = int(argv[0]) if argv else 0
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    node = rclpy.create_node("position_relay")
    pub = node.create_publisher(JointState, "driver/joint_states", 10)
    out = JointState()

    def relay(msg) -> None:
        out.header, out.name, out.position, out.effort = msg.header, msg.name, msg.position, msg.effort
        out.velocity = []
        pub.publish(out)

    node.create_subscription(JointState, "joint_states", relay,
                             QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    if priority > 0:
        from cartpend_ros.realtime import fifo_all_threads
        try:
            fifo_all_threads(priority)
        except OSError as exc:
            print(f"position_relay: SCHED_FIFO {priority} not granted ({exc})", file=sys.stderr)
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.25)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
