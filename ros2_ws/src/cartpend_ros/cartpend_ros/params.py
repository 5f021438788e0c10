"""Typed ROS 2 parameters from a parameter schema: the adapter both nodes use.

:class:`RosParameters` declares each entry of a table on a node with its ROS type, a
``FloatingPointRange``/``IntegerRange`` where it is bounded, ``read_only`` for the start-up-only ones and
the description with unit and rule (no ``dynamic_typing``), and checks every run-time change with the
entry's own ``check``, the one that the start-up, the offline command line and the controllers use:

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

Entries
-------
The schema is passed in, never imported (cartpend's is ``cartpend_sim.schema.Param``): an entry is any
object with ``kind`` (``float``, ``int``, ``bool``, ``str``, ``vector``, ``str_list``), ``low`` and
``high`` (bounds or None), ``read_only``, ``description()`` and ``rule()`` (text), ``resolve_default(plant,
dt)`` (the default, which may derive from a plant and a control period dt) and ``check(name, value)``
(the value converted, or a ValueError naming the rule); its type names, as ``Error``, the exception its
checks raise, which :meth:`RosParameters.refuse_unknown` raises too (ValueError where it names none).
"""
from __future__ import annotations

import sys
import threading
from typing import Any, Iterable, Mapping

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

__all__ = ["ROS_TYPES", "RosParameters", "descriptor", "plain_value", "to_ros"]

#: the ROS parameter type of each kind of entry
ROS_TYPES = {"float": Parameter.Type.DOUBLE, "int": Parameter.Type.INTEGER, "bool": Parameter.Type.BOOL,
             "str": Parameter.Type.STRING, "vector": Parameter.Type.DOUBLE_ARRAY,
             "str_list": Parameter.Type.STRING_ARRAY}
_INT64 = (-(2 ** 63), 2 ** 63 - 1)
_DBL_MAX = sys.float_info.max


def plain_value(value: Any) -> Any:
    """``value`` as the plain Python that rclpy takes and that compares with what it gives back: anything
    with a ``tolist`` (numpy arrays and scalars, the ``array.array`` of a double-array parameter) through
    it, lists and tuples as lists, item by item; everything else as it is."""
    if isinstance(value, (list, tuple)):
        return [plain_value(v) for v in value]
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else value


def to_ros(spec, value: Any) -> Any:
    """A checked value in the ROS type of the entry ``spec`` (double, list of doubles, list of str, ...)."""
    value = plain_value(value)
    if spec.kind == "float":
        return float(value)
    if spec.kind == "vector":
        return [float(v) for v in value]
    if spec.kind == "str_list":
        return [str(v) for v in value]
    return value


def descriptor(name: str, spec) -> ParameterDescriptor:
    """The typed ParameterDescriptor of an entry: type, description (unit and rule), read-only, range.

    A float range shows an open bound as its closure (ROS ranges are closed) and a missing bound as the
    largest double; an integer range uses step 1 and the int64 limits for a missing bound.
    """
    d = ParameterDescriptor(name=name, type=ROS_TYPES[spec.kind].value, description=spec.description(),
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


class RosParameters:
    """The schema's parameters of one node (the entries: see the module docstring).

    Parameters
    ----------
    node : rclpy.node.Node
    """

    def __init__(self, node):
        self.node = node
        self.entries: dict[str, Any] = {}
        self._refused = threading.local()
        node.add_pre_set_parameters_callback(self._pre_set)

    def declare(self, entries: Mapping[str, Any], plant: Any = None, dt: float | None = None) -> dict[str, Any]:
        """Declare ``entries`` (full ROS names -> entries); the checked values by name.

        Defaults derived from the plant take ``plant`` and ``dt``.  Names already declared are skipped
        (their current values are returned).

        Raises
        ------
        ValueError
            The entry's error (``ParameterError`` of cartpend's schema), for a given value that breaks its
            rule (the message names it and the rule).
        """
        node, values = self.node, {}
        for name, spec in entries.items():
            if node.has_parameter(name):
                values[name] = spec.check(name, plain_value(node.get_parameter(name).value))
                continue
            default = to_ros(spec, spec.check(name, spec.resolve_default(plant, dt)))
            given = node.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=True)).value
            value = spec.check(name, plain_value(given))
            ros_value = to_ros(spec, value)
            current = node.get_parameter(name)
            if current.type_ != ROS_TYPES[spec.kind] or plain_value(current.value) != ros_value:
                node.set_parameters([Parameter(name, ROS_TYPES[spec.kind], ros_value)])   # still dynamic here
            node.set_descriptor(name, descriptor(name, spec))
            self.entries[name] = spec
            values[name] = value
        return values

    def names(self) -> tuple[str, ...]:
        return tuple(self.entries)

    def refuse_unknown(self, given: Iterable[str], prefix: str, what: str) -> None:
        """Raise the entries' ``Error`` (ValueError where they name none) for a name under ``prefix`` (e.g.
        ``plant.``) that was given but is not declared, listing the valid names; ``what`` names the kind
        (``unknown plant parameter(s) plant.bob_mas; valid names: ...``)."""
        unknown = sorted({n for n in given if n.startswith(prefix) and n not in self.entries})
        if unknown:
            valid = ", ".join(n for n in self.entries if n.startswith(prefix))
            raise self._error()(f"unknown {what} parameter(s) {', '.join(unknown)}; valid names: {valid}")

    def _error(self) -> type[Exception]:
        """The exception the entries' checks raise (their type's ``Error``), ValueError if none is named."""
        for spec in self.entries.values():
            return getattr(type(spec), "Error", ValueError)
        return ValueError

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
                value = to_ros(spec, spec.check(p.name, plain_value(p.value)))
            except (TypeError, ValueError, OverflowError) as exc:    # the entry's error is a ValueError
                refused[p.name] = str(exc)
                out.append(self.node.get_parameter(p.name))   # passes the descriptor; refused in refusal()
                continue
            out.append(Parameter(p.name, ROS_TYPES[spec.kind], value))
        return out

    def refusal(self, params: Iterable[Parameter]) -> str | None:
        """The reason the pre-set check found against one of ``params`` (cleared), or None.  Call it first
        in the node's set-parameter callback and refuse the change with it."""
        refused = self._refused.__dict__.setdefault("reasons", {})
        reasons = [refused.pop(p.name) for p in params if p.name in refused]
        return "; ".join(reasons) if reasons else None
