"""``cartpend record``: record topics into a rosbag2 bag (MCAP storage), readable by ros2 bag and rosbags.

The bag is written into ``DIR.partial`` and renamed to ``DIR`` only after the writer has closed it (index,
summary and ``metadata.yaml`` written), so ``DIR`` is either absent or a complete bag: an interrupted
(killed) run leaves only ``DIR.partial`` behind.  SIGINT (Ctrl-C), SIGTERM and SIGHUP stop recording
cleanly: every message received until then is in the bag.  A kill loses at most the last
``FLUSH_PERIOD`` s, and ``cartpend record --recover DIR.partial`` makes the rest a complete bag ``DIR``.
What did not reach the bag (gaps in the publishers' sequence numbers) is printed at the end, per topic,
and stored in the bag.

This module is the command line; the parts, one job each:
:mod:`~cartpend_bringup.recorder` (the live recorder :class:`BagRecorder`: QoS matching, the taking
thread, chunk flushes, fast MCAP writing; and the recorder's executor), :mod:`~cartpend_bringup.sequence_gaps`
(:class:`SequenceGaps`: what a topic lost), :mod:`~cartpend_bringup.bag_recover` (:func:`recover` and
:func:`scan_mcap`: a killed recording) and :mod:`~cartpend_bringup.bags` (:func:`read_bag`,
:func:`bag_loss`, :func:`remove_bag`).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time

from cartpend_bringup import msgdefs
from cartpend_bringup.bag_recover import RecoveryError, recover
from cartpend_bringup.recorder import BagRecorder
from cartpend_ros.executor import make_executor

#: the recorder's library as the former module offered it (``cartpend_bringup.record.X``)
__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``cartpend record``."""
    p = argparse.ArgumentParser(
        prog="cartpend record",
        description="Record topics into a rosbag2 bag (MCAP storage) until Ctrl-C or SIGTERM. "
                    "With no TOPICS, every topic in the graph (checked periodically) is recorded.")
    p.add_argument("topics", nargs="*", metavar="TOPIC", help="topics to record (default: all)")
    p.add_argument("-o", "--output", metavar="DIR",
                   help="bag directory to create (must not exist); with --recover: default DIR.partial "
                        "without .partial")
    p.add_argument("--recover", metavar="DIR.partial",
                   help="do not record: write the messages a killed recording left in DIR.partial into a "
                        "complete bag (like 'ros2 bag reindex'); DIR.partial is left as it is")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall time (default: until interrupted)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return p


def main(argv: list[str]) -> int:
    """``cartpend record``: record until a signal or ``--duration``, or ``--recover``; 0 on success, 1
    when the bag cannot be made or recording stopped early, 2 on bad arguments."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.recover is not None:
        if args.topics or args.duration is not None:
            parser.error("--recover takes no TOPICS and no --duration")
        return _recover_main(args)
    if args.output is None:
        parser.error("the following arguments are required: -o/--output")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be > 0 s and finite, got {args.duration}")
    msgdefs.ensure_localhost_discovery()
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    stop = {"why": None}

    def on_signal(signum, _frame):
        stop["why"] = signal.Signals(signum).name

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    rclpy.init(args=["cartpend_record"], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"cartpend_record_{os.getpid()}")
    try:
        try:
            rec = BagRecorder(node, args.output, args.topics or None,
                              log=(lambda s: None) if args.quiet else None)
        except (FileExistsError, OSError, ValueError) as exc:
            print(f"cartpend record: error: {exc}", file=sys.stderr)
            return 1
        executor = make_executor()
        executor.add_node(node)
        start = time.monotonic()
        last_report = start
        if not args.quiet:
            print(f"cartpend record: recording {'all topics' if not args.topics else ' '.join(args.topics)} "
                  f"into {args.output} (Ctrl-C to stop)", file=sys.stderr)
        while stop["why"] is None:
            executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if args.duration is not None and now - start >= args.duration:
                stop["why"] = "duration"
            if rec.error is not None:
                stop["why"] = "error"
            if not args.quiet and now - last_report >= 2.0:
                last_report = now
                print(f"  {now - start:6.1f} s: {rec.total()} messages on {len(rec.topics)} topics"
                      f"{f', {rec.lost()} lost' if rec.lost() else ''}", file=sys.stderr)
        path = rec.close()      # takes what is already queued in the middleware first
        executor.shutdown(timeout_sec=1.0)
        loss = rec.loss()
        lost = sum(v["lost"] for v in loss.values())
        if not args.quiet:
            print(f"cartpend record: stopped ({stop['why']}); {rec.total()} messages on "
                  f"{len(rec.topics)} topics written to {path}", file=sys.stderr)
            for topic in rec.topics:
                row = loss[topic]
                print(f"  {topic}: {rec.counts[topic]}, lost {row['lost']} (sequence gaps; "
                      f"{row['publishers']} publisher(s))", file=sys.stderr)
        if lost:
            print(f"cartpend record: warning: {lost} messages were lost before they reached the bag (gaps in "
                  "the publishers' sequence numbers: " + ", ".join(f"{t} {v['lost']}" for t, v in loss.items()
                                                                 if v["lost"]) + ")", file=sys.stderr)
        if rec.error is not None:
            print(f"cartpend record: error: recording stopped early: {type(rec.error).__name__}: {rec.error}",
                  file=sys.stderr)
            return 1
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _recover_main(args) -> int:
    """``cartpend record --recover DIR.partial [-o DIR]``: 0 when the bag was written, else 1."""
    try:
        result = recover(args.recover, args.output)
    except (RecoveryError, FileExistsError, OSError, UnicodeDecodeError) as exc:
        print(f"cartpend record: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    total = sum(result["counts"].values())
    tail = f"; an incomplete tail of {result['dropped_bytes']} bytes was dropped" if result["dropped_bytes"] else ""
    print(f"cartpend record: recovered {total} messages on {len(result['counts'])} topics from "
          f"{result['chunks']} chunks into {result['path']}{tail}", file=sys.stderr)
    for topic, n in sorted(result["counts"].items()):
        print(f"  {topic}: {n}", file=sys.stderr)
    return 0
