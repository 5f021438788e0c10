"""When the simulator steps and publishes: its scheduling modes, without ROS.

A mode owns every decision of the ``simulator`` node that depends on time and on the mode: when to step
the core, when to publish a state and with which stamp, when the lockstep watchdog trips and how the
simulation then free-runs, the pacing of ``max_realtime_factor``, the stamps after a slip, and what a
command, a reset, a pause and a ``simulator/step`` call do.  The node creates the timers and the thread
a mode asks for, calls the mode from them and from its callbacks (always under the node's lock), and
turns what the mode asks of it (:class:`Outputs`: publish, log, start the free-run timer) into ROS.

The modes (docs/simulator.md, "Modes"), made by :func:`make_mode` from ``core.config``:

:class:`Realtime`
    paced by the wall clock: each tick takes the physics steps owed since an absolute start
    (:class:`~cartpend_sim.pacing.RealtimeSchedule`) and publishes at every whole control period.
    ``realtime_scheduler: thread``: a pacing thread sleeps to the instant the next period is due
    (:meth:`Mode.wake_ns`); ``timer``: a steady timer at ``physics_rate`` ticks.  Stamps are the ROS time
    of the start plus the sim time; after a pause, a reset or a slip they jump to the ROS time again.
:class:`Lockstep`
    the state at t_k waits for the command stamped t_k, then one control period is taken; a wall-time
    watchdog free-runs the simulation with zero force when no answer comes within ``command_timeout``.
:class:`PacedLockstep`
    lockstep whose simulated time never runs faster than ``max_realtime_factor`` x wall time
    (:class:`~cartpend_sim.pacing.LockstepPacer`); an answer that comes early is taken by the pacing
    thread at its instant.

Instants are integer ns of the monotonic clock (``clock``) and of the ROS clock (``ros_clock``, realtime
stamps), both injected, so that the unit tests drive every mode with made-up clocks
(``tests/unit/test_scheduling.py``).
"""
from __future__ import annotations

import time
from typing import Callable, Protocol, Sequence

import numpy as np

from .pacing import LockstepPacer, RealtimeSchedule
from .sim_core import WATCHDOG_WAITING, CommandResult, SimCore

__all__ = ["MAX_STEP_PERIODS", "MAX_STEP_PHYSICS", "PACER_SLACK_NS", "REPEAT_WAITING_STATE_S", "Lockstep", "Mode",
           "Outputs", "PacedLockstep", "Realtime", "make_mode"]

# The work of one simulator/step call is bounded (the executor does nothing else meanwhile): at most
# MAX_STEP_PERIODS control periods and at most MAX_STEP_PHYSICS physics steps (measured: 2000 periods of
# the default rates take 0.1-0.6 s, bench/bench_simulator.py).
MAX_STEP_PERIODS = 2_000
MAX_STEP_PHYSICS = 10_000
REPEAT_WAITING_STATE_S = 1.0        # lockstep, before any answer: repeat the waiting state this often (wall s)
PACER_SLACK_NS = 20_000_000         # lockstep with max_realtime_factor: lateness made up at once (wall ns)
REALTIME_IDLE_S = 0.01              # realtime, thread scheduler: poll interval while paused or halted (s)
PACED_IDLE_S = 0.1                  # paced lockstep: the pacing thread's wait when nothing is due (s)


class Outputs(Protocol):
    """What a mode asks of the node (the simulator node implements it; the unit tests record it)."""

    def publish_state(self, repeat: bool = False) -> bool:
        """Publish the core's state with the mode's :meth:`Mode.stamp_ns` (``repeat``: the last messages
        again, unchanged).  False if nothing went out (halted, or a non-finite value held back)."""

    def publish_diagnostics(self) -> None:
        """Publish /diagnostics now (a watchdog trip or recovery)."""

    def report_halt(self) -> None:
        """The core halted (``core.halt_reason``): say so at once."""

    def log(self, level: str, text: str) -> None:
        """A log line at ``level`` (``info``, ``warn``, ``error``)."""

    def subscriber_count(self) -> int:
        """Readers of the state (lockstep repeats the waiting state when one appears)."""

    def set_free_run(self, on: bool) -> None:
        """Lockstep: start (its first tick one :attr:`Lockstep.free_run_period_s` from now) or stop the
        timer that calls :meth:`Lockstep.free_run_tick`."""

    def wake_pacer(self) -> None:
        """Paced lockstep: the pacing thread should ask :meth:`Mode.wake_ns` again."""


