"""Helpers shared by the topic tests: ROS contexts, parameter overrides, spinning, installed executables.

Imported by the test modules of this directory (``from _helpers import ...``; pytest puts the directory
on sys.path).  Fixtures defined here are registered in a test module by importing them into it.
"""
from __future__ import annotations

import time

import pytest


@pytest.fixture(name="ros_context")
def ros_context_discovery_off():
    """conftest's ``ros_context`` with discovery OFF stated explicitly (also conftest's default now): the
    nodes of this process talk to each other and to nobody else, so no other process, whatever its domain,
    can join the loop.  Importing it into a test module replaces conftest's ``ros_context`` there.
    """
    from conftest import open_ros_context

    with open_ros_context(discovery="OFF") as rtc:
        yield rtc


@pytest.fixture
def probe_context(multiproc_env):
    """An rclpy context of this process in the ROS domain of ``multiproc_env``, with LOCALHOST discovery
    (for a probe node that talks to the processes the test starts)."""
    import os

    import rclpy
    import rclpy.context

    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"   # set by multiproc_env for the test
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(multiproc_env["ROS_DOMAIN_ID"]))
    yield ctx
    ctx.try_shutdown()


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
    wall time have passed; returns ``predicate()``."""
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        executor.spin_once(timeout_sec=step)
    return predicate()


def executable(package: str, name: str) -> str:
    """Path of the installed executable ``name`` of ``package`` (asserts that it is installed)."""
    from cartpend_bringup.cli import _node_executable
    path = _node_executable(package, name)
    assert path, f"{name} of {package} is not installed"
    return path
