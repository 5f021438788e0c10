"""Speed of the plant model: numpy reference, numba fast path, and the same model in MuJoCo.

Issue 3, item 7.  Run with ``python bench/bench_model.py`` (after ``. ./env.sh``) or through
``bench/run_all.py``, which calls :func:`run` and stores the returned dict in
``bench/results/latest.json``.  Nothing here is a test: the figures depend on the machine and on
what else runs on it.

Tables
------
1. Right-hand-side evaluations per second: numpy ``state_derivative`` for one state and per state
   in batches of 1,000 and 100,000; the numba kernels ``fast.rhs`` (called from Python) and
   ``fast.rhs_batch`` / ``rhs_batch_serial``; MuJoCo ``mj_forward`` called from Python (its
   equivalent of one evaluation).
2. RK4 steps per second along one trajectory (handout plant, dt = 1 ms): the numpy stepper in a
   Python loop, ``fast.rk4_step`` in a Python loop, ``fast.rk4_trajectory`` (loop compiled),
   ``mj_step`` in a Python loop, and ``mujoco.rollout`` of one trajectory (loop in C).
3. Env-steps per second (lab plant, no end stops, dt = 1 ms, one RK4 step per env per env-step)
   for batches of 1,000 and 100,000: numpy ``rk4_step`` on the batch, numba ``rk4_step_batch``
   (numba's threads) and ``rk4_step_batch_serial`` (one call per env-step), ``mujoco.rollout``
   with numba's number of threads (several steps per call for 1,000, so MuJoCo pays little
   per-step Python cost), and, for 1,000, ``mj_step`` over MjData copies in a Python loop.

Each rate is given per wall-clock second and per CPU-second of this process (all threads): on a
shared machine the second shows what the code would do on cores of its own.

Before timing, MuJoCo and our model are stepped side by side from the handout's initial state and
from a lab state and the largest state difference is printed.  Cases that are compared are timed
in the same process, interleaved (A B C A B C ...), and the medians and their ratios are reported;
on a shared machine the ratios are the figures to read.
"""
from __future__ import annotations

import os
import platform
import time
from statistics import median

import numpy as np

import benchlib  # noqa: E402,F401 (the workspace on sys.path)

import mujoco_model as mm  # noqa: E402  (bench/mujoco_model.py; imports mujoco only when used)
from cartpend_bringup.presets import load_preset  # noqa: E402
from cartpend_sim.integrate.stepper import rk4_step  # noqa: E402
from cartpend_sim.model import dynamics as dyn  # noqa: E402
from cartpend_sim.model.params import PlantParams  # noqa: E402

DT = 1e-3                       # s, physics step of every case
REPEATS = 5                     # interleaved repeats per case (3 for the batch of 100,000)
TARGET_S = 0.1                  # s, wall time of one repeat of one case
HANDOUT = PlantParams()
LAB = load_preset("lab")[0]
X0_HANDOUT = np.array([0.0, 0.0, np.pi / 4, 0.0, 0.0, 0.0])
X0_LAB = np.array([0.05, 2.5, -0.8, 0.3, 1.0, -2.0])      # a swinging state, 2 N on the cart
F_LAB = 2.0
TARGET_ENV_STEPS = 5e6          # env-steps/s for a batch of 100,000 (issue 3)


# ---------------------------------------------------------------------------------------------
# timing

def _calibrate(fn, target_s: float) -> int:
    """Number of calls of fn that take about target_s (fn already warmed up)."""
    calls = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        el = time.perf_counter() - t0
        if el >= target_s / 4 or calls >= 1 << 24:
            return max(1, int(round(calls * target_s / max(el, 1e-9))))
        calls *= 4


def interleaved(cases: dict, repeats: int = REPEATS, target_s: float = TARGET_S) -> dict:
    """Median rate of each case, timed in turns.

    ``cases`` maps a name to (fn, work) where one call of fn does ``work`` units (evaluations,
    steps, env-steps).  Returns name -> {"rate": median units/s, "samples": [...], "calls": n}.
    """
    plan = {}
    for name, (fn, work) in cases.items():
        fn()                                          # warm up (compile, caches)
        plan[name] = (fn, work, _calibrate(fn, target_s))
    samples = {name: [] for name in cases}
    cpu = {name: [] for name in cases}
    for _ in range(repeats):
        for name, (fn, work, calls) in plan.items():
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(calls):
                fn()
            t1, c1 = time.perf_counter(), time.process_time()
            samples[name].append(work * calls / (t1 - t0))
            cpu[name].append(work * calls / max(c1 - c0, 1e-9))
    return {name: {"rate": median(s), "rate_per_cpu_s": median(cpu[name]), "samples": s,
                   "calls": plan[name][2]}
            for name, s in samples.items()}


