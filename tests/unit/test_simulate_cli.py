"""`cartpend simulate` through main(argv), without subprocesses; and the preset files it reads."""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from cartpend_bringup import simulate_cli
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.params import PlantParams

CONFIG = pathlib.Path(__file__).resolve().parents[2] / "ros2_ws" / "src" / "cartpend_bringup" / "config"
FLAGS = ["--params-file", "--preset", "--x0", "--t-final", "--dt-out", "--force", "--controller", "--method",
         "--rtol", "--atol", "--dt", "--csv", "--plot"]


def run(argv, capsys):
    code = simulate_cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def read_csv(path):
    lines = pathlib.Path(path).read_text().splitlines()
    return lines[0], np.array([[float(v) for v in line.split(",")] for line in lines[1:]])


def assert_one_line_error(code, err, *words):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("cartpend simulate: error: ")
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]


def radau(p, x0, t):
    return solve_ivp(lambda _, x: dyn.state_derivative(p, x), (0.0, t[-1]), x0, method="Radau",
                     rtol=1e-10, atol=1e-10, t_eval=t).y.T


def test_help_documents_every_flag_with_units(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    for flag in FLAGS:
        assert flag in out, flag
    for unit in ("s", "N", "m/s", "rad", "Hz"):
        assert f" {unit}" in out or f"{unit}," in out or f"{unit})" in out
    assert "constant:value=F" in out and "csv:PATH" in out


def test_csv_has_the_header_and_one_row_per_multiple_of_dt(tmp_path, capsys):
    out_csv = tmp_path / "run.csv"
    code, out, err = run(["--t-final", "1", "--dt-out", "0.25", "--csv", str(out_csv)], capsys)
    assert code == 0 and err == ""
    header, rows = read_csv(out_csv)
    assert header == "t,q1,q2,q3,q1d,q2d,q3d"
    np.testing.assert_array_equal(rows[:, 0], [0.0, 0.25, 0.5, 0.75, 1.0])
    # defaults: the handout plant and x0, accurate against an independent Radau run
    np.testing.assert_array_equal(rows[0, 1:], [0.0, 0.0, math.pi / 4, 0.0, 0.0, 0.0])
    ref = radau(PlantParams(), rows[0, 1:], rows[:, 0])
    assert np.abs(rows[:, 1:4] - ref[:, :3]).max() < 1e-6 and np.abs(rows[:, 4:] - ref[:, 3:]).max() < 1e-5
    # T not a multiple of DT: rows up to the last multiple
    code, _, _ = run(["--t-final", "1", "--dt-out", "0.3", "--csv", str(out_csv)], capsys)
    _, rows = read_csv(out_csv)
    np.testing.assert_allclose(rows[:, 0], [0.0, 0.3, 0.6, 0.9], rtol=0, atol=1e-15)


def test_csv_to_stdout_and_the_default_row_count(capsys):
    code, out, _ = run(["--t-final", "0.1", "--csv", "-"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert lines[0] == "t,q1,q2,q3,q1d,q2d,q3d" and len(lines) == 1 + 11  # 0, 0.01, ..., 0.1


def test_summary_without_csv(capsys):
    code, out, _ = run(["--t-final", "0.5", "--x0", "0", "0.1", "0", "0", "0", "0"], capsys)
    assert code == 0
    assert "final state at t = 0.5 s" in out and "energy:" in out and "wall time" in out
    assert "DOP853 (default)" in out and "right-hand-side evaluations" in out


def test_preset_and_params_file_override(tmp_path, capsys):
    out_csv = tmp_path / "o.csv"
    params = tmp_path / "p.yaml"
    params.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"plant": {"bob_mass": 5.0},
                                    "initial_state": [0.0, 0.2, -0.3, 0.0, 0.0, 0.0]}},
        "simulator": {"ros__parameters": {"plant": {"joint2_friction": 3.0}}},
    }))
    code, _, err = run(["--preset", "handout_heavy", "--params-file", str(params), "--t-final", "0.5",
                        "--dt-out", "0.1", "--csv", str(out_csv)], capsys)
    assert code == 0, err
    _, rows = read_csv(out_csv)
    np.testing.assert_array_equal(rows[0, 1:], [0.0, 0.2, -0.3, 0.0, 0.0, 0.0])  # file's initial_state
    p = PlantParams(bob_mass=5.0, joint2_friction=3.0)  # the file overrides the preset's m_B = 20
    ref = radau(p, rows[0, 1:], rows[:, 0])
    assert np.abs(rows[:, 1:] - ref).max() < 1e-6
    # --x0 overrides the file's initial state
    run(["--params-file", str(params), "--x0", "0", "0", "0.1", "0", "0", "0", "--t-final", "0.1",
         "--csv", str(out_csv)], capsys)
    _, rows = read_csv(out_csv)
    np.testing.assert_array_equal(rows[0, 1:], [0.0, 0.0, 0.1, 0.0, 0.0, 0.0])


