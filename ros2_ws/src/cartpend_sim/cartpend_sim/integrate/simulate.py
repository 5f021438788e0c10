r"""Trajectories of the plant: open loop, closed loop under zero-order hold, with rail end stops.

``simulate`` integrates x' = F(x, f) of ``model.dynamics`` (plus the end-stop
force of ``stepper.EndStops`` when given) from t = 0 and samples the state at
every multiple of ``dt_out``.

Methods
-------
* default (``method=None``): scipy's DOP853 (Dormand-Prince 8(5,3), dense
  output of order 7) at rtol = atol = 1e-10, with the step capped at
  2.5 / lambda_d, lambda_d the fastest friction decay rate of the plant (the
  largest generalised eigenvalue of B q' = lambda H(q) q' over the arm
  configurations).  The cap matters: the handout's joint friction gives a
  decay rate of 59 1/s (m_B = 2), and without the cap DOP853 takes steps
  where h lambda_d reaches its stability boundary; the steps stay accurate
  but the dense output between them does not (1e-7 velocity errors at
  rtol 1e-10).  Measured on the handout's two 10 s runs against an
  RK4 / Richardson and a Radau reference: position errors <= 4e-11,
  velocity errors <= 6e-10, i.e. margins > 1e4 on the 1e-6 / 1e-5 targets
  (bench/bench_accuracy.py prints the table).
* ``"rk4"``: classical fixed-step Runge-Kutta with step ``dt`` (default
  1e-3 s).  Steps restart at every segment start (control instant, force
  discontinuity); a segment that is not a multiple of dt ends with a shorter
  step.  Output times that fall between steps are filled by cubic Hermite
  interpolation of the step end states and derivatives (O(h^4), like the
  method); output times on the step grid are the step states themselves.
* any scipy ``solve_ivp`` method name (``RK45``, ``RK23``, ``DOP853``,
  ``Radau``, ``BDF``, ``LSODA``) with ``rtol``/``atol`` (scipy's defaults
  rtol = 1e-3, atol = 1e-6 when not given, the handout's ode45 settings
  for RK45) and no step cap: the usual trade-offs, as they are.

Right-hand side
---------------
``model.dynamics.state_derivative`` (plus the end-stop force), evaluated by
the compiled twin in ``model.fast`` when numba is installed (the same
equations, checked against the numpy model in tests/unit/test_fast.py;
about 1 us instead of 50 us per evaluation) and by numpy otherwise
(``USE_COMPILED = False`` forces numpy).  ``"rk4"`` is ``stepper.rk4_step``
(or ``fast.rk4_step``, its compiled twin) with the force held over the step;
an open-loop signal is evaluated at the stage times instead.

Segments and restarts
---------------------
The adaptive methods never step over a discontinuity of the right-hand
side: the integration restarts at every control instant k T (closed loop),
at every discontinuity time that an open-loop signal reports
(``signal.discontinuities``: a step time, CSV sample times), and at contact
onset and release with the end stops (located by solve_ivp events on
|q1| = half_length, so the jump of the damping term at onset is resolved).
rk4 steps through a contact onset (first order there) and reports as the
onset time the end of the first step in contact.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

from ..model import dynamics as dyn
from ..model.linearize import linearize
from ..model.params import PlantParams
from ..schema import positive
from .signals import Constant
from .stepper import EndStops, NonFiniteStateError, plant_rhs, rk4_step

__all__ = [
    "simulate",
    "Trajectory",
    "IntegrationError",
    "METHODS",
    "SCIPY_METHODS",
    "DEFAULT_METHOD",
    "DEFAULT_RTOL",
    "DEFAULT_ATOL",
    "DEFAULT_RK4_STEP",
    "damping_step_cap",
]

#: scipy.integrate.solve_ivp methods accepted by name
SCIPY_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
#: every accepted method name (case-insensitive)
METHODS = ("rk4",) + SCIPY_METHODS
#: the accurate adaptive default
DEFAULT_METHOD = "DOP853"
DEFAULT_RTOL = 1e-10
DEFAULT_ATOL = 1e-10
#: RK4 step when dt is not given, s
DEFAULT_RK4_STEP = 1e-3
#: cap on h * lambda_d for the default method (see the module docstring)
_STEP_CAP_FACTOR = 2.5
#: more output samples than this is certainly a mistake (memory)
_MAX_SAMPLES = 20_000_000
#: evaluate the right-hand side with the compiled kernels of model.fast when numba is
#: there (same equations, checked against model.dynamics to ~1e-15 in tests/unit/test_fast.py;
#: about 50x faster per evaluation); False: always the numpy reference path
USE_COMPILED = True

CSV_HEADER = "t,q1,q2,q3,q1d,q2d,q3d"


class _Plant:
    """Right-hand side and RK4 step of one plant: compiled (model.fast) or numpy (stepper)."""

    def __init__(self, p: PlantParams, stops: Optional[EndStops]):
        self.p, self.stops = p, stops
        self.compiled = False
        if USE_COMPILED:
            try:
                from ..model import fast
            except ImportError:
                fast = None
            if fast is not None:
                self.compiled = True
                self._fast = fast
                self._free = fast.pack(p)                 # no end stops: simulate adds its own
                self._with_stops = fast.pack(p, stops) if stops is not None else self._free

    def rhs(self, x, force: float) -> np.ndarray:
        """x' without end stops (the caller adds the stop force to ``force``)."""
        if self.compiled:
            out = np.empty(6)
            self._fast.rhs(self._free, np.ascontiguousarray(x, dtype=float), float(force), out)
            return out
        return dyn.state_derivative(self.p, x, force)

    def rhs_stops(self, x, force: float) -> np.ndarray:
        """x' with the end-stop law of ``EndStops.force`` (sign of the penetration)."""
        if self.compiled:
            out = np.empty(6)
            self._fast.rhs(self._with_stops, np.ascontiguousarray(x, dtype=float), float(force), out)
            return out
        return plant_rhs(self.p, x, force, self.stops)

    def rk4(self, x, force: float, h: float) -> np.ndarray:
        """One RK4 step with the force held (stepper.rk4_step, or its compiled twin)."""
        if self.compiled:
            return np.asarray(self._fast.rk4_step(self._with_stops, np.ascontiguousarray(x, dtype=float),
                                                  float(force), float(h)))
        return rk4_step(self.p, x, force, h, self.stops)


