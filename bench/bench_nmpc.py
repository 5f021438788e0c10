"""Figures of nmpc (nonlinear MPC along the trajopt_swingup nominal; issue 5, item 7) and of
nmpc_rti (the same problem by real-time iteration; issue 11, item 4).

Run through ``bench/run_all.py nmpc`` (part of ``make bench``; about 15 min on 2 cores, the Monte
Carlo is 200 runs of a 9 ms solve per 5 ms period; ``CARTPEND_BENCH_QUICK=1``: 40 runs) or alone:
``python bench/bench_nmpc.py [--runs N] [--workers W] [--seed S] [--monte-carlo-only]
[--controllers nmpc,nmpc_rti,trajopt_swingup] [--no-monte-carlo]`` (after ``. ./env.sh``).
Nothing here is a test.
The conventions and the Monte Carlo draws are those of bench/bench_trajopt.py (RK4 at 1 kHz with the rail
end stops, control every 5 ms, force held; +-10 % in every nonzero plant parameter, measurement noise, one period of
delay, seed 20251213): run i here meets the same plant and the same noise as run i there.

Tables
------
period_cost
    The side-by-side of the period cost: one closed loop on nominal lab from hanging at rest driven
    by nmpc_rti, and at every period both nmpc (IPOPT) and nmpc_rti evaluated on the same state, in
    alternating order, so that both meet the same machine load.  Per controller: wall time per call
    (median / p99 / max, ms), CPU time of the calling thread per call (median / p99, ms: the cost
    without the preemption by other processes), and for nmpc_rti its feedback part (the state to
    the force) and its preparation part; the largest difference between the two forces along the
    loop (N).
nominal
    nmpc, nmpc_rti and trajopt_swingup on nominal lab from hanging at rest, each closing its own
    loop: swing-up time (s), peak force (N), cart travel (m), largest |q1| (m), energy used (J);
    controller wall time per control period (median / p95 / max, ms) and its ratio to
    trajopt_swingup's (TVLQR) in the same run.
monte_carlo
    The controllers on the same >= 200 perturbed plants and noise sequences: success rate (swing-up
    within 2.5 s, cart never at an end stop), runs that it wins / loses against nmpc (when nmpc
    runs), swing-up time median / p95,
    peak force p95, largest |q1| p95, nmpc solver failures, median ratio of the swing-up time to the
    rig's minimum time (cartpend_control.mintime), controller wall time per call.  The runs go
    through ``cartpend evaluate``'s library (cartpend_bringup.evaluate, its one draw) on
    ``workers`` local Dask worker processes; the results do not depend on the split.
rail
    Balancing from the cart at rest 0.38 m off centre, upright, usable rail +-0.40 m (margin 0.1 m):
    largest q1 of the upright LQR (the TVLQR's terminal gain) and of nmpc.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import benchlib  # noqa: E402,F401 (the workspace on sys.path)
import bench_trajopt as bt  # noqa: E402

from cartpend_bringup import evaluate  # noqa: E402
from cartpend_bringup.evaluate_run import closed_loop  # noqa: E402
from cartpend_control.registry import make_controller  # noqa: E402
from cartpend_sim.model.angles import state_error  # noqa: E402

SEED = 20251213
T_FINAL = 4.6       # s: a swing-up by 2.5 s held for 2 s (and a sample)
QUICK = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")
CONTROLLERS = ("nmpc", "nmpc_rti", "trajopt_swingup")


def _controllers(lab, names=CONTROLLERS):
    kw = dict(dt=bt.DT, force_limit=bt.LAB_FORCE, rail_length=bt.LAB_RAIL)
    return {name: make_controller(name, {}, lab, **kw) for name in names}


def monte_carlo_campaign(lab, runs: int = 200, seed: int = SEED, controllers=CONTROLLERS) -> dict:
    """The Monte Carlo as a ``cartpend evaluate`` campaign: the project's one draw (run i from
    ``default_rng([seed, i])``), so run i meets the plant and the noise of run i of
    bench_trajopt.monte_carlo with the same seed; every controller on the same draws."""
    return evaluate.load_campaign(None, preset="lab", controllers=list(controllers),
                                  runs=runs, seed=seed,
                                  t_final=T_FINAL, plant=0.10, noise=1.0, delay=1, initial="hanging",
                                  within=2.5)


def monte_carlo(lab, runs: int = 200, workers: int = 2, seed: int = SEED,
                controllers=CONTROLLERS) -> list[dict]:
    """The controllers on the same draws, through cartpend evaluate's library on ``workers`` local
    Dask worker processes (0: this process); the results do not depend on the split."""
    c = monte_carlo_campaign(lab, runs, seed, controllers)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_mc_") as out:
        summary = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                        log=lambda m: None)
        _, rows = evaluate.read_runs(Path(out) / "runs.csv")
    by = {name: {int(r["run"]): r for r in rows if r["controller"] == name} for name in controllers}
    success = {name: np.array([by[name][i]["success"] == "1" for i in range(runs)])
               for name in controllers}
    out = []
    for name in controllers:
        mine = [by[name][i] for i in range(runs)]
        ok = success[name]
        t = np.array([float(r["swingup_time_s"]) for r in mine])
        fin = t[np.isfinite(t)]
        e = summary["controllers"][name]
        row = {"controller": name, "runs": runs, "seed": seed, "success_rate": float(ok.mean()),
               "success_wilson95": "%.3f-%.3f" % tuple(e["success_rate_wilson95"])}
        if "nmpc" in controllers and name != "nmpc":
            row["wins_vs_nmpc"] = int(np.sum(ok & ~success["nmpc"]))
            row["losses_vs_nmpc"] = int(np.sum(~ok & success["nmpc"]))
        row.update({
            "swingup_time_median_s": float(np.median(fin)) if fin.size else math.nan,
            "swingup_time_p95_s": float(np.percentile(fin, 95)) if fin.size else math.nan,
            "t_min_ratio_median": e["t_min_ratio_median"] if e["t_min_ratio_median"] is not None
            else math.nan,
            "peak_force_p95_N": float(np.percentile([float(r["peak_force_N"]) for r in mine], 95)),
            "max_abs_q1_p95_m": float(np.percentile([float(r["max_abs_q1_m"]) for r in mine], 95)),
            "solver_failures": int(sum(float(r["solver_failures"]) for r in mine)),
            "call_ms_median": e["call_ms_mean_median"],
            "failed_runs_gravity_ratio": ", ".join(
                f"{1.0 + float(r['rel_gravity']):.3f}" for r in mine if r["success"] != "1")})
        out.append(row)
    for row in out:
        row["t_min_s"] = summary["t_min_s"]
    return out


def _stats(ms: np.ndarray, prefix: str) -> dict:
    return {f"{prefix}_median_ms": float(np.median(ms)), f"{prefix}_p99_ms": float(np.percentile(ms, 99)),
            f"{prefix}_max_ms": float(ms.max())}


def period_cost(lab) -> list[dict]:
    """nmpc and nmpc_rti on the same states of one closed loop (driven by nmpc_rti), alternating
    which is called first, timed by the wall clock and by the calling thread's CPU clock."""
    from cartpend_sim.integrate.stepper import EndStops, rk4_step

    ctrls = _controllers(lab, ("nmpc", "nmpc_rti"))
    stops = EndStops.for_plant(lab, bt.LAB_RAIL)
    wall = {n: [] for n in ctrls}
    cpu = {n: [] for n in ctrls}
    feedback, preparation, diff = [], [], []
    x = np.zeros(6)
    for c in ctrls.values():
        c.reset(0.0, x.copy())
    K = int(round(T_FINAL / bt.DT))
    order = list(ctrls)
    for k in range(K):
        u = {}
        for name in (order if k % 2 == 0 else order[::-1]):
            w0, c0 = time.perf_counter(), time.thread_time()
            u[name] = ctrls[name](k * bt.DT, x.copy())
            c1, w1 = time.thread_time(), time.perf_counter()
            if k > 0:            # the first call is a cold start (IPOPT from the reference, RTI's SQP)
                wall[name].append(w1 - w0)
                cpu[name].append(c1 - c0)
        if k > 0:
            info = ctrls["nmpc_rti"].last_solve
            feedback.append(info.feedback_time)
            preparation.append(info.preparation_time)
        diff.append(abs(u["nmpc"] - u["nmpc_rti"]))
        for _ in range(bt.SUBSTEPS):
            x = rk4_step(lab, x, u["nmpc_rti"], bt.DT / bt.SUBSTEPS, stops)
    rows = []
    med = {n: float(np.median(wall[n])) for n in ctrls}
    for name in ctrls:
        row = {"controller": name, "calls": len(wall[name]),
               **_stats(np.array(wall[name]) * 1e3, "wall"),
               "cpu_median_ms": float(np.median(cpu[name]) * 1e3),
               "cpu_p99_ms": float(np.percentile(cpu[name], 99) * 1e3)}
        if name == "nmpc_rti":
            row.update({"feedback_median_ms": float(np.median(feedback) * 1e3),
                        "feedback_p99_ms": float(np.percentile(feedback, 99) * 1e3),
                        "preparation_median_ms": float(np.median(preparation) * 1e3)})
        else:
            row.update({"feedback_median_ms": math.nan, "feedback_p99_ms": math.nan,
                        "preparation_median_ms": math.nan})
        row["wall_median_ratio_to_nmpc"] = med[name] / med["nmpc"]
        row["max_force_difference_N"] = float(max(diff))
        row["final_phase"] = ctrls[name].status().phase
        row["solver_failures"] = ctrls[name].solver_failures
        rows.append(row)
    return rows


