"""What both nodes share of ROS: the executor, the spin loop and its signals, start-up, the QoS of the
streams, drained raw subscriptions, realtime scheduling, and one ``main``.

Each node module keeps only its own node class; its ``main`` is :func:`run_node` with it.
"""
from __future__ import annotations

import gc
import math
import os
import sys
import threading

import rclpy
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from ..cdr import CdrError

__all__ = ["REPAIR_WINDOW_S", "decode_sample", "fifo_all_threads", "freeze_start_up_objects",
           "init_holding_back_rcl_errors", "make_executor", "prioritise_node_threads", "run_node", "spin",
           "stream_qos", "subscribe_draining"]


def decode_sample(data, decode, msg_type, fields):
    """The fields a node reads from a sample of a raw subscription: ``decode(data)`` (one of
    :mod:`cartpend_sim.cdr`'s readers) for the bytes; ``fields(msg)`` of rclpy's own deserialisation for
    bytes that reader does not read, and of a message object (a caller in the same process).

    Raises ValueError (the middleware's reason) for bytes that neither reads."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            return decode(data)
        except CdrError:          # not plain CDR: the middleware's own deserialisation
            try:
                data = deserialize_message(bytes(data), msg_type)
            except Exception as exc:
                raise ValueError(f"undecodable sample ({exc})") from None
    return fields(data)


REPAIR_WINDOW_S = 4.0


def stream_qos(rate_hz: float) -> QoSProfile:
    """QoS of a stream published at ``rate_hz``: reliable, volatile, keep the last ``REPAIR_WINDOW_S`` of
    messages (at least 10).  A reliable reader that missed a sample (a recorder short of CPU for a moment)
    asks for it when the writer's next heartbeat tells it what the writer holds, every 3 s in Fast DDS by
    default; a keep-last-10 writer at 500 Hz had dropped it 20 ms after publishing (the soak's recorder lost
    0.02-0.7 % of joint_states that way).  Best-effort readers (the realtime controller) never wait
    for repairs, so the depth costs them nothing."""
    return QoSProfile(depth=max(10, math.ceil(REPAIR_WINDOW_S * rate_hz)), reliability=ReliabilityPolicy.RELIABLE)


def subscribe_draining(node, msg_type, topic: str, callback, qos, limit: int = 100):
    """A raw subscription whose callback, after the sample it was called for, also takes the samples that
    wait behind it (at most ``limit``), each passed to ``callback`` in order.

    rclpy's EventsExecutor queues one event per arriving sample, without bound, and each event whose
    sample is still there costs a Python callback: a flood faster than the callbacks (a few kHz beside a
    parameter storm) grew that queue, the process's memory (11 MB a minute, measured) and the delay of
    every other callback for as long as it lasted.  Taken here, the waiting samples leave the events
    behind them empty, and an empty event costs the executor a take that returns nothing (no Python).
    What is lost under a flood is what the subscription's history (keep last ``depth``) drops, as the
    QoS says."""
    sub = None

    def on_sample(data) -> None:
        callback(data)
        try:
            handle = sub.handle
            with handle:
                for _ in range(limit):
                    taken = handle.take_message(msg_type, True)
                    if taken is None:
                        return
                    callback(taken[0])
        except InvalidHandle:        # the node was destroyed by the callback or meanwhile: nothing to take
            return

    sub = node.create_subscription(msg_type, topic, on_sample, qos, raw=True)
    return sub


def fifo_all_threads(priority: int) -> None:
    """SCHED_FIFO at ``priority`` for every thread of this process that exists now (the spinning one and
    the middleware's receive threads), with SCHED_RESET_ON_FORK, so that threads started later run at
    normal priority.  Raises OSError where the OS refuses it."""
    param = os.sched_param(priority)
    os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, param)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, param)
        except ProcessLookupError:
            pass               # the thread ended meanwhile


def prioritise_node_threads(node, priority: int) -> bool:
    """:func:`fifo_all_threads` for a node's ``realtime_priority`` (0: nothing), logged by the node: an
    info line when granted, a warning (and normal scheduling) where the OS refuses it. True if granted."""
    if priority <= 0:
        return False
    try:
        fifo_all_threads(priority)
    except (OSError, AttributeError) as exc:
        node.get_logger().warn(f"realtime_priority {priority}: SCHED_FIFO not granted to every thread ({exc}); "
                               "running with normal scheduling")
        return False
    node.get_logger().info(f"the node's threads and the middleware's on SCHED_FIFO priority {priority}")
    return True


def make_executor(context=None):
    """The executor both nodes run on: rclpy's EventsExecutor, or the SingleThreadedExecutor when
    the environment says ``CARTPEND_EXECUTOR=single`` (see docs/simulator.md for the measurements)."""
    choice = os.environ.get("CARTPEND_EXECUTOR", "events").strip().lower()
    if choice in ("single", "single_threaded", "singlethreaded"):
        return rclpy.executors.SingleThreadedExecutor(context=context)
    if choice != "events":
        raise ValueError(f"CARTPEND_EXECUTOR must be events or single, got {choice!r}")
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


_STOP = threading.Event()          # set by the first SIGINT / SIGTERM of a node's main()


def _on_stop_signal(signum, frame) -> None:
    import signal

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
    publish(), from clock.now() and from a timer callback).
    """
    while rclpy.ok(context=context) and not _STOP.is_set():
        executor.spin_once(timeout_sec=0.25 if due is None else due())


def init_holding_back_rcl_errors(args) -> None:
    """``rclpy.init(args=args)`` for a node's main(), with what rcl writes to stderr meanwhile held back: if
    init fails (a params file that is not YAML, malformed --ros-args), rcl's own "[ERROR] [rcl]: Failed to
    parse ..." line is dropped, since the exception carries the same message and main() prints it as the one
    error line; if init succeeds, anything held back is written out.  SIGINT and SIGTERM are this module's
    (they end :func:`spin`), not rclpy's."""
    import signal
    import tempfile

    from rclpy.signals import SignalHandlerOptions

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
