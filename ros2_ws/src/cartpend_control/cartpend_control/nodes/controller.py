"""The controller node: ``joint_states`` in, ``force_command`` out, one controller of the library inside.

A thin adapter around :class:`cartpend_control.controller_core.ControllerCore`, which makes every
decision (the control grid, latency compensation, estimation, jumps, faults, statistics; see its module
docstring): this module turns JointState messages into calls of the core and its commands into
``cartpend_msgs/ForceCommand`` messages whose ``header.stamp`` is the stamp of the state they answer.

Timing
------
The controller is evaluated when a state's stamp reaches the next point of the control grid
``t0 + k / control_rate`` and held in between, from the state callback, in both modes:

lockstep (``use_sim_time`` true, or ``mode: lockstep``)
    every state is answered (held force between grid points); the plant waits for the answer.
realtime
    only evaluations are published, as soon as the state that crossed the grid arrives; a timer at
    ``control_rate`` gives zero force when the state is stale and, when states come slower than the
    control rate, evaluates on the state predicted to now.

The state subscription keeps only the newest state (keep-last-1; best effort in realtime, so that
drivers publishing with sensor-data QoS match, reliable in lockstep, where a lost state would stall the
plant): a controller that falls behind acts on the newest state, never on a backlog.  Status and
diagnostics are published from their own timers, off the state path.

Switching controllers (``controller/select`` or the ``controller`` parameter) builds the new controller
in a worker thread while the active one keeps control; the switch happens at the first state after the
build.  A build that takes longer than ``SYNC_BUILD_S`` is answered "accepted" at once and reported in
``controller/status`` and ``/diagnostics`` when done (or when it failed: the active controller stays).
In real time the start-up builds so too (a swing-up's plans, the preloads) while ``hold`` commands 0 N
(:mod:`.builder`); in lockstep everything is built before the first answer (the plant waits anyway).

Interfaces
----------
subscribes  ``joint_states`` (sensor_msgs/JointState)
publishes   ``force_command`` (cartpend_msgs/ForceCommand), optionally the same force as
            std_msgs/Float64MultiArray on ``effort_topic`` (the ros2_control effort-controller
            convention), ``controller/status`` (cartpend_msgs/ControllerStatus, at ``status_rate``),
            ``/diagnostics`` (every ``diagnostics_period`` s of wall time, and at once when the fault
            state changes)
service     ``controller/select`` (cartpend_msgs/SelectController)
"""
from __future__ import annotations

import dataclasses
import gc
import math
import sys
import time
from typing import Any

from builtin_interfaces.msg import Time
from cartpend_msgs.msg import ControllerStatus, ForceCommand
from cartpend_msgs.srv import SelectController
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from cartpend_control import registry
from cartpend_control.controller_config import (  # noqa: F401 (NODE_PARAMS & co. re-exported)
    ESTIMATOR_CHOICES, MODES, NODE_PARAMS, STATE_QOS, ControllerConfigError, CoreConfig)
from cartpend_control.controller_core import (  # noqa: F401 (re-exported for the node's users)
    JOINT_NAMES, ControllerCore, StateParseError, jump_error, parse_joint_state)
from cartpend_control.estimation.estimator import StateEstimator
from cartpend_control.nodes.builder import Builds
from cartpend_control.nodes.diagnostic_values import diagnostic_values
from cartpend_ros.cdr import decode_joint_state, encode_force_command, peek_stamp_ns
from cartpend_ros.params import RosParameters
from cartpend_ros.qos import stream_qos
from cartpend_ros.realtime import prioritise_node_threads
from cartpend_ros.run import run_node
from cartpend_ros.subscriptions import decode_sample, subscribe_draining
from cartpend_sim.model.params import PLANT_PARAMS, PLANT_PREFIX, ParameterError, PlantParams
from cartpend_sim.ros_args import given_names
from cartpend_sim.schema import Param

#: s: a controller build shorter than this is answered with its result; longer ones are accepted at once
SYNC_BUILD_S = 0.02


