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
the compiled twin in ``model.fast`` (the same equations, checked against
the numpy model in tests/unit/test_fast.py; about 1 us instead of 50 us per
evaluation; ``USE_COMPILED = False`` takes the numpy path).  ``"rk4"`` is ``stepper.rk4_step``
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
from typing import Callable, Optional

import numpy as np
import scipy.linalg

from ..model import dynamics as dyn
from ..model.params import PlantParams
from ..schema import positive
from .run import Run
from .signals import Constant
from .stepper import EndStops
from .trajectory import CSV_HEADER, IntegrationError, Trajectory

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
    "method_name",
    "CSV_HEADER",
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
#: evaluate the right-hand side with the compiled kernels of model.fast (same equations, checked
#: against model.dynamics to ~1e-15 in tests/unit/test_fast.py; about 50x faster per evaluation);
#: False: the numpy reference path (bench/bench_accuracy.py and the tests compare the two)
USE_COMPILED = True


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


def method_name(method) -> Optional[str]:
    """The canonical name of an integration method given in any case (None: the default).

    Raises ValueError naming the allowed methods."""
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
    name = method_name(method)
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

    run = Run(p, x0, t_out, t_end, force, controller, control_period, force_limit, end_stops, USE_COMPILED)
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
