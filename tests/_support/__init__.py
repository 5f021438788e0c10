"""Support code of the cartpend test suite, importable in every test as ``_support`` (pytest.ini puts
``tests/`` on ``sys.path`` with ``pythonpath = tests``; no test file edits ``sys.path``).

Modules
-------
isolation
    The process environment of a test run (discovery OFF, a per-session cache directory) and the
    reserved ROS domain ids; imported first by ``tests/conftest.py``, before anything imports rclpy.
ros
    rclpy helpers: :func:`ros.open_ros_context`, :class:`ros.RosTestContext`, a bounded
    :func:`ros.spin_until`.
topic
    Helpers of the topic tests: the ``lab`` preset flat, rclpy parameter overrides, installed executables,
    a wall-time-bounded ``spin_until``.
reference_model
    The independent sympy model of the plant (the oracle of the model tests; docs/model.md).
controllers
    Controllers built through the registry (:func:`controllers.build`) and a swing-up that counts an
    NMPC's SQP steps.

The fixtures themselves live in the ``conftest.py`` of the folder that uses them (``tests/conftest.py``
for every folder, ``tests/topic/conftest.py`` for the ROS fixtures).
"""
from __future__ import annotations

import pathlib


def mark_folder(items, conftest_file: str, marker: str) -> None:
    """Give every collected test in the folder of ``conftest_file`` (a folder's ``conftest.py``, passed as
    ``__file__``) the marker ``marker``, so that ``pytest -m unit`` etc. select a folder's tests."""
    folder = pathlib.Path(conftest_file).resolve().parent
    for item in items:
        if folder in pathlib.Path(item.path).resolve().parents:
            item.add_marker(marker)
