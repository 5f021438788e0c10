"""Controllers by name: the list the controller node offers, and the one place that composes them.

Every controller class takes ``(plant, params, *, dt, force_limit, rail_length=None)`` (see
:class:`cartpend_control.base.Controller`) and, where it is built from parts, those parts as
keyword arguments: ``energy_swingup`` its catching ``lqr_upright`` (``catch``); ``trajopt_swingup``
its plan (``reference``) and its recovery (``recovery``, a factory of ``replan_swingup``); ``nmpc``
and ``nmpc_rti`` their plan (``reference``: ``trajopt_swingup``'s or ``replan_swingup``'s rest plan,
per their ``reference`` parameter); ``replan_swingup`` its planning (``replanner``) and its MPC
tracker (``tracker``, an ``nmpc_rti`` along its rest plan).  :func:`make_controller` builds those
parts here, from the same flat parameters, so that no controller builds another.

Classes are imported on first use, so that a controller with heavy dependencies (CasADi for the
planners and MPCs) costs nothing until it is chosen.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping

from cartpend_sim.model.params import PlantParams
from cartpend_sim.schema import positive

from .base import Controller, parse_params

__all__ = ["CONTROLLERS", "ControllerUnavailableError", "check_params", "controller_class", "make_controller",
           "make_hold", "slow_to_build"]

#: name -> (module, class); the order is the order of increasing complexity
_CLASSES: dict[str, tuple[str, str]] = {
    "pid_cart": ("cartpend_control.controllers.pid", "PIDCart"),
    "lqr_hanging": ("cartpend_control.controllers.lqr", "LQRHanging"),
    "lqr_upright": ("cartpend_control.controllers.lqr", "LQRUpright"),
    "energy_swingup": ("cartpend_control.controllers.energy_swingup", "EnergySwingup"),
    "trajopt_swingup": ("cartpend_control.controllers.trajopt", "TrajoptSwingup"),
    "tip_tracking": ("cartpend_control.controllers.tip_tracking", "TipTracking"),
    "nmpc": ("cartpend_control.controllers.nmpc", "NMPC"),
    "nmpc_rti": ("cartpend_control.controllers.nmpc_rti", "NMPCRTI"),
    "replan_swingup": ("cartpend_control.controllers.replan", "ReplanSwingup"),
}

#: names of every controller, in order of increasing complexity
CONTROLLERS: tuple[str, ...] = tuple(_CLASSES)


class ControllerUnavailableError(ImportError):
    """A known controller whose module cannot be imported (missing file or dependency)."""


def controller_class(name: str) -> type[Controller]:
    """The class of controller ``name``.

    Raises
    ------
    ValueError
        If ``name`` is not one of :data:`CONTROLLERS` (the message lists them).
    ControllerUnavailableError
        If the controller's module or one of its dependencies cannot be imported.
    """
    if name not in _CLASSES:
        raise ValueError(f"unknown controller {name!r}; valid names: {', '.join(CONTROLLERS)}")
    module_name, class_name = _CLASSES[name]
    try:
        module = importlib.import_module(module_name)
        cls = getattr(module, class_name)
    except (ImportError, AttributeError) as exc:
        raise ControllerUnavailableError(
            f"controller {name!r} is not available: cannot import {class_name} from "
            f"{module_name} ({type(exc).__name__}: {exc})") from exc
    return cls


def make_hold(plant: PlantParams, *, dt: float, force_limit: float, rail_length: float | None = None,
              building: str = "") -> Controller:
    """``hold`` (0 N; not one of :data:`CONTROLLERS`): what the controller node runs while the
    controller ``building`` is built (:func:`slow_to_build`)."""
    from .controllers.hold import Hold

    return Hold(plant, {}, dt=dt, force_limit=force_limit, rail_length=rail_length, building=building)


def slow_to_build(name: str) -> bool:
    """Whether building controller ``name`` can take seconds: it is composed of parts (plans solved or
    loaded, compiled code, a region of attraction, a planner process), so a node in real time builds
    it after it is up (:func:`make_hold` meanwhile)."""
    return name in _PARTS


def check_params(name: str, params: Mapping[str, Any], plant: PlantParams, *, dt: float) -> None:
    """Check controller ``name``'s own settings and those of its parts, without building anything (no
    plan, no code): what :func:`make_controller` would reject first.  Raises as it does."""
    _settings(name, params, plant, positive("dt (control period)", dt, "s"))
    for part in _PART_SETTINGS.get(name, ()):
        _settings(part, params, plant, dt)


def module_of(name: str) -> str:
    """The module that holds controller ``name`` (for start-up work that imports only it)."""
    if name not in _CLASSES:
        raise ValueError(f"unknown controller {name!r}; valid names: {', '.join(CONTROLLERS)}")
    return _CLASSES[name][0]


def _settings(name: str, params: Mapping[str, Any], plant: PlantParams, dt: float) -> dict[str, Any]:
    """Controller ``name``'s resolved parameters (its ``PARAMS``, defaults filled, checked)."""
    cls = controller_class(name)
    return parse_params(cls.name, cls.PARAMS, params, plant, dt)


