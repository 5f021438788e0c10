"""Throughput of ``cartpend evaluate`` (issue 14): engines, overhead per run, a 10,000-run campaign.

Run through ``bench/run_all.py evaluate`` or alone: ``python bench/bench_evaluate.py [--runs N]
[--big N]`` (after ``. ./env.sh``). Nothing here is a test.

Campaign: lqr_upright on lab from random states near upright (cart +-5 cm, both arms +-0.1 rad, at
rest), +-10 % on every plant parameter, the bench noise, one period of delay, 5 s per run (1000
control periods, 5000 RK4 steps), success = upright for the last 2 s; stream per_run.

Tables
------
engines
    The same ``runs`` runs on each engine: in this process (no Dask), a LocalCluster of 1 and of 2
    worker processes (127.0.0.1), and an external ``dask scheduler`` + two ``dask worker`` processes
    started from the command line on 127.0.0.1 (stopped after). Columns: wall time of the campaign
    (s, cluster start-up included, measured apart in ``startup_s``), runs per second, and the
    overhead per run: ``workers x (wall - startup) / runs`` against the run's own cost (the
    simulation and metrics of one run timed alone in this process, ``own_cost_ms``).
big
    ``big`` runs (default 10,000 alone, 1,000 under run_all) on 2 local workers with ``--batch 20``;
    wall time and the time a 64-core cluster would take, from the measured per-run cost and the
    measured 1 -> 2 worker scaling (an estimate, not a measurement).
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent
for _pkg in ("cartpend_sim", "cartpend_control", "cartpend_bringup"):
    _src = str(_ROOT / "ros2_ws" / "src" / _pkg)
    if _src not in sys.path:
        sys.path.append(_src)

from cartpend_bringup import evaluate  # noqa: E402
from cartpend_bringup.evaluate_run import draw_runs  # noqa: E402

NEAR_UPRIGHT = {"centre": [0.0, math.pi, 0.0, 0.0, 0.0, 0.0], "half_width": [0.05, 0.1, 0.1, 0, 0, 0]}


def campaign(runs: int, seed: int = 1) -> dict:
    return evaluate.load_campaign(None, preset="lab", controllers="lqr_upright", runs=runs, seed=seed,
                                  t_final=5.0, plant=0.1, noise=1.0, delay=1, initial=NEAR_UPRIGHT,
                                  criterion="final", within=None)


def own_cost(c: dict, n: int = 20) -> float:
    """Seconds per run of run_one alone (simulation + metrics), in this process, after a warm-up."""
    ctl = c["controllers"][0]
    specs = draw_runs(c, evaluate._nominal(c), range(min(n + 2, c["runs"])))
    evaluate.run_one(c, ctl, specs[0])              # numba compilation, controller design
    evaluate.run_one(c, ctl, specs[1])
    started = time.perf_counter()
    for s in specs[2:]:
        evaluate.run_one(c, ctl, s)
    return (time.perf_counter() - started) / max(1, len(specs) - 2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ExternalCluster:
    """``dask scheduler`` + N ``dask worker`` processes on 127.0.0.1, stopped on exit."""

    def __init__(self, workers: int = 2):
        self.workers, self.procs = workers, []

    def __enter__(self):
        port = _free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.log = open(os.devnull, "w")
        self.procs.append(subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port",
                                            str(port), "--no-dashboard"], stdout=self.log,
                                           stderr=subprocess.STDOUT))
        for i in range(self.workers):
            self.procs.append(subprocess.Popen(["dask", "worker", self.address, "--host", "127.0.0.1",
                                                "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                                "--name", f"bench{i}"], stdout=self.log,
                                               stderr=subprocess.STDOUT))
        from distributed import Client

        started = time.perf_counter()
        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(self.workers, timeout=120)
        self.startup = time.perf_counter() - started
        return self

    def __exit__(self, *exc):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
        self.log.close()


def _local_startup(workers: int) -> float:
    import logging

    from distributed import Client, LocalCluster

    started = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster):
        pass
    return time.perf_counter() - started


def _timed(c, **kw) -> float:
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        started = time.perf_counter()
        evaluate.run_campaign(c, out, progress=False, figures=False, log=lambda m: None, **kw)
        return time.perf_counter() - started


def engines(runs: int = 200) -> tuple[list[dict], float]:
    c = campaign(runs)
    own = own_cost(c)
    rows = []

    def row(engine, workers, wall, startup):
        busy = workers * (wall - startup) / runs
        rows.append({"engine": engine, "workers": workers, "runs": runs, "wall_s": wall,
                     "startup_s": startup, "runs_per_s": runs / wall,
                     "runs_per_s_after_startup": runs / (wall - startup),
                     "own_cost_ms": own * 1e3, "cost_per_run_ms": busy * 1e3,
                     "overhead_per_run": busy / own - 1.0,
                     "load_average_1min": os.getloadavg()[0]})

    row("in process (no Dask)", 1, _timed(c, workers=0), 0.0)
    for w in (1, 2):
        startup = _local_startup(w)
        row(f"LocalCluster {w}", w, _timed(c, workers=w), startup)
    if shutil.which("dask"):
        with ExternalCluster(2) as ext:
            wall = _timed(c, scheduler=ext.address)
        row("dask scheduler + 2 dask worker (CLI)", 2, wall, 0.0)
    return rows, own


def big(runs: int, rows: list[dict], own: float, workers: int = 2) -> list[dict]:
    c = campaign(runs, seed=2)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        started = time.perf_counter()
        s = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                  log=lambda m: None, batch=20)
        wall = time.perf_counter() - started
    e = s["controllers"]["lqr_upright"]
    rate = {r["workers"]: r["runs_per_s_after_startup"] for r in rows if r["engine"].startswith("Local")}
    eff = rate[2] / (2 * rate[1]) if 1 in rate and 2 in rate else math.nan
    per_run = workers * wall / runs                       # s of one worker per run, measured here
    est64 = runs * per_run / (64 * min(1.0, eff)) if math.isfinite(eff) else math.nan
    return [{"runs": runs, "workers": workers, "batch": 20, "wall_s": wall,
             "load_average_1min": os.getloadavg()[0],
             "runs_per_s": runs / wall, "success_rate": e["success_rate"],
             "success_wilson95": "%.4f-%.4f" % tuple(e["success_rate_wilson95"]),
             "worker_s_per_run": per_run, "own_cost_ms": own * 1e3,
             "scaling_1_to_2_workers": eff,
             "estimate_64_cores_s": est64,
             "estimate_10000_runs_64_cores_s": 10000 * per_run / (64 * min(1.0, eff))
             if math.isfinite(eff) else math.nan}]


def run(runs: int = 200, big_runs: int = 1000) -> dict:
    started = time.perf_counter()
    rows, own = engines(runs)
    out = {"engines": rows, "big": big(big_runs, rows, own), "cores": os.cpu_count(),
           "load_average_1min": os.getloadavg()[0]}
    out["bench_seconds"] = time.perf_counter() - started
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run_all import print_result

    ap = argparse.ArgumentParser(description="cartpend evaluate throughput (see the module doc)")
    ap.add_argument("--runs", type=int, default=200, help="runs per engine (default 200)")
    ap.add_argument("--big", type=int, default=10000, help="runs of the big campaign (default 10,000)")
    a = ap.parse_args()
    print_result("bench_evaluate", run(a.runs, a.big))
