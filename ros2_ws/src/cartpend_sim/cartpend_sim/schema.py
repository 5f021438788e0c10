"""The one parameter schema of cartpend: a declarative entry per parameter, and the one validator.

Every parameter of the plant (``plant.*``), of the simulator node, of the controller node and of every
controller is one :class:`Param` in a table (``PLANT_PARAMS`` in model/params.py, ``SIM_PARAMS`` in
sim_core.py, ``NODE_PARAMS`` in cartpend_control/controller_core.py, each controller's ``PARAMS``).
From that entry, and from nothing else, come:

* the validation (:meth:`Param.check`), the same at start-up, at run time (the nodes' set-parameter
  callbacks), in the offline command line (``cartpend simulate``) and in the controllers;
* the typed ROS declaration (type, range, read-only, description; ``cartpend_ros.params``);
* the parameter tables of docs/parameters.md (:func:`markdown_table`, ``tools/gen_parameter_docs.py``).

This module never imports rclpy.

Bounds
------
``low``/``high`` with ``low_open``/``high_open``.  A ROS ``FloatingPointRange`` is closed, so an open bound
(``x > 0``) is shown there as the closed one (``[0, ...]``) and the description says so; the exact check is
:meth:`Param.check`'s.  Rules between parameters (``publish_rate <= physics_rate``, ...) are not in the
entries: the owner of the table checks them after the entries (``SimConfig``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

__all__ = ["KINDS", "Param", "ParameterError", "markdown_table", "parse_number_list", "plain", "positive",
           "validate"]

#: the kinds of value a parameter may have (ROS types: double, integer, bool, string, double array,
#: string array)
KINDS = ("float", "int", "bool", "str", "vector", "str_list")
_NUMBER = (int, float, np.integer, np.floating)


class ParameterError(ValueError):
    """An invalid parameter value or file.  The message names the parameter,
    the rule and the offending value."""


def parse_number_list(text: str) -> list:
    """The numbers of a string such as ``"[0.0, 0.1, 0, 0, 0, 0]"`` (what ``ros2 param set`` sends for a
    list mixing integers and floats): brackets optional, separated by commas and/or blanks.

    Raises
    ------
    ValueError
        If an item is not a number.
    """
    body = text.strip()
    body = body[1:] if body[:1] in ("[", "(") else body
    body = body[:-1] if body[-1:] in ("]", ")") else body
    return [float(t) for t in body.replace(",", " ").split()]


def plain(value: Any) -> Any:
    """A value as plain Python, as ROS takes it (arrays and tuples become lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, list)) or type(value).__name__ == "array":
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _g(v: float) -> str:
    return f"{v:g}"


