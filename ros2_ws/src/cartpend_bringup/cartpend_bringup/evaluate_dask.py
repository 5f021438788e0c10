"""The Dask engine of ``cartpend evaluate``: a LocalCluster or an existing cluster, the task sizes,
a lost connection retried, and a clean close.

:func:`run_dask_retrying` runs the tasks of a campaign (:func:`cartpend_bringup.evaluate_task.run_batch`,
:func:`auto_batch` runs each, sized by :func:`run_cost`) on the cluster of :func:`connect` and hands
every finished task's rows to the caller; when the connection to the scheduler is lost it starts
again on the runs not yet on disk (:data:`RECONNECTS` times). :data:`DASK_CONFIG` and
:func:`slow_heartbeats` keep an idle cluster's timers cheap; :func:`dask_env` gives the same settings
to a cluster started with the ``dask`` command line; :func:`close_cluster` closes a client and its
LocalCluster, killing a worker that does not exit. The figures behind every setting: docs/evaluate.md
("Engine") and bench/bench_evaluate.py.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import pathlib
import time

from cartpend_bringup.evaluate_campaign import CampaignError, nominal_plant
from cartpend_bringup.evaluate_run import closed_loop, n_steps
from cartpend_bringup.evaluate_task import make_controller, run_batch

#: Dask settings for a campaign (the cluster and the client). Dask's defaults sample every worker's
#: stack every 10 ms for its profiler, check each event loop every 20 ms, the memory every 100 ms
#: and the system every 500 ms: some 60 ms of CPU per second for a 1-worker LocalCluster on this
#: machine, idle, against 12 ms with these (bench_evaluate, components), i.e. 6 % against 1 % of
#: a worker's core. None of it serves a batch of closed loops (no dashboard, no spilling, tasks of
#: equal size: no work stealing, no replicas to manage). A LocalCluster gets them; workers and
#: schedulers started with ``dask worker`` / ``dask scheduler`` from the environment of
#: :func:`dask_env`.
DASK_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.tick.cycle": "5s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.work-stealing": False,
    "distributed.scheduler.active-memory-manager.start": False,
    "distributed.client.scheduler-info-interval": "10s",
    # a process starved on a loaded machine is not a dead peer: Dask's 30 s are minutes here
    "distributed.comm.timeouts.connect": "120s",
    "distributed.comm.timeouts.tcp": "300s",
}
#: times :func:`run_dask_retrying` (the engine of ``run_campaign``) starts again (a new LocalCluster
#: or connection) on the runs not yet done when the connection to the scheduler is lost
RECONNECTS = 3
#: heartbeat period (s) of the workers of a LocalCluster: Dask's scheduler asks for 0.5 s up to 10
#: workers, 2 s from 50 (its ``heartbeat_interval``, which has no setting); 2 s halves the idle
#: CPU of a small cluster again (bench_evaluate). A dead worker is noticed by its closed connection,
#: not by a missed heartbeat (its time to live stays 5 min).
HEARTBEAT_S = 2.0
#: seconds of work per Dask task that :func:`auto_batch` aims at. A task of closed loops costs the
#: client, the scheduler and its worker some 28 ms of CPU beyond its runs (bench_evaluate; an empty
#: task 4 ms: the rest is the rows it returns, sized, serialised and fetched): 3 % of a 1 s task
#: (a campaign of cheap runs measured 10.3 % at 10 runs per task against 4.3 % at 150, in all),
#: 0.6 % of a 5 s one
TASK_TARGET_S = 5.0
#: :func:`auto_batch` gives every worker at least this many tasks (a short tail, a live progress
#: bar, little lost with a killed worker)
TASKS_PER_WORKER = 4


def default_workers() -> int:
    """Worker processes of a LocalCluster by default: one per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def slow_heartbeats(seconds: float = HEARTBEAT_S):
    """Within: the schedulers of this process (a LocalCluster's) ask their workers for heartbeats no
    more often than every ``seconds`` (Dask's module function replaced, then restored)."""
    try:
        import distributed.scheduler as sched
    except ImportError:  # pragma: no cover
        yield
        return
    orig = getattr(sched, "heartbeat_interval", None)
    if not callable(orig):      # another Dask: its own heartbeats
        yield
        return
    sched.heartbeat_interval = lambda n: max(orig(n), seconds)
    try:
        yield
    finally:
        sched.heartbeat_interval = orig


