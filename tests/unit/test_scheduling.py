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

from cartpend_bringup.presets import load_preset
from cartpend_sim.config import ConfigError, SimConfig
from cartpend_sim.pacing import LockstepPacer, RealtimeSchedule, sleep_until_ns
from cartpend_sim.scheduling import (MAX_STEP_PERIODS, MAX_STEP_PHYSICS, PACER_SLACK_NS, Lockstep, PacedLockstep,
                                     Realtime, make_mode)
from cartpend_sim.sim_core import CommandResult, SimCore

LAB = load_preset("lab")[0]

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


# ------------------------------------------------------------------------------------------------ the modes
class Clock:
    """A made-up clock, integer ns; the test moves it."""

    def __init__(self, t0: int = 0):
        self.t = int(t0)

    def __call__(self) -> int:
        return self.t

    def advance(self, ns: int) -> None:
        self.t += int(ns)


class Node:
    """The Outputs of a mode, recorded: what a mode asked the node to do, in order."""

    def __init__(self, core):
        self.core, self.mode = core, None
        self.states, self.events, self.logs = [], [], []
        self.subscribers, self.free_run = 0, False

    def publish_state(self, repeat=False):
        if self.core.halted:
            return False
        self.states.append((self.mode.stamp_ns(), self.core.time_ns, repeat, self.core.applied_force))
        return True

    def publish_diagnostics(self):
        self.events.append("diagnostics")

    def report_halt(self):
        self.events.append("halt")

    def log(self, level, text):
        self.logs.append((level, text))

    def subscriber_count(self):
        return self.subscribers

    def set_free_run(self, on):
        self.free_run = on
        self.events.append(("free_run", on))

    def wake_pacer(self):
        self.events.append("wake")

    def stamps(self):
        return [s[0] for s in self.states]


def rig(ros_t0=1_700_000_000 * 10**9, **cfg):
    """A core, its mode, the recording node, the monotonic and the ROS clock (lab rig, 1 kHz / 500 Hz)."""
    cfg = dict(dict(physics_rate=1000.0, publish_rate=500.0, command_timeout=0.1), **cfg)
    core = SimCore(LAB, SimConfig(**cfg))
    node, mono, ros = Node(core), Clock(5 * MS), Clock(ros_t0)
    mode = make_mode(core, node, clock=mono, ros_clock=ros)
    node.mode = mode
    return core, mode, node, mono, ros


def advance(mono, ros, ns):
    mono.advance(ns)
    ros.advance(ns)


def test_make_mode_chooses_what_the_config_names_and_the_drivers_it_needs():
    _, mode, *_ = rig()
    assert type(mode) is Realtime and mode.uses_thread and mode.timer_period_s is None and mode.priority() == 0
    _, mode, *_ = rig(realtime_scheduler="timer", realtime_priority=20)
    assert type(mode) is Realtime and not mode.uses_thread and mode.timer_period_s == 1e-3 and mode.priority() == 20
    _, mode, *_ = rig(mode="lockstep", realtime_priority=20)
    assert type(mode) is Lockstep and not mode.uses_thread and mode.timer_period_s is None and mode.priority() == 0
    assert mode.watchdog_period_s == 0.025 and mode.free_run_period_s == 2e-3
    _, mode, *_ = rig(mode="lockstep", max_realtime_factor=0.5)
    assert type(mode) is PacedLockstep and mode.uses_thread and mode.free_run_period_s == 4e-3


# ------------------------------------------------------------------------------------------------ realtime
def test_realtime_takes_the_steps_owed_and_publishes_whole_periods_stamped_by_ros_time():
    core, mode, node, mono, ros = rig()
    t0 = ros()
    mode.start()
    assert node.stamps() == [t0]                       # the state at sim time 0, at the ROS time of the start
    assert mode.wake_ns() == mono() + 2 * MS           # the thread sleeps to the next control period
    advance(mono, ros, 1 * MS)
    mode.tick()
    assert core.total_steps == 1 and len(node.states) == 1          # half a period: stepped, not published
    advance(mono, ros, 6 * MS + 500_000)                            # a late tick catches up: 6 more steps
    mode.wake()
    assert core.total_steps == 7 and node.stamps() == [t0, t0 + 2 * MS, t0 + 4 * MS, t0 + 6 * MS]
    assert mode.wake_ns() == mono() - 500_000 + 1 * MS              # period 4 is due at the anchor + 8 ms
    assert mode.schedule.slipped == 0


