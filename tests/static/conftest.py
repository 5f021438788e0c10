"""tests/static: checks of the repository itself (packaging, the shell environment, lint), without running
the code under test.

Every test of this folder is marked ``static`` (``pytest -m static``).

Fixture
-------
repo_root
    The repository's root directory (a ``pathlib.Path``).
"""
from __future__ import annotations

import pathlib

import pytest

from _support import mark_folder

ROOT = pathlib.Path(__file__).resolve().parents[2]


def pytest_collection_modifyitems(config, items):
    mark_folder(items, __file__, "static")


@pytest.fixture(scope="session")
def repo_root() -> pathlib.Path:
    return ROOT
