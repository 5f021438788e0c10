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
  rate         the publish rate is at least --min-rate Hz (from the publisher's sequence numbers over its
               write times, so states this checker missed still count)
  effort       effort[0] shows the commanded force (a small --test-force) within --force-tolerance, within
               0.1 s (or 10 periods) of the first command, and keeps it
  limit        a command of 10 x force_limit is applied as exactly +-force_limit (both signs, each held for
               --pulse s of stamps once it shows), and effort[0] never exceeds the limit
  units        velocities agree with the finite differences of positions between consecutive states over
               the pulses, within 20 % (SI, same units: catches mm vs m, deg vs rad)
  nan          NaN commands are rejected: effort[0] stays finite and at the command before them, or 0 only
               where the watchdog may have tripped (0.8 command_timeout or more after the last valid
               command), and the next valid command shows
  watchdog     without commands, effort[0] holds the last command, becomes exactly 0 between 0.8
               command_timeout and command_timeout + one period + 0.1 s after it, and stays 0
  tip          tip_position, if published, is finite and in frame 'world' (optional for a driver)

Timing is taken from the middleware: a state counts from when it reached the checker's reader (rmw's
receive timestamp), not from when the checker's Python callback got to it, and each callback takes every
state waiting and answers the newest.  On a busy machine the checker falls behind a 500 Hz driver; before,
its queue of 100 states (0.2 s) was counted against the driver.  A phase in which the checker itself went
without commanding for half of command_timeout (it could have tripped a correct watchdog) is repeated, up
to three times.

``force_limit`` and ``command_timeout`` are read from the driver node's parameters when it has them, else
given with --force-limit / --command-timeout.  Prints PASS / FAIL / SKIP per check; exit status 0 only if
no check fails.

