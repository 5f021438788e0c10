"""The executables as separate processes (as ``ros2 run`` starts them), and ``cartpend check-driver``.

Every process runs with the ``multiproc_env`` fixture's environment: LOCALHOST discovery, a ROS domain of
the test's own (reserved against other test runs, empty of other nodes, never 0), UDP only.  The probe in
this process joins that domain on a context of its own.

On a busy machine a probe can lose messages (the publishers keep the last 10 for a reader that lags), and
processes start slowly: the assertions allow for both (a command may answer a state the probe lost, if
the probe's own record has a gap there), and the timeouts are generous (they only bound a failure).
"""
from __future__ import annotations

import bisect
import math
import os
import signal
import subprocess
import threading
import time

import pytest

from _support.topic import executable, lab_flat, spin_until

pytestmark = [pytest.mark.ros, pytest.mark.multiproc]

# The nodes run in a namespace of this test run's own, so that processes of another run that happen to
# share the ROS domain id do not mix with them (the relative topic names move with the namespace).
NS = f"/mp_{os.getpid()}"


def lab_preset() -> str:
    from cartpend_bringup import presets
    return str(presets.preset_path("lab"))


def start(cmd, env):
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def stop(proc, timeout=10.0):
    """SIGINT, then (if needed) SIGKILL; returns (exit status, output, stopped by SIGINT)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, out, True
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        return proc.returncode, out, False


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def unexplained_stamps(state_stamps, command_stamps, period_ns):
    """Command stamps that answer no state the probe saw and do not fall in a gap of the probe's record.

    The probe saw ``state_stamps`` (ns); the states come every ``period_ns``.  A command may answer a state
    the probe lost (a gap of more than 1.5 periods between two states it saw) or one published after the
    probe's last state; any other stamp was never published."""
    seen = sorted(set(state_stamps))
    have = set(seen)
    bad = []
    for a in command_stamps:
        if a in have or a > seen[-1]:
            continue
        i = bisect.bisect(seen, a)
        if not (0 < i < len(seen) and seen[i] - seen[i - 1] > 1.5 * period_ns):
            bad.append(a)
    return bad


def test_unexplained_stamps_tells_a_lost_state_from_an_invented_one():
    seen = [0, 2, 4, 10, 12]                      # the probe lost 6 and 8 (period 2)
    assert unexplained_stamps(seen, [2, 6, 8, 12, 14], 2) == []
    assert unexplained_stamps(seen, [3, 11, 7], 2) == [3, 11]     # between two consecutive states: invented
    assert unexplained_stamps(seen, [-2], 2) == [-2]


@pytest.mark.timeout(300)
def test_simulator_and_controller_processes_talk(multiproc_env, probe_context):
    """`cartpend run sim` and `cartpend run control` (exec of the installed executables): the probe sees
    joint_states and force_commands, every command answers a state that was published (one the probe saw,
    or one it lost in a gap of its record), both stop cleanly on SIGINT."""
    import rclpy.node
    from cartpend_msgs.msg import ForceCommand
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    cartpend = executable("cartpend_bringup", "cartpend")
    common = ["--ros-args", "--params-file", lab_preset(), "-r", f"__ns:={NS}"]
    sim = start([cartpend, "run", "sim", *common, "-p", "initial_state:=[0.0, 3.1, 0.0, 0.0, 0.0, 0.0]"],
                multiproc_env)
    ctrl = start([cartpend, "run", "control", *common, "-p", "controller:=lqr_upright"], multiproc_env)
    node = rclpy.node.Node("multiproc_probe", context=probe_context, namespace=NS)
    states, commands = [], []
    node.create_subscription(JointState, "joint_states", states.append, 1000)
    node.create_subscription(ForceCommand, "force_command", commands.append, 1000)
    executor = SingleThreadedExecutor(context=probe_context)
    executor.add_node(node)
    period_ns = round(1e9 / float(lab_flat()["publish_rate"]))
    try:
        assert spin_until(executor, lambda: states and commands, 150.0), \
            f"saw {len(states)} joint_states and {len(commands)} force_commands"
        del states[:], commands[:]        # from here on the probe is matched with both publishers
        def in_window():   # commands answering states from the probe's first one on (a loaded controller lags)
            return [a for a in (stamp_ns(c) for c in commands) if states and a >= stamp_ns(states[0])]
        ok = spin_until(executor, lambda: len(states) >= 100 and len(in_window()) >= 40, 120.0)
        assert ok, f"saw {len(states)} joint_states and {len(in_window())} force_commands answering them"
        stamps = [stamp_ns(m) for m in states]
        answered = [a for a in (stamp_ns(c) for c in commands) if a >= min(stamps)]
        bad = unexplained_stamps(stamps, answered, period_ns)
        assert len(answered) >= 40 and not bad, \
            f"force commands carry stamps of states that were never published: {bad[:5]}"
        # (at a load of 16 the controller answered mostly states the probe lost: 4 of its distinct stamps
        # were ones the probe saw; the check above is what holds whatever the load)
        assert set(answered) & set(stamps), "no command answers a state the probe saw"
        assert all(math.isfinite(c.force) and abs(c.force) <= 40.0 for c in commands)
        assert list(states[-1].name) == ["cart_slider", "shoulder", "elbow"]
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        results = {name: stop(p) for name, p in (("controller", ctrl), ("simulator", sim))}
    for name, (code, out, by_sigint) in results.items():
        assert by_sigint, f"{name} did not stop on SIGINT:\n{out[-2000:]}"
        assert code == 0, f"{name} exited with {code}:\n{out[-2000:]}"
        assert "Traceback" not in out, out[-2000:]