def test_heavy_preset_is_the_second_handout_run(tmp_path, capsys):
    out_csv = tmp_path / "o.csv"
    code, _, _ = run(["--preset", "handout_heavy", "--t-final", "0.5", "--dt-out", "0.1", "--csv", str(out_csv)],
                     capsys)
    assert code == 0
    _, rows = read_csv(out_csv)
    ref = radau(PlantParams(bob_mass=20.0), rows[0, 1:], rows[:, 0])
    assert np.abs(rows[:, 1:] - ref).max() < 1e-6


def test_method_flags(tmp_path, capsys):
    code, out, _ = run(["--t-final", "0.2", "--method", "rk4", "--dt", "0.01"], capsys)
    assert code == 0 and "rk4 dt=0.01 s" in out and "80 right-hand-side evaluations" in out
    code, out, _ = run(["--t-final", "0.2", "--rtol", "1e-12"], capsys)
    assert code == 0 and "DOP853 (default) rtol=1e-12 atol=1e-12" in out
    code, out, _ = run(["--t-final", "0.2", "--method", "RK45"], capsys)
    assert code == 0 and "RK45 rtol=0.001 atol=1e-06" in out


def test_force_spec_and_end_stops_from_the_lab_file(tmp_path, capsys):
    out_csv = tmp_path / "o.csv"
    code, out, err = run(["--params-file", str(CONFIG / "lab.yaml"), "--force", "constant:value=100",
                          "--t-final", "1", "--dt-out", "0.01"], capsys)
    assert code == 0, err
    assert "end stops at +-0.5 m: contact onsets at t = " in out and "none" not in out.split("onsets")[1]
    run(["--params-file", str(CONFIG / "lab.yaml"), "--force", "constant:value=100", "--t-final", "1",
         "--csv", str(out_csv)], capsys)
    _, rows = read_csv(out_csv)
    assert rows[:, 1].max() < 0.5 + 0.01  # the 40 N force limit and the stop at 0.5 m hold the cart


@pytest.mark.parametrize("argv, words", [
    (["--preset", "nope"], ["unknown preset 'nope'", "handout"]),
    (["--force", "ramp:value=1"], ["unknown force kind 'ramp'", "constant:value=F"]),
    (["--force", "sine:amplitude=1"], ["missing omega"]),
    (["--x0", "0", "0", "nan", "0", "0", "0"], ["--x0", "finite"]),
    (["--x0", "0", "0"], ["--x0"]),
    (["--t-final", "-1"], ["--t-final", "> 0"]),
    (["--t-final", "inf"], ["--t-final", "finite"]),
    (["--dt-out", "abc"], ["--dt-out", "number"]),
    (["--method", "euler"], ["unknown integration method 'euler'", "rk4, RK45"]),
    (["--method", "rk4", "--rtol", "1e-6"], ["rtol/atol"]),
    (["--bogus"], ["unrecognized arguments: --bogus"]),
    (["--controller", "no_such_controller"], ["no_such_controller"]),
    (["--force", "constant:value=1", "--controller", "lqr_hanging"], ["exclude each other"]),
    # every numeric flag in range
    (["--rtol", "1e300"], ["--rtol", "(0, 1)"]),
    (["--atol", "1e300"], ["--atol", "(0, 1]"]),
    (["--atol", "-1"], ["--atol", "> 0"]),
    (["--dt", "1e300"], ["--dt 1e+300 s is longer than --t-final"]),
    (["--dt", "0.05", "--t-final", "1"], ["--dt 0.05 s is too long for rk4", "60.01 1/s", "0.0167 s"]),
    (["--x0", "1e300", "0", "0", "0", "0", "0"], ["--x0", "[-1000, 1000]"]),
    (["--x0", "0", "0", "nan", "0", "0", "0"], ["--x0", "finite"]),
    (["--dt-out", "5", "--t-final", "1"], ["--dt-out 5 s is longer than --t-final 1 s"]),
    (["--max-rows", "0"], ["--max-rows", "whole number in [1, 2e+07]"]),
    (["--max-rows", "2.5"], ["--max-rows", "whole number"]),
    (["--max-steps", "inf"], ["--max-steps", "whole number"]),
    # bounded work: refused before integrating, naming the limit and how to raise it
    (["--t-final", "1e300", "--dt-out", "1e299"], ["2.37e+301 integration steps",
                                                   "DOP853 with steps of at most 0.0422 s",
                                                   "--max-steps 2000000", "raise --max-steps"]),
    (["--t-final", "100", "--max-steps", "1000"], ["2.37e+03 integration steps", "--max-steps 1000"]),
    (["--t-final", "1e9", "--dt-out", "1e8", "--method", "RK45"], ["RK45, stable for steps up to about 0.1 s",
                                                                   "--max-steps"]),
    (["--t-final", "100", "--dt", "1e-3", "--max-steps", "1000"], ["1e+05 integration steps", "rk4 steps of --dt"]),
    (["--t-final", "100", "--controller", "lqr_hanging", "--method", "Radau", "--max-steps", "1000"],
     ["2e+04 integration steps", "control period of 0.005 s"]),
    (["--t-final", "10", "--dt-out", "1e-300"], ["1e+301 output rows", "--max-rows 2000000", "raise --max-rows"]),
    (["--t-final", "10", "--dt-out", "1e-5", "--max-rows", "1000"], ["1e+06 output rows", "--max-rows 1000"]),
])
def test_invalid_input_is_one_line_and_exit_2(argv, words, capsys):
    code, _, err = run(argv + ["--t-final", "0.1"] if "--t-final" not in argv else argv, capsys)
    assert_one_line_error(code, err, *words)


