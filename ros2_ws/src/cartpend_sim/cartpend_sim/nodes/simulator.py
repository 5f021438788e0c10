"""The ``simulator`` node: the cart with a double pendulum over the topic contract (docs/interfaces.md).

A thin adapter.  The physics, the force path, the watchdog and the lockstep protocol live in
:class:`cartpend_sim.sim_core.SimCore`, the settings in :mod:`cartpend_sim.config`, when to step and to
publish in each mode in :mod:`cartpend_sim.scheduling`, what the status and the diagnostics say in
:mod:`cartpend_sim.reports`.  This node turns ROS parameters, messages, service calls, timers and its pacing
thread into calls of those, and what they ask for back into messages.  docs/simulator.md has the rest.

Run it with ``simulator --ros-args --params-file ros2_ws/src/cartpend_bringup/config/<preset>.yaml``
(after ``. ./env.sh``) or ``ros2 run cartpend_sim simulator`` on a ROS install.
"""
from __future__ import annotations

import functools
import math
import sys
import threading
import time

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
from cartpend_ros.logs import ThrottledLog, log_at
from cartpend_ros.params import RosParameters, plain_value
from cartpend_ros.qos import stream_qos
from cartpend_ros.realtime import prioritise_node_threads, prioritise_this_thread, set_timer_slack_ns
from cartpend_ros.run import run_node
from cartpend_ros.subscriptions import decode_sample, subscribe_draining

from ..config import SIM_PARAMS, ConfigError, SimConfig, describe_changes, split_changes
from ..model.params import PLANT_PARAMS, PLANT_PREFIX, ParameterError, PlantParams
from ..pacing import sleep_until_ns
from ..reports import ERROR, OK, WARN, Reporter
from ..ros_args import given_names
from ..scheduling import make_mode
from ..sim_core import CommandResult, SimCore
from ..urdf import JOINT_NAMES, robot_description

__all__ = ["Simulator", "main"]

NODE_NAME = "simulator"
FRAME_ID = "world"
# Pacing threads sleep all the way to each deadline. A 200 us yield loop before it (sleep(0) until the
# deadline) cost 0.07-0.08 of a core at 500 Hz publishing (the node at 0.28 of a core with a controller,
# 0.20 without the loop, idle machine) to publish a state some 50 us sooner, 2.5 % of its period; the
# stamps are exact either way. The realtime thread's timer slack is cut to 1 us instead.
PACING_SPIN_NS = 0
LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}


def _stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _command_fields(msg: ForceCommand) -> tuple:
    """What the node reads of a ``ForceCommand`` object, as ``cartpend_ros.cdr.decode_force_command`` gives it."""
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, msg.force, msg.header.frame_id


def _guarded(node, fn, *args):
    """``fn(*args)`` as a callback of ``node``: under the node's lock (a pacing thread steps the core while the
    executor runs the other callbacks: each sees the core between two steps), and an error raised because the
    context is shutting down (Ctrl-C in the middle of a publish) ends it quietly, without a traceback."""
    try:
        with node._lock:
            return fn(*args)
    except BaseException:   # KeyboardInterrupt too: rclpy's SIGINT handler shuts the context down first
        if not node.context.ok():
            return None
        raise


def _callback(method):
    """A method of the node run as :func:`_guarded`."""
    @functools.wraps(method)
    def wrapper(self, *args):
        return _guarded(self, method, self, *args)
    return wrapper