def _fmt(rate: float) -> str:
    return f"{rate:10.3g}"


def _table(title: str, res: dict, unit: str) -> None:
    """Wall-clock rate, and rate per CPU-second of this process (all its threads)."""
    print(f"\n{title}")
    w = max(len(k) for k in res)
    print(f"  {'case'.ljust(w)}  {unit:>12}  {'per CPU-s':>10}")
    for name, v in res.items():
        print(f"  {name.ljust(w)}  {_fmt(v['rate']):>12}  {_fmt(v['rate_per_cpu_s'])}")


# ---------------------------------------------------------------------------------------------
# the cases

def _mujoco():
    try:
        import mujoco  # noqa: F401
        from mujoco import rollout  # noqa: F401
    except ImportError:
        return None
    import mujoco
    return mujoco


def agreement(mujoco, fast) -> dict:
    """Step MuJoCo and our model side by side for 2 s; the largest state differences."""
    out = {}
    n = 2000
    for label, p, x0, f in (("handout x0 = [0, 0, pi/4, 0, 0, 0], f = 0", HANDOUT, X0_HANDOUT, 0.0),
                            ("lab swinging state, f = 2 N", LAB, X0_LAB, F_LAB)):
        model, data = mm.build(p, DT)
        mm.set_state(model, data, x0, f)
        traj_mj = np.empty((n + 1, 6))
        traj_mj[0] = mm.get_state(data)
        for k in range(n):
            mujoco.mj_step(model, data)
            traj_mj[k + 1] = mm.get_state(data)
        ours = np.empty((n + 1, 6))
        ours[0] = x = x0
        for k in range(n):
            x = rk4_step(p, x, f, DT)                 # the numpy reference stepper
            ours[k + 1] = x
        # the same bodies as MuJoCo (tiny arm masses included): isolates the model approximation
        same = fast.rk4_trajectory(fast.pack(mm.effective_plant(p)), x0, f, DT, n) if fast else None
        scale = np.abs(ours).max(axis=0)
        diff = np.abs(ours - traj_mj).max(axis=0)
        out[label] = {
            "t_final_s": n * DT,
            "max_abs_diff": diff.tolist(),
            "max_rel_diff": float(np.max(diff / scale)),
            "max_rel_diff_same_bodies": None if same is None else
            float(np.max(np.abs(same - traj_mj).max(axis=0) / scale)),
        }
    return out


def bench_rhs(fast, mujoco) -> dict:
    rng = np.random.default_rng(1)
    x = X0_HANDOUT + 0.1
    cases = {"numpy state_derivative, one state": (lambda: dyn.state_derivative(HANDOUT, x, 1.0), 1)}
    batches = {}
    for n in (1000, 100_000):
        X = rng.normal(0.0, 0.5, (n, 6))
        F = rng.normal(0.0, 5.0, n)
        batches[n] = (X, F, np.empty_like(X))
        cases[f"numpy state_derivative, batch {n:,}"] = \
            (lambda X=X, F=F: dyn.state_derivative(HANDOUT, X, F), n)
    if fast:
        pk = fast.pack(HANDOUT)
        out6 = np.empty(6)
        cases["numba rhs, one state (called from Python)"] = (lambda: fast.rhs(pk, x, 1.0, out6), 1)
        for n, (X, F, out) in batches.items():
            cases[f"numba rhs_batch, batch {n:,}, {_threads()} threads"] = \
                (lambda X=X, F=F, out=out: fast.rhs_batch(pk, X, F, out), n)
            cases[f"numba rhs_batch_serial, batch {n:,}, 1 thread"] = \
                (lambda X=X, F=F, out=out: fast.rhs_batch_serial(pk, X, F, out), n)
    if mujoco:
        model, data = mm.build(HANDOUT, DT)
        mm.set_state(model, data, x, 1.0)
        cases["MuJoCo mj_forward, one state (from Python)"] = (lambda: mujoco.mj_forward(model, data), 1)
    return interleaved(cases)


