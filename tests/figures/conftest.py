"""tests/figures: the cheap figures of record (cartpend_bringup.figures.CHEAP) computed again and held
against bench/results/figures.json: a figure that drifts beyond its tolerance fails here.

Every test of this folder is marked ``figures`` (``pytest -m figures`` runs only these). The slow
figures (200-run Monte Carlo, realtime over DDS, the soak) stay in bench/.
"""
from __future__ import annotations

from _support import mark_folder


def pytest_collection_modifyitems(config, items):
    mark_folder(items, __file__, "figures")