CHECKS = ("graph", "names", "lengths", "finite", "stamps", "rate", "effort", "limit", "units", "nan", "watchdog",
          "tip")


def verdicts(stdout: str) -> dict:
    """check-driver's verdict per check: {name: "PASS" | "FAIL" | "SKIP"}."""
    out = {}
    for line in stdout.splitlines():
        status, _, rest = line.partition(" ")
        if status in ("PASS", "FAIL", "SKIP") and ":" in rest:
            out[rest.split(":")[0].strip()] = status
    return out


def test_verdicts_reads_each_check_line():
    text = "PASS graph: x\nFAIL limit: +400 N -> [1, 2]\nSKIP tip: not published\ncheck-driver: FAIL (3 checks)"
    assert verdicts(text) == {"graph": "PASS", "limit": "FAIL", "tip": "SKIP"}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_check_driver_passes_every_check_against_the_simulator_and_echo_reads_it(multiproc_env):
    """The lab simulator honours the whole driver contract: check-driver exits 0 with PASS on every check
    (tip_position included, which the simulator publishes).  The checks time the driver from the
    middleware's receive stamps, not from when the checker's own callback ran, so the verdicts hold with
    CPU-bound neighbours (measured on 2 cores: 10 of 10 runs beside two busy loops, 8 of 8 beside four)."""
    cartpend = executable("cartpend_bringup", "cartpend")
    sim = start([executable("cartpend_sim", "simulator"), "--ros-args", "--params-file", lab_preset(),
                 "-r", f"__ns:={NS}"], multiproc_env)
    try:
        check = subprocess.run([cartpend, "check-driver", "--timeout", "60", "--namespace", NS],
                               env=multiproc_env, capture_output=True, text=True, timeout=240)
        once = subprocess.run([cartpend, "echo", f"{NS}/joint_states", "--once", "--timeout", "60"],
                              env=multiproc_env, capture_output=True, text=True, timeout=120)
        rows = subprocess.run([cartpend, "echo", f"{NS}/joint_states", "--csv", "-n", "5", "--timeout", "60"],
                              env=multiproc_env, capture_output=True, text=True, timeout=120)
        status = subprocess.run([cartpend, "echo", f"{NS}/simulator/status", "--once", "--timeout", "60"],
                                env=multiproc_env, capture_output=True, text=True, timeout=120)
    finally:
        code, out, _ = stop(sim)
    assert sim.returncode == 0 and "Traceback" not in out, f"the simulator failed:\n{out[-3000:]}"
    assert once.returncode == 0, once.stderr + f"\nsimulator output:\n{out[-3000:]}"
    assert "name: [cart_slider, shoulder, elbow]" in once.stdout and once.stdout.rstrip().endswith("---")
    lines = rows.stdout.strip().splitlines()
    assert rows.returncode == 0 and lines[0] == "t,q1,q2,q3,q1d,q2d,q3d,effort" and len(lines) == 6
    t = [float(line.split(",")[0]) for line in lines[1:]]
    assert all(b > a for a, b in zip(t, t[1:])) and all(len(line.split(",")) == 8 for line in lines)
    assert status.returncode == 0 and "mode: realtime" in status.stdout and "real_time_factor:" in status.stdout
    report = check.stdout + check.stderr
    assert verdicts(check.stdout) == {name: "PASS" for name in CHECKS}, report
    assert check.returncode == 0 and "check-driver: PASS (12 checks, 0 failed)" in check.stdout, report
    # the rate and the timing come from the middleware's message info (sequence numbers, receive stamps)
    assert "published, by sequence numbers" in check.stdout, report