def bench_trajectory(fast, mujoco) -> dict:
    n_np, n_py, n_c, n_mj = 300, 5000, 100_000, 10_000     # steps per call of each case
    pk = fast.pack(HANDOUT) if fast else None

    def numpy_loop():
        x = X0_HANDOUT
        for _ in range(n_np):
            x = rk4_step(HANDOUT, x, 0.0, DT)

    cases = {"numpy rk4_step, Python loop": (numpy_loop, n_np)}
    if fast:
        def numba_loop():
            x = X0_HANDOUT
            for _ in range(n_py):
                x = fast.rk4_step(pk, x, 0.0, DT)
        cases["numba rk4_step, Python loop"] = (numba_loop, n_py)
        cases["numba rk4_trajectory (compiled loop)"] = \
            (lambda: fast.rk4_trajectory(pk, X0_HANDOUT, 0.0, DT, n_c), n_c)
    if mujoco:
        from mujoco import rollout
        model, data = mm.build(HANDOUT, DT)

        def mj_loop():
            mm.set_state(model, data, X0_HANDOUT, 0.0)
            for _ in range(n_py):
                mujoco.mj_step(model, data)
        cases["MuJoCo mj_step, Python loop"] = (mj_loop, n_py)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        mm.set_state(model, data, X0_HANDOUT, 0.0)
        s0 = np.empty((1, mujoco.mj_stateSize(model, spec)))
        mujoco.mj_getState(model, data, s0[0], spec)
        ctrl = np.zeros((1, n_mj, 1))
        states = np.empty((1, n_mj, s0.shape[1]))
        runner = rollout.Rollout(nthread=0)
        data_r = mujoco.MjData(model)
        cases["MuJoCo rollout, 1 trajectory (loop in C)"] = (
            lambda: runner.rollout([model], [data_r], s0, ctrl, nstep=n_mj, state=states,
                                   skip_checks=True),
            n_mj)
    res = interleaved(cases)
    if mujoco:
        runner.close()
    return res


def bench_env_steps(fast, mujoco) -> dict:
    rng = np.random.default_rng(2)
    res = {}
    threads = _threads()
    for n, k_mj, repeats in ((1000, 10, REPEATS), (100_000, 1, 3)):
        X0 = np.empty((n, 6))
        X0[:, :3] = rng.normal(0.0, 0.3, (n, 3))
        X0[:, 3:] = rng.normal(0.0, 1.0, (n, 3))
        F = rng.normal(0.0, 5.0, n)
        cases = {}
        hold = {"X": X0.copy()}

        def numpy_step(hold=hold, F=F):
            hold["X"] = rk4_step(LAB, hold["X"], F, DT)
        cases["numpy rk4_step on the batch"] = (numpy_step, n)
        if fast:
            pk = fast.pack(LAB)
            Xf, Xs = X0.copy(), X0.copy()
            cases[f"numba rk4_step_batch, {threads} threads, in place"] = \
                (lambda Xf=Xf, F=F: fast.rk4_step_batch(pk, Xf, F, DT, Xf), n)
            cases["numba rk4_step_batch_serial, 1 thread, in place"] = \
                (lambda Xs=Xs, F=F: fast.rk4_step_batch_serial(pk, Xs, F, DT, Xs), n)
        if mujoco:
            from mujoco import rollout
            model, data = mm.build(LAB, DT)
            spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
            ns = mujoco.mj_stateSize(model, spec)
            S0 = np.empty((n, ns))
            mm.set_state(model, data, X0[0], 0.0)
            for i in range(n):
                data.qpos[:] = X0[i, :3]
                data.qvel[:] = X0[i, 3:]
                mujoco.mj_getState(model, data, S0[i], spec)
            ctrl = np.repeat(F[:, None, None], k_mj, axis=1)
            states = np.empty((n, k_mj, ns))
            runner = rollout.Rollout(nthread=threads if threads > 1 else 0)
            datas = [mujoco.MjData(model) for _ in range(max(threads, 1))]
            models = [model] * n            # skip_checks: one model per rollout, no expansion
            cases[f"MuJoCo rollout, {threads} thread(s), {k_mj} steps/call"] = (
                lambda runner=runner, models=models, datas=datas, S0=S0, ctrl=ctrl, states=states,
                k=k_mj: runner.rollout(models, datas, S0, ctrl, nstep=k, state=states, skip_checks=True),
                n * k_mj)
            if n <= 1000:
                copies = [mujoco.MjData(model) for _ in range(n)]
                for i, d in enumerate(copies):
                    d.qpos[:] = X0[i, :3]
                    d.qvel[:] = X0[i, 3:]
                    d.ctrl[0] = F[i]

                def mj_py(copies=copies, model=model):
                    for d in copies:
                        mujoco.mj_step(model, d)
                cases["MuJoCo mj_step over MjData copies, Python loop"] = (mj_py, n)
        res[n] = interleaved(cases, repeats=repeats)
        if mujoco:
            runner.close()
    return res


