"""The simulator's physics core, without ROS.

:class:`SimCore` is everything the ``simulator`` node does apart from talking to ROS: it holds the plant
parameters and the simulator configuration, the state and the simulated time, the force command and its
watchdog, the force limit, the rail end stops, optional sensor noise and command delay, the lockstep
protocol (which command may advance the simulation) and the halt on a non-finite state.  The node
(:mod:`cartpend_sim.nodes.simulator`) turns messages into calls of this class and its properties back
into messages; this module never imports rclpy, so all of it is tested without ROS
(``tests/unit/test_sim_core.py``).

Time
----
Simulated time is an integer count ``k`` of physics steps of ``h = 1 / physics_rate`` (s) since the core
was made; it never runs backwards (a reset keeps the clock).  :meth:`SimCore.time_ns` gives it in
integer nanoseconds, which is what message stamps carry, so that stamps compare exactly.  A *control
period* is ``substeps = physics_rate / publish_rate`` physics steps (an integer, checked); the node
publishes the state once per control period, at sim times that are multiples of ``1 / publish_rate``.

Force path, at every physics step from t_k to t_k + h
-----------------------------------------------------
1. commands whose delay has elapsed take effect (``command_delay``, a whole number of physics steps);
2. watchdog: a command holds until ``command_timeout`` (s, simulated time) after it took effect, then
   the force is zero and the watchdog is *tripped* until a new command takes effect;
3. force limit: the applied force is the held command clipped to +-``force_limit`` (N);
4. one classical RK4 step with the force held, rail end stops included
   (:class:`cartpend_sim.integrate.stepper.EndStops`);
5. a non-finite state halts the core: the last finite state is kept, nothing advances until
   :meth:`SimCore.reset`.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, make_dataclass, replace
from fractions import Fraction
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .integrate.stepper import EndStops
from .model import dynamics
from .model.params import ParameterError, PlantParams
from .schema import Param, positive

__all__ = [
    "ConfigError",
    "SimConfig",
    "SimCore",
    "CommandResult",
    "RealtimeSchedule",
    "LockstepPacer",
    "sleep_until_ns",
    "WATCHDOG_WAITING",
    "WATCHDOG_OK",
    "WATCHDOG_TRIPPED",
]

MODES = ("realtime", "lockstep")
REALTIME_SCHEDULERS = ("thread", "timer")

# Watchdog states.
WATCHDOG_WAITING = "waiting"   # no command since the start or the last reset: force 0
WATCHDOG_OK = "ok"             # a command holds
WATCHDOG_TRIPPED = "tripped"   # the last command expired (or the lockstep watchdog fired): force 0


class ConfigError(ParameterError):
    """An invalid simulator parameter; the message names it, the rule and the value."""


# --------------------------------------------------------------------------------------------------
# Configuration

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


def _state6(name: str, value: Any) -> tuple[float, ...]:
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


# --------------------------------------------------------------------------------------------------
# The stepper: one RK4 step of the compiled kernel (numba is a pinned dependency of the project).

def _make_stepper(p: PlantParams, end_stops: EndStops | None):
    """RK4 stepper ``(x, force, h) -> x_next`` of :mod:`cartpend_sim.model.fast` for this plant and these
    end stops (None: none); its ``name`` is ``"numba"``.  The kernel is loaded at once (~1 s the first
    time, from numba's disk cache afterwards), not in the first step of the loop."""
    from .model import fast    # here: numba takes ~0.4 s to import, which readers of the config do not pay

    packed = fast.pack(p, end_stops)
    kernel = fast.rk4_step

    def step(x, force, h, packed=packed, kernel=kernel):
        return kernel(packed, x, force, h)

    step.name = "numba"
    step(np.zeros(6), 0.0, 1e-3)
    return step


# --------------------------------------------------------------------------------------------------

ANSWER_GAP_HISTORY = 32     # realtime: gaps (control periods) between answered states averaged
ANSWER_GAP_MIN_HISTORY = 8  # ... before missed answers are estimated
ANSWER_GAP_FACTOR = 1.6     # a gap longer than this times the mean recent gap means answers were missed


class CommandResult:
    """What :meth:`SimCore.apply_command` did with a command."""

    ACCEPTED = "accepted"
    REJECTED_NONFINITE = "rejected_nonfinite"  # NaN or infinite force: ignored, counted
    STALE = "stale"                            # lockstep: stamp is not the latest state's: ignored
    DUPLICATE = "duplicate"                    # lockstep: a second answer to the latest state: ignored
    HALTED = "halted"                          # the core is halted: ignored until a reset


@dataclass
class Counters:
    """Event counts since the core was made (not cleared by a reset)."""

    rejected_nonfinite: int = 0
    stale: int = 0
    duplicate: int = 0
    accepted: int = 0
    watchdog_trips: int = 0
    saturated_steps: int = 0
    contact_steps: int = 0
    halts: int = 0
    resets: int = 0
    missed: int = 0          # states that never got their command (lockstep: advanced unanswered by the
                             # watchdog; realtime: estimated from gaps in the answered stamps)
    out_of_order: int = 0    # realtime: a command answering an older state than one answered before
    off_grid: int = 0        # realtime: a command stamped with no published state's stamp (or a future one)

    @property
    def rejected(self) -> int:
        """Commands rejected: non-finite plus stale."""
        return self.rejected_nonfinite + self.stale


class SimCore:
    """State, time and force path of the simulated cart with a double pendulum.

    Parameters
    ----------
    plant : PlantParams
        The plant.
    config : SimConfig
        Simulator settings.

    Lockstep protocol (``config.mode == "lockstep"``)
    -------------------------------------------------
    The latest state x_k at sim time t_k (:attr:`time_ns`) waits for *its* command: one whose stamp is
    exactly ``time_ns``.  :meth:`apply_command` with that stamp accepts it and marks the state
    *answered*; a command with any other stamp is *stale* (counted, ignored) and a second one with the
    same stamp a *duplicate* (ignored).  The node then calls :meth:`advance_period` (one control
    period) when :attr:`ready_to_advance`.  :meth:`trip_watchdog` lets the node free-run with zero
    force when no answer comes (the node measures that in wall time).  In ``realtime`` mode every
    finite command is accepted whatever its stamp.
    """

    def __init__(self, plant: PlantParams, config: SimConfig):
        if not isinstance(plant, PlantParams):
            raise TypeError(f"plant must be a PlantParams, got {type(plant).__name__}")
        if not isinstance(config, SimConfig):
            raise TypeError(f"config must be a SimConfig, got {type(config).__name__}")
        check_plant_for_simulation(plant)
        self._install(plant, config)
        self._rng = np.random.Generator(np.random.PCG64(config.noise_seed))
        self._k = 0                      # physics steps since construction (the clock)
        self._steps = 0                  # physics steps since the last reset
        self.counters = Counters()
        self._x = np.array(config.initial_state, dtype=float)
        self._halted = False
        self.halt_reason = ""
        self._clear_command()
        self.paused = False
        self._answered = False           # lockstep: the latest state has its command
        self._last_answered_ns = None    # lockstep: stamp of the previous answered state
        self._last_answer_period = None  # realtime: control period index of the newest answered state
        self._answer_gaps: deque[int] = deque(maxlen=ANSWER_GAP_HISTORY)   # realtime: recent regular gaps

    # ------------------------------------------------------------------ configuration
    def _install(self, plant: PlantParams, config: SimConfig) -> None:
        stops = EndStops.for_plant(plant, config.rail_length) if config.end_stops else None
        stepper = _make_stepper(plant, stops)
        # everything is built first, then swapped in one go
        self.plant, self.config, self.end_stops, self._stepper = plant, config, stops, stepper
        self._h = 1.0 / config.physics_rate
        self._rate = Fraction(config.physics_rate).limit_denominator(1_000_000)
        ns = Fraction(1_000_000_000) / self._rate
        self._ns_per_step = int(ns) if ns.denominator == 1 else None   # exact integer ns per step
        self._timeout_steps = config.command_timeout * config.physics_rate
        self._noise = np.array(config.sensor_noise_std) if any(config.sensor_noise_std) else None

    @property
    def stepper_name(self) -> str:
        """``"numba"``: the compiled RK4 of :mod:`cartpend_sim.model.fast`."""
        return self._stepper.name

    def validate_changes(self, plant_changes: Mapping[str, Any] | None = None,
                         config_changes: Mapping[str, Any] | None = None) -> tuple[PlantParams, SimConfig]:
        """The new (plant, config) for these changes, validated; nothing is applied.

        Raises
        ------
        ConfigError, ParameterError
            With the reason, e.g. a start-up-only setting or an invalid value.
        """
        config_changes = dict(config_changes or {})
        for name, value in config_changes.items():
            spec = SIM_PARAMS.get(name)
            if spec is not None and spec.read_only and value != getattr(self.config, name):
                raise ConfigError(f"{name} is read at start-up only; restart the simulator to change it")
        plant = self.plant.replace(**dict(plant_changes or {})) if plant_changes else self.plant
        if plant_changes:
            check_plant_for_simulation(plant, plant_changes)
        unknown = sorted(set(config_changes) - set(SimConfig.names()))
        if unknown:
            raise ConfigError(f"unknown simulator parameter(s) {', '.join(unknown)}")
        config = replace(self.config, **config_changes) if config_changes else self.config
        # Only a change that moves the end stops (a new rail_length, or end stops switched on) is checked
        # against the cart: a cart resting in a stop must not block every other change.
        stops_move = config.end_stops and (config.rail_length != self.config.rail_length
                                           or not self.config.end_stops)
        if stops_move and abs(self._x[0]) > config.rail_length / 2:
            what = (f"rail_length = {config.rail_length:g} m" if config.rail_length != self.config.rail_length
                    else "end_stops = true")
            raise ConfigError(f"{what} would leave the cart (q1 = {self._x[0]:.4g} m) beyond an end stop at "
                              f"+-{config.rail_length / 2:g} m; move it first (simulator/reset)")
        return plant, config

    def set_params(self, plant_changes: Mapping[str, Any] | None = None,
                   config_changes: Mapping[str, Any] | None = None) -> None:
        """Change plant and/or simulator parameters atomically, between steps.

        The full new parameter set is validated first; on any error nothing changes.  Start-up-only
        settings (``read_only`` in ``SIM_PARAMS``) cannot change.  A new ``initial_state`` is used by the
        next plain reset; ``command_delay`` applies to commands that arrive afterwards.
        """
        try:
            plant, config = self.validate_changes(plant_changes, config_changes)
            self._install(plant, config)   # builds everything first, swaps it in only at the end
        except ParameterError:
            raise
        except (ArithmeticError, ValueError) as exc:   # e.g. an overflow deriving the plant's quantities
            names = [f"plant.{n}" for n in (plant_changes or {})] + list(config_changes or {})
            values = ", ".join(f"{n} = {v!r}" for n, v in zip(names, [*(plant_changes or {}).values(),
                                                                      *(config_changes or {}).values()]))
            raise ConfigError(f"{values}: the simulator's quantities derived from it are not finite "
                              f"({type(exc).__name__}: {exc}); parameters must be physically sensible") from None

    # ------------------------------------------------------------------ time and state
    @property
    def time(self) -> float:
        """Simulated time of the current state, s."""
        return self._k * self._h

    @property
    def time_ns(self) -> int:
        """Simulated time of the current state, integer ns (exact; what stamps carry)."""
        return self.step_time_ns(self._k)

    def step_time_ns(self, k: int) -> int:
        """Simulated time of physics step ``k``, integer ns."""
        if self._ns_per_step is not None:
            return k * self._ns_per_step
        return round(Fraction(k * 1_000_000_000) / self._rate)

    @property
    def total_steps(self) -> int:
        """Physics steps since the core was made (the clock)."""
        return self._k

    @property
    def steps(self) -> int:
        """Physics steps since the last reset."""
        return self._steps

    @property
    def control_periods(self) -> int:
        """Whole control periods since the core was made (``total_steps // substeps``)."""
        return self._k // self.config.substeps

    @property
    def state(self) -> np.ndarray:
        """True state [q1 q2 q3 q1' q2' q3'] (m, rad, rad, m/s, rad/s, rad/s); a copy."""
        return self._x.copy()

    @property
    def halted(self) -> bool:
        return self._halted

    def measure(self) -> np.ndarray:
        """The state as the sensors report it: the true state plus seeded Gaussian noise (if any)."""
        if self._noise is None:
            return self._x.copy()
        with np.errstate(all="ignore"):   # the node checks the result before publishing
            return self._x + self._noise * self._rng.standard_normal(6)

    def tip_position(self) -> tuple[float, float]:
        """Position of the bob B (x, y) in ``world`` (m, y up, pivot C at height 0), true state.

        r_B = [q1 + L1 sin q2 + L2 sin(q2+q3), -(L1 cos q2 + L2 cos(q2+q3))] (docs/model.md), evaluated with
        scalar math (this runs at every published state; ``kinematics.tip_position`` is the batched
        reference and the unit tests check that the two agree).
        """
        q1, q2, q3 = float(self._x[0]), float(self._x[1]), float(self._x[2])
        L1, L2 = self.plant.link1_length, self.plant.link2_length
        return (q1 + L1 * math.sin(q2) + L2 * math.sin(q2 + q3), -(L1 * math.cos(q2) + L2 * math.cos(q2 + q3)))

    def energy(self) -> float:
        """Total mechanical energy of the true state, J (``dynamics.total_energy``)."""
        with np.errstate(all="ignore"):   # a huge (finite) state may overflow: the node checks the result
            return float(dynamics.total_energy(self.plant, self._x))

    @property
    def rail_contact(self) -> bool:
        """The cart is pressing into an end stop."""
        return self.end_stops is not None and bool(abs(self._x[0]) > self.end_stops.half_length)

    # ------------------------------------------------------------------ commands
    def _clear_command(self) -> None:
        self._cmd: float | None = None   # held command (N), before the limit
        self._cmd_k = 0                  # physics step at which it took effect
        self._pending: deque[tuple[int, float]] = deque()   # (effective step, force)
        self.watchdog = WATCHDOG_WAITING
        self.commanded_force = 0.0       # last force received (N), before the limit
        self.applied_force = 0.0         # force applied over the last step (N), after the limit
        self.saturated = False           # the held command exceeds the limit

    def apply_command(self, force: float, stamp_ns: int | None = None) -> str:
        """Take a force command (N) from the controller.

        Parameters
        ----------
        force : float
            Requested horizontal force on the cart, N.  Non-finite values are rejected.
        stamp_ns : int or None
            The command's header stamp in ns of simulated time.  In lockstep mode it must equal
            :attr:`time_ns` (the stamp of the latest state); ignored in realtime mode.

        Returns
        -------
        str
            A :class:`CommandResult` value.
        """
        try:
            force = float(force)
        except (TypeError, ValueError):
            force = math.nan
        if not math.isfinite(force):
            self.counters.rejected_nonfinite += 1
            return CommandResult.REJECTED_NONFINITE
        if self._halted:
            return CommandResult.HALTED
        if self.config.mode == "lockstep":
            now = self.time_ns
            if stamp_ns != now and stamp_ns != self._last_answered_ns:
                self.counters.stale += 1
                return CommandResult.STALE
            if self._answered or stamp_ns != now:
                self.counters.duplicate += 1
                return CommandResult.DUPLICATE
            self._answered = True
        else:
            self._note_answer(stamp_ns)
        self.counters.accepted += 1
        self.commanded_force = force
        self._pending.append((self._k + self.config.delay_steps, force))
        if self.config.delay_steps == 0:
            self._take_effect()
        return CommandResult.ACCEPTED

    def _note_answer(self, stamp_ns: int | None) -> None:
        """Realtime: count commands lost on the way (or states lost on the way to the controller) from the
        sequence of answered states.  A controller answers the latest state it has, at its own rate, so the
        answered stamps advance by a roughly constant number of control periods; a gap longer than
        ``ANSWER_GAP_FACTOR`` times the mean of the recent regular gaps counts ``round(gap / mean) - 1``
        missed answers.  Out-of-order and off-grid stamps are counted apart.  Commands are still accepted
        whatever their stamp (the realtime contract)."""
        if stamp_ns is None:
            return
        k = round(stamp_ns * 1e-9 * self.config.publish_rate) if abs(stamp_ns) < 1 << 62 else -1
        if not 0 <= k * self.config.substeps <= self._k or self.step_time_ns(k * self.config.substeps) != stamp_ns:
            self.counters.off_grid += 1
            return
        last = self._last_answer_period
        if last is not None and k < last:
            self.counters.out_of_order += 1
            return
        self._last_answer_period = k
        if last is None or k == last:
            return
        gap = k - last
        gaps = self._answer_gaps
        if len(gaps) >= ANSWER_GAP_MIN_HISTORY:
            mean = sum(gaps) / len(gaps)
            if gap > ANSWER_GAP_FACTOR * mean:
                self.counters.missed += max(1, round(gap / mean) - 1)
                return
        gaps.append(gap)

    def restart_answer_tracking(self) -> None:
        """Realtime: forget the answered-stamp sequence (the node calls it when its stamps jump, after a
        slip), so that answers to states stamped before the jump are not taken for a gap."""
        self._last_answer_period = None
        self._answer_gaps.clear()

    def _take_effect(self) -> None:
        while self._pending and self._pending[0][0] <= self._k:
            _, self._cmd = self._pending.popleft()
            self._cmd_k = self._k
            self.watchdog = WATCHDOG_OK
        if self._cmd is not None:
            self.saturated = abs(self._cmd) > self.config.force_limit

    def trip_watchdog(self) -> None:
        """Drop the held and pending commands: the force is zero until the next command (lockstep)."""
        if self.watchdog != WATCHDOG_TRIPPED:
            self.counters.watchdog_trips += 1
        self._cmd = None
        self._pending.clear()
        self.watchdog = WATCHDOG_TRIPPED
        self.saturated = False

    @property
    def watchdog_tripped(self) -> bool:
        return self.watchdog == WATCHDOG_TRIPPED

    @property
    def answered(self) -> bool:
        """Lockstep: the command answering the latest state has arrived."""
        return self._answered

    @property
    def ready_to_advance(self) -> bool:
        """Lockstep: answered, not paused, not halted."""
        return self._answered and not self.paused and not self._halted

    # ------------------------------------------------------------------ stepping
    def _force_for_step(self) -> float:
        if self._pending:
            self._take_effect()
        if self._cmd is not None and self._k - self._cmd_k >= self._timeout_steps - 1e-9:
            self._cmd = None
            self.watchdog = WATCHDOG_TRIPPED
            self.counters.watchdog_trips += 1
        if self._cmd is None:
            self.saturated = False
            return 0.0
        limit = self.config.force_limit
        self.saturated = abs(self._cmd) > limit
        return min(max(self._cmd, -limit), limit)

    def step(self, n: int = 1) -> int:
        """Integrate ``n`` physics steps (fewer if the state becomes non-finite).

        Returns
        -------
        int
            Steps taken.  A halted core takes none.
        """
        h, stepper = self._h, self._stepper
        for i in range(int(n)):
            if self._halted:
                return i
            u = self._force_for_step()
            try:
                x = stepper(self._x, u, h)
                finite = all(map(math.isfinite, x.tolist()))
            except (ArithmeticError, ValueError) as exc:  # e.g. math domain errors on inf
                x, finite = None, False
                self.halt_reason = f"{type(exc).__name__}: {exc}"
            if not finite:
                self._halt(x)
                return i
            self._x = x
            self._k += 1
            self._steps += 1
            self.applied_force = u
            if self.saturated:
                self.counters.saturated_steps += 1
            if self.end_stops is not None and abs(x[0]) > self.end_stops.half_length:
                self.counters.contact_steps += 1
        return int(n)

    def _halt(self, bad) -> None:
        self._halted = True
        self.counters.halts += 1
        t = (self._k + 1) * self._h
        shown = "" if bad is None else " " + np.array2string(np.asarray(bad, dtype=float), precision=4)
        why = f" ({self.halt_reason})" if self.halt_reason else ""
        self.halt_reason = (f"the state became non-finite at t = {t:.6g} s{why}{shown}; "
                            f"integration halted at the last finite state; reset to recover")
        self.applied_force = 0.0

    def advance_period(self, expect_answer: bool = True) -> int:
        """One control period (``substeps`` physics steps) with the held command; lockstep bookkeeping.

        Clears the *answered* mark: the new latest state waits for its own command.  Returns the
        physics steps taken (fewer than ``substeps`` only if the state became non-finite).  A state
        advanced without its answer counts as missed (``counters.missed``) unless ``expect_answer`` is
        false (``simulator/step`` while paused).
        """
        if not self._answered and expect_answer:
            self.counters.missed += 1
        if self._answered:
            self._last_answered_ns = self.time_ns
        self._answered = False
        return self.step(self.config.substeps)

    # ------------------------------------------------------------------ reset
    def reset(self, state: Sequence[float] | None = None, skip_steps: int = 0) -> None:
        """Replace the state (the configured ``initial_state`` if None); clear a halt and the command.

        The clock keeps running: ``skip_steps`` advances it without integrating (the node uses one
        control period in lockstep so that the reset state gets a stamp of its own).  The force is
        zero and the watchdog *waiting* until the next command.

        Raises
        ------
        ConfigError
            If ``state`` is not 6 finite numbers, or puts the cart beyond an end stop.
        """
        x = self.config.initial_state if state is None else _state6("state", state)
        if self.end_stops is not None and abs(x[0]) > self.end_stops.half_length:
            raise ConfigError(f"state q1 = {x[0]:g} m lies beyond the end stops at "
                              f"+-{self.end_stops.half_length:g} m")
        if int(skip_steps) < 0:
            raise ValueError(f"skip_steps must be >= 0, got {skip_steps}")
        self._x = np.array(x, dtype=float)
        self._halted = False
        self.halt_reason = ""
        self._clear_command()
        self._last_answered_ns = self.time_ns   # a late answer to the replaced state is a harmless duplicate
        self._answered = False
        self.restart_answer_tracking()
        self._k += int(skip_steps)
        self._steps = 0
        self.counters.resets += 1


# --------------------------------------------------------------------------------------------------

class RealtimeSchedule:
    """Steps owed by a fixed-rate loop anchored at an absolute start time (no drift).

    ``owed(now)`` is the number of steps that should have been taken by ``now`` minus those already
    taken, so that late ticks catch up and the long-run rate is exactly ``rate``.  At most
    ``max_catchup`` steps are owed at once; when the loop falls further behind (the machine stalled),
    the schedule *slips*: the excess is dropped, counted in ``slipped``, and the anchor moves so that
    later ticks do not try to make it up.

    Parameters
    ----------
    rate : float
        Steps per second, Hz.
    max_catchup : int
        Largest number of steps owed at one tick.
    quantum : int
        Slips drop a whole multiple of this many steps (the node uses one control period, so that
        published states stay whole control periods apart).
    """

    def __init__(self, rate: float, max_catchup: int, quantum: int = 1):
        positive("rate", rate, "Hz")
        if int(max_catchup) < 1:
            raise ValueError(f"max_catchup must be >= 1, got {max_catchup!r}")
        if int(quantum) < 1 or int(max_catchup) % int(quantum):
            raise ValueError(f"quantum must be >= 1 and divide max_catchup = {max_catchup}, got {quantum!r}")
        self.rate = float(rate)
        self.max_catchup = int(max_catchup)
        self.quantum = int(quantum)
        self.slipped = 0
        self.start(0)

    def start(self, now_ns: int) -> None:
        """Anchor the schedule at ``now_ns`` (monotonic ns): nothing is owed yet."""
        self._t0 = int(now_ns)
        self._done = 0

    def due(self, now_ns: int) -> int:
        """Steps due by ``now_ns`` since the anchor (step n is due at anchor + n / rate)."""
        return int((int(now_ns) - self._t0) * self.rate // 1_000_000_000) if now_ns >= self._t0 else 0

    def owed(self, now_ns: int) -> int:
        """Steps to take now (0..max_catchup); call :meth:`took` with what was actually taken."""
        owed = self.due(now_ns) - self._done
        if owed > self.max_catchup:
            excess = -(-(owed - self.max_catchup) // self.quantum) * self.quantum   # whole quanta
            self.slipped += excess
            self._done += excess
            owed -= excess
        return max(owed, 0)

    def took(self, n: int) -> None:
        self._done += int(n)

    def next_due_ns(self) -> int:
        """Monotonic ns at which the next step is due."""
        return self.deadline_ns(1)

    def deadline_ns(self, n: int) -> int:
        """Monotonic ns at which ``n`` (>= 1) more steps than those taken are due: the first instant at
        which :meth:`due` reaches ``taken + n`` (before a slip: the anchor + (taken + n) / rate)."""
        target = self._done + int(n)
        t = self._t0 + math.ceil(Fraction(target * 1_000_000_000) / Fraction(self.rate))
        while self.due(t) < target:     # due() rounds in floating point: agree with it exactly
            t += 1
        while self.due(t - 1) >= target:
            t -= 1
        return t


class LockstepPacer:
    """Lockstep with ``max_realtime_factor``: the earliest wall-clock instant of the next control period.

    Simulated time advances by one control period per answered state, never faster than
    ``max_realtime_factor`` simulated seconds per wall second: period n may be taken from
    ``anchor + n * period / max_realtime_factor`` on (absolute deadlines, so that the rate does not drift).
    When the loop runs late (the controller or the machine is slow), up to ``slack_ns`` of lateness is
    made up by taking the next periods at once; lateness beyond that is forgiven (the anchor moves), so
    that after a stall the simulation does not race to catch up.  Hence over any wall interval T the
    simulated time advances by at most ``max_realtime_factor * (T + slack) + one period``, and on a slow
    machine the real-time factor simply drops below the bound; the physics never changes.

    Parameters
    ----------
    max_realtime_factor : float
        > 0, simulated seconds per wall second.
    period_ns : int
        The control period, ns of simulated time.
    slack_ns : int
        Lateness that is made up, wall ns.
    """

    def __init__(self, max_realtime_factor: float, period_ns: int, slack_ns: int = 20_000_000):
        positive("max_realtime_factor", max_realtime_factor)
        if int(period_ns) <= 0 or int(slack_ns) < 0:
            raise ValueError(f"period_ns must be > 0 and slack_ns >= 0, got {period_ns!r}, {slack_ns!r}")
        self.max_realtime_factor = float(max_realtime_factor)
        self.spacing_ns = int(period_ns) / self.max_realtime_factor   # wall ns per control period
        self.slack_ns = int(slack_ns)
        self._next: float | None = None    # earliest wall instant of the next period (None: at once)
        self.taken = 0

    def restart(self) -> None:
        """Forget the schedule: the next period may be taken at once."""
        self._next = None

    def due_ns(self) -> int | None:
        """Earliest monotonic ns of the next period, or None (at once)."""
        return None if self._next is None else math.ceil(self._next)

    def wait_ns(self, now_ns: int) -> int:
        """How long the next period must still wait at ``now_ns``, ns (0: it may be taken now)."""
        due = self.due_ns()
        return 0 if due is None else max(0, due - int(now_ns))

    def took(self, now_ns: int) -> None:
        """A period was taken at ``now_ns`` (which must not be before :meth:`due_ns`)."""
        now = int(now_ns)
        base = now if self._next is None else max(self._next, now - self.slack_ns)
        self._next = base + self.spacing_ns
        self.taken += 1


def sleep_until_ns(deadline_ns: int, spin_ns: int = 200_000, clock=time.monotonic_ns, sleep=time.sleep) -> int:
    """Return at ``deadline_ns`` (monotonic ns), not before: sleep until ``spin_ns`` before it, then
    yield the CPU in a loop (``sleep(0)``) until the deadline has passed.

    The coarse sleep lets other threads and processes run; the short yield loop absorbs the wake-up
    latency of the OS timer (tens to hundreds of microseconds on a busy machine) without burning a whole
    period.

    Parameters
    ----------
    deadline_ns : int
        Monotonic clock instant to wait for, ns.
    spin_ns : int
        Length of the final yield loop, ns (0: sleep all the way).
    clock, sleep
        The clock (ns) and the sleep function (s); injectable for tests.

    Returns
    -------
    int
        The lateness ``clock() - deadline_ns`` at return, ns (>= 0).
    """
    now = clock()
    coarse = deadline_ns - spin_ns - now
    if coarse > 0:
        sleep(coarse * 1e-9)
        now = clock()
    while now < deadline_ns:
        sleep(0)
        now = clock()
    return now - deadline_ns
