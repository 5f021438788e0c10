"""Plant parameters of the cart with a double pendulum.

One immutable, validated parameter set, named as the ROS parameters
(``plant.<name>``, docs/model.md).  The handout model is the case
where the arms are massless (``link*_mass = link*_inertia = 0``); the arm
terms generalise it without changing that case.

Conventions
-----------
* ``link1_com`` / ``link2_com``: distance in m from the proximal joint (C for
  arm 1, A for arm 2) to the arm's centre of mass, along the arm, in [0, L].
* ``link*_inertia``: moment of inertia of the arm about its own centre of
  mass, kg m^2.  ``bob_inertia`` (Gz) is the bob's inertia about B.
"""
from __future__ import annotations

import dataclasses
from dataclasses import fields
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..schema import Param, ParameterError
from .equations import constants

__all__ = [
    "ParameterError",
    "PlantParams",
    "MassProperties",
    "load_params_files",
    "load_ros_params",
    "PLANT_PARAMS",
    "PLANT_PREFIX",
]

PLANT_PREFIX = "plant."


# The plant's parameters: name (without ``plant.``) -> entry.  The order is the order of the fields.
PLANT_PARAMS: dict[str, Param] = {
    "cart_mass": Param(200.0, "kg", "m_C, mass of the cart", low=0.0, low_open=True),
    "bob_mass": Param(2.0, "kg", "m_B, mass of the bob at B", low=0.0, low_open=True),
    "link1_length": Param(1.0, "m", "L1, shoulder C to elbow A", low=0.0, low_open=True),
    "link2_length": Param(1.0, "m", "L2, elbow A to the bob B", low=0.0, low_open=True),
    "bob_inertia": Param(1.0, "kg m^2", "Gz, inertia of the bob about B", low=0.0),
    "gravity": Param(10.0, "m/s^2", "G, gravitational acceleration", low=0.0),
    "cart_friction": Param(0.0, "N s/m", "beta_C, viscous friction of the cart", low=0.0),
    "joint1_friction": Param(10.0, "N m s/rad", "beta_A, viscous friction of the shoulder", low=0.0),
    "joint2_friction": Param(10.0, "N m s/rad", "beta_B, viscous friction of the elbow", low=0.0),
    "joint1_stiffness": Param(0.0, "N m/rad", "k_A, spring of the shoulder", low=0.0),
    "joint2_stiffness": Param(0.0, "N m/rad", "k_B, spring of the elbow", low=0.0),
    "link1_mass": Param(0.0, "kg", "mass of arm 1", low=0.0),
    "link1_com": Param(0.0, "m", "C to the centre of mass of arm 1, in [0, link1_length]", low=0.0),
    "link1_inertia": Param(0.0, "kg m^2", "inertia of arm 1 about its centre of mass", low=0.0),
    "link2_mass": Param(0.0, "kg", "mass of arm 2", low=0.0),
    "link2_com": Param(0.0, "m", "A to the centre of mass of arm 2, in [0, link2_length]", low=0.0),
    "link2_inertia": Param(0.0, "kg m^2", "inertia of arm 2 about its centre of mass", low=0.0),
}


class MassProperties:
    """Lumped mass properties that the equations of motion need.

    With q = [x, a, b] (cart, shoulder, elbow):

    * ``M``  total mass (every body moves with the cart), kg
    * ``P1`` first moment about C of everything arm 1 carries:
      m1 c1 + (m2 + mB) L1, kg m
    * ``P2`` first moment about A of arm 2 and the bob: m2 c2 + mB L2, kg m
    * ``J1`` inertia about C of arm 1's share: I1 + m1 c1^2 + (m2 + mB) L1^2
    * ``J2`` inertia about A of arm 2 and the bob: I2 + m2 c2^2 + mB L2^2 + Gz
    * ``X``  coupling L1 P2, kg m^2

    See docs/model.md for the derivation.
    """

    __slots__ = ("M", "P1", "P2", "J1", "J2", "X")

    def __init__(self, p: "PlantParams"):
        m1, m2, mb = p.link1_mass, p.link2_mass, p.bob_mass
        L1, L2 = p.link1_length, p.link2_length
        self.M = p.cart_mass + m1 + m2 + mb
        self.P1 = m1 * p.link1_com + (m2 + mb) * L1
        self.P2 = m2 * p.link2_com + mb * L2
        self.J1 = p.link1_inertia + m1 * p.link1_com**2 + (m2 + mb) * L1**2
        self.J2 = p.link2_inertia + m2 * p.link2_com**2 + mb * L2**2 + p.bob_inertia
        self.X = L1 * self.P2

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        vals = ", ".join(f"{k}={getattr(self, k):.6g}" for k in self.__slots__)
        return f"MassProperties({vals})"