@pytest.mark.parametrize("method", ["Radau", "LSODA", "BDF"])
def test_an_adaptive_run_stops_at_its_evaluation_budget(method, capsys):
    """Implicit methods take long steps, so no step bound applies before the run: the right-hand-side
    evaluations are counted (16 per allowed step, plus one per output row) and the run stops there."""
    code, _, err = run(["--method", method, "--t-final", "100", "--dt-out", "1", "--max-steps", "10"], capsys)
    assert_one_line_error(code, err, "stopped after 261 right-hand-side evaluations", "raise --max-steps")


def test_the_evaluation_count_does_not_change_the_result(tmp_path, capsys):
    """The counted 0 N force gives bit for bit the states of simulate() without a force."""
    from cartpend_sim.integrate.simulate import simulate

    out_csv = tmp_path / "run.csv"
    code, _, err = run(["--t-final", "2", "--dt-out", "0.05", "--csv", str(out_csv)], capsys)
    assert code == 0, err
    _, rows = read_csv(out_csv)
    p = PlantParams.from_ros_params(_handout_flat())
    traj = simulate(p, simulate_cli.HANDOUT_X0, 2.0, dt_out=0.05)
    assert np.array_equal(rows[:, 1:], traj.x) and np.array_equal(rows[:, 0], traj.t)


def _handout_flat():
    from cartpend_bringup.presets import load_preset
    return load_preset("handout")[1]


@pytest.mark.parametrize("content, words", [
    ("/**:\n  ros__parameters:\n    plant:\n      bob_mas: 2.0\n", ["unknown plant parameter", "plant.bob_mas"]),
    ("/**:\n  ros__parameters:\n    plant:\n      bob_mass: -1\n", ["plant.bob_mass must be > 0 kg, got -1"]),
    ("/**:\n  ros__parameters:\n    plant:\n      bob_mass: .nan\n", ["plant.bob_mass must be finite"]),
    ("/**:\n  ros__parameters: [1, 2\n", ["not valid YAML"]),
    ("just text\n", ["ros__parameters"]),
    ("/**:\n  ros__parameters:\n    initial_state: [0, 0, 0]\n",
     ["initial_state must be 6 numbers (m, rad, rad, m/s, rad/s, rad/s), got 3"]),
    ("/**:\n  ros__parameters:\n    rail_length: -1.0\n", ["rail_length must be > 0 m, got -1"]),
    ("/**:\n  ros__parameters:\n    force_limit: abc\n", ["force_limit must be a number in N, got 'abc'"]),
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", ["is not a YAML parameter file", "not UTF-8 text"]),
    ("{{{: [\n", ["not valid YAML"]),
])
def test_bad_params_file_is_one_line_and_exit_2(tmp_path, content, words, capsys):
    path = tmp_path / "bad.yaml"
    path.write_bytes(content) if isinstance(content, bytes) else path.write_text(content)
    code, _, err = run(["--params-file", str(path), "--t-final", "0.1"], capsys)
    assert_one_line_error(code, err, *words)


