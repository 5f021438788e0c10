"""The simulator's ROS-free core (cartpend_sim.sim_core) and the URDF generator (cartpend_sim.urdf).

References: trajectories are checked against a tight-tolerance scipy solution of the independent
symbolic model in ``reference_model.py`` (never against the core's own output); the end stop against
the static balance F = k d; the URDF against the kinematics of docs/model.md evaluated by chaining the
URDF's own joint transforms.  The scheduling of the modes: test_scheduling.py.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model.params import ParameterError, PlantParams
from cartpend_sim.sim_core import (WATCHDOG_OK, WATCHDOG_TRIPPED, WATCHDOG_WAITING, CommandResult, ConfigError,
                                   SimConfig, SimCore)
from cartpend_sim.urdf import robot_description

from _support import reference_model as ref

# The lab preset (config/lab.yaml): a tabletop rig.
LAB = load_preset("lab")[0]
MS = 1_000_000  # ns


def make(plant=LAB, **cfg) -> SimCore:
    return SimCore(plant, SimConfig(**cfg))


def reference(plant, x0, t_final, force=lambda t: 0.0, breaks=()):
    """x(t_final) by scipy's DOP853 at rtol 1e-12 on the independent symbolic model, the force
    piecewise constant between ``breaks`` (each segment integrated on its own)."""
    x = np.asarray(x0, dtype=float)
    edges = [0.0, *breaks, t_final]
    for a, b in zip(edges[:-1], edges[1:]):
        f = force(0.5 * (a + b))
        sol = solve_ivp(lambda t, y: ref.state_derivative(plant, y, f), (a, b), x, method="DOP853",
                        rtol=1e-12, atol=1e-12)
        assert sol.success
        x = sol.y[:, -1]
    return x


# ------------------------------------------------------------------------------------------------ config
@pytest.mark.parametrize("changes, message", [
    (dict(physics_rate=-1), "physics_rate must be within [10, 100000] Hz, got -1"),
    (dict(physics_rate=float("nan")), "physics_rate must be finite"),
    (dict(physics_rate="fast"), "physics_rate must be a number in Hz"),
    (dict(mode="turbo"), "mode must be one of realtime | lockstep, got 'turbo'"),
    (dict(publish_rate=2000), "publish_rate must be <= physics_rate = 1000 Hz"),
    (dict(publish_rate=300), "physics_rate / publish_rate must be a whole number"),
    (dict(force_limit=0), "force_limit must be > 0 N, got 0"),
    (dict(rail_length=-0.5), "rail_length must be > 0 m"),
    (dict(command_timeout=0.001), "command_timeout must be at least one control period"),
    (dict(initial_state=[0, 0, 0]),
     "initial_state must be 6 numbers (m, rad, rad, m/s, rad/s, rad/s), got 3"),
    (dict(initial_state=[0, 0, float("inf"), 0, 0, 0]), "initial_state[2] must be finite"),
    (dict(initial_state=[0.6, 0, 0, 0, 0, 0]),
     "lies beyond the end stops (end_stops true) at +-rail_length/2 = +-0.5 m"),
    (dict(sensor_noise_std=[0.1, 0.2]), "sensor_noise_std must be a number or 6 numbers"),
    (dict(sensor_noise_std=-0.1), "sensor_noise_std must be within [0, 10] state units (each element)"),
    (dict(noise_seed=-3), "noise_seed must be an integer >= 0"),
    (dict(command_delay=0.0015), "command_delay must be a whole number of physics steps"),
    (dict(command_delay=-0.001), "command_delay must be within [0, 5] s, got -0.001"),
    (dict(end_stops="yes"), "end_stops must be true or false"),
    (dict(realtime_priority=120), "realtime_priority must be an integer in 0..99"),
    # bounds that make physical sense (issue 12, items 1-3): values that overflowed or made timers of 1e12 s
    (dict(command_delay=1e308), "command_delay must be within [0, 5] s, got 1e+308"),
    (dict(status_rate=1e-12), "status_rate must be within [0.1, 1000] Hz, got 1e-12"),
    (dict(diagnostics_rate=1e-300), "diagnostics_rate must be within [0.1, 1000] Hz, got 1e-300"),
    (dict(status_rate=2000.0), "status_rate must be within [0.1, 1000] Hz"),
    (dict(sensor_noise_std=1e308), "sensor_noise_std must be within [0, 10] state units"),
    (dict(physics_rate=1e9, publish_rate=1e9), "physics_rate must be within [10, 100000] Hz, got 1e+09"),
    (dict(physics_rate=10 ** 400), "physics_rate must be finite"),
    (dict(publish_rate=0.5, physics_rate=1000.0), "publish_rate must be within [1, 100000] Hz"),
    (dict(force_limit=1e300), "force_limit must be within (0, 100000] N"),
    (dict(rail_length=1e300), "rail_length must be within (0, 100] m"),
    (dict(command_timeout=1e300), "command_timeout must be within (0, 3600] s"),
    (dict(max_realtime_factor=-1.0), "max_realtime_factor must be within [0, 1000], got -1"),
    (dict(max_realtime_factor=0.001), "max_realtime_factor must be 0 (unpaced) or within [0.01, 1000]"),
    (dict(max_realtime_factor=1e9), "max_realtime_factor must be within [0, 1000], got 1e+09"),
    (dict(initial_state="[0, 1]"),
     "initial_state must be 6 numbers (m, rad, rad, m/s, rad/s, rad/s), got 2: [0.0, 1.0]"),
    (dict(initial_state="zero please"), "initial_state must be 6 numbers (m, rad, rad, m/s, "
                                        "rad/s, rad/s), got the string 'zero please', which is not a list"),
    (dict(initial_state="[0, nan, 0, 0, 0, 0]"), "initial_state[1] must be finite"),
])
def test_invalid_config_says_what_and_what_is_allowed(changes, message):
    with pytest.raises(ConfigError, match=None) as info:
        SimConfig(**changes)
    assert message in str(info.value)
    assert isinstance(info.value, ParameterError)  # one exception family for every start-up error


def test_config_from_mapping_rejects_unknown_names_and_accepts_integers():
    with pytest.raises(ConfigError, match="unknown simulator parameter.*physics_rte"):
        SimConfig.from_mapping({"physics_rte": 1000})
    c = SimConfig.from_mapping({"physics_rate": 1000, "publish_rate": 250, "sensor_noise_std": 0.01,
                                "initial_state": [0, 1, 0, 0, 0, 0], "command_delay": 0.003})
    assert c.substeps == 4 and c.delay_steps == 3
    assert c.sensor_noise_std == (0.01,) * 6 and c.initial_state == (0.0, 1.0, 0.0, 0.0, 0.0, 0.0)


def test_a_parameter_change_is_split_into_plant_and_simulator_changes_naming_unknown_ones():
    from cartpend_sim.config import describe_changes, split_changes

    plant, config = split_changes({"plant.bob_mass": 0.3, "force_limit": 10.0, "use_sim_time": False},
                                  known_elsewhere=lambda name: name == "use_sim_time")
    assert (plant, config) == ({"bob_mass": 0.3}, {"force_limit": 10.0})
    assert describe_changes(plant, config) == "plant.bob_mass=0.3, force_limit=10.0"
    with pytest.raises(ConfigError, match=r"^unknown plant parameter plant.foo; valid names: plant.cart_mass, "):
        split_changes({"plant.foo": 1.0})
    with pytest.raises(ConfigError, match=r"^unknown parameter forse_limit; the simulator's parameters are mode, "):
        split_changes({"forse_limit": 1.0})


def test_a_list_given_as_a_string_is_parsed_as_numbers():
    # `ros2 param set /simulator initial_state "[0.0, 0.1, 0, 0, 0, 0]"` sends a STRING (mixed list)
    c = SimConfig(initial_state="[0.0, 0.1, 0, 0, 0, 0]", sensor_noise_std="0.01 0.02 0.03 0.1 0.2 0.3")
    assert c.initial_state == (0.0, 0.1, 0.0, 0.0, 0.0, 0.0)
    assert c.sensor_noise_std == (0.01, 0.02, 0.03, 0.1, 0.2, 0.3)
    assert SimConfig(sensor_noise_std="[0.5]").sensor_noise_std == (0.5,) * 6


def test_a_cart_resting_in_an_end_stop_blocks_only_changes_that_move_the_stops():
    core = make(rail_length=1.0, initial_state=[0.45, 0, 0, 0, 0, 0], command_timeout=10.0)
    core.apply_command(30.0)
    core.step(2000)                     # 2 s pushing: at rest in the right stop
    q1 = core.state[0]
    assert core.rail_contact and q1 > 0.5
    core.set_params({"bob_mass": 0.2}, {"force_limit": 35.0, "command_timeout": 5.0,
                                        "initial_state": [0, 0.1, 0, 0, 0, 0]})   # none moves a stop
    assert core.config.force_limit == 35.0 and core.plant.bob_mass == 0.2
    with pytest.raises(ConfigError, match=r"rail_length = 0.9 m would leave the cart \(q1 = 0.50\d+ m\) beyond "
                                          r"an end stop at \+-0.45 m"):
        core.set_params(config_changes={"rail_length": 0.9})
    core.set_params(config_changes={"rail_length": 1.0})          # the same value: not a move
    core.set_params(config_changes={"end_stops": False})
    with pytest.raises(ConfigError, match="end_stops = true would leave the cart"):
        core.set_params(config_changes={"end_stops": True})
    core.set_params(config_changes={"rail_length": 2.0, "end_stops": True})   # moved out, then on: fine
    assert core.config.rail_length == 2.0 and core.end_stops is not None


# ------------------------------------------------------------------------------------------------ physics
def test_free_motion_matches_the_independent_model_with_fourth_order_error():
    x0 = [0.05, 0.8, -0.5, 0.2, 0.0, 1.0]
    expected = reference(LAB, x0, 0.5)
    errors = []
    for rate in (1000.0, 2000.0):
        core = make(initial_state=x0, end_stops=False, physics_rate=rate, publish_rate=rate / 2)
        assert core.step(int(rate / 2)) == int(rate / 2)
        assert core.time == pytest.approx(0.5, abs=1e-15)
        errors.append(np.max(np.abs(core.state - expected)))
    assert errors[0] < 1e-7                          # RK4 at h = 1 ms on the lab rig
    assert 16 / 1.5 < errors[0] / errors[1] < 16 * 1.5   # halving h divides the error by 2^4


def test_command_is_clipped_to_the_force_limit_and_applied_as_such():
    x0 = [0.0, 0.3, 0.2, 0.0, 0.0, 0.0]
    core = make(initial_state=x0, end_stops=False, force_limit=5.0, command_timeout=1.0)
    assert core.apply_command(100.0) == CommandResult.ACCEPTED
    core.step(200)
    assert core.applied_force == 5.0 and core.commanded_force == 100.0 and core.saturated
    np.testing.assert_allclose(core.state, reference(LAB, x0, 0.2, lambda t: 5.0), atol=1e-7)
    core.apply_command(-100.0)
    core.step(1)
    assert core.applied_force == -5.0
    core.apply_command(3.0)
    core.step(1)
    assert core.applied_force == 3.0 and not core.saturated
    assert core.counters.saturated_steps == 201


def test_watchdog_zeroes_the_force_after_command_timeout_of_sim_time():
    x0 = [0.0, 0.2, 0.0, 0.0, 0.0, 0.0]
    core = make(initial_state=x0, end_stops=False, command_timeout=0.05)
    assert core.watchdog == WATCHDOG_WAITING
    core.step(10)
    assert core.applied_force == 0.0
    core.apply_command(2.0)                       # at t = 10 ms, holds until 60 ms
    assert core.watchdog == WATCHDOG_OK
    applied = []
    for _ in range(90):
        core.step(1)
        applied.append(core.applied_force)
    assert applied[:50] == [2.0] * 50 and applied[50:] == [0.0] * 40
    assert core.watchdog == WATCHDOG_TRIPPED and core.watchdog_tripped and core.counters.watchdog_trips == 1
    expected = reference(LAB, x0, 0.1, lambda t: 2.0 if 0.01 < t < 0.06 else 0.0, breaks=(0.01, 0.06))
    np.testing.assert_allclose(core.state, expected, atol=1e-8)
    core.apply_command(-1.0)
    core.step(1)
    assert core.watchdog == WATCHDOG_OK and core.applied_force == -1.0


def test_command_delay_holds_back_the_force_by_whole_physics_steps():
    x0 = [0.0, 0.1, 0.0, 0.0, 0.0, 0.0]
    core = make(initial_state=x0, end_stops=False, command_delay=0.004)
    core.apply_command(1.5)
    forces = []
    for _ in range(10):
        core.step(1)
        forces.append(core.applied_force)
    assert forces == [0.0] * 4 + [1.5] * 6
    expected = reference(LAB, x0, 0.01, lambda t: 1.5 if t > 0.004 else 0.0, breaks=(0.004,))
    np.testing.assert_allclose(core.state, expected, atol=1e-9)


def test_non_finite_commands_are_rejected_counted_and_change_nothing():
    core = make()
    core.apply_command(4.0)
    core.step(1)
    for bad in (float("nan"), float("inf"), -float("inf"), "x", None):
        assert core.apply_command(bad) == CommandResult.REJECTED_NONFINITE
    core.step(1)
    assert core.applied_force == 4.0 and core.commanded_force == 4.0
    assert core.counters.rejected_nonfinite == 5 and core.counters.rejected == 5


def test_end_stop_holds_a_pushed_cart_at_the_static_penetration_f_over_k():
    plant = LAB.replace(joint1_friction=0.5, joint2_friction=0.5)   # the arms settle within the run
    force = 20.0
    core = make(plant, initial_state=[0.45, 0, 0, 0, 0, 0], command_timeout=10.0, force_limit=40.0)
    core.apply_command(force)
    core.step(4000)
    stops = EndStops.for_plant(plant, 1.0)
    assert core.rail_contact and core.counters.contact_steps > 0
    k = plant.mass.M * (2 * math.pi * 50.0) ** 2   # the stop stiffness of EndStops.for_plant's docstring
    assert stops.stiffness == pytest.approx(k, rel=1e-12)
    assert core.state[0] - 0.5 == pytest.approx(force / k, rel=1e-6)
    assert abs(core.state[3]) < 1e-9


def test_non_finite_state_halts_keeps_the_last_finite_state_and_reset_recovers():
    bad = [0.0, 0.0, 0.0, 0.0, 1e200, 0.0]   # q2' squared overflows in the first RK4 stage
    core = make(initial_state=bad)
    core.apply_command(1.0)
    assert core.step(5) == 0
    assert core.halted and "non-finite" in core.halt_reason and "reset" in core.halt_reason
    assert np.all(np.isfinite(core.state)) and list(core.state) == bad and core.time == 0.0
    assert core.apply_command(1.0) == CommandResult.HALTED
    assert core.step(3) == 0 and core.counters.halts == 1
    core.reset([0.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    assert not core.halted and core.halt_reason == "" and core.watchdog == WATCHDOG_WAITING
    assert core.step(3) == 3 and np.all(np.isfinite(core.state))


def test_reset_validates_and_keeps_the_clock_running():
    core = make(initial_state=[0.1, 0.2, 0.3, 0, 0, 0])
    core.step(7)
    with pytest.raises(ConfigError, match="must be 6 numbers .*, got 5"):
        core.reset([0.0] * 5)
    with pytest.raises(ConfigError, match=r"state\[1\] must be finite"):
        core.reset([0.0, math.nan, 0, 0, 0, 0])
    with pytest.raises(ConfigError, match="beyond the end stops"):
        core.reset([0.7, 0, 0, 0, 0, 0])
    assert core.steps == 7 and not core.halted
    core.reset(skip_steps=2)
    assert list(core.state) == [0.1, 0.2, 0.3, 0, 0, 0]
    assert core.total_steps == 9 and core.steps == 0 and core.time_ns == 9 * MS


def test_time_is_exact_integer_nanoseconds():
    core = make(physics_rate=1000.0, publish_rate=500.0)
    core.step(12347)
    assert core.time_ns == 12347 * MS
    odd = make(physics_rate=30.0, publish_rate=10.0, command_timeout=1.0)
    odd.step(4)
    assert odd.time_ns == 133_333_333   # round(4 / 30 s)


def test_tip_position_is_the_model_kinematics_of_the_true_state():
    from cartpend_sim.model.kinematics import tip_position
    rng = np.random.default_rng(2)
    for x in rng.uniform(-3, 3, size=(10, 6)) * [0.1, 1, 1, 1, 1, 1]:
        core = make(initial_state=list(x), sensor_noise_std=0.5)
        np.testing.assert_allclose(core.tip_position(), tip_position(LAB, x[:3]), rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------------------------ lockstep
def test_lockstep_accepts_only_the_command_stamped_with_the_latest_state():
    core = make(mode="lockstep", physics_rate=1000, publish_rate=250, command_timeout=0.1)
    assert core.time_ns == 0 and not core.answered
    assert core.apply_command(1.0, stamp_ns=4 * MS) == CommandResult.STALE
    assert not core.ready_to_advance
    assert core.apply_command(1.0, stamp_ns=0) == CommandResult.ACCEPTED
    assert core.ready_to_advance
    assert core.apply_command(2.0, stamp_ns=0) == CommandResult.DUPLICATE
    assert core.advance_period() == 4 and core.time_ns == 4 * MS and not core.answered
    assert core.applied_force == 1.0
    assert core.apply_command(3.0, stamp_ns=0) == CommandResult.DUPLICATE   # late repeat of the last answer
    assert core.apply_command(3.0, stamp_ns=2 * MS) == CommandResult.STALE
    assert core.counters.stale == 2 and core.counters.duplicate == 2 and core.counters.rejected == 2
    core.paused = True
    assert core.apply_command(3.0, stamp_ns=4 * MS) == CommandResult.ACCEPTED
    assert core.answered and not core.ready_to_advance
    core.paused = False
    assert core.ready_to_advance
    core.advance_period()
    core.reset(skip_steps=4)                        # lockstep reset: the reset state gets the next stamp
    assert core.time_ns == 12 * MS and not core.answered
    assert core.apply_command(1.0, stamp_ns=8 * MS) == CommandResult.DUPLICATE   # answer to the replaced state
    assert core.apply_command(1.0, stamp_ns=12 * MS) == CommandResult.ACCEPTED


def test_lockstep_watchdog_trip_free_runs_with_zero_force():
    core = make(mode="lockstep")
    core.apply_command(5.0, stamp_ns=0)
    core.advance_period()
    assert core.applied_force == 5.0
    core.trip_watchdog()
    assert core.watchdog_tripped and core.counters.watchdog_trips == 1
    core.advance_period()
    assert core.applied_force == 0.0 and core.watchdog_tripped
    assert core.apply_command(1.0, stamp_ns=core.time_ns) == CommandResult.ACCEPTED
    assert core.watchdog == WATCHDOG_OK


def test_two_lockstep_runs_with_the_same_inputs_are_bit_identical():
    def run():
        core = make(mode="lockstep", initial_state=[0, 2.5, -1.0, 0.3, 0, 0], sensor_noise_std=[1e-3] * 6,
                    noise_seed=7, command_delay=0.001)
        rng = np.random.default_rng(3)
        out = []
        for _ in range(300):
            core.apply_command(rng.uniform(-60, 60), stamp_ns=core.time_ns)
            core.advance_period()
            out.append(np.concatenate([core.state, core.measure(), [core.applied_force]]))
        return np.array(out)
    a, b = run(), run()
    assert np.array_equal(a, b)
    assert np.any(a[:, -1] == 40.0) and np.any(a[:, -1] == -40.0)   # the runs did saturate


# ------------------------------------------------------------------------------------------------ noise
def test_sensor_noise_has_the_configured_spread_and_leaves_the_true_state_alone():
    std = np.array([1e-3, 2e-3, 3e-3, 1e-2, 2e-2, 3e-2])
    core = make(initial_state=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], sensor_noise_std=list(std), noise_seed=11)
    samples = np.array([core.measure() for _ in range(20000)])
    x = core.state
    assert list(x) == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    np.testing.assert_allclose(samples.std(axis=0), std, rtol=0.03)
    assert np.all(np.abs(samples.mean(axis=0) - x) < 4 * std / math.sqrt(len(samples)))
    again = make(initial_state=list(x), sensor_noise_std=list(std), noise_seed=11)
    assert np.array_equal(again.measure(), samples[0])
    assert list(make(initial_state=list(x)).measure()) == list(x)   # no noise configured


# ------------------------------------------------------------------------------------------------ parameters
def test_parameter_changes_are_atomic_and_take_effect_between_steps():
    x0 = [0.0, 0.5, 0.0, 0.0, 0.0, 0.0]
    core = make(initial_state=x0, end_stops=False)
    core.step(100)
    before_plant, before_config = core.plant, core.config
    with pytest.raises(ParameterError, match="plant.bob_mass must be > 0 kg"):
        core.set_params({"bob_mass": -1.0, "link1_length": 0.5})
    with pytest.raises(ConfigError, match="restart the simulator"):
        core.set_params(config_changes={"physics_rate": 2000.0})
    with pytest.raises(ConfigError, match="force_limit must be > 0 N"):
        core.set_params({"bob_mass": 0.3}, {"force_limit": -2.0})
    assert core.plant is before_plant and core.config is before_config
    mid = core.state
    core.set_params({"bob_mass": 0.3}, {"force_limit": 10.0})
    assert core.plant.bob_mass == 0.3 and core.config.force_limit == 10.0
    core.step(100)
    np.testing.assert_allclose(core.state, reference(LAB.replace(bob_mass=0.3), mid, 0.1), atol=1e-8)


# ------------------------------------------------------------------------------------------------ real time
def test_realtime_scheduler_is_thread_or_timer_and_start_up_only():
    assert SimConfig().realtime_scheduler == "thread"
    assert SimConfig(realtime_scheduler="timer").realtime_scheduler == "timer"
    with pytest.raises(ConfigError, match="realtime_scheduler must be one of thread | timer, got 'fifo'"):
        SimConfig(realtime_scheduler="fifo")
    core = SimCore(LAB, SimConfig())
    with pytest.raises(ConfigError, match="realtime_scheduler is read at start-up only; restart"):
        core.set_params(config_changes={"realtime_scheduler": "timer"})


# ------------------------------------------------------------------------------------------------ URDF
def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _urdf_fk(root, q):
    """Origin of the bob link in world, by chaining the URDF's joints (prismatic/continuous/fixed)."""
    joints = {j.find("child").get("link"): j for j in root.iter("joint")}
    qmap = {"cart_slider": q[0], "shoulder": q[1], "elbow": q[2]}
    chain, link = [], "bob"
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    assert link == "world"
    R, p = np.eye(3), np.zeros(3)
    for j in reversed(chain):
        origin = j.find("origin")
        assert origin.get("rpy") == "0 0 0"
        p = p + R @ np.array([float(v) for v in origin.get("xyz").split()])
        axis = np.array([float(v) for v in (j.find("axis").get("xyz") if j.find("axis") is not None
                                             else "0 0 0").split()])
        if j.get("type") == "prismatic":
            p = p + R @ (axis * qmap[j.get("name")])
        elif j.get("type") == "continuous":
            assert list(axis) == [0, 0, 1]
            R = R @ _rot_z(qmap[j.get("name")])
    return p


