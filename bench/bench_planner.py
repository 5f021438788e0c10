"""Figures of the minimum-time planner (mintime) and replan_swingup (issue 11 items 1, 2, 3, 5).

Run through ``bench/run_all.py`` (``make bench``) or alone: ``python bench/bench_planner.py [TABLE ...]``
(tables: t_min, nominal, random_states, monte_carlo, tradeoff, handout, leaderboard; default all but
monte_carlo, tradeoff and handout, which take hours on the shared 2 cores: name them, or set
CARTPEND_BENCH_PLANNER_FULL=1).
Nothing here is a test.  Conventions of bench/bench_trajopt.py: RK4 at 1 kHz with the rail end stops,
200 Hz control with the force held; Monte Carlo: every nonzero plant parameter within +-10 %, the
measurement noise of bench_trajopt, one control period of delay, success = swing-up (both arms
within 0.05 rad of upright for 2 s) within 2.5 s and no end-stop contact.

Tables
------
t_min
    The minimum-time swing-up on lab from hanging at rest (N = 60) for the issue's four cases, T and
    the solve time: 40 N and the whole rail (elbow may turn), q3(T) = 0, the trajopt's margins (32 N,
    +-0.4 m, cart back at 0, q3 = 0), 20 N.
nominal
    replan_swingup on nominal lab from hanging at rest: the rest plan's T and margins, the swing-up
    time and its ratio to T_min.
random_states
    replan_swingup from random states (arms uniform in [-pi, pi), rates within +-2 rad/s, cart
    within +-0.2 m at rest), 6 s each, nominal plant: balanced (swing-up criterion met) and on the
    rail; every re-plan's wall time (the worker's solve and TVLQR design).
monte_carlo
    replan_swingup from hanging at rest under the bench's perturbations.
tradeoff
    Swing-up time (nominal) and Monte Carlo success against the force headroom (force_fraction);
    writes docs/planner_tradeoff.png.
handout
    The handout preset (200 kg cart, joint damping 10 N m s/rad), rail +-2 m: does the planner find a
    swing-up from rest at each force limit of a ladder (handout_min_force; only when named: hours).
leaderboard
    RealAIGym leaderboard figures (cartpend_control.metrics.run_metrics) of every swing-up
    controller on nominal lab from rest, with the ratio of the swing-up time to T_min.
"""
from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchlib import ROOT  # noqa: E402 (importing benchlib puts the workspace on sys.path)

from bench_trajopt import (DT, LAB_FORCE, LAB_RAIL, NOISE_SIGMA, SUBSTEPS, closed_loop,  # noqa: E402
                           lab_plant, swingup_time)

from cartpend_control import metrics  # noqa: E402
from cartpend_control.planning.mintime import MinTimePlanner  # noqa: E402
from cartpend_control.registry import make_controller  # noqa: E402
from cartpend_control.planning.plan import TrajectoryOptimizationError  # noqa: E402

#: s, T_min measured by t_min() (N = 60); the leaderboard's reference
T_MIN_CASES = [
    ("40 N, rail +-0.5 m, cart free, elbow may turn", dict(force_fraction=1.0, rail_margin=0.0),
     [(math.pi, 0.0), (math.pi, -2 * math.pi)]),
    ("40 N, rail +-0.5 m, cart free, q3(T) = 0", dict(force_fraction=1.0, rail_margin=0.0),
     [(math.pi, 0.0)]),
    ("32 N, rail +-0.4 m, cart back at 0, q3(T) = 0 (trajopt margins)",
     dict(force_fraction=0.8, rail_margin=0.1, cart_final=0.0), [(math.pi, 0.0)]),
    ("20 N, rail +-0.5 m, cart free, elbow may turn", dict(force_fraction=0.5, rail_margin=0.0),
     [(math.pi, 0.0), (math.pi, -2 * math.pi)]),
]


def search(planner, ends, **kw):
    """Every end from the straight line, both counter-swings and 4 bang-bang rollouts (1024 samples,
    seed 1); the least T.  Mirror symmetry of the rest start: q2 -> +pi only."""
    best, tried = None, []
    for end in ends:
        try:
            sol = planner.solve(np.zeros(6), rail_length=LAB_RAIL, ends=[end],
                                guesses=("straight", "swing-", "swing+"), rollouts=4,
                                rollout_samples=1024, seed=1, time_guess=1.0, **kw)
        except TrajectoryOptimizationError as exc:
            tried.append(str(exc))
            continue
        tried += sol.settings["report"]["tried"]
        if best is None or sol.duration < best.duration:
            best = sol
    return best, tried


