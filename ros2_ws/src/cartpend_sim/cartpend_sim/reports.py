"""What the simulator says about itself, without ROS: the fields of ``simulator/status`` and the items of
``/diagnostics`` (docs/simulator.md, "Diagnostics"), from the core and the mode.

:class:`Reporter` keeps what a report compares with the previous one (rejections, missed states and
suppressed values since the last report, the publications since the last timing report, the simulated and
wall time since the last status); the node turns its results into messages.  Levels are the strings
``ok``, ``warn`` and ``error``.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

from .scheduling import Mode
from .sim_core import WATCHDOG_TRIPPED, WATCHDOG_WAITING, SimCore

__all__ = ["ERROR", "OK", "PUBLISH_LOG_SIZE", "PublishLog", "Reporter", "WARN"]

OK, WARN, ERROR = "ok", "warn", "error"
PUBLISH_LOG_SIZE = 1 << 16          # publish instants kept for the timing statistics


class PublishLog:
    """The monotonic instants (ns) of the state's publications, the last ``size`` in a ring buffer:
    ``instants[i % size]`` is publication ``i`` of ``count``."""

    def __init__(self, size: int = PUBLISH_LOG_SIZE):
        self.size = int(size)
        self.instants = np.zeros(self.size, dtype=np.int64)
        self.count = 0
        self._reported = 0

    def note(self, now_ns: int) -> None:
        self.instants[self.count % self.size] = now_ns
        self.count += 1

    def periods_since_report(self) -> np.ndarray:
        """The periods between the publications since the previous call (those still kept), ms."""
        start, end = self._reported, self.count
        self._reported = end
        idx = np.arange(max(start, end - self.size), end) % self.size
        return np.diff(self.instants[idx]) * 1e-6


class Reporter:
    """The status and the diagnostics of a simulator.

    Parameters
    ----------
    core : SimCore
    mode : Mode
    clock : callable
        Monotonic clock, integer ns (the real-time factor is sim s per wall s of it).
    """

    def __init__(self, core: SimCore, mode: Mode, clock: Callable[[], int] = time.monotonic_ns):
        self.core, self.mode, self.clock = core, mode, clock
        self.publishes = PublishLog()
        self.suppressed_nonfinite = 0   # values not published because they were not finite
        self.real_time_factor = 0.0     # sim s per wall s between the last two statuses
        self._rtf_mark = (clock(), core.time)
        self._reported = dict(rejected=0, missed=0, suppressed=0)

    def started(self) -> str:
        """The start-up line: the mode, the rates, the stepper and the limits."""
        c = self.core.config
        scheduler = "" if self.mode.lockstep else f" ({c.realtime_scheduler} scheduler)"
        return (f"{c.mode} simulation{scheduler}: physics {c.physics_rate:g} Hz ({self.core.stepper_name} RK4), "
                f"publishing {c.publish_rate:g} Hz, force_limit {c.force_limit:g} N, rail +-{c.rail_length / 2:g} m, "
                f"command_timeout {c.command_timeout:g} s")

    def summary(self) -> str:
        """What the simulator is doing or waiting for (``simulator/status.message``)."""
        core = self.core
        if core.halted:
            return "HALTED: " + core.halt_reason
        if core.paused:
            return f"paused at t = {core.time:.6g} s"
        return self.mode.summary(self.real_time_factor)

    def status(self) -> dict[str, Any]:
        """The fields of ``cartpend_msgs/SimulatorStatus`` apart from the header, by name; measures the
        real-time factor since the previous call.  A non-finite energy is sent as 0 (and counted)."""
        core, c, n = self.core, self.core.config, self.core.counters
        now = self.clock()
        wall0, sim0 = self._rtf_mark
        if now > wall0:
            self.real_time_factor = (core.time - sim0) / ((now - wall0) * 1e-9)
        self._rtf_mark = (now, core.time)
        energy = core.energy()
        if not math.isfinite(energy):
            self.suppressed_nonfinite += 1
            energy = 0.0
        return dict(sim_time=core.time, energy=energy, real_time_factor=float(self.real_time_factor),
                    commanded_force=float(core.commanded_force), applied_force=float(core.applied_force),
                    saturated=bool(core.saturated), rail_contact=core.rail_contact,
                    watchdog_tripped=core.watchdog_tripped, paused=bool(core.paused), halted=core.halted,
                    mode=c.mode, steps=core.steps, rejected_commands=n.rejected, missed_commands=n.missed,
                    out_of_order_commands=n.out_of_order, suppressed_nonfinite=self.suppressed_nonfinite,
                    max_realtime_factor=float(c.max_realtime_factor), message=self.summary())

    def diagnostics(self) -> list[tuple[str, str, str, list[tuple[str, str]]]]:
        """The items of ``/diagnostics``: (item, level, message, [(key, value), ...]) for ``watchdog``,
        ``force limit``, ``rail``, ``input``, ``timing`` and ``integration``, counts since the previous call;
        the values as text (floats to 6 significant digits)."""
        core, c, n = self.core, self.core.config, self.core.counters
        out = []
        vals = [("state", core.watchdog), ("trips", n.watchdog_trips), ("command_timeout_s", c.command_timeout)]
        if core.watchdog == WATCHDOG_TRIPPED:
            out.append(("watchdog", WARN, self.mode.watchdog_tripped_message(), vals))
        else:
            out.append(("watchdog", OK, "no force_command yet: force 0 N" if core.watchdog == WATCHDOG_WAITING
                        else "commands arriving", vals))
        vals = [("commanded_force_N", core.commanded_force), ("applied_force_N", core.applied_force),
                ("force_limit_N", c.force_limit), ("saturated_steps", n.saturated_steps)]
        if core.saturated:
            out.append(("force limit", WARN, f"commanded {core.commanded_force:.4g} N exceeds force_limit "
                        f"{c.force_limit:g} N: applying {core.applied_force:.4g} N", vals))
        else:
            out.append(("force limit", OK, "within the force limit", vals))
        q1, half = float(core.state[0]), c.rail_length / 2
        vals = [("q1_m", q1), ("half_length_m", half), ("end_stops", c.end_stops), ("contact_steps", n.contact_steps)]
        if core.rail_contact:
            out.append(("rail", WARN, f"cart at an end stop: q1 = {q1:.4g} m, stops at +-{half:g} m", vals))
        else:
            out.append(("rail", OK, "cart within the rail" if c.end_stops else "end stops off", vals))
        out.append(("input", *self._input(n)))
        out.append(("timing", *self._timing()))
        out.append(("integration", *self._integration()))
        return [(item, level, message, [(k, f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in vals])
                for item, level, message, vals in out]

    def _input(self, n) -> tuple[str, str, list]:
        vals = [("rejected_nonfinite", n.rejected_nonfinite), ("stale", n.stale), ("duplicate", n.duplicate),
                ("accepted", n.accepted), ("missed", n.missed), ("out_of_order", n.out_of_order),
                ("off_grid", n.off_grid)]
        seen = self._reported
        if n.missed > seen["missed"]:
            level, message = WARN, (f"{n.missed - seen['missed']} state(s) never got their force_command since "
                                    f"the last report ({self.mode.missed_how}): lost on the way, or skipped by "
                                    "the controller")
        elif n.rejected > seen["rejected"]:
            level, message = WARN, (f"{n.rejected - seen['rejected']} force command(s) rejected since the last "
                                    "report (non-finite force, or a stamp that is not the latest state's in "
                                    "lockstep)")
        else:
            level, message = OK, "no rejected commands since the last report"
        seen.update(rejected=n.rejected, missed=n.missed)
        return level, message, vals

    def _timing(self) -> tuple[str, str, list]:
        c = self.core.config
        vals = [("real_time_factor", self.real_time_factor), ("publish_rate_Hz", c.publish_rate)]
        periods = self.publishes.periods_since_report()
        if len(periods):
            jitter = np.abs(periods - 1e3 / c.publish_rate)
            vals += [("publish_period_ms_p50", float(np.median(periods))),
                     ("jitter_ms_p99", float(np.percentile(jitter, 99))), ("jitter_ms_max", float(jitter.max()))]
        level, message = self.mode.timing(vals)
        return level, message, vals

    def _integration(self) -> tuple[str, str, list]:
        core, c = self.core, self.core.config
        suppressed, seen = self.suppressed_nonfinite, self._reported["suppressed"]
        vals = [("mode", c.mode), ("stepper", core.stepper_name), ("physics_rate_Hz", c.physics_rate),
                ("sim_time_s", core.time), ("steps_since_reset", core.steps), ("paused", core.paused),
                ("suppressed_nonfinite", suppressed)]
        self._reported["suppressed"] = suppressed
        if core.halted:
            return ERROR, core.halt_reason, vals
        if suppressed > seen:
            return WARN, (f"{suppressed - seen} non-finite value(s) not published since the last report "
                          "(dropped, never sent)"), vals
        return OK, "paused" if core.paused else "integrating", vals