class _PlantParamsBase:
    """Physical parameters of the plant (SI units).

    Defaults are the handout's reference run (m_C = 200 kg, m_B = 2 kg,
    L1 = L2 = 1 m, Gz = 1 kg m^2, G = 10 m/s^2, beta_A = beta_B = 10 N m s/rad).

    Raises
    ------
    ParameterError
        On construction with any invalid value, for example
        ``plant.bob_mass must be > 0 kg, got -1``.
    """

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, PLANT_PARAMS[f.name].check(PLANT_PREFIX + f.name, getattr(self, f.name)))
        for i, length in ((1, self.link1_length), (2, self.link2_length)):
            com = getattr(self, f"link{i}_com")
            if com > length:
                raise ParameterError(
                    f"{PLANT_PREFIX}link{i}_com must lie on the arm, in "
                    f"[0, link{i}_length = {length:g}] m, got {com:g}")
        # Positive definiteness of H(q) for every q.  T = v'Hv/2 vanishes for
        # v = q' != 0 only if the cart is still (m_C > 0); then (a) if arm 2
        # with the bob has rotational inertia about its own centre of mass,
        # it cannot rotate, so A cannot move, so arm 1 is still too; (b) if
        # arm 1 has inertia about C, it is still, and B (L2 > 0) cannot move
        # unless q3' = 0.  Without both, B is a point on a massless linkage and
        # H is singular at q3 = 0 and q3 = pi (det J_B = L1 L2 sin q3).
        m2, mb = self.link2_mass, self.bob_mass
        offset = m2 * mb / (m2 + mb) * (self.link2_length - self.link2_com) ** 2
        rot2 = self.link2_inertia + self.bob_inertia + offset
        rot1 = self.link1_inertia + self.link1_mass * self.link1_com**2
        scale = 1e-12 * mb * self.link2_length**2
        if not (rot2 > scale or rot1 > scale):
            raise ParameterError(
                "the mass matrix H(q) would be singular (at q3 = 0 and q3 = pi): "
                "the bob is a point on massless arms; set "
                f"{PLANT_PREFIX}bob_inertia > 0 kg m^2 (got {self.bob_inertia:g}), "
                f"or give an arm mass or inertia ({PLANT_PREFIX}link1_inertia, "
                f"{PLANT_PREFIX}link2_inertia, ...)")

    # ------------------------------------------------------------------
    @cached_property
    def mass(self) -> MassProperties:
        """Lumped mass properties (M, P1, P2, J1, J2, X); see MassProperties."""
        return MassProperties(self)

    @cached_property
    def lumped(self) -> tuple:
        """The twelve constants the equations take (equations.constants): M, P1, P2, J1, J2, X,
        G, beta_C, beta_A, beta_B, k_A, k_B."""
        return constants(self)

    @property
    def massless_arms(self) -> bool:
        """True for the handout's model (no arm mass or inertia)."""
        return self.link1_mass == self.link2_mass == 0.0 and \
            self.link1_inertia == self.link2_inertia == 0.0

    @property
    def reach(self) -> float:
        """L1 + L2, m."""
        return self.link1_length + self.link2_length

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Parameter names without the ``plant.`` prefix."""
        return tuple(f.name for f in fields(cls))

    def replace(self, **changes: float) -> "PlantParams":
        """A copy with some values changed (validated again)."""
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            raise ParameterError(_unknown_msg(unknown, prefix=""))
        return dataclasses.replace(self, **changes)

    def to_ros_params(self) -> dict[str, float]:
        """``{'plant.cart_mass': 200.0, ...}``"""
        return {PLANT_PREFIX + n: getattr(self, n) for n in self.names()}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, prefix: str = "") -> "PlantParams":
        """Build from ``{name: value}``; keys may carry ``prefix``.

        Unknown names are an error (a typo must not be silently ignored).
        Missing names take the defaults (the handout's values).
        """
        known = set(cls.names())
        kw, unknown = {}, []
        for key, val in values.items():
            name = key[len(prefix):] if prefix and key.startswith(prefix) else key
            (kw.__setitem__(name, val) if name in known else unknown.append(key))
        if unknown:
            raise ParameterError(_unknown_msg(sorted(unknown), prefix=prefix))
        return cls(**kw)

    @classmethod
    def from_ros_params(cls, params: Mapping[str, Any]) -> "PlantParams":
        """Build from a flat ROS parameter dict; only ``plant.*`` keys are read,
        and every ``plant.*`` key must be known."""
        plant = {k: v for k, v in params.items() if k.startswith(PLANT_PREFIX)}
        return cls.from_mapping(plant, prefix=PLANT_PREFIX)

    @classmethod
    def from_file(cls, path: str | Path, node_names: Iterable[str] = ()) -> "PlantParams":
        """Load from a ROS 2 parameter YAML file (see load_ros_params)."""
        return cls.from_ros_params(load_ros_params(path, node_names))


#: The plant parameters, one field per entry of PLANT_PARAMS (SI units), validated on construction.
PlantParams = dataclasses.make_dataclass(
    "PlantParams", [(n, float, p.default) for n, p in PLANT_PARAMS.items()], bases=(_PlantParamsBase,),
    frozen=True)
PlantParams.__module__ = __name__
PlantParams.__doc__ = _PlantParamsBase.__doc__


def _unknown_msg(unknown: list[str], prefix: str) -> str:
    valid = ", ".join(prefix + n for n in PlantParams.names())
    return f"unknown plant parameter(s) {', '.join(unknown)}; valid names: {valid}"


def _flatten(d: Mapping[str, Any], base: str, out: dict[str, Any], where: str) -> None:
    for k, v in d.items():
        if not isinstance(k, str):
            raise ParameterError(f"{where}: parameter names must be strings, got {k!r}")
        key = f"{base}.{k}" if base else k
        if isinstance(v, Mapping):
            _flatten(v, key, out, where)
        else:
            out[key] = v


def load_ros_params(path: str | Path, node_names: Iterable[str] = (), *, missing_ok: bool = False,
                    shared: bool = True) -> dict[str, Any]:
    """Read a standard ROS 2 parameter YAML file into a flat dict.

    The file maps node names (or ``/**``; ``/**/name`` is read as ``name``) to
    ``{ros__parameters: {...}}``;
    nested dictionaries become dotted names (``plant: {cart_mass: 1}`` gives
    ``plant.cart_mass``).  The ``/**`` section is read first, then each name
    in ``node_names`` (with or without a leading ``/``) overrides it.  A file with none of these
    sections is an error unless ``missing_ok`` (then the result is empty).  ``shared=False`` leaves the
    ``/**`` section out: the names a file gives these nodes alone.

    Raises
    ------
    ParameterError
        If the file is missing, is not YAML, or does not have this layout.
    """
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(f"cannot read parameter file {path}: {exc.strerror}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ParameterError(f"{path} is not valid YAML: {exc}".splitlines()[0]) from None
    if not isinstance(doc, Mapping):
        raise ParameterError(
            f"{path}: a ROS 2 parameter file maps node names (or /**) to "
            "'ros__parameters:'; this file has no such mapping")
    sections = {}
    for k, v in doc.items():    # "/simulator", "simulator" and "/**/simulator" all name the node simulator
        key = str(k).lstrip("/") or "**"
        sections[key[3:] if key.startswith("**/") else key] = v
    wanted = ["**"] * shared + [n.lstrip("/") for n in node_names]
    out: dict[str, Any] = {}
    found = False
    for name in wanted:
        sec = sections.get(name)
        if sec is None:
            continue
        if not isinstance(sec, Mapping) or "ros__parameters" not in sec:
            raise ParameterError(f"{path}: section '{name}' has no 'ros__parameters:' mapping")
        params = sec["ros__parameters"]
        if params is None:
            params = {}
        if not isinstance(params, Mapping):
            raise ParameterError(f"{path}: '{name}.ros__parameters' must be a mapping")
        _flatten(params, "", out, str(path))
        found = True
    if not found and not missing_ok:
        raise ParameterError(
            f"{path}: no section for {', '.join('/' + w if w == '**' else w for w in wanted)}; "
            f"sections present: {', '.join(map(str, doc))}")
    return out


def load_params_files(paths: Iterable[str | Path], node_names: Iterable[str] = ()) -> dict[str, Any]:
    """:func:`load_ros_params` of several files in order, later ones overriding earlier ones (as several
    ``--params-file`` do for a node): an overlay file needs no section for every node.

    Raises
    ------
    ParameterError
        As load_ros_params; a missing section is an error only if no file has one.
    """
    paths, names = list(paths), list(node_names)
    out: dict[str, Any] = {}
    for path in paths:
        out.update(load_ros_params(path, names, missing_ok=True))
    if not out and paths:
        load_ros_params(paths[-1], names)     # raises "no section ..." naming what is there
    return out