def t_min(lab, intervals: int = 60) -> list[dict]:
    planner = MinTimePlanner(lab, force_limit=LAB_FORCE, intervals=intervals, effort_weight=1e-3)
    rows = []
    for label, kw, ends in T_MIN_CASES:
        started = time.perf_counter()
        sol, tried = search(planner, ends, **kw)
        wall = time.perf_counter() - started
        rep = sol.settings["report"]
        n_ok = sum("Succeeded" in t for t in tried)
        rows.append({"case": label, "T_min_s": sol.duration, "end_q2_q3": str(np.round(rep["end"], 3)),
                     "peak_force_N": rep["peak_force"], "peak_abs_q1_m": rep["peak_cart"],
                     "time_at_bound": float(np.mean(np.abs(np.r_[sol.u, sol.u_mid])
                                                    > 0.98 * rep["force_bound"])),
                     "tries_converged": f"{n_ok}/{len(tried)}", "wall_s": wall,
                     "intervals": intervals})
    return rows


def _loop(plant, ctrl, x0, t_final, *, noise=None, delay=0, rng=None):
    """Closed loop from x0 (bench_trajopt.closed_loop starts at rest only)."""
    from cartpend_bringup.evaluate_run import closed_loop as library_closed_loop
    return library_closed_loop(plant, ctrl, t_final, dt=DT, substeps=SUBSTEPS, force_limit=LAB_FORCE,
                               rail=LAB_RAIL, x0=x0, sigma=noise, delay=delay, rng=rng)