def test_urdf_carries_the_plant_parameters_and_reproduces_the_tip_position():
    root = ET.fromstring(robot_description(LAB, rail_length=0.8, force_limit=40.0))
    links = {ln.get("name"): ln for ln in root.iter("link")}
    assert set(links) == {"world", "rail", "cart", "link1", "link2", "bob"}
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert joints["cart_slider"].get("type") == "prismatic"
    assert joints["shoulder"].get("type") == joints["elbow"].get("type") == "continuous"
    limit = joints["cart_slider"].find("limit")
    assert float(limit.get("lower")) == -0.4 and float(limit.get("upper")) == 0.4
    assert float(limit.get("effort")) == 40.0

    def inertial(name):
        el = links[name].find("inertial")
        return (float(el.find("mass").get("value")), float(el.find("inertia").get("izz")),
                [float(v) for v in el.find("origin").get("xyz").split()])
    assert inertial("cart")[0] == LAB.cart_mass
    assert inertial("link1") == (LAB.link1_mass, LAB.link1_inertia, [0.0, -LAB.link1_com, 0.0])
    assert inertial("link2") == (LAB.link2_mass, LAB.link2_inertia, [0.0, -LAB.link2_com, 0.0])
    assert inertial("bob")[:2] == (LAB.bob_mass, LAB.bob_inertia)
    assert float(joints["elbow"].find("origin").get("xyz").split()[1]) == -LAB.link1_length
    assert float(joints["bob_mount"].find("origin").get("xyz").split()[1]) == -LAB.link2_length

    rng = np.random.default_rng(5)
    L1, L2 = LAB.link1_length, LAB.link2_length
    for q in rng.uniform([-0.4, -4, -4], [0.4, 4, 4], size=(20, 3)):
        expected = [q[0] + L1 * math.sin(q[1]) + L2 * math.sin(q[1] + q[2]),     # docs/model.md r_B
                    -(L1 * math.cos(q[1]) + L2 * math.cos(q[1] + q[2])), 0.0]
        np.testing.assert_allclose(_urdf_fk(root, q), expected, atol=1e-12)


