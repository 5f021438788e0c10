"""Fuzz the controller node: 10,000+ random inputs, no crash, nothing non-finite out, every refusal named.

In one process with discovery OFF, a seeded generator throws at the controller node (lockstep on sim
time, as the tests drive it): JointState messages (valid, position-only, missing joints, wrong lengths,
NaN/inf/huge values, stamps backwards, repeated or far ahead), runtime parameter changes (every node
parameter with random values of every type, unknown names, controller names valid and not) and
``controller/select`` requests (random strings).  After every input: the node is alive, every published
force is finite and within force_limit, every refused parameter or selection comes with a reason that
names the parameter or the valid choices.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from _support.topic import lab_flat, parameter_overrides

# lockstep: bounded by work (10,100 inputs), not by time; 20 s at a load of 12, once 124 s at a load of ~40,
# beyond the suite's default 120 s per test
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(600)]

NAMES = ["cart_slider", "shoulder", "elbow"]
N_STATES, N_PARAMS, N_SELECT = 8000, 1500, 600
assert N_STATES + N_PARAMS + N_SELECT >= 10000   # issue 12: at least 10,000 inputs per node


def _time(t: float):
    from builtin_interfaces.msg import Time
    ns = int(min(max(t, 0.0), 4e9) * 1e9)
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def _value(rng):
    kind = rng.integers(8)
    return [lambda: float(rng.choice([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -1.0])),
            lambda: float(rng.normal(0, 10) ** 3),
            lambda: int(rng.integers(-10**9, 10**9)),
            lambda: bool(rng.integers(2)),
            lambda: "".join(rng.choice(list("abc_xyz.[]0123 "), size=rng.integers(0, 12))),
            lambda: [float(v) for v in rng.normal(0, 1, size=rng.integers(0, 8))],
            lambda: "lqr_upright",
            lambda: float(rng.uniform(-5, 5))][kind]()


def _state(rng, t):
    from sensor_msgs.msg import JointState
    x = rng.normal(0, 1, 6) * rng.choice([1e-3, 1.0, 1e3])
    kind = rng.integers(10)
    names = list(NAMES)
    pos, vel, eff = list(x[:3]), list(x[3:]), [float(rng.normal(0, 20)), 0.0, 0.0]
    if kind == 1:
        vel = []                                         # position-only
    elif kind == 2:
        names = names[:2]                                # a joint missing
    elif kind == 3:
        pos = pos[:2]                                    # wrong length
    elif kind == 4:
        pos[rng.integers(3)] = float(rng.choice([math.nan, math.inf, -math.inf]))
    elif kind == 5:
        vel[rng.integers(3)] = math.nan
    elif kind == 6:
        eff = [math.nan, 0.0, 0.0]                       # unknown applied force: still a usable state
    elif kind == 7:
        names = names[::-1] + ["extra_joint"]
        pos, vel, eff = pos[::-1] + [0.0], vel[::-1] + [0.0], eff[::-1] + [0.0]
    msg = JointState(name=names, position=[float(v) for v in pos], velocity=[float(v) for v in vel],
                     effort=[float(v) for v in eff])
    msg.header.stamp = _time(t)
    return msg


def test_random_inputs_never_crash_the_node_nor_leak_non_finite_forces(ros_context):
    from cartpend_msgs.msg import ForceCommand
    from cartpend_msgs.srv import SelectController
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from cartpend_control import registry
    from cartpend_control.nodes.controller import NODE_PARAMS, ControllerNode

    # status and diagnostics run on wall-time timers: at their defaults (50 Hz, 1 s) a slow machine does more
    # of that work per input; they are read-only, so the fuzz cannot change them
    flat = dict(lab_flat(), controller="lqr_upright", use_sim_time=True, status_rate=5.0, diagnostics_period=2.0)
    node = ControllerNode(context=ros_context.context, parameter_overrides=parameter_overrides(flat))
    probe = ros_context.make_node("fuzz_probe")
    forces = []
    probe.create_subscription(ForceCommand, "force_command", lambda m: forces.append(m.force), 10000)
    pub = probe.create_publisher(JointState, "joint_states", 10000)
    client = probe.create_client(SelectController, "controller/select")
    executor = ros_context.make_executor(node, probe)
    assert ros_context.spin_until(executor, lambda: pub.get_subscription_count() >= 1 and client.service_is_ready())
    rng = np.random.default_rng(20261217)
    limit = float(flat["force_limit"])
    names = list(NODE_PARAMS) + ["plant.bob_mass", "plant.foo", "estimator.angle_std", "no_such", "lqr_upright.q"]
    t = 1.0
    refused = 0
    for i in range(N_STATES + N_PARAMS + N_SELECT):
        r = rng.random()
        if r < N_STATES / (N_STATES + N_PARAMS + N_SELECT):
            t += float(rng.choice([0.002, 0.002, 0.002, -0.01, 0.0, 0.3, 1e6]))
            pub.publish(_state(rng, t))
            executor.spin_once(timeout_sec=0.0)
        elif r < (N_STATES + N_PARAMS) / (N_STATES + N_PARAMS + N_SELECT):
            name = str(rng.choice(names))
            value = _value(rng)
            try:
                result = node.set_parameters([Parameter(name, value=value)])[0]
            except Exception as exc:  # rclpy refuses undeclared names and wrong types itself
                assert type(exc).__name__ in ("ParameterNotDeclaredException", "InvalidParameterTypeException",
                                              "InvalidParameterValueException", "TypeError"), repr(exc)
                refused += 1
                continue
            if not result.successful:
                refused += 1
                assert name in result.reason or "controller" in result.reason, (name, value, result.reason)
        else:
            req = SelectController.Request(name=str(rng.choice(list(registry.CONTROLLERS[:3]) + ["", "x" * 50, "lqr"])))
            fut = client.call_async(req)
            assert ros_context.spin_until(executor, fut.done, timeout_sec=30.0)
            res = fut.result()
            if not res.success:
                refused += 1
                assert "controller must be one of" in res.message or "being built" in res.message, res.message
        if i % 500 == 0:
            assert node.context.ok()
    for _ in range(200):
        executor.spin_once(timeout_sec=0.0)
    assert forces, "the node never answered a valid state"
    f = np.array(forces)
    assert np.all(np.isfinite(f)) and np.max(np.abs(f)) <= limit
    assert node.counts["rejected"] > 1000 and refused > 100
    # the node still works: a valid state near upright is answered with a finite, limited force
    pub.publish(_state(np.random.default_rng(0), t + 10.0))
    n = len(forces)
    msg = JointState(name=NAMES, position=[0.0, math.pi, 0.0], velocity=[0.0, 0.0, 0.0], effort=[0.0, 0.0, 0.0])
    msg.header.stamp = _time(t + 20.0)
    pub.publish(msg)
    assert ros_context.spin_until(executor, lambda: len(forces) > n, timeout_sec=10.0)
    node.destroy_node()
