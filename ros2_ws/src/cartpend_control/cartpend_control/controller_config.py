"""The controller node's settings: its parameter table and the core's configuration, without ROS.

:data:`NODE_PARAMS` is the one place each of the node's own parameters is defined
(:class:`cartpend_sim.schema.Param`: type, unit, default, bounds, read-only); the node declares them
from it and docs/parameters.md is generated from it.  :class:`CoreConfig` is what
:class:`cartpend_control.controller_core.ControllerCore` needs of them.  Never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

from cartpend_sim.schema import Param

__all__ = ["MODES", "ESTIMATOR_CHOICES", "STATE_QOS", "NODE_PARAMS", "CoreConfig", "ControllerConfigError"]

MODES = ("realtime", "lockstep")
ESTIMATOR_CHOICES = ("auto", "on", "off")
STATE_QOS = ("auto", "best_effort", "reliable")

#: The controller node's own parameters (besides plant.*, estimator.* and the controllers' <name>.*): the
#: one place each is defined (cartpend_sim.schema); docs/parameters.md is generated from it.  Only
#: ``controller`` changes at run time; the rest are read at start-up (declared read-only).
NODE_PARAMS: dict[str, Param] = {
    "controller": Param("lqr_hanging", "", "name of the active controller (see controller/select)", kind="str"),
    "control_rate": Param(200.0, "Hz", "rate at which the controller is evaluated", low=1.0, high=2000.0,
                          read_only=True),
    "force_limit": Param(40.0, "N", "actuator limit: the force command is within +-force_limit", low=1e-6,
                         high=1e7, read_only=True),
    "state_timeout": Param(0.1, "s", "a state older than this gives zero force and phase 'fault'", low=1e-3,
                           high=10.0, read_only=True),
    "rail_length": Param(0.0, "m", "total rail travel centred on q1 = 0, for the controllers; 0 = no limit",
                         low=0.0, high=1e4, read_only=True),
    "mode": Param("realtime", "", "realtime | lockstep (use_sim_time true also selects lockstep)", kind="str",
                  choices=MODES, read_only=True),
    "status_rate": Param(20.0, "Hz", "rate of controller/status messages", low=0.1, high=1000.0, read_only=True),
    "reset_on_jump": Param(True, "", "reset the controller when the state jumps (a plant reset), see "
                           "jump_threshold", kind="bool", read_only=True),
    "jump_threshold": Param(0.05, "m or rad", "a position further than this from its prediction is a jump",
                            low=1e-6, high=100.0, read_only=True),
    "diagnostics_period": Param(1.0, "s", "period of /diagnostics messages, wall time", low=0.01, high=3600.0,
                                read_only=True),
    "latency_compensation": Param(True, "", "compute each command for the time it acts: predict the state "
                                  "over its age plus latency_extra with the nominal model", kind="bool",
                                  read_only=True),
    "latency_extra": Param(0.0, "s", "known delay of the plant beyond the measured state age (actuator, "
                           "driver; the simulator's command_delay)", low=0.0, high=0.1, read_only=True),
    "estimator": Param("auto", "", "auto: Kalman filter when joint_states has no velocities; on: always; "
                       "off: never", kind="str", choices=ESTIMATOR_CHOICES, read_only=True),
    "state_qos": Param("auto", "", "joint_states subscription: auto (best_effort in realtime, reliable in "
                       "lockstep), best_effort or reliable; always keep-last-1", kind="str", choices=STATE_QOS,
                       read_only=True),
    "effort_topic": Param("", "", "if set, also publish the force as std_msgs/Float64MultiArray [force] on "
                          "this topic (ros2_control effort controllers)", kind="str", read_only=True),
    "realtime_priority": Param(0, "", "0: normal scheduling; 1..99: SCHED_FIFO priority of the thread that runs "
                               "the state path (where the OS grants it; threads it starts do not inherit it)",
                               kind="int", low=0, high=99, read_only=True),
    "preload": Param([""], "", "controllers built besides the active one (in realtime after start-up, in the "
                     "background), so that selecting them switches at the next state (building a swing-up "
                     "takes seconds)", kind="str_list", read_only=True),
}


class ControllerConfigError(ValueError):
    """An invalid parameter of the controller node; the message says what is allowed."""


@dataclass(frozen=True)
class CoreConfig:
    """Settings of :class:`ControllerCore` (validated by the node's parameter table)."""

    control_rate: float = 200.0          # Hz
    force_limit: float = 40.0            # N
    state_timeout: float = 0.1           # s
    lockstep: bool = False
    use_sim_time: bool = False
    reset_on_jump: bool = True
    jump_threshold: float = 0.05         # m or rad
    latency_compensation: bool = True
    latency_extra: float = 0.0           # s
    estimator: str = "auto"              # auto | on | off

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate
