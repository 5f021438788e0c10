"""The live recorder of ``cartpend record`` and the demo: topics into a rosbag2 bag (MCAP storage).

The bag is written into ``DIR.partial`` and renamed to ``DIR`` only after the writer has closed it (index,
summary and ``metadata.yaml`` written), so ``DIR`` is either absent or a complete bag (:mod:`.bags`).

A kill (SIGKILL, a crash, a power cut of the process) loses at most the last ``FLUSH_PERIOD`` s: the pending
MCAP chunk is closed and written to the file (with its message index) every ``FLUSH_PERIOD`` s of wall time
whatever the message rate (and also when it reaches 1 MiB), so ``DIR.partial`` holds every message received
until then in complete chunks, which :func:`cartpend_bringup.bag_recover.recover` makes a bag again.

Messages are taken from the middleware already serialised (raw subscriptions), so the bag holds the exact
CDR bytes that were on the wire; the message definitions of cartpend_msgs are registered from their
``.msg`` text (see :mod:`cartpend_bringup.msgdefs`).  Time stamps in the bag are the receive times (system
clock, ns), as ros2 bag records them.  A thread of the recorder's own takes the messages (no executor in
between, all that is queued at each wake-up) into subscriptions with deep queues whose QoS matches the
publishers' (:func:`qos_for`), and checks the publishers' sequence numbers: what did not reach the bag is
counted per topic (:class:`~cartpend_bringup.sequence_gaps.SequenceGaps`), printed at the end and stored
in the bag's metadata.yaml (:func:`cartpend_bringup.bags.bag_loss`).  The MCAP message records are packed
here (:func:`write_mcap`), with the publisher's sequence number and write time in them.
"""
from __future__ import annotations

import collections
import json
import os
import pathlib
import struct
import sys
import threading
import time

from cartpend_bringup import msgdefs
from cartpend_bringup.bags import LOSS_KEY, partial_dir
from cartpend_bringup.sequence_gaps import SequenceGaps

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


def qos_for(node, topic: str):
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


def can_write_fast(writer) -> bool:
    """Whether :func:`write_mcap` knows every field of this rosbags writer that a message updates."""
    st = writer.storage
    chunk = getattr(st, "chunk", None)
    return (type(st).__name__ == "McapWriter" and chunk is not None
            and all(hasattr(st, a) for a in ("message_start_time", "message_end_time", "channel_stats",
                                             "close_chunk"))
            and all(hasattr(chunk, a) for a in ("message_start_time", "message_end_time", "msgs", "bio"))
            and all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp"))
            and getattr(getattr(writer, "compression_mode", None), "name", "") == "NONE")


def write_mcap(writer, conn, log_time: int, data: bytes, seq, publish_time) -> None:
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
    busy with.  Each subscription is reliable when every publisher is (see :func:`qos_for`) with a queue of
    ``SUBSCRIPTION_DEPTH`` messages, and every message's publisher sequence number is checked
    (:class:`SequenceGaps`): what the recorder lost is counted per topic (:meth:`loss`), printed by
    ``cartpend record`` at the end and stored in the bag's ``metadata.yaml`` (``custom_data``,
    key ``cartpend.record.loss``, JSON; :func:`cartpend_bringup.bags.bag_loss` reads it).  A ``node``
    that is not an rclpy Node (a test's stand-in) gets the subscriptions itself, with callbacks that
    write each message (no sequence numbers then).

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
        self.partial = partial_dir(self.path)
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
        self._fast = can_write_fast(self._writer)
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
        qos = qos_for(self.node, topic)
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
                write_mcap(self._writer, conn, time.time_ns(), data, seq, stamp)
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
            self._writer.set_custom_data(LOSS_KEY, json.dumps(
                {t: g.as_dict() for t, g in sorted(self.gaps.items())}, sort_keys=True))
            self._writer.close()
        os.replace(self.partial, self.path)
        return self.path

