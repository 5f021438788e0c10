"""The one parameter schema (cartpend_sim.schema): every parameter of the plant, the simulator, the controller
node and the controllers is a Param entry; the one validator gives the same answer and the same message
everywhere (start-up, run time, offline command line, controllers); overlay presets load after their base."""
import math
import re

import numpy as np
import pytest

from cartpend_sim.schema import Param, ParameterError, parse_number_list, validate


@pytest.mark.parametrize("spec, value, expected", [
    (Param(1.0, "N", "", low=0.0, low_open=True), 2, 2.0),                  # an integer is a number
    (Param(1.0, "N", "", low=0.0, low_open=True, high=5.0), 5.0, 5.0),      # a closed bound is allowed
    (Param(0, "", "", kind="int", low=0, high=99), 99, 99),
    (Param(0, "", "", kind="int", low=0), 3.0, 3),                          # a whole float is an integer
    (Param(True, "", "", kind="bool"), np.bool_(False), False),
    (Param("a", "", "", kind="str", choices=("a", "b")), "b", "b"),
    (Param("", "", "", kind="str"), "anything", "anything"),
    (Param([""], "", "", kind="str_list"), "one", ["one"]),
])
def test_valid_values_are_converted(spec, value, expected):
    out = spec.check("p", value)
    assert out == expected and type(out) is type(expected)


@pytest.mark.parametrize("spec, value, message", [
    (Param(1.0, "N", "", low=0.0, low_open=True), 0.0, "p must be > 0 N, got 0"),
    (Param(1.0, "N", "", low=0.0, low_open=True, high=5.0), 5.5, "p must be within (0, 5] N, got 5.5"),
    (Param(1.0, "s", "", low=0.0, high=5.0), -1e-9, "p must be within [0, 5] s, got -1e-09"),
    (Param(1.0, "s", "", low=0.0, high=5.0, high_open=True), 5.0, "p must be within [0, 5) s, got 5"),
    (Param(1.0, "kg", "", low=0.0), -1, "p must be >= 0 kg, got -1"),
    (Param(1.0, "Hz", ""), "fast", "p must be a number in Hz, got 'fast' (str)"),
    (Param(1.0, "Hz", ""), True, "p must be a number in Hz, got True (bool)"),
    (Param(1.0, "Hz", ""), math.inf, "p must be finite, got inf"),
    (Param(1.0, "Hz", ""), 10 ** 400, "p must be finite"),
    (Param(0, "", "", kind="int", low=0, high=99), 100, "p must be an integer in 0..99, got 100"),
    (Param(0, "", "", kind="int", low=0), 1.5, "p must be an integer >= 0, got 1.5"),
    (Param(True, "", "", kind="bool"), 1, "p must be true or false, got 1"),
    (Param("a", "", "", kind="str", choices=("a", "b")), "c", "p must be one of a | b, got 'c'"),
    (Param([""], "", "", kind="str_list"), [1], "p must be a list of strings, got [1]"),
])
def test_invalid_values_name_the_parameter_the_rule_and_the_value(spec, value, message):
    with pytest.raises(ParameterError) as info:
        spec.check("p", value)
    assert message in str(info.value)


def test_vectors_lengths_strings_broadcast_and_elements():
    v = Param((0.0,) * 3, "m", "", kind="vector", length=3, low=0.0, high=1.0)
    assert v.check("v", [0, 0.5, 1]).tolist() == [0.0, 0.5, 1.0]
    assert v.check("v", "[0, 0.5, 1]").tolist() == [0.0, 0.5, 1.0]      # what `ros2 param set` sends
    for value, message in [([0, 0], "v must be 3 numbers, each within [0, 1] (m), got 2: [0, 0]"),
                           ([0, math.nan, 0], "v[1] must be finite"),
                           ([0, 2, 0], "v must be within [0, 1] m (each element), got [0, 2, 0]"),
                           ("zero", "got the string 'zero', which is not a list of numbers"),
                           (0.5, "v must be 3 numbers"), ([0, "a", 0], "v[1] must be a number")]:
        with pytest.raises(ParameterError) as info:
            v.check("v", value)
        assert message in str(info.value), (value, str(info.value))
    b = Param((0.0,) * 3, "", "", kind="vector", length=3, broadcast=True)
    assert b.check("b", 0.25).tolist() == [0.25] * 3 and b.check("b", [0.5]).tolist() == [0.5] * 3


def test_entries_refuse_impossible_specifications():
    with pytest.raises(ValueError, match="kind"):
        Param(0.0, "", "", kind="complex")
    with pytest.raises(ValueError, match="length"):
        Param((0.0,), "", "", kind="vector")
    with pytest.raises(ValueError, match="low < high"):
        Param(0.0, "", "", low=1.0, high=1.0)


def test_validate_fills_defaults_derives_them_and_refuses_unknown_names():
    entries = {"k": Param(lambda plant, dt: 2.0 * dt, "1/s", "", low=0.0), "on": Param(True, "", "", kind="bool")}
    out = validate(entries, {"x.on": False, "other.z": 1}, prefix="x.", dt=0.25)
    assert out == {"k": 0.5, "on": False}
    with pytest.raises(ParameterError, match=r"unknown x parameter\(s\) x.kk; valid names: x.k, x.on"):
        validate(entries, {"x.kk": 1.0}, prefix="x.")