def nominal(lab) -> list[dict]:
    rows, per_call = [], {}
    for name, ctrl in _controllers(lab).items():
        times: list = []
        x, f = closed_loop(lab, ctrl, T_FINAL, dt=bt.DT, substeps=bt.SUBSTEPS, force_limit=bt.LAB_FORCE,
                           rail=bt.LAB_RAIL, timing=times)
        ms = np.array(times) * 1e3
        per_call[name] = float(np.median(ms))
        rows.append({"controller": name, **bt.figures(x, f), "final_phase": ctrl.status().phase,
                     "call_ms_median": float(np.median(ms)), "call_ms_p95": float(np.percentile(ms, 95)),
                     "call_ms_max": float(ms.max())})
    for r in rows:
        r["call_time_ratio_to_trajopt_swingup"] = r["call_ms_median"] / per_call["trajopt_swingup"]
    return rows


def rail(lab) -> list[dict]:
    from cartpend_sim.integrate.simulate import simulate

    kw = dict(dt=bt.DT, force_limit=bt.LAB_FORCE, rail_length=bt.LAB_RAIL)
    c = make_controller("nmpc", {"nmpc.rail_margin": 0.1}, lab, **kw)
    c_rti = make_controller("nmpc_rti", {"nmpc_rti.rail_margin": 0.1}, lab, **kw)
    K = c.reference.plan.K_final

    def lqr(t, x):
        return float(-(K @ state_error(x, bt.UPRIGHT))[0])

    x0 = bt.UPRIGHT + np.array([0.38, 0.0, 0.0, 0.0, 0.0, 0.0])
    rows = []
    for name, ctrl in (("upright LQR", lqr), ("nmpc", c), ("nmpc_rti", c_rti)):
        tr = simulate(lab, x0, 3.0, dt_out=bt.DT, controller=ctrl, control_period=bt.DT,
                      force_limit=bt.LAB_FORCE, method="rk4", dt=1e-3)
        rows.append({"controller": name, "usable_rail_m": 0.4, "max_q1_m": float(np.max(tr.x[:, 0])),
                     "final_error": float(np.max(np.abs(state_error(tr.x[-1], bt.UPRIGHT))))})
    return rows