def _read_only(entries, prefix: str) -> dict[str, Param]:
    """``entries`` under full names ``prefix + name``, as start-up-only parameters of this node."""
    return {prefix + n: dataclasses.replace(p, read_only=True) for n, p in entries.items()}


def _joint_state_fields(msg) -> tuple:
    """What the node reads of a ``JointState`` object, as ``cartpend_ros.cdr.decode_joint_state`` gives it."""
    stamp = msg.header.stamp
    return (stamp.sec * 1_000_000_000 + stamp.nanosec, msg.name, msg.position, msg.velocity, msg.effort,
            msg.header.frame_id)


class ControllerNode(Node):
    """The controller node (see the module docstring).

    Parameters
    ----------
    node_name : str
    given_names : iterable of str
        Parameter names given on the command line (``main`` passes them): an unknown ``plant.*`` name
        among them, or among ``parameter_overrides``, is an error.
    own_names : iterable of str
        The names given to this node alone (``given_names(..., shared=False)``): any it does not have
        is an error.
    own_loop : bool
        False (default): the periodic work (the control deadline, status, diagnostics) runs on ROS
        timers, for any executor.  True: the caller's spin loop runs it through :meth:`run_due`
        (``main`` does): a timer wakes the process each time it fires, 0.05-0.07 of a core for the
        200 Hz deadline alone on the 2-core machine, while a check after each received state costs
        nothing extra, and without states ``spin_once`` times out when the next task is due.
    **kwargs
        Passed to ``rclpy.node.Node`` (``context``, ``parameter_overrides``, ``namespace``, ...).

    Raises
    ------
    ControllerConfigError
        If a parameter is invalid (the message names it and the rule); the node is destroyed.
    """

    def __init__(self, node_name: str = "controller", given_names=(), own_names=(), own_loop: bool = False,
                 **kwargs):
        given = [*given_names, *(p.name for p in kwargs.get("parameter_overrides") or ())]
        self._own_loop = bool(own_loop)
        self._tasks: list[list] = []      # own_loop: [period s, callback, next due (monotonic s), until]
        super().__init__(node_name, **kwargs)
        try:
            try:
                self._declare_parameters(given)
                # names given to this node alone (its own params-file section): a typo there
                self._params.refuse_unknown([n for n in own_names if not self.has_parameter(n)], "",
                                            "controller")
            except ParameterError as exc:
                raise ControllerConfigError(str(exc)) from None
            self._configure()
        except Exception:
            self.destroy_node()
            raise

    # ---- configuration --------------------------------------------------------------
    def _declare_parameters(self, given) -> None:
        """Declare every parameter the node reads, typed, from the schema: its own, plant.*, estimator.*
        and the <name>.* of every controller it can build (defaults derived from this plant and
        control period).  A node never declares another node's parameters."""
        self._params = params = RosParameters(self)
        self._node_values = params.declare(NODE_PARAMS)
        plant = params.declare(_read_only(PLANT_PARAMS, PLANT_PREFIX))
        self.plant = PlantParams(**{n: plant[PLANT_PREFIX + n] for n in PLANT_PARAMS})
        params.refuse_unknown(given, PLANT_PREFIX, "plant")
        dt = 1.0 / self._node_values["control_rate"]
        self._estimator_values = params.declare(_read_only(StateEstimator.PARAMS, "estimator."), self.plant, dt)
        self._controller_param_names = []
        for name in registry.CONTROLLERS:
            try:
                cls = registry.controller_class(name)
            except registry.ControllerUnavailableError:
                continue        # reported when it is selected
            entries = {f"{name}.{n}": p for n, p in cls.PARAMS.items()}
            params.declare(entries, self.plant, dt)
            self._controller_param_names += list(entries)

    def _configure(self) -> None:
        v = self._node_values
        self.control_rate = v["control_rate"]
        self.force_limit = v["force_limit"]
        self.state_timeout = v["state_timeout"]
        self.rail_length = v["rail_length"] if v["rail_length"] > 0.0 else None
        self.status_period = 1.0 / v["status_rate"]
        diag_period = v["diagnostics_period"]
        mode, estimator, state_qos, effort_topic = v["mode"], v["estimator"], v["state_qos"], v["effort_topic"]
        get = lambda n: self.get_parameter(n).value  # noqa: E731
        self.use_sim_time = bool(get("use_sim_time"))
        self.lockstep = self.use_sim_time or mode == "lockstep"
        self.dt = 1.0 / self.control_rate
        self.realtime_priority = v["realtime_priority"]
        est_params = dict(self._estimator_values)
        try:
            StateEstimator(self.plant, est_params)       # the rules between estimator.* values
        except (ParameterError, TypeError, ValueError) as exc:
            raise ControllerConfigError(str(exc)) from None
        cfg = CoreConfig(control_rate=self.control_rate, force_limit=self.force_limit,
                         state_timeout=self.state_timeout, lockstep=self.lockstep,
                         use_sim_time=self.use_sim_time, reset_on_jump=v["reset_on_jump"],
                         jump_threshold=v["jump_threshold"], latency_compensation=v["latency_compensation"],
                         latency_extra=v["latency_extra"], estimator=estimator)
        name = v["controller"]
        self._builds = Builds(self._build, self.get_logger().error, (ControllerConfigError,))
        # real time: a slow build (plans, compiled code) and the preloads come after start-up, while `hold`
        # commands 0 N; lockstep builds first (the plant waits; a run must not depend on a build's time)
        preload = [n for n in dict.fromkeys(v["preload"]) if n and n != name]
        self._deferred = []
        if not self.lockstep and name in registry.CONTROLLERS and registry.slow_to_build(name):
            self._check(name)          # a bad setting is still one line and exit 2, before anything runs
            first = registry.make_hold(self.plant, dt=self.dt, force_limit=self.force_limit,
                                       rail_length=self.rail_length, building=name)
            self._deferred = [name]
        else:
            first = self._build(name)
        self.core = ControllerCore(cfg, first, self.plant, est_params, warm=first.needs_state)
        self._deferred_until = time.monotonic() + 2.0
        for n in preload:
            if self.lockstep:          # built now, once: a selection then switches at the next state
                self._builds.ready[n] = self._build(n)
            else:
                self._check(n)
                self._deferred.append(n)
        self._reported = dict(rejected=0, errors=0, over_period=0, missed=0)
        self._build_error = ""
        self.add_on_set_parameters_callback(self._on_set_parameters)

        stream = stream_qos(self.control_rate)
        self.pub_force = self.create_publisher(ForceCommand, "force_command", stream)
        self.pub_effort = (self.create_publisher(Float64MultiArray, effort_topic, stream)
                           if effort_topic else None)
        self.pub_status = self.create_publisher(ControllerStatus, "~/status", stream_qos(v["status_rate"]))
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        best_effort = state_qos == "best_effort" or (state_qos == "auto" and not self.lockstep)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE)
        self.state_qos = "best_effort" if best_effort else "reliable"
        # raw: the node reads the few fields it uses from the bytes (cartpend_ros.cdr), 8 instead of
        # 18-26 us of rclpy's message object per state at 500 Hz (docs/realtime.md); draining: a state
        # flood cannot build up the executor's queue of events (subscribe_draining)
        subscribe_draining(self, JointState, "joint_states", self._on_state, qos)
        self.create_service(SelectController, "~/select", self._on_select)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if not self.lockstep:
            self._every(self.dt, self._on_deadline, lambda: self.core.deadline_wait(self._now()))
        self._every(self.status_period, self._on_status_timer)
        if self.lockstep:           # the wall-clock check of a plant that stopped (realtime: the deadline)
            self._every(min(0.05, diag_period), self._on_watch)
        self._every(diag_period, self._publish_diagnostics)
        self.get_logger().info(
            f"controller '{self.ctrl.name}' at {self.control_rate:g} Hz, force limit {self.force_limit:g} N, "
            f"{'lockstep' if self.lockstep else 'realtime'}, state timeout {self.state_timeout:g} s, "
            f"joint_states {self.state_qos} keep-last-1, latency compensation "
            f"{'on' if cfg.latency_compensation else 'off'} (+{cfg.latency_extra * 1e3:g} ms), "
            f"estimator {estimator}")

    def _every(self, period: float, callback, wait=None) -> None:
        """Run ``callback`` every ``period`` s of steady time: a timer, or with ``own_loop`` a task of
        :meth:`run_due`; ``wait`` (own_loop only), if given, returns the seconds until the callback can
        next do anything, and the task is not run (nor woken for) before that."""
        if self._own_loop:
            self._tasks.append([period, callback, time.monotonic() + period, wait])
        else:
            self.create_timer(period, callback, clock=self._steady)

    def run_due(self) -> float:
        """``own_loop``: run the periodic tasks that are due (a tick that was missed is skipped, as a
        timer skips it); return the seconds until the next one is due (at most 0.25)."""
        now = time.monotonic()
        wait = 0.25
        for task in self._tasks:
            period, callback, due, until = task
            if until is not None:
                # not before its period, nor before it can act (asked again after every event: each new
                # state moves it on, so a steady stream never wakes the process for the deadline)
                due = max(due, now + until())
            if now >= due:
                callback()
                task[2] = due + period if due + period > now else now + period
                due = task[2] if until is None else max(task[2], now + until())
            wait = min(wait, due - now)
        return max(wait, 0.0)

    def apply_realtime_priority(self) -> bool:
        """SCHED_FIFO at ``realtime_priority`` for the threads of this process that exist now: the
        one that spins and the middleware's (Fast DDS receives in threads of its own; a state that
        waits in a normal-priority receive thread is as late as one that waits in the executor),
        with SCHED_RESET_ON_FORK, so that threads started later (builds, planners) run at normal
        priority.  False (and a warning) where the OS refuses it."""
        return prioritise_node_threads(self, self.realtime_priority)

    # the attributes tests and tools read
    @property
    def ctrl(self):
        return self.core.ctrl

    @property
    def counts(self):
        return self.core.counts

    def _controller_params(self) -> dict[str, Any]:
        flat = {n: self.get_parameter(n).value for n in self._controller_param_names}
        flat.update(self.plant.to_ros_params())
        return flat

    def _build(self, name: Any):
        """A new controller named ``name`` (not yet reset); ControllerConfigError if impossible."""
        available = list(registry.CONTROLLERS)
        if not isinstance(name, str) or name not in registry.CONTROLLERS:
            raise ControllerConfigError(
                f"unknown controller {name!r}: controller must be one of {', '.join(available)}")
        try:
            ctrl = registry.make_controller(name, self._controller_params(), self.plant, dt=self.dt,
                                            force_limit=self.force_limit, rail_length=self.rail_length)
        except (ParameterError, ValueError, TypeError, RuntimeError, ImportError) as exc:
            raise ControllerConfigError(f"cannot make controller {name!r}: {exc}") from None
        # how it is run (a planner's worker starts here, during the build, not at the switch)
        self._set_realtime(ctrl)
        return ctrl

    def _check(self, name: str) -> None:          # its settings and its parts', without building it
        try:
            registry.check_params(name, self._controller_params(), self.plant, dt=self.dt)
        except (ParameterError, ValueError, TypeError, ImportError) as exc:
            raise ControllerConfigError(f"cannot make controller {name!r}: {exc}") from None

    def _start_deferred(self) -> None:
        """Start what start-up deferred (kernels, controller, preloads) after the first command or 2 s, from
        the spin loop: not to delay the first messages, nor to inherit the node's realtime priority."""
        if not self.core.counts["commands"] and time.monotonic() < self._deferred_until:
            return
        names, self._deferred = self._deferred, []
        self._builds.start(names, want=names[0] if self.ctrl.name == "hold" else None,
                           before=None if self.core.warmed else self.core.warm_up)

    def _set_realtime(self, ctrl) -> None:
        hook = getattr(ctrl, "set_realtime", None)
        if callable(hook):
            # background work (a planner process) runs below the control path, above normal tasks
            hook(not self.lockstep,
                 priority=max(self.realtime_priority - 10, 1) if self.realtime_priority else 0)

    # ---- switching ------------------------------------------------------------------
    def _request_switch(self, name: Any) -> tuple[bool, str]:
        """Start building controller ``name``; (accepted, message)."""
        if not isinstance(name, str) or name not in registry.CONTROLLERS:
            return False, (f"unknown controller {name!r}: controller must be one of "
                           f"{', '.join(registry.CONTROLLERS)}")
        ready = self._builds.take_ready(name)
        if ready is not None:          # preloaded: switch at the next state
            self._install(ready)
            return True, f"selected {name}"
        if not self._builds.want_if_queued(name):
            self._builds.start([name], want=name, first=True)
            if self._builds.wait(SYNC_BUILD_S):       # a quick build is answered with its result
                ctrl, err = self._builds.take_pending()
                if ctrl is None:
                    return False, err
                self._install(ctrl)
                return True, f"selected {name}"
        return True, (f"accepted {name}: building it while {self.ctrl.name} keeps control; it takes over "
                      "at the first state after the build (watch controller/status)")

    @property
    def _building(self):
        return self._builds.building

    def _poll_build(self) -> None:
        if self._builds.pending is None:
            return
        ctrl, err = self._builds.take_pending()
        if ctrl is not None:
            self._install(ctrl)
        elif err:
            self._build_error = err
            self.get_logger().error(f"controller switch failed, {self.ctrl.name} stays active: {err}")
            self._publish_status()

    def _on_set_parameters(self, params):
        reason = self._params.refusal(params)     # the schema's check, run before rclpy's (ros_params)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        for p in params:
            if p.name == "controller":
                if p.value == self.ctrl.name and self._building is None:
                    continue
                ok, msg = self._request_switch(p.value)
                if not ok:
                    return SetParametersResult(successful=False, reason=msg)
        return SetParametersResult(successful=True)

    def _install(self, new) -> None:
        old = self.core.ctrl
        if old is not new and old.name != "hold":
            self._builds.keep(old)           # switching back is immediate too (reset at its next state)
        self.core.install(new)
        gc.freeze()                          # the new controller's objects, as main() froze the start-up's
        self._build_error = ""
        self.get_logger().info(f"switched to controller '{new.name}'")

    def _on_select(self, request, response):
        from rclpy.parameter import Parameter
        response.available = list(registry.CONTROLLERS)
        if request.name == self.ctrl.name and self._building is None:
            response.success, response.message = True, f"{request.name} is already active"
            return response
        result = self.set_parameters([Parameter("controller", value=request.name)])[0]
        response.success = bool(result.successful)
        if result.successful:
            response.message = (f"selected {request.name}" if self.ctrl.name == request.name else
                                f"accepted {request.name}: building it while {self.ctrl.name} keeps "
                                "control (watch controller/status)")
        else:
            response.message = result.reason
        return response

    # ---- the control path -----------------------------------------------------------
    def _now(self) -> float:
        """The node's clock, s: ROS time (the system clock, or /clock on sim time)."""
        if not self.use_sim_time:
            return time.time()       # what the ROS clock reads without sim time, at 1/10 of its cost
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_state(self, data) -> None:
        """A ``joint_states`` sample: serialised bytes (the node's raw subscription), or a
        ``JointState`` (a caller in the same process)."""
        if self._builds.pending is not None:
            self._poll_build()
        if isinstance(data, (bytes, bytearray, memoryview)):
            stamp_ns = peek_stamp_ns(data)
            if stamp_ns is not None and self.core.between_grid(stamp_ns, self._now()):
                return           # realtime, before the next grid point: only its stamp is needed
        try:
            stamp_ns, names, position, velocity, effort, frame_id = decode_sample(
                data, decode_joint_state, JointState, _joint_state_fields)
            q, qd, applied = parse_joint_state(names, position, velocity, effort)
        except ValueError as exc:           # StateParseError, or bytes nobody reads
            self.core.reject(str(exc))
            self.get_logger().warn(f"rejected joint_states: {exc}", throttle_duration_sec=1.0)
            return
        core = self.core
        stale_before, jumps_before = core.stale, core.counts["jumps"]
        cmd = core.on_state(stamp_ns, q, qd, applied, self._now())
        if cmd is not None:
            self._publish(stamp_ns, cmd.force, frame_id)
        if core.counts["jumps"] != jumps_before:
            self.get_logger().info(core.jump_message + ": controller reset at the new state",
                                   throttle_duration_sec=1.0)
        if core.stale != stale_before:
            self._on_fault_change()

    def _on_deadline(self) -> None:
        core = self.core
        stale_before = core.stale
        cmd = core.on_deadline(self._now())
        if cmd is not None:
            self._publish(cmd.stamp_ns, cmd.force)
        if core.stale != stale_before:
            self._on_fault_change()

    def _stamp_msg(self, ns: int):
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def _send(self, pub, msg) -> bool:
        """Publish; a publisher whose context a signal has just shut down is the shutdown, not an error,
        and one destroyed with its node (an executor that still ran a callback queued before it
        removed the node: rclpy's EventsExecutor does) is not an error either."""
        try:
            pub.publish(msg)
        except Exception as exc:
            if type(exc).__name__ == "InvalidHandle":     # rclpy: "destruction was requested"
                return False
            # the signal handler invalidates the publisher a moment before the context reports it
            # (under load, seen in the soak, more than the 0.2 s waited below): an invalid context
            # is the shutdown whatever the context says yet
            if "context is invalid" in str(exc):
                return False
            for _ in range(20):
                if not self.context.ok():
                    return False
                time.sleep(0.01)
            raise
        return True

    def _publish(self, stamp_ns: int, force: float, frame_id: str = "") -> None:
        """The force command answering the state stamped ``stamp_ns``, serialised here (one
        struct.pack, cartpend_ros.cdr) instead of through rclpy's message objects."""
        if not self._send(self.pub_force, encode_force_command(stamp_ns, float(force), frame_id)):
            return
        if self.pub_effort is not None:
            self._send(self.pub_effort, Float64MultiArray(data=[float(force)]))
        self.core.published(self._now())

    def _on_fault_change(self) -> None:
        if self.core.stale:
            self.get_logger().error(self.core.fault_message + "; commanding zero force")
        else:
            self.get_logger().info("fresh joint_states again; controller reset at the current state")
        self._publish_status()
        self._publish_diagnostics()

    # ---- status and diagnostics -----------------------------------------------------
    def phase(self) -> str:
        return self.core.phase()

    def _on_status_timer(self) -> None:
        if self._builds.pending is not None:
            self._poll_build()
        self._publish_status()
        if self._deferred:
            self._start_deferred()

    def _publish_status(self) -> None:
        core = self.core
        st = core.ctrl.status()
        energy_error = st.energy_error if math.isfinite(st.energy_error) else 0.0
        lat = core.latency_stats(now=time.monotonic())
        if core.fault_message:
            message = core.fault_message
        elif core.x is None:
            busy = self._builds.busy() or getattr(core.ctrl, "building", "")
            message = "waiting for joint_states" + (f"; building {busy}" if busy else "")
        elif self._build_error:
            message = self._build_error
        elif self._building:
            message = f"building {self._building}; {st.message}".rstrip("; ")
        else:
            message = st.message
        msg = ControllerStatus(controller=core.ctrl.name, phase=core.phase(), energy_error=float(energy_error),
                               force=float(core.force), saturated=bool(st.saturated and not core.stale),
                               state_stale=bool(core.stale), message=message)
        for field_name, key in (("state_age_p50_ms", "age_p50_ms"), ("state_age_p99_ms", "age_p99_ms"),
                                ("latency_p50_ms", "latency_p50_ms"), ("latency_p99_ms", "latency_p99_ms")):
            v = lat[key]
            setattr(msg, field_name, float(v) if math.isfinite(v) else 0.0)
        msg.states_missed = int(core.counts["missed"])
        msg.header.stamp = (self._stamp_msg(core.stamp_ns) if (self.lockstep and core.stamp_ns is not None)
                            else self.get_clock().now().to_msg())
        self._send(self.pub_status, msg)

    def _on_watch(self) -> None:
        """Wall-clock check: in lockstep on sim time, a plant that stopped publishing is a fault."""
        core = self.core
        if core.x is None or not self.lockstep:
            return
        age = (self._now() - core.t) if self.use_sim_time else self._now() - core.rx
        if age > self.state_timeout and core.set_stale(True, age):
            self._on_fault_change()

    def _publish_diagnostics(self) -> None:
        core, c = self.core, self.core.counts
        st = DiagnosticStatus(name=f"{self.get_name()}: controller", hardware_id="cartpend_control")
        # levels describe the time since the last report; the counters below are totals
        seen = self._reported
        new = {k: c[k] - seen[k] for k in seen}
        if self.lockstep:
            new["over_period"] = 0     # late forces matter in realtime only: in lockstep the plant waits
        self._reported = {k: c[k] for k in seen}
        eval_max = core.take_eval_max()
        lat = core.latency_stats()
        if core.stale or core.fault_message or new["errors"] or self._build_error:
            st.level = DiagnosticStatus.ERROR
        elif core.x is None or new["rejected"] or new["over_period"] or new["missed"]:
            st.level = DiagnosticStatus.WARN
        else:
            st.level = DiagnosticStatus.OK
        if core.fault_message:
            st.message = core.fault_message
        elif self._build_error:
            st.message = f"controller switch failed: {self._build_error}"
        elif new["errors"]:
            st.message = f"{new['errors']} controller error(s) since the last report (zero force)"
        elif core.x is None:
            st.message = "waiting for joint_states"
        elif new["rejected"]:
            st.message = (f"{new['rejected']} malformed joint_states rejected since the last report: "
                          f"{core.last_reject}")
        elif new["over_period"]:
            st.message = (f"{new['over_period']} evaluation(s) of {core.ctrl.name} took longer than the control "
                          f"period since the last report (longest {eval_max * 1e3:.1f} ms > {self.dt * 1e3:g} ms): "
                          "forces come late; lower control_rate")
        elif new["missed"]:
            st.message = (f"{new['missed']} joint_states missed since the last report (gaps in the stamps): "
                          "the link or this node dropped them; the controller acts on the newest")
        else:
            st.message = f"{core.ctrl.name}: {core.phase()}"

        values = diagnostic_values(core, lat, eval_max, lockstep=self.lockstep, control_rate=self.control_rate,
                                   force_limit=self.force_limit, state_timeout=self.state_timeout,
                                   state_qos=self.state_qos)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._send(self.pub_diag, arr)



def main(args: list[str] | None = None) -> int:
    """Entry point of the ``controller`` executable: one clear line and exit 2 on invalid parameters."""
    import os

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    def build(a):
        # a controller built in a worker thread (or a planner) holds the GIL in long numpy/CasADi
        # stretches: hand it to the executor thread sooner than Python's default 5 ms
        sys.setswitchinterval(0.001)
        return ControllerNode(given_names=given_names("controller", a),
                              own_names=given_names("controller", a, shared=False), own_loop=True)

    return run_node("controller:", build, (ControllerConfigError,), args, due=True)


if __name__ == "__main__":
    sys.exit(main())