def dask_env() -> dict:
    """:data:`DASK_CONFIG` as the environment variables a ``dask scheduler`` / ``dask worker`` reads."""
    out = {}
    for key, value in DASK_CONFIG.items():
        name = "DASK_" + "__".join(part.upper().replace("-", "_") for part in key.split("."))
        out[name] = str(value)
    return out


def connect(scheduler: str | None, scheduler_file: str | None, workers: int, timeout: float):
    """(client, cluster or None): an existing cluster, or a LocalCluster on 127.0.0.1 only."""
    from distributed import Client, LocalCluster

    if scheduler or scheduler_file:
        where = scheduler or f"scheduler file {scheduler_file}"
        if scheduler_file and not pathlib.Path(scheduler_file).is_file():
            raise CampaignError(f"scheduler file {scheduler_file} does not exist")
        try:
            if scheduler:
                client = Client(scheduler, timeout=timeout)
            else:
                client = Client(scheduler_file=scheduler_file, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {where} within {timeout:g} s "
                                f"({type(exc).__name__}: {exc})") from None
        return client, None
    import warnings

    with warnings.catch_warnings():
        # no dashboard; the scheduler's small HTTP server (health, metrics) takes a free port on
        # 127.0.0.1 when 8787 is taken, and says so: not worth a warning here
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, scheduler_port=0,
                               silence_logs=logging.ERROR)
    return Client(cluster), cluster


def close_cluster(client, cluster, pids) -> None:
    """Close the client and the LocalCluster; on a loaded machine a worker can take longer to exit
    than the nanny waits (TimeoutError after a finished campaign): then its process is killed."""
    quiet = [logging.getLogger(n) for n in ("tornado.application", "distributed")]
    levels = [q.level for q in quiet]
    for q in quiet:             # the same timeout, logged with its traceback by the event loop
        q.setLevel(logging.CRITICAL)
    try:
        for closing in (client, cluster):
            if closing is None:
                continue
            try:
                closing.close()
            except Exception:  # noqa: BLE001 - the runs are on disk: a slow shutdown fails nothing
                pass
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)
    if pids:
        import psutil

        for pid in pids:
            try:
                proc = psutil.Process(pid)
                if proc.ppid() == os.getpid():        # a worker this process started, still there
                    proc.kill()
            except psutil.Error:
                pass


def run_cost(c: dict, ctl: dict, periods: int = 200, budget_s: float = 0.3) -> float:
    """Estimated CPU seconds of one run of ``ctl``: its closed loop on the nominal plant for 5 and
    for ``periods`` control periods in this thread; the difference gives the cost per period (the
    least of up to 3 tries within ``budget_s``: CPU time only grows with disturbances), the rest the
    cost of starting a run (plant, reset), and the estimate is start + the periods of a run.
    Sizes the Dask tasks only (:func:`auto_batch`); NaN when it cannot be measured."""
    init = c["initial"]
    x0 = init["cycle"][0] if "cycle" in init else init["centre"]
    kw = dict(dt=c["dt"], substeps=c["substeps"], force_limit=c["force_limit"],
              rail=c["rail_length"], x0=x0)
    short, tries, spent = 5, [], 0.0
    try:
        ctrl = make_controller(c, ctl)
        closed_loop(nominal_plant(c), ctrl, 2 * c["dt"], **kw)             # warm-up (numba, caches)
        while len(tries) < 3 and (not tries or spent < budget_s):
            started = time.thread_time()
            closed_loop(nominal_plant(c), ctrl, short * c["dt"], **kw)
            t_short = time.thread_time() - started
            started = time.thread_time()
            closed_loop(nominal_plant(c), ctrl, periods * c["dt"], **kw)
            t_long = time.thread_time() - started
            spent += t_short + t_long
            tries.append((t_long - t_short, t_short))
    except Exception:  # noqa: BLE001 - only a task size: the default then
        return math.nan
    diff, t_short = min(tries)
    per_period = diff / (periods - short)
    if not per_period > 0:
        return spent / len(tries) / (periods + short) * n_steps(c)
    return max(0.0, t_short - short * per_period) + per_period * n_steps(c)


