r"""Decoding the two hot messages of the closed loop straight from their serialised CDR bytes.

The controller takes ``joint_states`` and the simulator ``force_command`` as raw subscriptions (rclpy
hands over the bytes the middleware received) and read the few fields they use here, instead of having
rclpy build a message object for every sample: at 500 Hz states that object costs more than everything
the controller does with the state (docs/realtime.md has the figures).

The layout is the one every ROS 2 middleware puts on the wire for these types: a 4-byte encapsulation
header (``00 01``: CDR little-endian, ``00 00``: big-endian; options ignored), then the fields in order,
each primitive aligned to its size counted from the end of the encapsulation header, strings as a
``uint32`` length that counts the terminating NUL followed by the bytes, sequences as a ``uint32`` count
followed by the elements (the alignment of a ``float64`` element applies only when there is one).

Anything else (another encapsulation, a count that runs past the end, a string without its NUL) raises
:class:`CdrError`; the nodes then fall back to rclpy's own deserialisation, so this module can only make
a sample cheaper, never lose one.  The tests check it against ``rclpy.serialization.serialize_message``.

Never imports rclpy.
"""
from __future__ import annotations

import struct

_LE = {b"\x00\x01": "<", b"\x00\x00": ">"}
_COUNT = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}
_F64 = {"<": struct.Struct("<d"), ">": struct.Struct(">d")}
#: the longest joint name list this decoder reads (a JointState of a robot, not of a file system)
MAX_NAMES = 256


class CdrError(ValueError):
    """Bytes this decoder does not read (the caller falls back to the middleware's deserialisation)."""


def _endianness(buf) -> str:
    try:
        return _LE[bytes(buf[:2])]
    except KeyError:
        raise CdrError(f"encapsulation {bytes(buf[:4]).hex()} is not plain CDR") from None


def _reader(buf):
    """(the endianness prefix of struct, the bytes)."""
    if not isinstance(buf, bytes):
        buf = bytes(buf)
    e = _endianness(buf)
    return e, buf


def _count(e: str, buf: bytes, off: int) -> tuple[int, int]:
    """The uint32 at ``off`` (aligned to 4 from the body's start, which is byte 4), and the offset after."""
    off = (off + 3) & ~3
    if off + 4 > len(buf):
        raise CdrError("truncated")
    return _COUNT[e].unpack_from(buf, off)[0], off + 4


def _string(e: str, buf: bytes, off: int) -> tuple[bytes, int]:
    n, off = _count(e, buf, off)
    stop = off + n
    if n == 0 or stop > len(buf) or buf[stop - 1] != 0:
        raise CdrError("malformed string")
    return buf[off:stop - 1], stop


def _float64_seq(e: str, buf: bytes, off: int) -> tuple[tuple, int]:
    n, off = _count(e, buf, off)
    if n == 0:
        return (), off
    off = ((off - 4 + 7) & ~7) + 4                # float64 alignment, counted from the body's start
    stop = off + 8 * n
    if stop > len(buf):
        raise CdrError("truncated")
    return struct.unpack_from(f"{e}{n}d", buf, off), stop


def _stamp(e: str, buf: bytes) -> int:
    if len(buf) < 12:
        raise CdrError("truncated")
    sec, nanosec = _STAMP[e].unpack_from(buf, 4)
    return sec * 1_000_000_000 + nanosec


def peek_stamp_ns(buf) -> int | None:
    """The ``header.stamp`` (ns) of a serialised message that starts with a ``std_msgs/Header``, or None
    if the bytes are not plain CDR or too short."""
    e = _LE.get(bytes(buf[:2]))
    if e is None or len(buf) < 12:
        return None
    return _stamp(e, buf)


_names_cache: dict[bytes, tuple] = {}