class IntegrationError(RuntimeError):
    """The solver gave up (for example, step size underflow) with a finite state."""


@dataclass
class Trajectory:
    """A sampled trajectory.

    Attributes
    ----------
    t : ndarray (n,)
        Sample times k dt_out, s, from 0 to t_final inclusive.
    x : ndarray (n, 6)
        States [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s].
    force : ndarray (n,)
        Actuator force on the cart at each sample, after force_limit, N (the
        held command for a closed loop; the end-stop force is not included).
    method : str
        Integration method used (``DOP853``, ``rk4``, ...).
    nfev : int
        Number of right-hand-side evaluations.
    contact : ndarray (n,) of bool or None
        Cart beyond an end stop (|q1| > half_length) at each sample; None
        without end stops.
    contact_onsets : tuple of float
        Times (s) the cart hit an end stop (event times for the adaptive
        methods, the end of the first step in contact for rk4).
    rtol, atol, dt, max_step : float or None
        Solver settings used (None where they do not apply).
    default : bool
        True if this is the accurate default method.
    """

    t: np.ndarray
    x: np.ndarray
    force: np.ndarray
    method: str
    nfev: int
    contact: Optional[np.ndarray] = None
    contact_onsets: tuple = ()
    rtol: Optional[float] = None
    atol: Optional[float] = None
    dt: Optional[float] = None
    max_step: Optional[float] = None
    default: bool = False

    @property
    def q(self) -> np.ndarray:
        """Positions (n, 3): m, rad, rad."""
        return self.x[:, :3]

    @property
    def qd(self) -> np.ndarray:
        """Velocities (n, 3): m/s, rad/s, rad/s."""
        return self.x[:, 3:]

    def describe_method(self) -> str:
        """For example ``DOP853 (default) rtol=1e-10 atol=1e-10 max_step=0.0422 s``."""
        parts = [self.method + (" (default)" if self.default else "")]
        if self.rtol is not None:
            parts.append(f"rtol={self.rtol:g} atol={self.atol:g}")
        if self.max_step is not None and math.isfinite(self.max_step):
            parts.append(f"max_step={self.max_step:.3g} s")
        if self.dt is not None:
            parts.append(f"dt={self.dt:g} s")
        return " ".join(parts)

    def to_csv(self, path) -> None:
        """Write ``t,q1,q2,q3,q1d,q2d,q3d`` rows, one per sample, at full precision (repr).

        ``path`` is a file name or an open text file.
        """
        lines = [CSV_HEADER]
        for ti, xi in zip(self.t.tolist(), self.x.tolist()):
            lines.append(",".join(repr(float(v)) for v in (ti, *xi)))
        text = "\n".join(lines) + "\n"
        if hasattr(path, "write"):
            path.write(text)
        else:
            Path(path).write_text(text)