class Simulator(Node):
    """The simulator node (see the module docstring and docs/simulator.md); also the
    :class:`~cartpend_sim.scheduling.Outputs` of its mode (``self.mode``).

    Parameters
    ----------
    given_names, own_names : iterable of str
        The parameter names given on the command line, and those given to this node alone (not ``/**``;
        :func:`cartpend_sim.ros_args.given_names`, which ``main`` passes): an unknown ``plant.*`` name
        among the first, or ``parameter_overrides``, and any unknown name among the second is an error.
    **kwargs
        Passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``, ``namespace``).

    Raises
    ------
    ConfigError, ParameterError
        On invalid or unknown start-up parameters (the message says which and what is allowed).
    """

    def __init__(self, given_names=(), own_names=(), **kwargs):
        given = [*given_names, *(p.name for p in kwargs.get("parameter_overrides") or ())]
        # Only its own parameters are declared (typed, from the schema); undeclared names reach _on_set_parameters,
        # which refuses them naming the valid ones (rclpy's: "Invalid access to undeclared parameter(s): []").
        kwargs.setdefault("allow_undeclared_parameters", True)
        super().__init__(NODE_NAME, **kwargs)
        self._lock = threading.RLock()      # held by every callback and by each pacing-thread wake-up
        self._log_throttled = ThrottledLog(self.get_logger())
        self._pacing_thread = None
        self._stop_pacing = threading.Event()
        self._wake = threading.Event()      # the pacing thread should ask the mode again
        self.sched_fifo_granted = False
        self._params = RosParameters(self)
        values = self._params.declare({**{PLANT_PREFIX + n: p for n, p in PLANT_PARAMS.items()}, **SIM_PARAMS})
        self._params.refuse_unknown(given, PLANT_PREFIX, "plant")
        # own_names: the names given to this node alone (its own section of a params file: a typo there)
        self._params.refuse_unknown([n for n in own_names if not self.has_parameter(n)], "", "simulator")
        c = SimConfig(**{n: values[n] for n in SIM_PARAMS})
        self.core = SimCore(PlantParams(**{n: values[PLANT_PREFIX + n] for n in PLANT_PARAMS}), c)
        self.mode = mode = make_mode(self.core, self, ros_clock=lambda: self.get_clock().now().nanoseconds)
        self.report = Reporter(self.core, mode)

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._pub_js = self.create_publisher(JointState, "joint_states", stream_qos(c.publish_rate))
        self._pub_tip = self.create_publisher(PointStamped, "tip_position", stream_qos(c.publish_rate))
        self._pub_clock = self.create_publisher(ClockMsg, "/clock", qos) if mode.lockstep else None
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos)
        self._pub_status = self.create_publisher(SimulatorStatus, "~/status", stream_qos(c.status_rate))
        self._pub_urdf = self.create_publisher(String, "robot_description", latched)
        # raw: force and stamp read from the bytes (cartpend_ros.cdr), 1.6 instead of 13.5 us per command.
        # Realtime: best effort (it matches every publisher, a command repaired a period later is of no use, and
        # a reliable match's acknowledgements cost the controller ~0.03 of a core at 200 Hz); lockstep:
        # reliable (a lost answer would stall the plant until the watchdog).
        cmd_qos = QoSProfile(depth=10, reliability=(ReliabilityPolicy.RELIABLE if mode.lockstep
                                                    else ReliabilityPolicy.BEST_EFFORT))
        subscribe_draining(self, ForceCommand, "force_command", self._on_force_command, cmd_qos)
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_service(Step, "~/step", self._on_step)

        # reusable messages (publish() serialises at once); joint_states goes out as bytes packed by cartpend_ros.cdr
        # (one struct.pack instead of rclpy's message object, 500 times a second), the last kept for repeats
        self._js_encoder = JointStateEncoder(JOINT_NAMES, "")
        self._js = self._js_stamp = None
        self._tip = PointStamped()
        self._tip.header.frame_id = FRAME_ID
        self._clock_msg = ClockMsg()

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if mode.lockstep:
            self.create_timer(mode.watchdog_period_s, functools.partial(_guarded, self, mode.watchdog_tick),
                              clock=steady)
            self._free_run_timer = self.create_timer(mode.free_run_period_s,
                                                     functools.partial(_guarded, self, mode.free_run_tick),
                                                     clock=steady, autostart=False)
        if mode.timer_period_s is not None:
            self.sched_fifo_granted = prioritise_this_thread(self, mode.priority())   # the executor runs the ticks
            self.create_timer(mode.timer_period_s, functools.partial(_guarded, self, mode.tick), clock=steady)
        if mode.uses_thread:
            self._pacing_thread = threading.Thread(
                target=self._pacing_loop, daemon=True,
                name="simulator lockstep pacing" if mode.lockstep else "simulator pacing")
        self.create_timer(1.0 / c.status_rate, self._publish_status, clock=steady)
        self.create_timer(1.0 / c.diagnostics_rate, self.publish_diagnostics, clock=steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._publish_robot_description()
        mode.start()                    # the state at t = 0 (lockstep: it waits for its command)
        if self._pacing_thread is not None:
            self._pacing_thread.start()
        self.get_logger().info(self.report.started())

    # ================================================================== parameters
    @_callback
    def _on_set_parameters(self, params) -> SetParametersResult:
        """Runtime changes: validated as a whole, applied between two steps, or refused with the rule; an
        unexpected error refuses the change too, instead of ending the node."""
        try:
            return self._set_parameters(params)
        except Exception as exc:   # noqa: BLE001 - the last line of defence of the parameter service
            names = ", ".join(p.name for p in params)
            return self._refuse(f"parameter change of {names} rejected: {type(exc).__name__}: {exc}", "")

    def _refuse(self, reason: str, what: str = "parameter change rejected: ") -> SetParametersResult:
        self._log_throttled("refused", "warn", what + reason)
        return SetParametersResult(successful=False, reason=reason)

    def _set_parameters(self, params) -> SetParametersResult:
        reason = self._params.refusal(params)
        if reason:
            return self._refuse(reason)
        try:
            plant_changes, config_changes = split_changes({p.name: plain_value(p.value) for p in params},
                                                          self.has_parameter)
            if not plant_changes and not config_changes:
                return SetParametersResult(successful=True)
            self.core.set_params(plant_changes, config_changes)
        except (ConfigError, ParameterError, ValueError, TypeError, OverflowError) as exc:
            return self._refuse(str(exc))
        self.get_logger().info(f"parameters changed between steps at t = {self.core.time:.6g} s: "
                               f"{describe_changes(plant_changes, config_changes)}")
        if plant_changes or {"rail_length", "force_limit"} & set(config_changes):
            self._publish_robot_description()
        return SetParametersResult(successful=True)

    # ================================================================== what the mode asks for (Outputs)
    def publish_state(self, repeat: bool = False) -> bool:
        """joint_states (and /clock first in lockstep, tip_position after) for the current state, stamped by
        the mode; False if nothing went out (halted: nothing false is published; a non-finite value).  ``repeat``:
        the last messages again, unchanged (lockstep, for late readers; no new noise, nothing changes downstream).
        """
        core = self.core
        if core.halted:
            return False
        if repeat:
            if self._pub_clock is not None:
                self._pub_clock.publish(self._clock_msg)
            if self.report.publishes.count:     # the last state was published (finite): repeat it as it was
                self._pub_js.publish(self._js)
                self._publish_tip(self._js_stamp)
            return True
        stamp_ns = self.mode.stamp_ns()
        stamp = _stamp(stamp_ns)
        if self._pub_clock is not None:
            self._clock_msg.clock = stamp
            if self._pub_clock.get_subscription_count():   # a publish costs ~5x the count query
                self._pub_clock.publish(self._clock_msg)
        sample = core.published_state()
        if sample is None:
            # last line of defence (the state is finite and the noise bounded, so this should not happen):
            # nothing non-finite is ever published; the state is dropped, counted and reported
            self.report.suppressed_nonfinite += 1
            self._log_throttled("nonfinite", "error", f"a non-finite measured state at t = {core.time:.6g} s was "
                                f"not published ({self.report.suppressed_nonfinite} so far)")
            return False
        self._js = self._js_encoder.encode(stamp_ns, *sample)
        self._js_stamp = stamp
        self._pub_js.publish(self._js)
        self.report.publishes.note(time.monotonic_ns())
        if self._pub_tip.get_subscription_count() and not self._publish_tip(stamp):
            self.report.suppressed_nonfinite += 1
        return True

    def _publish_tip(self, stamp: Time) -> bool:
        tip = self.core.tip_position()
        if not (math.isfinite(tip[0]) and math.isfinite(tip[1])):
            return False
        self._tip.header.stamp = stamp
        self._tip.point.x, self._tip.point.y = tip
        self._pub_tip.publish(self._tip)
        return True

    @_callback
    def publish_diagnostics(self) -> None:
        hw, prefix = self.get_fully_qualified_name(), self.get_name() + ": "
        msg = DiagnosticArray(status=[
            DiagnosticStatus(level=LEVELS[level], name=prefix + item, message=text, hardware_id=hw,
                             values=[KeyValue(key=k, value=v) for k, v in values])
            for item, level, text, values in self.report.diagnostics()])
        msg.header.stamp = _stamp(self.mode.stamp_ns())   # sim time in lockstep, ~ROS time in realtime
        self._pub_diag.publish(msg)

    def report_halt(self) -> None:
        self.get_logger().error(self.core.halt_reason)
        self.publish_diagnostics()
        self._publish_status()

    def log(self, level: str, text: str) -> None:
        log_at(self.get_logger(), level, text)

    def subscriber_count(self) -> int:
        return self._pub_js.get_subscription_count()

    def set_free_run(self, on: bool) -> None:
        (self._free_run_timer.reset if on else self._free_run_timer.cancel)()

    def wake_pacer(self) -> None:
        self._wake.set()

    # ================================================================== publishing on timers
    def _publish_robot_description(self) -> None:
        c = self.core.config
        self._pub_urdf.publish(String(data=robot_description(self.core.plant, c.rail_length, c.force_limit)))

    @_callback
    def _publish_status(self) -> None:
        msg = SimulatorStatus(**self.report.status())
        msg.header.stamp = _stamp(self.mode.stamp_ns())
        msg.header.frame_id = FRAME_ID
        self._pub_status.publish(msg)

    # ================================================================== the pacing thread
    def _pacing_loop(self) -> None:
        """The pacing thread: sleep to the instant the mode asks for (absolute, monotonic clock), then wake the
        mode under the lock, so the executor's callbacks act between steps; when nothing is due, wait to be
        woken (or ``mode.idle_s``).  Ends on :meth:`stop_pacing` or when the context shuts down."""
        mode, stop, wake = self.mode, self._stop_pacing, self._wake
        self.sched_fifo_granted = prioritise_this_thread(self, mode.priority())
        if mode.thread_timer_slack_ns is not None:
            set_timer_slack_ns(mode.thread_timer_slack_ns)
        while not stop.is_set() and self.context.ok():
            with self._lock:
                due = mode.wake_ns()
            if due is None:
                wake.wait(mode.idle_s)
                wake.clear()
                continue
            sleep_until_ns(due, PACING_SPIN_NS)
            if not stop.is_set():
                _guarded(self, mode.wake)

    def stop_pacing(self) -> None:
        """Stop and join the pacing thread (if any); idempotent."""
        self._stop_pacing.set()
        self._wake.set()
        thread = self._pacing_thread
        if thread is not None and thread.is_alive() and thread is not threading.current_thread():
            thread.join()

    stop_threads = stop_pacing      # what cartpend_ros.run.run_node calls first on the way out

    def destroy_node(self) -> None:
        self.stop_pacing()
        super().destroy_node()

    def apply_realtime_priority(self) -> bool:
        """The mode's priority for every thread that exists now too (the executor's, which takes the commands,
        and the middleware's): with only the pacing thread prioritised, a realtime demo beside two CPU-bound
        processes lost its swing-up, the force frozen for 60 ms while commands waited in those threads."""
        return prioritise_node_threads(self, self.mode.priority())

    # ================================================================== inputs and services
    @_callback
    def _on_force_command(self, msg) -> None:
        """A ``force_command``: serialised bytes (the node's raw subscription) or a ``ForceCommand``."""
        try:
            stamp_ns, force, _ = decode_sample(msg, decode_force_command, ForceCommand, _command_fields)
        except ValueError as exc:
            self._log_throttled("undecodable_command", "warn", f"ignored a force_command: {exc}")
            return
        core = self.core
        result = self.mode.command(force, stamp_ns)
        if result == CommandResult.REJECTED_NONFINITE:
            self._log_throttled("nonfinite_command", "warn", f"rejected a non-finite force command ({force!r} N); "
                                f"{core.counters.rejected_nonfinite} so far; the force stays "
                                f"{core.applied_force:.4g} N")
        elif result == CommandResult.STALE:
            self.get_logger().debug(f"ignored a stale force command stamped {stamp_ns // 1_000_000_000}."
                                    f"{stamp_ns % 1_000_000_000:09d} (latest state: t = {core.time:.9f} s)")

    @_callback
    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        # an empty request (use_initial_state false, no state) resets to initial_state as well
        state = None if request.use_initial_state or len(request.state) == 0 else list(request.state)
        try:
            response.message = self.mode.reset(state)
            response.success = True
        except (ConfigError, ValueError) as exc:
            response.success, response.message = False, f"reset rejected: {exc}"
        return response

    @_callback
    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        response.message = self.mode.pause(request.data)
        response.success = True
        return response

    @_callback
    def _on_step(self, request: Step.Request, response: Step.Response) -> Step.Response:
        response.success, response.message = self.mode.step(request.steps)
        response.sim_time = self.core.time
        return response


def main(args=None) -> int:
    """Run the simulator until Ctrl-C or shutdown; invalid parameters give one line and exit code 2."""
    def build(a):
        return Simulator(given_names(NODE_NAME, a), given_names(NODE_NAME, a, shared=False))

    return run_node("[simulator]", build, (ConfigError, ParameterError, ValueError, OverflowError), args)


if __name__ == "__main__":
    sys.exit(main())
