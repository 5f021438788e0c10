"""Figures of nmpc (nonlinear MPC along the trajopt_swingup nominal; issue 5, item 7).

Run through ``bench/run_all.py nmpc`` (part of ``make bench``; about 15 min on 2 cores, the Monte
Carlo is 200 runs of a 9 ms solve per 5 ms period) or alone: ``python bench/bench_nmpc.py [--runs N]
[--workers W] [--seed S] [--monte-carlo-only]`` (after ``. ./env.sh``).  Nothing here is a test.
The conventions and the Monte Carlo draws are those of bench/bench_trajopt.py (RK4 at 1 kHz with the rail end stops, control
every 5 ms, force held; +-10 % in every nonzero plant parameter, measurement noise, one period of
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
    peak force p95, largest |q1| p95, nmpc solver failures.  The runs are spread over ``workers``
    processes (one controller of each kind per process); the results do not depend on the split.
rail
    Balancing from the cart at rest 0.38 m off centre, upright, usable rail +-0.40 m (margin 0.1 m):
    largest q1 of the upright LQR (the TVLQR's terminal gain) and of nmpc.
"""
from __future__ import annotations

import argparse
import importlib
import math
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_trajopt as bt  # noqa: E402

from cartpend_control.nmpc import NMPC  # noqa: E402
from cartpend_control.trajopt import TrajoptSwingup  # noqa: E402
from cartpend_control.tvlqr import state_error  # noqa: E402

SEED = 20251213
T_FINAL = 4.6       # s: a swing-up by 2.5 s held for 2 s (and a sample)


class _Timed:
    """Wraps a controller, records its wall time per call (s)."""

    def __init__(self, ctrl):
        self.ctrl, self.times = ctrl, []

    def reset(self, t0, x0):
        self.ctrl.reset(t0, x0)

    def __call__(self, t, x):
        started = time.perf_counter()
        u = self.ctrl(t, x)
        self.times.append(time.perf_counter() - started)
        return u

    def status(self):
        return self.ctrl.status()


def _controllers(lab):
    kw = dict(dt=bt.DT, force_limit=bt.LAB_FORCE, rail_length=bt.LAB_RAIL)
    return {"nmpc": NMPC(lab, {}, **kw), "trajopt_swingup": TrajoptSwingup(lab, {}, **kw)}


def draws(lab, runs: int, seed: int = SEED):
    """(plant, generator state for its noise) per run, exactly as bench_trajopt.monte_carlo draws them."""
    rng = np.random.default_rng(seed)
    steps = int(round((TrajoptSwingup(lab, {}, dt=bt.DT, force_limit=bt.LAB_FORCE,
                                      rail_length=bt.LAB_RAIL).solution.duration + 3.0) / bt.DT))
    out = []
    for _ in range(runs):
        p = bt.perturbed(lab, rng, 0.10)
        out.append((p, rng.bit_generator.state))
        rng.standard_normal((steps, 6))          # the noise bench_trajopt's run consumes
    return out


_WORKER: dict = {}


def _init(cache: str):
    os.environ["CARTPEND_CACHE_DIR"] = cache
    _WORKER["ctrls"] = _controllers(bt.lab_plant())


def _one(job):
    i, p, state = job
    row = {"run": i, "gravity_ratio": p.gravity / bt.lab_plant().gravity}
    for name, ctrl in _WORKER["ctrls"].items():
        rng = np.random.default_rng()
        rng.bit_generator.state = state
        before = getattr(ctrl, "solver_failures", 0)
        x, f = bt.closed_loop(p, ctrl, T_FINAL, force_limit=bt.LAB_FORCE, rail=bt.LAB_RAIL,
                              noise=bt.NOISE_SIGMA, delay=1, rng=rng)
        ts = bt.swingup_time(x)
        on_rail = bool(np.max(np.abs(x[:, 0])) < bt.LAB_RAIL / 2)
        row[name] = {"ok": bool(ts <= 2.5 and on_rail), "t": ts, "peak": float(np.max(np.abs(f))),
                     "q1": float(np.max(np.abs(x[:, 0]))),
                     "failures": getattr(ctrl, "solver_failures", 0) - before}
    return row


def monte_carlo(lab, runs: int = 200, workers: int = 2, seed: int = SEED) -> list[dict]:
    jobs = [(i, p, s) for i, (p, s) in enumerate(draws(lab, runs, seed))]
    cache = os.environ.get("CARTPEND_CACHE_DIR") or tempfile.mkdtemp(prefix="cartpend_bench_")
    if workers > 1:
        # the workers unpickle _init and _one by module name: bench/run_all.py loads this file without
        # registering it in sys.modules, so take the functions of the importable module (bench/ is on
        # sys.path above, and spawn passes sys.path to the children)
        mod = importlib.import_module("bench_nmpc")
        with mp.get_context("spawn").Pool(workers, initializer=mod._init, initargs=(cache,)) as pool:
            rows = pool.map(mod._one, jobs, chunksize=1)
    else:
        _init(cache)
        rows = [_one(j) for j in jobs]
    out = []
    for name, other in (("nmpc", "trajopt_swingup"), ("trajopt_swingup", "nmpc")):
        ok = np.array([r[name]["ok"] for r in rows])
        ok_other = np.array([r[other]["ok"] for r in rows])
        t = np.array([r[name]["t"] for r in rows])
        fin = t[np.isfinite(t)]
        out.append({"controller": name, "runs": runs, "seed": seed, "success_rate": float(ok.mean()),
                    "only_this_succeeds": int(np.sum(ok & ~ok_other)),
                    "swingup_time_median_s": float(np.median(fin)) if fin.size else math.nan,
                    "swingup_time_p95_s": float(np.percentile(fin, 95)) if fin.size else math.nan,
                    "peak_force_p95_N": float(np.percentile([r[name]["peak"] for r in rows], 95)),
                    "max_abs_q1_p95_m": float(np.percentile([r[name]["q1"] for r in rows], 95)),
                    "solver_failures": int(sum(r[name]["failures"] for r in rows)),
                    "failed_runs_gravity_ratio": ", ".join(
                        f"{r['gravity_ratio']:.3f}" for r in rows if not r[name]["ok"])})
    return out


def nominal(lab) -> list[dict]:
    rows, per_call = [], {}
    for name, ctrl in _controllers(lab).items():
        timed = _Timed(ctrl)
        x, f = bt.closed_loop(lab, timed, T_FINAL, force_limit=bt.LAB_FORCE, rail=bt.LAB_RAIL)
        ms = np.array(timed.times) * 1e3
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