def test_missing_params_file_and_csv_directory(tmp_path, capsys):
    code, _, err = run(["--params-file", str(tmp_path / "none.yaml")], capsys)
    assert_one_line_error(code, err, "none.yaml")
    code, _, err = run(["--t-final", "0.1", "--csv", str(tmp_path / "no" / "dir" / "x.csv")], capsys)
    assert_one_line_error(code, err)


def test_controller_library_missing_is_reported(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cartpend_control.registry", None)  # import fails
    code, _, err = run(["--controller", "lqr_hanging", "--t-final", "0.1"], capsys)
    assert_one_line_error(code, err, "controller lqr_hanging is not available: ")


def test_plot_writes_a_png(tmp_path, capsys):
    png = tmp_path / "states.png"
    code, _, err = run(["--t-final", "1", "--force", "step:value=50,time=0.2", "--plot", str(png)], capsys)
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------
# the preset files (read from the source tree)

def _preset(name):
    """The parameters of a preset file: /** (plant) with the simulator's and the controller's sections."""
    doc = yaml.safe_load((CONFIG / f"{name}.yaml").read_text())
    params = dict(doc["/**"]["ros__parameters"])
    for node in ("/**/simulator", "/**/controller"):
        params.update(doc[node]["ros__parameters"])
    return params


NODE_PARAMS = ("mode", "physics_rate", "publish_rate", "force_limit", "rail_length", "command_timeout",
               "initial_state", "controller", "control_rate", "state_timeout")


@pytest.mark.parametrize("name, bob_mass", [("handout", 2.0), ("handout_heavy", 20.0)])
def test_handout_presets(name, bob_mass):
    params = _preset(name)
    assert PlantParams.from_mapping(params["plant"]) == PlantParams(bob_mass=bob_mass)
    assert params["initial_state"] == [0.0, 0.0, 0.7853981633974483, 0.0, 0.0, 0.0]
    for key in NODE_PARAMS:
        assert key in params, key
    assert params["mode"] in ("realtime", "lockstep")
    assert params["rail_length"] >= 10.0 and params["force_limit"] >= 1000.0


def test_lab_preset_has_the_rig_numbers():
    params = _preset("lab")
    p = PlantParams.from_mapping(params["plant"])
    expected = dict(cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
                    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
                    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
                    joint2_friction=2.0e-4, joint1_stiffness=0.0, joint2_stiffness=0.0)
    for key, value in expected.items():
        assert getattr(p, key) == pytest.approx(value, rel=1e-12), key
    # the justifications hold: slender-rod arms m L^2 / 12, a 15 mm steel sphere 2/5 m r^2
    assert p.link1_inertia == pytest.approx(p.link1_mass * p.link1_length ** 2 / 12)
    assert p.link2_inertia == pytest.approx(p.link2_mass * p.link2_length ** 2 / 12, rel=1e-4)
    radius = (3 * p.bob_mass / (4 * math.pi * 7850.0)) ** (1 / 3)
    assert radius == pytest.approx(0.015, abs=1e-3)
    assert p.bob_inertia == pytest.approx(0.4 * p.bob_mass * 0.015 ** 2)
    assert 0.4 <= p.reach <= 0.8 and 0.5 <= p.cart_mass <= 3.0
    assert params["rail_length"] == 1.0 and params["force_limit"] == 40.0
    assert params["physics_rate"] == 1000.0 and params["publish_rate"] == 500.0
    assert params["command_timeout"] == 0.1 and params["control_rate"] == 200.0
    assert params["state_timeout"] == 0.1
    assert params["initial_state"] == [0.0] * 6
    for key in NODE_PARAMS:
        assert key in params, key
    # ROS 2 is strict about types: every rate, limit and time is a double, the state six doubles
    for key in ("physics_rate", "publish_rate", "force_limit", "rail_length", "command_timeout",
                "control_rate", "state_timeout"):
        assert isinstance(params[key], float), key
    assert all(isinstance(v, float) for v in params["initial_state"])
