"""The `cartpend` command line and its pure helpers, without ROS: argument handling (help everywhere,
short errors with exit 2, no tracebacks), the summary's time to upright against hand-built signals,
CSV loading, the plots and the animation, the arm-length fit, the echo formatting, and the bag type store.
"""
from __future__ import annotations

import io
import math
import sys
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pytest

from cartpend_bringup import cli

COMMANDS = ["simulate", "run", "echo", "record", "plot", "animate", "view", "demo", "check-driver", "presets"]


def run_cli(argv):
    """(exit status, stdout, stderr) of cli.main(argv), SystemExit included."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return code, out.getvalue(), err.getvalue()


def test_top_level_help_lists_every_command():
    code, out, err = run_cli(["--help"])
    assert code == 0
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_and_needs_no_ros_for_it(command):
    before = set(sys.modules)
    code, out, err = run_cli([command, "--help"])
    assert code == 0, err
    assert f"cartpend {command}" in out and "usage:" in out
    assert "rclpy" not in set(sys.modules) - before


@pytest.mark.parametrize("argv, fragment", [
    (["frobnicate"], "invalid choice"),
    (["run"], "sim or control"),
    (["run", "nosuch"], "invalid choice"),
    (["echo"], "required: TOPIC"),
    (["echo", "joint_states", "--count", "0"], "--count must be >= 1"),
    (["echo", "joint_states", "--type", "JointState"], "pkg/msg/Name"),
    (["record"], "-o/--output"),
    (["record", "-o", "x", "--duration", "-1"], "--duration must be > 0"),
    (["plot", "bag"], "-o/--output"),
    (["animate", "run.csv", "-o", "x.gif", "--fps", "0"], "--fps must be > 0"),
    (["demo", "--duration", "1"], "--duration must be > 2"),
    (["demo", "--controller", "no_such"], "unknown controller 'no_such'"),
    (["demo", "--preset", "no_such"], "unknown preset 'no_such'"),
    (["check-driver", "--timeout", "0"], "--timeout must be > 0"),
    (["check-driver", "--force-limit", "nan"], "--force-limit must be > 0"),
])
def test_bad_arguments_give_a_short_error_and_exit_2(argv, fragment):
    code, out, err = run_cli(argv)
    assert code == 2
    assert fragment in err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) <= 8
    assert lines[-1].startswith("cartpend") and ": error: " in lines[-1]


def test_no_command_prints_help_and_exits_2():
    code, out, err = run_cli([])
    assert code == 2 and "COMMAND" in err


# ---- time to upright -----------------------------------------------------------------------------
def _states(t, err_q2, err_q3):
    x = np.zeros((len(t), 6))
    x[:, 1] = np.pi + err_q2
    x[:, 2] = err_q3
    return x


def _time_to_upright(t, x):
    """The demo summary's ``time_to_upright_s`` of states x at times t (control from t = 0)."""
    from cartpend_bringup.plotting import Run
    from cartpend_bringup.summary import summarize

    return summarize(Run(t=t, x=x, effort=np.zeros_like(t)))["time_to_upright_s"]


def test_summary_time_to_upright_of_an_exponential_approach():
    """|q2 - pi| = 3 e^{-t}: below 0.05 rad from t = ln 60 = 4.094 s on, for good."""
    t = np.arange(0.0, 10.0 + 1e-9, 0.001)
    x = _states(t, 3.0 * np.exp(-t), 0.01 * np.sin(7 * t))
    tu = _time_to_upright(t, x)
    assert tu == pytest.approx(math.log(60.0), abs=1e-3)
    assert tu >= math.log(60.0)


def test_summary_time_to_upright_needs_the_full_hold_and_wraps_angles():
    """The summary reports cartpend_control.metrics.time_to_upright, with None where it is inf."""
    from cartpend_control.metrics import time_to_upright

    t = np.arange(0.0, 6.0 + 1e-9, 0.01)
    e3 = np.where((t > 1.0) & (t < 2.5), 0.0, 1.0)         # inside for 1.5 s only, then out ...
    e3 = np.where(t >= 3.0, 0.0, e3)                        # ... and inside from 3 s on
    x = _states(t, np.zeros_like(t), e3)
    assert _time_to_upright(t, x) == pytest.approx(3.0, abs=1e-9) == time_to_upright(t, x)
    x[:, 1] += 2 * np.pi * 3                                # q2 = 7 pi is upright too
    x[:, 2] -= 4 * np.pi
    assert _time_to_upright(t, x) == pytest.approx(3.0, abs=1e-9)
    assert _time_to_upright(t[t < 4.5], x[t < 4.5]) is None  # 2 s of hold not in the data
    assert time_to_upright(t[t < 4.5], x[t < 4.5]) == math.inf


