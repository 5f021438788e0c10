"""Cost and accuracy of the latency predictor and the state estimator (cartpend_control.predict,
cartpend_control.estimator), and a swing-up with the estimator in the loop.

Run with ``python bench/bench_estimator.py`` (after ``. ./env.sh``) or ``python bench/run_all.py
estimator``.  Nothing here is a test: the timings depend on the machine and on its load (the
figures are medians of interleaved repeats; the load average is printed with them).

Tables
------
1. ``cost``: microseconds per call from Python (CPU time of this process and wall time, medians
   of 7 interleaved repeats, and the best wall repeat; on a loaded machine the wall median includes
   time the process waited for a core, so the CPU figure is the cost of the code):
   ``Predictor.predict`` over 10 ms with a force switch (target < 50 us), its compiled kernel alone,
   ``StateEstimator.update`` at 200 Hz with positions only and with positions and velocities
   (target well under 200 us), and the compiled EKF step alone.
2. ``swingup``: ``trajopt_swingup`` on the lab preset, closed loop at 200 Hz (ZOH, RK4 at 1 ms,
   rail end stops) where the controller sees the true state (``full state``), or the estimate from
   noisy positions only (0.5 mm, 1 mrad; the estimator with its defaults, given the force it
   commanded), the same with samples at 100 Hz only (the control ticks between samples get
   ``predict``), or backward finite differences of the same noisy positions; and with a command
   delay of 10 or 20 ms (2 or 4 control periods: the command computed from the sample at t_k acts
   from t_k + delay), the controller given the estimate at t_k (uncompensated) or the state that the
   estimator predicts at t_k + delay under the commands in flight (compensated); on the nominal plant
   and on plants with parameter errors (the controller and the estimator keep the nominal model).
   Columns: time to upright (|q2 - pi|, |q3| < 0.05 rad for 2 s), the RMS and largest velocity
   error of what the controller saw during the swing-up (0.1 s to 2.5 s) and in balance (2.5 s to
   the end), and the final angle error.
3. ``swingup_seeds``: the same closed loop with 10 noise seeds per plant, estimator against finite
   differences: how many end upright, and the median and largest time to upright.
"""
from __future__ import annotations

import math
import os
import time
from statistics import median

import numpy as np

import benchlib  # noqa: E402,F401 (the workspace on sys.path)

from cartpend_bringup.presets import load_preset  # noqa: E402
from cartpend_sim.integrate.simulate import simulate  # noqa: E402
from cartpend_sim.integrate.stepper import EndStops  # noqa: E402

from cartpend_control.estimation.estimator import StateEstimator, ekf_step  # noqa: E402
from cartpend_control.estimation.predict import Predictor, flow_into  # noqa: E402

PLANT, FLAT = load_preset("lab")
DT = 0.005                       # s, control period and sample period (200 Hz)
NOISE = np.array([5e-4, 1e-3, 1e-3])
FORCE_LIMIT = 40.0
T_SWING = 6.0                    # s of closed loop
REPEATS = 7
MODES = ("full state", "estimator", "estimator, 100 Hz samples", "finite differences",
         "delay 10 ms, uncompensated", "delay 10 ms, compensated",
         "delay 20 ms, uncompensated", "delay 20 ms, compensated")


def _per_call_us(fn, n):
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - w0) / n * 1e6, (time.process_time() - c0) / n * 1e6


