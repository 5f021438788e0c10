"""The cheap figures of record: each one a deterministic offline computation (no ROS, no wall clock).

``bench/figures.py`` (``make figures``) computes them into the results file
``bench/results/figures.json`` and ``tests/figures`` computes them again and fails on drift
(docs/benchmarks.md, "Figures of record"). Each figure is one function of this module, named in
:data:`CHEAP` with its unit, the tolerance its test allows and the command that reproduces it alone.

* ``<controller>.mc40_successes``: :data:`MC_CAMPAIGN`, a fixed, seeded campaign of 40 draws (the
  project's one draw, :func:`cartpend_bringup.evaluate_run.draw_runs`) from hanging at rest: every
  nonzero plant parameter within +-10 % (the controller keeps the nominal design), the bench's
  measurement noise, one control period of delay, 6 s (10 s for energy_swingup); success = both arms within 0.05 rad of
  upright for the last 2 s and the cart never at an end stop. Held exactly.
* ``<controller>.nominal_swingup_s``: the swing-up time (:func:`cartpend_control.metrics.time_to_upright`)
  on the nominal lab plant from hanging at rest, no noise, no delay. Held within 0.01 s.
* ``planner.t_min_s``: the rig's minimum swing-up time (lab, 40 N, rail +-0.5 m, cart end free, the
  elbow one turn round; 60 intervals). Held within 1e-3 s.
* ``nmpc_rti.force_difference_to_ipopt_n``: along the nominal swing-up driven by nmpc_rti, the
  largest difference between its force and nmpc's (IPOPT to convergence) on the same states: at
  most 0.05 N, and within 0.005 N of its record.

``nmpc`` (IPOPT every period, about 40 ms a call) is not in the 40-draw Monte Carlo: its 40 runs would
take about half an hour; its Monte Carlo stays in the benchmarks.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from typing import Callable

import numpy as np

#: the swing-up controllers whose 40-draw Monte Carlo is held
MC_CONTROLLERS = ("energy_swingup", "trajopt_swingup", "nmpc_rti", "replan_swingup")
#: the swing-up controllers whose nominal swing-up time is held
#: local Dask workers of the Monte Carlo figures (the counts do not depend on it)
WORKERS = 2
NOMINAL_CONTROLLERS = ("energy_swingup", "trajopt_swingup", "nmpc", "nmpc_rti", "replan_swingup")
#: the 40-draw campaign (keywords of cartpend_bringup.evaluate.load_campaign; t_final: :func:`horizon`)
MC_CAMPAIGN = dict(preset="lab", runs=40, seed=2026, plant=0.10, noise=1.0, delay=1,
                   initial="hanging", criterion="final", hold=2.0, tol=0.05)


def horizon(controller: str) -> float:
    """Run length, s: 6 s; 10 s for energy_swingup, which pumps for several swings before its catch."""
    return 10.0 if controller == "energy_swingup" else 6.0


@dataclass(frozen=True)
class Figure:
    """One figure of record: how to compute it, its unit, the drift its test allows."""

    compute: Callable[[], float]
    unit: str
    tolerance: float          # 0: held exactly
    command: str
    limit: float | None = None   # an upper bound the figure must meet too


def monte_carlo_successes(controller: str, workers: int = 0) -> int:
    """Successes of ``controller`` in :data:`MC_CAMPAIGN` (``workers`` local Dask workers, 0: this
    process; the count does not depend on it)."""
    from cartpend_bringup import evaluate

    camp = evaluate.load_campaign(None, controllers=[controller], t_final=horizon(controller), **MC_CAMPAIGN)
    with tempfile.TemporaryDirectory(prefix="cartpend_figures_") as out:
        summary = evaluate.run_campaign(camp, out, workers=workers, progress=False, figures=False,
                                        log=lambda m: None)
    return int(summary["controllers"][controller]["successes"])


def nominal_swingup_s(controller: str) -> float:
    """Swing-up time of ``controller`` on the nominal lab plant from hanging at rest (s; inf if never)."""
    from cartpend_bringup import evaluate
    from cartpend_bringup.evaluate_run import draw_runs, simulate_spec
    from cartpend_control import metrics

    camp = evaluate.load_campaign(None, preset="lab", controllers=[controller], runs=1, seed=0,
                                  t_final=horizon(controller), plant=0.0, noise=0.0, delay=0,
                                  initial="hanging")
    ctrl = evaluate.make_controller(camp, camp["controllers"][0])
    spec = draw_runs(camp, evaluate.nominal_plant(camp))[0]
    x, _ = simulate_spec(camp, spec, ctrl)
    return float(metrics.swingup_time(x, camp["dt"]))


def t_min_s() -> float:
    """The minimum swing-up time of the lab rig (module docstring), s."""
    from cartpend_bringup.presets import load_preset
    from cartpend_control.planning.mintime import MinTimePlanner

    plant, flat = load_preset("lab")
    planner = MinTimePlanner(plant, force_limit=float(flat["force_limit"]), intervals=60, effort_weight=1e-3)
    sol = planner.solve(np.zeros(6), rail_length=float(flat["rail_length"]), ends=[(math.pi, -2.0 * math.pi)],
                        guesses=("straight", "swing-", "swing+"), rollouts=4, rollout_samples=1024, seed=1,
                        time_guess=1.0)
    return float(sol.duration)


def rti_ipopt_max_force_difference_N() -> float:
    """Largest |F_nmpc - F_nmpc_rti| (N) on the states of the nominal swing-up driven by nmpc_rti
    (RK4 at the physics rate, zero-order hold, the rail's end stops), both called on every state."""
    from cartpend_bringup.presets import load_preset
    from cartpend_control.registry import make_controller
    from cartpend_sim.integrate.stepper import EndStops, rk4_step

    plant, flat = load_preset("lab")
    dt = 1.0 / float(flat["control_rate"])
    sub = int(round(float(flat["physics_rate"]) * dt))
    kw = dict(dt=dt, force_limit=float(flat["force_limit"]), rail_length=float(flat["rail_length"]))
    ipopt, rti = make_controller("nmpc", {}, plant, **kw), make_controller("nmpc_rti", {}, plant, **kw)
    stops = EndStops.for_plant(plant, kw["rail_length"])
    x = np.zeros(6)
    ipopt.reset(0.0, x.copy())
    rti.reset(0.0, x.copy())
    worst = 0.0
    for k in range(int(round(4.6 / dt))):
        u_rti = float(rti(k * dt, x.copy()))
        worst = max(worst, abs(float(ipopt(k * dt, x.copy())) - u_rti))
        for _ in range(sub):
            x = rk4_step(plant, x, u_rti, dt / sub, stops)
    return worst


def _cheap() -> dict[str, Figure]:
    out: dict[str, Figure] = {}
    for name in MC_CONTROLLERS:
        out[f"{name}.mc40_successes"] = Figure(
            lambda n=name: monte_carlo_successes(n, workers=WORKERS), "of 40", 0.0,
            f"python bench/figures.py {name}.mc40_successes")
    for name in NOMINAL_CONTROLLERS:
        out[f"{name}.nominal_swingup_s"] = Figure(
            lambda n=name: nominal_swingup_s(n), "s", 0.01, f"python bench/figures.py {name}.nominal_swingup_s")
    out["planner.t_min_s"] = Figure(t_min_s, "s", 1e-3, "python bench/figures.py planner.t_min_s")
    out["nmpc_rti.force_difference_to_ipopt_n"] = Figure(
        rti_ipopt_max_force_difference_N, "N", 0.005, "python bench/figures.py nmpc_rti.force_difference_to_ipopt_n",
        limit=0.05)
    return out


#: every cheap figure of record by key
CHEAP: dict[str, Figure] = _cheap()
