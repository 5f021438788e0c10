"""When the next step is due: the clock arithmetic of the simulator's scheduling, without ROS.

:class:`RealtimeSchedule` counts the physics steps a fixed-rate loop owes at an instant (realtime mode),
:class:`LockstepPacer` the earliest instant of the next control period when lockstep is paced by
``max_realtime_factor``, and :func:`sleep_until_ns` sleeps to an absolute instant.  Every instant is an
integer of monotonic nanoseconds passed in by the caller, so all of it is tested with made-up clocks
(``tests/unit/test_scheduling.py``); :mod:`cartpend_sim.scheduling` builds the modes on them.
"""
from __future__ import annotations

import math
import time
from fractions import Fraction

from .schema import positive

__all__ = ["LockstepPacer", "RealtimeSchedule", "sleep_until_ns"]


class RealtimeSchedule:
    """Steps owed by a fixed-rate loop anchored at an absolute start time (no drift).

    ``owed(now)`` is the number of steps that should have been taken by ``now`` minus those already
    taken, so that late ticks catch up and the long-run rate is exactly ``rate``.  At most
    ``max_catchup`` steps are owed at once; when the loop falls further behind (the machine stalled),
    the schedule *slips*: the excess is dropped, counted in ``slipped``, and the anchor moves so that
    later ticks do not try to make it up.

    Parameters
    ----------
    rate : float
        Steps per second, Hz.
    max_catchup : int
        Largest number of steps owed at one tick.
    quantum : int
        Slips drop a whole multiple of this many steps (the node uses one control period, so that
        published states stay whole control periods apart).
    """

    def __init__(self, rate: float, max_catchup: int, quantum: int = 1):
        positive("rate", rate, "Hz")
        if int(max_catchup) < 1:
            raise ValueError(f"max_catchup must be >= 1, got {max_catchup!r}")
        if int(quantum) < 1 or int(max_catchup) % int(quantum):
            raise ValueError(f"quantum must be >= 1 and divide max_catchup = {max_catchup}, got {quantum!r}")
        self.rate = float(rate)
        self.max_catchup = int(max_catchup)
        self.quantum = int(quantum)
        self.slipped = 0
        self.start(0)

    def start(self, now_ns: int) -> None:
        """Anchor the schedule at ``now_ns`` (monotonic ns): nothing is owed yet."""
        self._t0 = int(now_ns)
        self._done = 0

    def due(self, now_ns: int) -> int:
        """Steps due by ``now_ns`` since the anchor (step n is due at anchor + n / rate)."""
        return int((int(now_ns) - self._t0) * self.rate // 1_000_000_000) if now_ns >= self._t0 else 0

    def owed(self, now_ns: int) -> int:
        """Steps to take now (0..max_catchup); call :meth:`took` with what was actually taken."""
        owed = self.due(now_ns) - self._done
        if owed > self.max_catchup:
            excess = -(-(owed - self.max_catchup) // self.quantum) * self.quantum   # whole quanta
            self.slipped += excess
            self._done += excess
            owed -= excess
        return max(owed, 0)

    def took(self, n: int) -> None:
        self._done += int(n)

    def next_due_ns(self) -> int:
        """Monotonic ns at which the next step is due."""
        return self.deadline_ns(1)

    def deadline_ns(self, n: int) -> int:
        """Monotonic ns at which ``n`` (>= 1) more steps than those taken are due: the first instant at
        which :meth:`due` reaches ``taken + n`` (before a slip: the anchor + (taken + n) / rate)."""
        target = self._done + int(n)
        t = self._t0 + math.ceil(Fraction(target * 1_000_000_000) / Fraction(self.rate))
        while self.due(t) < target:     # due() rounds in floating point: agree with it exactly
            t += 1
        while self.due(t - 1) >= target:
            t -= 1
        return t


class LockstepPacer:
    """Lockstep with ``max_realtime_factor``: the earliest wall-clock instant of the next control period.

    Simulated time advances by one control period per answered state, never faster than
    ``max_realtime_factor`` simulated seconds per wall second: period n may be taken from
    ``anchor + n * period / max_realtime_factor`` on (absolute deadlines, so that the rate does not drift).
    When the loop runs late (the controller or the machine is slow), up to ``slack_ns`` of lateness is
    made up by taking the next periods at once; lateness beyond that is forgiven (the anchor moves), so
    that after a stall the simulation does not race to catch up.  Hence over any wall interval T the
    simulated time advances by at most ``max_realtime_factor * (T + slack) + one period``, and on a slow
    machine the real-time factor simply drops below the bound; the physics never changes.

    Parameters
    ----------
    max_realtime_factor : float
        > 0, simulated seconds per wall second.
    period_ns : int
        The control period, ns of simulated time.
    slack_ns : int
        Lateness that is made up, wall ns.
    """

    def __init__(self, max_realtime_factor: float, period_ns: int, slack_ns: int = 20_000_000):
        positive("max_realtime_factor", max_realtime_factor)
        if int(period_ns) <= 0 or int(slack_ns) < 0:
            raise ValueError(f"period_ns must be > 0 and slack_ns >= 0, got {period_ns!r}, {slack_ns!r}")
        self.max_realtime_factor = float(max_realtime_factor)
        self.spacing_ns = int(period_ns) / self.max_realtime_factor   # wall ns per control period
        self.slack_ns = int(slack_ns)
        self._next: float | None = None    # earliest wall instant of the next period (None: at once)
        self.taken = 0

    def restart(self) -> None:
        """Forget the schedule: the next period may be taken at once."""
        self._next = None

    def due_ns(self) -> int | None:
        """Earliest monotonic ns of the next period, or None (at once)."""
        return None if self._next is None else math.ceil(self._next)

    def wait_ns(self, now_ns: int) -> int:
        """How long the next period must still wait at ``now_ns``, ns (0: it may be taken now)."""
        due = self.due_ns()
        return 0 if due is None else max(0, due - int(now_ns))

    def took(self, now_ns: int) -> None:
        """A period was taken at ``now_ns`` (which must not be before :meth:`due_ns`)."""
        now = int(now_ns)
        base = now if self._next is None else max(self._next, now - self.slack_ns)
        self._next = base + self.spacing_ns
        self.taken += 1


def sleep_until_ns(deadline_ns: int, spin_ns: int = 200_000, clock=time.monotonic_ns, sleep=time.sleep) -> int:
    """Return at ``deadline_ns`` (monotonic ns), not before: sleep until ``spin_ns`` before it, then
    yield the CPU in a loop (``sleep(0)``) until the deadline has passed.

    The coarse sleep lets other threads and processes run; the short yield loop absorbs the wake-up
    latency of the OS timer (tens to hundreds of microseconds on a busy machine) without burning a whole
    period.

    Parameters
    ----------
    deadline_ns : int
        Monotonic clock instant to wait for, ns.
    spin_ns : int
        Length of the final yield loop, ns (0: sleep all the way).
    clock, sleep
        The clock (ns) and the sleep function (s); injectable for tests.

    Returns
    -------
    int
        The lateness ``clock() - deadline_ns`` at return, ns (>= 0).
    """
    now = clock()
    coarse = deadline_ns - spin_ns - now
    if coarse > 0:
        sleep(coarse * 1e-9)
        now = clock()
    while now < deadline_ns:
        sleep(0)
        now = clock()
    return now - deadline_ns
