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
    started from the command line on 127.0.0.1 (stopped after). Clusters are warmed up by a 4-run
    campaign first (imports, numba cache, controller design); their start-up is ``startup_s``.
    Columns: wall time, runs per second, and the overhead per run in CPU time: all the CPU the
    campaign took (client, scheduler, workers) per run against the CPU of one run alone in this
    process (``own_cpu_ms``); CPU, unlike wall time, does not depend on how busy the machine is.
big
    ``big`` runs (default 10,000 alone, 1,000 under run_all) on 2 local workers with ``--batch 20``:
    wall time (on this shared machine it says mostly how busy it was), and what 64 cores would take:
    the CPU per run with Dask (the LocalCluster 2 row, overhead included) times the runs, over 64
    workers (an estimate: it assumes the scheduler keeps up, which 20 runs per task make easy).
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


def own_cost(c: dict, n: int = 20) -> tuple[float, float]:
    """(wall s, CPU s) per run of run_one alone (simulation + metrics), in this process, after a
    warm-up."""
    ctl = c["controllers"][0]
    specs = draw_runs(c, evaluate._nominal(c), range(min(n + 2, c["runs"])))
    evaluate.run_one(c, ctl, specs[0])              # numba compilation, controller design
    evaluate.run_one(c, ctl, specs[1])
    started, cpu0 = time.perf_counter(), time.process_time()
    for s in specs[2:]:
        evaluate.run_one(c, ctl, s)
    n = max(1, len(specs) - 2)
    return (time.perf_counter() - started) / n, (time.process_time() - cpu0) / n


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


def _cpu(pids) -> float:
    """CPU seconds (user + system) used so far by this process and the processes ``pids``."""
    import psutil

    t = os.times()
    total = t.user + t.system
    for pid in pids:
        try:
            c = psutil.Process(pid).cpu_times()
            total += c.user + c.system
        except psutil.Error:
            pass
    return total


def _measure(c, warm, address, pids, batch=None) -> tuple[float, float]:
    """(wall s, CPU s of client + scheduler + workers) of campaign ``c`` on a warm cluster."""
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        evaluate.run_campaign(warm, out, scheduler=address, progress=False, figures=False,
                              log=lambda m: None)   # imports, numba cache, controller design
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        cpu0, started = _cpu(pids), time.perf_counter()
        evaluate.run_campaign(c, out, scheduler=address, progress=False, figures=False,
                              log=lambda m: None, batch=batch)
        return time.perf_counter() - started, _cpu(pids) - cpu0


def engines(runs: int = 200) -> tuple[list[dict], float]:
    """Each engine: wall time and runs/s on a warm cluster (start-up measured apart), and the overhead
    per run in CPU time: all the CPU the campaign took (this process with the client and, for the
    LocalCluster, the scheduler; the workers; the external scheduler) per run, against the CPU of
    one run alone (``own_cpu_ms``): independent of how busy the machine is, unlike wall times."""
    import logging

    from distributed import Client, LocalCluster

    c = campaign(runs)
    warm = campaign(4, seed=99)
    own_wall, own_cpu = own_cost(c)
    rows = []

    def row(engine, workers, wall, cpu, startup):
        rows.append({"engine": engine, "workers": workers, "runs": runs, "wall_s": wall,
                     "startup_s": startup, "runs_per_s": runs / wall,
                     "own_wall_ms": own_wall * 1e3, "own_cpu_ms": own_cpu * 1e3,
                     "cpu_per_run_ms": cpu / runs * 1e3, "overhead_per_run_cpu": cpu / runs / own_cpu - 1.0,
                     "load_average_1min": os.getloadavg()[0]})

    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        cpu0, started = _cpu([]), time.perf_counter()
        evaluate.run_campaign(c, out, workers=0, progress=False, figures=False, log=lambda m: None)
        row("in process (no Dask)", 1, time.perf_counter() - started, _cpu([]) - cpu0, 0.0)
    for w in (1, 2):
        started = time.perf_counter()
        with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            startup = time.perf_counter() - started
            pids = list(client.run(os.getpid).values())
            if w == 2:
                wall, cpu = _measure(c, warm, cluster.scheduler_address, pids, batch=1)
                row(f"LocalCluster {w}, 1 run per task", w, wall, cpu, startup)
            wall, cpu = _measure(c, warm, cluster.scheduler_address, pids)
        row(f"LocalCluster {w}, {evaluate.auto_batch(runs, w)} runs per task", w, wall, cpu, startup)
    if shutil.which("dask"):
        with ExternalCluster(2) as ext:
            wall, cpu = _measure(c, warm, ext.address, [p.pid for p in ext.procs])
        row(f"dask scheduler + 2 dask worker (CLI), {evaluate.auto_batch(runs, 2)} runs per task", 2, wall,
            cpu, ext.startup)
    return rows, own_cpu


def big(runs: int, rows: list[dict], own: float, workers: int = 2) -> list[dict]:
    c = campaign(runs, seed=2)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        started = time.perf_counter()
        s = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                  log=lambda m: None, batch=20)
        wall = time.perf_counter() - started
    e = s["controllers"]["lqr_upright"]
    # 64 cores: the CPU one run costs with Dask (LocalCluster 2 row: client, scheduler and workers
    # per run, which includes the per-task overhead) spread over 64 workers; wall time on a busy
    # machine says how busy it was, CPU time what the work costs
    cpu = {r["workers"]: r["cpu_per_run_ms"] / 1e3 for r in rows
           if r["engine"].startswith("LocalCluster 2,") and "1 run per task" not in r["engine"]}
    per_run_cpu = cpu.get(2, own)
    est64 = runs * per_run_cpu / 64
    return [{"runs": runs, "workers": workers, "batch": 20, "wall_s": wall,
             "load_average_1min": os.getloadavg()[0],
             "runs_per_s": runs / wall, "success_rate": e["success_rate"],
             "success_wilson95": "%.4f-%.4f" % tuple(e["success_rate_wilson95"]),
             "worker_wall_s_per_run": workers * wall / runs, "own_cpu_ms": own * 1e3,
             "dask_cpu_ms_per_run": per_run_cpu * 1e3,
             "estimate_64_cores_s": est64,
             "estimate_10000_runs_64_cores_s": 10000 * per_run_cpu / 64}]


def run(runs: int = 200, big_runs: int = 1000) -> dict:
    started = time.perf_counter()
    rows, own = engines(runs)
    out = {"engines": rows, "cores": os.cpu_count()}
    if big_runs:
        out["big"] = big(big_runs, rows, own)
    out["load_average_1min"] = os.getloadavg()[0]
    out["bench_seconds"] = time.perf_counter() - started
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run_all import print_result

    ap = argparse.ArgumentParser(description="cartpend evaluate throughput (see the module doc)")
    ap.add_argument("--runs", type=int, default=200, help="runs per engine (default 200)")
    ap.add_argument("--big", type=int, default=10000,
                    help="runs of the big campaign (default 10,000; 0: none)")
    a = ap.parse_args()
    print_result("bench_evaluate", run(a.runs, a.big))
