"""Closed-loop figures of the controllers of cartpend_control (issue 5): tables and Monte Carlo.

Run through ``bench/run_all.py`` (``make bench``) or alone: ``python bench/bench_controllers.py``
(after ``. ./env.sh``; without it the source tree is put on sys.path).  Nothing here is a test.

Simulation: the plant steps with RK4 at 1 kHz (5 steps per 5 ms control period, the lab's
physics_rate and control_rate), rail end stops of ``EndStops.for_plant`` when the preset has a rail;
the controller is called every 5 ms on the (measured) state and its force, clipped to +-force_limit,
is held (zero-order hold).  The numba fast path ``cartpend_sim.model.fast.FastPlant`` is used when
it imports, else the numpy stepper (the same equations).

Tables
------
nominal_lab
    One run per controller on the nominal lab plant: pid_cart and lqr_hanging move the cart 0 -> 0.3 m
    from hanging at rest; lqr_upright starts from q2 = pi + 0.1, q3 = 0.1 (the worst of the four
    sign combinations of 0.1 rad on both arms, which are all reported in ``lqr_upright_starts``);
    energy_swingup starts from hanging at rest.  Columns: settling time (s; for the moves:
    |q1 - 0.3| < 1 cm and both |q2|, |q3| < 0.02 rad from then on; for balancing: |q1 - r| < 2 cm
    and both arm errors < 0.01 rad from then on), cart settling time (|q1 - r| < 1 cm from then on,
    s), overshoot (moves: cart beyond its set point, m; balancing: the largest arm deviation from
    upright after 0.1 s, rad), cart
    travel (max q1 - min q1, m), peak force (N), energy used (int |f q1'| dt, J), swing-up time (s,
    from when |q2 - pi| and |q3| stay below 0.05 rad for 2 s) and residual sway (largest |q2|, |q3|
    after settling, rad).
handout_swingup
    energy_swingup on the handout preset for a ladder of force limits: the smallest that swings up.
monte_carlo
    lqr_upright (from 0.1 rad on both arms, the four sign combinations in turn) and energy_swingup
    (from hanging at rest), >= 200 runs each: every nonzero plant parameter drawn uniformly within
    +-10 % of nominal (the controller keeps the nominal design), Gaussian state noise on every
    measurement (sigma 0.5 mm, 1 mrad, 1 mrad, 5 mm/s, 20 mrad/s, 20 mrad/s; seeded), and one control
    period of delay (the force computed from the measurement at t_k is applied from t_{k+1}).
    Success: balancing (|q2 - pi|, |q3| < 0.05 rad for the last 2 s of the horizon, the swing-up
    criterion) with the cart never past the rail end (no end-stop contact).  energy_swingup runs
    twice: with its defaults and with ``catch_delay = 1`` (its predicted catch test then models
    the one period of delay of these runs).
    The runs go through ``cartpend evaluate``'s library (cartpend_bringup.evaluate, its one draw)
    on two local Dask workers.
"""
from __future__ import annotations

import math
import pathlib
import tempfile
import time

import numpy as np


import benchlib  # noqa: E402,F401 (the workspace on sys.path)
from cartpend_bringup import evaluate  # noqa: E402
from cartpend_bringup.presets import load_preset  # noqa: E402
from cartpend_bringup.evaluate_run import FastPlant, closed_loop  # noqa: E402
from cartpend_sim.model.params import PlantParams  # noqa: E402

from cartpend_sim.model.angles import wrap_angle  # noqa: E402
from cartpend_control.registry import make_controller  # noqa: E402


#: the lab preset (config/lab.yaml): plant, rail length (m) and force limit (N)
_LAB_PLANT, _LAB_FLAT = load_preset("lab")
LAB_RAIL = float(_LAB_FLAT["rail_length"])
LAB_FORCE_LIMIT = float(_LAB_FLAT["force_limit"])
DT = 0.005              # s, control period (200 Hz)
SUBSTEPS = 5            # RK4 steps per control period (1 kHz physics)
#: measurement noise sigma on [q1 q2 q3 q1' q2' q3'] (m, rad, rad, m/s, rad/s, rad/s)
NOISE_SIGMA = np.array([0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3])
SWINGUP_ANGLE = 0.05    # rad
SWINGUP_HOLD = 2.0      # s


def lab_plant() -> PlantParams:
    """The lab plant of config/lab.yaml."""
    return _LAB_PLANT


# ---- closed loop ----------------------------------------------------------------------------------

def run_one(p, controller, x0, t_final, *, force_limit, rail):
    """One noiseless closed loop (cartpend_bringup.evaluate_run.closed_loop: RK4 substeps, ZOH, end
    stops); states (K+1, 6) and applied forces (K,) at t_k = k DT."""
    return closed_loop(p, controller, t_final, dt=DT, substeps=SUBSTEPS, force_limit=force_limit,
                       rail=rail, x0=x0)


