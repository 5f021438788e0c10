"""Node-private interfaces are `~/` names: the status topics and the services of both nodes follow the node's
name (``-r __node:=...``) and namespace, and with the default names they are the names of earlier releases
(``/simulator/status``, ``/simulator/reset``, ``/simulator/pause``, ``/simulator/step``,
``/controller/status``, ``/controller/select``), docs/interfaces.md "Names".

In one process (discovery OFF): the nodes are created with ``cli_args`` as ``ros2 run ... --ros-args -r``
would give them, and a probe node reads the graph; a renamed simulator is also called through its new name.
"""
from __future__ import annotations

import pytest

from _support.topic import lab_flat, parameter_overrides

# bounded by work, not time: building the nodes (imports, the numba kernels on a cold cache, the design of
# the controller) took over 120 s at a load of 20 on the 2 cores
pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]

SIM_PRIVATE = {"status": "cartpend_msgs/msg/SimulatorStatus", "reset": "cartpend_msgs/srv/Reset",
               "pause": "std_srvs/srv/SetBool", "step": "cartpend_msgs/srv/Step"}
CTRL_PRIVATE = {"status": "cartpend_msgs/msg/ControllerStatus", "select": "cartpend_msgs/srv/SelectController"}
SHARED = {"/joint_states", "/force_command"}


def _start(ros_context, remap_sim: list[str], remap_ctrl: list[str]):
    """Both nodes, with the remapping rules given (as ``--ros-args -r RULE ...``), and a probe node."""
    from cartpend_control.nodes.controller import ControllerNode
    from cartpend_sim.nodes.simulator import Simulator

    def cli(rules):
        return ["--ros-args", *[a for r in rules for a in ("-r", r)]] if rules else None

    sim = ros_context.adopt(Simulator(context=ros_context.context, cli_args=cli(remap_sim)))
    ctrl = ros_context.adopt(ControllerNode(context=ros_context.context, cli_args=cli(remap_ctrl),
                                          parameter_overrides=parameter_overrides(lab_flat())))
    probe = ros_context.make_node("names_probe")
    return sim, ctrl, probe, ros_context.make_executor(sim, ctrl, probe)


def _graph(probe) -> dict:
    """Every topic and service name of the graph, with its types."""
    return {**dict(probe.get_topic_names_and_types()), **dict(probe.get_service_names_and_types())}


def _expected(sim_fqn: str, ctrl_fqn: str) -> dict:
    out = {f"{sim_fqn}/{k}": v for k, v in SIM_PRIVATE.items()}
    out.update({f"{ctrl_fqn}/{k}": v for k, v in CTRL_PRIVATE.items()})
    return out


@pytest.mark.parametrize("remap_sim, remap_ctrl, sim_fqn, ctrl_fqn, shared_ns", [
    ([], [], "/simulator", "/controller", ""),                                     # defaults: the old names
    (["__node:=cart2"], ["__node:=pilot2"], "/cart2", "/pilot2", ""),              # renamed nodes
    (["__ns:=/rig1"], ["__ns:=/rig1"], "/rig1/simulator", "/rig1/controller", "/rig1"),  # a namespace
])
def test_private_names_follow_the_node(ros_context, remap_sim, remap_ctrl, sim_fqn, ctrl_fqn, shared_ns):
    sim, ctrl, probe, ex = _start(ros_context, remap_sim, remap_ctrl)
    assert sim.get_fully_qualified_name() == sim_fqn and ctrl.get_fully_qualified_name() == ctrl_fqn
    want = _expected(sim_fqn, ctrl_fqn)
    shared = {shared_ns + t for t in SHARED}

    def seen():
        g = _graph(probe)
        return all(g.get(n) == [t] for n, t in want.items()) and shared <= set(g)

    assert ros_context.spin_until(ex, seen, timeout_sec=30.0), \
        f"missing from the graph: {sorted(set(want) - set(_graph(probe)))}"
    g = _graph(probe)
    if sim_fqn != "/simulator":       # the old fixed names are gone with a renamed or namespaced node
        old = {"/simulator/status", "/simulator/reset", "/controller/status", "/controller/select"}
        assert not old & set(g), sorted(old & set(g))


def test_a_renamed_simulator_serves_pause_under_its_new_name(ros_context):
    from std_srvs.srv import SetBool

    from cartpend_msgs.msg import SimulatorStatus

    sim, ctrl, probe, ex = _start(ros_context, ["__node:=cart2"], ["__node:=pilot2"])
    status = []
    probe.create_subscription(SimulatorStatus, "/cart2/status", status.append, 10)
    client = probe.create_client(SetBool, "/cart2/pause")
    assert ros_context.spin_until(ex, client.service_is_ready, timeout_sec=30.0)
    future = client.call_async(SetBool.Request(data=True))
    assert ros_context.spin_until(ex, future.done, timeout_sec=30.0)
    assert future.result().success
    assert ros_context.spin_until(ex, lambda: any(m.paused for m in status), timeout_sec=30.0), \
        "no paused status on /cart2/status"