def _cost() -> list[dict]:
    pr = Predictor(PLANT)
    x = np.array([0.05, 2.5, -0.8, 0.3, 1.0, -2.0])
    sched = [(-0.001, 3.0), (0.004, 5.0)]
    out = np.empty(6)
    pr.predict(x, 0.0, 0.01, sched)

    def predict():
        pr.predict(x, 0.0, 0.01, sched)

    def predict_kernel():
        flow_into(pr.packed, x, 0.0, 0.01, pr._ts, pr._fs, 2, 1e-3, out)

    # the estimator along a swinging motion: samples of a prediction of the model itself
    traj = [x]
    for k in range(4000):
        traj.append(pr.predict(traj[-1], 0.0, DT, 2.0 * math.sin(0.01 * k)))
    traj = np.array(traj)
    rng = np.random.default_rng(0)
    qn = traj[:, :3] + rng.standard_normal((len(traj), 3)) * NOISE
    ests = {"positions only": StateEstimator(PLANT), "positions + velocities": StateEstimator(PLANT)}
    counters = {k: 0 for k in ests}

    def updater(label, with_vel):
        est = ests[label]

        def fn():
            k = counters[label] = counters[label] + 1
            i = k % len(traj)
            if i == 0:
                est.reset(k * DT, qn[0])
                return
            est.update(k * DT, qn[i], traj[i, 3:] if with_vel else None, force=2.0)
        return fn

    upd_p = updater("positions only", False)
    upd_v = updater("positions + velocities", True)
    est = ests["positions only"]
    upd_p(), upd_p()
    st = est._step.copy()
    st[0], st[1] = 0.0, DT
    xs, Ps = est.x, est.covariance

    def ekf_kernel():
        ekf_step(est._packed, est._cfg, xs.copy(), Ps.copy(), est._ts, est._fs, st)

    cases = [("Predictor.predict, 10 ms, one switch", predict, 2000),
             ("  its compiled kernel alone", predict_kernel, 5000),
             ("StateEstimator.update, positions only", upd_p, 1000),
             ("StateEstimator.update, positions + velocities", upd_v, 1000),
             ("  the compiled EKF step alone (positions)", ekf_kernel, 2000)]
    for _, fn, _n in cases:                       # warm-up (compilation, caches)
        for _ in range(50):
            fn()
    samples = {name: [] for name, _, _ in cases}
    for _ in range(REPEATS):                      # interleaved
        for name, fn, n in cases:
            samples[name].append(_per_call_us(fn, n))
    rows = []
    for name, _, _ in cases:
        w = median(s[0] for s in samples[name])
        c = median(s[1] for s in samples[name])
        rows.append({"case": name, "us_per_call_cpu": round(c, 2), "us_per_call_wall": round(w, 2),
                     "us_per_call_wall_best": round(min(s[0] for s in samples[name]), 2)})
    return rows


class _EstimatedLoop:
    """A controller fed from noisy positions: the estimator's state, or finite differences."""

    def __init__(self, ctrl, mode: str, seed: int):
        self.ctrl, self.mode = ctrl, mode
        self.k = 0
        self.est = StateEstimator(PLANT)
        self.rng = np.random.default_rng(seed)
        self.log: list[np.ndarray] = []

    def reset(self, t0, x0):
        self.u = 0.0
        self.q_prev = None
        self.log = []
        x = self._seen(t0, np.asarray(x0, dtype=float), first=True)
        self.ctrl.reset(t0, x)

    def _seen(self, t, x, first=False):
        if self.mode == "full state":
            return x.copy()
        q = x[:3] + self.rng.standard_normal(3) * NOISE
        if self.mode.startswith("delay"):
            self.queue = [0.0] * self._steps()          # commands in flight, oldest first
            return self.est.reset(t, q, force=0.0)
        if self.mode == "estimator":
            return self.est.reset(t, q, force=0.0) if first else self.est.update(t, q, force=self.u)
        if self.mode == "estimator, 100 Hz samples":
            # samples at every other control tick; in between the controller gets the prediction
            # under its own commands (set_force after each evaluation)
            self.k = 0 if first else self.k + 1
            if first:
                return self.est.reset(t, q, force=0.0)
            return self.est.update(t, q) if self.k % 2 == 0 else self.est.predict(t)
        qd = np.zeros(3) if self.q_prev is None else (q - self.q_prev) / DT
        self.q_prev = q
        return np.concatenate([q, qd])

    def __call__(self, t, x):
        if self.mode.startswith("delay"):
            return self._delayed(t, np.asarray(x, dtype=float))
        seen = self._seen(t, np.asarray(x, dtype=float))
        self.log.append(np.concatenate([[t], x, seen]))
        self.u = float(np.clip(self.ctrl(t, seen), -FORCE_LIMIT, FORCE_LIMIT))
        if self.mode == "estimator, 100 Hz samples":
            self.est.set_force(t, self.u)
        return self.u


    def _steps(self) -> int:
        """Control periods of command delay of a "delay N ms" mode."""
        return int(round(float(self.mode.split()[1]) * 1e-3 / DT))

    def _delayed(self, t, x):
        """A whole number of control periods of delay: the command computed at t_k acts from
        t_k + delay (the estimator and the plant both see it then).

        The estimator is told when each command acts (set_force).  "compensated": the controller
        gets the state predicted at t_k + delay (when its command will act) and its clock reads
        t_k + delay; "uncompensated": the estimate at t_k.
        """
        delay = self._steps() * DT
        q = x[:3] + self.rng.standard_normal(3) * NOISE
        xh = self.est.update(t, q)
        self.log.append(np.concatenate([[t], x, xh]))
        if self.mode.endswith(", compensated"):
            u = self.ctrl(t + delay, self.est.predict(t + delay))
        else:
            u = self.ctrl(t, xh)
        u = float(np.clip(u, -FORCE_LIMIT, FORCE_LIMIT))
        self.est.set_force(t + delay, u)
        self.queue.append(u)
        return self.queue.pop(0)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _plants():
    p = PLANT
    return {
        "nominal": p,
        "+-10 %": p.replace(cart_mass=p.cart_mass * 1.1, bob_mass=p.bob_mass * 0.9,
                            cart_friction=p.cart_friction * 1.1, link1_mass=p.link1_mass * 1.1,
                            joint1_friction=p.joint1_friction * 1.5),
        "+-20 %": p.replace(cart_mass=p.cart_mass * 0.8, bob_mass=p.bob_mass * 1.2,
                            cart_friction=p.cart_friction * 0.8, link2_mass=p.link2_mass * 1.2,
                            link1_length=p.link1_length * 1.05),
    }


