"""The integration of one :func:`~cartpend_sim.integrate.simulate.simulate` call (its module docstring
says what is computed and why): the segments between control instants and force discontinuities,
the adaptive (solve_ivp with contact events) and fixed-step (RK4) loops, and the output samples.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
from scipy.integrate import solve_ivp

from ..model import dynamics as dyn
from ..model import fast
from ..model.linearize import linearize
from ..model.params import PlantParams
from .stepper import EndStops, NonFiniteStateError, plant_rhs, rk4, rk4_step
from .trajectory import IntegrationError, Trajectory

__all__ = ["Run"]


class _Plant:
    """Right-hand side and RK4 step of one plant: compiled (model.fast) or numpy (stepper)."""

    def __init__(self, p: PlantParams, stops: Optional[EndStops], compiled: bool):
        self.p, self.stops = p, stops
        self.compiled = bool(compiled)
        if self.compiled:
            self._free = fast.pack(p)                 # no end stops: simulate adds its own
            self._with_stops = fast.pack(p, stops) if stops is not None else self._free

    def rhs(self, x, force: float) -> np.ndarray:
        """x' without end stops (the caller adds the stop force to ``force``)."""
        if self.compiled:
            out = np.empty(6)
            fast.rhs(self._free, np.ascontiguousarray(x, dtype=float), float(force), out)
            return out
        return dyn.state_derivative(self.p, x, force)

    def rhs_stops(self, x, force: float) -> np.ndarray:
        """x' with the end-stop law of ``EndStops.force`` (sign of the penetration)."""
        if self.compiled:
            out = np.empty(6)
            fast.rhs(self._with_stops, np.ascontiguousarray(x, dtype=float), float(force), out)
            return out
        return plant_rhs(self.p, x, force, self.stops)

    def rk4(self, x, force: float, h: float) -> np.ndarray:
        """One RK4 step with the force held (stepper.rk4_step, or its compiled twin)."""
        if self.compiled:
            return np.asarray(fast.rk4_step(self._with_stops, np.ascontiguousarray(x, dtype=float),
                                                  float(force), float(h)))
        return rk4_step(self.p, x, force, h, self.stops)


