"""Fixtures and settings of the whole cartpend test suite (every folder below inherits them).

Each folder has its own ``conftest.py`` with the fixtures only its tests use (``topic/conftest.py``: the
ROS contexts and ``multiproc_env``); code shared between folders is the ``_support`` package
(``tests/_support``, on ``sys.path`` through ``pythonpath = tests`` in pytest.ini).  Test files import
it (``from _support.ros import spin_until``) and never edit ``sys.path`` nor import a conftest.

Importing ``_support.isolation`` here, before any test module is collected, sets the process environment
of the run: ROS discovery OFF, a per-session ``CARTPEND_CACHE_DIR``, a reserved session ROS domain id
(see that module).

Fixture
-------
_release_test_domains (autouse)
    Releases, after each test, the ROS domain ids it reserved with ``isolation.next_domain_id``.
"""
from __future__ import annotations

import pytest

from _support import isolation  # first: the environment is set before anything imports rclpy


@pytest.fixture(autouse=True)
def _release_test_domains():
    yield
    isolation.release_test_domains()