_CTRL = []


def _closed_loop(pt, mode, seed):
    from cartpend_control.registry import make_controller

    if not _CTRL:      # one design (the nominal plant), reset by simulate() at the start of each run
        _CTRL.append(make_controller("trajopt_swingup", FLAT, PLANT, dt=DT,
                                     force_limit=FORCE_LIMIT, rail_length=1.0))
    ctrl = _CTRL[0]
    loop = _EstimatedLoop(ctrl, mode, seed=seed)
    w0 = time.perf_counter()
    tr = simulate(pt, np.zeros(6), T_SWING, dt_out=DT, controller=loop, control_period=DT,
                  force_limit=FORCE_LIMIT, method="rk4", dt=1e-3,
                  end_stops=EndStops.for_plant(pt, 1.0))
    return tr, np.array(loop.log), time.perf_counter() - w0, loop.est.resets


def _swingup() -> list[dict]:
    from cartpend_control.metrics import time_to_upright as swingup_time

    rows = []
    for pname, pt in _plants().items():
        for mode in MODES:
            tr, L, wall, resets = _closed_loop(pt, mode, seed=1)
            t, err = L[:, 0], L[:, 10:13] - L[:, 4:7]
            sw, bal = (t >= 0.1) & (t < 2.5), t >= 2.5
            tsu = swingup_time(tr.t, tr.x)
            xf = tr.x[-1]
            rows.append({
                "plant": pname, "controller sees": mode,
                "upright_s": round(tsu, 3) if math.isfinite(tsu) else "never",
                "swing rms v err [m/s, rad/s, rad/s]":
                    np.sqrt(np.mean(err[sw] ** 2, axis=0)).round(4).tolist(),
                "swing max v err": np.abs(err[sw]).max(axis=0).round(3).tolist(),
                "balance rms v err": np.sqrt(np.mean(err[bal] ** 2, axis=0)).round(4).tolist(),
                "final |q2-pi|, |q3| rad": [round(float(abs(_wrap(xf[1] - math.pi))), 4),
                                            round(float(abs(_wrap(xf[2]))), 4)],
                "estimator_resets": resets if mode.startswith(("estimator", "delay")) else "-",
                "wall_s": round(wall, 1),
            })
    return rows


SEEDS = 10


def _seeds() -> list[dict]:
    """Success over SEEDS noise seeds per plant: estimator against finite differences."""
    from cartpend_control.metrics import time_to_upright as swingup_time

    rows = []
    for pname, pt in _plants().items():
        for mode in MODES[1:]:
            times = []
            for seed in range(SEEDS):
                tr, _, _, _ = _closed_loop(pt, mode, seed=100 + seed)
                times.append(swingup_time(tr.t, tr.x))
            ok = [t for t in times if math.isfinite(t)]
            rows.append({"plant": pname, "controller sees": mode,
                         "upright": f"{len(ok)}/{SEEDS}",
                         "median_upright_s": round(median(ok), 3) if ok else "-",
                         "max_upright_s": round(max(ok), 3) if ok else "-"})
    return rows


def run() -> dict:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cost = _cost()
    swing = _swingup()
    seeds = _seeds()
    return {"load_average_1min": round(load, 2), "cost": cost, "swingup": swing,
            "swingup_seeds": seeds,
            "targets": "predict < 50 us per 10 ms prediction; update well under 200 us"}


if __name__ == "__main__":
    started = time.perf_counter()
    from run_all import print_result
    print_result("bench_estimator", run())
    print(f"\nwall time {time.perf_counter() - started:.1f} s")
