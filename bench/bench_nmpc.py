"""Figures of nmpc (nonlinear MPC along the trajopt_swingup nominal; issue 5, item 7).

Run through ``bench/run_all.py nmpc`` (part of ``make bench``; about 15 min on 2 cores, the Monte
Carlo is 200 runs of a 9 ms solve per 5 ms period) or alone: ``python bench/bench_nmpc.py [--runs N]
[--workers W] [--seed S] [--monte-carlo-only]`` (after ``. ./env.sh``).  Nothing here is a test.
The conventions and the Monte Carlo draws are those of bench/bench_trajopt.py (RK4 at 1 kHz with the rail
end stops, control every 5 ms, force held; +-10 % in every nonzero plant parameter, measurement noise, one period of
delay, seed 20251213): run i here meets the same plant and the same noise as run i there.

Tables
------
nominal
    nmpc and trajopt_swingup on nominal lab from hanging at rest, side by side: swing-up time (s),
    peak force (N), cart travel (m), largest |q1| (m), energy used (J); controller wall time per
    control period (median / p95 / max, ms) and its ratio to trajopt_swingup's (TVLQR) in the same
    run.
monte_carlo
    Both controllers on the same >= 200 perturbed plants and noise sequences: success rate (swing-up
    within 2.5 s, cart never at an end stop), runs only one of them wins, swing-up time median / p95,
    peak force p95, largest |q1| p95, nmpc solver failures, median ratio of the swing-up time to the
    rig's minimum time (cartpend_control.mintime), controller wall time per call.  The runs go
    through ``cartpend evaluate``'s library (cartpend_bringup.evaluate, stream ``sequential``) on
    ``workers`` local Dask worker processes; the results do not depend on the split.
rail
    Balancing from the cart at rest 0.38 m off centre, upright, usable rail +-0.40 m (margin 0.1 m):
    largest q1 of the upright LQR (the TVLQR's terminal gain) and of nmpc.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_trajopt as bt  # noqa: E402

from cartpend_bringup import evaluate  # noqa: E402
from cartpend_bringup.evaluate_run import closed_loop  # noqa: E402
from cartpend_control.nmpc import NMPC  # noqa: E402
from cartpend_control.trajopt import TrajoptSwingup  # noqa: E402
from cartpend_control.tvlqr import state_error  # noqa: E402

SEED = 20251213
T_FINAL = 4.6       # s: a swing-up by 2.5 s held for 2 s (and a sample)


def _controllers(lab):
    kw = dict(dt=bt.DT, force_limit=bt.LAB_FORCE, rail_length=bt.LAB_RAIL)
    return {"nmpc": NMPC(lab, {}, **kw), "trajopt_swingup": TrajoptSwingup(lab, {}, **kw)}


def monte_carlo_campaign(lab, runs: int = 200, seed: int = SEED) -> dict:
    """The Monte Carlo as a ``cartpend evaluate`` campaign: stream ``sequential`` with bench_trajopt's
    stride (each run consumes the noise of a trajopt_swingup run, duration + 3 s), so run i meets the
    plant and the noise of run i of bench_trajopt.monte_carlo; both controllers on the same draws."""
    steps = int(round((TrajoptSwingup(lab, {}, dt=bt.DT, force_limit=bt.LAB_FORCE,
                                      rail_length=bt.LAB_RAIL).solution.duration + 3.0) / bt.DT))
    return evaluate.load_campaign(None, preset="lab", controllers=["nmpc", "trajopt_swingup"],
                                  runs=runs, seed=seed, stream="sequential", stream_steps=steps,
                                  t_final=T_FINAL, plant=0.10, noise=1.0, delay=1, initial="hanging",
                                  within=2.5)


def monte_carlo(lab, runs: int = 200, workers: int = 2, seed: int = SEED) -> list[dict]:
    """Both controllers on the same draws, through cartpend evaluate's library on ``workers`` local
    Dask worker processes (0: this process); the results do not depend on the split."""
    c = monte_carlo_campaign(lab, runs, seed)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_mc_") as out:
        summary = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                        log=lambda m: None)
        _, rows = evaluate.read_runs(Path(out) / "runs.csv")
    by = {name: {int(r["run"]): r for r in rows if r["controller"] == name}
          for name in ("nmpc", "trajopt_swingup")}
    out = []
    for name, other in (("nmpc", "trajopt_swingup"), ("trajopt_swingup", "nmpc")):
        mine = [by[name][i] for i in range(runs)]
        ok = np.array([r["success"] == "1" for r in mine])
        ok_other = np.array([by[other][i]["success"] == "1" for i in range(runs)])
        t = np.array([float(r["swingup_time_s"]) for r in mine])
        fin = t[np.isfinite(t)]
        e = summary["controllers"][name]
        out.append({"controller": name, "runs": runs, "seed": seed, "success_rate": float(ok.mean()),
                    "success_wilson95": "%.3f-%.3f" % tuple(e["success_rate_wilson95"]),
                    "only_this_succeeds": int(np.sum(ok & ~ok_other)),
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
    out[0]["t_min_s"] = out[1]["t_min_s"] = summary["t_min_s"]
    return out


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
    c = NMPC(lab, {"nmpc.rail_margin": 0.1}, **kw)
    K = c.reference.plan.K_final

    def lqr(t, x):
        return float(-(K @ state_error(x, bt.UPRIGHT))[0])

    x0 = bt.UPRIGHT + np.array([0.38, 0.0, 0.0, 0.0, 0.0, 0.0])
    rows = []
    for name, ctrl in (("upright LQR", lqr), ("nmpc", c)):
        tr = simulate(lab, x0, 3.0, dt_out=bt.DT, controller=ctrl, control_period=bt.DT,
                      force_limit=bt.LAB_FORCE, method="rk4", dt=1e-3)
        rows.append({"controller": name, "usable_rail_m": 0.4, "max_q1_m": float(np.max(tr.x[:, 0])),
                     "final_error": float(np.max(np.abs(state_error(tr.x[-1], bt.UPRIGHT))))})
    return rows


def run(runs: int = 200, workers: int = 2, seed: int = SEED, monte_carlo_only: bool = False) -> dict:
    lab = bt.lab_plant()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_") as cache:
        old = os.environ.get("CARTPEND_CACHE_DIR")
        os.environ["CARTPEND_CACHE_DIR"] = cache
        try:
            out = {} if monte_carlo_only else {"nominal": nominal(lab), "rail": rail(lab)}
            out["monte_carlo"] = monte_carlo(lab, runs, workers, seed)
        finally:
            if old is None:
                os.environ.pop("CARTPEND_CACHE_DIR", None)
            else:
                os.environ["CARTPEND_CACHE_DIR"] = old
    out["bench_seconds"] = time.perf_counter() - started
    return out


if __name__ == "__main__":
    from run_all import print_result

    ap = argparse.ArgumentParser(description="nmpc figures (see the module doc)")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=SEED, help="Monte Carlo seed (default: the bench's)")
    ap.add_argument("--monte-carlo-only", action="store_true")
    a = ap.parse_args()
    print_result("bench_nmpc", run(a.runs, a.workers, a.seed, a.monte_carlo_only))
