"""tests/unit: the ROS-free library (model, integrators, controllers, the command line's pure parts) against
independent references (``_support.reference_model``: the sympy Lagrangian; hand-counted swing-up times;
scipy's integrators; closed forms).  No test here starts a ROS context or a node.

Every test of this folder is marked ``unit`` (``pytest -m unit`` runs only these).
"""
from __future__ import annotations

from _support import mark_folder


def pytest_collection_modifyitems(config, items):
    mark_folder(items, __file__, "unit")
