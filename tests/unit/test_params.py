"""Plant parameters: handout defaults, validation with clear messages, ROS 2 parameter files.

The positive-definiteness rule is checked against the independent symbolic mass matrix of
``reference_model`` (docs/model.md, "When is H positive definite").
"""
from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest

from cartpend_sim.model.params import ParameterError, PlantParams, load_ros_params

from _support import reference_model as ref

# The handout's reference run (docs/model.md): m_C = 200 kg, m_B = 2 kg, L1 = L2 = 1 m, Gz = 1 kg m^2,
# G = 10 m/s^2, beta_C = 0, beta_A = beta_B = 10, k_A = k_B = 0; massless arms.
HANDOUT = dict(cart_mass=200.0, bob_mass=2.0, link1_length=1.0, link2_length=1.0, bob_inertia=1.0,
               gravity=10.0, cart_friction=0.0, joint1_friction=10.0, joint2_friction=10.0,
               joint1_stiffness=0.0, joint2_stiffness=0.0, link1_mass=0.0, link1_com=0.0,
               link1_inertia=0.0, link2_mass=0.0, link2_com=0.0, link2_inertia=0.0)


def test_defaults_are_the_handout_run():
    p = PlantParams()
    assert {n: getattr(p, n) for n in PlantParams.names()} == HANDOUT
    assert p.massless_arms
    assert p.reach == 2.0


def test_names_are_the_design_names():
    assert set(PlantParams.names()) == set(HANDOUT)
    flat = PlantParams().to_ros_params()
    assert set(flat) == {"plant." + n for n in HANDOUT}


def test_values_are_stored_as_float_and_immutable():
    p = PlantParams(cart_mass=3, bob_mass=1)
    assert type(p.cart_mass) is float and p.cart_mass == 3.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.bob_mass = 5.0  # type: ignore[misc]


@pytest.mark.parametrize("name", ["cart_mass", "bob_mass", "link1_length", "link2_length"])
@pytest.mark.parametrize("value", [0.0, -1.0, -1e-9])
def test_non_positive_mass_or_length_is_rejected(name, value):
    with pytest.raises(ParameterError) as err:
        PlantParams(**{name: value})
    msg = str(err.value)
    assert f"plant.{name}" in msg and "> 0" in msg and msg.endswith(f"got {value:g}")


NONNEG = ["bob_inertia", "gravity", "cart_friction", "joint1_friction", "joint2_friction",
          "joint1_stiffness", "joint2_stiffness", "link1_mass", "link1_inertia", "link2_mass",
          "link2_inertia", "link1_com", "link2_com"]


@pytest.mark.parametrize("name", NONNEG)
def test_negative_friction_stiffness_inertia_mass_is_rejected(name):
    with pytest.raises(ParameterError) as err:
        PlantParams(**{name: -0.5})
    msg = str(err.value)
    assert f"plant.{name}" in msg and ">= 0" in msg and "-0.5" in msg