def _threads() -> int:
    import numba
    return numba.get_num_threads()


def _pick(cases: dict, prefix: str) -> float:
    """Rate of the one case whose name starts with prefix."""
    (rate,) = [v["rate"] for k, v in cases.items() if k.startswith(prefix)]
    return rate


# ---------------------------------------------------------------------------------------------

def run() -> dict:
    """Run every table, print them, and return the figures as a JSON-able dict."""
    t_start = time.perf_counter()
    from cartpend_sim.model import fast
    t0 = time.perf_counter()
    pk = fast.pack(HANDOUT)
    X = np.zeros((4, 6))
    fast.rhs(pk, X[0], 0.0, np.empty(6))
    fast.rhs_batch(pk, X, np.zeros(4), np.empty_like(X))
    fast.rk4_step(pk, X[0], 0.0, DT)
    fast.rk4_step_batch(pk, X, np.zeros(4), DT, np.empty_like(X))
    fast.rk4_trajectory(pk, X[0], 0.0, DT, 2)
    compile_s = time.perf_counter() - t0
    import numba
    numba_info = {"version": numba.__version__, "threads": numba.get_num_threads(),
                  "first_call_s": compile_s}
    mujoco = _mujoco()
    load = os.getloadavg()
    print(f"bench_model: {os.cpu_count()} CPUs, load average {load[0]:.2f} at start; "
          f"numba {numba_info.get('version', 'missing')} with {numba_info.get('threads', 0)} threads "
          f"(first calls {numba_info.get('first_call_s', float('nan')):.2f} s incl. cache load); "
          f"MuJoCo {mujoco.__version__ if mujoco else 'missing'}; dt = {DT * 1e3:g} ms, medians of "
          f"{REPEATS} interleaved repeats")
    result = {"dt_s": DT, "repeats": REPEATS, "cpus": os.cpu_count(), "load_average_start": load[0],
              "python": platform.python_version(), "numpy": np.__version__, "numba": numba_info,
              "mujoco": mujoco.__version__ if mujoco else None}

    if mujoco:
        agree = agreement(mujoco, fast)
        result["mujoco_agreement"] = agree
        print("\nMuJoCo against our model, RK4 at 1 ms for 2 s (max |difference| / max |state| per "
              "component, worst component)")
        for label, a in agree.items():
            same = a["max_rel_diff_same_bodies"]
            print(f"  {label}: {a['max_rel_diff']:.2e}"
                  + ("" if same is None else f"   (with MuJoCo's tiny arm masses in our model too: "
                                              f"{same:.2e})"))

    rhs = bench_rhs(fast, mujoco)
    _table("1. right-hand-side evaluations per second (handout plant)", rhs, "evals/s")
    traj = bench_trajectory(fast, mujoco)
    _table("2. RK4 steps per second, one trajectory (handout plant, dt 1 ms)", traj, "steps/s")
    env = bench_env_steps(fast, mujoco)
    for n, cases in env.items():
        _table(f"3. env-steps per second, batch of {n:,} (lab plant, dt 1 ms, 1 RK4 step per env-step)",
               cases, "env-steps/s")

    ratios, targets = {}, {}
    if fast and mujoco:
        mj_py = traj["MuJoCo mj_step, Python loop"]["rate"]
        ratios["trajectory: numba rk4_trajectory / MuJoCo mj_step Python loop"] = \
            traj["numba rk4_trajectory (compiled loop)"]["rate"] / mj_py
        ratios["trajectory: numba rk4_step Python loop / MuJoCo mj_step Python loop"] = \
            traj["numba rk4_step, Python loop"]["rate"] / mj_py
        ratios["trajectory: numba rk4_trajectory / MuJoCo rollout (both loops compiled)"] = \
            traj["numba rk4_trajectory (compiled loop)"]["rate"] / \
            traj["MuJoCo rollout, 1 trajectory (loop in C)"]["rate"]
        ratios["rhs: numba rhs / MuJoCo mj_forward, one state from Python"] = \
            rhs["numba rhs, one state (called from Python)"]["rate"] / \
            rhs["MuJoCo mj_forward, one state (from Python)"]["rate"]
        for n, cases in env.items():
            mj = _pick(cases, "MuJoCo rollout")
            ratios[f"env-steps, batch {n:,}: numba (parallel) / MuJoCo rollout (same threads)"] = \
                _pick(cases, "numba rk4_step_batch,") / mj
            ratios[f"env-steps, batch {n:,}: numba (1 thread) / MuJoCo rollout (same threads)"] = \
                _pick(cases, "numba rk4_step_batch_serial") / mj
        targets["one trajectory at least as fast as MuJoCo stepped from Python"] = \
            ratios["trajectory: numba rk4_trajectory / MuJoCo mj_step Python loop"] >= 1.0
    if fast:
        ratios["env-steps, batch 100,000: numba (parallel) / numpy"] = \
            _pick(env[100_000], "numba rk4_step_batch,") / _pick(env[100_000], "numpy")
        big = max(_pick(env[100_000], "numba rk4_step_batch,"),
                  _pick(env[100_000], "numba rk4_step_batch_serial"))
        targets[f"batch of 100,000 at >= {TARGET_ENV_STEPS:.0e} env-steps/s, wall clock (best numba "
                f"kernel: {big:.3g})"] = big >= TARGET_ENV_STEPS
        # what the cores would do if they were ours: the one-thread kernel's rate per CPU-second
        # times the number of cores (the batch rows are independent; an estimate, not a measurement)
        per_core = env[100_000][next(k for k in env[100_000] if k.startswith("numba rk4_step_batch_serial"))][
            "rate_per_cpu_s"]
        result["estimate_all_cores_env_steps_per_s"] = per_core * (os.cpu_count() or 1)
    print("\nratios (ours / reference; > 1 means ours is faster)")
    for k, v in ratios.items():
        print(f"  {k}: {v:.3g}")
    print("targets (issue 3)")
    for k, v in targets.items():
        print(f"  {'met    ' if v else 'NOT met'}  {k}")
    if "estimate_all_cores_env_steps_per_s" in result:
        print(f"  (estimate for {os.cpu_count()} cores of our own: one-thread rate per CPU-second x "
              f"{os.cpu_count()} = {result['estimate_all_cores_env_steps_per_s']:.3g} env-steps/s)")
    load_end = os.getloadavg()[0]
    if max(load[0], load_end) > (os.cpu_count() or 1):
        print(f"  note: the machine was oversubscribed (load average {load[0]:.1f} -> {load_end:.1f} on "
              f"{os.cpu_count()} CPUs): wall-clock rates are lower bounds, ratios are the figures "
              "to read; a parallel call can wait a scheduler time slice for its second thread")
    print(f"load average at the end {load_end:.2f}; wall time {time.perf_counter() - t_start:.1f} s")

    def rows(res):       # tables as lists of rows (bench/run_all.py prints those as tables)
        return [{"case": k, "rate_per_s": v["rate"], "rate_per_cpu_s": v["rate_per_cpu_s"],
                 "calls_per_repeat": v["calls"]} for k, v in res.items()]

    if "mujoco_agreement" in result:
        result["mujoco_agreement"] = [{"case": k, **v} for k, v in result["mujoco_agreement"].items()]
    result.update({
        "rhs_evals_per_s": rows(rhs),
        "rk4_steps_per_s_one_trajectory": rows(traj),
        **{f"env_steps_per_s_batch_{n}": rows(c) for n, c in env.items()},
        "ratios": [{"ratio": k, "value": v} for k, v in ratios.items()],
        "targets": [{"target": k, "met": bool(v)} for k, v in targets.items()],
        "load_average_end": load_end,
        "wall_time_s": time.perf_counter() - t_start,
    })
    return result


if __name__ == "__main__":
    run()
