"""`cartpend demo` honours a ROS domain the user chose (issue 12, item 10: it ignored an exported
ROS_DOMAIN_ID and picked its own, so nobody could watch the demo from another terminal)."""
from __future__ import annotations

import os

import pytest


@pytest.mark.parametrize("flag, env_value, expected", [
    (None, "0", 0),            # a user's system in the default domain: the demo joins it, as asked
    (None, "42", 42),
    (None, " 7 ", 7),
    (5, "42", 5),              # --domain-id wins over the environment
    (0, None, 0),
])
def test_an_explicit_domain_is_used(flag, env_value, expected):
    from cartpend_bringup.demo import demo_domain_id

    assert demo_domain_id(flag, env_value) == expected


@pytest.mark.parametrize("env_value", [None, "", "abc", "-1", "233", "1e3"])
def test_without_a_valid_exported_domain_the_demo_picks_its_own_above_the_tests_range(env_value):
    from cartpend_bringup.demo import demo_domain_id

    assert demo_domain_id(None, env_value) == 101 + os.getpid() % 100
