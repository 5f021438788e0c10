"""Typed ROS parameters from the schema, as a ROS user sees them through the parameter services (what
``ros2 param describe / set / list`` call): a type, a range and read-only where they apply; an integer
sent for a double stays a double; each node declares only its own parameters."""
from __future__ import annotations

import pytest

from _support.topic import lab_flat, parameter_overrides

pytestmark = [pytest.mark.ros]


def _client(ros_context, node, name):
    from rclpy.parameter_client import AsyncParameterClient

    probe = ros_context.make_node(f"probe_{name}")
    executor = ros_context.make_executor(node, probe)
    client = AsyncParameterClient(probe, name)
    assert ros_context.spin_until(executor, client.services_are_ready)

    def call(method, *args):
        future = getattr(client, method)(*args)
        assert ros_context.spin_until(executor, future.done, timeout_sec=30.0)
        return future.result()
    return call


def test_simulator_parameters_are_typed_ranged_read_only_and_its_own(ros_context):
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    from cartpend_control.nodes.controller import NODE_PARAMS
    from cartpend_sim.model.params import PLANT_PARAMS
    from cartpend_sim.nodes.simulator import Simulator
    from cartpend_sim.sim_core import SIM_PARAMS

    # the whole lab preset, controller settings included: the simulator declares none of those
    flat = dict(lab_flat(), mode="lockstep", force_limit=40)          # an integer for a double
    sim = Simulator(context=ros_context.context, parameter_overrides=parameter_overrides(flat))
    call = _client(ros_context, sim, "simulator")
    names = set(call("list_parameters", [], 0).result.names)
    expected = set(SIM_PARAMS) | {"plant." + n for n in PLANT_PARAMS}
    assert expected <= names
    assert not names & (set(NODE_PARAMS) - set(SIM_PARAMS)), names & set(NODE_PARAMS)
    assert names - expected <= {"use_sim_time", "start_type_description_service"}
    [fl, pr, x0, seed] = call("describe_parameters", ["force_limit", "physics_rate", "initial_state", "noise_seed"]
                              ).descriptors
    assert fl.type == ParameterType.PARAMETER_DOUBLE and not fl.read_only and not fl.dynamic_typing
    assert (fl.floating_point_range[0].from_value, fl.floating_point_range[0].to_value) == (0.0, 100_000.0)
    assert "N" in fl.description and "open bound" in fl.description
    assert pr.read_only and (pr.floating_point_range[0].from_value, pr.floating_point_range[0].to_value) == \
        (10.0, 100_000.0)
    assert x0.type == ParameterType.PARAMETER_DOUBLE_ARRAY and seed.type == ParameterType.PARAMETER_INTEGER
    assert seed.read_only and seed.integer_range[0].from_value == 0
    assert sim.get_parameter("force_limit").type_ == Parameter.Type.DOUBLE   # 40 became 40.0 at start-up

    # `ros2 param set /simulator force_limit 25` sends an integer: the parameter stays a double
    [r] = call("set_parameters", [Parameter("force_limit", value=25)]).results
    assert r.successful, r.reason
    [v] = call("get_parameters", ["force_limit"]).values
    assert v.type == ParameterType.PARAMETER_DOUBLE and v.double_value == 25.0 == sim.core.config.force_limit
    # out of range: refused with the schema's rule, nothing changes
    [r] = call("set_parameters", [Parameter("force_limit", value=0.0)]).results
    assert not r.successful and r.reason == "force_limit must be > 0 N, got 0"
    [r] = call("set_parameters", [Parameter("force_limit", value=1e6)]).results
    assert not r.successful and "force_limit must be within (0, 100000] N" in r.reason
    assert sim.core.config.force_limit == 25.0 and sim.get_parameter("force_limit").value == 25.0
    # start-up only: read-only; a string for a double: refused naming the rule
    [r] = call("set_parameters", [Parameter("physics_rate", value=2000.0)]).results
    assert not r.successful and "read-only" in r.reason
    [r] = call("set_parameters", [Parameter("rail_length", value="long")]).results
    assert not r.successful and "rail_length must be a number in m" in r.reason
    # a controller parameter is not the simulator's: refused, not silently accepted
    [r] = call("set_parameters", [Parameter("controller", value="foo")]).results
    assert not r.successful and "unknown parameter controller" in r.reason
    # one number for sensor_noise_std stands for all six, stored as the six
    [r] = call("set_parameters", [Parameter("sensor_noise_std", value=0.001)]).results
    assert r.successful, r.reason
    assert list(sim.get_parameter("sensor_noise_std").value) == [0.001] * 6
    sim.stop_pacing()
    sim.destroy_node()


