"""Recovery of a killed recording: the complete records of an MCAP file without its end, into a bag.

A killed ``cartpend record`` leaves ``DIR.partial`` with every message received until its last chunk
flush in complete MCAP chunks, and no summary, footer or ``metadata.yaml``.  :func:`recover` (``cartpend
record --recover DIR.partial``, like ``ros2 bag reindex``) reads the complete records of such a file
(:func:`scan_mcap`) and writes a complete bag ``DIR`` with its summary and ``metadata.yaml``; an
incomplete record at the end (the write the kill interrupted) is dropped.  The publishers' sequence
numbers and write times stay in the message records.
"""
from __future__ import annotations

import os
import pathlib
import shutil

from cartpend_bringup import msgdefs
from cartpend_bringup.bags import partial_dir
from cartpend_bringup.recorder import can_write_fast, write_mcap

#: the first 8 bytes of every MCAP file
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
    tmp = partial_dir(out_dir)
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
        fast = can_write_fast(writer)
        for cid, stamp, data, seq, pub_time in found["messages"]:
            conn = conns.get(cid)
            if conn is None:
                raise RecoveryError(f"a message on channel {cid}, which is not in the file")
            if fast:                  # the sequence numbers and write times stay
                write_mcap(writer, conn, stamp, data, seq, pub_time)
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