def run(runs: int | None = None, workers: int = 2, seed: int = SEED, monte_carlo_only: bool = False,
        controllers=CONTROLLERS, with_monte_carlo: bool = True) -> dict:
    runs = runs or (40 if QUICK else 200)
    lab = bt.lab_plant()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_") as cache:
        old = os.environ.get("CARTPEND_CACHE_DIR")
        os.environ["CARTPEND_CACHE_DIR"] = cache
        try:
            out = {"load_average_1_5_15": [round(v, 2) for v in os.getloadavg()]}
            if not monte_carlo_only:
                out.update({"period_cost": period_cost(lab), "nominal": nominal(lab), "rail": rail(lab)})
            if with_monte_carlo:
                out["monte_carlo"] = monte_carlo(lab, runs, workers, seed, controllers)
        finally:
            if old is None:
                os.environ.pop("CARTPEND_CACHE_DIR", None)
            else:
                os.environ["CARTPEND_CACHE_DIR"] = old
    out["bench_seconds"] = time.perf_counter() - started
    return out


if __name__ == "__main__":
    from run_all import print_result

    ap = argparse.ArgumentParser(description="nmpc and nmpc_rti figures (see the module doc)")
    ap.add_argument("--runs", type=int, default=None, help="Monte Carlo runs (200; 40 quick)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=SEED, help="Monte Carlo seed (default: the bench's)")
    ap.add_argument("--monte-carlo-only", action="store_true")
    ap.add_argument("--no-monte-carlo", action="store_true")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS),
                    help="Monte Carlo controllers, comma separated (default: %(default)s)")
    a = ap.parse_args()
    names = tuple(n for n in a.controllers.split(",") if n)
    bad = [n for n in names if n not in CONTROLLERS]
    if bad:
        ap.error(f"--controllers: unknown {', '.join(bad)}; valid: {', '.join(CONTROLLERS)}")
    print_result("bench_nmpc", run(a.runs, a.workers, a.seed, a.monte_carlo_only, names,
                                   not a.no_monte_carlo))