Caution on real hardware: the limit check drives the cart at the full force limit for --pulse seconds in
each direction once the limit shows (about 3 cm each way on the lab rig, plus what the cart travels
during the driver's latency); keep the rail clear and the pendulum free.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import NamedTuple

import numpy as np

from cartpend_bringup import msgdefs

JOINT_NAMES = ("cart_slider", "shoulder", "elbow")


class Result:
    def __init__(self, name: str, status: str, detail: str):
        self.name, self.status, self.detail = name, status, detail

    def line(self) -> str:
        return f"{self.status:4s} {self.name}: {self.detail}"


class State(NamedTuple):
    """A joint_states message as the checker received it."""
    recv: float       # s, system clock: when it reached this node's reader (the middleware's receive time)
    msg: object
    seq: int          # the publisher's sequence number (0: the middleware did not say)
    sent: float       # s, system clock: when the driver wrote it (0.0: unknown)


class Phase(NamedTuple):
    """What the driver reported while the checker answered every state with one force (``_command``)."""
    reached: bool      # effort[0] reached the target within the latency bound
    latency: float     # s from the phase's first command to the first state showing the target (inf if none)
    held: np.ndarray   # effort[0] from that state to the end of the phase
    seen: np.ndarray   # effort[0] of every state received during the phase
    stall: float       # s, the longest time the checker itself went without commanding during the phase


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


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
        self.states: list[State] = []
        self.sends: list[tuple[float, float]] = []      # (system clock s, force) of every command
        self.tips: list = []
        self.answer = None                              # float, nan, or None (silent)
        self._ForceCommand, self._JointState = ForceCommand, JointState
        self.pub = node.create_publisher(ForceCommand, "force_command", 10)
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        # best effort matches reliable and best-effort (sensor-data) publishers alike, as the controller does
        self._js_sub = node.create_subscription(JointState, "joint_states", self._on_state,
                                                QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._tip_sub = node.create_subscription(PointStamped, "tip_position", self.tips.append, 10)
        self.js_topic = msgdefs.absolute_topic("joint_states", node.get_namespace())
        self.fc_topic = msgdefs.absolute_topic("force_command", node.get_namespace())

    @property
    def last_command_wall(self):
        return self.sends[-1][0] if self.sends else None

    # ---- plumbing -------------------------------------------------------------------------
    def _record(self, msg, info: dict) -> None:
        recv = info.get("received_timestamp") or 0
        self.states.append(State(recv * 1e-9 if recv > 0 else time.time(), msg,
                                 int(info.get("publication_sequence_number") or 0),
                                 (info.get("source_timestamp") or 0) * 1e-9))

    def _on_state(self, msg, info) -> None:
        """Record the state and every state waiting behind it, then answer the newest one.  (Two
        parameters, neither optional: that is how rclpy knows to pass the message info.)

        Timing is taken from the middleware (when each state reached this reader), not from when this
        callback ran: on a busy machine the checker falls behind a 500 Hz driver, and a queue of 100 states
        is 0.2 s that belong to the checker, not to the driver."""
        from rclpy.exceptions import InvalidHandle

        self._record(msg, info)
        try:
            handle = self._js_sub.handle
            with handle:
                for _ in range(100):
                    taken = handle.take_message(self._JointState, False)
                    if taken is None:
                        break
                    self._record(*taken)
        except InvalidHandle:
            pass
        if self.answer is not None:
            newest = self.states[-1].msg
            self.pub.publish(self._ForceCommand(header=newest.header, force=float(self.answer)))
            self.sends.append((time.time(), float(self.answer)))

    def _spin_once(self, timeout_sec: float) -> None:
        self.executor.spin_once(timeout_sec=timeout_sec)
        if self._tip_sub is not None and len(self.tips) >= 20:   # enough to check: spare the CPU
            self.node.destroy_subscription(self._tip_sub)
            self._tip_sub = None

    def spin_until(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                return False
            self._spin_once(0.01)
        return True

    def report(self, name: str, ok: bool | None, detail: str) -> bool:
        r = Result(name, "SKIP" if ok is None else ("PASS" if ok else "FAIL"), detail)
        self.results.append(r)
        print(r.line(), file=self.out, flush=True)
        return bool(ok) or ok is None

    def _joint_index(self, msg):
        names = list(msg.name)
        return [names.index(j) for j in JOINT_NAMES] if all(j in names for j in JOINT_NAMES) else None

    def _effort(self, msg):
        idx = self._joint_index(msg)
        return msg.effort[idx[0]] if idx is not None and len(msg.effort) > idx[0] else None

    def _command(self, force: float, target, hold: float, latency_bound: float) -> Phase:
        """Answer every state with ``force`` until effort[0] shows ``target`` (a value, or a predicate of
        effort[0]), then for ``hold`` s of the driver's stamps; stop waiting for the target once a state
        has arrived ``latency_bound`` s after the phase's first command without it (so a driver that never
        shows it is pushed no longer than that).  Every wait ends on states received, not on this
        process's clock, except for the guard ``timeout`` (a driver that stops publishing)."""
        hit = target if callable(target) else (lambda e: abs(e - target) <= self.tol)
        self.answer = force
        i0, k0 = len(self.states), len(self.sends)
        first, cursor = None, i0

        def reached_or_late() -> bool:
            nonlocal first, cursor
            if len(self.sends) == k0:
                return False
            t_cmd = self.sends[k0][0]
            while first is None and cursor < len(self.states):
                st = self.states[cursor]
                e = self._effort(st.msg)
                if st.recv >= t_cmd and e is not None and math.isfinite(e) and hit(e):
                    first = cursor
                elif st.recv > t_cmd + latency_bound:
                    return True
                cursor += 1
            return first is not None
        self.spin_until(reached_or_late, self.timeout)
        if first is not None:
            s_end = _stamp_s(self.states[first].msg) + hold
            self.spin_until(lambda: _stamp_s(self.states[-1].msg) >= s_end, self.timeout)
        seen = [(st.recv, self._effort(st.msg)) for st in self.states[i0:]]
        seen = np.asarray([e for _, e in seen if e is not None], dtype=float)
        sends = [w for w, _ in self.sends[k0:]]
        stall = float(np.max(np.diff([*sends, time.time()]))) if sends else math.inf
        if first is None:
            return Phase(False, math.inf, np.asarray([], dtype=float), seen, stall)
        latency = self.states[first].recv - sends[0]
        held = np.asarray([e for e in (self._effort(st.msg) for st in self.states[first:]) if e is not None],
                          dtype=float)
        return Phase(latency <= latency_bound, latency, held, seen, stall)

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
        n1 = len(self.states)
        t_start = self.states[-1].recv if self.states else time.time()
        if not self.spin_until(lambda: len(self.states) - n1 >= 20 and self.states[-1].recv - t_start >= 1.0,
                               self.timeout):
            self.report("rate", False, f"only {len(self.states) - n1} joint_states in {self.timeout:g} s")
            return False
        window = self.states[n1:]
        self._check_messages([st.msg for st in window])
        rate, how = self._rate(window)
        self.report("rate", rate >= self.min_rate, f"{rate:.1f} Hz (needs >= {self.min_rate:g} Hz; {how}, "
                                                   f"{len(window)} states received)")
        period = 1.0 / rate if rate > 0 else 0.1
        # the checker's own pauses (it answers from a Python callback) may trip a correct driver's watchdog
        # when they approach command_timeout: a phase in which it paused for half of that is repeated
        own_pause = 0.5 * cmd_timeout if cmd_timeout else 0.05

        # -- 2: effort reflects a small command
        latency_bound = max(0.1, 10 * period)
        hold = max(0.2, 20 * period)
        for attempt in range(3):
            ph = self._command(self.test_force, self.test_force, hold, latency_bound)
            good = ph.reached and bool(np.all(np.abs(ph.held - self.test_force) <= self.tol))
            if good or ph.stall <= own_pause:
                break
            self._command(0.0, 0.0, 0.05, latency_bound)     # and again from rest
        again = f" (attempt {attempt + 1}: the checker paused before)" if attempt else ""
        self.report("effort", good, f"commanded {self.test_force:g} N: effort[0] = {self.test_force:g} N within "
                                    f"{self.tol:g} N after {ph.latency * 1e3:.1f} ms and over the next "
                                    f"{len(ph.held)} states{again}"
                    if good else f"commanded {self.test_force:g} N: effort[0] in {_span(ph.seen)} N, "
                                 f"{_reached(ph, latency_bound)}{again}")

        # -- 3: the force limit, both signs: full force for --pulse s of stamps each way, once it shows
        big = 10.0 * limit if limit else 1.0e4
        for attempt in range(3):
            seen, motion_from = {}, len(self.states)
            for sign in (+1.0, -1.0):
                if limit:
                    ph = self._command(sign * big, sign * limit, self.pulse, latency_bound)
                    good = ph.reached and bool(np.all(np.abs(ph.held - sign * limit) <= self.tol)) and \
                        bool(np.all(np.abs(ph.seen) <= limit + self.tol))
                else:
                    ph = self._command(sign * big, lambda e, s=sign: e * s > self.test_force + self.tol,
                                       self.pulse, latency_bound)
                    good = ph.reached and bool(np.all(np.sign(ph.held) == sign) and np.all(np.abs(ph.held) < big)
                                               and np.ptp(ph.held) <= self.tol)
                seen[sign] = (good, ph)
            self._command(0.0, 0.0, max(0.1, 10 * period), latency_bound)
            motion = self.states[motion_from:]
            good = all(v[0] for v in seen.values())
            if good or max(v[1].stall for v in seen.values()) <= own_pause:
                break
        what = f"limit {limit:g} N" if limit else \
            "force_limit unknown (give --force-limit): checked |effort| < command, constant"
        detail = ", ".join(f"{'+' if s > 0 else '-'}{big:g} N -> effort[0] in {_span(ph.seen)} N "
                           f"({_reached(ph, latency_bound, 'the limit' if limit else 'a constant')}, then "
                           f"{len(ph.held)} states)" for s, (_, ph) in seen.items())
        again = f" (attempt {attempt + 1}: the checker paused before)" if attempt else ""
        self.report("limit", good, f"{detail} ({what}){again}")
        self._check_units(motion)

        # -- 4: NaN commands are rejected: the valid command before them holds.  effort[0] may be 0 only
        # where the watchdog may have tripped: in states received 0.8 command_timeout (the watchdog check's
        # earliest) or later after the last valid command was sent; three NaN commands or more, then valid
        # ones again; repeated (up to three times) while the checker itself took more than half of
        # command_timeout between its valid commands
        F = self.test_force
        nan_for = 0.1 * cmd_timeout if cmd_timeout else max(0.1, 5 * period)
        for attempt in range(3):
            self._command(F, F, 0.05, latency_bound)
            k0, i0 = len(self.sends), len(self.states)
            self.answer = math.nan
            self.spin_until(lambda: len(self.sends) - k0 >= 3 and self.sends[-1][0] - self.sends[k0][0] >= nan_for,
                            self.timeout)
            back = self._command(F, F, 0.05, latency_bound)
            last_valid = self.sends[k0 - 1][0] if k0 else -math.inf
            gap = next((w for w, f in self.sends[k0:] if math.isfinite(f)), math.inf) - last_valid
            if cmd_timeout is None or gap <= 0.5 * cmd_timeout:
                break
        rows = [(st.recv, self._effort(st.msg)) for st in self.states[i0:]]
        rows = [(w, e) for w, e in rows if e is not None]
        e = np.asarray([x for _, x in rows], dtype=float)
        may_trip = np.asarray([cmd_timeout is None or w >= last_valid + 0.8 * cmd_timeout for w, _ in rows],
                              dtype=bool)
        finite = len(e) > 0 and bool(np.all(np.isfinite(e)))
        allowed = (np.abs(e - F) <= self.tol) | ((e == 0.0) & may_trip)
        good = finite and back.reached and bool(np.all(allowed))
        zeros = int(np.sum(e == 0.0))
        rule = (f"at the held {F:g} N, or 0 N in the {int(np.sum(may_trip))} states from 0.8 command_timeout on "
                if cmd_timeout else f"at the held {F:g} N or 0 N (command_timeout unknown) ")
        self.report("nan", good, f"NaN commands: effort[0] stayed finite and {rule}({zeros} at 0 N; no valid "
                                 f"command for {gap * 1e3:.0f} ms) over {len(e)} states, then followed the next "
                                 "valid command" if good else
                    f"effort[0] after NaN commands: {e[:12].tolist()}; it must stay finite and {rule}"
                    f"(no valid command for {gap * 1e3:.0f} ms)"
                    + ("" if back.reached else "; the next valid command did not show"))

        # -- 5: watchdog
        wait = (cmd_timeout + 1.0) if cmd_timeout else self.timeout
        for _attempt in range(3):
            self._command(self.test_force, self.test_force, max(0.05, 5 * period), latency_bound)
            self.answer = None
            last_cmd = self.last_command_wall
            i0 = len(self.states)
            zero, cursor = None, i0

            def zero_then_more() -> bool:
                nonlocal zero, cursor
                while zero is None and cursor < len(self.states):
                    if self._effort(self.states[cursor].msg) == 0.0:
                        zero = cursor
                    cursor += 1
                if zero is None:
                    return self.states[-1].recv > last_cmd + wait
                return _stamp_s(self.states[zero].msg) + max(0.05, 5 * period) <= _stamp_s(self.states[-1].msg)
            self.spin_until(zero_then_more, wait + self.timeout)
            # a zero received before the last command answers an earlier gap in the checker's commands
            # (it stalled beyond command_timeout while commanding): not this phase's; the phase again
            if zero is None or self.states[zero].recv >= last_cmd:
                break
        efforts = [self._effort(st.msg) for st in self.states[i0:]]
        delay = (self.states[zero].recv - last_cmd) if zero is not None else math.inf
        before = [e for e in efforts[:zero - i0 if zero is not None else None] if e is not None]
        after = [e for e in efforts[zero - i0:] if e is not None] if zero is not None else []
        held = bool(np.all(np.abs(np.asarray(before, dtype=float) - self.test_force) <= self.tol))
        stays = zero is not None and all(e == 0.0 for e in after)
        when = f"{delay:.3f} s" if zero is not None else f"never within {wait:g} s"
        if cmd_timeout:
            low, high = 0.8 * cmd_timeout, cmd_timeout + period + 0.1
            good = stays and held and low <= delay <= high
            self.report("watchdog", good, f"effort[0] = 0 {when} after the last command (allowed "
                                          f"[{low:.3f}, {high:.3f}] s, command_timeout {cmd_timeout:g} s): "
                                          f"{'held' if held else 'NOT held'} at {self.test_force:g} N over "
                                          f"{len(before)} states before, "
                                          f"{'then 0 over' if stays else 'NOT 0 throughout'} {len(after)} states")
        else:
            self.report("watchdog", stays, f"effort[0] = 0 {when} after the last command, then over "
                                           f"{len(after)} states (command_timeout unknown: give --command-timeout)")
        # leave the plant at rest-force 0, and stop commanding
        self._command(0.0, 0.0, 0.02, latency_bound)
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

    @staticmethod
    def _rate(window: list[State]) -> tuple[float, str]:
        """The driver's publish rate over ``window``, and where it comes from: its sequence numbers and
        write times when the middleware gives them (what was published, whether or not this checker kept
        up), else the states received over their receive times."""
        a, b = window[0], window[-1]
        if a.seq > 0 and b.seq > a.seq and b.sent > a.sent > 0:
            return (b.seq - a.seq) / (b.sent - a.sent), "published, by sequence numbers"
        return ((len(window) - 1) / (b.recv - a.recv) if b.recv > a.recv else 0.0), "received"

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
        stamps = np.array([_stamp_s(m) for m in msgs])
        steps = np.diff(stamps)
        repeats = [k for k in np.where(steps == 0)[0] if msgs[k] == msgs[k + 1]]
        bad = int(np.sum(steps < 0)) + int(np.sum(steps == 0)) - len(repeats)
        inc = steps[steps > 0]
        self.report("stamps", len(inc) > 0 and bad == 0,
                    f"increasing over {len(stamps)} messages ({len(repeats)} unchanged repeats), step "
                    f"{np.median(inc) * 1e3:.3f} ms (median)" if len(inc) and bad == 0 else
                    f"{int(np.sum(steps < 0))} backward steps, {int(np.sum(steps == 0)) - len(repeats)} "
                    "changed states with a repeated stamp")

    def _check_units(self, states: list[State]) -> None:
        """Velocity vs the finite difference of position over the limit pulses (cart motion), between
        consecutive states only (by the publisher's sequence numbers where known, else by stamps one
        typical step apart): a difference across a lost state is no test of the units."""
        rows = []
        for st in states:
            idx = self._joint_index(st.msg)
            m = st.msg
            if idx is not None and len(m.velocity):
                rows.append([st.seq, _stamp_s(m), *[m.position[i] for i in idx], *[m.velocity[i] for i in idx]])
        a = np.array(rows) if rows else np.zeros((0, 8))
        dt = np.diff(a[:, 1]) if len(a) > 1 else np.zeros(0)
        if len(a) > 1 and np.all(a[:, 0] > 0):
            keep = (np.diff(a[:, 0]) == 1) & (dt > 0)
        else:
            typical = np.median(dt[dt > 0]) if np.any(dt > 0) else 0.0
            keep = (dt > 0) & (dt <= 1.5 * typical)
        if int(np.sum(keep)) < 10:
            self.report("units", None, f"only {int(np.sum(keep))} pairs of consecutive states with velocities "
                                       "during the force pulses")
            return
        fd = np.diff(a[:, 2:5], axis=0)[keep] / dt[keep, None]
        mid = 0.5 * (a[1:, 5:8] + a[:-1, 5:8])[keep]
        details, good = [], True
        for j, name in enumerate(JOINT_NAMES):
            scale = np.max(np.abs(mid[:, j]))
            if scale < 1e-3:
                details.append(f"{name}: no motion")
                continue
            err = np.max(np.abs(fd[:, j] - mid[:, j])) / scale
            good &= err < 0.2
            details.append(f"{name}: max |dq/dt - q'| = {100 * err:.1f} % of max |q'|")
        self.report("units", bool(good), "; ".join(details) + f" ({int(np.sum(keep))} consecutive pairs)")


def _span(e: np.ndarray) -> str:
    return f"[{np.min(e):.6g}, {np.max(e):.6g}]" if len(e) else "[no states]"


def _reached(ph: Phase, bound: float, what: str = "it") -> str:
    if math.isinf(ph.latency):
        return f"did not show {what} within {bound:.3f} s"
    return f"showed {what} after {ph.latency * 1e3:.1f} ms (allowed {bound * 1e3:.0f} ms)"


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
