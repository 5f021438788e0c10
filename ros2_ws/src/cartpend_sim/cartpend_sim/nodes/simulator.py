"""The ``simulator`` node: the cart with a double pendulum over the topic contract (docs/interfaces.md).

A thin adapter: the physics, the force path, the watchdog and the lockstep protocol live in
:class:`cartpend_sim.sim_core.SimCore`; this node turns ROS parameters into a ``SimConfig`` and
``PlantParams``, messages into core calls, and core state back into messages.  See docs/simulator.md
for every topic, parameter and service, the lockstep protocol and the watchdog and limit behaviour.

Run it with ``simulator --ros-args --params-file ros2_ws/src/cartpend_bringup/config/<preset>.yaml``
(after ``. ./env.sh``) or ``ros2 run cartpend_sim simulator`` on a ROS install.
"""
from __future__ import annotations

import functools
import math
import sys
import threading
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from cartpend_msgs.msg import ForceCommand, SimulatorStatus
from cartpend_msgs.srv import Reset, Step
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool

from cartpend_ros.cdr import JointStateEncoder, decode_force_command
from cartpend_ros.params import RosParameters, plain_value
from cartpend_ros.qos import stream_qos
from cartpend_ros.realtime import fifo_this_thread, prioritise_node_threads, set_timer_slack_ns
from cartpend_ros.run import run_node
from cartpend_ros.subscriptions import decode_sample, subscribe_draining

from ..model.params import PLANT_PARAMS, PLANT_PREFIX, ParameterError, PlantParams
from ..pacing import LockstepPacer, RealtimeSchedule, sleep_until_ns
from ..sim_core import (SIM_PARAMS, WATCHDOG_TRIPPED, WATCHDOG_WAITING, CommandResult, ConfigError, SimConfig,
                        SimCore)
from ..ros_args import given_names
from ..urdf import JOINT_NAMES, robot_description

__all__ = ["Simulator", "main"]

NODE_NAME = "simulator"
FRAME_ID = "world"
# The work of one simulator/step call is bounded (the executor does nothing else meanwhile): at most
# MAX_STEP_PERIODS control periods and at most MAX_STEP_PHYSICS physics steps (measured: 2000 periods of
# the default rates take 0.1-0.6 s, bench/bench_simulator.py).
MAX_STEP_PERIODS = 2_000
MAX_STEP_PHYSICS = 10_000
PUBLISH_LOG_SIZE = 1 << 16          # publish instants kept for the timing statistics
PACING_SPIN_NS = 0                  # realtime: no yield loop before a deadline (see _pacing_loop)
PACING_TIMER_SLACK_NS = 1_000       # realtime pacing thread: the kernel's timer slack (default 50 us)
PACING_IDLE_S = 0.01                # realtime, thread scheduler: poll interval while paused or halted
REPEAT_WAITING_STATE_S = 1.0        # lockstep, before any answer: repeat the waiting state this often
PACER_SLACK_NS = 20_000_000         # lockstep with max_realtime_factor: lateness made up at once (wall ns)
def _stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _kv(key: str, value: Any) -> KeyValue:
    if isinstance(value, float):
        value = f"{value:.6g}"
    return KeyValue(key=key, value=str(value))


def _callback(method):
    """Wrap a node callback: it holds the node's lock (in realtime mode with the thread scheduler the
    pacing thread steps the core while the executor runs the other callbacks: each sees the core
    between two steps, never in the middle of one), and an error raised because the context is shutting
    down (Ctrl-C arrived in the middle of a publish) ends the callback quietly instead of printing a
    traceback."""
    @functools.wraps(method)
    def wrapper(self, *args):
        try:
            with self._lock:
                return method(self, *args)
        except BaseException:   # KeyboardInterrupt too: rclpy's SIGINT handler shuts the context down first
            if not self.context.ok():
                return None
            raise
    return wrapper