def test_controller_parameters_are_typed_and_its_own(ros_context):
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    from cartpend_control import registry
    from cartpend_control.nodes.controller import ControllerNode
    from cartpend_sim.sim_core import SIM_PARAMS

    flat = dict(lab_flat(), controller="lqr_upright", use_sim_time=True)
    node = ControllerNode(context=ros_context.context, parameter_overrides=parameter_overrides(flat))
    call = _client(ros_context, node, "controller")
    names = set(call("list_parameters", [], 0).result.names)
    assert not names & {"physics_rate", "publish_rate", "command_timeout", "initial_state"}, names
    assert set(SIM_PARAMS) & names == {"mode", "force_limit", "rail_length", "status_rate", "realtime_priority"}
    for ctrl in registry.CONTROLLERS:           # every controller's own parameters, typed
        for pname in registry.controller_class(ctrl).PARAMS:
            assert f"{ctrl}.{pname}" in names
    [cr, q, est] = call("describe_parameters", ["control_rate", "lqr_upright.q", "estimator.angle_std"]).descriptors
    assert cr.type == ParameterType.PARAMETER_DOUBLE and cr.read_only and cr.floating_point_range
    assert q.type == ParameterType.PARAMETER_DOUBLE_ARRAY and not q.read_only
    assert est.read_only and est.floating_point_range[0].from_value == 0.0
    # a gain given as an integer stays a double; an invalid gain is refused naming the rule
    [r] = call("set_parameters", [Parameter("pid_cart.kp", value=30)]).results
    assert r.successful, r.reason
    assert node.get_parameter("pid_cart.kp").type_ == Parameter.Type.DOUBLE
    [r] = call("set_parameters", [Parameter("pid_cart.kp", value=-1.0)]).results
    assert not r.successful and r.reason == "pid_cart.kp must be >= 0 N/m, got -1"
    [r] = call("set_parameters", [Parameter("control_rate", value=100.0)]).results
    assert not r.successful and "read-only" in r.reason
    node.destroy_node()


def test_an_unknown_plant_name_among_the_overrides_is_an_error(ros_context):
    from cartpend_control.nodes.controller import ControllerConfigError, ControllerNode
    from cartpend_sim.model.params import ParameterError
    from cartpend_sim.nodes.simulator import Simulator

    bad = parameter_overrides({"plant.bob_mas": 1.0, "mode": "lockstep"})
    with pytest.raises(ParameterError, match=r"unknown plant parameter\(s\) plant.bob_mas; valid names: plant.cart"):
        Simulator(context=ros_context.context, parameter_overrides=bad)
    with pytest.raises(ControllerConfigError, match=r"unknown plant parameter\(s\) plant.bob_mas"):
        ControllerNode(context=ros_context.context, parameter_overrides=bad)


@pytest.mark.parametrize("max_catchup, periods", [(0.1, 50), (0.02, 10), (0.0001, 1)])
def test_max_catchup_bounds_the_simulated_time_made_up_at_one_tick(ros_context, max_catchup, periods):
    """The parameter added through the schema alone (one SIM_PARAMS entry): realtime mode makes up at most
    max_catchup s of simulated time at one tick, in whole control periods and at least one."""
    from cartpend_sim.nodes.simulator import Simulator
    from cartpend_sim.pacing import RealtimeSchedule

    flat = {k: v for k, v in lab_flat().items() if k.startswith("plant.")}
    flat.update(mode="realtime", physics_rate=1000.0, publish_rate=500.0, max_catchup=max_catchup)
    sim = Simulator(context=ros_context.context, parameter_overrides=parameter_overrides(flat))
    try:
        assert sim.describe_parameter("max_catchup").read_only
        schedule = sim.mode.schedule
        assert schedule.max_catchup == periods * sim.core.config.substeps
        # the schedule it makes: a stall of 1 s owes at most that many steps, whole control periods
        ref = RealtimeSchedule(1000.0, schedule.max_catchup, quantum=schedule.quantum)
        ref.start(0)
        owed = ref.owed(1_000_000_000)
        assert owed == periods * 2 and owed % 2 == 0 and ref.slipped == 1000 - owed
    finally:
        sim.stop_pacing()
        sim.destroy_node()