def nominal(lab, t_min_s: float) -> list[dict]:
    c = make_controller("replan_swingup", {}, lab, dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
    x, f = closed_loop(lab, c, c.rest_solution.duration + 3.0, force_limit=LAB_FORCE, rail=LAB_RAIL)
    m = metrics.run_metrics(x, f, DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL, within=2.5)
    rep = c.rest_solution.settings["report"]
    return [{"controller": "replan_swingup (defaults)", "plan_T_s": c.rest_solution.duration,
             "plan_end": str(np.round(rep["end"], 3)), "force_bound_N": rep["force_bound"],
             "rail_bound_m": rep["rail_bound"], "swingup_time_s": m["swingup_time_s"],
             "ratio_to_T_min": m["swingup_time_s"] / t_min_s, "peak_force_N": m["peak_force_N"],
             "max_abs_q1_m": m["max_abs_q1_m"], "rest_plan_solve_s": rep["solve_time"]}]


def random_states(lab, runs: int = 30, seed: int = 11, t_final: float = 6.0) -> tuple[list, list]:
    """replan_swingup on the nominal plant from random states (cart within +-0.2 m at rest, both arms
    anywhere, their rates within +-2 rad/s: the one draw's initial box), no noise or delay."""
    from cartpend_bringup import evaluate
    from cartpend_bringup.evaluate_run import draw_runs

    c = make_controller("replan_swingup", {}, lab, dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
    camp = evaluate.load_campaign(None, preset="lab", controllers=["replan_swingup"], runs=runs, seed=seed,
                                  plant=0.0, noise=0.0, delay=0, t_final=t_final,
                                  initial={"centre": [0.0] * 6,
                                           "half_width": [0.2, math.pi, math.pi, 0.0, 2.0, 2.0]})
    rows, walls, fails = [], [], 0
    for i, spec in enumerate(draw_runs(camp, lab)):
        x0 = np.asarray(spec.x0)
        c.plans.clear()
        x, f = _loop(lab, c, x0, t_final)
        ts = swingup_time(x, hold=1.0)
        on_rail = bool(np.max(np.abs(x[:, 0])) < LAB_RAIL / 2)
        ok = math.isfinite(ts) and on_rail and c.status().phase == "balance"
        walls += [p.solve_time for p in c.plans if p.status == "ok"]
        fails += sum(p.status != "ok" for p in c.plans)
        rows.append({"run": i, "x0": str(np.round(x0, 2)), "balanced": ok,
                     "upright_from_s": ts, "plans": len(c.plans),
                     "failed_plans": sum(p.status != "ok" for p in c.plans),
                     "max_abs_q1_m": float(np.max(np.abs(x[:, 0]))), "final_phase": c.status().phase})
    w = np.array(walls) if walls else np.array([math.nan])
    ok = np.array([r["balanced"] for r in rows])
    ts = np.array([r["upright_from_s"] for r in rows])
    summary = [{"runs": runs, "balanced_rate": float(ok.mean()),
                "upright_from_median_s": float(np.median(ts[np.isfinite(ts)])) if ok.any() else math.nan,
                "plans_per_run_mean": float(np.mean([r["plans"] for r in rows])),
                "failed_plans": int(fails),
                "replan_wall_median_s": float(np.median(w)), "replan_wall_p95_s": float(np.percentile(w, 95)),
                "replan_wall_max_s": float(np.max(w)), "replans_timed": int(np.isfinite(w).sum())}]
    return summary, rows


#: s, length of a full-controller Monte Carlo run (cartpend evaluate's default): the 2.5 s criterion
#: plus the 2 s hold of the swing-up time fit in it
MC_T_FINAL = 4.6


def monte_carlo(lab, runs: int = 40, seed: int = 20251213, params=None, label="default",
                workers: int = 0) -> dict:
    """replan_swingup from hanging at rest under the bench's perturbations, through cartpend
    evaluate's library (``workers`` local Dask workers; 0: this process), its one draw. ``lab``
    is the lab preset's plant, which the campaign loads itself."""
    from cartpend_bringup import evaluate
    # 4.6 s as cartpend evaluate: a swing-up by 2.5 s (after a re-plan) and its 2 s hold fit in
    camp = evaluate.load_campaign(None, preset="lab", runs=runs, seed=seed,
                                  controllers=[{"name": "replan_swingup", "params": dict(params or {})}],
                                  t_final=MC_T_FINAL, plant=0.10, noise=1.0, delay=1, initial="hanging",
                                  within=2.5)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_mc_") as out:
        s = evaluate.run_campaign(camp, out, workers=workers, progress=False, figures=False,
                                  log=lambda m: None)
        _, rows = evaluate.read_runs(Path(out) / "runs.csv")
    e = s["controllers"]["replan_swingup"]
    c = evaluate.make_controller(camp, camp["controllers"][0])       # the design the runs used
    lo, hi = e["success_rate_wilson95"]
    return {"design": label, "force_fraction": c.params["force_fraction"],
            "plan_T_s": c.rest_solution.duration, "runs": runs, "success_rate": e["success_rate"],
            "wilson95": f"[{lo:.3f}, {hi:.3f}]",
            "swingup_median_s": e["swingup_time_median_s"] or math.nan,
            "swingup_p95_s": e["swingup_time_p95_s"] or math.nan,
            "runs_with_replans": sum(1 for r in rows if r["replans"] not in ("", "0"))}


#: the tracker of the trade-off: replan_swingup's rest-plan tracker alone (nmpc_rti along the
#: minimum-time rest plan, the plant identified during the swing-up), no re-plan; in the Monte
#: Carlo the loop's one period of delay is declared (latency = dt), in the nominal run there is none
TRACKER = {"nmpc_rti.reference": "mintime", "nmpc_rti.identify": True}

#: (label, replan_swingup parameters of the rest plan) of the trade-off's points; "trajopt_swingup"
#: is the reference: that controller itself (fixed 2 s, minimum effort, its TVLQR)
TRADEOFF_POINTS = [(f"force_fraction {ff:g}", {"replan_swingup.force_fraction": ff})
                   for ff in (1.0, 0.9, 0.8, 0.7, 0.6, 0.5)] + [
    ("force_fraction 0.8, cart_end centre", {"replan_swingup.cart_end": "centre"}),
    ("force_fraction 0.9, cart_end centre", {"replan_swingup.force_fraction": 0.9,
                                             "replan_swingup.cart_end": "centre"}),
    ("force_fraction 1, no rail margins", {"replan_swingup.force_fraction": 1.0,
                                           "replan_swingup.rail_margin": 0.0,
                                           "replan_swingup.end_margin": 0.0, "nmpc_rti.rail_margin": 0.0}),
    ("trajopt_swingup", None)]


def _campaign_rows(controllers, runs: int, perturbed: bool, workers: int) -> tuple[dict, list]:
    """cartpend evaluate's library on lab from hanging at rest: the bench's Monte Carlo (perturbed)
    or one nominal run without noise or delay; (summary, runs.csv rows)."""
    from cartpend_bringup import evaluate
    pert = dict(plant=0.10, noise=1.0, delay=1) if perturbed else dict(plant=0.0, noise=0.0, delay=0)
    camp = evaluate.load_campaign(None, preset="lab", runs=runs, seed=20251213,
                                  controllers=controllers, t_final=MC_T_FINAL, initial="hanging",
                                  within=2.5, **pert)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_tradeoff_") as out:
        s = evaluate.run_campaign(camp, out, workers=workers, progress=False, figures=False,
                                  log=lambda m: None)
        _, rows = evaluate.read_runs(Path(out) / "runs.csv")
    return s, rows


def tradeoff_rows(lab, points, runs: int, t_min_s: float, workers: int = 2) -> list:
    """Every point: its rest plan (T, end, force bound), the nominal swing-up (no noise, no delay)
    and the Monte Carlo (the bench's 200 draws; the delay declared to the MPC) of TRACKER along it;
    ``trajopt_swingup`` as itself."""
    ctl_nom, ctl_mc, plans = [], [], {}
    for label, params in points:
        if params is None:
            ctl_nom.append({"name": label, "label": label, "params": {}})
            ctl_mc.append({"name": label, "label": label, "params": {}})
            c = make_controller(label, {}, lab, dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
            plans[label] = (c.plan.duration, "[3.142 0.]", 0.8 * LAB_FORCE)
            continue
        try:
            c = make_controller("replan_swingup", dict(params, **{"replan_swingup.tracker": "tvlqr"}), lab, dt=DT,
                              force_limit=LAB_FORCE, rail_length=LAB_RAIL)
        except TrajectoryOptimizationError as exc:
            plans[label] = None
            print({"point": label, "error": str(exc)[:160]}, flush=True)
            continue
        rep = c.rest_solution.settings["report"]
        plans[label] = (c.rest_solution.duration, str(np.round(rep["end"], 3)), rep["force_bound"])
        ctl_nom.append({"name": "nmpc_rti", "label": label, "params": dict(TRACKER, **params)})
        ctl_mc.append({"name": "nmpc_rti", "label": label,
                       "params": dict(TRACKER, **params, **{"nmpc_rti.latency": DT})})
    nom, _ = _campaign_rows(ctl_nom, 1, False, workers)
    mc, _ = _campaign_rows(ctl_mc, runs, True, workers)
    rows = []
    for label, _ in points:
        if plans.get(label) is None:
            rows.append({"point": label, "plan_T_s": math.nan, "error": "no rest plan"})
            continue
        T, end, bound = plans[label]
        n, m = nom["controllers"][label], mc["controllers"][label]
        ts = n["swingup_time_median_s"] if n["successes"] else math.nan
        lo, hi = m["success_rate_wilson95"]
        rows.append({"point": label, "plan_T_s": T, "plan_end": end, "force_bound_N": bound,
                     "nominal_swingup_s": ts, "ratio_to_T_min": ts / t_min_s, "mc_runs": m["runs"],
                     "mc_success": m["success_rate"], "mc_wilson95": f"[{lo:.3f}, {hi:.3f}]",
                     "mc_swingup_median_s": m["swingup_time_median_s"] or math.nan})
    return rows


def plot_tradeoff(rows, png: Path, t_min_s: float) -> None:
    """Monte Carlo success (Wilson 95 % bars) against the nominal swing-up time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.6, 4.4))
    pts = [r for r in rows if math.isfinite(r.get("nominal_swingup_s", math.nan))]
    line = sorted((r for r in pts if r["point"].startswith("force_fraction")
                   and "," not in r["point"]), key=lambda r: r["nominal_swingup_s"])
    ax.axvline(t_min_s, color="0.5", ls=":", lw=0.8, label=f"T_min = {t_min_s:.3f} s")
    labels: dict = {}          # points at the same place share one label
    for r in pts:
        lo, hi = (float(v) for v in r["mc_wilson95"].strip("[]").split(","))
        y = 100 * r["mc_success"]
        ref = r["point"] == "trajopt_swingup"
        ax.errorbar(r["nominal_swingup_s"], y, yerr=[[y - 100 * lo], [100 * hi - y]],
                    fmt="*" if ref else "o", ms=9 if ref else 5, capsize=3,
                    color="0.4" if ref else ("C1" if "," in r["point"] else "C0"))
        key = (round(r["nominal_swingup_s"], 3), round(y, 1))
        labels.setdefault(key, []).append(r["point"].replace("force_fraction ", "ff ").replace(
            "trajopt_swingup", "trajopt_swingup\n(2 s, min. effort)"))
    blue = 0
    for (x, y), names in sorted(labels.items()):
        variant = all(n.startswith("ff") and "," in n for n in names)   # orange: labels on the left
        if not variant:
            blue += 1
        ax.annotate(" = ".join(names), (x, y), textcoords="offset points", fontsize=7,
                    xytext=(8, -10 if variant else (6 if blue % 2 else -12)), ha="left")
    ax.set_xlim(min(r["nominal_swingup_s"] for r in pts) - 0.1,
                max(r["nominal_swingup_s"] for r in pts) + 0.45)
    ax.plot([r["nominal_swingup_s"] for r in line], [100 * r["mc_success"] for r in line], "-",
            color="C0", lw=0.8)
    ax.axhline(95, color="C3", ls="--", lw=0.8, label="target: 95 % success")
    ax.axvline(0.85, color="C2", ls="--", lw=0.8, label="target: nominal <= 0.85 s")
    ax.set_xlabel("nominal swing-up time (s), lab, from hanging at rest")
    ax.set_ylabel(f"Monte Carlo success (%), {pts[0]['mc_runs']} runs, Wilson 95 %")
    ax.set_title("replan_swingup rest plans tracked by nmpc_rti with identification (no re-plan):\n"
                 "headroom trade-off; Monte Carlo with the one period of delay declared", fontsize=9)
    ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def tradeoff(lab, t_min_s: float, points=None, runs: int = 200, png: Path | None = None) -> list:
    """Every point of TRADEOFF_POINTS (tradeoff_rows), and the PNG (plot_tradeoff)."""
    rows = tradeoff_rows(lab, points or TRADEOFF_POINTS, runs, t_min_s)
    for r in rows:
        print(r, flush=True)
    if png is not None:
        plot_tradeoff([r for r in rows if "error" not in r], png, t_min_s)
    return rows


#: (label, controller, parameters) of the leaderboard; "best mode": replan_swingup without margins
#: (40 N, the whole rail, the cart's end free; the rail guard 1 cm: the plan passes 3 cm from an end)
BEST_MODE = {"replan_swingup.force_fraction": 1.0, "replan_swingup.rail_margin": 0.0,
             "replan_swingup.end_margin": 0.0, "replan_swingup.rail_guard": 0.01,
             "nmpc_rti.rail_margin": 0.0}
LEADERBOARD = [(n, n, {}) for n in ("energy_swingup", "trajopt_swingup", "nmpc", "nmpc_rti")] + [
    ("replan_swingup", "replan_swingup", {}),
    ("replan_swingup, tracker tvlqr", "replan_swingup", {"replan_swingup.tracker": "tvlqr"}),
    ("replan_swingup, best mode (no margins)", "replan_swingup", BEST_MODE)]


def leaderboard(lab, t_min_s: float) -> list[dict]:
    rows = []
    from cartpend_control.registry import ControllerUnavailableError
    for label, name, params in LEADERBOARD:
        try:
            c = make_controller(name, params, lab, dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
        except (ControllerUnavailableError, ValueError) as exc:     # not registered or not built
            rows.append({"controller": label, "success": f"unavailable: {str(exc)[:60]}"})
            continue
        t_final = 8.0 if name == "energy_swingup" else 5.0
        x, f = closed_loop(lab, c, t_final, force_limit=LAB_FORCE, rail=LAB_RAIL)
        m = metrics.run_metrics(x, f, DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL, criterion="final")
        rows.append({"controller": label, "success": m["success"], "swingup_time_s": m["swingup_time_s"],
                     "ratio_to_T_min": m["swingup_time_s"] / t_min_s, "energy_J": m["energy_J"],
                     "int_F2_dt_N2s": m["force_squared_integral_N2s"],
                     "force_smoothness_N": m["force_smoothness_N"], "velocity_cost": m["velocity_cost"],
                     "peak_force_N": m["peak_force_N"], "max_abs_q1_m": m["max_abs_q1_m"],
                     "run_s": t_final})
    return rows


#: the rail assumed for the handout's minimum force (the issue's independent computation: +-2 m)
HANDOUT_RAIL = 4.0


def handout_min_force(forces=(10e3, 12e3, 15e3, 20e3, 30e3), rail_length: float = HANDOUT_RAIL,
                      intervals: int = 60, time_guesses=(3.0, 5.0, 8.0), max_time: float = 12.0) -> list:
    """The handout preset (200 kg cart, joint damping 10 N m s/rad): for each force limit, does the
    minimum-time planner find a swing-up from hanging at rest with the rail at +-rail_length / 2
    (no margins, cart free, both ends q3 = 0 and the elbow a turn round)?  Guesses: the straight
    line, both counter-swings and 4 bang-bang rollouts, for each time guess in turn until one
    converges.  The first force of the ladder that converges is the planner's minimum (to the
    ladder's step)."""
    from cartpend_sim.model.params import PlantParams
    handout = PlantParams()
    rows = []
    for F in forces:
        planner = MinTimePlanner(handout, force_limit=F, intervals=intervals, effort_weight=1e-3,
                                 max_iter=500)
        started = time.perf_counter()
        sol, errors = None, []
        for tg in time_guesses:
            try:
                sol = planner.solve(np.zeros(6), rail_length=rail_length,
                                    ends=[(math.pi, 0.0), (math.pi, -2 * math.pi)],
                                    guesses=("straight", "swing-", "swing+"), rollouts=4,
                                    rollout_samples=512, seed=1, time_guess=tg, max_time=max_time)
                break
            except TrajectoryOptimizationError as exc:
                errors.append(f"{tg:g} s: {exc.status}")
        row = {"force_limit_N": F, "rail_m": f"+-{rail_length / 2:g}", "found": sol is not None,
               "wall_s": time.perf_counter() - started, "intervals": intervals}
        if sol is not None:
            rep = sol.settings["report"]
            row.update({"T_s": sol.duration, "end_q2_q3": str(np.round(rep["end"], 3)),
                        "peak_force_N": rep["peak_force"], "peak_abs_q1_m": rep["peak_cart"]})
        else:
            row["tries"] = "; ".join(errors)
        rows.append(row)
        print(row, flush=True)
    return rows


def run(tables=None) -> dict:
    # make bench runs the tables of a few minutes; the Monte Carlo (about 70 s per run at a load of
    # 6-15 on the 2 cores: re-plans) and the trade-off only when named, or with
    # CARTPEND_BENCH_PLANNER_FULL=1
    full = ["t_min", "nominal", "random_states", "monte_carlo", "tradeoff", "leaderboard"]
    tables = tables or (full if os.environ.get("CARTPEND_BENCH_PLANNER_FULL") == "1" else
                        ["t_min", "nominal", "random_states", "leaderboard"])
    lab = lab_plant()
    out = {}
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_") as cache:
        old = os.environ.get("CARTPEND_CACHE_DIR")
        os.environ["CARTPEND_CACHE_DIR"] = cache
        try:
            # T_min is measured in this run whenever a table needs it: no typed-in value
            if "t_min" in tables or set(tables) & {"nominal", "tradeoff", "leaderboard"}:
                out["t_min"] = t_min(lab)
            t_min_s = out["t_min"][0]["T_min_s"] if "t_min" in out else math.nan
            if "nominal" in tables:
                out["nominal"] = nominal(lab, t_min_s)
            if "random_states" in tables:
                out["random_states"], out["random_states_runs"] = random_states(lab)
            if "monte_carlo" in tables:
                out["monte_carlo"] = [monte_carlo(lab)]
            if "tradeoff" in tables:
                out["tradeoff"] = tradeoff(lab, png=ROOT / "docs" / "planner_tradeoff.png", t_min_s=t_min_s)
            if "handout" in tables:
                out["handout_min_force"] = handout_min_force()
            if "leaderboard" in tables:
                out["leaderboard"] = leaderboard(lab, t_min_s)
        finally:
            if old is None:
                os.environ.pop("CARTPEND_CACHE_DIR", None)
            else:
                os.environ["CARTPEND_CACHE_DIR"] = old
    out["conventions"] = {"noise_sigma": NOISE_SIGMA.tolist(), "delay_periods": 1, "dt_s": DT,
                          "physics": "RK4 1 kHz, end stops, compiled (model.fast)"}
    return out


if __name__ == "__main__":
    from run_all import print_result

    started = time.perf_counter()
    print_result("bench_planner", run(sys.argv[1:] or None))
    print(f"\nwall time {time.perf_counter() - started:.1f} s")