def test_summary_figures():
    from cartpend_bringup.plotting import Run
    from cartpend_bringup.summary import format_summary, summarize

    t = np.linspace(0.0, 8.0, 801)
    x = _states(t, 3.0 * np.exp(-2 * t), 0.0 * t)
    x[:, 0] = 0.2 * np.sin(t)
    run = Run(t=t, x=x, effort=np.clip(50 * np.cos(3 * t), -40, 40), cmd_t=t, cmd_force=60 * np.cos(3 * t),
              counts={"/joint_states": 801})
    s = summarize(run, t_start=1.0)
    assert s["time_to_upright_s"] == pytest.approx(math.log(60.0) / 2 - 1.0, abs=0.011)
    assert s["cart_travel_m"] == pytest.approx(0.4, abs=1e-3)
    assert s["peak_applied_force_n"] == 40.0 and s["peak_commanded_force_n"] == 60.0
    assert s["upright_at_end"] is True and s["messages"] == {"/joint_states": 801}
    text = format_summary(dict(s, controller="c", preset="lab", mode="realtime"))
    assert "time to upright" in text and "cart travel" in text


# ---- CSV, plots, animation -----------------------------------------------------------------------
def _write_csv(path, t, x, extra=None):
    cols = ["t", "q1", "q2", "q3", "q1d", "q2d", "q3d"] + ([extra[0]] if extra else [])
    with open(path, "w") as fh:
        fh.write(",".join(cols) + "\n")
        for k in range(len(t)):
            row = [t[k], *x[k]] + ([extra[1][k]] if extra else [])
            fh.write(",".join(repr(float(v)) for v in row) + "\n")


def test_csv_round_trip_and_errors(tmp_path):
    from cartpend_bringup.plotting import load_run

    t = np.arange(0.0, 1.0, 0.01) + 5.0
    x = np.column_stack([np.sin(t), np.cos(t), t, -t, 2 * t, 0 * t])
    _write_csv(tmp_path / "a.csv", t, x, ("effort", 3 * t))
    run = load_run(tmp_path / "a.csv")
    assert np.array_equal(run.t, t - t[0]) and run.t0 == 5.0
    assert np.array_equal(run.x, x) and np.array_equal(run.effort, 3 * t)
    (tmp_path / "b.csv").write_text("t,q1\n0,1\n")
    with pytest.raises(ValueError, match="missing q2,q3,q1d,q2d,q3d"):
        load_run(tmp_path / "b.csv")
    with pytest.raises(ValueError, match="neither a bag"):
        (tmp_path / "c.txt").write_text("x")
        load_run(tmp_path / "c.txt")


def test_plot_and_animate_from_csv(tmp_path):
    from PIL import Image

    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    x = np.column_stack([0.1 * np.sin(t), np.pi * t / 2, 0.3 * np.sin(3 * t), 0.1 * np.cos(t),
                         np.full_like(t, np.pi / 2), 0.9 * np.cos(3 * t)])
    _write_csv(tmp_path / "run.csv", t, x)
    code, out, err = run_cli(["plot", str(tmp_path / "run.csv"), "-o", str(tmp_path / "p.png"), "--preset", "handout"])
    assert code == 0, err
    with Image.open(tmp_path / "p.png") as im:
        assert im.format == "PNG" and im.size[0] > 500
    code, out, err = run_cli(["animate", str(tmp_path / "run.csv"), "-o", str(tmp_path / "a.gif"),
                              "--preset", "handout", "--fps", "10", "--rail-length", "4"])
    assert code == 0, err
    with Image.open(tmp_path / "a.gif") as im:
        assert im.format == "GIF" and im.n_frames == 21      # 2 s at 10 frames per second, both ends


