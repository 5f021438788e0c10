"""The key-value pairs of the controller node's ``/diagnostics`` status, from its core (no rclpy)."""
from __future__ import annotations

import math

__all__ = ["diagnostic_values"]


def _ms(v: float) -> str:
    return f"{v:.3f}" if math.isfinite(v) else "nan"


def diagnostic_values(core, lat, eval_max: float, *, lockstep: bool, control_rate: float, force_limit: float,
                      state_timeout: float, state_qos: str) -> dict:
    """Name -> value of the node's diagnostic status: its settings, the core's counters, the latency
    statistics ``lat`` (:meth:`ControllerCore.latency_stats`) and the longest evaluation (s)."""
    c = core.counts
    return dict(controller=core.ctrl.name, phase=core.phase(),
                mode="lockstep" if lockstep else "realtime",
                control_rate_hz=f"{control_rate:g}", force_limit_n=f"{force_limit:g}",
                state_timeout_s=f"{state_timeout:g}", last_force_n=f"{core.force:.6g}",
                state_stale=str(core.stale).lower(), state_qos=state_qos,
                states_received=c["states"], states_rejected=c["rejected"], states_missed=c["missed"],
                states_estimated=c["estimated"],
                commands_sent=c["commands"], saturated_steps=c["saturated"],
                stale_answers=c["stale_answers"], controller_errors=c["errors"],
                controller_resets=c["resets"], state_jumps=c["jumps"],
                evaluation_ms_max=f"{eval_max * 1e3:.3f}", evaluations_over_period=c["over_period"],
                state_age_p50_ms=_ms(lat["age_p50_ms"]), state_age_p99_ms=_ms(lat["age_p99_ms"]),
                latency_p50_ms=_ms(lat["latency_p50_ms"]), latency_p99_ms=_ms(lat["latency_p99_ms"]),
                latency_max_ms=_ms(lat["latency_max_ms"]), compensation_horizon_ms=_ms(lat["horizon_ms"]),
                driver_clock="foreign" if lat["foreign_clock"] else "common")