class _FakeDriver:
    """A cart driver in this process (200 Hz, a frictionless cart of 100 kg, no pendulum), with the
    faults it is given:

    limit      force limit, N (None: none, the command is applied and reported as it is)
    watchdog   command timeout, s (None: none, the last command holds forever)
    pos_scale  the cart position is published times this (1000: mm where the contract says m)
    nan_as_zero  a NaN command is applied as 0 N (instead of being rejected)
    effort_lag   effort[0] reports the force applied this many s ago

    The cart moves exactly under the force held over each tick (x += v dt + a dt^2 / 2), so the finite
    differences of the positions equal the mean of the velocities whatever the tick's jitter."""

    MASS = 100.0

    def __init__(self, context, *, limit=None, watchdog=None, pos_scale=1.0, nan_as_zero=False,
                 effort_lag=0.0):
        import collections

        import rclpy.node
        from cartpend_msgs.msg import ForceCommand
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        self.limit, self.watchdog, self.pos_scale = limit, watchdog, pos_scale
        self.nan_as_zero, self.effort_lag = nan_as_zero, effort_lag
        self.node = rclpy.node.Node("fake_driver", context=context, namespace=NS)
        self.force, self.last_command, self.x, self.v, self.t = 0.0, None, 0.0, 0.0, None
        self.history = collections.deque()        # (monotonic s, applied force)
        self.pub = self.node.create_publisher(JointState, "joint_states", 10)
        self.node.create_subscription(ForceCommand, "force_command", self._on_cmd, 10)
        self.node.create_timer(0.005, self._tick)
        self._JointState = JointState
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on_cmd(self, msg):
        if math.isfinite(msg.force):
            f = msg.force if self.limit is None else max(-self.limit, min(self.limit, msg.force))
        elif self.nan_as_zero:
            f = 0.0
        else:
            return
        self.force, self.last_command = f, time.monotonic()

    def _tick(self):
        now = time.monotonic()
        if self.watchdog is not None and self.last_command is not None and now - self.last_command > self.watchdog:
            self.force = 0.0
        if self.t is not None:
            dt, a = now - self.t, self.history[-1][1] / self.MASS
            self.x += self.v * dt + 0.5 * a * dt * dt
            self.v += a * dt
        self.t = now
        self.history.append((now, self.force))
        while len(self.history) > 1 and self.history[1][0] <= now - self.effort_lag:
            self.history.popleft()
        reported = self.history[0][1] if self.history[0][0] <= now - self.effort_lag else 0.0
        msg = self._JointState(name=["cart_slider", "shoulder", "elbow"], position=[self.x * self.pos_scale, 0.0, 0.0],
                               velocity=[self.v, 0.0, 0.0], effort=[reported, 0.0, 0.0])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)

    def _spin(self):
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self._stop = True
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


# (faults of the fake driver, the checks that must FAIL, whether every other check must PASS)
BROKEN_DRIVERS = {
    "no_limit_no_watchdog": (dict(), {"limit", "watchdog"}, True),
    "positions_in_mm_and_nan_as_zero": (dict(limit=40.0, watchdog=0.1, pos_scale=1000.0, nan_as_zero=True),
                                        {"units", "nan"}, True),
    # a late effort also makes the limit and watchdog windows late, and what the nan check sees
    "effort_reported_late": (dict(limit=40.0, watchdog=0.1, effort_lag=0.3), {"effort", "limit", "watchdog"},
                             False),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("fault", list(BROKEN_DRIVERS))
def test_check_driver_fails_exactly_the_checks_a_broken_driver_breaks(multiproc_env, probe_context, fault):
    """Each timed check can fail: a driver without force limit and watchdog fails limit and watchdog;
    one publishing the cart position in mm and applying NaN as 0 N fails units and nan; one reporting
    effort[0] 0.3 s late fails effort (and the windows that rely on it).  Where the fake honours the
    contract, the same checks pass (tip: SKIP, the fake does not publish it)."""
    faults, must_fail, others_pass = BROKEN_DRIVERS[fault]
    driver = _FakeDriver(probe_context, **faults)
    try:
        check = subprocess.run([executable("cartpend_bringup", "cartpend"), "check-driver", "--timeout", "60",
                                "--force-limit", "40", "--command-timeout", "0.1", "--namespace", NS],
                               env=multiproc_env, capture_output=True, text=True, timeout=120)
    finally:
        driver.close()
    report = check.stdout + check.stderr
    got = verdicts(check.stdout)
    assert check.returncode == 1 and "Traceback" not in check.stderr, report
    assert {name for name, v in got.items() if v == "FAIL"} >= must_fail, report
    assert got["names"] == got["lengths"] == got["finite"] == got["stamps"] == got["rate"] == "PASS", report
    if others_pass:
        assert got == {name: "FAIL" if name in must_fail else ("SKIP" if name == "tip" else "PASS")
                       for name in CHECKS}, report