def decode_joint_state(buf) -> tuple[int, tuple, tuple, tuple, tuple, str]:
    """``(stamp_ns, names, position, velocity, effort, frame_id)`` of a serialised
    ``sensor_msgs/msg/JointState`` (names as a tuple of str, the arrays as tuples of float)."""
    e, buf = _reader(buf)
    stamp = _stamp(e, buf)
    frame_id, off = _string(e, buf, 12)
    start = off = (off + 3) & ~3
    n, off = _count(e, buf, off)
    if n > MAX_NAMES:
        raise CdrError(f"{n} names")
    raw_names = []
    for _ in range(n):
        name, off = _string(e, buf, off)
        raw_names.append(name)
    key = buf[start:off]
    names = _names_cache.get(key)
    if names is None:
        names = tuple(_text(name) for name in raw_names)
        if len(_names_cache) < 64:          # a driver keeps its names; a fuzzer must not grow this
            _names_cache[key] = names
    position, off = _float64_seq(e, buf, off)
    velocity, off = _float64_seq(e, buf, off)
    effort, off = _float64_seq(e, buf, off)
    return stamp, names, position, velocity, effort, _text(frame_id)


def _text(raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CdrError(f"a string is not UTF-8: {exc}") from None


def decode_force_command(buf) -> tuple[int, float, str]:
    """``(stamp_ns, force, frame_id)`` of a serialised ``cartpend_msgs/msg/ForceCommand``
    (``std_msgs/Header header``, ``float64 force``)."""
    e, buf = _reader(buf)
    stamp = _stamp(e, buf)
    frame_id, off = _string(e, buf, 12)
    off = ((off - 4 + 7) & ~7) + 4
    if off + 8 > len(buf):
        raise CdrError("truncated")
    return stamp, _F64[e].unpack_from(buf, off)[0], _text(frame_id)


class JointStateEncoder:
    """Serialises ``sensor_msgs/msg/JointState`` samples with fixed joint names and frame_id and three
    values per array (CDR little-endian), for a publisher that sends them as bytes: one ``struct.pack``
    instead of rclpy's message object and its conversion (the simulator publishes 500 a second).

    ``encode(stamp_ns, position, velocity, effort)`` -> bytes; each array exactly ``len(names)`` values.
    """

    def __init__(self, names, frame_id: str = "") -> None:
        self.n = n = len(names)
        head = [_cdr_string(frame_id.encode("utf-8"))]
        off = 8 + len(head[0])                    # body offset after stamp and frame_id
        pad = -off % 4
        head.append(b"\x00" * pad)
        off += pad
        block = struct.pack("<I", n)
        for name in names:
            s = _cdr_string(name.encode("utf-8"))
            block += b"\x00" * (-len(block) % 4) + s
        head.append(block)
        off += len(block)
        fmt = ["<4siI", f"{sum(map(len, head))}s"]
        for _ in range(3):                         # position, velocity, effort
            pad = -off % 4
            fmt.append(f"{pad}xI")
            off += pad + 4
            if n:
                pad = -off % 8
                fmt.append(f"{pad}x{n}d")
                off += pad + 8 * n
        self._head = b"".join(head)
        self._struct = struct.Struct("".join(fmt))

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        n = self.n
        if not (len(position) == len(velocity) == len(effort) == n):
            raise ValueError(f"JointStateEncoder: {n} values per array expected")
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self._struct.pack(b"\x00\x01\x00\x00", sec, nanosec, self._head,
                                 n, *position, n, *velocity, n, *effort)


def _cdr_string(raw: bytes) -> bytes:
    return struct.pack("<I", len(raw) + 1) + raw + b"\x00"


_FORCE_EMPTY_FRAME = struct.Struct("<4siII4xd")        # frame_id "": length 1, the NUL, 3 bytes to align


def encode_force_command(stamp_ns: int, force: float, frame_id: str = "") -> bytes:
    """Serialise a ``cartpend_msgs/msg/ForceCommand`` (CDR little-endian)."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    if not frame_id:
        return _FORCE_EMPTY_FRAME.pack(b"\x00\x01\x00\x00", sec, nanosec, 1, force)
    s = _cdr_string(frame_id.encode("utf-8"))
    off = 8 + len(s)
    return struct.pack(f"<4siI{len(s)}s{-off % 8}xd", b"\x00\x01\x00\x00", sec, nanosec, s, force)
