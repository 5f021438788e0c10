"""Helpers of the topic tests (tests/topic): the ``lab`` preset, rclpy parameter overrides, a
wall-time-bounded ``spin_until``, installed executables.

rclpy and the workspace packages are imported inside the functions.
"""
from __future__ import annotations

import time


def lab_flat() -> dict:
    """Every parameter of the ``lab`` preset (config/lab.yaml), flat with dotted names."""
    from cartpend_bringup.presets import load_preset

    return load_preset("lab")[1]


def parameter_overrides(flat: dict) -> list:
    """rclpy Parameters for a flat dict (lists become lists of floats, as ROS double arrays)."""
    from rclpy.parameter import Parameter

    return [Parameter(k, value=[float(a) for a in v] if isinstance(v, (list, tuple)) else v)
            for k, v in flat.items()]


def spin_until(executor, predicate, timeout, step=0.05):
    """Spin ``executor`` (``spin_once`` waits up to ``step`` s) until ``predicate()`` or ``timeout`` s of
    wall time have passed; returns ``predicate()``.  (Unlike :func:`_support.ros.spin_until`, not bounded
    in iterations: for long waits on fast streams.)"""
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        executor.spin_once(timeout_sec=step)
    return predicate()


def executable(package: str, name: str) -> str:
    """Path of the installed executable ``name`` of ``package`` (asserts that it is installed)."""
    from cartpend_bringup.cli import node_executable
    path = node_executable(package, name)
    assert path, f"{name} of {package} is not installed"
    return path
