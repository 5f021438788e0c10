"""A node's ``main``: start-up, the spin loop and its signals, the way out.

:func:`run_node` is the whole ``main`` of a node executable (``simulator``, ``controller``): rclpy's
init with rcl's own error lines held back, the node, the executor (:mod:`cartpend_ros.executor`), the
realtime priority, a garbage-collector freeze, :func:`spin` until SIGINT / SIGTERM, and an orderly
shutdown.  A bad command line or start-up parameter gives one line ``<label> error: ...`` on stderr and
exit code 2, no traceback; Ctrl-C and SIGTERM exit 0.
"""
from __future__ import annotations

import gc
import os
import signal
import sys
import tempfile
import threading

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from .executor import make_executor

__all__ = ["freeze_start_up_objects", "init_holding_back_rcl_errors", "run_node", "spin"]

_STOP = threading.Event()          # set by the first SIGINT / SIGTERM of a node's main()


def _on_stop_signal(signum, frame) -> None:
    if _STOP.is_set():                 # the second one: stop now, whatever is running
        signal.signal(signum, signal.SIG_DFL)
        raise KeyboardInterrupt
    _STOP.set()


def spin(executor, context=None, due=None) -> None:
    """Spin until the first SIGINT / SIGTERM (or rclpy.shutdown()).

    ``due``: called after each event; it runs the node's periodic work that is due and returns the
    seconds until the next is (the wait of the next ``spin_once``).

    A loop of ``spin_once`` (it returns after each event, or within 0.25 s) that checks the stop flag the
    signal handlers of :func:`init_holding_back_rcl_errors` set.  The context is shut down only after the
    loop, by main(): rclpy's own handlers would shut it down from the signal, in the middle of whatever
    callback runs, and the node's publishers, clock and timers then raise (seen at Ctrl-C: tracebacks from
    publish(), from clock.now() and from a timer callback).  In this Jazzy build
    ``EventsExecutor.spin()`` does not return on Ctrl-C / SIGTERM; ``spin_once`` does.
    """
    while rclpy.ok(context=context) and not _STOP.is_set():
        executor.spin_once(timeout_sec=0.25 if due is None else due())


def init_holding_back_rcl_errors(args) -> None:
    """``rclpy.init(args=args)`` for a node's main(), with what rcl writes to stderr meanwhile held back: if
    init fails (a params file that is not YAML, malformed --ros-args), rcl's own "[ERROR] [rcl]: Failed to
    parse ..." line is dropped, since the exception carries the same message and main() prints it as the one
    error line; if init succeeds, anything held back is written out.  SIGINT and SIGTERM are this module's
    (they end :func:`spin`), not rclpy's."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        ok = False
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                text = held.read()
                if text:
                    sys.stderr.buffer.write(text)
                    sys.stderr.flush()
    _STOP.clear()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_stop_signal)


def freeze_start_up_objects() -> None:
    """Move every object alive after start-up (the imported modules: numpy, numba, rclpy, the node) out of
    the cyclic garbage collector's reach (``gc.freeze``): a full collection then walks only what was
    allocated since, instead of some 10^5 objects.  Measured in the realtime simulator under a command
    flood and a parameter storm: full collections of 15-90 ms without it, each a stall of every thread
    (the pacing thread waits for the interpreter), seen by the controller as joint_states gaps."""
    gc.collect()
    gc.freeze()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def run_node(label: str, build, config_errors: tuple, args=None, *, due: bool = False) -> int:
    """The ``main`` of a node executable: init (a malformed command line or params file: one line
    ``<label> error: ...`` and exit code 2), ``node = build(args)`` (one of ``config_errors``, or a
    parameter error of rclpy's: the same line and 2), the executor, ``node.apply_realtime_priority()``
    (every thread that exists then, the middleware's receive threads included), the gc freeze, then
    :func:`spin` (with ``due``: ``node.run_due`` runs the node's periodic work) until SIGINT / SIGTERM.
    On the way out: ``node.stop_threads()`` if the node has it (threads of its own that publish), the
    executor, the node, the context. Returns the exit code."""
    try:
        init_holding_back_rcl_errors(args)      # rcl's own error line is dropped: ours says it
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args or params file: one line, no traceback
        print(f"{label} error: {_first_line(exc)}", file=sys.stderr)
        return 2
    node = executor = None
    code = 0
    try:
        node = build(args)
        executor = make_executor()
        executor.add_node(node)
        node.apply_realtime_priority()
        freeze_start_up_objects()       # full collections walk only what comes after start-up
        spin(executor, due=node.run_due if due else None)
    except config_errors as exc:
        print(f"{label} error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if "Parameter" not in type(exc).__name__:     # rclpy's own parameter type errors and the like
            raise
        print(f"{label} error: {exc}", file=sys.stderr)
        code = 2
    finally:
        for closing in (getattr(node, "stop_threads", None),
                        executor.shutdown if executor is not None else None,
                        node.destroy_node if node is not None else None):
            if closing is not None:
                try:
                    closing()
                except Exception:  # noqa: BLE001 - the way out: one failure must not keep the next
                    pass
        rclpy.try_shutdown()
    return code
