"""The figures of record, computed again (deterministic, offline) and compared with the results file.

The nominal swing-up times of trajopt_swingup, nmpc and nmpc_rti are held by the topic tests
(tests/topic/test_system.py: the lockstep loop over topics is the library's loop, state for state),
so they are not computed a second time here.
"""
from __future__ import annotations

import pytest

from cartpend_bringup.figures import CHEAP, MC_CAMPAIGN

from _support.figures import HELD_BY_TOPIC_TESTS, record

pytestmark = pytest.mark.timeout(900)


@pytest.mark.parametrize("key", sorted(k for k in CHEAP if k not in HELD_BY_TOPIC_TESTS))
def test_figure_is_its_record(key):
    fig, rec = CHEAP[key], record(key)
    value = fig.compute()
    if fig.tolerance == 0.0:
        assert value == rec["value"], (f"{key}: {value} {fig.unit}, recorded {rec['value']} {rec['unit']} "
                                       f"({rec['command']})")
    else:
        assert abs(value - rec["value"]) <= fig.tolerance, (
            f"{key}: {value:.6g} {fig.unit}, recorded {rec['value']:.6g}, allowed drift {fig.tolerance:g}")
    if fig.limit is not None:
        assert value <= fig.limit, f"{key}: {value:.6g} {fig.unit} is above its limit {fig.limit:g}"


def test_every_cheap_figure_has_a_complete_record():
    for key, fig in CHEAP.items():
        rec = record(key)
        assert rec["unit"] == fig.unit and rec["command"] == fig.command
        assert {"value", "date", "load", "commit", "machine"} <= set(rec)


def test_the_monte_carlo_has_40_draws_from_hanging_at_rest():
    assert MC_CAMPAIGN["runs"] == 40 and MC_CAMPAIGN["initial"] == "hanging"
    for key in CHEAP:
        if key.endswith(".mc40_successes"):
            assert 0 <= record(key)["value"] <= 40