def metrics(x, f, *, kind, setpoint=0.0, rail=None):
    """Figures of one run: x (K+1, 6) at t_k = k DT, f (K,) applied forces."""
    t = np.arange(x.shape[0]) * DT
    q1 = x[:, 0]
    if kind == "move":
        e2, e3 = np.abs(wrap_angle(x[:, 1])), np.abs(wrap_angle(x[:, 2]))
        ok = (np.abs(q1 - setpoint) < 0.01) & (e2 < 0.02) & (e3 < 0.02)
    else:
        e2, e3 = np.abs(wrap_angle(x[:, 1] - np.pi)), np.abs(wrap_angle(x[:, 2]))
        ok = (np.abs(q1 - setpoint) < 0.02) & (e2 < 0.01) & (e3 < 0.01)
    settle = _settle_time(t, ok)
    cart_settle = _settle_time(t, np.abs(q1 - setpoint) < 0.01)
    up = (np.abs(wrap_angle(x[:, 1] - np.pi)) < SWINGUP_ANGLE) & (np.abs(wrap_angle(x[:, 2])) < SWINGUP_ANGLE)
    swing = _hold_time(t, up, SWINGUP_HOLD)
    after = t >= settle if math.isfinite(settle) else np.zeros_like(t, dtype=bool)
    sway = float(max(np.abs(e2[after]).max(initial=0.0), np.abs(e3[after]).max(initial=0.0))) \
        if after.any() else math.nan
    move = setpoint - q1[0]
    if kind == "move":
        overshoot = float(max(0.0, (q1.max() - setpoint) if move >= 0 else (setpoint - q1.min())))
    else:  # balancing: the largest arm deviation from upright after the first 0.1 s
        overshoot = float(max(e2[t >= 0.1].max(), e3[t >= 0.1].max()))
    return {
        "settling_time_s": settle,
        "cart_settling_time_s": cart_settle,
        "overshoot": overshoot,
        "cart_travel_m": float(q1.max() - q1.min()),
        "max_abs_q1_m": float(np.abs(q1).max()),
        "peak_force_N": float(np.abs(f).max()),
        "energy_used_J": float(np.sum(np.abs(f * x[:-1, 3])) * DT),
        "swingup_time_s": swing,
        "residual_sway_rad": sway,
        "on_rail": bool(rail is None or np.abs(q1).max() <= rail / 2),
    }


def _settle_time(t, ok) -> float:
    """First time from which ok holds to the end (inf if it does not hold at the end)."""
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return float(t[bad[-1] + 1]) if bad.size else 0.0


def _hold_time(t, ok, hold) -> float:
    """First time t_s such that ok holds on [t_s, t_s + hold] (inf if never)."""
    n = int(round(hold / DT))
    run = 0
    for k, v in enumerate(ok):
        run = run + 1 if v else 0
        if run > n:
            return float(t[k - n])
    return math.inf


# ---- tables ---------------------------------------------------------------------------------------

def nominal_lab(p, seconds=10.0):
    rows, starts = [], []
    kw = dict(dt=DT, force_limit=LAB_FORCE_LIMIT, rail_length=LAB_RAIL)
    for name in ("pid_cart", "lqr_hanging"):
        c = make_controller(name, {f"{name}.setpoint": 0.3}, p, **kw)
        xs, fs = run_one(p, c, np.zeros(6), 8.0, force_limit=LAB_FORCE_LIMIT, rail=LAB_RAIL)
        rows.append({"controller": name, "case": "move 0 -> 0.3 m",
                     **metrics(xs, fs, kind="move", setpoint=0.3, rail=LAB_RAIL)})
    worst = None
    for s2 in (1, -1):
        for s3 in (1, -1):
            c = make_controller("lqr_upright", {}, p, **kw)
            x0 = [0.0, math.pi + 0.1 * s2, 0.1 * s3, 0, 0, 0]
            xs, fs = run_one(p, c, x0, 5.0, force_limit=LAB_FORCE_LIMIT, rail=LAB_RAIL)
            m = metrics(xs, fs, kind="balance", rail=LAB_RAIL)
            starts.append({"dq2_rad": 0.1 * s2, "dq3_rad": 0.1 * s3, **m})
            if worst is None or m["settling_time_s"] > worst[1]["settling_time_s"]:
                worst = (f"dq2 = {0.1 * s2:+.1f}, dq3 = {0.1 * s3:+.1f} rad", m)
    rows.append({"controller": "lqr_upright", "case": worst[0], **worst[1]})
    c = make_controller("energy_swingup", {}, p, **kw)
    xs, fs = run_one(p, c, np.zeros(6), seconds, force_limit=LAB_FORCE_LIMIT, rail=LAB_RAIL)
    rows.append({"controller": "energy_swingup", "case": "from hanging at rest",
                 **metrics(xs, fs, kind="balance", rail=LAB_RAIL)})
    return rows, starts


