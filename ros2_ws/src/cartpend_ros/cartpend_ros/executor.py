"""The executor a cartpend node spins: rclpy's EventsExecutor unless the environment asks for the other.

``CARTPEND_EXECUTOR`` chooses: ``events`` (the default) or ``single`` (``single_threaded`` and
``singlethreaded`` too), case and blanks ignored.  docs/simulator.md has the measurements behind the
default: 6-10x the lockstep throughput of the SingleThreadedExecutor, the same real-time factor.
"""
from __future__ import annotations

import os

import rclpy.executors

__all__ = ["EXECUTOR_ENV", "make_executor"]

EXECUTOR_ENV = "CARTPEND_EXECUTOR"


def make_executor(context=None):
    """A new executor on ``context`` (None: rclpy's default context), of the kind ``CARTPEND_EXECUTOR``
    names.

    Raises
    ------
    ValueError
        For a value of ``CARTPEND_EXECUTOR`` other than ``events`` or ``single``.
    """
    choice = os.environ.get(EXECUTOR_ENV, "events").strip().lower()
    if choice in ("single", "single_threaded", "singlethreaded"):
        return rclpy.executors.SingleThreadedExecutor(context=context)
    if choice != "events":
        raise ValueError(f"{EXECUTOR_ENV} must be events or single, got {choice!r}")
    from rclpy.experimental import EventsExecutor   # here: the experimental module is loaded only when used

    return EventsExecutor(context=context)