def test_realtime_slip_drops_whole_periods_and_the_stamps_jump_with_the_clock():
    core, mode, node, mono, ros = rig(max_catchup=0.01)             # at most 5 periods caught up at once
    t0 = ros()
    mode.start()
    core.apply_command(1.0, stamp_ns=0)                             # an answered state: gaps tracked from it
    advance(mono, ros, 1000 * MS)                                   # a stall of 1 s
    mode.tick()
    assert mode.schedule.slipped == 990 and core.total_steps == 10 and len(node.states) == 6
    assert node.stamps()[-1] == t0 + 1000 * MS                       # 10 ms of sim time, stamped at ROS time
    assert mode.stamp_offset_ns == t0 + 990 * MS
    values = []
    assert mode.timing(values) == ("warn", "fell behind real time: 990 physics steps dropped (the machine could "
                                           "not keep up)")
    assert values == [("slipped_steps", 990)] and mode.timing([]) == ("ok", "on time")
    # answers to states stamped before the jump are no gap: the answered sequence starts afresh
    assert mode.command(2.0, mode.stamp_ns()) == CommandResult.ACCEPTED and core.counters.missed == 0


def test_realtime_pause_reset_and_resume_move_the_stamps_forward_never_back():
    core, mode, node, mono, ros = rig()
    t0 = ros()
    mode.start()
    advance(mono, ros, 4 * MS)
    mode.tick()
    assert mode.pause(True) == "paused at t = 0.004 s" and mode.pause(True) == "already paused"
    assert mode.wake_ns() is None
    advance(mono, ros, 100 * MS)
    mode.tick()
    assert core.total_steps == 4                                    # paused: nothing advances
    assert mode.pause(False) == "resumed at t = 0.004 s" and mode.pause(False) == "already running"
    assert mode.stamp_ns() == ros() and mode.stamp_offset_ns == t0 + 100 * MS   # re-anchored at the ROS time
    advance(mono, ros, 2 * MS)
    mode.tick()
    assert node.stamps()[-1] == t0 + 106 * MS and core.total_steps == 6
    ros.advance(-50 * MS)                                           # the ROS clock steps back
    assert mode.reset(None).startswith("reset to [0. 0. 0. 0. 0. 0.] at t = 0.006 s")
    assert mode.stamp_ns() == t0 + 106 * MS                         # stamps never run backwards
    assert ("info", mode.reset(None)) == node.logs[-1]


def test_realtime_reports_a_watchdog_trip_at_once_and_commands_keep_their_ros_stamps():
    core, mode, node, mono, ros = rig(command_timeout=0.01)
    mode.start()
    advance(mono, ros, 2 * MS)
    mode.tick()
    assert mode.command(3.0, mode.stamp_ns()) == CommandResult.ACCEPTED and node.events == []
    assert core.counters.off_grid == 0                              # the ROS stamp named a published state
    advance(mono, ros, 2 * MS)
    mode.tick()
    assert node.events == ["diagnostics"] and mode.summary(1.0) == "running"   # waiting -> ok: reported
    advance(mono, ros, 10 * MS)
    mode.tick()
    assert core.watchdog_tripped and node.events == ["diagnostics"] * 2
    assert mode.summary(1.0) == "running; watchdog tripped (force 0)" and core.applied_force == 0.0
    assert mode.command(1.0, 12_345) == CommandResult.ACCEPTED and core.counters.off_grid == 1   # any stamp


