"""The one controller interface of cartpend, and its parameter handling.

A controller maps (time, full state) to a cart force::

    ctrl = SomeController(plant, params, dt=0.005, force_limit=40.0, rail_length=1.0)
    ctrl.reset(t0, x0)
    f = ctrl(t, x)          # N, already limited to +-force_limit
    ctrl.status()           # ControllerStatus(controller, phase, energy_error, saturated, message)

Conventions
-----------
* State ``x = [q1, q2, q3, q1', q2', q3']`` in SI units: cart position (m) on
  the rail, shoulder angle q2 from the downward vertical (rad), elbow angle q3
  relative to arm 1 (rad), and their rates.  Time in s.
* A controller is called at a fixed control period ``dt`` (s) and its output is
  held constant until the next call (zero-order hold).  It is deterministic and
  holds its own internal state (integrators, filters, phase); ``reset`` clears
  it.
* Parameters come from a flat ROS-style mapping with controller-prefixed names
  (``pid_cart.kp``, ``lqr_upright.q``, ...), each specified by a
  :class:`cartpend_sim.schema.Param` in the controller's ``PARAMS`` table (the one
  schema: the same entries give the controller node's typed ROS parameters and
  docs/parameters.md).  Keys under other prefixes are
  ignored (one file configures every controller and the plant); an unknown name
  under the controller's own prefix, or an invalid value, raises
  :class:`ParameterError` with the list of valid names or the rule.

Never imports rclpy: the controller node is a thin adapter around this.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from cartpend_sim.model.params import ParameterError, PlantParams
from cartpend_sim.schema import Param, positive, validate

__all__ = [
    "Controller",
    "ControllerStatus",
    "Param",
    "ParameterError",
    "PHASES",
    "parse_params",
    "rail_danger",
]

#: phases a controller may report (controller-specific subsets)
PHASES = ("idle", "swingup", "catch", "balance", "tracking", "fault")


@dataclass(frozen=True)
class ControllerStatus:
    """What a controller reports about itself after its last call.

    Attributes
    ----------
    controller : str      name of the controller (``Controller.name``)
    phase : str           one of :data:`PHASES`
    energy_error : float  J, pendulum energy minus its target (swing-up); NaN
                          where not meaningful
    saturated : bool      the last requested force exceeded +-force_limit
    message : str         a short human-readable note ("" if none)
    """

    controller: str
    phase: str
    energy_error: float = math.nan
    saturated: bool = False
    message: str = ""


def parse_params(prefix: str, specs: Mapping[str, Param], params: Mapping[str, Any],
                 plant: PlantParams, dt: float) -> dict[str, Any]:
    """Read the ``prefix.*`` entries of a flat parameter mapping (:func:`cartpend_sim.schema.validate`).

    Parameters
    ----------
    prefix : str                 controller name, e.g. ``"pid_cart"``
    specs : mapping name -> Param (names without the prefix)
    params : flat mapping        e.g. ``{"pid_cart.kp": 50.0, "plant.cart_mass": 1.2}``
    plant, dt                    for defaults derived from the plant and the period

    Returns
    -------
    dict name -> value (without the prefix), every name in ``specs`` present.

    Raises
    ------
    ParameterError
        For an unknown ``prefix.*`` name (listing the valid names) or a value
        that breaks its rule.
    """
    return validate(specs, params, prefix=prefix + ".", plant=plant, dt=dt, what=f"{prefix} ")


def rail_danger(x, rail_half: float, rail_guard: float, accel_max: float, tracking: bool) -> str:
    """Why the cart at state x is in danger of a rail end ("" if it is not): within ``rail_guard`` of
    it, or moving towards it too fast to stop before it (1 cm short).  The braking deceleration assumed,
    as a fraction of ``accel_max`` = force_limit / M: 0.9 while ``tracking`` a plan (which decelerates
    the cart itself, at up to its force bound), 0.6 while balancing (the LQR does not plan it)."""
    if not math.isfinite(rail_half):
        return ""
    decel = (0.9 if tracking else 0.6) * accel_max
    room = rail_half - abs(x[0])
    if room < rail_guard or (x[0] * x[3] > 0.0 and x[3] * x[3] >= 2.0 * decel * max(room - 0.01, 0.0)):
        return (f"cart {x[0]:+.3f} m at {x[3]:+.2f} m/s: within rail_guard {rail_guard:g} m of the rail "
                "end or unable to stop before it")
    return ""


class Controller(abc.ABC):
    """Base class of every cartpend controller.

    Subclasses set ``name`` (also their parameter prefix) and ``PARAMS``
    (name -> :class:`Param`, without the prefix), and implement ``reset`` and
    ``_control``; ``__call__`` validates the state, calls ``_control`` and
    applies the force limit.

    Parameters
    ----------
    plant : PlantParams
        The model the controller is designed from (nominal parameters).
    params : Mapping[str, Any]
        Flat ROS-style parameters; only ``<name>.*`` keys are read here.
    dt : float
        Control period, s (the controller is called every dt, output held).
    force_limit : float
        Actuator limit, N: the output is clipped to [-force_limit, force_limit].
    rail_length : float or None
        Total rail travel, m, centred on q1 = 0 (None: unbounded rail).

    Attributes
    ----------
    params : dict     the resolved parameters (defaults filled in), no prefix
    """

    name: ClassVar[str] = ""
    PARAMS: ClassVar[Mapping[str, Param]] = {}
    #: False for a controller whose force ignores the state (``hold``): nothing is predicted for it
    needs_state: ClassVar[bool] = True

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None):
        if not isinstance(plant, PlantParams):
            raise TypeError(f"plant must be a PlantParams, got {type(plant).__name__}")
        self.plant = plant
        self.dt = positive("dt (control period)", dt, "s")
        self.force_limit = positive("force_limit", force_limit, "N")
        self.rail_length = None if rail_length is None else \
            positive("rail_length", rail_length, "m")
        self.params = parse_params(self.name, self.PARAMS, params, plant, self.dt)
        self._phase = "idle"
        self._saturated = False
        self._message = ""
        self._energy_error = math.nan
        self._energy_of = None          # (state, target energy): the energy error, computed when asked

    # -- the interface -------------------------------------------------
    @abc.abstractmethod
    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Clear the internal state (integrators, filters, phase) for a run
        that starts at time t0 (s) from state x0 (6,)."""

    def __call__(self, t: float, x: np.ndarray) -> float:
        """Cart force (N) for state x (6,) at time t (s), within +-force_limit."""
        x = np.asarray(x, dtype=float)
        if x.shape != (6,):
            raise ValueError(f"state must have shape (6,) [q1 q2 q3 q1' q2' q3'], got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"state must be finite, got {x}")
        return self.limit(self._control(float(t), x))

    def set_realtime(self, flag: bool, priority: int = 0) -> None:
        """Tell the controller how it is run; the default does nothing.

        ``priority`` (real time only): the SCHED_FIFO priority for background work such as a
        planner process (0: normal scheduling); the node gives one below its control path's.

        ``False`` (the default state of every controller): offline simulation, tests,
        lockstep over topics -- the output must be a deterministic function of the calls'
        (t, x), so a controller with background work (a planner thread) may block a call
        until that work is done.  ``True``: the controller node in real time -- a call must
        never wait for background work (it uses what is ready and holds otherwise).  The node
        calls it after construction and before the first ``reset``.
        """

    def status(self) -> ControllerStatus:
        """Phase, energy error, saturation and a message after the last call."""
        if self._energy_of is not None:
            from cartpend_sim.model import dynamics

            x, target = self._energy_of
            self._energy_of = None
            self._energy_error = float(dynamics.total_energy(self.plant, x)) - target
        return ControllerStatus(self.name, self._phase, float(self._energy_error),
                                bool(self._saturated), self._message)

    @property
    def saturated(self) -> bool:
        """Whether the last call's request exceeded the force limit (cheaper than ``status()``)."""
        return self._saturated

    # -- for subclasses ------------------------------------------------
    def _energy_error_at(self, x: np.ndarray, target: float) -> None:
        """Report total_energy(x) - target (J) as the energy error; computed only when ``status()`` is
        asked (the node asks at status_rate, not at every control step: 8 % of its CPU otherwise)."""
        self._energy_of = (np.array(x, dtype=float), target)   # a copy: the caller may reuse its array

    @abc.abstractmethod
    def _control(self, t: float, x: np.ndarray) -> float:
        """Requested force (N) before the actuator limit."""

    def limit(self, u: float) -> float:
        """Clip u (N) to +-force_limit and record saturation."""
        u = float(u)
        if not math.isfinite(u):
            raise FloatingPointError(f"{self.name}: non-finite force request {u!r}")
        self._saturated = abs(u) > self.force_limit
        return min(max(u, -self.force_limit), self.force_limit)

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """Full parameter names (``<name>.<param>``) this controller reads itself."""
        return tuple(f"{cls.name}.{n}" for n in cls.PARAMS)

    @classmethod
    def default_params(cls, plant: PlantParams, dt: float) -> dict[str, Any]:
        """Full name -> default value for this plant and period (for declaring ROS parameters)."""
        return {f"{cls.name}.{n}": spec.resolve_default(plant, dt) for n, spec in cls.PARAMS.items()}
