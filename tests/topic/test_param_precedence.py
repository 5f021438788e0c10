"""A command-line ``-p name:=value`` overrides the preset's value for that node, as a ROS user expects
of ``ros2 run ... --ros-args --params-file <preset> -p name:=value``.

rcl resolves a node's parameters section by section in the order the sections first appear, and ``-p``
joins the ``/**`` section: with ``/**`` before the ``/**/controller`` section, the preset's
``controller: trajopt_swingup`` silently beat ``-p controller:=...`` (seen: the bench's recovery runs
ran trajopt_swingup instead of the controller asked for).  The presets put ``/**`` last; this test
holds every preset to it, through the real nodes.
"""
from __future__ import annotations

import pytest

from cartpend_bringup.presets import available_presets, preset_path


@pytest.mark.parametrize("preset", sorted(available_presets()))
def test_command_line_overrides_the_preset_sections_of_both_nodes(ros_context, preset):
    from cartpend_control.nodes.controller import ControllerNode
    from cartpend_sim.nodes.simulator import Simulator

    path = str(preset_path(preset))
    files = ["--params-file", str(preset_path("lab")), "--params-file", path] if preset == "lab_nmpc" \
        else ["--params-file", path]
    sim = ros_context.adopt(Simulator(context=ros_context.context, cli_args=[
        "--ros-args", *files, "-p", "mode:=lockstep", "-p", "publish_rate:=125.0", "-p", "plant.gravity:=9.5"]))
    assert sim.get_parameter("mode").value == "lockstep"
    assert sim.get_parameter("publish_rate").value == 125.0
    assert sim.get_parameter("plant.gravity").value == 9.5
    ctrl = ros_context.adopt(ControllerNode(context=ros_context.context, cli_args=[
        "--ros-args", *files, "-p", "controller:=pid_cart", "-p", "control_rate:=100.0",
        "-p", "mode:=lockstep"]))
    assert ctrl.get_parameter("controller").value == "pid_cart" and ctrl.ctrl.name == "pid_cart"
    assert ctrl.get_parameter("control_rate").value == 100.0
