"""Throughput and overhead of ``cartpend evaluate`` (issue 14): components, engines, a big campaign.

Run through ``bench/run_all.py evaluate`` or alone: ``python bench/bench_evaluate.py [--runs N]
[--big N] [--big-workers W]`` (after ``. ./env.sh``). Nothing here is a test.

Campaign: lqr_upright on lab from random states near upright (cart +-5 cm, both arms +-0.1 rad, at
rest), +-10 % on every plant parameter, the bench noise, one period of delay, 5 s per run (1000
control periods, 5000 RK4 steps), success = upright for the last 2 s; stream per_run.

The run's own cost is the CPU time of its closed loop (``evaluate_run.simulate_spec``: the plant
steps and the controller calls), measured in the thread that runs it (``time.thread_time``), in the
same campaign as everything else: ``summary["cost"]["sim_cpu_s"]``. The overhead is all the CPU
the campaign took beyond that, in every process it used (client, scheduler, workers: psutil), over
the sum of the runs' own costs. Both are CPU times: on this shared machine wall times say mostly how
busy it was, while CPU times move much less (caches and clock still make the same run cost 20-40 %
more CPU at a load of 8 than alone, which is why both are measured in the same campaign).

Tables
------
components
    In this process, one after the other: the closed loop of a run (the own cost), then what a run
    adds to it: metrics and the row, the draws, a controller design (what building it every run
    would cost; the cache lookup instead), pickling the task's arguments and its rows both ways,
    appending the row to runs.csv; and on a warm LocalCluster of 1 worker with Dask's default
    settings and with ``evaluate_dask.DASK_CONFIG``: the CPU (every process) of an empty task and per
    second of an idle cluster. ``pct_of_run``: per run, as a fraction of the own cost.
engines
    The same ``runs`` runs on each engine: in this process (no Dask), LocalClusters of 1 and 2 worker
    processes (127.0.0.1, ``evaluate_dask.DASK_CONFIG``, runs per task by ``evaluate_dask.auto_batch``), 2
    workers with 1 run per task, 2 workers with Dask's default settings (the engine before this
    table), and an external ``dask scheduler`` + two ``dask worker`` processes started from the
    command line on 127.0.0.1 with ``evaluate_dask.dask_env()`` (stopped after). Clusters are warmed up by
    a 4-run campaign first (imports, numba cache, controller design); their start-up is
    ``startup_s``. Columns: wall time, runs per second, own cost per run, CPU per run of the whole
    campaign and the overhead: ``overhead`` = total / own - 1, split into ``in_task`` (metrics and
    rows, in the workers' run threads) and ``engine_part`` (everything else: draws, Dask, CSV, the
    event loops' timers). Of the latter, ``idle_part`` is the cluster's CPU per second when idle
    (``idle_cpu_ms_per_s``, measured on the warm cluster just before) times the wall time: it grows
    with how long a shared machine makes the runs take (``wall_per_worker_cpu``: wall time per CPU
    second of each worker, 1 when each worker has a core). ``overhead_unshared``: the same overhead
    with the idle part taken at a wall time of own cost / workers, i.e. each worker on a core of
    its own (an estimate from the measured parts). ``load_average_1min`` at the end of the row.
big
    ``big`` runs on ``big_workers`` local workers (default batch): wall time, runs per second, the
    same CPU accounting, and what a 64-core cluster would take (an estimate, see its columns).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import pathlib
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchlib import ROOT  # noqa: E402 (importing benchlib puts the workspace on sys.path)

from cartpend_bringup import evaluate, evaluate_dask, evaluate_table, evaluate_task  # noqa: E402
from cartpend_bringup.evaluate_campaign import nominal_plant  # noqa: E402
from cartpend_bringup.evaluate_run import draw_runs, simulate_spec  # noqa: E402

NEAR_UPRIGHT = {"centre": [0.0, math.pi, 0.0, 0.0, 0.0, 0.0], "half_width": [0.05, 0.1, 0.1, 0, 0, 0]}
QUIET = logging.CRITICAL      # the workers' heartbeat errors while a cluster closes


def campaign(runs: int, seed: int = 1) -> dict:
    return evaluate.load_campaign(None, preset="lab", controllers="lqr_upright", runs=runs, seed=seed,
                                  t_final=5.0, plant=0.1, noise=1.0, delay=1, initial=NEAR_UPRIGHT,
                                  criterion="final", within=None)


def _cpu(pids=()) -> float:
    """CPU seconds (user + system) used so far by this process and the processes ``pids``."""
    import psutil

    total = 0.0
    for pid in (os.getpid(), *pids):
        try:
            c = psutil.Process(pid).cpu_times()
            total += c.user + c.system
        except psutil.Error:
            pass
    return total


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _local_cluster(workers: int, lean: bool = True):
    """A LocalCluster like evaluate's (127.0.0.1, one thread per worker, evaluate_dask.DASK_CONFIG and its
    heartbeats: ``lean``) or with Dask's default settings; yields (cluster, client, worker pids,
    start-up s, start-up CPU s of every process)."""
    import dask
    import warnings
    from distributed import Client, LocalCluster

    started, cpu0 = time.perf_counter(), _cpu()
    with dask.config.set(evaluate_dask.DASK_CONFIG if lean else {}), \
            (evaluate_dask.slow_heartbeats() if lean else contextlib.nullcontext()), \
            warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, scheduler_port=0,
                               silence_logs=QUIET)
        client = Client(cluster)
        pids = list(client.run(os.getpid).values())
        try:
            yield cluster, client, pids, time.perf_counter() - started, _cpu(pids) - cpu0
        finally:
            evaluate_dask.close_cluster(client, cluster, pids)


class ExternalCluster:
    """``dask scheduler`` + N ``dask worker`` processes on 127.0.0.1 with evaluate_dask.dask_env(),
    stopped (by pid) on exit."""

    def __init__(self, workers: int = 2):
        self.workers, self.procs = workers, []

    def __enter__(self):
        port = _free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.log = open(os.devnull, "w")
        env = dict(os.environ, **evaluate_dask.dask_env())
        started, cpu0 = time.perf_counter(), _cpu()
        self.procs.append(subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port",
                                            str(port), "--no-dashboard"], stdout=self.log,
                                           stderr=subprocess.STDOUT, env=env))
        for i in range(self.workers):
            self.procs.append(subprocess.Popen(["dask", "worker", self.address, "--host", "127.0.0.1",
                                                "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                                "--name", f"bench{i}"], stdout=self.log,
                                               stderr=subprocess.STDOUT, env=env))
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(self.workers, timeout=120)
        self.startup = time.perf_counter() - started
        self.startup_cpu = _cpu(self.pids) - cpu0      # every process since it was started
        return self

    @property
    def pids(self):
        return [p.pid for p in self.procs]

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


# ---- components ----------------------------------------------------------------------------------

def _noop(i):
    return i


def _dask_rates(lean: bool, tasks: int = 300, idle_s: float = 8.0) -> tuple[float, float]:
    """(CPU ms of every process per empty task, CPU ms per second of the idle cluster) on a warm
    LocalCluster of 1 worker."""
    with _local_cluster(1, lean) as (cluster, client, pids, _, _cpu_s):
        client.gather(client.map(_noop, range(20), pure=False))      # warm
        time.sleep(1.0)
        cpu0, t0 = _cpu(pids), time.perf_counter()
        time.sleep(idle_s)
        idle = (_cpu(pids) - cpu0) / (time.perf_counter() - t0)
        cpu0 = _cpu(pids)
        client.gather(client.map(_noop, range(tasks), pure=False))
        per_task = (_cpu(pids) - cpu0) / tasks
    return per_task * 1e3, idle * 1e3


def components(n: int = 30) -> tuple[list[dict], dict]:
    """Per run, in this thread (CPU ms, median of ``n`` runs unless said): the own cost and what
    each part of the engine adds; the Dask rates of a 1-worker cluster, default and lean."""
    from cartpend_control.registry import make_controller as build

    c = campaign(200)
    ctl = c["controllers"][0]
    nominal = nominal_plant(c)
    tt = time.thread_time
    t0 = tt()
    specs = draw_runs(c, nominal, range(200))
    draw = (tt() - t0) / 200
    ctrl = evaluate_task.make_controller(c, ctl)
    evaluate_task.run_one(c, ctl, specs[0])                 # numba, design
    sim, extra = [], []
    for s in specs[1:n + 1]:
        t0 = tt()
        simulate_spec(c, s, ctrl, timing=[])
        sim.append(tt() - t0)
        row = evaluate_task.run_one(c, ctl, s)
        extra.append(row[evaluate_task.RUN_CPU] - row[evaluate_task.SIM_CPU])
    own = float(np.median(sim))
    t0 = tt()
    for _ in range(5):
        build(ctl["name"], ctl["params"], nominal, dt=c["dt"], force_limit=c["force_limit"],
              rail_length=c["rail_length"])
    design = (tt() - t0) / 5
    t0 = tt()
    for _ in range(1000):
        evaluate_task.make_controller(c, ctl)
    lookup = (tt() - t0) / 1000
    batch = 12
    rows = [evaluate_task.run_one(c, ctl, s) for s in specs[:batch]]
    t0 = tt()
    for _ in range(50):
        pickle.loads(pickle.dumps((c, ctl, specs[:batch], None), protocol=5))
        pickle.loads(pickle.dumps(rows, protocol=5))
    pick = (tt() - t0) / 50 / batch
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        f = evaluate_table.RunsFile(pathlib.Path(out) / "runs.csv", evaluate_table.columns(c), False)
        t0 = tt()
        for i in range(200):
            f.append(dict(rows[i % batch], run=i))
        csv_row = (tt() - t0) / 200
        f.close()
    ms = 1e3
    out = [("closed loop of one run (the own cost)", own * ms, "per run"),
           ("metrics and row (run_one beyond the closed loop)", float(np.median(extra)) * ms, "per run"),
           ("draws (evaluate_run.draw_runs, in the client)", draw * ms, "per run"),
           ("controller design (if built every run)", design * ms, "per run, avoided: cached"),
           ("controller cache lookup (instead)", lookup * ms, "per run"),
           (f"pickle arguments and rows both ways ({batch} per task)", pick * ms, "per run"),
           ("append and flush the runs.csv row", csv_row * ms, "per run")]
    rates = {}
    for lean in (False, True):
        task_ms, idle_ms = _dask_rates(lean)
        name = "evaluate.DASK_CONFIG" if lean else "Dask defaults"
        out.append((f"Dask task, empty, every process ({name})", task_ms, "per task"))
        out.append((f"idle 1-worker LocalCluster, every process ({name})", idle_ms, "per second"))
        rates[lean] = (task_ms, idle_ms)
    table = [{"component": k, "cpu_ms": v, "unit": u,
              "pct_of_run": (v / (own * ms) if u == "per run" else
                             v / batch / (own * ms) if u == "per task" else
                             v / 1e3 if u == "per second" else math.nan)}
             for k, v, u in out]
    # per second: the fraction of a core of one busy worker, i.e. of the own cost when the worker has
    # a core to itself; on a shared core stretch it by the wall time per CPU second
    return table, {"own_ms": own * ms, "rates": rates}


# ---- engines -------------------------------------------------------------------------------------

def _measure(c, warm, address, pids, batch=None, idle_s: float = 6.0) -> tuple:
    """(wall s, CPU s of client + scheduler + workers, summary, idle CPU s per s, CPU s of the
    warm-up campaign) of campaign ``c`` on a warm cluster; the idle rate measured for ``idle_s``
    between the warm-up and the campaign."""
    cpu_w = _cpu(pids)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        evaluate.run_campaign(warm, out, scheduler=address, progress=False, figures=False,
                              log=lambda m: None)   # imports, numba cache, controller design
    warm_cpu = _cpu(pids) - cpu_w
    from distributed import Client

    with Client(address, timeout=60):                 # a client is connected during the campaign too
        time.sleep(1.0)
        cpu0, started = _cpu(pids), time.perf_counter()
        time.sleep(idle_s)
        idle = (_cpu(pids) - cpu0) / (time.perf_counter() - started)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        cpu0, started = _cpu(pids), time.perf_counter()
        s = evaluate.run_campaign(c, out, scheduler=address, progress=False, figures=False,
                                  log=lambda m: None, batch=batch)
        return time.perf_counter() - started, _cpu(pids) - cpu0, s, idle, warm_cpu


def _row(engine, workers, runs, wall, cpu, s, startup, idle=0.0, startup_cpu=0.0) -> dict:
    """One engine: the measured overhead, and the same with the idle part (``idle`` CPU s per s of
    the cluster, times the wall time) taken at the wall time the runs need when each worker has a
    core to itself (own cost / workers): what the overhead is on a machine that is not shared."""
    cost = s["cost"]
    own, whole = cost["sim_cpu_s"], cost["run_cpu_s"]
    busy = max(1, workers)
    unshared = (cpu - idle * wall + idle * whole / busy) / own - 1.0
    return {"engine": engine, "workers": workers, "runs": runs,
            "runs_per_task": ", ".join(map(str, cost["runs_per_task"].values())) or "-",
            "tasks": cost["tasks"], "wall_s": wall, "startup_s": startup,
            "startup_cpu_s": startup_cpu, "startup_pct_of_own": startup_cpu / own,
            "runs_per_s": runs / wall,
            "own_cpu_ms_per_run": own / runs * 1e3, "cpu_ms_per_run": cpu / runs * 1e3,
            "overhead": cpu / own - 1.0, "in_task": (whole - own) / own,
            "engine_part": (cpu - whole) / own, "idle_cpu_ms_per_s": idle * 1e3,
            "idle_part": idle * wall / own, "overhead_unshared": unshared,
            "wall_per_worker_cpu": wall * busy / whole,
            "load_average_1min": os.getloadavg()[0]}


#: the rows of the engines table (``--engines``); the default: the issue's four
ENGINES = {"inproc": (0, True, None, "in process (no Dask)"),
           "local1": (1, True, None, "LocalCluster 1"),
           "local2": (2, True, None, "LocalCluster 2"),
           "local2_batch1": (2, True, 1, "LocalCluster 2, 1 run per task"),
           "local2_defaults": (2, False, None, "LocalCluster 2, Dask's default settings"),
           "cli2": (2, True, None, "dask scheduler + 2 dask worker (CLI)")}
DEFAULT_ENGINES = ("inproc", "local1", "local2", "cli2")


def engines(runs: int = 200, which=DEFAULT_ENGINES) -> list[dict]:
    """The rows ``which`` (keys of :data:`ENGINES`), in that order. ``startup_cpu_s``: the CPU of
    every process of the cluster from its start through the warm-up campaign (imports, numba,
    design): the fixed cost a campaign pays once."""
    unknown = set(which) - set(ENGINES)
    if unknown:
        raise SystemExit(f"bench_evaluate: unknown engines {sorted(unknown)}; valid: {', '.join(ENGINES)}")
    c = campaign(runs)
    warm = campaign(4, seed=99)
    rows = []
    for key in which:
        w, lean, batch, name = ENGINES[key]
        if key == "inproc":
            with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
                cpu_w = _cpu()
                evaluate.run_campaign(warm, out, workers=0, progress=False, figures=False,
                                      log=lambda m: None)
                warm_cpu = _cpu() - cpu_w
            with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
                cpu0, started = _cpu(), time.perf_counter()
                s = evaluate.run_campaign(c, out, workers=0, progress=False, figures=False,
                                          log=lambda m: None)
                rows.append(_row(name, 0, runs, time.perf_counter() - started, _cpu() - cpu0, s, 0.0,
                                 startup_cpu=warm_cpu))
        elif key == "cli2":
            if not shutil.which("dask"):
                continue
            with ExternalCluster(2) as ext:
                wall, cpu, s, idle, warm_cpu = _measure(c, warm, ext.address, ext.pids)
                rows.append(_row(name, 2, runs, wall, cpu, s, ext.startup, idle,
                                 ext.startup_cpu + warm_cpu))
        else:
            with _local_cluster(w, lean) as (cluster, client, pids, startup, startup_cpu):
                wall, cpu, s, idle, warm_cpu = _measure(c, warm, cluster.scheduler_address, pids, batch)
            rows.append(_row(name, w, runs, wall, cpu, s, startup, idle, startup_cpu + warm_cpu))
        print(rows[-1], flush=True)
    return rows


def big(runs: int, workers: int, rows: list[dict]) -> list[dict]:
    """``runs`` runs on ``workers`` local workers through run_campaign (cluster start-up included),
    and the estimate for 64 cores."""
    import psutil

    c = campaign(runs, seed=2)
    me = psutil.Process()
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_eval_") as out:
        cpu0, started = _cpu(), time.perf_counter()
        kids0 = me.cpu_times().children_user + me.cpu_times().children_system
        s = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                  log=lambda m: None)
        wall = time.perf_counter() - started
        t = me.cpu_times()
        cpu = _cpu() - cpu0 + (t.children_user + t.children_system - kids0)  # the reaped workers
    e = s["controllers"]["lqr_upright"]
    cost = s["cost"]
    per_run = cpu / runs
    # 64 cores: the CPU a run costs here with everything (own cost and overhead, this campaign),
    # over 64 single-thread workers, plus the start-up of a cluster and the tail (one task)
    task_s = per_run * cost["runs"] / max(1, cost["tasks"])
    scaling = {r["workers"]: r["runs_per_s"] for r in rows if r["engine"] in ("LocalCluster 1",
                                                                               "LocalCluster 2")}
    return [{"runs": runs, "workers": workers, "runs_per_task": cost["runs_per_task"]["lqr_upright"],
             "run_cost_probe_ms": cost.get("run_cost_probe_s", {}).get("lqr_upright", math.nan) * 1e3,
             "tasks": cost["tasks"], "wall_s": wall, "runs_per_s": runs / wall,
             "success_rate": e["success_rate"],
             "success_wilson95": "%.4f-%.4f" % tuple(e["success_rate_wilson95"]),
             "own_cpu_ms_per_run": cost["sim_cpu_s"] / runs * 1e3, "cpu_ms_per_run": per_run * 1e3,
             "overhead": cpu / cost["sim_cpu_s"] - 1.0,
             "worker_wall_s_per_cpu_s": workers * wall / cpu,
             "scaling_1_to_2_workers": (scaling[2] / scaling[1]) if len(scaling) == 2 else math.nan,
             "task_cpu_s": task_s,
             "estimate_64_cores_s": runs * per_run / 64 + task_s,
             "tasks_per_s_at_64_cores": 64 / task_s if task_s > 0 else math.nan,
             "load_average_1min": os.getloadavg()[0]}]


def run(runs: int = 200, big_runs: int = 1000, big_workers: int = 2, tables=("components", "engines",
                                                                              "big"),
        which=DEFAULT_ENGINES) -> dict:
    started = time.perf_counter()
    out = {"cores": os.cpu_count()}
    if "components" in tables:
        out["components"], _ = components()
    rows = engines(runs, which) if "engines" in tables else []
    if rows:
        out["engines"] = rows
    if big_runs and "big" in tables:
        out["big"] = big(big_runs, big_workers, rows)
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
    ap.add_argument("--big-workers", type=int, default=2, help="local workers of the big campaign")
    ap.add_argument("--tables", default="components,engines,big",
                    help="comma separated: components, engines, big (default all)")
    ap.add_argument("--engines", default=",".join(DEFAULT_ENGINES),
                    help=f"rows of the engines table, comma separated, of {', '.join(ENGINES)} "
                         f"(default {','.join(DEFAULT_ENGINES)})")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "bench_evaluate.json",
                    help="also write the tables here (default bench/results/bench_evaluate.json)")
    a = ap.parse_args()
    result = run(a.runs, a.big, a.big_workers, tuple(a.tables.split(",")), tuple(a.engines.split(",")))
    print_result("bench_evaluate", result)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(f"wrote {a.json}")
