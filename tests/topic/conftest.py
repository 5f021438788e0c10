"""tests/topic: the nodes over real topics: in this process (executors, discovery OFF) and as installed
executables in subprocesses (``multiproc_env``: LOCALHOST on a reserved domain; see ``_support.isolation``).

Every test of this folder is marked ``ros`` (``pytest -m "not ros"`` leaves them out).  Helpers:
``_support.ros`` (contexts, a bounded ``spin_until``) and ``_support.topic`` (the lab preset, parameter
overrides, executables, a wall-time ``spin_until``).

Fixtures
--------
ros_context
    A fresh, initialised ``rclpy.context.Context`` (discovery OFF) on a domain id of its own, as a
    ``_support.ros.RosTestContext``: nodes and executors created with ``make_node`` / ``make_executor`` are
    destroyed after the test.
multiproc_env
    A ``dict`` environment for the ROS subprocesses of one test (below).
probe_context
    An rclpy context of this process in the domain of ``multiproc_env``, LOCALHOST discovery.
"""
from __future__ import annotations

import os

import pytest

from _support import isolation, mark_folder
from _support.ros import open_ros_context


def pytest_collection_modifyitems(config, items):
    mark_folder(items, __file__, "ros")


@pytest.fixture
def ros_context():
    """A fresh rclpy Context (discovery OFF) on its own domain id, shut down cleanly after the test."""
    with open_ros_context(discovery="OFF") as rtc:
        yield rtc


@pytest.fixture
def multiproc_env(monkeypatch) -> dict:
    """Environment (a ``dict``) for the ROS subprocesses of one test.

    A copy of ``os.environ`` with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (processes on this machine
    find each other, nothing leaves loopback), a ``ROS_DOMAIN_ID`` reserved for this test (locked against
    other test runs, empty of other nodes when reserved, never 0) and the session's ``CARTPEND_CACHE_DIR``.
    For the test's duration this process too runs with LOCALHOST (a probe context it initialises finds the
    subprocesses) and ``ROS_DOMAIN_ID`` set to the reserved id.
    All processes started with it share the domain; use ``isolation.next_domain_id(check_graph=True)``
    for another.
    """
    domain = str(isolation.next_domain_id(check_graph=True))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    env = dict(os.environ)
    env.pop("ROS_STATIC_PEERS", None)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = domain
    env["PYTHONUNBUFFERED"] = "1"
    env["CARTPEND_CACHE_DIR"] = isolation.CACHE_DIR
    return env


@pytest.fixture
def probe_context(multiproc_env):
    """An rclpy context of this process in the ROS domain of ``multiproc_env``, with LOCALHOST discovery
    (for a probe node that talks to the processes the test starts)."""
    import rclpy
    import rclpy.context

    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"   # set by multiproc_env for the test
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(multiproc_env["ROS_DOMAIN_ID"]))
    yield ctx
    ctx.try_shutdown()