def test_urdf_of_the_handout_plant_has_massless_arms():
    root = ET.fromstring(robot_description(PlantParams(), rail_length=4.0))
    masses = {ln.get("name"): float(ln.find("inertial/mass").get("value"))
              for ln in root.iter("link") if ln.find("inertial") is not None}
    assert masses == {"cart": 200.0, "link1": 0.0, "link2": 0.0, "bob": 2.0}
    with pytest.raises(ValueError, match="rail_length must be > 0 m"):
        robot_description(PlantParams(), rail_length=0.0)


def test_the_packaged_urdf_is_the_lab_preset_generated():
    from pathlib import Path

    from cartpend_sim.model.params import load_ros_params
    src = Path(__file__).resolve().parents[2] / "ros2_ws" / "src"
    flat = load_ros_params(src / "cartpend_bringup" / "config" / "lab.yaml", ["simulator"])
    expected = robot_description(PlantParams.from_ros_params(flat), flat["rail_length"], flat["force_limit"])
    shipped = (src / "cartpend_sim" / "urdf" / "cartpend_lab.urdf").read_text()
    assert shipped == expected, ("urdf/cartpend_lab.urdf is out of date: regenerate it with python -m "
                                 "cartpend_sim.urdf --params-file .../lab.yaml -o .../cartpend_lab.urdf")
    assert PlantParams.from_ros_params(flat) == LAB


