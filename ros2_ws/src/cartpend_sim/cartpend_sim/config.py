"""The simulator's settings and their rules, without ROS.

:data:`SIM_PARAMS` is the one definition of each setting of the ``simulator`` node apart from ``plant.*``
(default, unit, bounds, start-up only; docs/parameters.md is generated from it), :class:`SimConfig` a
validated set of them with the rules between settings, and :func:`check_plant_for_simulation` the
simulator's own rules on a plant.  :func:`split_changes` sorts a parameter change of the node into plant
and simulator changes, :func:`describe_changes` says what changed.  Every error is a :class:`ConfigError`
naming the parameter, the rule and the value.  :mod:`cartpend_sim.sim_core` uses them (and exports them
under its own name too).
"""
from __future__ import annotations

import math
from dataclasses import make_dataclass
from typing import Any, Callable, Iterable, Mapping

from .model.params import PLANT_PREFIX, ParameterError, PlantParams
from .schema import Param

__all__ = ["ConfigError", "GRAVITY_MAX", "MODES", "PLANT_MASS_MAX", "REALTIME_SCHEDULERS", "SIM_PARAMS",
           "SimConfig", "check_plant_for_simulation", "checked_state", "describe_changes", "split_changes"]

MODES = ("realtime", "lockstep")
REALTIME_SCHEDULERS = ("thread", "timer")


class ConfigError(ParameterError):
    """An invalid simulator parameter; the message names it, the rule and the value."""


PLANT_MASS_MAX = 1e6                         # kg: total moving mass the simulator takes (end-stop stiffness)
GRAVITY_MAX = 1000.0                         # m/s^2: 100 g; beyond it RK4 at any sensible rate is unstable

#: The simulator's settings (its parameters apart from ``plant.*``): the one place each is defined.  The
#: bounds keep every derived quantity (step counts, timer periods, noise samples) finite and meaningful;
#: the rules between settings are SimConfig's.  docs/parameters.md is generated from this table.
SIM_PARAMS: dict[str, Param] = {
    "mode": Param("realtime", "", "realtime: paced by the wall clock; lockstep: advances one control period "
                  "per answering command", kind="str", choices=MODES, read_only=True),
    "physics_rate": Param(1000.0, "Hz", "RK4 steps per simulated second", low=10.0, high=100_000.0,
                          read_only=True),
    "publish_rate": Param(500.0, "Hz", "states per simulated second (the control period is 1/publish_rate); "
                          "at most physics_rate, which it divides into a whole number of RK4 steps",
                          low=1.0, high=100_000.0, read_only=True),
    "force_limit": Param(40.0, "N", "largest actuator force magnitude", low=0.0, low_open=True, high=100_000.0),
    "rail_length": Param(1.0, "m", "total cart travel centred on q1 = 0; end stops at +-rail_length/2",
                         low=0.0, low_open=True, high=100.0),
    "command_timeout": Param(0.1, "s", "a force command holds this long (simulated time), then the force is 0 "
                             "(watchdog); at least one control period", low=0.0, low_open=True, high=3600.0),
    "initial_state": Param((0.0,) * 6, "m, rad, rad, m/s, rad/s, rad/s", "[q1 q2 q3 q1d q2d q3d] at start "
                           "and on a plain reset", kind="vector", length=6),
    "end_stops": Param(True, "", "rail end stops (a stiff spring-damper) on or off", kind="bool"),
    "sensor_noise_std": Param((0.0,) * 6, "state units", "std of zero-mean Gaussian noise on each published "
                              "state component (the true state is never perturbed); one number for all",
                              kind="vector", length=6, low=0.0, high=10.0, broadcast=True),
    "noise_seed": Param(0, "", "seed of the sensor noise generator (numpy PCG64)", kind="int", low=0,
                        read_only=True),
    "command_delay": Param(0.0, "s", "actuator transport delay: a command takes effect this long after it "
                           "arrives; a whole number of physics steps", low=0.0, high=5.0),
    "status_rate": Param(10.0, "Hz", "simulator/status rate, wall time", low=0.1, high=1000.0, read_only=True),
    "diagnostics_rate": Param(2.0, "Hz", "/diagnostics rate, wall time", low=0.1, high=1000.0, read_only=True),
    "realtime_priority": Param(0, "", "0: normal scheduling; 1..99: SCHED_FIFO priority of the threads that "
                               "pace realtime mode (needs the permission, e.g. ulimit -r)", kind="int", low=0,
                               high=99, read_only=True),
    "realtime_scheduler": Param("thread", "", "what paces realtime mode: thread (sleeps to absolute "
                                "deadlines) or timer (an executor timer at physics_rate)", kind="str",
                                choices=REALTIME_SCHEDULERS, read_only=True),
    "max_catchup": Param(0.1, "s", "realtime: the most simulated time made up at one tick after the loop "
                         "fell behind (whole control periods, at least one); the rest is dropped, a slip "
                         "counted in /diagnostics", low=0.0, low_open=True, high=10.0, read_only=True),
    "max_realtime_factor": Param(0.0, "", "lockstep: 0 = unpaced; else at least 0.01: simulated time never "
                                 "runs faster than this many simulated seconds per wall second", low=0.0,
                                 high=1000.0, read_only=True),
}


