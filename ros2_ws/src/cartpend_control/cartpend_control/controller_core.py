r"""The controller node without ROS: states in, force commands out, one controller of the library inside.

:class:`ControllerCore` is everything the ``controller`` node decides (the node,
:mod:`cartpend_control.nodes.controller`, only turns messages into calls of this class and its results
back into messages), so that it is tested without a middleware and with exact times.

The state path (:meth:`ControllerCore.on_state`, one call per received ``joint_states``)
------------------------------------------------------------------------------------------
1. **Time base.**  Stamps that go backwards, or skip more than ``state_timeout``, break the time base:
   the controller is reset at the new state.  A gap longer than ``1.5`` state periods is counted as
   missed states (``states_missed``: the loss that a keep-last-1 subscription or a lossy link causes).
2. **Jumps.**  A position further than ``jump_threshold`` from its prediction is a jump (a simulator
   reset, a re-homed driver, a teleport): the controller is reset at the new state.  Over gaps up to
   20 ms the prediction is the trapezoid ``q_prev + dt (q'_prev + q') / 2``; over longer gaps (up to
   ``state_timeout``) it is the nominal model integrated under the force that acted (the trapezoid's
   error grows as dt^3 times the jerk, the model's only with the model error).
3. **Estimation.**  Drivers that publish positions only (an empty ``velocity``) are run through the
   model-based Kalman filter :class:`cartpend_control.estimator.StateEstimator` fed with the force
   that acted (the driver's ``effort[0]`` where it gives one, else our own commands); with
   ``estimator: on`` it also filters measured velocities.
4. **Evaluation on the control grid.**  The controller is evaluated when the state's stamp reaches the
   next point of the grid ``t0 + k dt`` (``dt = 1 / control_rate``) and the force is held in between:
   the same rule in lockstep and in realtime, so the realtime loop is the tested loop.  In lockstep every
   state is answered (the plant waits for it); in realtime only evaluations are published.  Between
   states slower than the control rate, :meth:`on_deadline` evaluates on the estimator's prediction.
5. **Latency compensation.**  The command is computed for the time at which it will act,
   ``t_act = stamp + age + latency_extra``: ``age`` is how old the state is when it is evaluated
   (realtime: ``now - stamp`` on a common clock, or relative to the freshest state seen when the driver
   stamps with a clock of its own; lockstep: 0, the plant waits), ``latency_extra`` a known further
   delay of the plant (actuator, driver, the simulator's ``command_delay``).  The state is predicted from
   its stamp to ``t_act`` with the nominal model (:class:`cartpend_control.predict.Predictor`) under the
   commands in flight, and the controller is evaluated at ``(t_act, x_pred)``.  A reset (of any cause)
   is made the same way, at the first evaluation's ``(t_act, x_pred)``: a controller that follows a
   plan in time starts it when its first force acts, however old the state it was reset at.

Faults
------
A state older than ``state_timeout`` (sim clock vs stamp on sim time, else time since it arrived) gives
exactly 0 N and phase ``fault`` until fresh states return; the controller is then reset at the fresh
state.  A controller that raises, or returns a non-finite force, gives 0 N for that period and is
counted; a state the node cannot parse is rejected (never answered) and counted.

Statistics
----------
Ages of the evaluated states and state-to-command latencies (``stamp`` to the publication of the
command answering it, on the node's clock, offset-corrected like the age) are kept in ring buffers;
:meth:`ControllerCore.latency_stats` gives p50/p99/max in ms.

Never imports rclpy.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cartpend_sim.model.angles import wrap_angle

from .controller_config import CoreConfig

JOINT_NAMES = ("cart_slider", "shoulder", "elbow")
#: s: below this gap the trapezoidal jump check is used, above it the model prediction
JUMP_TRAPEZOID_MAX_GAP = 0.02
#: samples kept for the latency / age percentiles
STATS_WINDOW = 2048
#: s: a receive-minus-stamp offset larger than this means the driver stamps with a clock of its own
FOREIGN_CLOCK_OFFSET = 0.5


class StateParseError(ValueError):
    """A joint_states message that cannot be used (the message says why)."""


def parse_joint_state(names, position, velocity, effort) -> tuple[np.ndarray, np.ndarray | None, float | None]:
    """Positions (3,), velocities (3,) or None, and the applied cart force or None, from JointState fields.

    Joints are found by name (``cart_slider``, ``shoulder``, ``elbow``; others are ignored).  ``velocity``
    may be empty (a driver that measures positions only); ``effort`` may be empty, else ``effort`` of
    ``cart_slider`` is the force applied to the cart (N).

    Raises
    ------
    StateParseError
        A joint is missing, an array has neither one entry per name nor (velocity, effort) none, or a
        value of the three joints is not finite.
    """
    names = list(names)
    n = len(names)
    if len(position) != n:
        raise StateParseError(f"joint_states must have one position per name: {n} names, "
                              f"{len(position)} positions")
    if len(velocity) not in (0, n):
        raise StateParseError(f"joint_states velocity must be empty or have one entry per name: {n} names, "
                              f"{len(velocity)} velocities")
    if len(effort) not in (0, n):
        raise StateParseError(f"joint_states effort must be empty or have one entry per name: {n} names, "
                              f"{len(effort)} efforts")
    idx = []
    for joint in JOINT_NAMES:
        try:
            idx.append(names.index(joint))
        except ValueError:
            raise StateParseError(f"joint_states must name the joints {', '.join(JOINT_NAMES)}; "
                                  f"got {names}") from None
    qs = [float(position[i]) for i in idx]
    qds = [float(velocity[i]) for i in idx] if len(velocity) else None
    isfinite = math.isfinite       # plain floats: numpy's checks of 3 values cost more than the values
    if not (isfinite(qs[0]) and isfinite(qs[1]) and isfinite(qs[2])) or (
            qds is not None and not (isfinite(qds[0]) and isfinite(qds[1]) and isfinite(qds[2]))):
        raise StateParseError(f"joint_states values must be finite, got position {qs}, velocity {qds}")
    q = np.array(qs)
    qd = np.array(qds) if qds is not None else None
    f = None
    if len(effort):
        f = float(effort[idx[0]])
        if not math.isfinite(f):
            f = None          # an unknown applied force is not a reason to drop the state
    return q, qd, f


def jump_error(x_prev: np.ndarray, x: np.ndarray, dt: float) -> float:
    """Largest distance (m or rad) of the positions of ``x`` from ``q_prev + dt (q'_prev + q') / 2``.

    Angles (q2, q3) are compared modulo 2 pi, so a driver that wraps them does not look like a jump.
    """
    a, b = x_prev.tolist(), x.tolist()
    h = 0.5 * dt
    return _max_wrapped([b[i] - (a[i] + h * (a[i + 3] + b[i + 3])) for i in range(3)])


def _max_wrapped(err) -> float:
    """max |err_i| of the three position errors, the angles' wrapped into [-pi, pi)."""
    e0, e1, e2 = (float(v) for v in err[:3])
    return max(abs(e0), abs(wrap_angle(e1)), abs(wrap_angle(e2)))


