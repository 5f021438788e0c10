"""Fuzz: random runtime parameters, force commands and service requests thrown at the simulator node.

One process, discovery OFF, lockstep (a probe answers the published states over DDS with random forces,
so the simulation moves between the fuzzed calls).  A seeded numpy generator (reproducible: the failing
operation's index and arguments are in the assertion message) draws more than 10,000 operations:

- runtime parameter changes, most through ``Node.set_parameters`` (the same callbacks as the parameter
  service, without a round trip), some through the parameter service itself: every simulator name, every
  ``plant.*`` name, unknown names, with numbers from ordinary to 1e308, NaN, +-inf, huge integers,
  strings, booleans and lists of any length;
- force commands with NaN, +-inf, huge and ordinary forces and right, stale, future and nonsense stamps;
- ``simulator/reset`` with states of wrong lengths and non-finite or huge values, ``simulator/step`` with
  0, huge and ordinary N, ``simulator/pause``.

Asserted: no exception anywhere (a callback that raised would surface here or in ``spin_once``), nothing
non-finite is ever published on any topic (every publish of the node is checked before it goes out), and
every refusal names the rule (the parameter and a rule word, or the state / steps rule).
"""
from __future__ import annotations

import math

import numpy as np
import pytest


pytestmark = pytest.mark.ros

SEED = 20261217
OPERATIONS = 12_000
RULE_WORDS = ("must", "restart", "read-only", "unknown", "would leave", "beyond", "within", "finite", "number",
              "singular")


def _values(rng):
    """A random parameter value of any type the parameter service can carry."""
    r = rng.random()
    floats = [0.0, -0.0, 1.0, -1.0, 1e308, -1e308, 1e-300, math.nan, math.inf, -math.inf, 0.001, 0.002,
              40.0, 500.0, 1000.0, 3.5e3, 1e5, 2e5, 0.05, 0.1, 5.0, 10.0, 0.5, 1e-12]
    if r < 0.35:
        return float(rng.choice(floats))
    if r < 0.5:
        return float(rng.normal(0.0, 10.0 ** rng.integers(-3, 6)))
    if r < 0.6:
        return int(rng.choice([0, 1, -1, 7, 1000, 2 ** 62, -(2 ** 62), 99, 100]))
    if r < 0.65:
        return bool(rng.integers(2))
    if r < 0.75:
        return str(rng.choice(["[0.0, 0.1, 0, 0, 0, 0]", "[0, 0, 0]", "abc", "", "nan", "lockstep", "realtime",
                               "thread", "timer", "[0, nan, 0, 0, 0, 0]", "1e308", "0.01 0.02 0.03 0.1 0.2 0.3"]))
    n = int(rng.choice([0, 1, 2, 5, 6, 6, 6, 7]))
    return [float(rng.choice(floats)) if rng.random() < 0.3 else float(rng.normal(0, 0.2)) for _ in range(n)]


class _PublishChecker:
    """Wraps every publisher of the node: each message is checked for non-finite floats before it is sent."""

    def __init__(self, sim):
        self.bad, self.count = [], 0
        for pub in (sim._pub_js, sim._pub_tip, sim._pub_clock, sim._pub_diag, sim._pub_status):
            if pub is not None:
                real = pub.publish
                pub.publish = (lambda msg, _real=real, _topic=pub.topic_name, _type=pub.msg_type:
                               self._check(msg, _topic, _real, _type))

    def _floats(self, msg, path=""):
        if isinstance(msg, float):
            yield path, msg
        elif isinstance(msg, (list, tuple)) or type(msg).__name__ == "array":
            for i, v in enumerate(msg):
                yield from self._floats(v, f"{path}[{i}]")
        elif hasattr(msg, "get_fields_and_field_types"):
            for name in msg.get_fields_and_field_types():
                yield from self._floats(getattr(msg, name), f"{path}.{name}")

    def _check(self, msg, topic, real, msg_type):
        self.count += 1
        sent = msg
        if isinstance(msg, bytes):          # published serialised (joint_states): read it back with rclpy
            from rclpy.serialization import deserialize_message
            msg = deserialize_message(msg, msg_type)
        for path, v in self._floats(msg):
            if not math.isfinite(v):
                self.bad.append((topic, path, v))
        if topic == "/diagnostics":
            for status in msg.status:
                for kv in status.values:
                    if kv.value.strip().lower() in ("nan", "inf", "-inf", "+inf"):
                        self.bad.append((topic, f"{status.name}.{kv.key}", kv.value))
        real(sent)


