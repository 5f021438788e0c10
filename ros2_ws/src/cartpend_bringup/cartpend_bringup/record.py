"""``cartpend record``: record topics into a rosbag2 bag (MCAP storage), readable by ros2 bag and rosbags.

The bag is written into ``DIR.partial`` and renamed to ``DIR`` only after the writer has closed it (index,
summary and ``metadata.yaml`` written), so ``DIR`` is either absent or a complete bag: an interrupted
(killed) run leaves only ``DIR.partial`` behind.  SIGINT (Ctrl-C), SIGTERM and SIGHUP stop recording
cleanly: every message received until then is in the bag.

A kill (SIGKILL, a crash, a power cut of the process) loses at most the last ``FLUSH_PERIOD`` s: the pending
MCAP chunk is closed and written to the file (with its message index) every ``FLUSH_PERIOD`` s of wall time
whatever the message rate (and also when it reaches 1 MiB), so ``DIR.partial`` holds every message received
until then in complete chunks.  ``cartpend record --recover DIR.partial`` (:func:`recover`, like ``ros2 bag
reindex``) reads the complete records of such a file and writes a complete bag ``DIR`` with its summary and
``metadata.yaml``; an incomplete record at the end (the write the kill interrupted) is dropped.

Messages are taken from the middleware already serialised (raw subscriptions), so the bag holds the exact
CDR bytes that were on the wire; the message definitions of cartpend_msgs are registered from their
``.msg`` text (see :mod:`cartpend_bringup.msgdefs`).  Time stamps in the bag are the receive times (system
clock, ns), as ros2 bag records them.  A thread of the recorder's own takes the messages (no executor in
between, all that is queued at each wake-up) into reliable subscriptions with deep queues, and checks the
publishers' sequence numbers: what did not reach the bag is counted per topic (:class:`SequenceGaps`),
printed at the end and stored in the bag's metadata.yaml (:func:`bag_loss`).
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import pathlib
import shutil
import signal
import struct
import sys
import threading
import time

from cartpend_bringup import msgdefs

#: s of wall time between chunk flushes: a killed recorder loses at most about this much
FLUSH_PERIOD = 0.5
#: messages a subscription queues while the recorder is busy (a 3 kHz topic: 3 s of a starved process)
SUBSCRIPTION_DEPTH = 10000
#: s the taking thread waits for messages before it looks at new subscriptions, a stop and the flush
TAKE_WAIT = 0.05
#: s between hand-offs of written messages to ``on_message`` (in the node's executor)
HANDOFF_PERIOD = 0.02
#: s at most that close() keeps taking messages that are still arriving
FINAL_DRAIN = 5.0
#: an MCAP message record's opcode, length, channel id, sequence, log time and publish time
_MCAP_MESSAGE = struct.Struct("<BQHIQQ")


def _partial(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(path.name + ".partial")


def _qos_for(node, topic: str):
    """A subscription QoS that matches the publishers of ``topic`` (like ros2 bag's adaptive QoS).

    Reliable only if every publisher is reliable, transient local only if every publisher is; with no
    publisher yet, reliable volatile (transient local for ``robot_description``, which is latched).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    infos = node.get_publishers_info_by_topic(topic)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SUBSCRIPTION_DEPTH)
    if infos:
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    else:
        reliable, latched = True, topic.endswith("/robot_description")
    qos.reliability = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
    qos.durability = DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE
    return qos


