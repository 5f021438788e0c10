"""The controller node: ``joint_states`` in, ``force_command`` out, one controller of the library inside.

A thin adapter: it turns JointState messages into the state ``x = [q1, q2, q3, q1', q2', q3']`` (SI units),
calls a :class:`cartpend_control.base.Controller` made by ``cartpend_control.registry.make_controller`` and
turns the force (N) back into a ``cartpend_msgs/ForceCommand`` whose ``header.stamp`` is the stamp of the
state it answers.  All mathematics lives in the library.

Timing
------
lockstep (``use_sim_time`` true, or parameter ``mode: lockstep``)
    Exactly one ForceCommand per accepted JointState, published from the subscription callback.  The
    controller itself is evaluated on the grid ``t0 + k / control_rate`` of state stamps (sample and hold):
    a state between two grid points is answered with the held force.
realtime (otherwise)
    A timer at ``control_rate`` (node clock) evaluates the controller on the latest state and publishes.
    A tick without a new state republishes the held force without calling the controller again.

Faults
------
A state older than ``state_timeout`` (s) gives zero force and phase ``fault`` until fresh state returns;
the controller is then reset at the fresh state.  Age is ``now - stamp`` on the sim clock when
``use_sim_time`` is true, else the time since the last accepted state arrived (node clock), which does not
depend on the driver's clock being synchronised with ours.  Malformed states (missing joint names, wrong
array lengths, non-finite values) are rejected: not answered, counted in diagnostics, logged throttled.
The controller is also reset at the current state when state stamps go backwards or skip more than
``state_timeout``, or when the state
jumps: a position further than ``jump_threshold`` from the trapezoidal prediction
``q_prev + dt (q'_prev + q') / 2`` (angles compared modulo 2 pi; states at most 20 ms apart), which
is what a simulator reset (or a
re-homed driver) looks like from here; ``reset_on_jump: false`` turns that off.

Interfaces
----------
subscribes  ``joint_states`` (sensor_msgs/JointState)
publishes   ``force_command`` (cartpend_msgs/ForceCommand), ``controller/status``
            (cartpend_msgs/ControllerStatus, at ``status_rate``), ``/diagnostics`` (every
            ``diagnostics_period`` s of wall time, and at once when the fault state changes)
service     ``controller/select`` (cartpend_msgs/SelectController): switch controllers at runtime;
            setting the ``controller`` parameter does the same.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

JOINT_NAMES = ("cart_slider", "shoulder", "elbow")

#: node parameters: name -> (default, unit, description)
NODE_PARAMS: dict[str, tuple[Any, str, str]] = {
    "controller": ("lqr_hanging", "", "name of the active controller (see controller/select)"),
    "control_rate": (200.0, "Hz", "rate at which the controller is evaluated"),
    "force_limit": (40.0, "N", "actuator limit: the force command is within +-force_limit"),
    "state_timeout": (0.1, "s", "a state older than this gives zero force and phase 'fault'"),
    "rail_length": (0.0, "m", "total rail travel centred on q1 = 0, for the controllers; 0 = no limit"),
    "mode": ("realtime", "", "realtime | lockstep (use_sim_time true also selects lockstep)"),
    "status_rate": (50.0, "Hz", "rate of controller/status messages"),
    "reset_on_jump": (True, "", "reset the controller when the state jumps (a plant reset), see jump_threshold"),
    "jump_threshold": (0.05, "m or rad", "a position further than this from q_prev + dt (q'_prev + q')/2 is a jump"),
    "diagnostics_period": (1.0, "s", "period of /diagnostics messages (wall time)"),
}
MODES = ("realtime", "lockstep")
#: s: states further apart are not checked for jumps (the error of the trapezoidal prediction grows as
#: dt^3 times the jerk; below 20 ms it stays under 1e-2 rad even in the lab rig's violent swing-ups)
JUMP_MAX_GAP = 0.02


class ControllerConfigError(ValueError):
    """An invalid parameter of the controller node; the message says what is allowed."""


def _number(name: str, value: Any, unit: str, *, positive: bool = True, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise ControllerConfigError(f"{name} must be a finite number{' > 0' if positive else ''} {unit}, "
                                    f"got {value!r}".replace("  ", " "))
    v = float(value)
    if positive and not (v > 0.0 or (allow_zero and v == 0.0)):
        rule = ">= 0" if allow_zero else "> 0"
        raise ControllerConfigError(f"{name} must be {rule} {unit}, got {value!r}".replace("  ", " "))
    return v


def state_from_joint_state(msg) -> np.ndarray:
    """The state [q1, q2, q3, q1', q2', q3'] (m, rad, m/s, rad/s) of a sensor_msgs/JointState.

    Joints are found by name (``cart_slider``, ``shoulder``, ``elbow``; other joints are ignored).

    Raises
    ------
    ValueError
        If a joint is missing, ``position``/``velocity`` do not have one entry per name, or a value
        of the three joints is not finite.
    """
    names = list(msg.name)
    n = len(names)
    if len(msg.position) != n or len(msg.velocity) != n:
        raise ValueError(f"joint_states must have one position and one velocity per name: {n} names, "
                         f"{len(msg.position)} positions, {len(msg.velocity)} velocities")
    idx = []
    for joint in JOINT_NAMES:
        if joint not in names:
            raise ValueError(f"joint_states must name the joints {', '.join(JOINT_NAMES)}; got {names}")
        idx.append(names.index(joint))
    x = np.array([msg.position[i] for i in idx] + [msg.velocity[i] for i in idx], dtype=float)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"joint_states values must be finite, got position/velocity {x.tolist()}")
    return x


def jump_error(x_prev: np.ndarray, x: np.ndarray, dt: float) -> float:
    """Largest distance (m or rad) of the positions of ``x`` from ``q_prev + dt (q'_prev + q') / 2``.

    Angles (q2, q3) are compared modulo 2 pi, so a driver that wraps them does not look like a jump.
    """
    err = x[:3] - (x_prev[:3] + 0.5 * dt * (x_prev[3:] + x[3:]))
    err[1:] = (err[1:] + math.pi) % (2.0 * math.pi) - math.pi
    return float(np.max(np.abs(err)))


def _stamp_seconds(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def _make_node_class():
    """The node class, built lazily so that importing this module does not need rclpy."""
    from builtin_interfaces.msg import Time
    from cartpend_msgs.msg import ControllerStatus, ForceCommand
    from cartpend_msgs.srv import SelectController
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from cartpend_control import registry
    from cartpend_sim.model.params import ParameterError, PlantParams

    class ControllerNode(Node):
        """The controller node (see the module docstring).

        Parameters
        ----------
        node_name : str
        **kwargs
            Passed to ``rclpy.node.Node`` (``context``, ``parameter_overrides``, ``namespace``, ...).

        Raises
        ------
        ControllerConfigError
            If a parameter is invalid (the message names it and the rule); the node is destroyed.
        """

        def __init__(self, node_name: str = "controller", **kwargs):
            super().__init__(node_name, **kwargs)
            try:
                self._configure()
            except Exception:
                self.destroy_node()
                raise

        # ---- configuration --------------------------------------------------------------
        def _configure(self) -> None:
            dyn = dict(dynamic_typing=True)
            for name, (default, unit, doc) in NODE_PARAMS.items():
                self.declare_parameter(name, default, ParameterDescriptor(
                    description=f"{doc} ({unit})" if unit else doc, **dyn))
            for name in PlantParams.names():
                self.declare_parameter("plant." + name, float(getattr(PlantParams(), name)),
                                       ParameterDescriptor(description="plant parameter, see README", **dyn))
            # controller-prefixed parameters (``lqr_upright.q``, ...) as given by the overrides
            overrides = getattr(self, "_parameter_overrides", {}) or {}
            prefixes = tuple(n + "." for n in registry.CONTROLLERS)
            self._controller_param_names = sorted(n for n in overrides if n.startswith(prefixes))
            for name in self._controller_param_names:
                self.declare_parameter(name, overrides[name].value, ParameterDescriptor(**dyn))

            get = lambda n: self.get_parameter(n).value  # noqa: E731
            self.control_rate = _number("control_rate", get("control_rate"), "Hz")
            self.force_limit = _number("force_limit", get("force_limit"), "N")
            self.state_timeout = _number("state_timeout", get("state_timeout"), "s")
            rail = _number("rail_length", get("rail_length"), "m", allow_zero=True)
            self.rail_length = rail if rail > 0.0 else None
            self.status_period = 1.0 / _number("status_rate", get("status_rate"), "Hz")
            diag_period = _number("diagnostics_period", get("diagnostics_period"), "s")
            self.reset_on_jump = get("reset_on_jump")
            if not isinstance(self.reset_on_jump, bool):
                raise ControllerConfigError(f"reset_on_jump must be true or false, got {self.reset_on_jump!r}")
            self.jump_threshold = _number("jump_threshold", get("jump_threshold"), "m or rad")
            mode = get("mode")
            if mode not in MODES:
                raise ControllerConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
            self.use_sim_time = bool(get("use_sim_time"))
            self.lockstep = self.use_sim_time or mode == "lockstep"
            self.dt = 1.0 / self.control_rate
            try:
                self.plant = PlantParams.from_ros_params(
                    {"plant." + n: get("plant." + n) for n in PlantParams.names()})
            except (ParameterError, TypeError, ValueError) as exc:
                raise ControllerConfigError(str(exc)) from None

            # run-time state
            self.ctrl = None
            self._x = None                 # latest accepted state (6,)
            self._stamp = None             # its builtin_interfaces/Time
            self._t = None                 # its stamp in s
            self._rx = None                # node-clock time (s) it arrived
            self._answered_stamp = None    # stamp (s) of the state last used (realtime)
            self._need_reset = True
            self._grid0 = self._next_eval = -math.inf  # lockstep: control grid origin, next grid time (s)
            self._force = 0.0              # held force, N
            self._stale = False
            self._fault_message = ""
            self._last_status = -math.inf
            self.counts = dict(states=0, rejected=0, commands=0, saturated=0, stale_answers=0, errors=0,
                               resets=0, jumps=0, over_period=0)
            self._eval_max = 0.0          # s, longest controller evaluation since the last diagnostics
            self._last_reject = ""

            self.ctrl = self._build(get("controller"))
            self.add_on_set_parameters_callback(self._on_set_parameters)

            self.pub_force = self.create_publisher(ForceCommand, "force_command", 10)
            self.pub_status = self.create_publisher(ControllerStatus, "controller/status", 10)
            self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
            self.create_subscription(JointState, "joint_states", self._on_state, 10)
            self.create_service(SelectController, "controller/select", self._on_select)
            steady = self._steady = Clock(clock_type=ClockType.STEADY_TIME)
            self._last_status_wall = -math.inf
            if not self.lockstep:
                self.create_timer(self.dt, self._on_control_tick)
            self.create_timer(min(0.05, diag_period), self._on_watch, clock=steady)
            self.create_timer(diag_period, self._publish_diagnostics, clock=steady)
            self._msg_types = (ForceCommand, ControllerStatus, DiagnosticArray, DiagnosticStatus, KeyValue, Time)
            self.get_logger().info(
                f"controller '{self.ctrl.name}' at {self.control_rate:g} Hz, force limit {self.force_limit:g} N, "
                f"{'lockstep' if self.lockstep else 'realtime'}, state timeout {self.state_timeout:g} s")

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
                return registry.make_controller(name, self._controller_params(), self.plant, dt=self.dt,
                                                force_limit=self.force_limit, rail_length=self.rail_length)
            except (ParameterError, ValueError, TypeError, RuntimeError, ImportError) as exc:
                raise ControllerConfigError(f"cannot make controller {name!r}: {exc}") from None

        # ---- switching ------------------------------------------------------------------
        def _on_set_parameters(self, params):
            for p in params:
                if p.name == "controller":
                    try:
                        new = self._build(p.value)
                    except ControllerConfigError as exc:
                        return SetParametersResult(successful=False, reason=str(exc))
                    self._install(new)
                elif p.name in NODE_PARAMS or p.name.startswith("plant."):
                    return SetParametersResult(
                        successful=False,
                        reason=f"{p.name} is read at start-up only; restart the node to change it "
                               "(only 'controller' can change at run time)")
            return SetParametersResult(successful=True)

        def _install(self, new) -> None:
            # reset at the first state after the switch (building it may have taken a while: the state
            # we hold now can be old), so its time base starts with the state it first acts on
            self.ctrl = new
            self._need_reset = True
            self._x = None                 # act on, and reset at, the next state that arrives
            self.get_logger().info(f"switched to controller '{new.name}'")

        def _on_select(self, request, response):
            response.available = list(registry.CONTROLLERS)
            result = self.set_parameters([Parameter("controller", value=request.name)])[0]
            response.success = bool(result.successful)
            response.message = f"selected {request.name}" if result.successful else result.reason
            return response

        # ---- the control path -----------------------------------------------------------
        def _now(self) -> float:
            return self.get_clock().now().nanoseconds * 1e-9

        def _reset_at_current(self) -> None:
            self.counts["resets"] += 1
            self.ctrl.reset(self._t, self._x.copy())
            self._need_reset = False
            self._grid0 = self._next_eval = self._t

        def _on_state(self, msg) -> None:
            try:
                x = state_from_joint_state(msg)
            except ValueError as exc:
                self.counts["rejected"] += 1
                self._last_reject = str(exc)
                self.get_logger().warn(f"rejected joint_states: {exc}", throttle_duration_sec=1.0)
                return
            t = _stamp_seconds(msg.header.stamp)
            if self._t is not None and (t < self._t or t - self._t > self.state_timeout):
                # the time base broke: stamps went backwards (the plant's clock was reset) or skipped
                # more than state_timeout (states were lost, or the plant fell behind and caught up)
                self._need_reset = True
            elif self._x is not None and self.reset_on_jump and 0.0 < t - self._t <= JUMP_MAX_GAP:
                err = jump_error(self._x, x, t - self._t)
                if err > self.jump_threshold:
                    self.counts["jumps"] += 1
                    self._need_reset = True
                    self.get_logger().info(f"state jumped by {err:.3g} (m or rad) at t = {t:.6g} s: "
                                           "controller reset at the new state", throttle_duration_sec=1.0)
            self.counts["states"] += 1
            self._x, self._stamp, self._t, self._rx = x, msg.header.stamp, t, self._now()
            if self.lockstep:
                age = self._now() - t if self.use_sim_time else 0.0
                self._set_stale(age > self.state_timeout, age)
                self._step(msg.header)

        def _on_control_tick(self) -> None:
            if self._x is None:
                return
            age = self._now() - self._rx
            self._set_stale(age > self.state_timeout, age)
            if self._stale or self._t != self._answered_stamp:
                self._step(self._header_of_latest())
            else:
                self._publish_force(self._header_of_latest(), self._force)

        def _header_of_latest(self):
            from std_msgs.msg import Header
            return Header(stamp=self._stamp)

        def _set_stale(self, stale: bool, age: float) -> None:
            if stale and not self._stale:
                self._force = 0.0
                self._fault_message = f"stale joint_states: {age:.3f} s old > state_timeout {self.state_timeout:g} s"
                self.get_logger().error(self._fault_message + "; commanding zero force")
            elif not stale and self._stale:
                self.get_logger().info("fresh joint_states again; controller reset at the current state")
                self._need_reset = True
                self._fault_message = ""
            changed = stale != self._stale
            self._stale = stale
            if changed:
                self._publish_status(force=True)
                self._publish_diagnostics()

        def _step(self, header) -> None:
            """Evaluate (or hold) the force for the latest state and publish it, answering ``header``."""
            if self._stale:
                self._force = 0.0
                self.counts["stale_answers"] += 1
            else:
                if self._need_reset:
                    self._reset_at_current()
                if not self.lockstep:
                    self._evaluate()
                elif self._t >= self._next_eval - 1e-6 * self.dt:
                    # sample and hold on the grid t0 + k dt of state stamps
                    self._evaluate()
                    k = math.floor((self._t - self._grid0) / self.dt + 1e-6) + 1
                    self._next_eval = self._grid0 + k * self.dt
            self._answered_stamp = self._t
            self._publish_force(header, self._force)
            self._maybe_publish_status()

        def _maybe_publish_status(self) -> None:
            t = self._t if self.lockstep else self._now()
            if t - self._last_status >= self.status_period - 1e-9 or t < self._last_status:
                self._publish_status()

        def _evaluate(self) -> None:
            started = time.perf_counter()
            try:
                f = float(self.ctrl(self._t, self._x))
                if not math.isfinite(f):
                    raise FloatingPointError(f"non-finite force {f!r}")
            except Exception as exc:  # a controller must never take the node down
                self.counts["errors"] += 1
                self._fault_message = f"controller {self.ctrl.name} failed: {exc}"
                self.get_logger().error(self._fault_message, throttle_duration_sec=1.0)
                self._force = 0.0
                return
            finally:
                # wall time of the evaluation: longer than the control period means that in realtime
                # the force comes late (nmpc at 200 Hz, for instance); counted, and a warning
                elapsed = time.perf_counter() - started
                self._eval_max = max(self._eval_max, elapsed)
                if elapsed > self.dt:
                    self.counts["over_period"] += 1
            self._force = min(max(f, -self.force_limit), self.force_limit)
            self._fault_message = ""
            if self.ctrl.status().saturated:
                self.counts["saturated"] += 1

        def _publish_force(self, header, force: float) -> None:
            ForceCommand = self._msg_types[0]
            self.pub_force.publish(ForceCommand(header=header, force=float(force)))
            self.counts["commands"] += 1

        # ---- status and diagnostics -----------------------------------------------------
        def phase(self) -> str:
            if self._stale or self._fault_message:
                return "fault"
            if self._x is None:
                return "idle"
            return self.ctrl.status().phase

        def _publish_status(self, force: bool = False) -> None:
            ControllerStatus = self._msg_types[1]
            st = self.ctrl.status()
            energy_error = st.energy_error if math.isfinite(st.energy_error) else 0.0
            msg = ControllerStatus(controller=self.ctrl.name, phase=self.phase(), energy_error=float(energy_error),
                                   force=float(self._force), saturated=bool(st.saturated and not self._stale),
                                   state_stale=bool(self._stale),
                                   message=self._fault_message or ("waiting for joint_states" if self._x is None
                                                                   else st.message))
            msg.header.stamp = self._stamp if (self.lockstep and self._stamp is not None) else \
                self.get_clock().now().to_msg()
            self.pub_status.publish(msg)
            self._last_status = self._t if (self.lockstep and self._t is not None) else self._now()
            self._last_status_wall = self._steady.now().nanoseconds * 1e-9

        def _on_watch(self) -> None:
            """Wall-clock check: in lockstep on sim time, a plant that stopped publishing is a fault."""
            if self._x is None:
                self._publish_idle_status()
                return
            if self.lockstep:
                age = (self._now() - self._t) if self.use_sim_time else self._now() - self._rx
                if age > self.state_timeout:
                    self._set_stale(True, age)
            # realtime staleness is checked by the control timer; while stale, no states arrive to
            # answer in lockstep, so keep the status coming from here
            if self._stale and self._steady.now().nanoseconds * 1e-9 - self._last_status_wall >= 0.5:
                self._publish_status(force=True)

        def _publish_idle_status(self) -> None:
            if self._steady.now().nanoseconds * 1e-9 - self._last_status_wall >= 0.5:
                self._publish_status(force=True)

        def _publish_diagnostics(self) -> None:
            DiagnosticArray, DiagnosticStatus, KeyValue = self._msg_types[2:5]
            st = DiagnosticStatus(name=f"{self.get_name()}: controller", hardware_id="cartpend_control")
            # levels describe the time since the last report; the counters below are totals
            seen = getattr(self, "_reported", dict(rejected=0, errors=0, over_period=0))
            new_rejected = self.counts["rejected"] - seen["rejected"]
            new_errors = self.counts["errors"] - seen["errors"]
            # late forces matter in realtime only: in lockstep the plant waits for them
            new_late = 0 if self.lockstep else self.counts["over_period"] - seen["over_period"]
            self._reported = dict(rejected=self.counts["rejected"], errors=self.counts["errors"],
                                  over_period=self.counts["over_period"])
            eval_max, self._eval_max = self._eval_max, 0.0
            if self._stale or self._fault_message or new_errors:
                st.level = DiagnosticStatus.ERROR
            elif self._x is None or new_rejected or new_late:
                st.level = DiagnosticStatus.WARN
            else:
                st.level = DiagnosticStatus.OK
            if self._fault_message:
                st.message = self._fault_message
            elif new_errors:
                st.message = f"{new_errors} controller error(s) since the last report (zero force)"
            elif self._x is None:
                st.message = "waiting for joint_states"
            elif new_rejected:
                st.message = f"{new_rejected} malformed joint_states rejected since the last report: {self._last_reject}"
            elif new_late:
                st.message = (f"{new_late} evaluation(s) of {self.ctrl.name} took longer than the control period "
                              f"since the last report (longest {eval_max * 1e3:.1f} ms > {self.dt * 1e3:g} ms): "
                              "forces come late; lower control_rate")
            else:
                st.message = f"{self.ctrl.name}: {self.phase()}"
            values = dict(controller=self.ctrl.name, phase=self.phase(),
                          mode="lockstep" if self.lockstep else "realtime",
                          control_rate_hz=f"{self.control_rate:g}", force_limit_n=f"{self.force_limit:g}",
                          state_timeout_s=f"{self.state_timeout:g}", last_force_n=f"{self._force:.6g}",
                          state_stale=str(self._stale).lower(),
                          states_received=self.counts["states"], states_rejected=self.counts["rejected"],
                          commands_sent=self.counts["commands"], saturated_steps=self.counts["saturated"],
                          stale_answers=self.counts["stale_answers"], controller_errors=self.counts["errors"],
                          controller_resets=self.counts["resets"], state_jumps=self.counts["jumps"],
                          evaluation_ms_max=f"{eval_max * 1e3:.3f}",
                          evaluations_over_period=self.counts["over_period"])
            st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            arr = DiagnosticArray(status=[st])
            arr.header.stamp = self.get_clock().now().to_msg()
            self.pub_diag.publish(arr)

    return ControllerNode


_NODE_CLASS = None


def node_class():
    """The ``ControllerNode`` class (imports rclpy on first use)."""
    global _NODE_CLASS
    if _NODE_CLASS is None:
        _NODE_CLASS = _make_node_class()
    return _NODE_CLASS


def __getattr__(name: str):
    if name == "ControllerNode":
        return node_class()
    raise AttributeError(name)


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``controller`` executable: one clear line and exit 2 on invalid parameters."""
    import os

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import ExternalShutdownException

    try:
        rclpy.init(args=args)
    except Exception as exc:  # malformed --ros-args: one line, no traceback
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"controller: error: {first}", file=sys.stderr)
        return 2
    node = None
    code = 0
    try:
        node = node_class()()
        rclpy.spin(node)
    except ControllerConfigError as exc:
        print(f"controller: error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # parameter type errors from rclpy itself, and the like
        name = type(exc).__name__
        if "Parameter" in name:
            print(f"controller: error: {exc}", file=sys.stderr)
            code = 2
        elif node is not None and not rclpy.ok():
            # Ctrl-C / SIGTERM shut the context down while the executor was taking a message: rclpy
            # then raises from inside the executor; that is the shutdown we asked for, not an error
            pass
        else:
            raise
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
