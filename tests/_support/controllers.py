"""Controllers built the one way the project composes them: through the registry.

``build("trajopt_swingup", LAB, {...}, dt=..., force_limit=..., rail_length=...)`` is
``cartpend_control.registry.make_controller`` with the plant first, as a test reads it.
"""
from __future__ import annotations

import numpy as np

from cartpend_control.registry import make_controller


def build(name: str, plant, params=None, **kw):
    """Controller ``name`` for ``plant`` with flat ``params`` (default none) and ``dt``,
    ``force_limit``, ``rail_length`` as keywords."""
    return make_controller(name, dict(params or {}), plant, **kw)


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