def _bag_qos(qos):
    """The rosbags form of an rclpy QoSProfile (stored in metadata.yaml as offered_qos_profiles)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, int(qos.depth), QosReliability(int(qos.reliability)),
               QosDurability(int(qos.durability)), zero, zero, QosLiveliness.AUTOMATIC, zero, False)


class SequenceGaps:
    """What one topic lost, from the sequence numbers its publishers put on every message.

    DDS numbers the messages of each publisher (data writer) 1, 2, 3, ... and rmw hands that number to the
    subscriber with each message (``publication_sequence_number`` of the message info), with the time the
    publisher wrote it (``source_timestamp``).  A message the subscription never got (overwritten in the
    publisher's keep-last history before it was delivered, dropped from a full subscription queue, lost on
    a best-effort link) leaves a gap in the numbers.

    rclpy does not say which publisher a message came from, so the numbers are split into streams: a
    number continues the stream with the smallest gap before it (its last number below, its last write
    time not later), unless the subscription is matched with a publisher not seen yet (fewer streams than
    matched publishers) and the gap is more than ``SLACK``: then it starts a new stream, as does a number
    that no stream can continue (a new or restarted publisher).  With one publisher on the topic the count
    is exact; with several it is exact when their numbers are far apart (a flood thousands ahead of a
    slower publisher), and a lower bound when they overlap (a gap may be taken for another publisher's
    numbers).  Messages published before the subscription matched a publisher (a stream whose first
    number is above 1) are not lost, they were never sent to this subscriber: counted apart, as
    ``before_first``.  Messages without a number (an rmw that gives none) are counted as ``untracked``.
    """

    SLACK = 10

    def __init__(self):
        self._streams: list[list] = []   # [first seq, first stamp, last seq, last stamp] of each stream
        self.received = 0
        self.lost = 0
        self.untracked = 0
        self.gap_events = 0             # gaps (each one run of consecutive lost messages)
        self.largest_gap = 0
        self._recent = None             # the stream of the last message

    def _plausible(self, st, seq, publishers) -> bool:
        return seq - st[2] - 1 <= self.SLACK or publishers is None or self.streams >= publishers

    def add(self, seq, stamp=None, publishers=None) -> int:
        """Account for one received message with sequence number ``seq`` (written at ``stamp``, ns, if
        known; ``publishers``: how many the subscription is matched with now, if known); returns the gap
        before it."""
        self.received += 1
        if not seq:                     # None, or 0: numbers are not available
            self.untracked += 1
            return 0
        st = self._recent               # the common case: the next number of the last stream used
        if st is not None and st[2] == seq - 1 and (stamp is None or st[3] is None or st[3] <= stamp):
            st[2], st[3] = seq, stamp
            return 0
        candidates = sorted((st for st in self._streams
                             if st[2] < seq and (stamp is None or st[3] is None or st[3] <= stamp)),
                            key=lambda st: seq - st[2])
        for st in candidates:
            if self._plausible(st, seq, publishers):
                gap = seq - st[2] - 1
                self.lost += gap
                if gap:
                    self.gap_events += 1
                    self.largest_gap = max(self.largest_gap, gap)
                st[2], st[3] = seq, stamp
                self._recent = st
                return gap
        self._recent = [seq, stamp, seq, stamp]
        self._streams.append(self._recent)
        return 0

    @property
    def streams(self) -> int:
        return len(self._streams)

    @property
    def first(self) -> list[int]:
        return [st[0] for st in self._streams]

    @property
    def last(self) -> list[int]:
        return [st[2] for st in self._streams]

    @property
    def before_first(self) -> int:
        return sum(st[0] - 1 for st in self._streams)

    def as_dict(self) -> dict:
        """received, lost, publishers (streams), before_first, untracked, gaps (runs of lost messages) and
        the largest, and the first and last sequence number of each stream (a stream's last number is what
        that publisher had published by then)."""
        return {"received": self.received, "lost": self.lost, "publishers": self.streams,
                "before_first": self.before_first, "untracked": self.untracked, "gaps": self.gap_events,
                "largest_gap": self.largest_gap, "first": self.first, "last": self.last}


def _can_write_fast(writer) -> bool:
    """Whether :func:`_write_mcap` knows every field of this rosbags writer that a message updates."""
    st = writer.storage
    chunk = getattr(st, "chunk", None)
    return (type(st).__name__ == "McapWriter" and chunk is not None
            and all(hasattr(st, a) for a in ("message_start_time", "message_end_time", "channel_stats",
                                             "close_chunk"))
            and all(hasattr(chunk, a) for a in ("message_start_time", "message_end_time", "msgs", "bio"))
            and all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp"))
            and getattr(getattr(writer, "compression_mode", None), "name", "") == "NONE")


def _write_mcap(writer, conn, log_time: int, data: bytes, seq, publish_time) -> None:
    """What rosbags' ``Writer.write`` + ``McapWriter.write`` do, with one packed header instead of a BytesIO
    and five writes (3.5 instead of 7.7 us of CPU per message, measured here), and with the publisher's
    sequence number and write time in the MCAP message record's ``sequence`` and ``publish_time`` fields
    (rosbags writes 0 and the log time)."""
    st = writer.storage
    chunk = st.chunk
    cid = conn.id
    if log_time < st.message_start_time:
        st.message_start_time = log_time
    if log_time > st.message_end_time:
        st.message_end_time = log_time
    st.channel_stats[cid] += 1
    if log_time < chunk.message_start_time:
        chunk.message_start_time = log_time
    if log_time > chunk.message_end_time:
        chunk.message_end_time = log_time
    bio = chunk.bio
    chunk.msgs[cid].append((log_time, bio.tell()))
    bio.write(_MCAP_MESSAGE.pack(0x05, 22 + len(data), cid, (seq or 0) & 0xFFFFFFFF, log_time,
                                 publish_time or log_time))
    bio.write(data)
    if bio.tell() > 2**20:
        st.close_chunk()
    writer.counts[cid] += 1
    if log_time < writer.min_timestamp:
        writer.min_timestamp = log_time
    if log_time > writer.max_timestamp:
        writer.max_timestamp = log_time


def _never_called(_data) -> None:     # subscriptions taken by the recorder's thread, never by an executor
    raise AssertionError("a recorder subscription was spun by an executor")


class BagRecorder:
    """Record topics seen by ``node`` into an MCAP rosbag2 bag at ``out_dir``.

    The subscriptions belong to a node of the recorder's own (``<node name>_recorder``, in the same context
    and namespace, in no executor) and a thread of the recorder's own takes their messages as they come:
    the serialised CDR bytes and the message info, many messages per wake-up, with no executor in between,
    written straight into the bag.  So the recorder keeps up with a flood, whatever ``node``'s executor is
    busy with.  Each subscription is reliable when every publisher is (see :func:`_qos_for`) with a queue of
    ``SUBSCRIPTION_DEPTH`` messages, and every message's publisher sequence number is checked
    (:class:`SequenceGaps`): what the recorder lost is counted per topic (:meth:`loss`), printed by
    ``cartpend record`` at the end and stored in the bag's ``metadata.yaml`` (``custom_data``,
    key ``cartpend.record.loss``, JSON).  A ``node`` that is not an rclpy Node (a test's stand-in) gets the
    subscriptions itself, with callbacks that write each message (no sequence numbers then).

    Parameters
    ----------
    node : rclpy.node.Node
        The node that discovers the topics and runs the recorder's timers (spin it as usual).
    out_dir : path
        The bag directory; must not exist.  Written as ``<out_dir>.partial`` until :meth:`close`.
    topics : list of str or None
        Topic names to record (relative names resolve in the node's namespace); None: every topic
        discovered in the graph (checked every ``discover_period`` s of wall time).
    discover_period : float
        s between graph checks for new topics.
    log : callable(str)
        Where to report subscriptions and skipped topics.
    on_message : callable(topic, bytes) or None
        Called with every message written (serialised CDR), e.g. to watch progress without a second
        subscription; called in ``node``'s executor (by a timer every ``HANDOFF_PERIOD`` s), in order.
    presubscribe : bool
        With ``topics=None``: subscribe to the cartpend topics (``msgdefs.KNOWN_TOPICS``) at once, before
        anyone publishes them, so that a run started after the recorder is recorded from its first message.
    flush_period : float
        s of wall time (steady clock) between closing the pending chunk and flushing the file: bounds
        what a kill loses (see the module docstring).

    Attributes
    ----------
    counts : dict topic -> number of messages written
    gaps : dict topic -> :class:`SequenceGaps`
    error : the exception that stopped the recorder's thread (a write failed, e.g. a full disk), or None
    """

    def __init__(self, node, out_dir, topics=None, *, discover_period: float = 0.5, log=None,
                 presubscribe: bool = False, on_message=None, flush_period: float = FLUSH_PERIOD):
        from rclpy.clock import Clock, ClockType
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.node = node
        self.path = pathlib.Path(out_dir)
        self.partial = _partial(self.path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already: choose another output directory or remove it")
        if self.partial.exists():
            raise FileExistsError(f"{self.partial} exists (left by an interrupted run): recover it with "
                                  f"'cartpend record --recover {self.partial}', or remove it")
        if not (isinstance(flush_period, (int, float)) and 0 < flush_period <= 10):
            raise ValueError(f"flush_period must be in (0, 10] s, got {flush_period!r}")
        self.partial.parent.mkdir(parents=True, exist_ok=True)
        self.log = log or (lambda text: print(text, file=sys.stderr))
        self.on_message = on_message
        self.typestore = msgdefs.typestore()
        self._lock = threading.RLock()        # the writer, counts and subscriptions
        self._writer = Writer(self.partial, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._storage = self._writer.storage
        if not (hasattr(self._storage, "close_chunk") and hasattr(self._storage, "chunk")
                and hasattr(self._storage, "bio")):
            raise RuntimeError("this rosbags version's MCAP writer has no close_chunk(): "
                               "install the rosbags version of requirements.txt")
        self._storage.bio.flush()          # the MCAP header is on disk at once
        self._fast = _can_write_fast(self._writer)
        self.flush_period = float(flush_period)
        self._last_flush = time.monotonic()
        self.flushes = 0
        self._closed = False
        self.error = None
        self.counts: dict[str, int] = {}
        self.gaps: dict[str, SequenceGaps] = {}
        self._subs: dict[str, object] = {}
        self._conns: dict[str, object] = {}
        self._skipped: set[str] = set()
        self._version = 0                    # bumped with every new subscription (the thread's wait set)
        self._handoff = collections.deque()  # (topic, data) for on_message, from the thread to the executor
        self._stop = threading.Event()
        self._sub_node = self._own_node(node)
        self.wanted = None if topics is None else [
            msgdefs.absolute_topic(t, node.get_namespace()) for t in topics]
        ns = node.get_namespace()
        if self.wanted is not None:
            early = self.wanted
        else:
            early = [msgdefs.resolve_known(t, ns) for t in msgdefs.KNOWN_TOPICS] if presubscribe else []
        for topic in early:
            known = msgdefs.known_type(topic, ns)
            if known:
                self._subscribe(topic, known)
        self.discover()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timers = [node.create_timer(discover_period, self.discover, clock=steady),
                        node.create_timer(self.flush_period / 2, self._flush_if_due, clock=steady)]
        if on_message is not None and self._sub_node is not None:
            self._timers.append(node.create_timer(HANDOFF_PERIOD, self._hand_off, clock=steady))
        self._thread = None
        if self._sub_node is not None:
            self._thread = threading.Thread(target=self._take_loop, name="cartpend-record", daemon=True)
            self._thread.start()

    @staticmethod
    def _own_node(node):
        try:
            from rclpy.node import Node
        except ImportError:
            return None
        if not isinstance(node, Node):
            return None
        return Node(f"{node.get_name()}_recorder", namespace=node.get_namespace(), context=node.context,
                    start_parameter_services=False, enable_rosout=False)

    # ---- bounded loss -------------------------------------------------------------------
    def flush(self) -> None:
        """Close the pending chunk (if it holds anything) and push the file to the OS.

        After this every message written so far survives a kill of the process.
        """
        with self._lock:
            if self._closed:
                return
            storage = self._storage
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
            self._last_flush = time.monotonic()
            self.flushes += 1

    def _flush_if_due(self) -> None:
        if not self._closed and time.monotonic() - self._last_flush >= self.flush_period:
            self.flush()

    # ---- subscriptions ------------------------------------------------------------------
    def discover(self) -> None:
        """Subscribe to topics that appeared in the graph (all, or the wanted ones)."""
        if self._closed:
            return
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._subs or topic in self._skipped:
                continue
            if self.wanted is not None and topic not in self.wanted:
                continue
            if "/_" in topic:   # hidden topics (actions' internals and the like)
                continue
            self._subscribe(topic, types[0])

    def _subscribe(self, topic: str, type_name: str) -> None:
        try:
            type_name = msgdefs.normalize_type_name(type_name)
            cls = msgdefs.message_class(type_name)
            if type_name not in self.typestore.fielddefs:
                raise ValueError(f"type {type_name} is unknown to the bag's type store")
        except ValueError as exc:
            self._skipped.add(topic)
            self.log(f"record: not recording {topic}: {exc}")
            return
        qos = _qos_for(self.node, topic)
        with self._lock:
            conn = self._writer.add_connection(topic, type_name, typestore=self.typestore,
                                               offered_qos_profiles=[_bag_qos(qos)])
            self._conns[topic] = conn
            self.counts[topic] = 0
            self.gaps[topic] = SequenceGaps()
            if self._sub_node is not None:
                self._subs[topic] = self._sub_node.create_subscription(cls, topic, _never_called, qos, raw=True)
            else:
                self._subs[topic] = self.node.create_subscription(
                    cls, topic, lambda data, topic=topic, conn=conn: self._write(topic, conn, data, None),
                    qos, raw=True)
            self._version += 1

    def _write(self, topic: str, conn, data: bytes, seq, stamp=None, publishers=None) -> None:
        with self._lock:
            if self._closed:
                return
            if self._fast:
                _write_mcap(self._writer, conn, time.time_ns(), data, seq, stamp)
            else:
                self._writer.write(conn, time.time_ns(), data)
            self.counts[topic] += 1
            self.gaps[topic].add(seq, stamp, publishers)
            if time.monotonic() - self._last_flush >= self.flush_period:   # also under a flood
                self.flush()
        if self.on_message is not None:
            if self._sub_node is None:
                self.on_message(topic, data)
            else:
                self._handoff.append((topic, data))

    def _hand_off(self) -> None:
        while self._handoff:
            self.on_message(*self._handoff.popleft())

    # ---- the thread that takes the messages ---------------------------------------------
    def _take_loop(self) -> None:
        """Wait on every subscription, take all that is queued (raw bytes + sequence numbers), write it."""
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        context = self._sub_node.context
        version, entries, wait_set = -1, [], None
        stop_by = None
        try:
            while True:
                stopping = self._stop.is_set()
                if stopping and stop_by is None:
                    stop_by = time.monotonic() + FINAL_DRAIN
                with self._lock:
                    if self._version != version:
                        version = self._version
                        entries = [(t, s, self._conns[t]) for t, s in self._subs.items()]
                        wait_set = _rclpy.WaitSet(len(entries), 0, 0, 0, 0, 0, context.handle) if entries else None
                if wait_set is None:
                    if stopping:
                        return
                    self._stop.wait(TAKE_WAIT)
                    continue
                wait_set.clear_entities()
                for _t, sub, _c in entries:
                    wait_set.add_subscription(sub.handle)
                wait_set.wait(0 if stopping else int(TAKE_WAIT * 1e9))
                ready = set(wait_set.get_ready_entities("subscription"))
                taken = 0
                for topic, sub, conn in entries:
                    if stopping or sub.handle.pointer in ready:
                        taken += self._drain(topic, sub, conn)
                self._flush_if_due()
                if stopping and (taken == 0 or time.monotonic() > stop_by):   # all that was queued is written
                    return
        except Exception as exc:   # a write failed (a full disk, ...): reported by cartpend record
            self.error = exc
            self.log(f"record: recording stopped: {type(exc).__name__}: {exc}")

    def _drain(self, topic: str, sub, conn, limit: int = 2000) -> int:
        n = 0
        publishers = None
        with sub.handle:
            while n < limit:
                got = sub.handle.take_message(sub.msg_type, True)
                if got is None:
                    break
                data, info = got
                if info:
                    if publishers is None:
                        publishers = sub.get_publisher_count()
                    self._write(topic, conn, data, info.get("publication_sequence_number"),
                                info.get("source_timestamp") or None, publishers)
                else:
                    self._write(topic, conn, data, None)
                n += 1
        return n

    def matched(self, topic: str) -> int:
        """Number of publishers the subscription to ``topic`` is matched with (0 if not subscribed)."""
        sub = self._subs.get(topic)
        return 0 if sub is None else sub.get_publisher_count()

    @property
    def topics(self) -> list[str]:
        """Topics subscribed so far."""
        return sorted(self._subs)

    def total(self) -> int:
        return sum(self.counts.values())

    def loss(self) -> dict:
        """{topic: SequenceGaps.as_dict()}: received, lost, publishers, before_first, untracked, first, last."""
        with self._lock:
            return {t: g.as_dict() for t, g in sorted(self.gaps.items())}

    def lost(self) -> int:
        """Messages lost on all topics (sequence gaps)."""
        with self._lock:
            return sum(g.lost for g in self.gaps.values())

    # ---- closing ------------------------------------------------------------------------
    def close(self) -> pathlib.Path:
        """Take what is queued, stop recording, close the bag and move it to its final directory; returns
        that path."""
        if self._closed:
            return self.path
        for timer in self._timers:
            try:
                self.node.destroy_timer(timer)
            except Exception:
                pass
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
        if self.on_message is not None and self._sub_node is not None:
            self._hand_off()
        with self._lock:
            self._closed = True
            owner = self._sub_node if self._sub_node is not None else self.node
            for sub in self._subs.values():
                try:
                    owner.destroy_subscription(sub)
                except Exception:
                    pass
            if self._sub_node is not None:
                try:
                    self._sub_node.destroy_node()
                except Exception:
                    pass
            self._writer.set_custom_data("cartpend.record.loss", json.dumps(
                {t: g.as_dict() for t, g in sorted(self.gaps.items())}, sort_keys=True))
            self._writer.close()
        os.replace(self.partial, self.path)
        return self.path


def bag_loss(path) -> dict:
    """The loss report :class:`BagRecorder` stored in a bag's metadata.yaml ({} if there is none)."""
    import yaml

    meta = yaml.safe_load((pathlib.Path(path) / "metadata.yaml").read_text())
    custom = (meta.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
    text = custom.get("cartpend.record.loss")
    return json.loads(text) if text else {}


# ---- recovery of a killed recording ---------------------------------------------------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecoveryError(ValueError):
    """The directory or file given to :func:`recover` holds no recoverable MCAP data."""


def _mcap_records(buf: bytes, start: int, end: int):
    """Yield ``(opcode, body)`` of the complete records in ``buf[start:end]``; stop at an incomplete one.

    Returns (as the generator's value) the offset where reading stopped."""
    pos = start
    while pos + 9 <= end:
        op = buf[pos]
        length = int.from_bytes(buf[pos + 1:pos + 9], "little")
        if pos + 9 + length > end:
            break
        yield op, memoryview(buf)[pos + 9:pos + 9 + length]
        pos += 9 + length
    return pos


class _Body:
    """Little-endian reader of one MCAP record body."""

    def __init__(self, data):
        self.data, self.pos = data, 0

    def take(self, n: int):
        if self.pos + n > len(self.data):
            raise RecoveryError("a record is shorter than its fields")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def uint(self, n: int) -> int:
        return int.from_bytes(self.take(n), "little")

    def string(self) -> str:
        return bytes(self.take(self.uint(4))).decode("utf-8")

    def bytes_(self) -> bytes:
        return bytes(self.take(self.uint(4)))

    def string_map(self) -> dict:
        raw = _Body(self.take(self.uint(4)))
        out = {}
        while raw.pos < len(raw.data):
            key = raw.string()
            out[key] = raw.string()
        return out


def scan_mcap(path) -> dict:
    """Everything complete in an MCAP file, also one without summary or footer (a killed writer's).

    Returns ``{"schemas": {id: (name, encoding, data)}, "channels": {id: (topic, schema_id, encoding,
    metadata)}, "messages": [(channel_id, log_time_ns, bytes, sequence, publish_time_ns)], "chunks": n,
    "complete": bool (footer reached), "dropped_bytes": size of the incomplete tail}``.  Chunks are
    decompressed ('' or zstd/lz4 through rosbags) and their CRC checked when it is set.
    """
    buf = pathlib.Path(path).read_bytes()
    if not buf.startswith(MCAP_MAGIC):
        raise RecoveryError(f"{path} is not an MCAP file (no MCAP magic at its start)")
    out = {"schemas": {}, "channels": {}, "messages": [], "chunks": 0, "complete": False, "dropped_bytes": 0}

    def handle(op, body, inside_chunk):
        b = _Body(body)
        if op == 0x03:
            sid = b.uint(2)
            out["schemas"][sid] = (b.string(), b.string(), b.bytes_().decode("utf-8"))
        elif op == 0x04:
            cid, sid = b.uint(2), b.uint(2)
            out["channels"][cid] = (b.string(), sid, b.string(), b.string_map())
        elif op == 0x05:
            cid, seq, log_time, pub_time = b.uint(2), b.uint(4), b.uint(8), b.uint(8)
            out["messages"].append((cid, log_time, bytes(body[b.pos:]), seq, pub_time))
        elif op == 0x06 and not inside_chunk:
            _t0, _t1, size, crc = b.uint(8), b.uint(8), b.uint(8), b.uint(4)
            compression = b.string()
            data = bytes(b.take(b.uint(8)))
            try:
                from rosbags.rosbag2.storage_mcap import decompress
                raw = decompress(data, compression, size, crc)
            except Exception as exc:
                raise RecoveryError(f"a chunk of {path} cannot be read: {exc}") from None
            gen = _mcap_records(raw, 0, len(raw))
            for inner_op, inner in gen:
                handle(inner_op, inner, True)
            out["chunks"] += 1
        elif op in (0x02, 0x0F):      # footer / data end: the rest is the summary
            out["complete"] = True
            return True
        return False

    gen = _mcap_records(buf, len(MCAP_MAGIC), len(buf))
    stop = len(MCAP_MAGIC)
    while True:
        try:
            op, body = next(gen)
        except StopIteration as end:
            stop = end.value
            break
        if handle(op, body, False):
            stop = len(buf)
            break
    out["dropped_bytes"] = len(buf) - stop
    return out


def _find_mcap(path: pathlib.Path) -> pathlib.Path:
    if path.is_file():
        return path
    if not path.is_dir():
        raise RecoveryError(f"{path} does not exist")
    files = sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise RecoveryError(f"{path} must hold exactly one .mcap file, found {len(files)}")
    return files[0]


def recover(partial, out_dir=None) -> dict:
    """Write the messages of an interrupted recording into a complete bag (like ``ros2 bag reindex``).

    ``partial`` is the ``DIR.partial`` directory (or its .mcap file) a killed ``cartpend record`` left;
    ``out_dir`` defaults to ``DIR``.  Every message in a complete chunk is kept, in order, with its topic,
    type, message definition, QoS and receive time; the incomplete record at the end is dropped.  The new
    bag is written to ``out_dir.partial`` and renamed when complete; ``partial`` is not changed.

    Returns ``{"path", "counts": {topic: n}, "chunks", "dropped_bytes"}``.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import get_qos
    from rosbags.typesys import get_types_from_msg

    partial = pathlib.Path(partial)
    mcap = _find_mcap(partial)
    if out_dir is None:
        base = partial if partial.is_dir() else partial.parent
        if not base.name.endswith(".partial"):
            raise RecoveryError(f"{base} does not end in .partial: give the output directory with -o")
        out_dir = base.with_name(base.name[:-len(".partial")])
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists already: choose another output directory or remove it")
    tmp = _partial(out_dir)
    if tmp.resolve() == (partial if partial.is_dir() else partial.parent).resolve():
        tmp = out_dir.with_name(out_dir.name + ".recovering")
    if tmp.exists():
        raise FileExistsError(f"{tmp} exists: remove it first")
    found = scan_mcap(mcap)
    store = msgdefs.typestore()
    writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns, counts = {}, {}
    try:
        for cid, (topic, sid, encoding, meta) in sorted(found["channels"].items()):
            name, _fmt, data = found["schemas"].get(sid, (None, None, None))
            if name is None:
                raise RecoveryError(f"channel {topic} refers to schema {sid}, which is not in the file")
            if name not in store.fielddefs:   # a type only the bag knows: register its own definition
                try:
                    store.register(get_types_from_msg(data, name))
                except Exception as exc:
                    raise RecoveryError(f"type {name} of {topic} cannot be registered: {exc}") from None
            qos = []
            if "offered_qos_profiles" in meta:
                mb = b"".join(len(s.encode()).to_bytes(4, "little") + s.encode()
                              for s in ("offered_qos_profiles", meta["offered_qos_profiles"]))
                qos = get_qos(mb)
            conns[cid] = writer.add_connection(topic, name, msgdef=data, rihs01=store.hash_rihs01(name),
                                               serialization_format=encoding or "cdr",
                                               offered_qos_profiles=qos)
            counts[topic] = 0
        fast = _can_write_fast(writer)
        for cid, stamp, data, seq, pub_time in found["messages"]:
            conn = conns.get(cid)
            if conn is None:
                raise RecoveryError(f"a message on channel {cid}, which is not in the file")
            if fast:                  # the sequence numbers and write times stay
                _write_mcap(writer, conn, stamp, data, seq, pub_time)
            else:
                writer.write(conn, stamp, data)
            counts[conn.topic] += 1
        writer.close()
    except BaseException:
        if writer.storage is not None:
            writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp, out_dir)
    return {"path": out_dir, "counts": counts, "chunks": found["chunks"],
            "dropped_bytes": found["dropped_bytes"], "complete": found["complete"]}


def make_executor(context=None):
    """rclpy's EventsExecutor (much less overhead per message), else the SingleThreadedExecutor."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)


def build_parser() -> argparse.ArgumentParser:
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


def read_bag(path, topics=None):
    """Yield ``(topic, timestamp_ns, message)`` of a bag, decoded with our type store (rosbags)."""
    from rosbags.rosbag2 import Reader

    store = msgdefs.typestore()
    with Reader(path) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, stamp, data in reader.messages(connections=conns):
            yield conn.topic, stamp, store.deserialize_cdr(data, conn.msgtype)


def remove_bag(path) -> None:
    """Remove a bag directory and any ``.partial`` sibling (used by the demo before a new run)."""
    path = pathlib.Path(path)
    for p in (path, _partial(path)):
        if p.exists():
            shutil.rmtree(p)