def test_parse_number_list():
    assert parse_number_list("[0, 0.5,1 2]") == [0.0, 0.5, 1.0, 2.0]
    with pytest.raises(ValueError):
        parse_number_list("[0, a]")


def test_one_entry_type_for_every_table_and_descriptions_carry_unit_rule_and_start_up_only():
    from cartpend_control import base, registry
    from cartpend_control.controller_config import NODE_PARAMS
    from cartpend_sim.model.params import PLANT_PARAMS
    from cartpend_sim.sim_core import SIM_PARAMS

    assert base.Param is Param
    tables = [PLANT_PARAMS, SIM_PARAMS, NODE_PARAMS]
    tables += [registry.controller_class(n).PARAMS for n in registry.CONTROLLERS]
    for table in tables:
        for name, spec in table.items():
            assert isinstance(spec, Param), name
            text = spec.description()
            assert spec.rule() in text and (spec.unit in text)
            assert ("(start-up only)" in text) == spec.read_only
    assert SIM_PARAMS["physics_rate"].read_only and not SIM_PARAMS["force_limit"].read_only
    assert "open bound" in SIM_PARAMS["force_limit"].description()


def test_the_same_check_offline_in_the_simulator_config_and_in_the_controllers(tmp_path):
    """One validator: a value refused by the schema is refused with the same words by SimConfig, by the
    offline loader's plant and by a controller's parameters."""
    from cartpend_control.controllers.lqr import LQRUpright
    from cartpend_sim.model.params import PLANT_PARAMS, PlantParams
    from cartpend_sim.sim_core import SIM_PARAMS, ConfigError, SimConfig

    with pytest.raises(ConfigError) as a:
        SimConfig(force_limit=0.0)
    with pytest.raises(ParameterError) as b:
        SIM_PARAMS["force_limit"].check("force_limit", 0.0)
    assert str(a.value) == str(b.value) == "force_limit must be > 0 N, got 0"
    with pytest.raises(ParameterError) as c:
        PlantParams(bob_mass=-1.0)
    assert str(c.value) == str(pytest.raises(ParameterError, PLANT_PARAMS["bob_mass"].check, "plant.bob_mass",
                                             -1.0).value)
    with pytest.raises(ParameterError, match=r"lqr_upright.setpoint must be a number in m, got 'a'"):
        LQRUpright(PlantParams(), {"lqr_upright.setpoint": "a"}, dt=0.005, force_limit=40.0)


def test_overlay_preset_loads_after_its_base_and_every_section_names_known_parameters():
    from cartpend_bringup import presets
    from cartpend_control.controller_config import NODE_PARAMS
    from cartpend_sim.model.params import PLANT_PARAMS, load_ros_params
    from cartpend_sim.sim_core import SIM_PARAMS

    assert [p.name for p in presets.preset_files("lab_nmpc")] == ["lab.yaml", "lab_nmpc.yaml"]
    lab, nmpc = presets.load_preset("lab")[1], presets.load_preset("lab_nmpc")[1]
    differs = {k for k in set(lab) | set(nmpc) if lab.get(k) != nmpc.get(k)}
    assert differs == {"controller", "control_rate", "nmpc.latency"}
    overlay = load_ros_params(presets.preset_path("lab_nmpc"), ["controller"])
    assert set(overlay) == differs                      # the overlay holds only what differs
    assert presets.params_file_args(presets.preset_files("lab_nmpc"))[::2] == ["--params-file"] * 2
    for name in presets.available_presets():
        files = presets.preset_files(name)
        shared = {k for f in files for k in load_ros_params(f, missing_ok=True)}
        assert shared <= {"plant." + n for n in PLANT_PARAMS}, (name, shared)   # /** holds only plant.*
        from cartpend_sim.model.params import load_params_files
        sim = set(load_params_files(files, ["simulator"])) - shared
        assert sim <= set(SIM_PARAMS), (name, sim - set(SIM_PARAMS))
        ctl = set(load_params_files(files, ["controller"])) - shared
        own = {k for k in ctl if "." not in k}
        assert own <= set(NODE_PARAMS), (name, own - set(NODE_PARAMS))


def test_an_overlay_chain_that_loops_is_refused(tmp_path):
    from cartpend_bringup.presets import files_of

    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("# cartpend-overlay-on: b.yaml\n/**:\n  ros__parameters: {}\n")
    b.write_text("# cartpend-overlay-on: a.yaml\n/**:\n  ros__parameters: {}\n")
    with pytest.raises(ValueError, match="loops"):
        files_of(a)
    c = tmp_path / "c.yaml"
    c.write_text("# cartpend-overlay-on: lab\n/**/controller:\n  ros__parameters:\n    control_rate: 100.0\n")
    assert [p.name for p in files_of(c)] == ["lab.yaml", "c.yaml"]


@pytest.mark.parametrize("value, words", [
    (0.0, "t must be > 0 s, got 0"), (-2, "t must be > 0 s"), (math.nan, "t must be finite"),
    (math.inf, "t must be finite"), ("1", "t must be a number in s"), (True, "t must be a number in s"),
])
def test_positive_is_the_schema_rule_for_library_arguments(value, words):
    from cartpend_sim.schema import positive

    with pytest.raises(ParameterError, match=re.escape(words)):
        positive("t", value, "s")
    assert positive("t", 3, "s") == 3.0 and isinstance(positive("t", 3, "s"), float)