class Simulator(Node):
    """The simulator node (see the module docstring and docs/simulator.md).

    Parameters
    ----------
    given_names : iterable of str
        Parameter names given on the command line (:func:`cartpend_sim.ros_args.given_names`; ``main`` passes
        them): an unknown ``plant.*`` name among them, or among ``parameter_overrides``, is an error.
    own_names : iterable of str
        The names given to this node alone (``given_names(..., shared=False)``: ``-p`` and its own section
        of each params file, not ``/**``): any that the node does not have is an error.
    **kwargs
        Passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``, ``namespace``).

    Raises
    ------
    ConfigError, ParameterError
        On invalid or unknown start-up parameters (the message says which and what is allowed).
    """

    def __init__(self, given_names=(), own_names=(), **kwargs):
        given = [*given_names, *(p.name for p in kwargs.get("parameter_overrides") or ())]
        # Only the simulator's own parameters are declared (typed, from the schema); undeclared names reach
        # _on_set_parameters, which refuses them naming the valid ones (rclpy's own refusal would be
        # "Invalid access to undeclared parameter(s): []").
        kwargs.setdefault("allow_undeclared_parameters", True)
        super().__init__(NODE_NAME, **kwargs)
        self._lock = threading.RLock()      # held by every callback and by each pacing-thread tick
        self._log_gate: dict[str, tuple[float, int]] = {}   # _log_throttled: key -> (last log, skipped)
        self._pacing_thread = None
        self._stop_pacing = threading.Event()
        self.sched_fifo_granted = False
        plant, config = self._declare_and_read_parameters()
        self._params.refuse_unknown(given, PLANT_PREFIX, "plant")
        # own_names: the names given to this node alone (its own section of a params file: a typo there)
        self._params.refuse_unknown([n for n in own_names if not self.has_parameter(n)], "", "simulator")
        self.core = SimCore(plant, config)
        c = config
        self._lockstep = c.mode == "lockstep"
        self._substeps = c.substeps
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._pub_js = self.create_publisher(JointState, "joint_states", stream_qos(c.publish_rate))
        self._pub_tip = self.create_publisher(PointStamped, "tip_position", stream_qos(c.publish_rate))
        self._pub_clock = self.create_publisher(ClockMsg, "/clock", qos) if self._lockstep else None
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos)
        self._pub_status = self.create_publisher(SimulatorStatus, "~/status", stream_qos(c.status_rate))
        self._pub_urdf = self.create_publisher(String, "robot_description", latched)
        # raw: the force and the stamp read from the bytes (cartpend_ros.cdr), 1.6 instead of 13.5 us of
        # rclpy's message object per command.  Realtime: best effort (it matches every publisher; a
        # command repaired a period later is of no use, and the acknowledgements of a reliable match cost
        # the controller's publish about 0.03 of a core at 200 Hz); lockstep: reliable (a lost answer
        # would stall the plant until the watchdog).
        cmd_qos = QoSProfile(depth=10, reliability=(ReliabilityPolicy.RELIABLE if self._lockstep
                                                    else ReliabilityPolicy.BEST_EFFORT))
        subscribe_draining(self, ForceCommand, "force_command", self._on_force_command, cmd_qos)
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_service(Step, "~/step", self._on_step)

        # reusable messages (publish() serialises at once, so mutating them afterwards is safe)
        # joint_states goes out as bytes packed by cartpend_ros.cdr (one struct.pack instead of rclpy's
        # message object and its conversion, 500 times a second); the last one is kept for repeats
        self._js_encoder = JointStateEncoder(JOINT_NAMES, "")
        self._js = None
        self._js_stamp = None
        self._tip = PointStamped()
        self._tip.header.frame_id = FRAME_ID
        self._clock_msg = ClockMsg()

        # timing statistics: monotonic ns of every joint_states publication (ring buffer)
        self.publish_log = np.zeros(PUBLISH_LOG_SIZE, dtype=np.int64)
        self.publish_count = 0
        self._diag_publish_mark = 0
        self._rtf_mark = (time.monotonic_ns(), self.core.time)
        self.real_time_factor = 0.0
        self._reported_rejections = 0
        self.suppressed_nonfinite = 0   # values that would have been published non-finite (dropped instead)
        self._suppressed_reported = 0

        self._stamp_offset_ns = 0       # realtime: ROS time of sim time 0 (stamps = offset + sim time)
        self._pacer = None              # lockstep with max_realtime_factor > 0: LockstepPacer
        self._reported_missed = 0
        if self._lockstep:
            self._armed = False         # a controller has answered once: the wall watchdog is live
            self._free_running = False
            self._last_pub_wall = time.monotonic_ns()
            self._subscribers_seen = 0
            period = min(c.command_timeout / 4.0, 0.05)
            self._watchdog_timer = self.create_timer(period, self._on_lockstep_watchdog, clock=self._steady)
            # free-running (watchdog) at real-time pace, or slower if max_realtime_factor says so
            free_rtf = min(1.0, c.max_realtime_factor) if c.max_realtime_factor > 0 else 1.0
            self._free_run_timer = self.create_timer(1.0 / (c.publish_rate * free_rtf), self._on_free_run,
                                                     clock=self._steady, autostart=False)
            if c.max_realtime_factor > 0:
                self._pacer = LockstepPacer(c.max_realtime_factor, self.core.step_time_ns(c.substeps),
                                            PACER_SLACK_NS)
                self._pacer_wake = threading.Event()
                self._pacing_thread = threading.Thread(target=self._lockstep_pacing_loop,
                                                       name="simulator lockstep pacing", daemon=True)
        else:
            catchup = max(1, int(c.max_catchup * c.publish_rate)) * c.substeps
            self._schedule = RealtimeSchedule(c.physics_rate, catchup, quantum=c.substeps)
            self._slipped_seen = 0          # slips already reported in diagnostics
            self._slipped_offset_seen = 0   # slips already folded into the stamp offset
            self._watchdog_reported = self.core.watchdog
            self._anchor_realtime(first=True)
            if c.realtime_scheduler == "timer":
                self._apply_priority(c.realtime_priority)
                self._physics_timer = self.create_timer(1.0 / c.physics_rate, self._on_physics_tick,
                                                        clock=self._steady)
            else:
                self._pacing_thread = threading.Thread(target=self._pacing_loop, name="simulator pacing",
                                                       daemon=True)
        self.create_timer(1.0 / c.status_rate, self._publish_status, clock=self._steady)
        self.create_timer(1.0 / c.diagnostics_rate, self._publish_diagnostics, clock=self._steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._publish_robot_description()
        self._publish_state()           # the state at t = 0 (lockstep: it waits for its command)
        if self._lockstep:
            self._subscribers_seen = self._pub_js.get_subscription_count()
        if self._pacing_thread is not None:
            self._pacing_thread.start()
        self.get_logger().info(
            f"{c.mode} simulation{'' if self._lockstep else ' (' + c.realtime_scheduler + ' scheduler)'}: "
            f"physics {c.physics_rate:g} Hz ({self.core.stepper_name} RK4), "
            f"publishing {c.publish_rate:g} Hz, force_limit {c.force_limit:g} N, rail +-{c.rail_length / 2:g} m, "
            f"command_timeout {c.command_timeout:g} s")

    # ================================================================== parameters
    def _declare_and_read_parameters(self) -> tuple[PlantParams, SimConfig]:
        """Declare plant.* and the simulator's settings, typed, from the schema; read them."""
        self._params = RosParameters(self)
        values = self._params.declare({**{PLANT_PREFIX + n: p for n, p in PLANT_PARAMS.items()}, **SIM_PARAMS})
        plant = PlantParams(**{n: values[PLANT_PREFIX + n] for n in PLANT_PARAMS})
        return plant, SimConfig(**{n: values[n] for n in SIM_PARAMS})

    @_callback
    def _on_set_parameters(self, params) -> SetParametersResult:
        """Runtime parameter changes: validated as a whole, applied between two steps, or refused with the
        rule.  Never raises: an unexpected error refuses the change instead of ending the node."""
        try:
            return self._set_parameters(params)
        except Exception as exc:   # noqa: BLE001 - the last line of defence of the parameter service
            names = ", ".join(p.name for p in params)
            reason = f"parameter change of {names} rejected: {type(exc).__name__}: {exc}"
            self._log_throttled("refused", "warn", reason)
            return SetParametersResult(successful=False, reason=reason)

    def _refuse(self, reason: str) -> SetParametersResult:
        self._log_throttled("refused", "warn", f"parameter change rejected: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _log_throttled(self, key: str, level: str, text: str, period_s: float = 1.0) -> None:
        """Log at most once per ``period_s`` for ``key``, saying how many were left out.  rclpy's own
        ``throttle_duration_sec`` inspects the caller's frame (source file included) on every call, a few
        ms each: too much for a flood of bad commands."""
        now = time.monotonic()
        last, skipped = self._log_gate.get(key, (-math.inf, 0))
        if now - last < period_s:
            self._log_gate[key] = (last, skipped + 1)
            return
        self._log_gate[key] = (now, 0)
        more = f" ({skipped} more like it in the last {now - last:.3g} s)" if skipped else ""
        getattr(self.get_logger(), level)(text + more)

    def _set_parameters(self, params) -> SetParametersResult:
        reason = self._params.refusal(params)
        if reason:
            return self._refuse(reason)
        plant_changes, config_changes = {}, {}
        plant_names = PlantParams.names()
        for prm in params:
            name, value = prm.name, plain_value(prm.value)
            if name.startswith(PLANT_PREFIX):
                if name[len(PLANT_PREFIX):] not in plant_names:
                    return self._refuse(f"unknown plant parameter {name}; valid names: "
                                        f"{', '.join(PLANT_PREFIX + n for n in plant_names)}")
                plant_changes[name[len(PLANT_PREFIX):]] = value
            elif name in SimConfig.names():
                config_changes[name] = value
            elif not self.has_parameter(name):
                return self._refuse(f"unknown parameter {name}; the simulator's parameters are "
                                    f"{', '.join(SimConfig.names())} and plant.* ({', '.join(plant_names)})")
        if not plant_changes and not config_changes:
            return SetParametersResult(successful=True)
        try:
            self.core.set_params(plant_changes, config_changes)
        except (ConfigError, ParameterError, ValueError, TypeError, OverflowError) as exc:
            return self._refuse(str(exc))
        changed = ", ".join(f"{k}={v}" for k, v in {**{PLANT_PREFIX + k: v for k, v in plant_changes.items()},
                                                     **config_changes}.items())
        self.get_logger().info(f"parameters changed between steps at t = {self.core.time:.6g} s: {changed}")
        if plant_changes or {"rail_length", "force_limit"} & set(config_changes):
            self._publish_robot_description()
        return SetParametersResult(successful=True)

    # ================================================================== publishing
    def _state_stamp_ns(self) -> int:
        return self._stamp_offset_ns + self.core.time_ns

    def _stamp_of_state(self) -> Time:
        return _stamp(self._state_stamp_ns())

    def _publish_state(self, repeat: bool = False) -> None:
        """joint_states (and /clock first in lockstep, tip_position after) for the current state.

        ``repeat``: publish the last messages again, unchanged (lockstep, for late subscribers; no new
        noise is drawn, so a repeat changes nothing downstream).
        """
        core = self.core
        if core.halted:
            return  # nothing false is published
        if repeat:
            if self._pub_clock is not None:
                self._pub_clock.publish(self._clock_msg)
            if self.publish_count:     # the last state was published (finite): repeat it as it was
                self._pub_js.publish(self._js)
                tip = core.tip_position()
                if math.isfinite(tip[0]) and math.isfinite(tip[1]):
                    self._tip.header.stamp = self._js_stamp
                    self._tip.point.x, self._tip.point.y = tip
                    self._pub_tip.publish(self._tip)
            self._last_pub_wall = time.monotonic_ns()
            return
        stamp_ns = self._state_stamp_ns()
        stamp = _stamp(stamp_ns)
        if self._pub_clock is not None:
            self._clock_msg.clock = stamp
            if self._pub_clock.get_subscription_count():   # a publish costs ~5x the count query
                self._pub_clock.publish(self._clock_msg)
        x = core.measure().tolist()
        x.append(float(core.applied_force))
        if not all(map(math.isfinite, x)):
            # last line of defence (the state is finite and the noise bounded, so this should not happen):
            # nothing non-finite is ever published; the state is dropped, counted and reported
            self.suppressed_nonfinite += 1
            self._log_throttled("nonfinite", "error", f"a non-finite measured state at t = {core.time:.6g} s was not "
                                f"published ({self.suppressed_nonfinite} so far)")
            return
        effort = [x.pop(), 0.0, 0.0]
        self._js = self._js_encoder.encode(stamp_ns, x[:3], x[3:], effort)
        self._js_stamp = stamp
        self._pub_js.publish(self._js)
        self.publish_log[self.publish_count % PUBLISH_LOG_SIZE] = time.monotonic_ns()
        self.publish_count += 1
        if self._pub_tip.get_subscription_count():
            tip = core.tip_position()
            if math.isfinite(tip[0]) and math.isfinite(tip[1]):
                self._tip.header.stamp = stamp
                self._tip.point.x, self._tip.point.y = tip
                self._pub_tip.publish(self._tip)
            else:
                self.suppressed_nonfinite += 1
        if self._lockstep:
            self._last_pub_wall = time.monotonic_ns()

    def _publish_robot_description(self) -> None:
        c = self.core.config
        self._pub_urdf.publish(String(data=robot_description(self.core.plant, c.rail_length, c.force_limit)))

    @_callback
    def _publish_status(self) -> None:
        core, c = self.core, self.core.config
        now = time.monotonic_ns()
        wall0, sim0 = self._rtf_mark
        if now > wall0:
            self.real_time_factor = (core.time - sim0) / ((now - wall0) * 1e-9)
        self._rtf_mark = (now, core.time)
        msg = SimulatorStatus()
        msg.header.stamp = self._stamp_of_state()
        msg.header.frame_id = FRAME_ID
        msg.sim_time = core.time
        energy = core.energy()
        msg.energy = energy if math.isfinite(energy) else 0.0   # never publish a non-finite value
        if not math.isfinite(energy):
            self.suppressed_nonfinite += 1
        msg.real_time_factor = float(self.real_time_factor)
        msg.commanded_force = float(core.commanded_force)
        msg.applied_force = float(core.applied_force)
        msg.saturated = bool(core.saturated)
        msg.rail_contact = core.rail_contact
        msg.watchdog_tripped = core.watchdog_tripped
        msg.paused = bool(core.paused)
        msg.halted = core.halted
        msg.mode = c.mode
        msg.steps = core.steps
        msg.rejected_commands = core.counters.rejected
        msg.missed_commands = core.counters.missed
        msg.out_of_order_commands = core.counters.out_of_order
        msg.suppressed_nonfinite = self.suppressed_nonfinite
        msg.max_realtime_factor = float(c.max_realtime_factor)
        msg.message = self._summary()
        self._pub_status.publish(msg)

    def _summary(self) -> str:
        core, c = self.core, self.core.config
        if core.halted:
            return "HALTED: " + core.halt_reason
        if core.paused:
            return f"paused at t = {core.time:.6g} s"
        if self._lockstep:
            if self._free_running:
                return "free-running with zero force: no command answering the latest state (watchdog)"
            if not core.answered:
                return f"waiting for the force_command stamped t = {core.time:.6g} s"
            if self._pacer is not None:
                return (f"stepping, paced to at most {c.max_realtime_factor:g} x wall time "
                        f"(real-time factor {self.real_time_factor:.3g})")
            return "stepping"
        if core.watchdog == WATCHDOG_WAITING:
            return "running; no force_command yet (force 0)"
        if core.watchdog_tripped:
            return "running; watchdog tripped (force 0)"
        return "running"

    @_callback
    def _publish_diagnostics(self) -> None:
        core, c, n = self.core, self.core.config, self.core.counters
        OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
        hw = self.get_fully_qualified_name()
        prefix = self.get_name() + ": "
        out = []

        def entry(name, level, message, values):
            out.append(DiagnosticStatus(level=level, name=prefix + name, message=message, hardware_id=hw,
                                        values=[_kv(k, v) for k, v in values]))

        if core.watchdog == WATCHDOG_TRIPPED:
            why = (f"no force_command answering the latest state within command_timeout = {c.command_timeout:g} s "
                   "of wall time: free-running with zero force" if self._lockstep and self._free_running else
                   f"no force_command within command_timeout = {c.command_timeout:g} s: force set to 0 N")
            entry("watchdog", WARN, why, [("state", core.watchdog), ("trips", n.watchdog_trips),
                                          ("command_timeout_s", c.command_timeout)])
        else:
            msg = "no force_command yet: force 0 N" if core.watchdog == WATCHDOG_WAITING else "commands arriving"
            entry("watchdog", OK, msg, [("state", core.watchdog), ("trips", n.watchdog_trips),
                                        ("command_timeout_s", c.command_timeout)])
        vals = [("commanded_force_N", core.commanded_force), ("applied_force_N", core.applied_force),
                ("force_limit_N", c.force_limit), ("saturated_steps", n.saturated_steps)]
        if core.saturated:
            entry("force limit", WARN, f"commanded {core.commanded_force:.4g} N exceeds force_limit "
                  f"{c.force_limit:g} N: applying {core.applied_force:.4g} N", vals)
        else:
            entry("force limit", OK, "within the force limit", vals)
        q1 = float(core.state[0])
        vals = [("q1_m", q1), ("half_length_m", c.rail_length / 2), ("end_stops", c.end_stops),
                ("contact_steps", n.contact_steps)]
        if core.rail_contact:
            entry("rail", WARN, f"cart at an end stop: q1 = {q1:.4g} m, stops at +-{c.rail_length / 2:g} m", vals)
        else:
            entry("rail", OK, "cart within the rail" if c.end_stops else "end stops off", vals)
        rejected = n.rejected
        vals = [("rejected_nonfinite", n.rejected_nonfinite), ("stale", n.stale), ("duplicate", n.duplicate),
                ("accepted", n.accepted), ("missed", n.missed), ("out_of_order", n.out_of_order),
                ("off_grid", n.off_grid)]
        if n.missed > self._reported_missed:
            how = ("advanced by the watchdog without their answer" if self._lockstep else
                   "estimated from gaps in the stamps of the answered states")
            entry("input", WARN, f"{n.missed - self._reported_missed} state(s) never got their force_command since "
                  f"the last report ({how}): lost on the way, or skipped by the controller", vals)
        elif rejected > self._reported_rejections:
            entry("input", WARN, f"{rejected - self._reported_rejections} force command(s) rejected since the last "
                  f"report (non-finite force, or a stamp that is not the latest state's in lockstep)", vals)
        else:
            entry("input", OK, "no rejected commands since the last report", vals)
        self._reported_rejections = rejected
        self._reported_missed = n.missed
        entry("timing", *self._timing_report())
        vals = [("mode", c.mode), ("stepper", core.stepper_name), ("physics_rate_Hz", c.physics_rate),
                ("sim_time_s", core.time), ("steps_since_reset", core.steps), ("paused", core.paused),
                ("suppressed_nonfinite", self.suppressed_nonfinite)]
        if core.halted:
            entry("integration", ERROR, core.halt_reason, vals)
        elif self.suppressed_nonfinite > self._suppressed_reported:
            entry("integration", WARN, f"{self.suppressed_nonfinite - self._suppressed_reported} non-finite "
                  "value(s) not published since the last report (dropped, never sent)", vals)
        else:
            entry("integration", OK, "paused" if core.paused else "integrating", vals)
        self._suppressed_reported = self.suppressed_nonfinite
        msg = DiagnosticArray(status=out)
        msg.header.stamp = self._stamp_of_state()   # sim time in lockstep, ~ROS time in realtime
        self._pub_diag.publish(msg)

    def _timing_report(self):
        """(level, message, values) of the timing diagnostics: publish periods since the last report."""
        c = self.core.config
        start, end = self._diag_publish_mark, self.publish_count
        self._diag_publish_mark = end
        start = max(start, end - PUBLISH_LOG_SIZE)
        vals = [("real_time_factor", self.real_time_factor), ("publish_rate_Hz", c.publish_rate)]
        level, message = DiagnosticStatus.OK, "on time"
        if end - start >= 2:
            idx = np.arange(start, end) % PUBLISH_LOG_SIZE
            periods = np.diff(self.publish_log[idx]) * 1e-6
            jitter = np.abs(periods - 1e3 / c.publish_rate)
            vals += [("publish_period_ms_p50", float(np.median(periods))),
                     ("jitter_ms_p99", float(np.percentile(jitter, 99))), ("jitter_ms_max", float(jitter.max()))]
        if self._lockstep:
            message = "lockstep: sim time advances with the controller's answers"
            if self._pacer is not None:
                vals.append(("max_realtime_factor", c.max_realtime_factor))
                message += f", at most {c.max_realtime_factor:g} x wall time"
        else:
            vals.append(("slipped_steps", self._schedule.slipped))
            if self._schedule.slipped > self._slipped_seen:
                level = DiagnosticStatus.WARN
                message = (f"fell behind real time: {self._schedule.slipped - self._slipped_seen} physics steps "
                           "dropped (the machine could not keep up)")
            self._slipped_seen = self._schedule.slipped
        return level, message, vals

    # ================================================================== realtime mode
    def _apply_priority(self, priority: int) -> None:
        """SCHED_FIFO for the calling thread (the pacing thread, or the executor's with the timer
        scheduler), if asked for and permitted; else a warning."""
        if priority <= 0:
            return
        try:
            fifo_this_thread(priority)
        except (OSError, AttributeError) as exc:
            self.get_logger().warn(f"realtime_priority {priority}: SCHED_FIFO not granted ({exc}); "
                                   "running with normal scheduling (allow it with 'ulimit -r' or run as root)")
        else:
            self.sched_fifo_granted = True
            self.get_logger().info(f"{threading.current_thread().name} thread scheduled SCHED_FIFO "
                                   f"at priority {priority}")

    def _pacing_loop(self) -> None:
        """Realtime mode, thread scheduler: sleep to the instant the next control period is due (absolute,
        on the monotonic clock), then take the owed steps and publish (:meth:`_on_physics_tick`, under
        the lock, so the executor's callbacks act between steps).  Ends on :meth:`stop_pacing` or when
        the context shuts down."""
        self._apply_priority(self.core.config.realtime_priority)
        # Sleeps all the way to each deadline. A 200 us yield loop before it (sleep(0) until the deadline)
        # cost 0.07-0.08 of a core at 500 Hz publishing (the node at 0.28 of a core with a controller,
        # 0.20 without the loop, idle machine) to publish a state some 50 us sooner, 2.5 % of its period;
        # the stamps are exact either way. The timer slack is cut to 1 us instead.
        set_timer_slack_ns(PACING_TIMER_SLACK_NS)
        core, schedule, stop = self.core, self._schedule, self._stop_pacing
        while not stop.is_set() and self.context.ok():
            with self._lock:
                idle = core.paused or core.halted
                if not idle:
                    deadline = schedule.deadline_ns(self._substeps - core.total_steps % self._substeps)
            if idle:
                stop.wait(PACING_IDLE_S)
                continue
            sleep_until_ns(deadline, PACING_SPIN_NS)
            if not stop.is_set():
                self._on_physics_tick()

    def stop_pacing(self) -> None:
        """Stop and join the pacing thread (if any); idempotent."""
        self._stop_pacing.set()
        thread = self._pacing_thread
        if thread is not None and thread.is_alive() and thread is not threading.current_thread():
            thread.join()

    def apply_realtime_priority(self) -> bool:
        """With ``realtime_priority`` in realtime mode, SCHED_FIFO also for this process's other threads that
        exist now: the one that spins the executor (it takes the force commands) and the middleware's
        receive threads.  Beside two CPU-bound processes a realtime demo lost its swing-up because the
        applied force froze for 60 ms while new commands waited in normal-priority threads (the pacing
        thread alone was prioritised)."""
        prio = int(self.core.config.realtime_priority) if self.core.config.mode == "realtime" else 0
        return prioritise_node_threads(self, prio)

    stop_threads = stop_pacing      # what cartpend_ros.run.run_node calls first on the way out

    def destroy_node(self) -> None:
        self.stop_pacing()
        super().destroy_node()

    def _anchor_realtime(self, first: bool = False) -> None:
        """(Re)start the real-time schedule now; stamps continue from the ROS time, never backwards."""
        self._schedule.start(time.monotonic_ns())
        offset = self.get_clock().now().nanoseconds - self.core.time_ns
        self._stamp_offset_ns = offset if first else max(offset, self._stamp_offset_ns)

    @_callback
    def _on_physics_tick(self) -> None:
        core = self.core
        if core.paused or core.halted:
            return
        owed = self._schedule.owed(time.monotonic_ns())
        if self._schedule.slipped > self._slipped_offset_seen:
            # fell behind by more than the catch-up bound: the dropped steps never happen, and the
            # stamps jump by their duration so that they keep tracking ROS time
            self._stamp_offset_ns += self.core.step_time_ns(self._schedule.slipped - self._slipped_offset_seen)
            self._slipped_offset_seen = self._schedule.slipped
            core.restart_answer_tracking()
        substeps = self._substeps
        while owed > 0:
            m = min(owed, substeps - core.total_steps % substeps)
            self._schedule.took(m)
            owed -= m
            if core.step(m) < m:
                self._on_halt()
                return
            if core.total_steps % substeps == 0:
                self._publish_state()
        if core.watchdog != self._watchdog_reported:   # trips and recoveries are reported at once
            self._watchdog_reported = core.watchdog
            self._publish_diagnostics()

    # ================================================================== lockstep mode
    def _advance_lockstep(self) -> None:
        if self.core.advance_period() < self._substeps:
            self._on_halt()
            return
        self._publish_state()

    def _advance_when_due(self) -> None:
        """Lockstep, the latest state answered: advance now, or (max_realtime_factor) as soon as the pacer
        allows; then the pacing thread does it."""
        pacer = self._pacer
        if pacer is None:
            self._advance_lockstep()
            return
        now = time.monotonic_ns()
        if pacer.wait_ns(now) == 0:
            pacer.took(now)
            self._advance_lockstep()
        else:
            self._pacer_wake.set()

    def _lockstep_pacing_loop(self) -> None:
        """Lockstep with max_realtime_factor: wait for an answered state whose period is not due yet, sleep
        to its instant (absolute, monotonic), then advance under the lock."""
        core, pacer, wake, stop = self.core, self._pacer, self._pacer_wake, self._stop_pacing
        while not stop.is_set() and self.context.ok():
            if not wake.wait(PACING_IDLE_S * 10):
                continue
            wake.clear()
            with self._lock:
                due = pacer.due_ns() if core.ready_to_advance else None
            if due is None:
                continue
            sleep_until_ns(due, PACING_SPIN_NS)
            if not stop.is_set():
                self._on_pacer_due()

    @_callback
    def _on_pacer_due(self) -> None:
        if self.core.ready_to_advance:   # still answered (not reset, paused or halted meanwhile)
            self._advance_when_due()

    @_callback
    def _on_lockstep_watchdog(self) -> None:
        core = self.core
        if core.paused or core.halted or core.answered or self._free_running:
            return
        waited_s = (time.monotonic_ns() - self._last_pub_wall) * 1e-9
        if not self._armed:
            # no controller has answered yet: the state waits; repeat it for late subscribers
            subs = self._pub_js.get_subscription_count()
            if subs > 0 and (subs > self._subscribers_seen or waited_s > REPEAT_WAITING_STATE_S):
                self._publish_state(repeat=True)
            self._subscribers_seen = subs
            return
        if waited_s > core.config.command_timeout:
            core.trip_watchdog()
            self._free_running = True
            self.get_logger().warn(
                f"watchdog: no force_command answering t = {core.time:.6g} s within command_timeout = "
                f"{core.config.command_timeout:g} s of wall time; free-running with zero force")
            self._publish_diagnostics()
            self._advance_lockstep()
            self._free_run_timer.reset()

    @_callback
    def _on_free_run(self) -> None:
        core = self.core
        if not self._free_running or core.paused or core.halted:
            return
        if core.answered:  # the answer arrived between ticks and was already used
            return
        self._advance_lockstep()

    def _stop_free_run(self) -> None:
        if self._free_running:
            self._free_running = False
            self._free_run_timer.cancel()
            self.get_logger().info(f"watchdog: commands answer again at t = {self.core.time:.6g} s; lockstep resumed")
            self._publish_diagnostics()

    # ================================================================== inputs
    @_callback
    def _on_force_command(self, msg) -> None:
        """A ``force_command``: serialised bytes (the node's raw subscription) or a ``ForceCommand``."""
        try:
            stamp_ns, force, _ = decode_sample(msg, decode_force_command, ForceCommand,
                                               lambda m: (_stamp_ns(m.header.stamp), m.force, m.header.frame_id))
        except ValueError as exc:
            self._log_throttled("undecodable_command", "warn", f"ignored a force_command: {exc}")
            return
        core = self.core
        result = core.apply_command(force, stamp_ns - self._stamp_offset_ns)
        if result == CommandResult.REJECTED_NONFINITE:
            self._log_throttled("nonfinite_command", "warn", f"rejected a non-finite force command ({force!r} N); "
                                f"{core.counters.rejected_nonfinite} so far; the force stays "
                                f"{core.applied_force:.4g} N")
            return
        if result == CommandResult.STALE:
            if self._lockstep and self._free_running:
                # a controller is back but answers slower than the free-run's pace: every answer would
                # be stale while the free-run goes on; stop and wait for the answer to the latest state
                # (the watchdog trips again if none comes within command_timeout)
                self._stop_free_run()
            self.get_logger().debug(f"ignored a stale force command stamped {stamp_ns // 1_000_000_000}."
                                    f"{stamp_ns % 1_000_000_000:09d} (latest state: t = {core.time:.9f} s)")
            return
        if result != CommandResult.ACCEPTED or not self._lockstep:
            return
        self._armed = True
        self._stop_free_run()
        if core.ready_to_advance:
            self._advance_when_due()

    def _on_halt(self) -> None:
        self.get_logger().error(self.core.halt_reason)
        if self._lockstep:
            self._free_running = False
            self._free_run_timer.cancel()
        self._publish_diagnostics()
        self._publish_status()

    # ================================================================== services
    @_callback
    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        core = self.core
        # an empty request (use_initial_state false, no state) resets to initial_state as well
        state = None if request.use_initial_state or len(request.state) == 0 else list(request.state)
        try:
            core.reset(state, skip_steps=self._substeps if self._lockstep else 0)
        except (ConfigError, ValueError) as exc:
            response.success, response.message = False, f"reset rejected: {exc}"
            return response
        response.success = True
        response.message = (f"reset to {np.array2string(core.state, precision=6)} at t = {core.time:.6g} s"
                            + (" (paused)" if core.paused else ""))
        self.get_logger().info(response.message)
        if self._lockstep:
            self._stop_free_run()
            self._publish_state()
        else:
            self._anchor_realtime()
        return response

    @_callback
    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        core = self.core
        was = core.paused
        core.paused = bool(request.data)
        response.success = True
        if core.paused:
            response.message = f"paused at t = {core.time:.6g} s" if not was else "already paused"
            if self._lockstep:
                self._stop_free_run()
        else:
            response.message = f"resumed at t = {core.time:.6g} s" if was else "already running"
            if was and self._lockstep:
                self._last_pub_wall = time.monotonic_ns()
                if core.ready_to_advance:
                    self._advance_when_due()
            elif was:
                self._anchor_realtime()
        return response

    def max_step_request(self) -> int:
        """Largest number of control periods one simulator/step call may ask for."""
        return max(1, min(MAX_STEP_PERIODS, MAX_STEP_PHYSICS // self._substeps))

    @_callback
    def _on_step(self, request: Step.Request, response: Step.Response) -> Step.Response:
        core = self.core
        n = int(request.steps)
        response.sim_time = core.time
        if not core.paused:
            response.success = False
            response.message = "simulator/step works while paused: call simulator/pause with data: true first"
            return response
        if core.halted:
            response.success, response.message = False, "halted: " + core.halt_reason
            return response
        most = self.max_step_request()
        if not 1 <= n <= most:
            response.success = False
            response.message = (f"steps must be 1..{most} control periods per call (at most {MAX_STEP_PERIODS} "
                                 f"periods and {MAX_STEP_PHYSICS} physics steps; {self._substeps} per period), "
                                 f"got {n}; call again to go further")
            return response
        if not self._lockstep:
            # realtime stamps follow ROS time: stepped states must not be stamped ahead of the clock (they
            # would stay ahead for good, since stamps never run backwards); the pause is the budget
            period_ns = core.step_time_ns(self._substeps)
            ahead_ns = self.get_clock().now().nanoseconds - (self._stamp_offset_ns + core.time_ns)
            budget = max(0, ahead_ns // period_ns)
            if n > budget:
                response.success = False
                response.message = (f"realtime stamps follow ROS time: {budget} control period(s) can be stepped "
                                    f"now ({ahead_ns * 1e-9:.3f} s paused; {n} would stamp states ahead of the "
                                    f"clock); wait longer, or run with mode lockstep to step freely")
                return response
        for i in range(n):
            if core.advance_period(expect_answer=False) < self._substeps:
                self._on_halt()
                response.success = False
                response.message = f"halted after {i} of {n} control periods: {core.halt_reason}"
                response.sim_time = core.time
                return response
            self._publish_state()
        response.success = True
        response.sim_time = core.time
        response.message = (f"advanced {n} control period(s) of {1.0 / core.config.publish_rate:g} s "
                            f"to t = {core.time:.6g} s")
        return response


# ====================================================================== entry point
def main(args=None) -> int:
    """Run the simulator until Ctrl-C or shutdown; invalid parameters give one line and exit code 2."""
    def build(a):
        return Simulator(given_names(NODE_NAME, a), given_names(NODE_NAME, a, shared=False))

    return run_node("[simulator]", build, (ConfigError, ParameterError, ValueError, OverflowError), args)


if __name__ == "__main__":
    sys.exit(main())