# ------------------------------------------------------------------------------------------------ lost commands
def test_realtime_missed_answers_are_counted_from_gaps_in_the_answered_stamps():
    core = make(mode="realtime", physics_rate=1000.0, publish_rate=500.0, command_timeout=1.0)
    period = 2 * MS
    dropped, answered = 0, 0
    for k in range(1, 400):           # a controller at 200 Hz answers the latest state: gaps of 2, 3, 2, 3 ...
        core.step(2)
        if k % 5 not in (0, 2):
            continue
        answered += 1
        if answered % 10 == 0 and answered > 20:
            dropped += 1              # this answer is lost on the way
            continue
        assert core.apply_command(1.0, k * period) == CommandResult.ACCEPTED
    assert dropped > 10 and core.counters.missed == dropped
    assert core.counters.out_of_order == core.counters.off_grid == 0
    core.apply_command(1.0, (k - 7) * period)           # an older state than one answered: out of order
    core.apply_command(1.0, k * period + 1)             # no state has this stamp
    core.apply_command(1.0, (k + 5) * period)           # a state not published yet
    assert core.counters.out_of_order == 1 and core.counters.off_grid == 2
    assert core.counters.accepted == answered - dropped + 3   # realtime still accepts whatever the stamp


def test_lockstep_states_advanced_without_their_answer_are_missed():
    core = make(mode="lockstep", command_timeout=1.0)
    core.apply_command(1.0, core.time_ns)
    core.advance_period()
    assert core.counters.missed == 0
    core.trip_watchdog()                     # the node's wall watchdog: free-run three periods unanswered
    for _ in range(3):
        core.advance_period()
    assert core.counters.missed == 3
    core.advance_period(expect_answer=False)  # simulator/step while paused: nobody was expected to answer
    assert core.counters.missed == 3


def test_a_gravity_beyond_100_g_is_refused_naming_the_rule():
    """A runtime plant.gravity of 1e308 was accepted; every state then became non-finite (soak run)."""
    from cartpend_sim.model.params import PlantParams
    from cartpend_sim.sim_core import ConfigError, check_plant_for_simulation

    check_plant_for_simulation(PlantParams(gravity=1000.0))
    with pytest.raises(ConfigError, match=r"plant.gravity must be within \[0, 1000\] m/s\^2"):
        check_plant_for_simulation(PlantParams(gravity=1e308))
