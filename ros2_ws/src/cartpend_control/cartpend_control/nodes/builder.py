"""The controller node's builds off its state path: controllers built in one worker thread, in order.

A build can take seconds (a swing-up's plans, compiled MPC code, a planner process); the node keeps
answering states meanwhile with the active controller (``hold`` at start-up).  :class:`Builds` keeps
the queue of names to build, the one being built, the controllers built and kept ready (preloads, and
the ones switched away from), and the result of the one asked for (``want``), which the node installs
at its next state.  No rclpy: the node passes its build function and its error log line.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

__all__ = ["Builds"]


class Builds:
    """Controllers built in a worker thread (module doc).

    Parameters
    ----------
    build : callable   name -> controller
    log_error : callable   text -> None: a build nobody waits for failed (a preload)
    reported : tuple of exception types whose message is the report as it is (others are prefixed
        with the name and the type)
    """

    def __init__(self, build: Callable[[str], Any], log_error: Callable[[str], None], reported=()):
        self._build = build
        self._reported = tuple(reported)
        self._log_error = log_error
        self._lock = threading.Lock()
        self._done = threading.Condition(self._lock)
        self.ready: dict[str, Any] = {}     # built, kept for an immediate switch
        self.queue: list[str] = []          # to build next, in order
        self.building: str | None = None    # being built now
        self.want: str | None = None        # to switch to when built
        self.pending = None                 # (controller or None, error) of ``want``, for the node
        self._running = False
        self._before: list[Callable[[], Any]] = []

    def busy(self) -> str | None:
        """The name being built, else the next queued, else None."""
        with self._lock:
            return self.building or (self.queue[0] if self.queue else None)

    def take_ready(self, name: str):
        """The controller ``name`` if it is built and ready (removed from the ready ones), else None."""
        with self._lock:
            return self.ready.pop(name, None)

    def keep(self, ctrl) -> None:
        """Keep ``ctrl`` ready (a controller switched away from: switching back is immediate)."""
        with self._lock:
            self.ready.setdefault(ctrl.name, ctrl)

    def want_if_queued(self, name: str) -> bool:
        """If ``name`` is being built or queued, make it the one to switch to; True if it was."""
        with self._lock:
            if name == self.building or name in self.queue:
                self.want = name
                return True
            return False

    def start(self, names, want: str | None = None, first: bool = False, before=None) -> None:
        """Build ``names`` (``first``: before what is queued); ``want``: switch to it when built;
        ``before``: a callable the thread runs before the next build (a warm-up)."""
        with self._lock:
            if before is not None:
                self._before.append(before)
            new = [n for n in names if n != self.building and n not in self.queue and n not in self.ready]
            self.queue[:0 if first else len(self.queue)] = new
            if want is not None:
                self.want = want
            if self._running or not (self.queue or self._before):
                return
            self._running = True
        threading.Thread(target=self._run, name="build", daemon=True).start()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the result of ``want``; True if it is there."""
        with self._done:
            return self._done.wait_for(lambda: self.pending is not None, timeout=timeout)

    def take_pending(self):
        """(controller or None, error) of the build asked for, once; (None, "") if none is done."""
        with self._lock:
            result, self.pending = self.pending, None
        return result if result is not None else (None, "")

    def _run(self) -> None:
        while True:
            with self._lock:
                before, self._before = self._before, []
            for work in before:
                try:
                    work()
                except Exception as exc:  # noqa: BLE001 - reported, never raised into the executor
                    self._log_error(f"start-up work failed: {type(exc).__name__}: {exc}")
            with self._lock:
                if self._before:
                    continue
                if not self.queue:
                    self._running = False
                    return
                name = self.building = self.queue.pop(0)
            try:
                result = (self._build(name), "")
            except self._reported as exc:
                result = (None, str(exc))
            except Exception as exc:  # noqa: BLE001 - reported, never raised into the executor
                result = (None, f"cannot make controller {name!r}: {type(exc).__name__}: {exc}")
            with self._lock:
                self.building = None
                if self.want == name:
                    self.want = None
                    self.pending = result
                    self._done.notify_all()
                elif result[0] is not None:
                    self.ready[name] = result[0]
                else:
                    self._log_error(f"building {name} failed: {result[1]}")
