"""A typo in a node's own section of a params file (``simulator: ros__parameters: forse_limit: 3``) is refused
at start-up, naming the unknown parameter and the valid ones; the shared ``/**`` section may carry the other
node's settings (``controller``, ``control_rate``) without a complaint from the simulator."""
from __future__ import annotations

import pytest

pytestmark = [pytest.mark.ros]

PRESET = """\
/**:
  ros__parameters:
    controller: lqr_upright
    control_rate: 100.0
    plant:
      gravity: 9.81
simulator:
  ros__parameters:
    mode: lockstep
    forse_limit: 3.0
controller:
  ros__parameters:
    controler: pid_cart
"""


def test_given_names_of_a_node_alone_leave_out_the_shared_section(tmp_path):
    from cartpend_sim.ros_args import given_names

    path = tmp_path / "typo.yaml"
    path.write_text(PRESET)
    argv = ["simulator", "--ros-args", "--params-file", str(path), "-p", "publish_rate:=100.0",
            "-p", "controller:seed:=3"]
    assert sorted(given_names("simulator", argv, shared=False)) == ["forse_limit", "mode", "publish_rate"]
    assert sorted(given_names("simulator", argv)) == ["control_rate", "controller", "forse_limit", "mode",
                                                      "plant.gravity", "publish_rate"]
    assert sorted(given_names("controller", argv, shared=False)) == ["controler", "publish_rate", "seed"]


def test_simulator_refuses_a_typo_in_its_own_section_and_names_the_valid_ones(ros_context):
    from cartpend_sim.model.params import ParameterError
    from cartpend_sim.nodes.simulator import Simulator

    with pytest.raises(ParameterError) as info:
        Simulator(own_names=["mode", "use_sim_time", "forse_limit"], context=ros_context.context,
                  parameter_overrides=_overrides({"mode": "lockstep", "controller": "lqr_upright"}))
    message = str(info.value)
    assert message.startswith("unknown simulator parameter(s) forse_limit; valid names: ")
    assert "force_limit" in message.split("valid names: ")[1] and "\n" not in message
    # the same names without the typo start, with the other node's setting in the overrides (/**)
    sim = Simulator(own_names=["mode", "use_sim_time"], context=ros_context.context,
                    parameter_overrides=_overrides({"mode": "lockstep", "controller": "lqr_upright"}))
    assert sim.core.config.mode == "lockstep"
    sim.stop_pacing()
    sim.destroy_node()


def test_controller_refuses_a_typo_in_its_own_section(ros_context):
    from cartpend_control.nodes.controller import ControllerConfigError, ControllerNode

    with pytest.raises(ControllerConfigError, match=r"^unknown controller parameter\(s\) controler; valid names: "
                                                    r".*\bcontroller\b"):
        ControllerNode(own_names=["controler", "control_rate"], context=ros_context.context,
                     parameter_overrides=_overrides({"controller": "lqr_upright"}))


def _overrides(flat):
    from _support.topic import parameter_overrides

    return parameter_overrides(flat)
