"""``cartpend check-driver``: conformance check of a running plant (simulator or real cart driver).

It plays the controller's part of the driver contract (docs/driver-contract.md): it subscribes
``joint_states``, answers every state with a ``force_command`` that carries the state's stamp (so lockstep
simulators advance too), and checks

  graph        a JointState publisher on joint_states and a ForceCommand subscriber on force_command (QoS
               reported: the controller matches reliable and best-effort state publishers), and no other
               node commanding force
  names        the joints cart_slider, shoulder, elbow are present
  lengths      position and effort have one entry per name; velocity one per name, or none (a driver
               that measures positions only: the controller estimates the rates)
  finite       every value of the three joints is finite
  stamps       header stamps strictly increase
  rate         the publish rate is at least --min-rate Hz (measured in wall time)
  effort       effort[0] equals the commanded force (a small --test-force) within --force-tolerance
  limit        a command far beyond the force limit is applied as +-force_limit (both signs)
  units        velocities agree with the finite differences of positions over stamps (SI, same units)
  nan          a NaN command is rejected: effort[0] stays finite (the held command, or 0 after the watchdog)
  watchdog     without commands, effort[0] becomes exactly 0 within command_timeout (+ one period and
               a margin for the wall-clock scheduling of this checker)
  tip          tip_position, if published, is finite and in frame 'world' (optional for a driver)

``force_limit`` and ``command_timeout`` are read from the driver node's parameters when it has them, else
given with --force-limit / --command-timeout.  Prints PASS / FAIL / SKIP per check; exit status 0 only if
no check fails.

Caution on real hardware: the limit check drives the cart at the full force limit for --pulse seconds in
each direction (about 3 cm on the lab rig); keep the rail clear and the pendulum free.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from cartpend_bringup import msgdefs

JOINT_NAMES = ("cart_slider", "shoulder", "elbow")


class Result:
    def __init__(self, name: str, status: str, detail: str):
        self.name, self.status, self.detail = name, status, detail

    def line(self) -> str:
        return f"{self.status:4s} {self.name}: {self.detail}"


class DriverChecker:
    """The checks, on a node of the caller's context (see the module docstring)."""

    def __init__(self, node, executor, *, timeout: float = 10.0, min_rate: float = 20.0,
                 test_force: float = 1.0, force_tolerance: float = 0.01, force_limit: float | None = None,
                 command_timeout: float | None = None, pulse: float = 0.05, out=None):
        from cartpend_msgs.msg import ForceCommand
        from geometry_msgs.msg import PointStamped
        from sensor_msgs.msg import JointState

        self.node, self.executor = node, executor
        self.timeout, self.min_rate = timeout, min_rate
        self.test_force, self.tol = test_force, force_tolerance
        self.force_limit, self.command_timeout, self.pulse = force_limit, command_timeout, pulse
        self.out = out or sys.stdout
        self.results: list[Result] = []
        self.states: list[tuple[float, object]] = []   # (wall receive time, msg)
        self.tips: list = []
        self.answer = None                              # float, nan, or None (silent)
        self.last_command_wall = None
        self._ForceCommand = ForceCommand
        self.pub = node.create_publisher(ForceCommand, "force_command", 10)
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        # best effort matches reliable and best-effort (sensor-data) publishers alike, as the controller does
        node.create_subscription(JointState, "joint_states", self._on_state,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        node.create_subscription(PointStamped, "tip_position", self.tips.append, 10)
        self.js_topic = msgdefs.absolute_topic("joint_states", node.get_namespace())
        self.fc_topic = msgdefs.absolute_topic("force_command", node.get_namespace())

    # ---- plumbing -------------------------------------------------------------------------
    def _on_state(self, msg) -> None:
        self.states.append((time.monotonic(), msg))
        if self.answer is not None:
            self.pub.publish(self._ForceCommand(header=msg.header, force=float(self.answer)))
            self.last_command_wall = time.monotonic()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.01, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def report(self, name: str, ok: bool | None, detail: str) -> bool:
        r = Result(name, "SKIP" if ok is None else ("PASS" if ok else "FAIL"), detail)
        self.results.append(r)
        print(r.line(), file=self.out, flush=True)
        return bool(ok) or ok is None

    def _joint_index(self, msg):
        names = list(msg.name)
        return [names.index(j) for j in JOINT_NAMES] if all(j in names for j in JOINT_NAMES) else None

    def _efforts(self, since_wall: float, skip: int = 3, settle: float = 0.05) -> np.ndarray:
        """effort[0] of the states received after ``since_wall`` + ``settle`` s, skipping ``skip`` states."""
        sel = [(w, m) for w, m in self.states if w >= since_wall][skip:]
        sel = [(w, m) for w, m in sel if w >= since_wall + settle] or sel
        out = []
        for _, m in sel:
            idx = self._joint_index(m)
            if idx is not None and len(m.effort) > idx[0]:
                out.append(m.effort[idx[0]])
        return np.asarray(out, dtype=float)

    def _settled(self, since_wall: float, target: float, max_latency: float):
        """Did effort[0] reach ``target`` within ``max_latency`` s of ``since_wall`` and stay there?

        Returns (ok, latency s, efforts after the transition).
        """
        rows = []
        for w, m in self.states:
            idx = self._joint_index(m)
            if w >= since_wall and idx is not None and len(m.effort) > idx[0]:
                rows.append((w, m.effort[idx[0]]))
        first = next((k for k, (_, e) in enumerate(rows) if abs(e - target) <= self.tol), None)
        if first is None:
            return False, math.inf, np.asarray([e for _, e in rows], dtype=float)
        latency = rows[first][0] - since_wall
        after = np.asarray([e for _, e in rows[first:]], dtype=float)
        ok = latency <= max_latency and bool(np.all(np.abs(after - target) <= self.tol))
        return ok, latency, after

    def _driver_parameters(self) -> dict:
        """force_limit and command_timeout of the node publishing joint_states, if it exposes them."""
        from rcl_interfaces.srv import GetParameters

        def named():
            infos = self.node.get_publishers_info_by_topic(self.js_topic)
            return [i for i in infos if not i.node_name.startswith("_NODE_NAME_UNKNOWN")]
        self.spin_until(lambda: bool(named()), 2.0)
        infos = named()
        if not infos:
            return {}
        info = infos[0]
        ns = info.node_namespace.rstrip("/")
        client = self.node.create_client(GetParameters, f"{ns}/{info.node_name}/get_parameters")
        try:
            if not self.spin_until(client.service_is_ready, 2.0):
                return {}
            names = ["force_limit", "command_timeout"]
            future = client.call_async(GetParameters.Request(names=names))
            if not self.spin_until(future.done, 2.0) or future.result() is None:
                return {}
            out = {}
            for name, value in zip(names, future.result().values):
                v = value.double_value if value.type == 3 else (value.integer_value if value.type == 2 else None)
                if v is not None and math.isfinite(v) and v > 0:
                    out[name] = float(v)
            return out
        finally:
            self.node.destroy_client(client)

    # ---- the checks -----------------------------------------------------------------------
    def run(self) -> bool:
        from rclpy.qos import ReliabilityPolicy

        ok = self.spin_until(lambda: self.node.count_publishers(self.js_topic) > 0 and
                             self.node.count_subscribers(self.fc_topic) > 0, self.timeout)
        # the graph learns node names a little after the endpoints; and our publisher must be matched
        self.spin_until(lambda: self.pub.get_subscription_count() > 0 and all(
            not i.node_name.startswith("_NODE_NAME_UNKNOWN")
            for i in self.node.get_publishers_info_by_topic(self.js_topic)), 2.0)
        pubs = self.node.get_publishers_info_by_topic(self.js_topic)
        subs = [s for s in self.node.get_subscriptions_info_by_topic(self.fc_topic)
                if s.node_name != self.node.get_name()]
        others = [p for p in self.node.get_publishers_info_by_topic(self.fc_topic)
                  if p.node_name != self.node.get_name()]
        problems = []
        if not pubs:
            problems.append(f"no publisher on {self.js_topic}")
        if not subs:
            problems.append(f"no subscriber on {self.fc_topic}")
        problems += [f"{self.js_topic} has type {p.topic_type}" for p in pubs
                     if p.topic_type != "sensor_msgs/msg/JointState"]
        problems += [f"{self.fc_topic} subscriber {s.node_name} has type {s.topic_type}" for s in subs
                     if s.topic_type != "cartpend_msgs/msg/ForceCommand"]
        problems += [f"another node ({p.node_name}) publishes {self.fc_topic}: stop it first" for p in others]
        if not ok or problems:
            self.report("graph", False, "; ".join(problems) or "driver not found")
            return False
        drivers = sorted({f"{p.node_namespace.rstrip('/')}/{p.node_name}" for p in pubs})
        def rel(infos):
            kinds = {"reliable" if i.qos_profile.reliability == ReliabilityPolicy.RELIABLE else "best effort"
                     for i in infos}
            return "/".join(sorted(kinds))
        self.report("graph", True, f"{', '.join(drivers)} publishes {self.js_topic} (JointState, {rel(pubs)}), "
                                   f"subscribes {self.fc_topic} (ForceCommand, {rel(subs)})")
        params = self._driver_parameters()
        limit = self.force_limit or params.get("force_limit")
        cmd_timeout = self.command_timeout or params.get("command_timeout")

        # -- 1: stream of states, answered with zero force, after a warm-up (20 states, or 0.2 s)
        self.answer = 0.0
        n0, w0 = len(self.states), time.monotonic()
        self.spin_until(lambda: len(self.states) - n0 >= 20 and time.monotonic() - w0 >= 0.2, self.timeout)
        t_start = time.monotonic()
        n1 = len(self.states)
        if not self.spin_until(lambda: len(self.states) - n1 >= 20 and time.monotonic() - t_start >= 1.0,
                               self.timeout):
            self.report("rate", False, f"only {len(self.states) - n1} joint_states in {self.timeout:g} s")
            return False
        self._check_messages([m for w, m in self.states if w >= t_start])
        walls = np.array([w for w, _ in self.states if w >= t_start])
        rate = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 and walls[-1] > walls[0] else 0.0
        self.report("rate", rate >= self.min_rate, f"{rate:.1f} Hz (needs >= {self.min_rate:g} Hz)")
        period = 1.0 / rate if rate > 0 else 0.1

        # -- 2: effort reflects a small command
        latency_bound = max(0.1, 10 * period)
        self.answer = self.test_force
        t0 = time.monotonic()
        self.spin_for(max(0.3, 3 * latency_bound))
        good, lat, e = self._settled(t0, self.test_force, latency_bound)
        self.report("effort", good, f"commanded {self.test_force:g} N: effort[0] = {self.test_force:g} N within "
                                    f"{self.tol:g} N after {lat * 1e3:.1f} ms and over the next {len(e)} states"
                    if good else f"commanded {self.test_force:g} N: effort[0] in "
                                 f"[{np.min(e) if len(e) else math.nan:.6g}, "
                                 f"{np.max(e) if len(e) else math.nan:.6g}] N, "
                                 f"settled after {lat:.3f} s (allowed {latency_bound:.3f} s)")

        # -- 3: the force limit, both signs
        big = 10.0 * limit if limit else 1.0e4
        seen = {}
        motion_from = time.monotonic()
        for sign in (+1.0, -1.0):
            self.answer = sign * big
            t0 = time.monotonic()
            self.spin_for(max(self.pulse, 2 * latency_bound))
            if limit:
                seen[sign] = self._settled(t0, sign * limit, latency_bound)
            else:
                e = self._efforts(t0, skip=0, settle=latency_bound)
                seen[sign] = (len(e) > 0 and bool(np.all(np.sign(e) == sign) and np.all(np.abs(e) < big)
                                                  and np.ptp(e) <= self.tol), math.nan, e)
        self.answer = 0.0
        self.spin_for(max(0.2, 10 * period))
        motion_to = time.monotonic()
        good = all(v[0] for v in seen.values())
        what = f"limit {limit:g} N" if limit else \
            "force_limit unknown (give --force-limit): checked |effort| < command, constant"
        detail = ", ".join(f"{'+' if s > 0 else '-'}{big:g} N -> effort[0] in "
                           f"[{np.min(v[2]) if len(v[2]) else math.nan:.6g}, "
                           f"{np.max(v[2]) if len(v[2]) else math.nan:.6g}] N"
                           for s, v in seen.items())
        self.report("limit", good, f"{detail} ({what})")
        self._check_units(motion_from, motion_to)

        # -- 4: NaN commands are rejected
        self.answer = self.test_force
        self.spin_for(max(0.2, 10 * period))
        self.answer = math.nan
        t0 = time.monotonic()
        n_before = len(self.states)
        self.spin_for(max(0.1, 5 * period))
        self.answer = self.test_force
        self.spin_for(max(0.1, 5 * period))
        e = self._efforts(t0, skip=0, settle=0.0)
        finite = len(e) > 0 and np.all(np.isfinite(e))
        allowed = finite and np.all((np.abs(e - self.test_force) <= self.tol) | (e == 0.0))
        self.report("nan", bool(allowed) and len(self.states) > n_before,
                    f"NaN commands: effort[0] stayed finite and in {{held {self.test_force:g} N, 0 N}} "
                    f"over {len(e)} states" if allowed else f"effort[0] after NaN commands: {e[:10].tolist()}")

        # -- 5: watchdog
        self.answer = self.test_force
        self.spin_for(max(0.2, 10 * period))
        self.answer = None
        last_cmd = self.last_command_wall or time.monotonic()
        wait = (cmd_timeout + 1.0) if cmd_timeout else self.timeout

        def zero_seen():
            e = self._efforts(last_cmd, skip=0, settle=0.0)
            return len(e) > 0 and e[-1] == 0.0
        got = self.spin_until(zero_seen, wait)
        zero_at = next((w for w, m in self.states if w >= last_cmd and self._joint_index(m) is not None
                        and len(m.effort) and m.effort[self._joint_index(m)[0]] == 0.0), None)
        delay = (zero_at - last_cmd) if zero_at is not None else math.inf
        if cmd_timeout:
            low, high = 0.8 * cmd_timeout, cmd_timeout + period + 0.1
            good = got and low <= delay <= high
            self.report("watchdog", good, f"effort[0] = 0 {delay:.3f} s after the last command: the command "
                                          f"held, then zero (command_timeout {cmd_timeout:g} s, allowed "
                                          f"[{low:.3f}, {high:.3f}] s)")
        else:
            self.report("watchdog", got, f"effort[0] = 0 {delay:.3f} s after the last command "
                                         "(command_timeout unknown: give --command-timeout)")
        # leave the plant at rest-force 0, and stop commanding
        self.answer = 0.0
        self.spin_for(0.05)
        self.answer = None

        # -- 6: tip_position (optional)
        if self.tips:
            bad_frame = [t.header.frame_id for t in self.tips if t.header.frame_id != "world"]
            finite = all(math.isfinite(t.point.x) and math.isfinite(t.point.y) and math.isfinite(t.point.z)
                         for t in self.tips)
            self.report("tip", not bad_frame and finite,
                        f"{len(self.tips)} tip_position messages, frame 'world', finite" if not bad_frame and finite
                        else f"frames {sorted(set(bad_frame))}, finite {finite}")
        else:
            self.report("tip", None, "tip_position not published (optional for a driver)")
        return all(r.status != "FAIL" for r in self.results)

    def _check_messages(self, msgs) -> None:
        missing = [list(m.name) for m in msgs if self._joint_index(m) is None]
        self.report("names", not missing, f"joints {', '.join(JOINT_NAMES)} in all {len(msgs)} messages"
                    if not missing else f"{len(missing)} messages lack them, e.g. names {missing[0]}")
        bad_len = [m for m in msgs if not (len(m.position) == len(m.effort) == len(m.name)
                                           and len(m.velocity) in (0, len(m.name)))]
        no_vel = sum(1 for m in msgs if not len(m.velocity))
        self.report("lengths", not bad_len, ("position, velocity, effort have one entry per name" if not no_vel else
                                             f"position, effort one entry per name; no velocities in {no_vel} of "
                                             f"{len(msgs)} messages (positions only: the controller estimates them)")
                    if not bad_len
                    else f"{len(bad_len)} messages with {len(bad_len[0].name)} names, {len(bad_len[0].position)} "
                         f"positions, {len(bad_len[0].velocity)} velocities, {len(bad_len[0].effort)} efforts")
        nonfinite = 0
        for m in msgs:
            idx = self._joint_index(m)
            if idx is None or bad_len:
                continue
            vals = [m.position[i] for i in idx] + [m.velocity[i] for i in idx if len(m.velocity)] + [m.effort[idx[0]]]
            nonfinite += not all(math.isfinite(v) for v in vals)
        self.report("finite", nonfinite == 0, "all values finite" if nonfinite == 0
                    else f"{nonfinite} messages with non-finite values")
        # strictly increasing, except that an unchanged state may be sent again with its own stamp
        # (a lockstep simulator repeats the state that waits for its command)
        stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in msgs])
        steps = np.diff(stamps)
        repeats = [k for k in np.where(steps == 0)[0] if msgs[k] == msgs[k + 1]]
        bad = int(np.sum(steps < 0)) + int(np.sum(steps == 0)) - len(repeats)
        inc = steps[steps > 0]
        self.report("stamps", len(inc) > 0 and bad == 0,
                    f"increasing over {len(stamps)} messages ({len(repeats)} unchanged repeats), step "
                    f"{np.median(inc) * 1e3:.3f} ms (median)" if len(inc) and bad == 0 else
                    f"{int(np.sum(steps < 0))} backward steps, {int(np.sum(steps == 0)) - len(repeats)} "
                    "changed states with a repeated stamp")

    def _check_units(self, t_from: float, t_to: float) -> None:
        """Velocity vs the finite difference of position during the limit pulses (cart motion)."""
        rows = []
        for w, m in self.states:
            idx = self._joint_index(m)
            if t_from <= w <= t_to and idx is not None and len(m.velocity):
                rows.append([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec,
                             *[m.position[i] for i in idx], *[m.velocity[i] for i in idx]])
        if len(rows) < 10:
            self.report("units", None, "not enough states with velocities during the force pulses")
            return
        a = np.array(rows)
        dt = np.diff(a[:, 0])
        keep = dt > 0
        fd = np.diff(a[:, 1:4], axis=0)[keep] / dt[keep, None]
        mid = 0.5 * (a[1:, 4:7] + a[:-1, 4:7])[keep]
        details, good = [], True
        for j, name in enumerate(JOINT_NAMES):
            scale = np.max(np.abs(mid[:, j]))
            if scale < 1e-3:
                details.append(f"{name}: no motion")
                continue
            err = np.max(np.abs(fd[:, j] - mid[:, j])) / scale
            good &= err < 0.2
            details.append(f"{name}: max |dq/dt - q'| = {100 * err:.1f} % of max |q'|")
        self.report("units", bool(good), "; ".join(details))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cartpend check-driver",
        description="Check a running simulator or cart driver against the driver contract "
                    "(docs/driver-contract.md). Prints PASS/FAIL per check; exit 0 only if none fails.")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="how long to wait for the driver and for each check (default 10 s)")
    p.add_argument("--min-rate", type=float, default=20.0, metavar="HZ",
                   help="lowest acceptable joint_states rate (default 20 Hz)")
    p.add_argument("--test-force", type=float, default=1.0, metavar="N",
                   help="small force commanded to check effort[0] (default 1 N)")
    p.add_argument("--force-tolerance", type=float, default=0.01, metavar="N",
                   help="allowed |effort[0] - command| (default 0.01 N)")
    p.add_argument("--force-limit", type=float, metavar="N",
                   help="the driver's force limit (default: its force_limit parameter)")
    p.add_argument("--command-timeout", type=float, metavar="S",
                   help="the driver's watchdog timeout (default: its command_timeout parameter)")
    p.add_argument("--pulse", type=float, default=0.05, metavar="S",
                   help="duration of each full-force pulse of the limit check (default 0.05 s)")
    p.add_argument("--namespace", default="/", help="namespace of the driver's topics (default /)")
    return p


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("timeout", "min_rate", "test_force", "force_tolerance", "force_limit", "command_timeout", "pulse"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    msgdefs.ensure_localhost_discovery()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(args=["cartpend_check_driver"])
    node = rclpy.create_node(f"cartpend_check_driver_{os.getpid()}", namespace=args.namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        checker = DriverChecker(node, executor, timeout=args.timeout, min_rate=args.min_rate,
                                test_force=args.test_force, force_tolerance=args.force_tolerance,
                                force_limit=args.force_limit, command_timeout=args.command_timeout,
                                pulse=args.pulse)
        ok = checker.run()
        n_fail = sum(r.status == "FAIL" for r in checker.results)
        print(f"check-driver: {'PASS' if ok else 'FAIL'} ({len(checker.results)} checks, {n_fail} failed)")
        return 0 if ok else 1
    except KeyboardInterrupt:
        return 130
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
