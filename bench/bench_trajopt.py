"""Figures of trajopt_swingup (collocation + TVLQR) and tip_tracking (issue 5, items 5 and 6).

Run through ``bench/run_all.py`` (``make bench``) or alone: ``python bench/bench_trajopt.py``
(after ``. ./env.sh``; without it the source tree is put on sys.path).  Nothing here is a test.

Conventions (the same as bench/bench_controllers.py): the plant steps with RK4 at 1 kHz (5 steps per
5 ms control period), rail end stops of ``EndStops.for_plant`` where there is a rail; the controller
is called every 5 ms and its force, clipped to +-force_limit, is held.  The numba fast path
``cartpend_sim.model.fast.FastPlant`` steps the plant.

Tables
------
nominal
    trajopt_swingup on lab (40 N, rail +-0.5 m) and on handout (20 kN, no rail): solve time (s, a
    fresh solve, no cache), nominal duration, swing-up time (s, first time from which |q2 - pi| and
    |q3| stay below 0.05 rad for 2 s), peak force (N), cart travel (max q1 - min q1, m), largest
    |q1| (m), energy used (int |f q1'| dt, J).
handout_force_ladder
    Direct solves (default warm starts, 3 s, no rail) on handout for a ladder of force limits.
monte_carlo
    trajopt_swingup on lab from hanging at rest, >= 200 runs through ``cartpend evaluate``'s library
    (cartpend_bringup.evaluate, its one draw, two local Dask workers): every nonzero plant parameter
    drawn uniformly within +-10 % (the controller keeps its nominal design), Gaussian measurement
    noise (sigma 0.5 mm, 1 mrad, 1 mrad, 5 mm/s, 20 mrad/s, 20 mrad/s), one control period of
    delay (the force computed from the measurement at t_k is applied from t_{k+1}).  Success: the
    swing-up criterion met within 2.5 s and the cart never at an end stop.  Rows: +-10 % (the
    issue's test) and +-5 % parameter errors.
tip_tracking
    The default line (amplitude 0.15 m, period 4 s) and slower/faster periods on nominal lab, and a
    small Monte Carlo (the same perturbations) for the default: tip error RMS / max after the
    ramp and one period (m; 2-D, and its horizontal part), peak force, cart travel.  Under
    parameter errors the hanging tip height itself moves (L1 + L2 is off by up to 10 %, 5.5 cm
    on lab): a calibration offset that no controller of passive arms can remove, reported apart
    from the horizontal tracking error.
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

from cartpend_sim.model.kinematics import tip_position  # noqa: E402
from cartpend_sim.model.params import PlantParams  # noqa: E402

from cartpend_control.controllers.tip_tracking import TipTracking, path_point  # noqa: E402
from cartpend_control.planning.plan import TrajectoryOptimizationError  # noqa: E402
from cartpend_control.metrics import swingup_time as _swingup_time  # noqa: E402
from cartpend_control.planning.collocation import solve_swingup  # noqa: E402
from cartpend_control.registry import make_controller  # noqa: E402

LAB_NUMBERS = dict(
    cart_mass=1.2, link1_length=0.30, link1_mass=0.10, link1_com=0.15, link1_inertia=7.5e-4,
    link2_length=0.25, link2_mass=0.08, link2_com=0.125, link2_inertia=4.1667e-4, bob_mass=0.10,
    bob_inertia=9.0e-6, gravity=9.81, cart_friction=4.0, joint1_friction=2.0e-4,
    joint2_friction=2.0e-4, joint1_stiffness=0.0, joint2_stiffness=0.0)
LAB_RAIL, LAB_FORCE = 1.0, 40.0
HANDOUT_FORCE, HANDOUT_HORIZON = 20000.0, 3.0
DT, SUBSTEPS = 0.005, 5
NOISE_SIGMA = np.array([0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3])
UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])


def lab_plant() -> PlantParams:
    path = ROOT / "ros2_ws" / "src" / "cartpend_bringup" / "config" / "lab.yaml"
    if path.exists():
        try:
            return PlantParams.from_file(path)
        except Exception:  # noqa: BLE001 - the fixed numbers are the same preset
            pass
    return PlantParams(**LAB_NUMBERS)


def closed_loop(plant, ctrl, t_final, *, force_limit, rail, noise=None, delay=0, rng=None):
    """One closed loop from hanging at rest; states (K+1, 6) and applied forces (K,) at k DT."""
    from cartpend_bringup.evaluate_run import closed_loop as library_closed_loop
    return library_closed_loop(plant, ctrl, t_final, dt=DT, substeps=SUBSTEPS, force_limit=force_limit,
                               rail=rail, sigma=noise, delay=delay, rng=rng)


def swingup_time(x, hold=2.0, tol=0.05) -> float:
    """The swing-up criterion (:func:`cartpend_control.metrics.time_to_upright`) of states at k DT."""
    return _swingup_time(x, DT, hold, tol)


def figures(x, f) -> dict:
    return {"swingup_time_s": swingup_time(x), "peak_force_N": float(np.max(np.abs(f))),
            "cart_travel_m": float(x[:, 0].max() - x[:, 0].min()),
            "max_abs_q1_m": float(np.max(np.abs(x[:, 0]))),
            "energy_used_J": float(np.sum(np.abs(f * x[:-1, 3])) * DT)}


def nominal(lab: PlantParams) -> list[dict]:
    rows = []
    cases = [("lab", lab, LAB_FORCE, LAB_RAIL, {}),
             ("handout", PlantParams(), HANDOUT_FORCE, None,
              {"trajopt_swingup.horizon": HANDOUT_HORIZON})]
    for name, p, F, rail, params in cases:
        c = make_controller("trajopt_swingup", {**params, "trajopt_swingup.cache": False}, p, dt=DT, force_limit=F,
                           rail_length=rail)
        x, f = closed_loop(p, c, c.solution.duration + 3.0, force_limit=F, rail=rail)
        rows.append({"preset": name, "force_limit_N": F, "rail_m": rail if rail else "none",
                     "solve_time_s": c.solution.solve_time, "ipopt_iterations": c.solution.iterations,
                     "nominal_duration_s": c.solution.duration, **figures(x, f),
                     "final_phase": c.status().phase})
    return rows


def handout_force_ladder(limits=(10000.0, 15000.0, 20000.0)) -> list[dict]:
    rows = []
    for F in limits:
        started = time.perf_counter()
        try:
            sol = solve_swingup(PlantParams(), force_limit=F, rail_length=None,
                                        horizon=HANDOUT_HORIZON)
            rows.append({"force_limit_N": F, "status": sol.status,
                         "nominal_peak_N": float(np.max(np.abs(sol.u))),
                         "nominal_travel_m": float(np.ptp(sol.x[:, 0])),
                         "wall_time_s": time.perf_counter() - started})
        except TrajectoryOptimizationError as exc:
            rows.append({"force_limit_N": F, "status": exc.status, "nominal_peak_N": math.nan,
                         "nominal_travel_m": math.nan, "wall_time_s": time.perf_counter() - started})
    return rows


def monte_carlo_campaign(lab: PlantParams, runs: int = 200, seed: int = 20251213, rel: float = 0.10,
                         params=None) -> dict:
    """The Monte Carlo of one row as a ``cartpend evaluate`` campaign (the project's one draw, run i
    from ``default_rng([seed, i])``), runs as long as the nominal plus 3 s, success = swung up within
    2.5 s on the rail."""
    from cartpend_bringup import evaluate

    c = make_controller("trajopt_swingup", dict(params or {}), lab, dt=DT, force_limit=LAB_FORCE,
                        rail_length=LAB_RAIL)
    steps = int(round((c.solution.duration + 3.0) / DT))
    return evaluate.load_campaign(None, preset="lab", runs=runs, seed=seed,
                                  controllers=[{"name": "trajopt_swingup", "params": dict(params or {})}],
                                  t_final=steps * DT, plant=rel, noise=1.0, delay=1,
                                  initial="hanging", within=2.5, criterion="within", hold=2.0, tol=0.05)


def monte_carlo(lab: PlantParams, runs: int = 200, seed: int = 20251213, workers: int = 2) -> list[dict]:
    """Each row's runs through ``cartpend evaluate``'s library (cartpend_bringup.evaluate) on
    ``workers`` local Dask worker processes (0: this process); the results do not depend on it."""
    from cartpend_bringup import evaluate

    rows = []
    for label, params, rel in (("default", {}, 0.10),
                               ("default, +-5 %", {}, 0.05)):
        camp = monte_carlo_campaign(lab, runs, seed, rel, params)
        with tempfile.TemporaryDirectory(prefix="cartpend_bench_mc_") as out:
            summary = evaluate.run_campaign(camp, out, workers=workers, progress=False, figures=False,
                                            log=lambda m: None)
            _, mine = evaluate.read_runs(Path(out) / "runs.csv")
        e = summary["controllers"]["trajopt_swingup"]
        ts = np.array([float(r["swingup_time_s"]) for r in mine])
        on_rail = np.array([r["on_rail"] == "1" for r in mine])
        fin = ts[np.isfinite(ts)]
        rows.append({"design": label, "param_error": f"+-{rel:.0%}", "runs": runs,
                     "success_rate": e["success_rate"],
                     "success_wilson95": "%.3f-%.3f" % tuple(e["success_rate_wilson95"]),
                     "balanced_on_rail_rate": float((np.isfinite(ts) & on_rail).mean()),
                     "swingup_time_median_s": float(np.median(fin)) if fin.size else math.nan,
                     "swingup_time_p95_s": float(np.percentile(fin, 95)) if fin.size else math.nan,
                     "peak_force_p95_N": float(np.percentile([float(r["peak_force_N"]) for r in mine], 95)),
                     "max_abs_q1_p95_m": float(np.percentile([float(r["max_abs_q1_m"]) for r in mine], 95)),
                     "engine": summary["engine"]})
    return rows


def _tip_run(p_true, ctrl, rng=None, noisy=False):
    prm = ctrl.params
    t_final = prm["ramp"] + 3 * prm["period"]
    x, f = closed_loop(p_true, ctrl, t_final, force_limit=LAB_FORCE, rail=LAB_RAIL,
                       noise=NOISE_SIGMA if noisy else None, delay=1 if noisy else 0, rng=rng)
    t = np.arange(x.shape[0]) * DT
    r, _, _ = path_point(t=t, kind=prm["path"], centre=prm["centre"], amplitude=prm["amplitude"],
                         period=prm["period"], ramp=prm["ramp"])
    steady = t >= prm["ramp"] + prm["period"]
    d = (tip_position(p_true, x[:, :3]) - r)[steady]
    err = np.linalg.norm(d, axis=1)
    return {"tip_rms_m": float(np.sqrt(np.mean(err**2))), "tip_max_m": float(err.max()),
            "tip_x_rms_m": float(np.sqrt(np.mean(d[:, 0] ** 2))),
            "tip_x_max_m": float(np.max(np.abs(d[:, 0]))),
            "tip_height_offset_m": float(np.mean(d[:, 1])),
            "peak_force_N": float(np.max(np.abs(f))), "cart_travel_m": float(np.ptp(x[:, 0]))}


def tip_tracking(lab: PlantParams, mc_runs: int = 20, seed: int = 7) -> dict:
    rows = []
    for path, amp, period in (("line", [0.15, 0.0], 3.0), ("line", [0.15, 0.0], 4.0),
                              ("line", [0.15, 0.0], 6.0), ("circle", [0.05, 0.05], 4.0)):
        c = TipTracking(lab, {"tip_tracking.path": path, "tip_tracking.amplitude": amp,
                              "tip_tracking.period": period},
                        dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
        rows.append({"path": path, "amplitude_m": str(amp), "period_s": period,
                     **_tip_run(lab, c)})
    from cartpend_bringup import evaluate
    from cartpend_bringup.evaluate_run import draw_runs

    c = TipTracking(lab, {}, dt=DT, force_limit=LAB_FORCE, rail_length=LAB_RAIL)
    camp = evaluate.load_campaign(None, preset="lab", controllers=["tip_tracking"], runs=mc_runs, seed=seed,
                                  plant=0.10, noise=1.0, delay=1)
    mc = []
    for spec in draw_runs(camp, lab):                 # the one draw: plant, then the noise stream
        rng = np.random.default_rng()
        rng.bit_generator.state = spec.noise_state
        mc.append(_tip_run(PlantParams(**spec.plant), c, rng=rng, noisy=True))
    rms = np.array([m["tip_x_rms_m"] for m in mc])
    mx = np.array([m["tip_x_max_m"] for m in mc])
    off = np.array([abs(m["tip_height_offset_m"]) for m in mc])
    return {"tip_tracking_nominal": rows,
            "tip_tracking_monte_carlo": [{
                "runs": mc_runs, "param_error": "+-10%", "noise": "yes", "delay_periods": 1,
                "tip_x_rms_median_m": float(np.median(rms)), "tip_x_rms_max_m": float(rms.max()),
                "tip_x_max_median_m": float(np.median(mx)), "tip_x_max_max_m": float(mx.max()),
                "height_offset_max_m": float(off.max()),
                "nominal_spec_met_rate (rms<=2.5mm, max<=4mm)":
                    float(np.mean((rms <= 2.5e-3) & (mx <= 4e-3))),
                "robust_spec_met_rate (rms<=5mm, max<=8mm)":
                    float(np.mean((rms <= 5e-3) & (mx <= 8e-3)))}]}


def run() -> dict:
    lab = lab_plant()
    out = {}
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_") as cache:
        old = os.environ.get("CARTPEND_CACHE_DIR")
        os.environ["CARTPEND_CACHE_DIR"] = cache
        try:
            out["nominal"] = nominal(lab)
            out["handout_force_ladder"] = handout_force_ladder()
            out["monte_carlo"] = monte_carlo(lab)
        finally:
            if old is None:
                os.environ.pop("CARTPEND_CACHE_DIR", None)
            else:
                os.environ["CARTPEND_CACHE_DIR"] = old
    out.update(tip_tracking(lab))
    out["conventions"] = {"noise_sigma": NOISE_SIGMA.tolist(), "delay_periods": 1, "dt_s": DT,
                          "physics": "RK4 1 kHz, compiled (model.fast)"}
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run_all import print_result

    started = time.perf_counter()
    print_result("bench_trajopt", run())
    print(f"\nwall time {time.perf_counter() - started:.1f} s")