def test_realtime_step_may_go_as_far_as_the_time_paused():
    core, mode, node, mono, ros = rig()
    mode.start()
    assert mode.step(1) == (False, "simulator/step works while paused: call simulator/pause with data: true first")
    mode.pause(True)
    ok, message = mode.step(1)
    assert not ok and message.startswith("realtime stamps follow ROS time: 0 control period(s) can be stepped now")
    advance(mono, ros, 7 * MS)
    assert mode.step(3) == (True, "advanced 3 control period(s) of 0.002 s to t = 0.006 s")
    assert node.stamps()[-1] == ros() - 1 * MS and not mode.step(1)[0]
    assert mode.max_step_request() == min(MAX_STEP_PERIODS, MAX_STEP_PHYSICS // 2)
    assert mode.step(0)[1].startswith(f"steps must be 1..{MAX_STEP_PERIODS} control periods per call")


# ------------------------------------------------------------------------------------------------ lockstep
def test_lockstep_waits_for_the_answer_stamped_with_the_latest_state():
    core, mode, node, mono, _ = rig(mode="lockstep")
    node.subscribers = 1
    mode.start()
    assert node.states == [(0, 0, False, 0.0)] and mode.summary(1.0) == "waiting for the force_command stamped t = 0 s"
    assert mode.command(1.0, 2 * MS) == CommandResult.STALE and core.time_ns == 0
    assert mode.command(4.0, 0) == CommandResult.ACCEPTED
    assert node.stamps() == [0, 2 * MS] and node.states[-1][3] == 4.0       # one period with its answer
    assert mode.command(4.0, 0) == CommandResult.DUPLICATE and core.time_ns == 2 * MS
    mono.advance(10_000 * MS)                                       # as long as it takes: no watchdog before
    assert mode.command(5.0, 2 * MS) == CommandResult.ACCEPTED and node.stamps()[-1] == 4 * MS   # a late answer


def test_lockstep_repeats_the_waiting_state_for_a_new_reader_and_every_second_until_armed():
    core, mode, node, mono, _ = rig(mode="lockstep")
    mode.start()
    mode.watchdog_tick()
    assert len(node.states) == 1                                     # nobody reads: nothing repeated
    node.subscribers = 1
    mode.watchdog_tick()
    assert node.states[-1] == (0, 0, True, 0.0)                      # a new reader: the same state again
    mono.advance(900 * MS)
    mode.watchdog_tick()
    assert len(node.states) == 2
    mono.advance(200 * MS)
    mode.watchdog_tick()
    assert len(node.states) == 3 and not core.watchdog_tripped and not mode.free_running


def test_lockstep_watchdog_free_runs_with_zero_force_until_an_answer_returns():
    core, mode, node, mono, _ = rig(mode="lockstep", command_timeout=0.05)
    mode.start()
    mode.command(6.0, 0)                                             # armed: a controller has answered
    mono.advance(50 * MS)
    mode.watchdog_tick()
    assert not mode.free_running                                     # not longer than command_timeout yet
    mono.advance(1)
    mode.watchdog_tick()
    assert mode.free_running and core.watchdog_tripped and node.free_run
    assert node.events == ["diagnostics", ("free_run", True)] and node.logs[-1][0] == "warn"
    assert node.stamps() == [0, 2 * MS, 4 * MS] and node.states[-1][3] == 0.0    # a period with zero force
    assert "free-running with zero force" in mode.watchdog_tripped_message() and core.counters.missed == 1
    mode.free_run_tick()
    assert node.stamps()[-1] == 6 * MS and mode.summary(1.0).startswith("free-running")
    assert mode.command(1.0, 6 * MS) == CommandResult.ACCEPTED       # the answer to the latest state
    assert not mode.free_running and not node.free_run and node.logs[-1] == (
        "info", "watchdog: commands answer again at t = 0.006 s; lockstep resumed")
    assert node.stamps()[-1] == 8 * MS and node.states[-1][3] == 1.0 and core.watchdog == "ok"
    mode.free_run_tick()
    assert node.stamps()[-1] == 8 * MS                               # the free run is over


def test_lockstep_a_stale_answer_or_a_pause_ends_the_free_run_and_a_resume_restarts_the_wait():
    core, mode, node, mono, _ = rig(mode="lockstep", command_timeout=0.05)
    mode.start()
    mode.command(6.0, 0)
    mono.advance(51 * MS)
    mode.watchdog_tick()
    assert mode.free_running
    assert mode.command(1.0, 2 * MS) == CommandResult.STALE and not mode.free_running   # back, slower than the run
    mono.advance(51 * MS)
    mode.watchdog_tick()
    assert mode.free_running
    mode.pause(True)
    assert not mode.free_running and mode.command(2.0, core.time_ns) == CommandResult.ACCEPTED
    n = len(node.states)
    mono.advance(10_000 * MS)
    mode.watchdog_tick()
    assert len(node.states) == n                                     # paused: the watchdog does not count
    mode.pause(False)                                                # answered while paused: advances at once
    assert len(node.states) == n + 1
    mono.advance(50 * MS)
    mode.watchdog_tick()
    assert not mode.free_running                                     # the wait counts from the resume
    mono.advance(1 * MS)
    mode.watchdog_tick()
    assert mode.free_running


def test_lockstep_reset_publishes_the_reset_state_with_the_next_stamp_and_steps_freely_while_paused():
    core, mode, node, mono, _ = rig(mode="lockstep")
    mode.start()
    mode.command(1.0, 0)
    message = mode.reset([0.1, 0, 0, 0, 0, 0])
    assert message == "reset to [0.1 0.  0.  0.  0.  0. ] at t = 0.004 s" and node.stamps() == [0, 2 * MS, 4 * MS]
    assert mode.command(1.0, 2 * MS) == CommandResult.DUPLICATE       # a late answer to the replaced state
    with pytest.raises(ConfigError, match="beyond the end stops"):
        mode.reset([0.7, 0, 0, 0, 0, 0])
    assert node.stamps()[-1] == 4 * MS
    mode.pause(True)
    assert mode.step(MAX_STEP_PERIODS) == (True, "advanced 2000 control period(s) of 0.002 s to t = 4.004 s")
    assert len(node.states) == 3 + MAX_STEP_PERIODS and core.counters.missed == 0     # nobody was to answer


def test_a_halt_ends_the_free_run_and_is_reported_once():
    core, mode, node, mono, _ = rig(mode="lockstep", command_timeout=0.05)
    mode.start()
    mode.command(1.0, 0)
    mode.reset([0.0, 0.0, 0.0, 0.0, 1e200, 0.0])                     # q2' squared overflows at the next step
    mode.command(1.0, core.time_ns)
    assert core.halted and node.events == ["halt"] and not mode.free_running
    n = len(node.states)
    mono.advance(1000 * MS)
    mode.watchdog_tick()
    mode.pause(True)
    ok, message = mode.step(1)
    assert not ok and message.startswith("halted: the state became non-finite") and len(node.states) == n


# ------------------------------------------------------------------------------------------------ paced lockstep
def test_paced_lockstep_takes_an_early_answer_at_its_instant_never_faster_than_the_bound():
    core, mode, node, mono, _ = rig(mode="lockstep", max_realtime_factor=0.5)   # 2 ms of sim per 4 ms of wall
    mode.start()
    assert mode.wake_ns() is None
    mode.command(1.0, 0)                                             # the first period may go at once
    assert node.stamps() == [0, 2 * MS] and "wake" not in node.events
    mono.advance(1 * MS)
    mode.command(1.0, 2 * MS)                                        # early: the pacing thread takes it
    assert node.events == ["wake"] and node.stamps()[-1] == 2 * MS
    assert mode.wake_ns() == mono() + 3 * MS
    assert mode.summary(0.5) == "stepping, paced to at most 0.5 x wall time (real-time factor 0.5)"
    mono.advance(3 * MS)
    mode.wake()
    assert node.stamps()[-1] == 4 * MS and mode.wake_ns() is None
    assert mode.summary(0.5) == "waiting for the force_command stamped t = 0.004 s"
    values = []
    assert mode.timing(values) == ("ok", "lockstep: sim time advances with the controller's answers, at most 0.5 x "
                                         "wall time") and values == [("max_realtime_factor", 0.5)]


def test_paced_lockstep_wake_after_a_reset_or_a_pause_does_nothing():
    core, mode, node, mono, _ = rig(mode="lockstep", max_realtime_factor=1.0)
    mode.start()
    mode.command(1.0, 0)
    mode.command(1.0, 2 * MS)                                        # early: waits for its instant
    assert mode.wake_ns() is not None
    mode.pause(True)
    assert mode.wake_ns() is None
    mono.advance(5 * MS)
    mode.wake()
    assert node.stamps()[-1] == 2 * MS
    mode.pause(False)                                                # due by now: advances at once
    assert node.stamps()[-1] == 4 * MS


def test_paced_lockstep_with_a_fast_controller_runs_at_the_bound_through_the_pacing_thread():
    core, mode, node, mono, _ = rig(mode="lockstep", max_realtime_factor=1.0)
    mode.start()
    start = mono()
    for _ in range(1000):
        mono.advance(100_000)                          # the controller answers in 0.1 ms
        mode.command(0.0, core.time_ns)
        due = mode.wake_ns()
        if due is not None:                            # the thread sleeps to the instant, wakes 50 us late
            mono.t = max(mono.t, due) + 50_000
            mode.wake()
    wall, sim = mono() - start, core.time_ns
    assert sim <= wall + PACER_SLACK_NS + 2 * MS and sim / wall == pytest.approx(1.0, rel=0.01)
    assert len(node.states) == 1001 and core.counters.missed == 0
