"""The nodes' reading of joint_states and force_command from their CDR bytes, against rclpy's own
serialisation (rclpy.serialization, the middleware's type support) and a hand-built big-endian sample."""
from __future__ import annotations

import random
import struct

import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from cartpend_msgs.msg import ForceCommand
from cartpend_ros.cdr import CdrError, decode_force_command, decode_joint_state, peek_stamp_ns


def _random_joint_state(rng):
    n = rng.randrange(0, 6)
    m = JointState()
    m.header.stamp.sec = rng.randrange(-2**31, 2**31)
    m.header.stamp.nanosec = rng.randrange(0, 10**9)
    m.header.frame_id = "".join(rng.choice("ab/é") for _ in range(rng.randrange(0, 7)))
    m.name = ["".join(rng.choice("xyz_ü") for _ in range(rng.randrange(0, 9))) for _ in range(n)]
    m.position = [rng.uniform(-1e3, 1e3) for _ in range(rng.choice([0, n]))]
    m.velocity = [rng.uniform(-1e3, 1e3) for _ in range(rng.choice([0, n, n + 1]))]
    m.effort = [rng.choice([rng.uniform(-1e3, 1e3), float("nan"), float("inf")]) for _ in range(rng.choice([0, n]))]
    return m


def _same(a, b):
    return len(a) == len(b) and all(x == y or (x != x and y != y) for x, y in zip(a, b))


def test_joint_states_and_force_commands_read_as_rclpy_wrote_them():
    rng = random.Random(20261217)
    for _ in range(2000):
        m = _random_joint_state(rng)
        data = serialize_message(m)
        stamp, names, pos, vel, eff, frame = decode_joint_state(data)
        assert stamp == m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == peek_stamp_ns(data)
        assert list(names) == list(m.name) and frame == m.header.frame_id
        assert _same(pos, m.position) and _same(vel, m.velocity) and _same(eff, m.effort)
        c = ForceCommand(header=m.header, force=rng.uniform(-1e6, 1e6))
        assert decode_force_command(serialize_message(c)) == (stamp, c.force, m.header.frame_id)


def test_cut_or_foreign_bytes_raise_cdr_error_only():
    rng = random.Random(5)
    for _ in range(200):
        data = serialize_message(_random_joint_state(rng))
        for cut in range(len(data)):
            try:
                decode_joint_state(data[:cut])
            except CdrError:
                pass
        with pytest.raises(CdrError):
            decode_joint_state(b"\x00\x07" + data[2:])          # XCDR2: not read here
    assert peek_stamp_ns(b"\x00\x01\x00\x00\x01") is None


def test_big_endian_force_command_built_by_hand():
    # encapsulation 00 00 (CDR big-endian), stamp (5 s, 7 ns), frame_id "" (length 1, the NUL),
    # 3 bytes to the 8-alignment of the float64 (body offset 13 -> 16), force 2.5
    data = b"\x00\x00\x00\x00" + struct.pack(">iII", 5, 7, 1) + b"\x00" + b"\x00" * 3 + struct.pack(">d", 2.5)
    assert decode_force_command(data) == (5_000_000_007, 2.5, "")


def test_joint_states_the_simulator_encodes_read_back_by_rclpy():
    from rclpy.serialization import deserialize_message

    from cartpend_ros.cdr import JointStateEncoder

    rng = random.Random(11)
    for names in (["cart_slider", "shoulder", "elbow"], [], ["a"], ["ab", "cde", "f", "ghij"]):
        for frame in ("", "w", "world", "abcdefg"):
            enc = JointStateEncoder(names, frame)
            for _ in range(20):
                arrays = [[rng.uniform(-1e3, 1e3) for _ in names] for _ in range(3)]
                ns = rng.randrange(0, 2**31 * 1_000_000_000)
                m = deserialize_message(enc.encode(ns, *arrays), JointState)
                assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == ns
                assert list(m.name) == names and m.header.frame_id == frame
                assert [list(m.position), list(m.velocity), list(m.effort)] == arrays
    with pytest.raises(ValueError, match="3 values"):
        JointStateEncoder(["a", "b", "c"]).encode(0, [1.0], [], [])


def test_force_commands_the_controller_encodes_read_back_by_rclpy():
    from rclpy.serialization import deserialize_message

    from cartpend_ros.cdr import encode_force_command

    rng = random.Random(12)
    for frame in ("", "w", "ab", "abc", "abcd", "world", "base_link_x"):
        for _ in range(50):
            ns, force = rng.randrange(0, 2**31 * 1_000_000_000), rng.uniform(-1e3, 1e3)
            m = deserialize_message(encode_force_command(ns, force, frame), ForceCommand)
            assert (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, m.force, m.header.frame_id) == \
                (ns, force, frame)