def check_plant_for_simulation(plant: PlantParams, names: Iterable[str] = ()) -> None:
    """The simulator's own rules on a (valid) plant: gravity at most ``GRAVITY_MAX`` (a gravity of
    1e308 was accepted and made every state non-finite), and the total moving mass M at most
    ``PLANT_MASS_MAX`` (the end stops are a spring of stiffness M (2 pi 50 Hz)^2, which must be finite).

    Raises
    ------
    ConfigError
        Naming the changed ``plant.*`` parameters (``names``) and the rule.
    """
    total = float(plant.mass.M)
    if not plant.gravity <= GRAVITY_MAX:
        raise ConfigError(f"plant.gravity must be within [0, {GRAVITY_MAX:g}] m/s^2 for the simulator, "
                          f"got {plant.gravity:g} m/s^2")
    if not (math.isfinite(total) and 0 < total <= PLANT_MASS_MAX):
        which = ", ".join(f"plant.{n}" for n in names) or "the plant.* parameters"
        raise ConfigError(f"{which}: the total moving mass plant.cart_mass + plant.bob_mass + arm masses "
                          f"must be within (0, {PLANT_MASS_MAX:g}] kg for the simulator, got {total:g} kg")


def checked_state(name: str, value: Any) -> tuple[float, ...]:
    """A state [q1 q2 q3 q1d q2d q3d], checked as ``initial_state`` is, named ``name``."""
    try:
        return tuple(SIM_PARAMS["initial_state"].check(name, value).tolist())
    except ParameterError as exc:
        raise ConfigError(str(exc)) from None