def test_arm_lengths_fitted_from_tip_positions():
    """Tip positions from docs/model.md's r_B = [q1 + L1 s2 + L2 s23, -(L1 c2 + L2 c23)] give back L1, L2."""
    from cartpend_bringup.animate import fit_link_lengths
    from cartpend_bringup.plotting import Run

    L1, L2 = 0.30, 0.25
    t = np.linspace(0.0, 3.0, 301)
    q = np.column_stack([0.2 * np.sin(t), 2.0 * np.sin(1.3 * t), 1.5 * np.cos(2.1 * t)])
    tip = np.column_stack([q[:, 0] + L1 * np.sin(q[:, 1]) + L2 * np.sin(q[:, 1] + q[:, 2]),
                           -(L1 * np.cos(q[:, 1]) + L2 * np.cos(q[:, 1] + q[:, 2]))])
    run = Run(t=t, x=np.column_stack([q, 0 * q]), effort=0 * t, tip_t=t, tip=tip)
    assert fit_link_lengths(run) == pytest.approx((L1, L2), abs=1e-9)
    still = Run(t=t, x=np.zeros((len(t), 6)), effort=0 * t, tip_t=t, tip=np.tile([0.0, -0.55], (len(t), 1)))
    assert fit_link_lengths(still) is None                  # q3 = 0 at rest: L1, L2 not separable


# ---- echo formatting and the bag type store ------------------------------------------------------
class _Fake:
    """Enough of a ROS message for the formatting helpers."""

    def __init__(self, **fields):
        self._fields = fields
        for k, v in fields.items():
            setattr(self, k, v)

    def get_fields_and_field_types(self):
        return {k: "x" for k in self._fields}


def test_echo_text_and_csv_helpers():
    from cartpend_bringup.echo import flatten, joint_state_row, to_text

    stamp = _Fake(sec=3, nanosec=500_000_000)
    msg = _Fake(header=_Fake(stamp=stamp, frame_id=""), name=["elbow", "cart_slider", "shoulder"],
                position=[0.3, 0.1, 0.2], velocity=[3.0, 1.0, 2.0], effort=[0.0, 7.5, 0.0])
    assert joint_state_row(msg) == [3.5, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 7.5]
    lines = to_text(msg)
    assert lines[0] == "header:" and lines[1] == "  stamp:" and "    sec: 3" in lines
    assert "name: [elbow, cart_slider, shoulder]" in lines and "frame_id: ''" in [s.strip() for s in lines]
    flat = flatten(msg)
    assert flat["header.stamp.nanosec"] == 500_000_000 and flat["position.2"] == 0.2
    nan = to_text(_Fake(force=math.nan, ok=True))
    assert nan == ["force: .nan", "ok: true"]


