"""Typed ROS 2 parameters from the schema (:mod:`cartpend_sim.schema`): the adapter both nodes use.

:class:`RosParameters` declares each entry of a table on a node with its ROS type, a
``FloatingPointRange``/``IntegerRange`` where it is bounded, ``read_only`` for the start-up-only ones and
the description with unit and rule (no ``dynamic_typing``), and checks every run-time change with the
same :meth:`Param.check` that the start-up, the offline command line and the controllers use:

* start-up: each parameter is declared (taking the value of ``--params-file`` / ``-p`` / the node's
  ``parameter_overrides``), checked, stored in its ROS type (an integer given for a double becomes the
  double, one number given for a broadcast vector the six), then given its typed descriptor;
* run time (a pre-set callback, before rclpy applies the descriptor): the new value is converted the
  same way (``ros2 param set /simulator force_limit 25`` sends an integer: it is stored as 25.0, the
  parameter stays a double; a list mixing integers and floats arrives as a string and is parsed) and
  checked; a value that breaks its rule is replaced by the current value, and the node's set-parameter
  callback refuses the change with the rule (:meth:`RosParameters.refusal`), so that the reason a client
  sees is the schema's (``force_limit must be > 0 N, got 0``), not only rclpy's range message.

A read-only parameter is refused by rclpy itself ("Trying to set a read-only parameter").
"""
from __future__ import annotations

import sys
import threading
from typing import Any, Iterable, Mapping

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

from ..schema import Param, ParameterError, plain

__all__ = ["RosParameters", "descriptor", "given_names", "to_ros"]

_TYPES = {"float": Parameter.Type.DOUBLE, "int": Parameter.Type.INTEGER, "bool": Parameter.Type.BOOL,
          "str": Parameter.Type.STRING, "vector": Parameter.Type.DOUBLE_ARRAY,
          "str_list": Parameter.Type.STRING_ARRAY}
_INT64 = (-(2 ** 63), 2 ** 63 - 1)
_DBL_MAX = sys.float_info.max


def to_ros(spec: Param, value: Any) -> Any:
    """A checked value in the ROS type of ``spec`` (double, list of doubles, list of str, ...)."""
    value = plain(value)
    if spec.kind == "float":
        return float(value)
    if spec.kind == "vector":
        return [float(v) for v in value]
    if spec.kind == "str_list":
        return [str(v) for v in value]
    return value


def descriptor(name: str, spec: Param) -> ParameterDescriptor:
    """The typed ParameterDescriptor of an entry: type, description (unit and rule), read-only, range.

    A float range shows an open bound as its closure (ROS ranges are closed) and a missing bound as the
    largest double; an integer range uses step 1 and the int64 limits for a missing bound.
    """
    d = ParameterDescriptor(name=name, type=_TYPES[spec.kind].value, description=spec.description(),
                            additional_constraints=spec.rule(), read_only=spec.read_only)
    if spec.low is None and spec.high is None:
        return d
    if spec.kind == "float":
        d.floating_point_range = [FloatingPointRange(
            from_value=-_DBL_MAX if spec.low is None else float(spec.low),
            to_value=_DBL_MAX if spec.high is None else float(spec.high), step=0.0)]
    elif spec.kind == "int":
        d.integer_range = [IntegerRange(from_value=_INT64[0] if spec.low is None else int(spec.low),
                                        to_value=_INT64[1] if spec.high is None else int(spec.high), step=1)]
    return d