class Run:
    """State of one :func:`~cartpend_sim.integrate.simulate.simulate` call: segments, outputs, counters."""

    def __init__(self, p, x0, t_out, t_end, force, controller, control_period, force_limit, end_stops,
                 compiled: bool = True):
        self.p = p
        self.x0 = x0
        self.t_out = t_out
        self.t_end = t_end
        self.force_fn = force
        self.controller = controller
        self.period = control_period
        self.limit = force_limit
        self.stops = end_stops
        self.plant = _Plant(p, end_stops, compiled)
        self.x_out = np.empty((t_out.size, 6))
        self.x_out[0] = x0
        self.f_out = np.zeros(t_out.size)
        self.j = 1              # next output sample to fill with a state
        self.jf = 0             # next output sample to fill with a force
        self.nfev = 0
        self.onsets: list[float] = []
        self.failure: Optional[Exception] = None

    # -- forces ------------------------------------------------------------
    def _clip(self, u: float) -> float:
        if self.limit is not None:
            return min(max(u, -self.limit), self.limit)
        return u

    def _open_loop(self, t: float) -> float:
        v = self.force_fn(t)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"the force signal returned {v!r} at t = {t:.6g} s; it must return a number (N)") from None
        if not math.isfinite(v):
            raise ValueError(f"the force signal returned {v!r} at t = {t:.6g} s; it must be finite (N)")
        return self._clip(v)

    def _command(self, t: float, x: np.ndarray) -> float:
        raw = self.controller(t, x.copy())
        arr = np.asarray(raw, dtype=float)
        if arr.size != 1:
            raise ValueError(f"the controller returned {raw!r} at t = {t:.6g} s; it must return one force (N)")
        u = float(arr.reshape(()))
        if not math.isfinite(u):
            raise ValueError(f"the controller returned a non-finite force {u!r} at t = {t:.6g} s")
        return self._clip(u)

    def segments(self):
        """Yield (t_a, t_b, kind): kind "control" (a control instant at t_a), "open"
        (open-loop signal, smooth on the segment) or "none" (no force)."""
        t_end = self.t_end
        if self.controller is not None:
            reset = getattr(self.controller, "reset", None)
            if callable(reset):
                reset(0.0, self.x0.copy())
            n = max(1, math.ceil(t_end / self.period - 1e-9))
            for k in range(n):
                yield k * self.period, (t_end if k == n - 1 else (k + 1) * self.period), "control"
        elif self.force_fn is not None:
            breaks = sorted({float(b) for b in getattr(self.force_fn, "discontinuities", ())
                             if 0.0 < float(b) < t_end})
            edges = [0.0] + breaks + [t_end]
            for t_a, t_b in zip(edges[:-1], edges[1:]):
                yield t_a, t_b, "open"
        else:
            yield 0.0, t_end, "none"

    def _segment_force(self, kind: str, t_a: float, x: np.ndarray) -> Optional[float]:
        """Held force of a segment, N (None for an open-loop signal)."""
        if kind == "control":
            return self._command(t_a, x)
        return None if kind == "open" else 0.0

    def _segment_signal(self, t_b: float) -> Callable[[float], float]:
        """The open-loop force on a segment ending at t_b, taken as its left limit at t_b.

        A discontinuity at t_b (a step, the end of a chirp) belongs to the next
        segment: the last stages of a step that ends at t_b must see the value
        before the jump.
        """
        t_left = math.nextafter(t_b, -math.inf)
        f = self._open_loop
        return lambda t: f(t if t <= t_left else t_left)

    def _fill_force(self, t_b: float, u: Optional[float], last: bool) -> None:
        """Forces of the samples in [t_a, t_b) (and t_b itself on the last segment)."""
        t_out, jf = self.t_out, self.jf
        while jf < t_out.size and (t_out[jf] < t_b or (last and t_out[jf] <= t_b)):
            self.f_out[jf] = self._open_loop(float(t_out[jf])) if u is None else u
            jf += 1
        self.jf = jf

    # -- adaptive ----------------------------------------------------------
    def integrate_adaptive(self, method: str, rtol: float, atol: float, max_step: float) -> None:
        p, stops, rhs = self.p, self.stops, self.plant.rhs
        x = self.x0.copy()
        side = 0  # end stop in contact: +1 right, -1 left, 0 none
        if stops is not None and abs(x[0]) > stops.half_length:
            side = 1 if x[0] > 0 else -1
        h_hint = None
        implicit = method in ("Radau", "BDF", "LSODA")
        for t_a, t_b, kind in self.segments():
            u = self._segment_force(kind, t_a, x)
            last = t_b >= self.t_end
            self._fill_force(t_b, u, last)
            force_at = self._segment_signal(t_b) if u is None else (lambda t, u=u: u)

            def fun(t, y, force_at=force_at):
                f = force_at(t)
                if stops is not None:
                    # the contact law in the phase the events located (EndStops.force with side), not
                    # the sign of the penetration: each phase's right-hand side is smooth up to the event
                    # that ends it, even when the located state sits a rounding error on the other side
                    # of d = 0 (an implicit method fails on a jump at t0)
                    f = f + stops.force(y, side)
                dx = rhs(y, f)
                if not np.all(np.isfinite(dx)):
                    # scipy's step control loops forever on NaN: stop here and name the time.
                    # (LSODA's Fortran loop swallows exceptions: _check raises it again.)
                    self.failure = NonFiniteStateError(t, y)
                    raise self.failure
                return dx

            options = dict(method=method, rtol=rtol, atol=atol)
            if math.isfinite(max_step):
                options["max_step"] = max_step
            if implicit and stops is None:
                options["jac"] = lambda t, y, force_at=force_at: linearize(p, y, force_at(t))[0]
            t0 = t_a
            stalled = 0
            while t0 < t_b:
                if side and side * x[0] < stops.half_length and side * x[3] <= 0.0:
                    side = 0  # released without an event (a graze inside one step)
                events = _contact_events(stops, side) if stops is not None else None
                if h_hint is not None:
                    options["first_step"] = min(h_hint, t_b - t0)
                # dense output (3 more evaluations per DOP853 step) only for samples inside the interval
                inside = self.t_out[self.j:]
                inside = inside[inside <= t_b]
                dense = bool(np.any(inside < t_b))  # (an event stop needs no more: t_stop < t_b)
                sol = solve_ivp(fun, (t0, t_b), x, events=events, dense_output=dense, **options)
                self.nfev += int(sol.nfev)
                self._check(sol, method)
                t_stop = float(sol.t[-1])
                self._fill_states(sol, t_stop)
                x = sol.y[:, -1].copy()
                if sol.t.size > 2:
                    h_hint = float(np.max(np.diff(sol.t[:-1])))
                elif sol.t.size == 2:
                    h_hint = max(h_hint or 0.0, float(sol.t[1] - sol.t[0]))
                if sol.status == 1:  # a contact event
                    if side == 0:
                        side = 1 if x[0] > 0 else -1
                        self.onsets.append(t_stop)
                    else:
                        side = 0
                    stalled = stalled + 1 if t_stop <= t0 else 0
                    if stalled > 3:
                        raise IntegrationError(f"end-stop events do not advance at t = {t0:.9g} s")
                t0 = t_stop
            if last:  # (an event exactly at t_end leaves nothing to integrate)
                self._fill_constant(x, t_b)

    def _fill_constant(self, x: np.ndarray, t: float) -> None:
        while self.j < self.t_out.size and self.t_out[self.j] <= t:
            self.x_out[self.j] = x
            self.j += 1

    def _check(self, sol, method: str) -> None:
        if self.failure is not None:
            raise self.failure
        y = sol.y
        bad = ~np.all(np.isfinite(y), axis=0)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise NonFiniteStateError(sol.t[i], y[:, i])
        if sol.status == -1:
            t, x = float(sol.t[-1]), y[:, -1]
            raise IntegrationError(f"{method} failed at t = {t:.9g} s with state {np.array2string(x, precision=4)}: "
                                   f"{sol.message}")

    def _fill_states(self, sol, t_stop: float) -> None:
        """Samples in (t0, t_stop] of one solve_ivp call; the one at t_stop is its end state."""
        t_out, j = self.t_out, self.j
        k = j
        while k < t_out.size and t_out[k] <= t_stop:
            k += 1
        if k > j:
            if sol.sol is None:  # every sample is at t_stop
                self.x_out[j:k] = sol.y[:, -1]
            else:
                self.x_out[j:k] = sol.sol(t_out[j:k]).T
                if t_out[k - 1] == t_stop:
                    self.x_out[k - 1] = sol.y[:, -1]
            bad = ~np.all(np.isfinite(self.x_out[j:k]), axis=1)
            if np.any(bad):
                i = j + int(np.flatnonzero(bad)[0])
                raise NonFiniteStateError(t_out[i], self.x_out[i])
        self.j = k

    # -- fixed step --------------------------------------------------------
    def integrate_rk4(self, dt: float) -> None:
        stops = self.stops
        x = self.x0.copy()
        t_out = self.t_out
        was_in_contact = stops is not None and bool(stops.in_contact(x))
        for t_a, t_b, kind in self.segments():
            u = self._segment_force(kind, t_a, x)
            last = t_b >= self.t_end
            self._fill_force(t_b, u, last)
            n = max(1, math.ceil((t_b - t_a) / dt - 1e-9))
            f_seg = self._segment_signal(t_b) if u is None else None
            for i in range(n):
                t0 = t_a + i * dt
                t1 = t_b if i == n - 1 else t_a + (i + 1) * dt
                h = t1 - t0
                if u is None:
                    x1 = self._rk4_tv(t0, x, h, f_seg)
                else:
                    x1 = self.plant.rk4(x, u, h)
                self.nfev += 4
                if not np.all(np.isfinite(x1)):
                    raise NonFiniteStateError(t1, x1)
                # samples in (t0, t1]; one within rounding of t1 is the step state itself
                j = self.j
                t_hi = math.inf if (last and i == n - 1) else t1 + 1e-9 * h
                k = j
                while k < t_out.size and t_out[k] <= t_hi:
                    k += 1
                if k > j:
                    self._hermite(t0, x, t1, x1, u if u is not None else f_seg, j, k)
                    self.j = k
                if stops is not None:
                    now = bool(stops.in_contact(x1))
                    if now and not was_in_contact:
                        self.onsets.append(t1)
                    was_in_contact = now
                x = x1

    def _rk4_tv(self, t: float, x: np.ndarray, h: float, f: Callable[[float], float]) -> np.ndarray:
        """RK4 step with the open-loop force f(t) evaluated at the stage times."""
        return rk4(self.plant.rhs_stops, x, f(t), h, u_mid=f(t + 0.5 * h), u_end=f(t + h))

    def _hermite(self, t0, x0, t1, x1, u, j, k) -> None:
        """Samples j..k-1 in (t0, t1]: exact on the step end, cubic Hermite inside.

        ``u`` is the held force (N) or the segment's force signal f(t)."""
        h = t1 - t0
        ts = self.t_out[j:k]
        s = (ts - t0) / h
        on_end = np.abs(s - 1.0) <= 1e-9
        if np.all(on_end):
            self.x_out[j:k] = x1
            return
        rhs = self.plant.rhs_stops
        f0 = rhs(x0, u(t0) if callable(u) else u)
        f1 = rhs(x1, u(t1) if callable(u) else u)
        self.nfev += 2
        s = s[:, None]
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        xs = h00 * x0 + h10 * h * f0 + h01 * x1 + h11 * h * f1
        xs[on_end] = x1
        self.x_out[j:k] = xs

    # ----------------------------------------------------------------------
    def trajectory(self, method: str, **settings) -> Trajectory:
        if self.j != self.t_out.size or self.jf != self.t_out.size:  # pragma: no cover - internal check
            raise AssertionError(f"filled {self.j} states and {self.jf} forces of {self.t_out.size} samples")
        contact = None if self.stops is None else np.asarray(self.stops.in_contact(self.x_out), dtype=bool)
        return Trajectory(t=self.t_out, x=self.x_out, force=self.f_out, method=method, nfev=self.nfev,
                          contact=contact, contact_onsets=tuple(self.onsets), **settings)


def _contact_events(stops: EndStops, side: int):
    """solve_ivp events: contact onset on either stop (free), or release (in contact)."""
    half = stops.half_length
    if side == 0:
        def right(t, y):
            return y[0] - half

        def left(t, y):
            return -y[0] - half

        for ev in (right, left):
            ev.terminal, ev.direction = True, 1.0
        return [right, left]

    def release(t, y):
        return side * y[0] - half

    release.terminal, release.direction = True, -1.0
    return [release]