def test_bag_type_store_carries_the_cartpend_messages():
    from cartpend_bringup import msgdefs

    store = msgdefs.typestore()
    for name in ("ForceCommand", "ControllerStatus", "SimulatorStatus"):
        assert f"cartpend_msgs/msg/{name}" in store.fielddefs
    FC = store.types["cartpend_msgs/msg/ForceCommand"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    msg = FC(header=Header(stamp=Time(sec=7, nanosec=9), frame_id="w"), force=-1.25)
    raw = store.serialize_cdr(msg, "cartpend_msgs/msg/ForceCommand")
    # CDR little endian: 4 header bytes, sec, nanosec, frame_id (len 2 incl. NUL), pad to 8, float64
    assert bytes(raw[:4]) == b"\x00\x01\x00\x00"
    back = store.deserialize_cdr(raw, "cartpend_msgs/msg/ForceCommand")
    assert back.force == -1.25 and back.header.stamp.sec == 7 and back.header.frame_id == "w"
    assert msgdefs.known_type("/ns/joint_states", "/ns") == "sensor_msgs/msg/JointState"
    assert msgdefs.resolve_known("/clock", "/ns") == "/clock"
    assert msgdefs.resolve_known("/joint_states", "/ns") == "/ns/joint_states"


class _FakeNode:
    """Just enough of an rclpy node for BagRecorder: subscriptions are callbacks the test calls itself."""

    def __init__(self):
        self.callbacks, self.timers = {}, []

    def get_namespace(self):
        return "/"

    def get_topic_names_and_types(self):
        return []

    def get_publishers_info_by_topic(self, topic):
        return []

    def create_timer(self, period, callback, clock=None):
        self.timers.append((period, callback))
        return callback

    def destroy_timer(self, timer):
        pass

    def create_subscription(self, cls, topic, callback, qos, raw=False):
        assert raw
        self.callbacks[topic] = callback
        return topic

    def destroy_subscription(self, sub):
        pass


def _snapshot_and_recover(partial_dir, tmp_path, name, cut=None):
    """What a kill at this moment leaves (the .mcap's bytes, optionally cut to ``cut`` bytes), recovered."""
    import pathlib
    from cartpend_bringup import bag_recover

    src = next(pathlib.Path(partial_dir).glob("*.mcap")).read_bytes()
    snap = tmp_path / f"{name}.partial"
    snap.mkdir()
    (snap / f"{name}.partial.mcap").write_bytes(src if cut is None else src[:cut])
    result = bag_recover.recover(snap)
    assert result["path"] == tmp_path / name and (tmp_path / name / "metadata.yaml").is_file()
    return result, len(src)


def test_recorder_flushes_chunks_on_time_and_a_cut_file_recovers_to_its_last_chunk(tmp_path, monkeypatch):
    """The recorder's chunk flush (fake clock, fake node: no ROS), and recover() of what a kill leaves: after
    flush_period s every message written is recoverable; a file cut inside a chunk gives the chunks before."""
    from rosbags.rosbag2 import Reader

    from cartpend_bringup import bag_recover, msgdefs, recorder

    clock = [100.0]
    monkeypatch.setattr(recorder.time, "monotonic", lambda: clock[0])
    store = msgdefs.typestore()
    FC = store.types["cartpend_msgs/msg/ForceCommand"]

    def cdr(k):
        return bytes(store.serialize_cdr(FC(header=store.types["std_msgs/msg/Header"](
            stamp=store.types["builtin_interfaces/msg/Time"](sec=k, nanosec=0), frame_id=""), force=float(k)),
            "cartpend_msgs/msg/ForceCommand"))

    node = _FakeNode()
    rec = recorder.BagRecorder(node, tmp_path / "bag", ["/force_command"], flush_period=0.5)
    assert [p for p, _ in node.timers] == [0.5, 0.25]          # discovery, flush check at half the period
    write = node.callbacks["/force_command"]
    for k in range(100):                                        # 0.4 s: no flush due yet
        clock[0] += 0.004
        write(cdr(k))
    res, _ = _snapshot_and_recover(rec.partial, tmp_path, "early")
    assert res["counts"] == {}                                  # (the old recorder: never anything until 1 MiB)
    clock[0] += 0.2
    write(cdr(100))                                             # 0.6 s since the start: this write flushes
    res, size_a = _snapshot_and_recover(rec.partial, tmp_path, "a")
    assert res["counts"] == {"/force_command": 101} and res["dropped_bytes"] == 0
    for k in range(101, 151):
        write(cdr(k))
    clock[0] += 0.49
    node.timers[1][1]()                                          # not due yet
    assert _snapshot_and_recover(rec.partial, tmp_path, "not_yet")[0]["counts"] == {"/force_command": 101}
    clock[0] += 0.02
    node.timers[1][1]()                                          # 0.51 s since the last flush: the timer flushes
    res, size_b = _snapshot_and_recover(rec.partial, tmp_path, "b")
    assert res["counts"] == {"/force_command": 151} and res["chunks"] == 2
    # cut in the message index after the second chunk: the chunk is whole; cut inside it: the first only
    for name, cut, n in (("cut1", size_b - 1, 151), ("cut2", (size_a + size_b) // 2, 101), ("cut3", size_a + 5, 101)):
        res, _ = _snapshot_and_recover(rec.partial, tmp_path, name, cut=cut)
        assert res["counts"] == {"/force_command": n} and res["dropped_bytes"] > 0, name
    with Reader(tmp_path / "b") as reader:                      # the recovered bag, by rosbags
        got = [store.deserialize_cdr(raw, c.msgtype).force for c, _t, raw in reader.messages()]
        assert reader.connections[0].msgtype == "cartpend_msgs/msg/ForceCommand"
    assert got == [float(k) for k in range(151)]
    assert rec.close() == tmp_path / "bag"
    with Reader(tmp_path / "bag") as reader:
        assert reader.message_count == 151
    with pytest.raises(bag_recover.RecoveryError, match="not an MCAP file"):
        bad = tmp_path / "junk.partial"
        bad.mkdir()
        (bad / "junk.partial.mcap").write_bytes(b"hello")
        bag_recover.recover(bad)