def given_names(node_name: str, args: list[str] | None = None, *, shared: bool = True) -> list[str]:
    """The parameter names the command line gives node ``node_name``: ``-p name:=value`` (and
    ``-p node_name:name:=value``) and the ``/**`` and ``node_name`` sections of each ``--params-file``
    (``shared=False``: without the ``/**`` sections, i.e. the names meant for this node alone).

    rclpy has no public accessor for a node's parameter overrides; the nodes use this (and their
    ``parameter_overrides`` argument) only to refuse names they do not know under their own prefixes
    (``plant.bob_mas``), since a typo must not pass silently.
    """
    from ..model.params import load_ros_params

    argv = list(sys.argv if args is None else args)
    names, inside, i = [], False, 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--ros-args":
            inside = True
        elif tok == "--":
            inside = False
        elif inside and tok in ("-p", "--param") and i + 1 < len(argv):
            i += 1
            target, _, _ = argv[i].partition(":=")
            node, sep, name = target.rpartition(":")
            if not sep or node.lstrip("/") == node_name:
                names.append(name)
        elif inside and tok == "--params-file" and i + 1 < len(argv):
            i += 1
            names.extend(load_ros_params(argv[i], [node_name], missing_ok=True, shared=shared))
        i += 1
    return names


class RosParameters:
    """The schema's parameters of one node.

    Parameters
    ----------
    node : rclpy.node.Node
    """

    def __init__(self, node):
        self.node = node
        self.entries: dict[str, Param] = {}
        self._refused = threading.local()
        node.add_pre_set_parameters_callback(self._pre_set)

    def declare(self, entries: Mapping[str, Param], plant: Any = None, dt: float | None = None) -> dict[str, Any]:
        """Declare ``entries`` (full ROS names -> Param); the checked values by name.

        Defaults derived from the plant take ``plant`` and ``dt``.  Names already declared are skipped
        (their current values are returned).

        Raises
        ------
        ParameterError
            For a given value that breaks its entry's rule (the message names it and the rule).
        """
        node, values = self.node, {}
        for name, spec in entries.items():
            if node.has_parameter(name):
                values[name] = spec.check(name, plain(node.get_parameter(name).value))
                continue
            default = to_ros(spec, spec.check(name, spec.resolve_default(plant, dt)))
            given = node.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=True)).value
            value = spec.check(name, plain(given))
            ros_value = to_ros(spec, value)
            current = node.get_parameter(name)
            if current.type_ != _TYPES[spec.kind] or plain(current.value) != ros_value:
                node.set_parameters([Parameter(name, _TYPES[spec.kind], ros_value)])   # still dynamic here
            node.set_descriptor(name, descriptor(name, spec))
            self.entries[name] = spec
            values[name] = value
        return values

    def names(self) -> tuple[str, ...]:
        return tuple(self.entries)

    def refuse_unknown(self, given: Iterable[str], prefix: str, what: str) -> None:
        """ParameterError for a name under ``prefix`` (e.g. ``plant.``) that was given but is not declared,
        listing the valid names."""
        unknown = sorted({n for n in given if n.startswith(prefix) and n not in self.entries})
        if unknown:
            valid = ", ".join(n for n in self.entries if n.startswith(prefix))
            raise ParameterError(f"unknown {what} parameter(s) {', '.join(unknown)}; valid names: {valid}")

    # ------------------------------------------------------------------ run time
    def _pre_set(self, params: Iterable[Parameter]) -> list[Parameter]:
        refused = self._refused.__dict__.setdefault("reasons", {})
        out = []
        for p in params:
            spec = self.entries.get(p.name)
            if spec is None or spec.read_only or p.type_ == Parameter.Type.NOT_SET:
                out.append(p)
                continue
            try:
                value = to_ros(spec, spec.check(p.name, plain(p.value)))
            except (ParameterError, TypeError, ValueError, OverflowError) as exc:
                refused[p.name] = str(exc)
                out.append(self.node.get_parameter(p.name))   # passes the descriptor; refused in refusal()
                continue
            out.append(Parameter(p.name, _TYPES[spec.kind], value))
        return out

    def refusal(self, params: Iterable[Parameter]) -> str | None:
        """The reason the pre-set check found against one of ``params`` (cleared), or None.  Call it first
        in the node's set-parameter callback and refuse the change with it."""
        refused = self._refused.__dict__.setdefault("reasons", {})
        reasons = [refused.pop(p.name) for p in params if p.name in refused]
        return "; ".join(reasons) if reasons else None
