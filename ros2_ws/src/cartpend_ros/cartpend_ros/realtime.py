"""Realtime scheduling of a node's threads (Linux): SCHED_FIFO and the kernel's timer slack.

A node with ``realtime_priority`` > 0 puts its threads on SCHED_FIFO at that priority: the one that
spins the executor and the middleware's receive threads (:func:`prioritise_node_threads`, after the
executor exists), and a pacing thread of its own (:func:`prioritise_this_thread`, from that thread).  It needs
the permission (``ulimit -r``, or root); where the OS refuses, the node runs with normal scheduling and
says so.  docs/realtime.md and docs/simulator.md have the measurements.
"""
from __future__ import annotations

import ctypes
import os
import threading

__all__ = ["fifo_all_threads", "fifo_this_thread", "prioritise_node_threads", "prioritise_this_thread",
           "set_timer_slack_ns"]

PR_SET_TIMERSLACK = 29     # prctl option, <linux/prctl.h>


def fifo_this_thread(priority: int) -> None:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread.  Raises OSError where the OS refuses it
    (AttributeError where the platform has no SCHED_FIFO)."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def fifo_all_threads(priority: int) -> None:
    """SCHED_FIFO at ``priority`` for every thread of this process that exists now (the spinning one and
    the middleware's receive threads), with SCHED_RESET_ON_FORK, so that threads started later run at
    normal priority.  Raises OSError where the OS refuses it."""
    param = os.sched_param(priority)
    os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, param)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, param)
        except ProcessLookupError:
            pass               # the thread ended meanwhile


def prioritise_node_threads(node, priority: int) -> bool:
    """:func:`fifo_all_threads` for a node's ``realtime_priority`` (0: nothing), logged by the node: an
    info line when granted, a warning (and normal scheduling) where the OS refuses it. True if granted."""
    if priority <= 0:
        return False
    try:
        fifo_all_threads(priority)
    except (OSError, AttributeError) as exc:
        node.get_logger().warn(f"realtime_priority {priority}: SCHED_FIFO not granted to every thread ({exc}); "
                               "running with normal scheduling")
        return False
    node.get_logger().info(f"the node's threads and the middleware's on SCHED_FIFO priority {priority}")
    return True


def prioritise_this_thread(node, priority: int) -> bool:
    """:func:`fifo_this_thread` for a node's ``realtime_priority`` (0: nothing), logged by the node: an info
    line naming the thread when granted, a warning (and normal scheduling) where the OS refuses it.  True if
    granted."""
    if priority <= 0:
        return False
    try:
        fifo_this_thread(priority)
    except (OSError, AttributeError) as exc:
        node.get_logger().warn(f"realtime_priority {priority}: SCHED_FIFO not granted ({exc}); running with "
                               "normal scheduling (allow it with 'ulimit -r' or run as root)")
        return False
    node.get_logger().info(f"{threading.current_thread().name} thread scheduled SCHED_FIFO at priority {priority}")
    return True


def set_timer_slack_ns(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread: how late the kernel may wake its sleeps, ns (the
    kernel's default is 50 us).  False where unavailable, which changes only the wake-up precision."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