@dataclass(frozen=True)
class Param:
    """Specification of one parameter.

    Parameters
    ----------
    default : value, or callable ``(plant, dt) -> value``
        The default; a callable derives it from the plant (so that a gain scales with the preset) and
        the control period dt (s).
    unit : str
        Unit, for docs and errors ("N/m", "s", "" for dimensionless).
    doc : str
        One line of documentation.
    kind : one of :data:`KINDS`
    low, high : float or None
        Bounds on the value (every element of a vector).
    low_open, high_open : bool
        Whether a bound is strict.
    length : int or None
        Required length of a vector.
    choices : tuple of str or None
        Allowed values of a "str" parameter (None: any string).
    read_only : bool
        Read at start-up only: declared read-only, refused at run time.
    broadcast : bool
        A vector that also takes one number, standing for every element.

    ``Param.Error`` is the exception its checks raise, :class:`ParameterError`; the ROS glue
    (``cartpend_ros.params``, which does not import this module) raises it too for a name it refuses.
    """

    Error: ClassVar[type[ParameterError]] = ParameterError

    default: Any
    unit: str
    doc: str
    kind: str = "float"
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    length: int | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    broadcast: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Param kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.kind == "vector" and not (isinstance(self.length, int) and self.length >= 1):
            raise ValueError(f"a vector Param needs a length >= 1, got {self.length!r}")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"Param bounds need low < high, got {self.low!r}, {self.high!r}")

    # ------------------------------------------------------------------ words
    def _bounds(self) -> str:
        """The bounds in words, e.g. ``> 0``, ``within (0, 100]``, ``in 0..99``."""
        lo, hi = self.low, self.high
        if self.kind == "int":
            if lo is not None and hi is not None:
                return f"in {_g(lo)}..{_g(hi)}"
            if lo is not None:
                return f">= {_g(lo)}"
            return f"<= {_g(hi)}" if hi is not None else ""
        if lo is not None and hi is not None:
            return f"within {'(' if self.low_open else '['}{_g(lo)}, {_g(hi)}{')' if self.high_open else ']'}"
        if lo is not None:
            return f"{'>' if self.low_open else '>='} {_g(lo)}"
        if hi is not None:
            return f"{'<' if self.high_open else '<='} {_g(hi)}"
        return ""

    def _unit(self) -> str:
        return f" {self.unit}" if self.unit else ""

    def rule(self) -> str:
        """The rule a value must satisfy, in words (as the error messages say it)."""
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "one of " + " | ".join(self.choices) if self.choices else "a string"
        if self.kind == "str_list":
            return "a list of strings"
        bound = self._bounds()
        if self.kind == "int":
            return "an integer" + (f" {bound}" if bound else "")
        if self.kind == "vector":
            what = f"a number or {self.length} numbers" if self.broadcast else f"{self.length} numbers"
            return what + (f", each {bound}" if bound else "") + (f" ({self.unit})" if self.unit else "")
        return ("a number" + (f" {bound}" if bound else "")) + self._unit()

    def description(self) -> str:
        """One line for a ROS ParameterDescriptor and the docs: the doc, the unit, the rule."""
        text = self.doc + (f" [{self.unit}]" if self.unit and self.kind != "vector" else "")
        text += f"; {self.rule()}"
        if (self.low_open and self.low is not None) or (self.high_open and self.high is not None):
            text += " (open bound: the range shown is its closure)"
        if self.read_only:
            text += " (start-up only)"
        return text

    # ------------------------------------------------------------------ values
    def resolve_default(self, plant: Any = None, dt: float | None = None):
        return self.default(plant, dt) if callable(self.default) else self.default

    def check(self, full_name: str, value):
        """Return ``value`` converted (float, int, bool, str, ndarray for a vector, list of str) or raise
        :class:`ParameterError` naming ``full_name``, the rule and the value."""
        kind = self.kind
        if kind == "bool":
            if isinstance(value, (bool, np.bool_)):
                return bool(value)
            raise ParameterError(f"{full_name} must be true or false, got {value!r}")
        if kind == "str":
            if isinstance(value, str) and (not self.choices or value in self.choices):
                return value
            raise ParameterError(f"{full_name} must be {self.rule()}, got {value!r}")
        if kind == "str_list":
            seq = [value] if isinstance(value, str) else value
            if isinstance(seq, (list, tuple)) and all(isinstance(v, str) for v in seq):
                return list(seq)
            raise ParameterError(f"{full_name} must be a list of strings, got {value!r}")
        if kind == "vector":
            return self._check_vector(full_name, value)
        if kind == "int":
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, _NUMBER) \
                    or not math.isfinite(float(value)) or float(value) != int(value):
                raise ParameterError(f"{full_name} must be {self.rule()}, got {value!r}")
            self._check_bounds(full_name, int(value), value)
            return int(value)
        return self._check_bounds(full_name, self._number(full_name, value), value)

    def _number(self, full_name: str, value) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, _NUMBER):
            raise ParameterError(f"{full_name} must be a number{self._unit() and ' in' + self._unit()}, "
                                 f"got {value!r} ({type(value).__name__})")
        try:
            v = float(value)
        except OverflowError:   # an integer beyond the float range
            v = math.inf
        if not math.isfinite(v):
            raise ParameterError(f"{full_name} must be finite, got {value!r}")
        return v

    def _breaks(self, v: float) -> str | None:
        """None if ``v`` is within the bounds, else "low" or "high"."""
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return "low"
        if self.high is not None and (v >= self.high if self.high_open else v > self.high):
            return "high"
        return None

    def _check_bounds(self, full_name: str, v, raw):
        broke = self._breaks(v)
        if broke is None:
            return v
        if self.kind == "int":
            raise ParameterError(f"{full_name} must be {self.rule()}, got {raw!r}")
        if broke == "low" and self.low_open:   # the usual "> 0": say just that
            raise ParameterError(f"{full_name} must be > {_g(self.low)}{self._unit()}, got {_g(v)}")
        raise ParameterError(f"{full_name} must be {self._bounds()}{self._unit()}, got {_g(v)}")

    def _check_vector(self, full_name: str, value) -> np.ndarray:
        n = self.length
        if isinstance(value, str):
            try:
                value = parse_number_list(value)
            except ValueError:
                raise ParameterError(f"{full_name} must be {self.rule()}, got the string {value!r}, which is "
                                     "not a list of numbers") from None
        if self.broadcast and isinstance(value, _NUMBER) and not isinstance(value, (bool, np.bool_)):
            value = [value] * n
        if isinstance(value, (bytes, bool)) or np.ndim(value) != 1:
            raise ParameterError(f"{full_name} must be {self.rule()}, got {value!r}")
        seq = list(value)
        if len(seq) == 1 and self.broadcast:
            seq = seq * n
        if len(seq) != n:
            raise ParameterError(f"{full_name} must be {self.rule()}, got {len(seq)}: {plain(seq)!r}")
        out = np.empty(n)
        for i, v in enumerate(seq):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, _NUMBER):
                raise ParameterError(f"{full_name}[{i}] must be a number, got {v!r}")
            try:
                f = float(v)
            except OverflowError:
                f = math.inf
            if not math.isfinite(f):
                raise ParameterError(f"{full_name}[{i}] must be finite, got {v!r}")
            if self._breaks(f) is not None:
                raise ParameterError(f"{full_name} must be {self._bounds()}{self._unit()} (each element), "
                                     f"got {plain(seq)!r}")
            out[i] = f
        return out


