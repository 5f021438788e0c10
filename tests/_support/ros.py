"""rclpy helpers of the test suite: contexts that clean up after themselves, a bounded ``spin_until``.

rclpy is imported inside the functions, so that importing this module never loads it.
"""
from __future__ import annotations

import contextlib
import os
import time
from typing import Callable

from _support.isolation import next_domain_id


def spin_until(executor, predicate: Callable[[], bool], timeout_sec: float = 10.0,
               max_iterations: int = 10000, spin_timeout_sec: float = 0.05) -> bool:
    """Spin ``executor`` until ``predicate()`` is true.

    Deterministic: no sleeps, the loop ends on the predicate, on ``max_iterations`` calls of
    ``spin_once(timeout_sec=spin_timeout_sec)``, or after ``timeout_sec`` of wall-clock time.
    Returns the final value of ``predicate()``.
    """
    deadline = time.monotonic() + timeout_sec
    for _ in range(max_iterations):
        if predicate():
            return True
        if time.monotonic() > deadline:
            break
        executor.spin_once(timeout_sec=spin_timeout_sec)
    return bool(predicate())


class RosTestContext:
    """Value of the ``ros_context`` fixture: the context plus factories that clean up after the test."""

    def __init__(self, context, domain_id: int):
        self.context = context
        self.domain_id = domain_id
        self._nodes = []
        self._executors = []

    def make_node(self, name: str, **kwargs):
        import rclpy.node

        node = rclpy.node.Node(name, context=self.context, **kwargs)
        self._nodes.append(node)
        return node

    def adopt(self, node):
        """Destroy ``node`` (made elsewhere, e.g. a cartpend node class) with the others after the test."""
        self._nodes.append(node)
        return node

    def make_executor(self, *nodes):
        import rclpy.executors

        executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        for node in nodes:
            executor.add_node(node)
        self._executors.append(executor)
        return executor

    def spin_until(self, executor, predicate, **kwargs) -> bool:
        return spin_until(executor, predicate, **kwargs)

    def close(self) -> None:
        for executor in self._executors:
            executor.shutdown(timeout_sec=1.0)
        for node in self._nodes:
            node.destroy_node()
        self.context.try_shutdown()


@contextlib.contextmanager
def open_ros_context(discovery: str | None = None, domain_id: int | None = None):
    """An initialised rclpy Context on a domain id of its own (or ``domain_id``), as a ``RosTestContext``,
    shut down after.

    ``discovery`` (``"OFF"`` or ``"LOCALHOST"``) sets ``ROS_AUTOMATIC_DISCOVERY_RANGE`` for the
    context's initialisation only; ``None`` keeps the process's value (OFF, or LOCALHOST during a test
    with ``multiproc_env``).
    """
    import rclpy
    import rclpy.context

    if discovery not in (None, "OFF", "LOCALHOST"):
        raise ValueError(f"discovery must be None, 'OFF' or 'LOCALHOST', got {discovery!r}")
    before = os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    if domain_id is None:
        domain_id = next_domain_id()
    ctx = rclpy.context.Context()
    if discovery is not None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery
    try:
        rclpy.init(context=ctx, domain_id=domain_id)
    finally:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = before
    rtc = RosTestContext(ctx, domain_id)
    try:
        yield rtc
    finally:
        rtc.close()
