"""Figures of merit of a run, for the demo's summary: time to upright, cart travel, peak force.

Pure numpy (no ROS). The swing-up criterion is the project's one, ``cartpend_control.metrics``
(:func:`~cartpend_control.metrics.time_to_upright`, :func:`~cartpend_control.metrics.upright_mask`), so
the demo, ``cartpend evaluate`` and the benchmarks report the same numbers.
"""
from __future__ import annotations

import math

import numpy as np

from cartpend_control.metrics import time_to_upright, upright_mask


def summarize(run, *, t_start: float = 0.0, tol: float = 0.05, hold: float = 2.0) -> dict:
    """The summary dict of a :class:`cartpend_bringup.plotting.Run`.

    ``t_start`` (s, run time) is when control started (the first force command); ``time_to_upright_s``
    counts from it: the first time after which both arms stay within ``tol`` rad of upright for ``hold``
    s (:func:`cartpend_control.metrics.time_to_upright`), None if they never do within the run.  Forces
    are the applied ones (joint_states effort[0]) and the commanded ones.
    """
    t, x = run.t, run.x
    sel = t >= t_start - 1e-12
    tu = time_to_upright(t[sel], x[sel], hold=hold, tol=tol)
    eff = np.asarray(run.effort, dtype=float)
    finite_eff = eff[np.isfinite(eff)]
    return {
        "duration_s": float(t[-1] - t_start),
        "control_start_s": float(t_start),
        "time_to_upright_s": float(tu - t_start) if math.isfinite(tu) else None,
        "upright_tolerance_rad": tol,
        "upright_hold_s": hold,
        "upright_at_end": bool(upright_mask(x[-1:], tol)[0]),
        "cart_travel_m": float(np.max(x[:, 0]) - np.min(x[:, 0])),
        "cart_position_range_m": [float(np.min(x[:, 0])), float(np.max(x[:, 0]))],
        "peak_applied_force_n": float(np.max(np.abs(finite_eff))) if finite_eff.size else None,
        "peak_commanded_force_n": float(np.max(np.abs(run.cmd_force))) if len(run.cmd_force) else None,
        "final_state": [float(v) for v in x[-1]],
        "real_time_factor_min": _rtf_min(run, t_start),
        "final_time_s": float(t[-1]),
        "messages": dict(sorted(run.counts.items())),
    }


def _rtf_min(run, t_start: float) -> float | None:
    """Smallest real-time factor the simulator reported after control started (None if none)."""
    rtf = np.asarray(getattr(run, "rtf", ()), dtype=float)
    if rtf.size == 0 or rtf.size != len(run.energy_t):
        return None
    sel = (np.asarray(run.energy_t) > t_start + 0.5) & np.isfinite(rtf) & (rtf > 0)
    return float(np.min(rtf[sel])) if np.any(sel) else None


def format_summary(s: dict) -> str:
    """The summary as a few readable lines."""
    def num(v, fmt):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    fs = s["final_state"]
    lines = [
        f"controller        {s.get('controller', '?')} on preset {s.get('preset', '?')} ({s.get('mode', '?')})",
        f"time to upright   {num(s['time_to_upright_s'], '.3f')} s after control started "
        f"(|q2-pi|, |q3| < {s['upright_tolerance_rad']:g} rad for {s['upright_hold_s']:g} s)",
        f"upright at end    {'yes' if s['upright_at_end'] else 'NO'}",
        f"cart travel       {s['cart_travel_m']:.3f} m (q1 in [{s['cart_position_range_m'][0]:.3f}, "
        f"{s['cart_position_range_m'][1]:.3f}] m)",
        f"peak force        {num(s['peak_applied_force_n'], '.2f')} N applied, "
        f"{num(s['peak_commanded_force_n'], '.2f')} N commanded",
        f"final state       q = [{fs[0]:.4f} m, {fs[1]:.4f}, {fs[2]:.4f} rad], "
        f"q' = [{fs[3]:.4f}, {fs[4]:.4f}, {fs[5]:.4f}] at t = {s['final_time_s']:.2f} s",
        "messages          " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()),
    ]
    rtf = s.get("real_time_factor_min")
    if rtf is not None and s.get("mode", "realtime") == "realtime":
        lines.append(f"real-time factor  >= {rtf:.3f} (simulator/status)" + (
            "  WARNING: the machine did not keep up with real time; try --mode lockstep" if rtf < 0.95 else ""))
    return "\n".join(lines)