@dataclass
class Command:
    """A force command to publish: ``force`` (N) answering the state stamped ``stamp_ns``."""

    force: float
    stamp_ns: int
    evaluated: bool          # a new evaluation (False: the held force repeated, or a fault's zero)


@dataclass
class _Ring:
    data: np.ndarray = field(default_factory=lambda: np.full(STATS_WINDOW, np.nan))
    n: int = 0

    def add(self, v: float) -> None:
        self.data[self.n % STATS_WINDOW] = v
        self.n += 1

    def stats_ms(self) -> dict[str, float]:
        k = min(self.n, STATS_WINDOW)
        if k == 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan}
        v = self.data[:k] * 1e3
        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(np.max(v))}


class ControllerCore:
    """Decides the force for each state (see the module docstring).

    Parameters
    ----------
    config : CoreConfig
    controller : cartpend_control.base.Controller
        The active controller (reset at the first state).
    plant : PlantParams
        The nominal model (prediction, estimator, long-gap jump check).
    estimator_params : Mapping, optional
        ``estimator.*`` settings for :class:`StateEstimator`.
    clock : callable, optional
        Wall clock for the evaluation timing, s (default ``time.perf_counter``).
    warm : bool
        Load the compiled kernels of the prediction and the estimator now (default); False: the caller
        calls :meth:`warm_up` later (the node, off its state path, while a controller that ignores the
        state holds: ``needs_state`` false, for which nothing is predicted).

    Attributes
    ----------
    ctrl : the active controller
    counts : dict of counters (states, rejected, commands, saturated, stale_answers, errors, resets,
        jumps, over_period, missed, estimated)
    """

    def __init__(self, config: CoreConfig, controller, plant, estimator_params=None,
                 clock: Callable[[], float] | None = None, warm: bool = True):
        from .estimation.predict import Predictor

        self.cfg = config
        self.dt = config.dt
        self.plant = plant
        self.ctrl = controller
        self._clock = clock or (lambda: time.perf_counter())
        self._predictor = Predictor(plant)
        self.warmed = False
        if warm:
            self.warm_up()
        self._estimator_params = dict(estimator_params or {})
        self._estimator = None
        self.counts = dict(states=0, rejected=0, commands=0, saturated=0, stale_answers=0, errors=0,
                           resets=0, jumps=0, over_period=0, missed=0, estimated=0)
        self.age = _Ring()
        self.latency = _Ring()
        self.eval_time = _Ring()
        self.eval_max = 0.0            # s, longest evaluation since take_eval_max()
        self.last_reject = ""
        self.fault_message = ""
        self.stale = False
        self.x = None                  # latest state (6,), measured or estimated
        self.t = None                  # its stamp, s
        self.stamp_ns = None
        self.rx = None                 # node-clock time it arrived, s
        self._t_seen = None            # stamp (s) of the latest state counted (used or between_grid)
        self.force = 0.0               # held force, N
        self.need_reset = True
        # the control grid, in integer ns of the stamps: a realtime stamp is ~1.8e9 s of ROS time, where a
        # float second resolves only 0.24 us, and the grid test in float seconds evaluated one state early
        # now and then (2 ms after the previous evaluation): 240-250 commands/s at 200 Hz, measured
        self._grid0_ns = self._next_eval_ns = 0
        self._dt_ns = max(1, round(self.dt * 1e9))
        self._grid_tol_ns = self._dt_ns // 1_000_000
        self._last_eval_rx = -math.inf  # node-clock time of the last evaluation
        self._period_est = math.inf     # s, smallest state interval seen (the publisher's period)
        self._offset = math.inf         # s, smallest rx - stamp seen (clock offset + transport)
        self._inflight: list[tuple[float, float]] = []   # (t_effect, force) of our commands, stamp clock
        self._applied = None            # the applied force the driver reported with the latest state
        self.last_horizon = 0.0         # s, latency compensation horizon of the last evaluation
        self.jump_message = ""
        self._eval_typical = 0.0        # s, exponential average of the evaluation time
        self._stats_cache = (-math.inf, None)

    def warm_up(self) -> None:
        """Load the compiled kernels now (numba's cache, 0.1-1 s; seconds when cold), not in a state
        callback: the predictor's and, unless ``estimator: off``, the estimator's."""
        self._predictor.predict(np.zeros(6), 0.0, 1e-3, 0.0)
        if self.cfg.estimator != "off":
            from .estimation.estimator import warm_up
            warm_up(self.plant)
        self.warmed = True

    # ---- switching ------------------------------------------------------------------------------
    def install(self, controller) -> None:
        """Switch to ``controller``; it is reset at the next state (its time base starts there)."""
        self.ctrl = controller
        self.need_reset = True

    # ---- the state path ----------------------------------------------------------------------------
    def reject(self, reason: str) -> None:
        self.counts["rejected"] += 1
        self.last_reject = reason

    def _age(self, t_stamp: float, now: float) -> float:
        """Age (s) of a state stamped ``t_stamp`` at node-clock time ``now``."""
        if not self.cfg.use_sim_time and self.cfg.lockstep:
            return 0.0
        raw = now - t_stamp
        if abs(self._offset) > FOREIGN_CLOCK_OFFSET:
            # the driver's clock is not ours: ages relative to the freshest state seen
            return max(0.0, raw - self._offset)
        return max(0.0, raw)

    def on_state(self, stamp_ns: int, q, qd, applied_force: float | None, now: float) -> Command | None:
        """A state stamped ``stamp_ns`` arrived at node-clock time ``now`` (s).

        Returns the command to publish, or None (realtime, between grid points).
        """
        t = stamp_ns * 1e-9
        self._time_base(t, now)
        x = self._state_estimate(t, q, qd, applied_force)
        if self.x is not None and not self.need_reset and self.cfg.reset_on_jump and t > self.t:
            err = self._jump_error(x, t)
            if err > self.cfg.jump_threshold:
                self.counts["jumps"] += 1
                self.need_reset = True
                self.jump_message = f"state jumped by {err:.3g} (m or rad) at t = {t:.6g} s"
                if self._estimator is not None:
                    x = self._state_estimate(t, q, qd, applied_force, reset=True)
        self._applied = applied_force
        self.x, self.t, self.stamp_ns, self.rx = x, t, stamp_ns, now
        if self.cfg.lockstep:
            age = (now - t) if self.cfg.use_sim_time else 0.0
            self.set_stale(age > self.cfg.state_timeout, age)
            return self._answer(now, publish_always=True)
        self.set_stale(False)          # realtime: a state that just arrived is fresh
        return self._answer(now, publish_always=False)

    def _time_base(self, t: float, now: float) -> None:
        """Count a state stamped ``t`` (s) that arrived at ``now``: its gap to the one before (missed
        states, the publisher's period, a broken time base: the controller is then reset at it) and the
        clock offset."""
        self.counts["states"] += 1
        if self._t_seen is not None:
            gap = t - self._t_seen
            if gap < 0.0 or gap > self.cfg.state_timeout:
                # the time base broke: the plant's clock was reset, or states were lost for long
                self.need_reset = True
            elif gap > 0.0:
                if gap < self._period_est:
                    self._period_est = gap
                elif gap > 1.5 * self._period_est:
                    self.counts["missed"] += int(round(gap / self._period_est)) - 1
        self._t_seen = t
        offset = now - t
        if offset < self._offset or not math.isfinite(self._offset):
            self._offset = offset

    def between_grid(self, stamp_ns: int, now: float) -> bool:
        """Realtime, a stream with velocities: if the state stamped ``stamp_ns`` comes before the next
        point of the control grid, count it (as :meth:`on_state` does: gaps, missed states, the clock
        offset) and return True: the caller need not read the rest of it, since nothing would use it.
        Else (and in lockstep, with the estimator, before the first state, at a reset or a fault) return
        False: the caller passes the whole state to :meth:`on_state`.

        The node reads 3 of every 5 states of a 500 Hz stream at 200 Hz control this way, from the stamp
        alone.  What it gives up: the jump check compares the states that are used (a control period
        apart, within the trapezoid's 20 ms), a malformed state between grid points is not seen (it is
        not answered either way), and freshness (``state_timeout``) counts the used states only."""
        if (self.cfg.lockstep or self.x is None or self.need_reset or self.stale or self._estimator is not None
                or stamp_ns >= self._next_eval_ns - self._grid_tol_ns):
            return False
        t = stamp_ns * 1e-9
        if not 0.0 < t - self._t_seen <= self.cfg.state_timeout:
            return False               # a repeat, or the time base broke (on_state resets at this state)
        self._time_base(t, now)
        return True

    def _state_estimate(self, t, q, qd, applied, reset: bool = False) -> np.ndarray:
        use = self.cfg.estimator == "on" or (self.cfg.estimator == "auto" and qd is None)
        if not use:
            self._estimator = None
            return np.concatenate([q, qd])
        from .estimation.estimator import StampError, StateEstimator

        if self._estimator is None:
            self._estimator = StateEstimator(self.plant, self._estimator_params)
            reset = True
        est = self._estimator
        self.counts["estimated"] += 1
        if reset or self.need_reset or not est.initialised:
            return np.asarray(est.reset(t, q, qd, force=applied), dtype=float)
        try:
            return np.asarray(est.update(t, q, qd, force=applied), dtype=float)
        except StampError:
            return np.asarray(est.reset(t, q, qd, force=applied), dtype=float)

    def _jump_error(self, x: np.ndarray, t: float) -> float:
        gap = t - self.t
        if gap <= JUMP_TRAPEZOID_MAX_GAP or not getattr(self.ctrl, "needs_state", True):
            return jump_error(self.x, x, gap)
        try:
            pred = self._predictor.predict(self.x, self.t, t, self._schedule(self.t))
        except (ValueError, FloatingPointError):
            return math.inf
        return _max_wrapped(x - pred)

    def _schedule(self, t_from: float, applied: float | None = None) -> list[tuple[float, float]]:
        """The force schedule from ``t_from`` on: the applied force then our commands in flight."""
        f0 = applied
        later = []
        for te, f in self._inflight:
            if te <= t_from:
                if applied is None:
                    f0 = f
            else:
                later.append((te, f))
        if f0 is None:
            f0 = self.force if not later else 0.0
        return [(t_from, f0)] + later

    def _answer(self, now: float, publish_always: bool) -> Command | None:
        if self.stale:
            self.force = 0.0
            self.counts["stale_answers"] += 1
            return self._command(False)
        if self.need_reset:
            self._reset_at_current(now)
        ns = self.stamp_ns
        if ns >= self._next_eval_ns - self._grid_tol_ns:
            self._evaluate(self.t, self.x, now)
            k = (ns - self._grid0_ns + self._grid_tol_ns) // self._dt_ns + 1
            self._next_eval_ns = self._grid0_ns + k * self._dt_ns
            return self._command(True)
        return self._command(False) if publish_always else None

    def on_deadline(self, now: float) -> Command | None:
        """Realtime: called at the control rate.  Zero force if the state is stale; an evaluation on the
        prediction if states come slower than the control rate and none was evaluated for a period."""
        if self.x is None or self.cfg.lockstep:
            return None
        if now - self.rx > self.cfg.state_timeout:
            if not self.stale:
                self.set_stale(True, now - self.rx)
            self.force = 0.0
            self.counts["stale_answers"] += 1
            return self._command(False)
        # states slower than the control rate: fill each period between them; a faster stream: only a gap
        # of two periods (a late state arrives soon and is evaluated on the grid)
        gap = self.dt if self._period_est >= 0.9 * self.dt else 2.0 * self.dt
        if now - self.rx < gap or now - self._last_eval_rx < 0.9 * self.dt or self.need_reset:
            return None          # a state arrived recently, or this period was evaluated
        # no state crossed the grid for a period (states come slower than the control rate): act on the
        # latest state predicted over its age
        self._evaluate(self.t, self.x, now)
        return self._command(True)

    def deadline_wait(self, now: float) -> float:
        """Seconds of the node's clock from ``now`` until :meth:`on_deadline` can next act (0: it may act
        now; inf: it never acts, in lockstep or before the first state).  A caller that runs the deadline
        only when this is due wakes the process for it only when states stop or come slower than the
        control rate, not at every period."""
        if self.x is None or self.cfg.lockstep:
            return math.inf
        if self.stale:
            return 0.0                   # zero force every period until fresh states return
        wait = self.rx + self.cfg.state_timeout - now
        if not self.need_reset:
            gap = self.dt if self._period_est >= 0.9 * self.dt else 2.0 * self.dt
            wait = min(wait, max(self.rx + gap, self._last_eval_rx + 0.9 * self.dt) - now)
        return max(wait, 0.0)

    @property
    def _grid0(self) -> float:
        """The stamp the control grid starts at, s (the state the controller was last reset at)."""
        return self._grid0_ns * 1e-9

    def _reset_at_current(self, now: float) -> None:
        """Reset the controller at the current state, as predicted to when the command computed now
        will act (the first evaluation's t_act and state): a controller that follows a plan in time
        starts it when its force starts acting, however old the state was (measured: the first
        state a node read after its start was 94 ms old, and a swing-up reset at its stamp began
        20 periods into its plan with the plant at rest, and was lost)."""
        self.counts["resets"] += 1
        self._inflight.clear()
        t0, x0 = self.t, self.x.copy()
        h = self._horizon(self.t, now)
        if h > 0.0:
            try:
                t0, x0 = self.t + h, self._predict_to(self.t, self.x, self.t + h)
            except (ValueError, FloatingPointError):
                t0, x0 = self.t, self.x.copy()
        self.ctrl.reset(t0, x0)
        self.need_reset = False
        self._grid0_ns = self._next_eval_ns = self.stamp_ns

    def _predict_to(self, t_state: float, x: np.ndarray, t_act: float) -> np.ndarray:
        """The state at ``t_act`` from ``x`` at ``t_state``: the estimator's prediction where it runs,
        else the nominal model under the applied force and our commands in flight."""
        if self._estimator is not None:
            return np.asarray(self._estimator.predict(t_act), dtype=float)
        return self._predictor.predict(x, t_state, t_act, self._schedule(t_state, self._applied))

    def _horizon(self, t_state: float, now: float) -> float:
        """Time (s) from the state's stamp to when the command computed now will act."""
        if not self.cfg.latency_compensation or not getattr(self.ctrl, "needs_state", True):
            return 0.0
        h = self.cfg.latency_extra
        if not self.cfg.lockstep:
            # age of the state, our evaluation time, and the transport back to the plant (taken equal
            # to the fastest plant-to-us transport seen, on a common clock; unknown with a foreign one)
            h += self._age(t_state, now)
            h += self._eval_typical
            if abs(self._offset) <= FOREIGN_CLOCK_OFFSET:
                h += min(max(self._offset, 0.0), 0.005)
        # bounded: a state so old that this bound matters is stale (state_timeout) soon anyway
        return min(h, self.cfg.state_timeout + self.cfg.latency_extra)

    def _evaluate(self, t_state: float, x: np.ndarray, now: float) -> None:
        started = self._clock()
        h = self._horizon(t_state, now)
        self.last_horizon = h
        t_act = t_state + h
        try:
            if h > 0.0:
                x = self._predict_to(t_state, x, t_act)
            f = float(self.ctrl(t_act, x))
            if not math.isfinite(f):
                raise FloatingPointError(f"non-finite force {f!r}")
        except Exception as exc:  # a controller must never take the node down
            self.counts["errors"] += 1
            self.fault_message = f"controller {self.ctrl.name} failed: {exc}"
            self.force = 0.0
            f = None
        finally:
            elapsed = self._clock() - started
            self.eval_time.add(elapsed)
            # typical evaluation time for the horizon: an exponential average, robust to one slow call
            self._eval_typical += 0.05 * (min(elapsed, 2.0 * self.dt) - self._eval_typical)
            self.eval_max = max(self.eval_max, elapsed)
            if elapsed > self.dt:
                self.counts["over_period"] += 1
        self._last_eval_rx = now
        if f is None:
            return
        self.force = min(max(f, -self.cfg.force_limit), self.cfg.force_limit)
        if self.fault_message.startswith("controller "):
            self.fault_message = ""
        saturated = getattr(self.ctrl, "saturated", None)    # a Controller's, without computing status()
        if saturated if saturated is not None else self.ctrl.status().saturated:
            self.counts["saturated"] += 1
        self._inflight.append((t_act, self.force))
        if len(self._inflight) > 16:
            del self._inflight[:-16]
        if self._estimator is not None:
            try:
                self._estimator.set_force(t_act, self.force)
            except ValueError:
                pass
        self.age.add(self._age(t_state, now))

    def _command(self, evaluated: bool) -> Command:
        self.counts["commands"] += 1
        return Command(self.force, self.stamp_ns, evaluated)

    def published(self, now: float) -> None:
        """The node published the command answering the latest state at node-clock time ``now``."""
        if self.t is not None:
            self.latency.add(self._age(self.t, now))

    # ---- faults and status ------------------------------------------------------------------------
    def set_stale(self, stale: bool, age: float | None = None) -> bool:
        """Enter or leave the stale-state fault; True if it changed."""
        if stale == self.stale:
            return False
        if stale:
            self.force = 0.0
            age = self._age(self.t, self.rx) if age is None else age
            self.fault_message = (f"stale joint_states: {age:.3f} s old > state_timeout "
                                  f"{self.cfg.state_timeout:g} s")
        else:
            self.need_reset = True
            self.fault_message = ""
        self.stale = stale
        return True

    def phase(self) -> str:
        if self.stale or self.fault_message:
            return "fault"
        if self.x is None:
            return "idle"
        return self.ctrl.status().phase

    def take_eval_max(self) -> float:
        v, self.eval_max = self.eval_max, 0.0
        return v

    def latency_stats(self, now: float | None = None, max_age: float = 0.5) -> dict[str, Any]:
        """Percentiles (ms) of state ages at evaluation and of state-to-command latencies.

        With ``now`` (s, any monotonic clock), a result computed less than ``max_age`` s before is
        reused: the percentiles of 2048 samples cost more than a control period's work."""
        if now is not None and now - self._stats_cache[0] < max_age:
            return self._stats_cache[1]
        a, lat = self.age.stats_ms(), self.latency.stats_ms()
        out = {"age_p50_ms": a["p50"], "age_p99_ms": a["p99"], "latency_p50_ms": lat["p50"],
                "latency_p99_ms": lat["p99"], "latency_max_ms": lat["max"],
                "horizon_ms": self.last_horizon * 1e3,
                "foreign_clock": bool(math.isfinite(self._offset) and abs(self._offset) > FOREIGN_CLOCK_OFFSET)}
        if now is not None:
            self._stats_cache = (now, out)
        return out