def validate(entries: Mapping[str, Param], values: Mapping[str, Any], *, prefix: str = "", plant: Any = None,
             dt: float | None = None, what: str = "") -> dict[str, Any]:
    """Read the ``prefix``-ed entries of a flat parameter mapping: every name of ``entries``, checked, with
    the defaults filled in (names without the prefix).  Keys outside ``prefix`` are ignored; an unknown
    name under it (or, with an empty prefix, any unknown name) is an error listing the valid names.

    Raises
    ------
    ParameterError
    """
    unknown = sorted(k for k in values if isinstance(k, str) and k.startswith(prefix)
                     and k[len(prefix):] not in entries)
    if unknown:
        valid = ", ".join(prefix + n for n in entries)
        label = what or (prefix.rstrip(".") + " " if prefix else "")
        raise ParameterError(f"unknown {label}parameter(s) {', '.join(unknown)}; valid names: {valid}")
    out: dict[str, Any] = {}
    for name, spec in entries.items():
        key = prefix + name
        raw = values.get(key)
        out[name] = spec.check(key, spec.resolve_default(plant, dt) if raw is None else raw)
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_table(entries: Mapping[str, Param], prefix: str = "", plant: Any = None,
                   dt: float | None = None, derived: Callable[[str, Param], str] | None = None) -> str:
    """A Markdown table of ``entries``: name, type, default, unit, rule, start-up only, description.

    A default derived from the plant is shown with its value for ``plant`` and ``dt`` when both are given,
    else as "derived" (``derived`` may word it).
    """
    rows = ["| name | type | default | unit | rule | start-up only | description |",
            "|---|---|---|---|---|---|---|"]
    for name, p in entries.items():
        if callable(p.default):
            default = derived(name, p) if derived else "derived from the plant"
        else:
            d = plain(p.default)
            default = f"`{d!r}`" if isinstance(d, str) else f"`{d}`"
        rows.append(f"| `{prefix}{name}` | {p.kind} | {_cell(default)} | {_cell(p.unit)} | {_cell(p.rule())} | "
                    f"{'yes' if p.read_only else ''} | {_cell(p.doc)} |")
    return "\n".join(rows) + "\n"


def positive(name: str, value, unit: str = "") -> float:
    """``value`` as a float when it is a finite number > 0 (in ``unit``); else ParameterError naming
    ``name``, the rule and the value: the schema's rule for the arguments of the library's functions
    that have no table of their own (durations, steps, rates, tolerances)."""
    return Param(None, unit, "", low=0.0, low_open=True).check(name, value)
