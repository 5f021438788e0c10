"""The simulator's physics core, without ROS.

:class:`SimCore` is everything the ``simulator`` node does apart from talking to ROS: it holds the plant
parameters and the simulator configuration, the state and the simulated time, the force command and its
watchdog, the force limit, the rail end stops, optional sensor noise and command delay, the lockstep
protocol (which command may advance the simulation) and the halt on a non-finite state.  The node
(:mod:`cartpend_sim.nodes.simulator`) turns messages into calls of this class and its properties back
into messages; this module never imports rclpy, so all of it is tested without ROS
(``tests/unit/test_sim_core.py``).  The settings and their rules are :mod:`cartpend_sim.config`'s (their
names are exported here too); when the node steps and publishes in each mode is
:mod:`cartpend_sim.scheduling`'s.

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
from collections import deque
from dataclasses import dataclass, replace
from fractions import Fraction
from typing import Any, Mapping, Sequence

import numpy as np

from .config import SIM_PARAMS, ConfigError, SimConfig, check_plant_for_simulation, checked_state
from .integrate.stepper import EndStops
from .model import dynamics
from .model.params import ParameterError, PlantParams

__all__ = [
    "SimCore",
    "CommandResult",
    "Counters",
    "WATCHDOG_WAITING",
    "WATCHDOG_OK",
    "WATCHDOG_TRIPPED",
    # the settings, from cartpend_sim.config
    "ConfigError",
    "SIM_PARAMS",
    "SimConfig",
    "check_plant_for_simulation",
]

# Watchdog states.
WATCHDOG_WAITING = "waiting"   # no command since the start or the last reset: force 0
WATCHDOG_OK = "ok"             # a command holds
WATCHDOG_TRIPPED = "tripped"   # the last command expired (or the lockstep watchdog fired): force 0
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

    def published_state(self) -> tuple[list[float], list[float], list[float]] | None:
        """The state as the node publishes it: position [q1 q2 q3] and velocity [q1' q2' q3'] as measured
        (:meth:`measure`), effort [applied force, 0, 0] (m, rad, m/s, rad/s, N); None if a value is not
        finite (nothing non-finite is published)."""
        x = self.measure().tolist()
        x.append(float(self.applied_force))
        if not all(map(math.isfinite, x)):
            return None
        return x[:3], x[3:6], [x[6], 0.0, 0.0]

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
        x = self.config.initial_state if state is None else checked_state("state", state)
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