class _SimConfigBase:
    """Simulator settings (the node's parameters apart from ``plant.*``), validated on construction.

    One field per entry of :data:`SIM_PARAMS` (the meaning, unit, bounds and default of each are there,
    and in docs/parameters.md); each is checked by its entry, then the rules between settings:
    ``publish_rate <= physics_rate`` and dividing it into a whole number of RK4 steps, ``command_timeout``
    at least one control period, ``command_delay`` a whole number of physics steps, ``initial_state``
    within the end stops, ``max_realtime_factor`` 0 or at least 0.01.  Lists are tuples; a
    ``sensor_noise_std`` of one number stands for all six.

    Raises
    ------
    ConfigError
        With the name, the rule and the value, e.g. ``force_limit must be > 0 N, got 0``.
    """

    def __post_init__(self) -> None:
        for name, spec in SIM_PARAMS.items():
            try:
                value = spec.check(name, getattr(self, name))
            except ParameterError as exc:
                raise ConfigError(str(exc)) from None
            object.__setattr__(self, name, tuple(value.tolist()) if spec.kind == "vector" else value)
        if self.publish_rate > self.physics_rate:
            raise ConfigError(f"publish_rate must be <= physics_rate = {self.physics_rate:g} Hz, "
                              f"got {self.publish_rate:g} Hz")
        ratio = self.physics_rate / self.publish_rate
        if abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ConfigError(
                f"physics_rate / publish_rate must be a whole number of RK4 steps per control period, "
                f"got {self.physics_rate:g} / {self.publish_rate:g} = {ratio:.6g}")
        if self.command_timeout < 1.0 / self.publish_rate * (1 - 1e-9):
            raise ConfigError(
                f"command_timeout must be at least one control period 1/publish_rate = "
                f"{1.0 / self.publish_rate:g} s, got {self.command_timeout:g} s")
        x0 = self.initial_state
        if self.end_stops and abs(x0[0]) > self.rail_length / 2:
            raise ConfigError(f"initial_state q1 = {x0[0]:g} m lies beyond the end stops (end_stops true) at "
                              f"+-rail_length/2 = +-{self.rail_length / 2:g} m")
        steps = self.command_delay * self.physics_rate
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"command_delay must be a whole number of physics steps "
                              f"1/physics_rate = {1.0 / self.physics_rate:g} s, got {self.command_delay:g} s")
        rtf = self.max_realtime_factor
        if rtf != 0.0 and not 0.01 <= rtf:
            raise ConfigError(f"max_realtime_factor must be 0 (unpaced) or within [0.01, "
                              f"{SIM_PARAMS['max_realtime_factor'].high:g}] (sim seconds per wall second), "
                              f"got {rtf:g}")

    # ------------------------------------------------------------------
    @property
    def substeps(self) -> int:
        """RK4 steps per control period."""
        return int(round(self.physics_rate / self.publish_rate))

    @property
    def delay_steps(self) -> int:
        """``command_delay`` in physics steps."""
        return int(round(self.command_delay * self.physics_rate))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(SIM_PARAMS)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "SimConfig":
        """From ``{name: value}``; unknown names are an error."""
        unknown = sorted(set(values) - set(cls.names()))
        if unknown:
            raise ConfigError(f"unknown simulator parameter(s) {', '.join(unknown)}; "
                              f"valid names: {', '.join(cls.names())}")
        return cls(**values)

    def to_mapping(self) -> dict[str, Any]:
        return {n: getattr(self, n) for n in self.names()}


#: The simulator settings: one field per entry of SIM_PARAMS (see _SimConfigBase).
SimConfig = make_dataclass("SimConfig", [(n, Any, p.default) for n, p in SIM_PARAMS.items()],
                           bases=(_SimConfigBase,), frozen=True)
SimConfig.__module__ = __name__
SimConfig.__doc__ = _SimConfigBase.__doc__


def split_changes(changes: Mapping[str, Any], known_elsewhere: Callable[[str], bool] = lambda name: False
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    """A parameter change of the simulator node, ``{full name: value}``, as ``(plant changes, simulator
    changes)``: ``plant.*`` names without the prefix, and the names of :data:`SIM_PARAMS`.  Names that are
    neither but ``known_elsewhere`` (a parameter every ROS node has, such as ``use_sim_time``) are left out.

    Raises
    ------
    ConfigError
        For an unknown name, listing the valid ones.
    """
    plant_names = PlantParams.names()
    plant, config = {}, {}
    for name, value in changes.items():
        if name.startswith(PLANT_PREFIX):
            if name[len(PLANT_PREFIX):] not in plant_names:
                raise ConfigError(f"unknown plant parameter {name}; valid names: "
                                  f"{', '.join(PLANT_PREFIX + n for n in plant_names)}")
            plant[name[len(PLANT_PREFIX):]] = value
        elif name in SIM_PARAMS:
            config[name] = value
        elif not known_elsewhere(name):
            raise ConfigError(f"unknown parameter {name}; the simulator's parameters are "
                              f"{', '.join(SIM_PARAMS)} and plant.* ({', '.join(plant_names)})")
    return plant, config


def describe_changes(plant_changes: Mapping[str, Any], config_changes: Mapping[str, Any]) -> str:
    """``plant.bob_mass=0.3, force_limit=10.0``: the changes of :func:`split_changes`, by full name."""
    full = {**{PLANT_PREFIX + k: v for k, v in plant_changes.items()}, **config_changes}
    return ", ".join(f"{k}={v}" for k, v in full.items())