@pytest.mark.parametrize("name", ["cart_mass", "bob_inertia", "joint1_friction", "link2_com"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_is_rejected(name, value):
    with pytest.raises(ParameterError) as err:
        PlantParams(**{name: value})
    msg = str(err.value)
    assert f"plant.{name}" in msg and "finite" in msg and repr(value) in msg


@pytest.mark.parametrize("value", [True, False, "2.0", None, [1.0], 1 + 0j])
def test_non_numbers_are_rejected(value):
    with pytest.raises(ParameterError) as err:
        PlantParams(bob_mass=value)
    msg = str(err.value)
    assert "plant.bob_mass" in msg and "number" in msg and repr(value) in msg


@pytest.mark.parametrize("value", [np.float64(2.5), np.float32(2.5), np.int64(2), np.int32(2)])
def test_numpy_scalars_are_numbers(value):
    # a parameter sweep over a numpy array hands numpy scalars: they are numbers, and stored as float
    p = PlantParams(bob_mass=value)
    assert type(p.bob_mass) is float and p.bob_mass == float(value)


@pytest.mark.parametrize("i", [1, 2])
def test_centre_of_mass_must_lie_on_the_arm(i):
    L = 0.8
    ok = PlantParams(**{f"link{i}_length": L, f"link{i}_mass": 0.1, f"link{i}_com": L})
    assert getattr(ok, f"link{i}_com") == L  # the closed interval [0, L] is allowed
    with pytest.raises(ParameterError) as err:
        PlantParams(**{f"link{i}_length": L, f"link{i}_mass": 0.1, f"link{i}_com": 0.9})
    msg = str(err.value)
    assert f"plant.link{i}_com" in msg and f"link{i}_length" in msg and "0.9" in msg
    with pytest.raises(ParameterError, match=rf"plant\.link{i}_com must be >= 0"):
        PlantParams(**{f"link{i}_mass": 0.1, f"link{i}_com": -0.1})


def test_point_bob_on_massless_arms_is_rejected_as_singular():
    with pytest.raises(ParameterError) as err:
        PlantParams(bob_inertia=0.0)
    msg = str(err.value)
    assert "singular" in msg and "plant.bob_inertia" in msg and "got 0" in msg
    # ... and the reference H really is singular there, at q3 = 0 and q3 = pi, and only there
    p = _Attrs(HANDOUT, bob_inertia=0.0)
    for q3, singular in ((0.0, True), (np.pi, True), (0.5, False), (-2.0, False)):
        eig = np.linalg.eigvalsh(ref.mass_matrix(p, [0.3, 0.7, q3]))
        assert (eig[0] < 1e-12 * eig[-1]) == singular


class _Attrs:
    """A bare parameter holder (no validation) for the reference model."""

    def __init__(self, base, **kw):
        self.__dict__.update(base)
        self.__dict__.update(kw)


# Gz = 0 with some arm mass distribution: PD iff the reference H is non-singular at q3 in {0, pi}.
ARM_CASES = [
    dict(),                                                 # point bob, massless arms: singular
    dict(link2_inertia=0.05),                               # arm 2 has rotational inertia
    dict(link1_inertia=0.05),                               # arm 1 has rotational inertia
    dict(link1_mass=0.5, link1_com=0.4),                    # arm 1 mass off the shoulder
    dict(link1_mass=0.5, link1_com=1.0),                    # a point mass at the elbow (on arm 1)
    dict(link2_mass=0.5, link2_com=0.0),                    # a point mass at the elbow (on arm 2)
    dict(link2_mass=0.5, link2_com=0.3),                    # arm 2 mass between A and B
    dict(link1_mass=0.5, link1_com=0.0),                    # mass only at the shoulder: singular
    dict(link2_mass=0.5, link2_com=1.0),                    # mass only at the bob: singular
    dict(link1_mass=0.5, link1_com=0.0, link2_mass=0.5, link2_com=1.0),  # both: singular
]


@pytest.mark.parametrize("arms", ARM_CASES, ids=[str(sorted(a)) or "none" for a in ARM_CASES])
def test_positive_definiteness_rule_matches_the_reference_mass_matrix(arms):
    kw = dict(bob_inertia=0.0, **arms)
    attrs = _Attrs(HANDOUT, **kw)
    rng = np.random.default_rng(7)
    min_rel_eig = np.inf
    for q3 in (0.0, np.pi):
        for q2 in rng.uniform(-np.pi, np.pi, 4):
            eig = np.linalg.eigvalsh(ref.mass_matrix(attrs, [0.0, q2, q3]))
            min_rel_eig = min(min_rel_eig, eig[0] / eig[-1])
    singular = min_rel_eig < 1e-12
    if singular:
        with pytest.raises(ParameterError, match="singular"):
            PlantParams(**kw)
    else:
        p = PlantParams(**kw)
        q = np.column_stack([rng.normal(size=50), rng.uniform(-4, 4, 50), rng.uniform(-4, 4, 50)])
        q[:10, 2] = 0.0
        q[10:20, 2] = np.pi
        eig = np.linalg.eigvalsh(ref.mass_matrix(p, q))
        assert np.all(eig[..., 0] > 1e-9 * eig[..., -1])


def test_zero_bob_inertia_with_arm_inertia_gives_positive_definite_H():
    from cartpend_sim.model import dynamics as dyn

    p = PlantParams(bob_inertia=0.0, link2_mass=0.3, link2_com=0.5, link2_inertia=0.02)
    q = np.array([[0.1, a, b] for a in np.linspace(-np.pi, np.pi, 9) for b in (0.0, np.pi, -np.pi, 1.0)])
    eig = np.linalg.eigvalsh(dyn.mass_matrix(p, q))
    assert np.all(eig > 0)
    assert np.min(eig) > 1e-4  # margin from the arm inertia, not round-off


def test_lumped_mass_properties_read_from_the_reference_mass_matrix():
    p = PlantParams(cart_mass=3.0, bob_mass=0.7, link1_length=0.8, link2_length=0.5, bob_inertia=0.01,
                    link1_mass=0.6, link1_com=0.3, link1_inertia=0.04, link2_mass=0.4, link2_com=0.35,
                    link2_inertia=0.01)
    m = p.mass
    H = lambda q2, q3: ref.mass_matrix(p, [0.0, q2, q3])  # noqa: E731
    assert m.M == pytest.approx(H(0.3, 0.2)[0, 0], rel=1e-14)
    assert m.P2 == pytest.approx(H(0.4, -0.4)[0, 2], rel=1e-14)           # c23 = 1
    assert m.P1 == pytest.approx(H(0.0, np.pi / 2)[0, 1], rel=1e-14)      # c2 = 1, c23 = 0
    assert m.J2 == pytest.approx(H(0.5, 0.1)[2, 2], rel=1e-14)
    assert m.X == pytest.approx(H(0.5, 0.0)[1, 2] - H(0.5, np.pi / 2)[1, 2], rel=1e-13)
    assert m.J1 == pytest.approx(H(0.5, np.pi / 2)[1, 1] - m.J2, rel=1e-13)


def test_unknown_keys_and_typos_are_rejected():
    with pytest.raises(ParameterError) as err:
        PlantParams.from_ros_params({"plant.bobmass": 2.0})
    assert "plant.bobmass" in str(err.value) and "unknown" in str(err.value)
    assert "plant.bob_mass" in str(err.value)  # the valid names are listed
    with pytest.raises(ParameterError, match="bobmass"):
        PlantParams().replace(bobmass=3.0)
    with pytest.raises(ParameterError, match="cart_masss"):
        PlantParams.from_mapping({"cart_masss": 1.0})
    # keys of other namespaces are not plant parameters and are left to their owners
    p = PlantParams.from_ros_params({"plant.bob_mass": 20, "physics_rate": 1000.0})
    assert p.bob_mass == 20.0


def test_ros_params_round_trip_and_replace_validates():
    p = PlantParams(bob_mass=20.0, link1_length=0.7, link2_mass=0.2, link2_com=0.4)
    assert PlantParams.from_ros_params(p.to_ros_params()) == p
    assert p.replace(cart_mass=5.0).cart_mass == 5.0
    with pytest.raises(ParameterError, match=r"plant\.cart_mass must be > 0"):
        p.replace(cart_mass=-5.0)


# ---- ROS 2 parameter files -------------------------------------------------------------------------
def _write(tmp_path, text, name="params.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_all_nodes_section_then_node_section_overrides(tmp_path):
    path = _write(tmp_path, """\
        /**:
          ros__parameters:
            plant:
              cart_mass: 5.0
              bob_mass: 1.0
            plant.link1_length: 0.5
            physics_rate: 1000.0
        /simulator:
          ros__parameters:
            plant:
              bob_mass: 3.0
            physics_rate: 500.0
        controller:
          ros__parameters:
            plant.bob_mass: 4.0
        """)
    base = load_ros_params(path)
    assert base == {"plant.cart_mass": 5.0, "plant.bob_mass": 1.0, "plant.link1_length": 0.5,
                    "physics_rate": 1000.0}
    sim = load_ros_params(path, ["simulator"])
    assert sim["plant.bob_mass"] == 3.0 and sim["physics_rate"] == 500.0
    assert sim["plant.cart_mass"] == 5.0 and sim["plant.link1_length"] == 0.5
    assert load_ros_params(path, ["/controller"])["plant.bob_mass"] == 4.0
    # later names override earlier ones
    assert load_ros_params(path, ["simulator", "controller"])["plant.bob_mass"] == 4.0
    p = PlantParams.from_file(path, ["simulator"])
    assert (p.cart_mass, p.bob_mass, p.link1_length) == (5.0, 3.0, 0.5)
    assert p.link2_length == HANDOUT["link2_length"]  # missing names keep the handout defaults


def test_deeply_nested_keys_become_dotted_names(tmp_path):
    path = _write(tmp_path, """\
        /**:
          ros__parameters:
            a:
              b:
                c: 1
              b.d: 2
        """)
    assert load_ros_params(path) == {"a.b.c": 1, "a.b.d": 2}


def test_node_only_file_and_missing_section(tmp_path):
    path = _write(tmp_path, """\
        simulator:
          ros__parameters:
            plant.bob_mass: 7.0
        """)
    assert load_ros_params(path, ["simulator"]) == {"plant.bob_mass": 7.0}
    with pytest.raises(ParameterError, match="no section"):
        load_ros_params(path, ["controller"])


def test_typo_in_file_is_an_error(tmp_path):
    path = _write(tmp_path, """\
        /**:
          ros__parameters:
            plant:
              bobmass: 2.0
        """)
    with pytest.raises(ParameterError, match=r"plant\.bobmass"):
        PlantParams.from_file(path)


def test_invalid_value_in_file_names_the_parameter(tmp_path):
    path = _write(tmp_path, """\
        /**:
          ros__parameters:
            plant:
              bob_mass: -1
        """)
    with pytest.raises(ParameterError, match=r"plant\.bob_mass must be > 0 kg, got -1"):
        PlantParams.from_file(path)


def test_missing_file(tmp_path):
    with pytest.raises(ParameterError, match="cannot read parameter file"):
        load_ros_params(tmp_path / "nope.yaml")


@pytest.mark.parametrize("text", ["/**: {ros__parameters: {a: [1, 2}}\n", "a: b: c\n", "{a: 1\n"])
def test_bad_yaml(tmp_path, text):
    with pytest.raises(ParameterError, match="not valid YAML"):
        load_ros_params(_write(tmp_path, text))


@pytest.mark.parametrize("text", [
    "/**:\n  plant:\n    bob_mass: 2.0\n",                  # no ros__parameters
    "/**: 3\n",                                            # section is not a mapping
    "/**:\n  ros__parameters: [1, 2]\n",                   # ros__parameters is not a mapping
    "- 1\n- 2\n",                                          # not a mapping at all
    "",                                                    # empty file
])
def test_missing_or_malformed_ros_parameters(tmp_path, text):
    with pytest.raises(ParameterError, match=r"ros__parameters|no such mapping"):
        load_ros_params(_write(tmp_path, text))
