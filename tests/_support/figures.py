"""The results file of the figures of record (bench/results/figures.json), for the tests that hold them."""
from __future__ import annotations

import json
import pathlib

RESULTS_FILE = pathlib.Path(__file__).resolve().parents[2] / "bench" / "results" / "figures.json"

#: figures held by tests/topic/test_system.py rather than computed again by tests/figures
HELD_BY_TOPIC_TESTS = ("trajopt_swingup.nominal_swingup_s", "nmpc.nominal_swingup_s",
                       "nmpc_rti.nominal_swingup_s")


def record(key: str) -> dict:
    """The entry of ``key`` in the results file (a clear failure if there is none)."""
    figures = json.loads(RESULTS_FILE.read_text())["figures"]
    if key not in figures:
        raise AssertionError(f"{key}: not in {RESULTS_FILE.name}; python bench/figures.py {key}")
    return figures[key]
