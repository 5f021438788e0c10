"""When the simulator steps and publishes, without ROS: the clock arithmetic (cartpend_sim.pacing) and the
scheduling modes (cartpend_sim.scheduling), on made-up clocks.

References: the real-time schedule against floor(t * rate) and the definition of ``due``; the lockstep
pacer against its bound (at most max_realtime_factor x (T + slack) + one period of sim time in any wall
interval T); the modes against the protocol of docs/simulator.md, step by step.  Nothing here sleeps or
reads a wall clock.
"""
from __future__ import annotations

import numpy as np
import pytest

from cartpend_sim.pacing import LockstepPacer, RealtimeSchedule, sleep_until_ns

MS = 1_000_000  # ns


# ------------------------------------------------------------------------------------------------ real time
def test_realtime_schedule_owes_floor_t_rate_steps_without_drift():
    s = RealtimeSchedule(1000.0, max_catchup=100)
    s.start(5_000)
    assert s.owed(5_000) == 0 and s.owed(5_000 + 999_999) == 0 and s.owed(5_000 + MS) == 1
    rng = np.random.default_rng(0)
    t, taken = 5_000, 0
    for _ in range(20000):                          # jittery ticks around 1 ms
        t += int(rng.uniform(0.2, 1.8) * MS)
        n = s.owed(t)
        s.took(n)
        taken += n
    assert taken == (t - 5_000) // MS and s.slipped == 0
    n = s.owed(t + 1_000 * MS)                      # a one-second stall
    assert n == 100 and s.slipped == 900
    s.took(n)
    assert s.owed(t + 1_000 * MS) == 0 and s.owed(t + 1_001 * MS) == 1
    q = RealtimeSchedule(1000.0, max_catchup=8, quantum=4)   # slips drop whole control periods
    q.start(0)
    q.took(q.owed(3 * MS))
    assert q.owed(50 * MS + 1) == 7 and q.slipped == 40      # 47 owed: 40 dropped, 7 (<= 8) caught up
    with pytest.raises(ValueError, match="quantum"):
        RealtimeSchedule(1000.0, max_catchup=10, quantum=4)


def test_realtime_schedule_deadline_is_the_first_instant_the_steps_are_due():
    for rate, t0 in ((1000.0, 5_000), (300.0, 7), (2.0 / 3.0 * 1000, 123_456_789)):   # 300 Hz, 666.67 Hz: no whole ns
        s = RealtimeSchedule(rate, max_catchup=64, quantum=2)
        s.start(t0)
        s.took(5)
        for n in (1, 2, 7):
            t = s.deadline_ns(n)
            assert s.due(t) == 5 + n and s.due(t - 1) < 5 + n        # independent check: the definition of due()
            assert abs((t - t0) - (5 + n) * 1e9 / rate) <= 1.0       # and the anchor + (taken + n) / rate
    assert s.next_due_ns() == s.deadline_ns(1)


class _FakeClock:
    """A monotonic clock (ns) that a sleep moves forward; each call of the clock itself costs 1 us."""

    def __init__(self, t0, oversleep_ns=0):
        self.t, self.oversleep, self.sleeps = t0, oversleep_ns, []

    def clock(self):
        self.t += 1_000
        return self.t

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.t += round(seconds * 1e9) + (self.oversleep if seconds > 0 else 0)


@pytest.mark.parametrize("oversleep_us", [0, 150, 400])
def test_sleep_until_sleeps_coarsely_then_yields_and_never_returns_early(oversleep_us):
    c = _FakeClock(1_000_000, oversleep_ns=oversleep_us * 1_000)
    deadline = 1_000_000 + 2_000_000
    late = sleep_until_ns(deadline, spin_ns=200_000, clock=c.clock, sleep=c.sleep)
    assert late >= 0 and late == c.t - deadline
    assert c.sleeps[0] == pytest.approx((2_000_000 - 200_000 - 1_000) * 1e-9)   # to 200 us before the deadline
    assert all(s == 0 for s in c.sleeps[1:])                                   # then only yields
    if oversleep_us <= 200:
        assert late <= 1_000 and len(c.sleeps) > 1          # woken early enough: the yield loop hits the deadline
    else:
        # woken late: returns at once (+1 us: the clock call)
        assert late == (oversleep_us - 200 + 1) * 1_000 and len(c.sleeps) == 1
    c = _FakeClock(5_000_000)
    assert sleep_until_ns(4_000_000, clock=c.clock, sleep=c.sleep) == 1_001_000 and c.sleeps == []  # past: no sleep


# ------------------------------------------------------------------------------------------------ lockstep pacing
def _paced_run(pacer, answer_ns, periods, latency_ns=50_000):
    """A lockstep loop: the controller needs ``answer_ns(k)`` of wall time to answer state k, the pacer holds
    the next period back; waking up costs ``latency_ns``.  Returns the wall instants of the periods."""
    now, taken = 0, []
    for k in range(periods):
        now += answer_ns(k)
        wait = pacer.wait_ns(now)
        if wait:
            now += wait + latency_ns
        pacer.took(now)
        taken.append(now)
    return np.array(taken)


def _max_sim_advance_over(taken, window_ns, period_ns):
    """Largest simulated time (ns) advanced within any wall window of ``window_ns``."""
    ends = np.searchsorted(taken, taken + window_ns, side="right")
    return int((ends - np.arange(len(taken))).max()) * period_ns


@pytest.mark.parametrize("rtf", [1.0, 0.5, 3.0])
def test_lockstep_pacer_never_runs_faster_than_max_realtime_factor(rtf):
    period = 2 * MS
    pacer = LockstepPacer(rtf, period, slack_ns=20 * MS)
    taken = _paced_run(pacer, lambda k: 100_000, 5000)        # a fast controller: 0.1 ms per answer
    wall = taken[-1] - taken[0]
    assert (len(taken) - 1) * period / wall == pytest.approx(rtf, rel=0.01)   # the bound, without drift
    for window in (10 * MS, 100 * MS, 1000 * MS):
        assert _max_sim_advance_over(taken, window, period) <= rtf * (window + 20 * MS) + period


def test_lockstep_pacer_on_a_slow_machine_drops_below_one_then_does_not_race_to_catch_up():
    period = 2 * MS
    pacer = LockstepPacer(1.0, period, slack_ns=20 * MS)
    slow = lambda k: 5 * MS if k < 1000 else 100_000          # 5 ms per answer, then fast again  # noqa: E731
    taken = _paced_run(pacer, slow, 3000)
    first = taken[999] - taken[0]
    assert 999 * period / first == pytest.approx(0.4, rel=0.01)   # slower than real time: rtf = 2 / 5
    after = taken[1000:]
    # back to fast answers: at most the slack (20 ms) is made up, then real time again
    assert _max_sim_advance_over(after, 100 * MS, period) <= 100 * MS + 20 * MS + period
    assert (len(after) - 1) * period / (after[-1] - after[0]) == pytest.approx(1.0, rel=0.02)


def test_lockstep_pacer_rejects_meaningless_settings():
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="max_realtime_factor must be (finite|> 0)"):
            LockstepPacer(bad, 2 * MS)
    p = LockstepPacer(1.0, 2 * MS)
    assert p.wait_ns(123) == 0            # nothing taken yet: the first period may go at once
    p.took(1000)
    assert p.wait_ns(1000) == 2 * MS and p.wait_ns(1000 + 2 * MS) == 0