def _replanner(params, plant, kw):
    from .planning.references import Replanner

    return Replanner(plant, _settings("replan_swingup", params, plant, kw["dt"]), **kw)


def _reference(source: str, params, plant, kw):
    """The plan ``trajopt`` (trajopt_swingup's) or ``mintime`` (replan_swingup's rest plan)."""
    if source == "mintime":
        return _replanner(params, plant, kw).rest_reference()
    from .planning.references import trajopt_reference

    return trajopt_reference(plant, _settings("trajopt_swingup", params, plant, kw["dt"]), **kw)


def _energy_swingup_parts(params, plant, kw) -> dict[str, Any]:
    return {"catch": make_controller("lqr_upright", params, plant, **kw)}


def _trajopt_parts(params, plant, kw) -> dict[str, Any]:
    own = _settings("trajopt_swingup", params, plant, kw["dt"])
    from .planning.references import trajopt_reference

    parts: dict[str, Any] = {"reference": trajopt_reference(plant, own, **kw)}
    if own["recovery"] == "replan":
        # the recovery's settings are checked now, not at its first need on the control path; its
        # rail_guard is also when trajopt_swingup hands over
        parts["rail_guard"] = _settings("replan_swingup", params, plant, kw["dt"])["rail_guard"]
        parts["recovery"] = lambda: make_controller("replan_swingup", params, plant, **kw)
    return parts


def _mpc_parts(name: str):
    def parts(params, plant, kw) -> dict[str, Any]:
        source = _settings(name, params, plant, kw["dt"])["reference"]
        return {"reference": _reference(source, params, plant, kw)}
    return parts


def _replan_parts(params, plant, kw) -> dict[str, Any]:
    own = _settings("replan_swingup", params, plant, kw["dt"])
    replanner = _replanner(params, plant, kw)
    tracker = None
    if own["tracker"] == "nmpc_rti":
        # the MPC along the rest plan, configured by nmpc_rti.*, identifying the plant if asked
        mpc = {k: v for k, v in params.items() if k.startswith("nmpc_rti.")}
        mpc.update({"nmpc_rti.reference": "mintime", "nmpc_rti.identify": own["identify"]})
        cls = controller_class("nmpc_rti")
        tracker = cls(plant, mpc, **kw, reference=replanner.rest_reference())
    return {"replanner": replanner, "tracker": tracker}


#: name -> the parts its class is built from (module doc)
_PARTS: dict[str, Callable[..., dict[str, Any]]] = {
    "energy_swingup": _energy_swingup_parts,
    "trajopt_swingup": _trajopt_parts,
    "nmpc": _mpc_parts("nmpc"),
    "nmpc_rti": _mpc_parts("nmpc_rti"),
    "replan_swingup": _replan_parts,
}


#: name -> the controllers whose settings its parts read (checked by :func:`check_params`)
_PART_SETTINGS: dict[str, tuple[str, ...]] = {
    "energy_swingup": ("lqr_upright",),
    "trajopt_swingup": ("replan_swingup",),
    "replan_swingup": ("nmpc_rti",),
}


def make_controller(name: str, params: Mapping[str, Any], plant: PlantParams, *, dt: float,
                    force_limit: float, rail_length: float | None = None) -> Controller:
    """Build controller ``name`` for ``plant``, with the parts it is composed of (module doc).

    Parameters
    ----------
    name : str               one of :data:`CONTROLLERS`
    params : Mapping         flat ROS-style parameters (``pid_cart.kp``, ``lqr_upright.q``, ...);
                             keys of other controllers and of the plant are ignored, except those of
                             the parts (``lqr_upright.*`` for energy_swingup, ``replan_swingup.*`` for
                             trajopt_swingup's recovery, ...)
    plant : PlantParams      the model to design from
    dt : float               control period, s
    force_limit : float      actuator limit, N
    rail_length : float|None total rail travel, m, centred on 0 (None: unbounded)

    Raises
    ------
    ValueError
        Unknown controller name (lists the valid names); ``ParameterError`` (a
        ValueError) for an invalid parameter.
    ControllerUnavailableError
        The controller's module cannot be imported.
    TrajectoryOptimizationError
        A plan a controller starts from cannot be solved (no fallback).
    """
    cls = controller_class(name)
    build = _PARTS.get(name)
    if build is None:
        return cls(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
    if not isinstance(plant, PlantParams):
        raise TypeError(f"plant must be a PlantParams, got {type(plant).__name__}")
    kw = dict(dt=positive("dt (control period)", dt, "s"), force_limit=positive("force_limit", force_limit, "N"),
              rail_length=None if rail_length is None else positive("rail_length", rail_length, "m"))
    # the controller's own parameters are checked first: a typo is reported before any plan is solved
    _settings(name, params, plant, kw["dt"])
    return cls(plant, params, **kw, **build(params, plant, kw))