def _names_the_rule(reason: str, name: str) -> bool:
    """The reason names the parameter (a plant change may also be refused for the plant as a whole, e.g. a
    singular mass matrix: then it names the plant.* parameters that fix it) and a rule."""
    key = name[len("plant."):] if name.startswith("plant.") else name
    named = key in reason or (name.startswith("plant.") and "plant." in reason)
    return bool(reason) and named and any(w in reason for w in RULE_WORDS)


def test_fuzzed_parameters_commands_and_services_never_crash_publish_non_finite_or_refuse_silently(ros_context):
    from builtin_interfaces.msg import Time
    from cartpend_msgs.msg import ForceCommand
    from cartpend_msgs.srv import Reset, Step
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    from cartpend_sim.model.params import PlantParams
    from cartpend_sim.nodes.simulator import Simulator
    from cartpend_sim.sim_core import SimConfig
    from _support.ros import spin_until
    from _support.topic import lab_flat

    rtc = ros_context
    lab = {k: v for k, v in lab_flat().items() if k.startswith("plant.")}
    sane = [Parameter(k, value=v) for k, v in lab.items()] + [
        Parameter("force_limit", value=40.0), Parameter("rail_length", value=1.0),
        Parameter("command_timeout", value=60.0), Parameter("end_stops", value=True),
        Parameter("sensor_noise_std", value=0.0), Parameter("command_delay", value=0.0),
        Parameter("initial_state", value=[0.0, 0.3, 0.0, 0.0, 0.0, 0.0])]
    sim = Simulator(context=rtc.context, parameter_overrides=[Parameter("mode", value="lockstep"), *sane])
    rtc._nodes.append(sim)
    checker = _PublishChecker(sim)
    probe = rtc.make_node("fuzz_probe")
    executor = rtc.make_executor(sim, probe)
    rng = np.random.default_rng(SEED)
    answers = probe.create_publisher(ForceCommand, "force_command", 10)
    received = []
    fuzz_answers = [True]

    def answer(msg):
        received.append(msg)
        f = 1.0
        if fuzz_answers[0] and rng.random() < 0.3:   # a NaN answer holds lockstep until the next reset
            f = float(rng.choice([0.0, 5.0, -5.0, 1e308, math.nan, 39.0]))
        answers.publish(ForceCommand(header=msg.header, force=f))
    probe.create_subscription(JointState, "joint_states", answer, 10)
    client = AsyncParameterClient(probe, "simulator")
    assert spin_until(executor, client.services_are_ready, timeout_sec=20.0)

    def restore(i):
        """The sane parameters (atomically, end stops off so that wherever the cart is it is accepted), a
        reset to the initial state, then the end stops on again."""
        result = sim.set_parameters_atomically(sane[:-4] + [Parameter("end_stops", value=False)] + sane[-3:])
        assert result.successful, (i, result.reason)
        sim._on_pause(SetBool.Request(data=False), SetBool.Response())
        assert sim._on_reset(Reset.Request(use_initial_state=True), Reset.Response()).success
        [result] = sim.set_parameters([Parameter("end_stops", value=True)])
        assert result.successful, (i, result.reason)

    names = list(SimConfig.names()) + ["plant." + n for n in PlantParams.names()] + [
        "plant.foo", "bogus", "forse_limit", "use_sim_time_typo"]
    counts = dict(param=0, param_service=0, refused=0, command=0, reset=0, step=0, pause=0)
    refusals = []

    def check_refusal(i, name, result):
        if not result.successful:
            counts["refused"] += 1
            refusals.append(result.reason)
            assert _names_the_rule(result.reason, name), (i, name, result.reason)

    for i in range(OPERATIONS):
        op = rng.random()
        if op < 0.45:
            name = str(rng.choice(names))
            value = _values(rng)
            try:
                param = Parameter(name, value=value)
            except (TypeError, ValueError):          # not a type a ROS parameter can carry (e.g. [])
                continue
            if rng.random() < 0.03:                  # through the parameter service, as `ros2 param set`
                future = client.set_parameters([param])
                assert spin_until(executor, future.done, timeout_sec=20.0), (i, name, value)
                [result] = future.result().results
                counts["param_service"] += 1
            else:
                [result] = sim.set_parameters([param])
                counts["param"] += 1
            check_refusal(i, name, result)
        elif op < 0.75:
            force = float(rng.choice([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 12.5, -80.0,
                                      float(rng.normal(0, 30))]))
            latest = sim.mode.stamp_ns()
            stamp_ns = int(rng.choice([latest, latest, latest - 2_000_000, latest + 2_000_000, 0,
                                       int(rng.integers(0, 2 ** 62)), latest + 1]))
            stamp_ns = min(max(stamp_ns, 0), (2 ** 31 - 1) * 10 ** 9)
            msg = ForceCommand(force=force)
            msg.header.stamp = Time(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)
            sim._on_force_command(msg)
            counts["command"] += 1
        elif op < 0.85:
            n = int(rng.choice([0, 1, 5, 6, 6, 6, 7, 12]))
            pool = [0.0, 0.1, -0.3, math.nan, math.inf, -math.inf, 1e308, 1e200, 0.6, -0.49]
            state = [float(rng.choice(pool)) if rng.random() < 0.2 else float(rng.normal(0, 0.2)) for _ in range(n)]
            request = Reset.Request(use_initial_state=bool(rng.random() < 0.2), state=state)
            response = sim._on_reset(request, Reset.Response())
            counts["reset"] += 1
            if not response.success:
                assert "reset rejected: state" in response.message, (i, state, response.message)
        elif op < 0.93:
            n = int(rng.choice([0, 1, 3, 50, 2001, 100_000, 2 ** 32 - 1]))   # 2000 (the bound) in test_simulator
            response = sim._on_step(Step.Request(steps=n), Step.Response())
            counts["step"] += 1
            assert math.isfinite(response.sim_time)
            if not response.success:
                assert any(w in response.message for w in ("steps must be", "works while paused", "halted")), \
                    (i, n, response.message)
        else:
            sim._on_pause(SetBool.Request(data=bool(rng.random() < 0.5)), SetBool.Response())
            counts["pause"] += 1
        if i % 500 == 499:                           # back to a sane rig now and then, so it keeps moving
            restore(i)
        if i % 3 == 0:                               # let the probe answer, the timers run
            executor.spin_once(timeout_sec=0.0)

    print(f"fuzz: {counts}, {checker.count} messages published and checked, {len(received)} states answered")
    assert sum(v for k, v in counts.items() if k != "refused") >= 10_000, counts
    assert counts["refused"] > 1000 and counts["param_service"] > 100, counts
    assert checker.bad == [], checker.bad[:10]
    assert checker.count > 1000 and len(received) > 100, (checker.count, len(received))
    assert rtc.context.ok()
    # the node is still alive and serving: a sane change is accepted, lockstep still advances
    fuzz_answers[0] = False
    restore(OPERATIONS)
    n = len(received)
    assert spin_until(executor, lambda: len(received) >= n + 20, timeout_sec=20.0)
