r"""Planning off the control path: a :class:`~.references.Replanner`'s re-plans in a worker.

Offline, in tests and in lockstep, the worker is a thread of this process: the controller's output
must be a deterministic function of its calls, so a call that needs the plan waits for it.  In real
time (the controller node) the worker is a *process*: CasADi keeps Python's GIL for a whole IPOPT
solve, so a planner thread would stall the node's state path for as long as it plans (measured: a
672 ms p99 state-to-command latency during a re-plan).  The process rebuilds the planner from its
picklable :meth:`~.references.Replanner.spec` (same code, same inputs: the same plan to the last bit,
tested), runs at the SCHED_FIFO priority the node gives (below its control path, so CPU-bound
neighbours do not slow it), ignores Ctrl-C (the node's) and ends when its parent dies.

:meth:`PlanWorker.submit` returns a future with ``done()`` and ``result()``; ``result()`` gives
``(solution, tvlqr_plan, wall_s)`` or raises :class:`~.plan.TrajectoryOptimizationError` (with
``wall``, the time the failed try took; ``worker_died`` if the process died).  No rclpy.
"""
from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import os
import signal
import threading
import time

import numpy as np

from .plan import TrajectoryOptimizationError
from .references import Replanner

__all__ = ["PlanWorker", "ProcessPlan", "process_init", "process_solve"]

#: the planner a worker process keeps (rebuilt when another spec arrives)
_PROCESS_PLANNER: dict = {}


def process_init(priority: int = 0) -> None:
    """Initializer of the planner process: SCHED_FIFO at ``priority`` (0: normal), SIGINT ignored,
    and an exit when the parent process is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)        # Ctrl-C is the node's; the pool ends with it
    if priority > 0:
        # a plan is needed within a fraction of a second: on a busy machine a normal-priority planner
        # waits behind every CPU-bound neighbour (measured: median solves of 5.4 s beside two hogs);
        # below the node's own threads, so the control path still preempts it
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
        except (OSError, AttributeError):
            pass                                         # not permitted: plans at normal priority
    parent = os.getppid()

    def orphaned():
        # a node killed with SIGKILL cannot shut its pool down: end with it (seen: planner processes
        # left running after their controller was killed)
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)
    threading.Thread(target=orphaned, name="parent-watch", daemon=True).start()


def process_solve(spec: tuple, x_start, budget: float | None = None):
    """In the worker process: ``("ok", solution, plan, wall)`` or ``("failed", message, status,
    wall)``; ``x_start`` None only builds (and keeps) the planner and its re-plan NLP."""
    planner = _PROCESS_PLANNER.get(spec)
    if planner is None:
        planner = Replanner.from_spec(spec)
        _PROCESS_PLANNER.clear()
        _PROCESS_PLANNER[spec] = planner
    if x_start is None:
        planner.replanner                  # the warm-up builds the re-planner's NLP (seconds) now
        return ("ready", None, None, 0.0)
    try:
        return ("ok", *planner.plan_from(np.asarray(x_start, dtype=float), budget))
    except TrajectoryOptimizationError as exc:
        return ("failed", str(exc), exc.status, getattr(exc, "wall", 0.0))


class ProcessPlan:
    """A worker process's future with the thread future's interface: ``result()`` gives
    (solution, plan, wall) or raises TrajectoryOptimizationError."""

    def __init__(self, future):
        self._future = future

    def done(self) -> bool:
        return self._future.done()

    def result(self):
        try:
            kind, a, b, c = self._future.result()
        except concurrent.futures.process.BrokenProcessPool as exc:
            raise TrajectoryOptimizationError(f"replan_swingup: the planner process died ({exc})",
                                              "worker_died") from None
        if kind == "failed":
            exc = TrajectoryOptimizationError(a, b)
            exc.wall = c
            raise exc
        return a, b, c


class PlanWorker:
    """Re-plans of ``replanner`` off the control path (module doc): a thread until
    :meth:`set_realtime` (True) switches to a process."""

    def __init__(self, replanner: Replanner):
        self.replanner = replanner
        self.realtime = False
        self._priority = 0
        self._thread: concurrent.futures.ThreadPoolExecutor | None = None
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def set_realtime(self, flag: bool, priority: int = 0) -> str:
        """Real time: start the planner process and let it build its planner now (seconds: a new
        interpreter, the imports, the NLP), not when the first re-plan is needed, and wait for it.
        Returns "" or why the warm-up failed (the first request retries)."""
        self.realtime = bool(flag)
        self._priority = int(priority) if flag else 0
        if not self.realtime:
            return ""
        # measured (SIGKILL restarts mid-swing beside two CPU-bound processes, 10 each): not waiting,
        # the node answered 4-13 s after the kill but its first re-plan queued behind the warm-up,
        # upright within 5 s in 7 of 10; waiting, it answered 7-10 s after the kill, 9 of 10
        warm = self._process_pool().submit(process_solve, self.replanner.spec(), None)
        try:
            warm.result(timeout=300.0)
        except Exception as exc:  # noqa: BLE001 - a failed warm-up is retried by the first request
            return f"planner process not ready ({type(exc).__name__}: {exc})"
        return ""

    def _process_pool(self) -> concurrent.futures.ProcessPoolExecutor:
        pool = self._pool
        if pool is None or getattr(pool, "_broken", False):
            import multiprocessing
            pool = self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                initializer=process_init, initargs=(self._priority,))
        return pool

    def submit(self, x_start: np.ndarray, budget: float | None = None):
        """Start a re-plan from ``x_start``; ``budget`` (s, real time only): the wall time after which
        no further try starts.  Returns the future (module doc)."""
        x_start = np.array(x_start, dtype=float)
        if self.realtime:
            try:
                fut = self._process_pool().submit(process_solve, self.replanner.spec(), x_start, budget)
            except concurrent.futures.process.BrokenProcessPool:
                self._pool = None
                fut = self._process_pool().submit(process_solve, self.replanner.spec(), x_start, budget)
            return ProcessPlan(fut)
        if self._thread is None:
            self._thread = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                 thread_name_prefix="replan_swingup")
        return self._thread.submit(self.replanner.plan_from, x_start)

    def shutdown(self) -> None:
        """Stop the thread and the process (if any); a running plan is not waited for."""
        for ex in (self._thread, self._pool):
            if ex is not None:
                ex.shutdown(wait=False, cancel_futures=True)
        self._thread = self._pool = None