# ---------------------------------------------------------------------------
# validation

def _state(x0) -> np.ndarray:
    try:
        x = np.array(x0, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"x0 must be six numbers [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s], "
                         f"got {x0!r}") from None
    if x.shape != (6,):
        raise ValueError(f"x0 must be six numbers [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s], "
                         f"got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"x0 must be finite, got {x.tolist()}")
    return x


def _method(method) -> Optional[str]:
    if method is None:
        return None
    if isinstance(method, str):
        for name in METHODS:
            if method.strip().lower() == name.lower():
                return name
    raise ValueError(f"unknown integration method {method!r}; allowed: {', '.join(METHODS)} "
                     "(or none for the accurate default, DOP853 at rtol=atol=1e-10)")


def damping_step_cap(p: PlantParams, factor: float = _STEP_CAP_FACTOR) -> float:
    """Largest step (s) of the default method: factor / lambda_d.

    lambda_d (1/s) is the fastest decay rate of the friction alone, the largest
    generalised eigenvalue lambda of B v = lambda H(q) v over arm
    configurations q2 in {0, pi/2, pi}, q3 in {0, pi/2, pi} (the joint-space
    coupling is strongest with the arms straight or folded, q3 in {0, pi}).
    Returns inf without friction.
    """
    B = dyn.friction_matrix(p)
    if not np.any(B):
        return math.inf
    angles = (0.0, 0.5 * math.pi, math.pi)
    q = np.array([[0.0, a, b] for a in angles for b in angles])
    rate = 0.0
    for H in dyn.mass_matrix(p, q):
        ev = scipy.linalg.eigvals(B, H)
        rate = max(rate, float(np.max(ev.real)))
    return factor / rate if rate > 0 else math.inf


def _output_times(t_final: float, dt_out: float) -> np.ndarray:
    n = int(math.floor(t_final / dt_out + 1e-9))
    if n + 1 > _MAX_SAMPLES:
        raise ValueError(f"t_final / dt_out = {t_final / dt_out:.4g} samples is too many "
                         f"(at most {_MAX_SAMPLES}); use a larger dt_out")
    t = np.arange(n + 1, dtype=float) * dt_out
    return np.minimum(t, t_final)


# ---------------------------------------------------------------------------

def simulate(p: PlantParams, x0, t_final: float, *, dt_out: float = 0.01,
             force: Optional[Callable[[float], float]] = None,
             controller: Optional[Callable[[float, np.ndarray], float]] = None,
             control_period: Optional[float] = None, force_limit: Optional[float] = None,
             method: Optional[str] = None, rtol: Optional[float] = None, atol: Optional[float] = None,
             dt: Optional[float] = None, end_stops: Optional[EndStops] = None) -> Trajectory:
    """Simulate the plant from x0 at t = 0 to t_final.

    Parameters
    ----------
    p : PlantParams
    x0 : array_like (6,)
        Initial state [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s].
    t_final : float
        End time, s (> 0).
    dt_out : float
        Output sample spacing, s: samples at every multiple of dt_out from 0
        to t_final inclusive.
    force : callable f(t) -> N, or a number, optional
        Open-loop force on the cart.  If it has ``discontinuities`` (times, s),
        as the signals of ``integrate.signals`` do, the integration restarts there.
    controller : callable (t, x) -> N, optional
        Closed loop: called at t_k = k control_period with the true state at
        t_k; its output, clipped to +-force_limit, is held until t_{k+1}
        (zero-order hold).  ``controller.reset(0.0, x0)`` is called first if it
        exists.  Not together with ``force``.
    control_period : float
        Sample period of the controller, s (required with ``controller``).
    force_limit : float, optional
        Actuator limit, N: the force (open or closed loop) is clipped to +-force_limit.
    method : str, optional
        None (the accurate default, see the module docstring), ``"rk4"``
        (fixed step dt), or a scipy solve_ivp name: ``RK45``, ``RK23``,
        ``DOP853``, ``Radau``, ``BDF``, ``LSODA`` (case-insensitive).
    rtol, atol : float, optional
        Tolerances of an adaptive method.  Without ``method`` they replace the
        default's 1e-10 (one given alone sets both); with a scipy method name
        the missing ones take scipy's defaults (1e-3, 1e-6).
    dt : float, optional
        Step of ``"rk4"``, s (default 1e-3); ``dt`` without ``method`` selects rk4.
    end_stops : EndStops, optional
        Rail end stops; their contact force is added in the right-hand side.

    Returns
    -------
    Trajectory

    Raises
    ------
    ValueError
        On invalid input (the message says what is allowed), or when the force
        signal or the controller returns a non-finite value.
    NonFiniteStateError
        If the state becomes NaN or infinite; names the time.
    IntegrationError
        If an adaptive solver fails with a finite state.
    """
    if not isinstance(p, PlantParams):
        raise ValueError(f"p must be a PlantParams, got {type(p).__name__}")
    x0 = _state(x0)
    t_final = positive("t_final", t_final, "s")
    dt_out = positive("dt_out", dt_out, "s")
    t_out = _output_times(t_final, dt_out)
    t_end = float(t_out[-1])
    if force_limit is not None:
        force_limit = positive("force_limit", force_limit, "N")
    if end_stops is not None and not isinstance(end_stops, EndStops):
        raise ValueError(f"end_stops must be an EndStops or None, got {type(end_stops).__name__}")

    # force / controller
    if force is not None and controller is not None:
        raise ValueError("give either force (open loop) or controller (closed loop), not both")
    if force is not None and not callable(force):
        if isinstance(force, bool) or not isinstance(force, numbers.Real):
            raise ValueError(f"force must be a callable f(t) -> N or a number, got {force!r}")
        force = Constant(float(force))
    if controller is not None:
        if not callable(controller):
            raise ValueError(f"controller must be a callable (t, x) -> N, got {controller!r}")
        if control_period is None:
            raise ValueError("control_period (s) is required with a controller")
        control_period = positive("control_period", control_period, "s")
    elif control_period is not None:
        raise ValueError("control_period is only used with a controller")

    # method
    name = _method(method)
    if name is None and dt is not None and rtol is None and atol is None:
        name = "rk4"
    if name == "rk4":
        if rtol is not None or atol is not None:
            raise ValueError("rtol/atol apply to the adaptive methods, not to method='rk4' (use dt)")
        dt = DEFAULT_RK4_STEP if dt is None else positive("dt", dt, "s")
    else:
        if dt is not None:
            raise ValueError(f"dt is the step of method='rk4'; the adaptive method "
                             f"{name or DEFAULT_METHOD} takes rtol/atol instead")
        for tol_name, tol in (("rtol", rtol), ("atol", atol)):
            if tol is not None:
                positive(tol_name, tol, "(relative)" if tol_name == "rtol" else "(state units)")
        if rtol is not None and rtol < 100 * np.finfo(float).eps:
            raise ValueError(f"rtol must be >= {100 * np.finfo(float).eps:.3g} (100 machine epsilons), got {rtol!r}")

    run = _Run(p, x0, t_out, t_end, force, controller, control_period, force_limit, end_stops)
    if name == "rk4":
        with np.errstate(all="ignore"):  # overflow is reported as NonFiniteStateError
            run.integrate_rk4(dt)
        return run.trajectory("rk4", dt=dt)
    default = name is None
    if default:
        name = DEFAULT_METHOD
        if rtol is None and atol is None:
            rtol, atol = DEFAULT_RTOL, DEFAULT_ATOL
        elif rtol is None:
            rtol = atol
        elif atol is None:
            atol = rtol
        max_step = damping_step_cap(p)
    else:
        rtol = 1e-3 if rtol is None else float(rtol)
        atol = 1e-6 if atol is None else float(atol)
        max_step = math.inf
    with np.errstate(all="ignore"):  # overflow is reported as NonFiniteStateError
        run.integrate_adaptive(name, float(rtol), float(atol), max_step)
    return run.trajectory(name, rtol=float(rtol), atol=float(atol), max_step=max_step, default=default)


class _Run:
    """State of one simulate() call: segments, outputs, counters."""

    def __init__(self, p, x0, t_out, t_end, force, controller, control_period, force_limit, end_stops):
        self.p = p
        self.x0 = x0
        self.t_out = t_out
        self.t_end = t_end
        self.force_fn = force
        self.controller = controller
        self.period = control_period
        self.limit = force_limit
        self.stops = end_stops
        self.plant = _Plant(p, end_stops)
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
        rhs = self.plant.rhs_stops
        fm = f(t + 0.5 * h)
        k1 = rhs(x, f(t))
        k2 = rhs(x + 0.5 * h * k1, fm)
        k3 = rhs(x + 0.5 * h * k2, fm)
        k4 = rhs(x + h * k3, f(t + h))
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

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
