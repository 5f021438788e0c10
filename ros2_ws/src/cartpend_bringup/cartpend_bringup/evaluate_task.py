"""One task of ``cartpend evaluate``: the runs.csv rows of runs of one controller (pure, no I/O).

:func:`run_one` is one run: the closed loop of :func:`cartpend_bringup.evaluate_run.simulate_spec`
with the controller of :func:`make_controller` (designed once per process on the campaign's nominal
plant, reset before every run), then its metrics (:func:`cartpend_control.metrics.run_metrics`), its
controller's counters and timing. :func:`run_batch` is several runs in one Dask task. A controller
that raises makes a failed run with the message in its ``error`` column, never a failed campaign.
:func:`minimum_time` is the rig's minimum swing-up time, the denominator of ``t_min_ratio``.
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import time

import numpy as np

from cartpend_bringup.evaluate_campaign import nominal_plant
from cartpend_bringup.evaluate_run import RunSpec, simulate_spec

#: the controllers designed in this process, by design (campaign preset, name, params, period,
#: force limit, rail): :func:`make_controller`
_CTRL_CACHE: dict = {}
#: keys of a result row that carry its CPU time (s, the thread that ran it) and are not written to
#: runs.csv: the closed loop alone, and the whole run (closed loop, metrics, row)
SIM_CPU, RUN_CPU = "_sim_cpu_s", "_run_cpu_s"


def make_controller(c: dict, ctl: dict):
    """The controller ``ctl`` ({name, label, params}) designed on the campaign's nominal plant; one per
    process and design (cached), reset before every run."""
    from cartpend_control.registry import make_controller as make

    key = json.dumps([c["preset"], ctl["name"], ctl["params"], c["dt"], c["force_limit"],
                      c["rail_length"]], sort_keys=True, default=str)
    if key not in _CTRL_CACHE:
        _CTRL_CACHE[key] = make(ctl["name"], ctl["params"], nominal_plant(c), dt=c["dt"],
                                force_limit=c["force_limit"], rail_length=c["rail_length"])
    return _CTRL_CACHE[key]


def run_one(c: dict, ctl: dict, spec: RunSpec, t_min: float | None = None) -> dict:
    """The runs.csv row of run ``spec`` with controller ``ctl``: the Dask task (pure, no I/O)."""
    from cartpend_control import metrics

    cpu0 = time.thread_time()
    row = {"controller": ctl["label"], "run": spec.index, "seed": c["seed"],
           **spec.perturbation()}
    timing: list = []
    sim_cpu = math.nan
    try:
        ctrl = make_controller(c, ctl)
        before = getattr(ctrl, "solver_failures", 0)
        plans_before = len(ctrl.plans) if hasattr(ctrl, "plans") else None
        started = time.thread_time()
        x, f = simulate_spec(c, spec, ctrl, timing=timing)
        sim_cpu = time.thread_time() - started
        s = c["success"]
        row.update(metrics.run_metrics(x, f, c["dt"], force_limit=c["force_limit"] * spec.force_scale,
                                       rail_length=c["rail_length"], hold=s["hold"], tol=s["tol"],
                                       within=s["within"], criterion=s["criterion"]))
        row["solver_failures"] = getattr(ctrl, "solver_failures", 0) - before
        row["catch_attempts"] = getattr(ctrl, "catch_attempts", math.nan)   # since the reset
        row["replans"] = math.nan if plans_before is None else len(ctrl.plans) - plans_before
        row["error"] = ""
    except Exception as exc:  # noqa: BLE001 - a failing run is a failed run, reported in its row
        from cartpend_control.metrics import METRICS

        row.update({k: (False if METRICS[k] == "-" else math.nan) for k in METRICS})
        row.update({"solver_failures": math.nan, "catch_attempts": math.nan, "replans": math.nan,
                    "error": f"{type(exc).__name__}: {exc}"[:300]})
    t = np.asarray(timing) * 1e3
    row["call_ms_mean"] = float(t.mean()) if t.size else math.nan
    row["call_ms_max"] = float(t.max()) if t.size else math.nan
    ts = row.get("swingup_time_s", math.nan)
    row["t_min_ratio"] = ts / t_min if t_min and math.isfinite(ts) else math.nan
    # CPU accounting (not runs.csv columns): the closed loop alone, and the whole row
    row[SIM_CPU], row[RUN_CPU] = sim_cpu, time.thread_time() - cpu0
    return row


def run_batch(c: dict, ctl: dict, specs: list, t_min: float | None = None) -> list[dict]:
    """Several runs in one task (fewer tasks for cheap runs)."""
    return [run_one(c, ctl, s, t_min) for s in specs]


# ---- minimum time ---------------------------------------------------------------------------------

def minimum_time(c: dict, log=None) -> float | None:
    """The rig's minimum swing-up time T_min (s) from hanging at rest: the minimum-time planner
    (:func:`cartpend_control.planning.mintime.solve_min_time`) on the nominal plant, force limit and
    rail; cached in the cache directory (``CARTPEND_CACHE_DIR``). None (the t_min_ratio column stays
    empty) when the campaign does not start from hanging at rest (a ratio would mean nothing) or when
    the planner finds no plan."""
    import hashlib

    from cartpend_control.numerics.cache import cache_dir
    from cartpend_control.planning import mintime

    init = c["initial"]
    if "cycle" in init or any(init["centre"]) or any(init.get("half_width", [0.0] * 6)):
        return None
    solve = mintime.solve_min_time
    nominal = nominal_plant(c)
    try:        # a planner that changed gives another T_min: its source is part of the key
        source = hashlib.sha256(pathlib.Path(mintime.__file__).read_bytes()).hexdigest()
    except (OSError, TypeError):
        source = ""
    key = hashlib.sha256(json.dumps([repr(nominal), c["force_limit"], c["rail_length"], source]
                                    ).encode()).hexdigest()[:20]
    path = pathlib.Path(cache_dir()) / f"evaluate_tmin_{key}.json"
    try:
        return float(json.loads(path.read_text())["t_min_s"])
    except (OSError, ValueError, KeyError):
        pass
    if log is not None:
        log("cartpend evaluate: minimum swing-up time of the rig (mintime planner, once; cached)")
    try:
        value = float(solve(nominal, force_limit=c["force_limit"], rail_length=c["rail_length"]).duration)
    except Exception:  # noqa: BLE001 - no ratio rather than no campaign
        return None
    if not (math.isfinite(value) and value > 0):
        return None
    try:        # written aside and renamed: a reader never sees half a file
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"t_min_s": value}))
        os.replace(tmp, path)
    except OSError:
        pass
    return value