class Mode:
    """What every mode does the same way; the subclasses decide the rest.

    Parameters
    ----------
    core : SimCore
    out : Outputs
    clock : callable
        Monotonic clock, integer ns.

    What the node drives (read after construction): ``timer_period_s`` (not None: a steady timer at this
    period, s, calls :meth:`tick`), ``uses_thread`` (a pacing thread sleeps to :meth:`wake_ns`, then calls
    :meth:`wake`; it waits ``idle_s`` s, or until woken, when :meth:`wake_ns` is None), with the kernel's
    timer slack cut to ``thread_timer_slack_ns`` where that is not None, and the SCHED_FIFO priority of
    :meth:`priority` for the threads that pace the mode.
    """

    lockstep = False
    timer_period_s: float | None = None
    uses_thread = False
    idle_s = REALTIME_IDLE_S
    thread_timer_slack_ns: int | None = None
    #: ns: stamp = this + the sim time (0: stamps are the sim time)
    stamp_offset_ns = 0
    #: how this mode knows that states never got their command (the "input" diagnostic)
    missed_how = ""

    def __init__(self, core: SimCore, out: Outputs, clock: Callable[[], int] = time.monotonic_ns):
        self.core, self.out, self.clock = core, out, clock
        self.substeps = core.config.substeps

    def priority(self) -> int:
        """SCHED_FIFO priority of the threads that pace this mode (0: normal scheduling)."""
        return 0

    # ------------------------------------------------------------------ stamps and publishing
    def stamp_ns(self) -> int:
        """The stamp of the current state, ns."""
        return self.stamp_offset_ns + self.core.time_ns

    def start(self) -> None:
        """Publish the state at t = 0 (lockstep: it waits for its command)."""
        self._publish()

    def _publish(self, repeat: bool = False) -> None:
        self.out.publish_state(repeat)

    def _halted(self) -> None:
        self.out.report_halt()

    # ------------------------------------------------------------------ what the drivers call
    def tick(self) -> None:
        """The timer's tick (``timer_period_s``)."""

    def wake_ns(self) -> int | None:
        """The monotonic instant the pacing thread should wake at, ns; None: nothing is due."""
        return None

    def wake(self) -> None:
        """The pacing thread woke at :meth:`wake_ns`."""

    # ------------------------------------------------------------------ inputs
    def command(self, force: float, stamp_ns: int) -> str:
        """A force command (N) stamped ``stamp_ns`` (the stamp of the state it answers); the
        :class:`~cartpend_sim.sim_core.CommandResult`."""
        return self.core.apply_command(force, stamp_ns - self.stamp_offset_ns)

    def reset(self, state: Sequence[float] | None) -> str:
        """``simulator/reset`` to ``state`` (None: ``initial_state``); what happened, in words (logged).

        Raises
        ------
        ConfigError, ValueError
            For a state the core refuses; nothing changes.
        """
        core = self.core
        core.reset(state, skip_steps=self.substeps if self.lockstep else 0)
        message = (f"reset to {np.array2string(core.state, precision=6)} at t = {core.time:.6g} s"
                   + (" (paused)" if core.paused else ""))
        self.out.log("info", message)
        self._after_reset()
        return message

    def _after_reset(self) -> None:
        pass

    def pause(self, on: bool) -> str:
        """``simulator/pause``: pause (``on``) or resume; the answer, in words."""
        core = self.core
        was, core.paused = core.paused, bool(on)
        if core.paused:
            message = f"paused at t = {core.time:.6g} s" if not was else "already paused"
        else:
            message = f"resumed at t = {core.time:.6g} s" if was else "already running"
        self._after_pause(was)
        return message

    def _after_pause(self, was: bool) -> None:
        pass

    def max_step_request(self) -> int:
        """Largest number of control periods one ``simulator/step`` call may ask for."""
        return max(1, min(MAX_STEP_PERIODS, MAX_STEP_PHYSICS // self.substeps))

    def step(self, n: int) -> tuple[bool, str]:
        """``simulator/step``: while paused, advance ``n`` control periods with the held command,
        publishing every state; (success, what happened or why not)."""
        core, n = self.core, int(n)
        if not core.paused:
            return False, "simulator/step works while paused: call simulator/pause with data: true first"
        if core.halted:
            return False, "halted: " + core.halt_reason
        most = self.max_step_request()
        if not 1 <= n <= most:
            return False, (f"steps must be 1..{most} control periods per call (at most {MAX_STEP_PERIODS} periods "
                           f"and {MAX_STEP_PHYSICS} physics steps; {self.substeps} per period), got {n}; "
                           "call again to go further")
        refusal = self._step_refusal(n)
        if refusal:
            return False, refusal
        for i in range(n):
            if core.advance_period(expect_answer=False) < self.substeps:
                self._halted()
                return False, f"halted after {i} of {n} control periods: {core.halt_reason}"
            self._publish()
        return True, (f"advanced {n} control period(s) of {1.0 / core.config.publish_rate:g} s "
                      f"to t = {core.time:.6g} s")

    def _step_refusal(self, n: int) -> str:
        return ""

    # ------------------------------------------------------------------ reports
    def summary(self, real_time_factor: float) -> str:
        """What the simulation is doing, running and neither paused nor halted (``simulator/status``)."""
        return "running"

    def watchdog_tripped_message(self) -> str:
        return (f"no force_command within command_timeout = {self.core.config.command_timeout:g} s: "
                "force set to 0 N")

    def timing(self, values: list) -> tuple[str, str]:
        """The "timing" diagnostic: appends this mode's values to ``values``; (level, message)."""
        return "ok", "on time"


class Realtime(Mode):
    """Realtime mode: the physics paced by the wall clock, commands applied whenever they arrive.

    ``ros_clock`` (integer ns of the ROS clock) anchors the stamps: stamp = the ROS time of sim time 0 +
    the sim time (:meth:`stamp_ns`), so that stamps track ROS time in whole control periods; a pause, a
    reset or a slip moves that origin forward to the ROS time again, never backwards.
    """

    missed_how = "estimated from gaps in the stamps of the answered states"
    thread_timer_slack_ns = 1_000   # the pacing thread wakes within 1 us of its deadline, not the kernel's 50 us

    def __init__(self, core: SimCore, out: Outputs, clock: Callable[[], int] = time.monotonic_ns,
                 ros_clock: Callable[[], int] = time.time_ns):
        super().__init__(core, out, clock)
        c = core.config
        self.ros_clock = ros_clock
        self.uses_thread = c.realtime_scheduler == "thread"
        self.timer_period_s = None if self.uses_thread else 1.0 / c.physics_rate
        catchup = max(1, int(c.max_catchup * c.publish_rate)) * self.substeps
        self.schedule = RealtimeSchedule(c.physics_rate, catchup, quantum=self.substeps)
        self.stamp_offset_ns = 0        # the ROS time of sim time 0 (set by _anchor)
        self._slipped_folded = 0        # slips already folded into the stamp offset
        self._slipped_reported = 0      # slips already reported in diagnostics
        self._watchdog_seen = core.watchdog
        self._anchor(first=True)

    def priority(self) -> int:
        return int(self.core.config.realtime_priority)

    def _anchor(self, first: bool = False) -> None:
        """(Re)start the schedule now; stamps continue from the ROS time, never backwards."""
        self.schedule.start(self.clock())
        offset = self.ros_clock() - self.core.time_ns
        self.stamp_offset_ns = offset if first else max(offset, self.stamp_offset_ns)

    def tick(self) -> None:
        """Take the physics steps owed now, publishing at every whole control period; a slip (more owed
        than ``max_catchup``) drops whole periods and moves the stamps with the wall clock; a watchdog trip
        or recovery is reported at once."""
        core, schedule, substeps = self.core, self.schedule, self.substeps
        if core.paused or core.halted:
            return
        owed = schedule.owed(self.clock())
        if schedule.slipped > self._slipped_folded:
            # the dropped steps never happen: the stamps jump by their duration to keep tracking ROS time,
            # and the answered stamps before the jump are no gap
            self.stamp_offset_ns += core.step_time_ns(schedule.slipped - self._slipped_folded)
            self._slipped_folded = schedule.slipped
            core.restart_answer_tracking()
        while owed > 0:
            m = min(owed, substeps - core.total_steps % substeps)
            schedule.took(m)
            owed -= m
            if core.step(m) < m:
                self._halted()
                return
            if core.total_steps % substeps == 0:
                self._publish()
        if core.watchdog != self._watchdog_seen:
            self._watchdog_seen = core.watchdog
            self.out.publish_diagnostics()

    def wake_ns(self) -> int | None:
        """The instant the next control period is due; None while paused or halted."""
        core = self.core
        if core.paused or core.halted:
            return None
        return self.schedule.deadline_ns(self.substeps - core.total_steps % self.substeps)

    def wake(self) -> None:
        self.tick()

    def _after_reset(self) -> None:
        self._anchor()

    def _after_pause(self, was: bool) -> None:
        if was and not self.core.paused:
            self._anchor()

    def _step_refusal(self, n: int) -> str:
        # stamps follow ROS time: stepped states must not be stamped ahead of the clock (they would stay
        # ahead for good, since stamps never run backwards); the time paused so far is the budget
        period_ns = self.core.step_time_ns(self.substeps)
        ahead_ns = self.ros_clock() - self.stamp_ns()
        budget = max(0, ahead_ns // period_ns)
        if n <= budget:
            return ""
        return (f"realtime stamps follow ROS time: {budget} control period(s) can be stepped now "
                f"({ahead_ns * 1e-9:.3f} s paused; {n} would stamp states ahead of the clock); wait longer, "
                "or run with mode lockstep to step freely")

    def summary(self, real_time_factor: float) -> str:
        core = self.core
        if core.watchdog == WATCHDOG_WAITING:
            return "running; no force_command yet (force 0)"
        if core.watchdog_tripped:
            return "running; watchdog tripped (force 0)"
        return "running"

    def timing(self, values: list) -> tuple[str, str]:
        slipped = self.schedule.slipped
        values.append(("slipped_steps", slipped))
        level, message = "ok", "on time"
        if slipped > self._slipped_reported:
            level = "warn"
            message = (f"fell behind real time: {slipped - self._slipped_reported} physics steps dropped "
                       "(the machine could not keep up)")
        self._slipped_reported = slipped
        return level, message


class Lockstep(Mode):
    """Lockstep mode: the state at t_k waits for *its* command (stamped t_k exactly), then one control
    period is taken and the next state published.

    Before any answer the state waits as long as it takes, repeated (unchanged) when a new reader appears
    and every ``REPEAT_WAITING_STATE_S``.  Once a controller has answered (*armed*), a state left without
    its answer for ``command_timeout`` of wall time trips the watchdog: the simulation free-runs with zero
    force, one period every :attr:`free_run_period_s`, until an answer to the latest state (or a stale
    one: the controller is back, slower than the free run), a reset or a pause.  The watchdog timer calls
    :meth:`watchdog_tick` every :attr:`watchdog_period_s` (s, wall time).
    """

    lockstep = True
    missed_how = "advanced by the watchdog without their answer"

    def __init__(self, core: SimCore, out: Outputs, clock: Callable[[], int] = time.monotonic_ns):
        super().__init__(core, out, clock)
        c = core.config
        self.watchdog_period_s = min(c.command_timeout / 4.0, 0.05)
        # free-running at real-time pace, or slower if max_realtime_factor says so
        free_rtf = min(1.0, c.max_realtime_factor) if c.max_realtime_factor > 0 else 1.0
        self.free_run_period_s = 1.0 / (c.publish_rate * free_rtf)
        self.armed = False              # a controller has answered once: the wall watchdog is live
        self.free_running = False
        self._last_publish = clock()    # monotonic ns of the last publication of the state
        self._subscribers_seen = 0

    def start(self) -> None:
        super().start()
        self._subscribers_seen = self.out.subscriber_count()

    def _publish(self, repeat: bool = False) -> None:
        if self.out.publish_state(repeat):
            self._last_publish = self.clock()

    def _halted(self) -> None:
        self._end_free_run()
        self.out.report_halt()

    def _advance(self) -> None:
        if self.core.advance_period() < self.substeps:
            self._halted()
            return
        self._publish()

    def advance_when_due(self) -> None:
        """The latest state is answered: take the next control period."""
        self._advance()

    def watchdog_tick(self) -> None:
        """Before the first answer: repeat the waiting state for a new reader, or after a second.  After
        it: trip the watchdog and free-run when the latest state waited longer than ``command_timeout``."""
        core = self.core
        if core.paused or core.halted or core.answered or self.free_running:
            return
        waited_s = (self.clock() - self._last_publish) * 1e-9
        if not self.armed:
            subs = self.out.subscriber_count()
            if subs > 0 and (subs > self._subscribers_seen or waited_s > REPEAT_WAITING_STATE_S):
                self._publish(repeat=True)
            self._subscribers_seen = subs
            return
        if waited_s > core.config.command_timeout:
            core.trip_watchdog()
            self.free_running = True
            self.out.log("warn", f"watchdog: no force_command answering t = {core.time:.6g} s within command_timeout "
                         f"= {core.config.command_timeout:g} s of wall time; free-running with zero force")
            self.out.publish_diagnostics()
            self._advance()
            if self.free_running:      # not halted by that period
                self.out.set_free_run(True)

    def free_run_tick(self) -> None:
        """The free-run timer: one period with zero force, unless an answer came meanwhile."""
        core = self.core
        if not self.free_running or core.paused or core.halted or core.answered:
            return
        self._advance()

    def _end_free_run(self) -> None:
        if self.free_running:
            self.free_running = False
            self.out.set_free_run(False)

    def _stop_free_run(self) -> None:
        if self.free_running:
            self._end_free_run()
            self.out.log("info", f"watchdog: commands answer again at t = {self.core.time:.6g} s; lockstep resumed")
            self.out.publish_diagnostics()

    def command(self, force: float, stamp_ns: int) -> str:
        result = super().command(force, stamp_ns)
        if result == CommandResult.STALE and self.free_running:
            # a controller is back but answers slower than the free run's pace: every answer would be stale
            # while the free run goes on; stop and wait for the answer to the latest state (the watchdog
            # trips again if none comes within command_timeout)
            self._stop_free_run()
        elif result == CommandResult.ACCEPTED:
            self.armed = True
            self._stop_free_run()
            if self.core.ready_to_advance:
                self.advance_when_due()
        return result

    def _after_reset(self) -> None:
        self._stop_free_run()
        self._publish()        # the reset state, with a stamp of its own (the clock kept running)

    def _after_pause(self, was: bool) -> None:
        if self.core.paused:
            self._stop_free_run()
        elif was:
            self._last_publish = self.clock()   # the watchdog counts from the resume
            if self.core.ready_to_advance:
                self.advance_when_due()

    def summary(self, real_time_factor: float) -> str:
        if self.free_running:
            return "free-running with zero force: no command answering the latest state (watchdog)"
        if not self.core.answered:
            return f"waiting for the force_command stamped t = {self.core.time:.6g} s"
        return self._stepping(real_time_factor)

    def _stepping(self, real_time_factor: float) -> str:
        return "stepping"

    def watchdog_tripped_message(self) -> str:
        if not self.free_running:
            return super().watchdog_tripped_message()
        return (f"no force_command answering the latest state within command_timeout = "
                f"{self.core.config.command_timeout:g} s of wall time: free-running with zero force")

    def timing(self, values: list) -> tuple[str, str]:
        return "ok", "lockstep: sim time advances with the controller's answers"


class PacedLockstep(Lockstep):
    """Lockstep whose simulated time never runs faster than ``max_realtime_factor`` x wall time: an answered
    state advances at once when its period is due (:class:`~cartpend_sim.pacing.LockstepPacer`), else the
    pacing thread takes it at its instant (:meth:`wake_ns`)."""

    uses_thread = True
    idle_s = PACED_IDLE_S

    def __init__(self, core: SimCore, out: Outputs, clock: Callable[[], int] = time.monotonic_ns):
        super().__init__(core, out, clock)
        c = core.config
        self.pacer = LockstepPacer(c.max_realtime_factor, core.step_time_ns(self.substeps), PACER_SLACK_NS)

    def advance_when_due(self) -> None:
        now = self.clock()
        if self.pacer.wait_ns(now) == 0:
            self.pacer.took(now)
            self._advance()
        else:
            self.out.wake_pacer()

    def wake_ns(self) -> int | None:
        """The instant the answered state's period is due; None while no answered state waits."""
        return self.pacer.due_ns() if self.core.ready_to_advance else None

    def wake(self) -> None:
        if self.core.ready_to_advance:    # still answered (not reset, paused or halted meanwhile)
            self.advance_when_due()

    def _stepping(self, real_time_factor: float) -> str:
        return (f"stepping, paced to at most {self.core.config.max_realtime_factor:g} x wall time "
                f"(real-time factor {real_time_factor:.3g})")

    def timing(self, values: list) -> tuple[str, str]:
        level, message = super().timing(values)
        rtf = self.core.config.max_realtime_factor
        values.append(("max_realtime_factor", rtf))
        return level, message + f", at most {rtf:g} x wall time"


def make_mode(core: SimCore, out: Outputs, clock: Callable[[], int] = time.monotonic_ns,
              ros_clock: Callable[[], int] = time.time_ns) -> Mode:
    """The mode ``core.config`` names: :class:`Realtime` (``mode: realtime``), :class:`Lockstep`, or
    :class:`PacedLockstep` (``mode: lockstep`` with ``max_realtime_factor`` > 0)."""
    c = core.config
    if c.mode == "realtime":
        return Realtime(core, out, clock, ros_clock)
    if c.max_realtime_factor > 0:
        return PacedLockstep(core, out, clock)
    return Lockstep(core, out, clock)
