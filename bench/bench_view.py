#!/usr/bin/env python3
"""Benchmark of ``cartpend view``: its frame rate from a 500 Hz stream, and what it costs the control loop.

Two parts, every process on LOCALHOST discovery and a domain id of this run (150..199, as bench_realtime):

``fps``      the simulator alone on the lab preset in realtime (joint_states at 500 Hz) and
             ``cartpend view --headless`` (Agg, the window's drawing without the window) beside it:
             uncapped (``--fps 0``, as fast as it draws: the headroom) and at its default 30 fps with its
             default ``--nice 10``; frames per second and the states received, drawn and dropped, from
             the viewer's own counters (``--stats``).
``loop``     the closed loop of bench_realtime (``closed_loop``: simulator and controller as the
             installed executables, an observer process timing state-to-command at receive), with the
             view closed and open (headless, 30 fps, nice 10), interleaved run by run so that the drifting
             load of a shared machine hits both alike: p50 / p99 of the latency, commands per period,
             the nodes' CPU, and the view's frames per second in that run.

``python bench/bench_view.py [--runs N] [--duration S] [--controller NAME]`` or bench/run_all.py
(``run() -> dict``).  The figures go to docs/cli.md ("Live view").
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

import benchlib
import bench_realtime

QUICK = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")






def start_view(domain: int, stats: pathlib.Path, fps: float = 30.0, nice: int = 10,
               duration: float | None = None, log=None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "cartpend_bringup.view", "--headless", "--fps", repr(fps), "--nice", str(nice),
           "--stats", str(stats)] + (["--duration", repr(duration)] if duration else [])
    return subprocess.Popen(cmd, env=benchlib.local_env(domain, display=False), stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)


def stop_view(proc: subprocess.Popen, stats: pathlib.Path) -> dict:
    benchlib.stop(proc, 15.0)
    try:
        return json.loads(stats.read_text())
    except (OSError, ValueError):
        return {}


def view_fps(domain: int, fps: float, nice: int, duration: float, tmp: pathlib.Path) -> dict:
    """The view beside the realtime simulator alone: its counters over ``duration`` s of drawing."""
    env = benchlib.local_env(domain, display=False)
    sim = subprocess.Popen([benchlib.executable("cartpend_sim", "simulator"), "--ros-args",
                            "--params-file", str(bench_realtime.PRESET), "-p", "mode:=realtime"],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    stats = tmp / f"fps_{fps:g}_{nice}.json"
    stats.unlink(missing_ok=True)
    try:
        # the view counts from its first frame; give it the simulator's start-up and its own on top
        view = start_view(domain, stats, fps=fps, nice=nice, duration=duration + 12.0,
                          log=open(tmp / f"view_{fps:g}.log", "w"))
        view.wait(timeout=duration + 120.0)
        out = stop_view(view, stats)
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
    return out


def run(runs: int | None = None, duration: float | None = None, controller: str = "trajopt_swingup",
        fps_duration: float | None = None, view_nice=(10,)) -> dict:
    """The fps rows, then per run the closed loop with the view closed and open at each ``view_nice``
    (interleaved), and a summary per case."""
    runs = runs or 2
    duration = duration or (6.0 if QUICK else 8.0)
    fps_duration = fps_duration or (5.0 if QUICK else 10.0)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_view_"))
    domain = 150 + os.getpid() % 50
    fps_rows = []
    for want, nice in ((0.0, 0), (30.0, 10)):
        domain = 150 + (domain - 149) % 50
        s = view_fps(domain, want, nice, fps_duration, tmp)
        fps_rows.append({"view": "uncapped" if not want else f"--fps {want:g}", "nice": nice,
                         "fps": s.get("fps"), "frames": s.get("frames"), "wall_s": s.get("wall_s"),
                         "states_per_s": round(s["states_received"] / s["wall_s"], 1) if s.get("wall_s") else None,
                         "drawn": s.get("states_drawn"), "dropped": s.get("states_dropped"),
                         "load1": round(os.getloadavg()[0], 2)})
        print(json.dumps(fps_rows[-1]), flush=True)
    loop_rows = []
    cmd = [benchlib.executable("cartpend_control", "controller")]
    cases = [None, *view_nice]         # None: the view closed; else the view open at that nice value
    for i in range(runs):
        for nice in cases:
            view_open = nice is not None
            domain = 150 + (domain - 149) % 50
            stats = tmp / f"loop_{i}_{nice}.json"
            stats.unlink(missing_ok=True)
            view = start_view(domain, stats, nice=nice, log=open(tmp / f"loop_view_{i}_{nice}.log", "w")) \
                if view_open else None
            try:
                row = bench_realtime.closed_loop(cmd, driver_seed=None, hogs=0, duration=duration, domain=domain,
                                                 controller=controller)
            except RuntimeError as exc:
                row = {"success": False, "error": str(exc)[-300:]}
            finally:
                vs = stop_view(view, stats) if view is not None else {}
            loop_rows.append({"view": f"open, nice {nice}" if view_open else "closed", "run": i,
                              "lat_p50_ms": row.get("lat_p50_ms"), "lat_p99_ms": row.get("lat_p99_ms"),
                              "cmd_per_period": row.get("cmd_per_period"), "cpu_ctrl": row.get("cpu_ctrl"),
                              "cpu_sim": row.get("cpu_sim"), "success": row.get("success"),
                              "view_fps": vs.get("fps"), "load1": row.get("load1"),
                              **({"error": row["error"]} if "error" in row else {})})
            print(json.dumps(loop_rows[-1]), flush=True)
    summary = []
    for state in ["closed"] + [f"open, nice {n}" for n in view_nice]:
        sel = [r for r in loop_rows if r["view"] == state and r.get("lat_p99_ms") is not None]
        if not sel:
            continue
        summary.append({"view": state, "runs": len(sel),
                        "lat_p50_ms_median": round(float(np.median([r["lat_p50_ms"] for r in sel])), 3),
                        "lat_p99_ms_median": round(float(np.median([r["lat_p99_ms"] for r in sel])), 3),
                        "lat_p99_ms_max": round(float(np.max([r["lat_p99_ms"] for r in sel])), 3),
                        "cmd_per_period": round(float(np.median([r["cmd_per_period"] for r in sel])), 3),
                        "success": f"{sum(bool(r['success']) for r in sel)}/{len(sel)}",
                        "view_fps": (round(float(np.median([r["view_fps"] for r in sel if r["view_fps"]])), 1)
                                     if any(r["view_fps"] for r in sel) else None)})
    return {"fps": fps_rows, "loop_summary": summary, "loop_runs": loop_rows, "controller": controller,
            "duration_s": duration, "load_note": "load1 per row; the machine is shared, compare rows of one run"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=None, help="closed-loop runs per case (default 2)")
    ap.add_argument("--duration", type=float, default=None, help="s of each closed-loop run (default 8)")
    ap.add_argument("--fps-duration", type=float, default=None, help="s of each fps measurement (default 10)")
    ap.add_argument("--controller", default="trajopt_swingup")
    ap.add_argument("--view-nice", default="10", help="nice values of the open view, comma-separated (default 10)")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    res = run(a.runs, a.duration, a.controller, a.fps_duration, tuple(int(n) for n in a.view_nice.split(",")))
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from run_all import format_table
    print(format_table(res["fps"]))
    if res["loop_summary"]:
        print(format_table(res["loop_summary"]))
    print(f"({time.monotonic() - t0:.0f} s)")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
