"""The issue's swing-up criterion, shared by the swing-up tests (energy_swingup, trajopt_swingup, nmpc)."""
from __future__ import annotations

import math

import numpy as np


def swingup_time(t, x, hold: float = 2.0, tol: float = 0.05) -> float:
    """First time from which |q2 - pi| and |q3| (wrapped) stay below `tol` rad for `hold` s; inf if never.

    t : (K,) equally spaced sample times, s;  x : (K, 6) states at t.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    wrap = lambda a: (a + math.pi) % (2.0 * math.pi) - math.pi  # noqa: E731
    up = (np.abs(wrap(x[:, 1] - math.pi)) < tol) & (np.abs(wrap(x[:, 2])) < tol)
    n = int(round(hold / (t[1] - t[0])))
    run = 0
    for k, ok in enumerate(up):
        run = run + 1 if ok else 0
        if run > n:
            return float(t[k - n])
    return math.inf


def swing_up_counting_sqp_steps(ctrl, plant, t_final: float, dt: float, force_limit: float, rail_length: float):
    """``ctrl`` from hanging at rest on ``plant`` (RK4 at 1 kHz, the rail's end stops, zero-order hold at
    ``dt``), with ``ctrl.last_solve.iterations`` recorded after each call (an NMPC's SQP steps).

    Returns (trajectory, iterations per call).
    """
    from cartpend_sim.integrate.simulate import simulate
    from cartpend_sim.integrate.stepper import EndStops

    steps = []

    def law(t, x):
        u = ctrl(t, x)
        steps.append(ctrl.last_solve.iterations)
        return u

    ctrl.reset(0.0, np.zeros(6))
    tr = simulate(plant, np.zeros(6), t_final, dt_out=dt, controller=law, control_period=dt,
                  force_limit=force_limit, method="rk4", dt=1e-3, end_stops=EndStops.for_plant(plant, rail_length))
    return tr, steps
