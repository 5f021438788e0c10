"""Controllers by name: the list the controller node offers, and one factory.

Every controller class has the constructor
``(plant, params, *, dt, force_limit, rail_length=None)`` (see
:class:`cartpend_control.base.Controller`).  Classes are imported on first use,
so that a controller with heavy dependencies (CasADi for ``trajopt_swingup`` and
``nmpc``) costs nothing until it is chosen.
"""
from __future__ import annotations

import importlib
from typing import Any, Mapping

from cartpend_sim.model.params import PlantParams

from .base import Controller

__all__ = ["CONTROLLERS", "ControllerUnavailableError", "controller_class", "make_controller"]

#: name -> (module, class); the order is the order of increasing complexity
_CLASSES: dict[str, tuple[str, str]] = {
    "pid_cart": ("cartpend_control.pid", "PIDCart"),
    "lqr_hanging": ("cartpend_control.lqr", "LQRHanging"),
    "lqr_upright": ("cartpend_control.lqr", "LQRUpright"),
    "energy_swingup": ("cartpend_control.swingup", "EnergySwingup"),
    "trajopt_swingup": ("cartpend_control.trajopt", "TrajoptSwingup"),
    "tip_tracking": ("cartpend_control.tip_tracking", "TipTracking"),
    "nmpc": ("cartpend_control.nmpc", "NMPC"),
    "nmpc_rti": ("cartpend_control.nmpc_rti", "NMPCRTI"),
    "replan_swingup": ("cartpend_control.replan", "ReplanSwingup"),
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


def make_controller(name: str, params: Mapping[str, Any], plant: PlantParams, *, dt: float,
                    force_limit: float, rail_length: float | None = None) -> Controller:
    """Build controller ``name`` for ``plant``.

    Parameters
    ----------
    name : str               one of :data:`CONTROLLERS`
    params : Mapping         flat ROS-style parameters (``pid_cart.kp``, ``lqr_upright.q``, ...);
                             keys of other controllers and of the plant are ignored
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
    """
    cls = controller_class(name)
    return cls(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length)
