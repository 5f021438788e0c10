"""What the simulator says about itself (cartpend_sim.reports): the status fields and the diagnostic items,
from a core and its mode, on a made-up clock; the levels and counts since the last report."""
from __future__ import annotations

import pathlib

import pytest

from cartpend_bringup.presets import load_preset
from cartpend_sim.reports import ERROR, OK, WARN, PublishLog, Reporter
from cartpend_sim.scheduling import make_mode
from cartpend_sim.sim_core import SimConfig, SimCore

LAB = load_preset("lab")[0]
MS = 1_000_000
#: the fields of cartpend_msgs/SimulatorStatus, read from its definition
MSG_FIELDS = [line.split()[1] for line in
              (pathlib.Path(__file__).resolve().parents[2] / "ros2_ws/src/cartpend_msgs/msg/SimulatorStatus.msg")
              .read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]


class Quiet:
    """Outputs that do nothing (the reports only read the mode)."""

    def publish_state(self, repeat=False):
        return True

    def __getattr__(self, name):
        return lambda *args: 0


class Clock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def reporter(**cfg):
    core = SimCore(LAB, SimConfig(**dict(dict(physics_rate=1000.0, publish_rate=500.0), **cfg)))
    clock = Clock()
    mode = make_mode(core, Quiet(), clock=clock, ros_clock=clock)
    return core, mode, Reporter(core, mode, clock=clock), clock


def items(report):
    return {item: (level, message, dict(values)) for item, level, message, values in report.diagnostics()}


def test_status_has_every_field_and_the_real_time_factor_since_the_last_status():
    core, mode, report, clock = reporter(mode="lockstep", max_realtime_factor=2.0)
    core.apply_command(50.0, stamp_ns=0)
    core.advance_period()
    clock.t = 4 * MS                                   # 2 ms of sim time in 4 ms of wall time
    status = report.status()
    assert status["real_time_factor"] == pytest.approx(0.5) and status["sim_time"] == pytest.approx(0.002)
    assert status["saturated"] and status["applied_force"] == 40.0 and status["commanded_force"] == 50.0
    assert status["mode"] == "lockstep" and status["max_realtime_factor"] == 2.0 and status["steps"] == 2
    assert status["message"] == "waiting for the force_command stamped t = 0.002 s"
    assert set(status) == set(MSG_FIELDS) - {"header"}
    core.paused = True
    assert report.summary() == "paused at t = 0.002 s"


def test_diagnostics_warn_once_per_event_since_the_last_report():
    core, mode, report, clock = reporter()
    first = items(report)
    assert [first[k][0] for k in ("watchdog", "force limit", "rail", "input", "timing", "integration")] == [OK] * 6
    assert first["watchdog"][1] == "no force_command yet: force 0 N" and first["integration"][2]["stepper"] == "numba"
    core.apply_command(float("nan"))
    core.apply_command(80.0)
    core.step(1)
    second = items(report)
    assert second["input"][0] == WARN and second["input"][1].startswith("1 force command(s) rejected")
    assert second["force limit"][0] == WARN and second["force limit"][2]["applied_force_N"] == "40"
    assert items(report)["input"][0] == OK                          # reported once
    report.suppressed_nonfinite += 2
    assert items(report)["integration"][:2] == (WARN, "2 non-finite value(s) not published since the last "
                                                      "report (dropped, never sent)")
    core.reset([0.0, 0.0, 0.0, 0.0, 1e200, 0.0])
    core.step(1)
    assert items(report)["integration"][0] == ERROR and report.summary().startswith("HALTED: ")


def test_timing_reports_the_publish_periods_since_the_last_report():
    core, mode, report, clock = reporter()
    for t in (0, 2, 4, 7, 9):
        report.publishes.note(t * MS)
    level, message, values = items(report)["timing"]
    assert (level, message) == (OK, "on time") and values["publish_period_ms_p50"] == "2"
    assert values["jitter_ms_max"] == "1" and values["slipped_steps"] == "0"
    assert "publish_period_ms_p50" not in items(report)["timing"][2]   # nothing published since
    log = PublishLog(size=4)
    for t in range(10):
        log.note(t * MS)
    assert list(log.periods_since_report()) == [1.0, 1.0, 1.0]       # the last 4 kept
