"""tests/multiproc: tests that start several processes of their own (a Dask scheduler and workers), each
stopped in the test's ``finally`` by its own pid.

Every test of this folder is marked ``multiproc`` (``pytest -m "not multiproc"`` leaves them out).
"""
from __future__ import annotations

from _support import mark_folder


def pytest_collection_modifyitems(config, items):
    mark_folder(items, __file__, "multiproc")