def auto_batch(runs: int, workers: int, run_cost_s: float | None = None) -> int:
    """Runs per task by default: about :data:`TASK_TARGET_S` of work (``run_cost_s`` the CPU of one
    run, :func:`run_cost`; unknown: 20 runs), at most ``runs / (TASKS_PER_WORKER workers)`` so that
    every worker gets some tasks (a short tail, progress, little lost with a killed worker), at
    least 1."""
    cap = max(1, runs // (TASKS_PER_WORKER * max(1, workers)))
    if run_cost_s is not None and math.isfinite(run_cost_s) and run_cost_s > 0:
        want = math.ceil(TASK_TARGET_S / run_cost_s)
    else:
        want = 20
    return max(1, min(cap, want))


def run_dask(c, todo, specs, collect, cost, n_workers, scheduler, scheduler_file, timeout, t_min,
             batch) -> str:
    """Run the ``todo`` runs ((controller, run index) pairs; their RunSpecs in ``specs``) of campaign
    ``c`` on Dask, once: a LocalCluster of ``n_workers`` processes, or the cluster of ``scheduler`` /
    ``scheduler_file`` (``timeout`` s to reach it). ``batch`` runs per task (None: :func:`auto_batch`
    per controller). Every finished task's rows go to ``collect`` as they come; ``cost`` gets the
    tasks, the runs per task and the cost probes. Returns the engine's description (summary.json)."""
    import dask
    from distributed import as_completed

    local = not (scheduler or scheduler_file)
    with dask.config.set(DASK_CONFIG), (slow_heartbeats() if local else contextlib.nullcontext()):
        client, cluster = connect(scheduler, scheduler_file, n_workers, timeout)
        pids = list(client.run(os.getpid).values()) if cluster is not None else []
        try:
            n = n_workers if cluster is not None else len(client.scheduler_info().get("workers", {}))
            groups: list[tuple[dict, list]] = []
            for ctl in c["controllers"]:
                idx = [i for cc, i in todo if cc is ctl]
                if not idx:
                    continue
                probe = math.nan if batch else run_cost(c, ctl)
                b = batch or auto_batch(len(idx), n, probe)
                cost["runs_per_task"][ctl["label"]] = b
                cost.setdefault("run_cost_probe_s", {})[ctl["label"]] = probe
                for j in range(0, len(idx), b):
                    groups.append((ctl, [specs[i] for i in idx[j:j + b]]))
            cost["tasks"] += len(groups)
            engine = (f"dask LocalCluster, {n_workers} worker processes" if cluster is not None
                      else f"dask scheduler {scheduler or scheduler_file}, {n} workers")
            engine += ", runs per task " + ", ".join(f"{k} {v}" for k, v in cost["runs_per_task"].items())
            futures = [client.submit(run_batch, c, ctl, group, t_min, pure=False, retries=2,
                                     key=f"cartpend-run-{ctl['label']}-{group[0].index}-{len(group)}-"
                                         f"{c['seed']}-{os.getpid()}")
                       for ctl, group in groups]
            for fut in as_completed(futures):
                collect(fut.result())
                fut.release()
            return engine
        finally:
            close_cluster(client, cluster, pids)


def _lost_connection(exc: BaseException) -> bool:
    """Is ``exc`` the client's connection to the scheduler lost (its futures cancelled, a closed
    comm), rather than an error of the campaign?"""
    try:
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError
    except ImportError:  # pragma: no cover
        return False
    if isinstance(exc, CommClosedError):
        return True
    return isinstance(exc, FutureCancelledError) and "connection" in str(exc)


def run_dask_retrying(c, todo, specs, collect, cost, n_workers, scheduler, scheduler_file, timeout,
                      t_min, batch, runs_file, say) -> str:
    """:func:`run_dask`, again on the runs not yet in ``runs_file`` (a new LocalCluster, or a new
    connection to the scheduler) when the connection to the scheduler is lost, up to
    :data:`RECONNECTS` times. On a loaded machine (other processes at real-time priority, a paused
    VM) a process can be starved longer than a comm timeout; the finished runs are on disk."""
    for attempt in range(RECONNECTS + 1):
        left = [(ctl, i) for ctl, i in todo if (ctl["label"], i) not in runs_file.done]
        if not left:
            return "dask (reconnected)"
        try:
            return run_dask(c, left, specs, collect, cost, n_workers, scheduler, scheduler_file,
                            timeout, t_min, batch)
        except Exception as exc:  # noqa: BLE001 - only a lost connection is retried
            if not _lost_connection(exc):
                raise
            if attempt == RECONNECTS:
                raise CampaignError(f"lost the connection to the Dask scheduler {RECONNECTS + 1} times "
                                    f"({type(exc).__name__}); the {len(runs_file.done)} finished runs "
                                    f"are in runs.csv: --resume continues") from None
            cost["reconnects"] = cost.get("reconnects", 0) + 1
            say(f"cartpend evaluate: lost the connection to the Dask scheduler ({type(exc).__name__}); "
                f"{len(runs_file.done)} runs on disk, starting again on the others")
    raise AssertionError("unreachable")  # pragma: no cover
