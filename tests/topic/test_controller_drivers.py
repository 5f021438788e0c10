"""The controller node against drivers as they are (issue: a realtime loop with a real cart driver).

In one process and lockstep (deterministic; see test_system.py for the fixture): a driver that
publishes positions only, a plant whose commands take effect 10 ms late (the simulator's
``command_delay``) with and without latency compensation, and the ros2_control convention of a
``std_msgs/Float64MultiArray`` effort command.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cartpend_control.metrics import time_to_upright
from test_system import system, upright_error  # noqa: F401 (system: the fixture)

pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]   # lockstep: bounded by work, not time


def test_position_only_driver_at_200_hz_swings_up_and_balances(system):
    """A relay republishes the simulator's states without velocities (an encoder-only driver); the
    controller estimates the rates with its Kalman filter and swings up from hanging at rest."""
    from sensor_msgs.msg import JointState

    s = system("trajopt_swingup", [0.0] * 6, ctrl_remap={"joint_states": "driver/joint_states"})
    relay = s.probe.create_publisher(JointState, "driver/joint_states", 10)

    def strip(msg):
        relay.publish(JointState(header=msg.header, name=list(msg.name), position=list(msg.position),
                                 velocity=[], effort=list(msg.effort)))
    s.probe.create_subscription(JointState, "joint_states", strip, 10)
    s.run_until(7.0)
    t, x, effort = s.arrays()
    assert s.ctrl.counts["estimated"] == s.ctrl.counts["states"] > 1000
    tu = time_to_upright(t, x)
    assert math.isfinite(tu), f"not upright for 2 s; final error {upright_error(x[-1])[0]:.3f} rad"
    assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    assert np.max(np.abs(effort)) <= float(s.flat["force_limit"]) + 1e-12


@pytest.mark.parametrize("compensate", [True, False])
def test_a_known_plant_delay_is_compensated(system, compensate):
    """Commands take effect 15 ms after the state they answer (the simulator's command_delay, 3 control
    periods).  With latency_extra = 15 ms the controller computes each command for the state when it
    acts and swings up; without, the same swing-up is lost."""
    delay = 0.015
    s = system("trajopt_swingup", [0.0] * 6, sim_extra={"command_delay": delay},
               ctrl_extra={"latency_extra": delay if compensate else 0.0})
    s.run_until(6.0)
    t, x, _ = s.arrays()
    tu = time_to_upright(t, x)
    if compensate:
        assert math.isfinite(tu), f"not upright for 2 s; final error {upright_error(x[-1])[0]:.3f} rad"
        assert np.max(np.abs(x[:, 0])) < float(s.flat["rail_length"]) / 2
    else:
        assert math.isinf(tu)


def test_effort_topic_carries_the_force_as_a_float64_multi_array(system):
    """ros2_control's effort controllers take std_msgs/Float64MultiArray: with effort_topic set, each
    force command is also published there, the same value."""
    from std_msgs.msg import Float64MultiArray

    efforts = []
    s = system("lqr_upright", [0.0, np.pi + 0.05, -0.02, 0.0, 0.0, 0.0],
               ctrl_extra={"effort_topic": "effort_controller/commands"})
    s.probe.create_subscription(Float64MultiArray, "effort_controller/commands", efforts.append, 1000)
    s.run_until(0.5)
    assert s.rtc.spin_until(s.executor, lambda: len(efforts) >= len(s.commands) > 50)
    n = len(s.commands)
    assert [list(e.data) for e in efforts[:n]] == [[c.force] for c in s.commands[:n]]