def monte_carlo_campaign(name, runs, t_final, seed, params=None, label=None):
    """The campaign (cartpend_bringup.evaluate) of one Monte Carlo row: the project's one draw (run i
    from ``default_rng([seed, i])``)."""
    if name == "lqr_upright":
        signs = [(1, 1), (1, -1), (-1, 1), (-1, -1)]
        initial = {"cycle": [[0.0, math.pi + 0.1 * a, 0.1 * b, 0, 0, 0] for a, b in signs]}
    else:
        initial = "hanging"
    ctl = {"name": name, "label": label or name, "params": dict(params or {})}
    return evaluate.load_campaign(None, preset="lab", controllers=[ctl], runs=runs, seed=seed,
                                  t_final=t_final, plant=0.1, noise=1.0, delay=1,
                                  initial=initial, criterion="final", within=None)


def monte_carlo(p, name, runs, t_final, seed, params=None, workers=2):
    """One Monte Carlo row (see the module doc); ``params`` are controller parameters (default {}).
    Runs through ``cartpend evaluate``'s library on ``workers`` local Dask workers (0: this process)."""
    params = dict(params or {})
    c = monte_carlo_campaign(name, runs, t_final, seed, params)
    with tempfile.TemporaryDirectory(prefix="cartpend_bench_mc_") as out:
        started = time.perf_counter()
        summary = evaluate.run_campaign(c, out, workers=workers, progress=False, figures=False,
                                        log=lambda m: None)
        _, rows = evaluate.read_runs(pathlib.Path(out) / "runs.csv")
    ok = np.array([r["success"] == "1" for r in rows])
    times = np.array([float(r["swingup_time_s"]) for r in rows])
    fin = times[np.isfinite(times)]
    e = summary["controllers"][name]
    return {
        "controller": name,
        "params": ", ".join(f"{k} = {v}" for k, v in params.items()) or "defaults",
        "runs": runs,
        "horizon_s": t_final,
        "success_rate": float(np.mean(ok)),
        "success_wilson95": "%.3f-%.3f" % tuple(e["success_rate_wilson95"]),
        "swingup_within_2.5s": float(np.mean(times <= 2.5)) if name == "energy_swingup" else math.nan,
        "median_upright_time_s": float(np.median(fin)) if fin.size else math.inf,
        "p95_upright_time_s": float(np.percentile(fin, 95)) if fin.size else math.inf,
        "max_peak_force_N": float(max(float(r["peak_force_N"]) for r in rows)),
        "max_abs_q1_m": float(max(float(r["max_abs_q1_m"]) for r in rows)),
        "mean_catch_attempts": float(np.mean([float(r["catch_attempts"]) for r in rows]))
        if name == "energy_swingup" else math.nan,
        "wall_time_s": time.perf_counter() - started,
    }


def handout_swingup(limits=(2000.0, 5000.0, 10000.0, 20000.0), seconds=30.0):
    p = PlantParams()
    rows = []
    for F in limits:
        params = {"energy_swingup.accel_max": 0.8 * F / p.mass.M}
        c = make_controller("energy_swingup", params, p, dt=DT, force_limit=F, rail_length=None)
        xs, fs = run_one(p, c, np.zeros(6), seconds, force_limit=F, rail=None)
        m = metrics(xs, fs, kind="balance")
        rows.append({"force_limit_N": F, "accel_max_m_s2": params["energy_swingup.accel_max"],
                     "swingup_time_s": m["swingup_time_s"], "peak_force_N": m["peak_force_N"],
                     "cart_travel_m": m["cart_travel_m"], "energy_used_J": m["energy_used_J"],
                     "final_phase": c.status().phase})
    return rows


def run(runs: int = 200) -> dict:
    """All tables (see the module docstring)."""
    started = time.perf_counter()
    p = lab_plant()
    out: dict = {"stepper": "numba FastPlant" if FastPlant is not None else "numpy rk4_step",
                 "control_period_s": DT, "physics_step_s": DT / SUBSTEPS,
                 "noise_sigma": NOISE_SIGMA.tolist(), "delay_periods": 1}
    rows, starts = nominal_lab(p)
    out["nominal_lab"] = rows
    out["lqr_upright_starts"] = starts
    out["monte_carlo"] = [monte_carlo(p, "lqr_upright", runs, 5.0, seed=1),
                          monte_carlo(p, "energy_swingup", runs, 12.0, seed=2),
                          # the predicted catch test with the one period of delay of these runs
                          monte_carlo(p, "energy_swingup", runs, 12.0, seed=2,
                                      params={"energy_swingup.catch_delay": 1})]
    out["handout_swingup"] = handout_swingup()
    out["bench_seconds"] = time.perf_counter() - started
    return out


if __name__ == "__main__":
    import json

    result = run()
    for key, value in result.items():
        if isinstance(value, list) and value and isinstance(value[0], dict):
            print(f"-- {key}")
            cols = list(value[0])
            print("  ".join(cols))
            for r in value:
                print("  ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols))
        else:
            print(f"{key}: {value}")
    print(json.dumps({k: v for k, v in result.items() if not isinstance(v, list)}, default=str))
