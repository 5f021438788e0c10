"""``cartpend evaluate``: robustness campaigns of closed-loop runs, in this process or on Dask.

    cartpend evaluate --preset lab --controller nmpc,trajopt_swingup --runs 200 --seed 1 --out DIR
                      [--campaign FILE.yaml] [--workers N | --scheduler tcp://HOST:PORT |
                      --scheduler-file FILE] [--resume]
    cartpend evaluate --replay DIR --run K [--controller NAME] [--plot OUT.png] [--csv OUT.csv]

Library: :func:`load_campaign` (a YAML file and/or keyword overrides -> a normalised campaign dict),
:func:`run_campaign` (campaign, out dir -> summary dict), :func:`replay` (one run re-simulated from
its seed). The campaign format, the outputs and the engine are described in docs/evaluate.md; the
draws and the closed loop of one run are in :mod:`cartpend_bringup.evaluate_run`.

Outputs in DIR: ``campaign.json`` (the normalised campaign: the same file gives the same runs),
``runs.csv`` (one row per controller and run: run index, seed, stream, perturbation, metrics; rows are
appended as runs finish, one flushed line each, and sorted when the campaign completes),
``summary.json`` (per controller: runs, successes, success rate and its 95 % Wilson interval, swing-up
time quantiles, means of the metrics) and the PNG figures of :mod:`cartpend_bringup.evaluate_plots`.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import logging
import math
import os
import pathlib
import sys
import time
from typing import Any

import numpy as np

from cartpend_bringup.evaluate_run import STREAMS, RunSpec, draw_runs, simulate_spec

#: the benchmarks' measurement noise sigma on [q1 q2 q3 q1' q2' q3'] (m, rad, rad, m/s, rad/s, rad/s)
BENCH_NOISE = [0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3]
INITIAL = {"hanging": [0.0] * 6, "upright": [0.0, math.pi, 0.0, 0.0, 0.0, 0.0]}
DEFAULTS = {
    "preset": "lab", "controllers": ["nmpc"], "runs": 200, "seed": 1, "stream": "per_run",
    "stream_steps": None, "t_final": 4.6, "dt": None, "substeps": None, "levels": None,
    "perturb": {"plant": 0.10, "noise": 1.0, "delay": 1, "force_scale": 1.0, "push": None},
    "initial": "hanging",
    "success": {"criterion": "within", "within": 2.5, "hold": 2.0, "tol": 0.05},
}
CAMPAIGN_KEYS = set(DEFAULTS) | {"params"}


class CampaignError(ValueError):
    """A campaign that cannot run: the message names the rule and the value."""


# ---- campaign -------------------------------------------------------------------------------------

def _num(name, v, *, lo=None, lo_open=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise CampaignError(f"{name} must be a finite number, got {v!r}")
    if integer and float(v) != int(v):
        raise CampaignError(f"{name} must be a whole number, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise CampaignError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    return int(v) if integer else float(v)


def _range(name, v, *, lo=None, integer=False):
    """A number, or [lo, hi] with lo <= hi."""
    if isinstance(v, (list, tuple)):
        if len(v) != 2:
            raise CampaignError(f"{name} must be a number or [low, high], got {v!r}")
        a, b = (_num(name, x, lo=lo, integer=integer) for x in v)
        if a > b:
            raise CampaignError(f"{name}: low must be <= high, got {v!r}")
        return [a, b]
    return _num(name, v, lo=lo, integer=integer)


def _controllers(value) -> list[dict]:
    if isinstance(value, str):
        value = [s.strip() for s in value.split(",") if s.strip()]
    if not isinstance(value, (list, tuple)) or not value:
        raise CampaignError(f"controllers must be a non-empty list of names, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, str):
            item = {"name": item}
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise CampaignError(f"a controller is a name or {{name, label, params}}, got {item!r}")
        unknown = set(item) - {"name", "label", "params"}
        if unknown:
            raise CampaignError(f"controller entry {item['name']!r}: unknown keys {sorted(unknown)}")
        params = dict(item.get("params") or {})
        out.append({"name": item["name"], "label": str(item.get("label") or item["name"]),
                    "params": params})
    labels = [c["label"] for c in out]
    if len(set(labels)) != len(labels):
        raise CampaignError(f"controller labels must be unique, got {labels} (give each a label)")
    return out


def load_campaign(path=None, **overrides) -> dict:
    """The normalised campaign dict of a YAML file ``path`` (optional) with ``overrides`` on top.

    Every key is validated (:class:`CampaignError` names the rule); the preset fills the control
    period, physics steps, force limit and rail. Keys: see docs/evaluate.md.
    """
    raw: dict[str, Any] = {}
    if path is not None:
        import yaml

        try:
            raw = yaml.safe_load(pathlib.Path(path).read_text()) or {}
        except OSError as exc:
            raise CampaignError(f"cannot read campaign file {path}: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise CampaignError(f"campaign file {path} is not valid YAML: {exc}") from None
        if not isinstance(raw, dict):
            raise CampaignError(f"campaign file {path} must be a mapping of keys, got {type(raw).__name__}")
    unknown = set(raw) - CAMPAIGN_KEYS
    if unknown:
        raise CampaignError(f"unknown campaign keys {sorted(unknown)}; valid: {sorted(CAMPAIGN_KEYS)}")
    c = json.loads(json.dumps(DEFAULTS))
    perturb_raw = raw.pop("perturb", {}) or {}
    success_raw = raw.pop("success", {}) or {}
    c.update(raw)
    for k, v in overrides.items():
        if v is None:
            continue
        if k in ("plant", "noise", "delay", "force_scale", "push"):
            perturb_raw[k] = v
        elif k in ("within", "criterion", "hold", "tol"):
            success_raw[k] = v
        else:
            c[k] = v
    unknown = set(perturb_raw) - set(DEFAULTS["perturb"])
    if unknown:
        raise CampaignError(f"unknown perturb keys {sorted(unknown)}; valid: {sorted(DEFAULTS['perturb'])}")
    c["perturb"].update(perturb_raw)
    unknown = set(success_raw) - set(DEFAULTS["success"])
    if unknown:
        raise CampaignError(f"unknown success keys {sorted(unknown)}; valid: {sorted(DEFAULTS['success'])}")
    c["success"].update(success_raw)
    return _normalise(c)


def _normalise(c: dict) -> dict:
    from cartpend_bringup import presets
    from cartpend_sim.model.params import PlantParams

    try:
        nominal, flat = presets.load_preset(str(c["preset"]))
    except ValueError as exc:
        raise CampaignError(f"preset {c['preset']!r}: {exc} (available: "
                            f"{', '.join(presets.available_presets())})") from None
    c["runs"] = _num("runs", c["runs"], lo=0, integer=True)
    c["seed"] = _num("seed", c["seed"], lo=0, integer=True)
    if c["stream"] not in STREAMS:
        raise CampaignError(f"stream must be one of {', '.join(STREAMS)}, got {c['stream']!r}")
    if c.get("stream_steps") is not None:
        c["stream_steps"] = _num("stream_steps", c["stream_steps"], lo=1, integer=True)
    c["t_final"] = _num("t_final", c["t_final"], lo=0, lo_open=True)
    rate = float(flat.get("control_rate", 200.0))
    c["dt"] = _num("dt", c["dt"] if c["dt"] is not None else 1.0 / rate, lo=0, lo_open=True)
    phys = float(flat.get("physics_rate", 1000.0))
    c["substeps"] = _num("substeps", c["substeps"] if c["substeps"] is not None
                         else max(1, round(phys * c["dt"])), lo=1, integer=True)
    c["force_limit"] = _num("force_limit", c.get("force_limit", flat.get("force_limit", 40.0)),
                            lo=0, lo_open=True)
    rail = c.get("rail_length", flat.get("rail_length", 0.0))
    c["rail_length"] = None if not rail else _num("rail_length", rail, lo=0, lo_open=True)
    c["controllers"] = _controllers(c["controllers"])
    for ctl in c["controllers"]:
        ctl["params"] = {**{k: v for k, v in flat.items() if k.startswith(ctl["name"] + ".")},
                         **ctl.pop("params")}
    extra = c.pop("params", None) or {}
    if not isinstance(extra, dict):
        raise CampaignError(f"params must map controller labels to parameter mappings, got {extra!r}")
    for label, prm in extra.items():
        match = [x for x in c["controllers"] if x["label"] == label]
        if not match:
            raise CampaignError(f"params given for {label!r}, which is not among the controllers")
        match[0]["params"].update(prm)
    p = c["perturb"]
    plant = p["plant"]
    if isinstance(plant, dict):
        bad = set(plant) - set(PlantParams.names())
        if bad:
            raise CampaignError(f"perturb.plant: unknown parameters {sorted(bad)}; valid: "
                                f"{', '.join(PlantParams.names())}")
        p["plant"] = {k: _num(f"perturb.plant.{k}", v, lo=0) for k, v in plant.items()}
    else:
        p["plant"] = _num("perturb.plant", plant, lo=0)
    noise = p["noise"]
    if noise is None or noise is False or noise == 0:
        p["noise"] = None
    elif noise is True:
        p["noise"] = list(BENCH_NOISE)
    elif isinstance(noise, (int, float)):
        p["noise"] = [_num("perturb.noise", noise, lo=0) * s for s in BENCH_NOISE]
    elif isinstance(noise, (list, tuple)) and len(noise) == 6:
        p["noise"] = [_num("perturb.noise", s, lo=0) for s in noise]
    else:
        raise CampaignError(f"perturb.noise must be a multiple of the bench sigma, six sigmas or "
                            f"false, got {noise!r}")
    p["delay"] = _range("perturb.delay", p["delay"], lo=0, integer=True)
    p["force_scale"] = _range("perturb.force_scale", p["force_scale"], lo=0)
    if (min(p["force_scale"]) if isinstance(p["force_scale"], list) else p["force_scale"]) <= 0:
        raise CampaignError(f"perturb.force_scale must be > 0, got {p['force_scale']!r}")
    if p["push"] is not None:
        push = p["push"]
        if not isinstance(push, dict) or set(push) - {"time", "impulse"} or "impulse" not in push:
            raise CampaignError(f"perturb.push must be {{time: T or [lo, hi] s, impulse: J or [lo, hi] "
                                f"N s}}, got {push!r}")
        p["push"] = {"time": _range("perturb.push.time", push.get("time", [0.0, c["t_final"]]), lo=0),
                     "impulse": _range("perturb.push.impulse", push["impulse"])}
    init = c["initial"]
    if isinstance(init, str):
        if init not in INITIAL:
            raise CampaignError(f"initial must be one of {', '.join(INITIAL)}, a state, "
                                f"{{cycle: [states]}} or {{centre, half_width}}, got {init!r}")
        init = {"centre": INITIAL[init]}
    elif isinstance(init, (list, tuple)):
        init = {"centre": list(init)}
    if not isinstance(init, dict) or not ({"cycle"} <= set(init) or {"centre"} <= set(init)):
        raise CampaignError(f"initial must be hanging, upright, a state, {{cycle: [states]}} or "
                            f"{{centre, half_width}}, got {init!r}")
    states = init["cycle"] if "cycle" in init else [init["centre"], init.get("half_width", [0.0] * 6)]
    for s in states:
        if not isinstance(s, (list, tuple)) or len(s) != 6:
            raise CampaignError(f"initial: every state needs six numbers [q1 q2 q3 q1' q2' q3'], got {s!r}")
        for v in s:
            _num("initial", v)
    c["initial"] = {k: [[float(v) for v in s] for s in init[k]] if k == "cycle"
                    else [float(v) for v in init[k]] for k in init}
    if c["levels"] is not None:
        if not isinstance(c["levels"], (list, tuple)) or not c["levels"]:
            raise CampaignError(f"levels must be a non-empty list of numbers, got {c['levels']!r}")
        c["levels"] = [_num("levels", v, lo=0) for v in c["levels"]]
    low_force = min(p["force_scale"]) if isinstance(p["force_scale"], list) else p["force_scale"]
    top = max(c["levels"] or [1.0])
    if 1.0 - (1.0 - low_force) * top <= 0.0:
        raise CampaignError(f"perturb.force_scale {p['force_scale']!r} at level {top:g} leaves no force "
                            f"(1 - (1 - low) x level must be > 0)")
    s = c["success"]
    if s["criterion"] not in ("within", "final"):
        raise CampaignError(f"success.criterion must be 'within' or 'final', got {s['criterion']!r}")
    s["within"] = None if s["within"] is None else _num("success.within", s["within"], lo=0)
    s["hold"] = _num("success.hold", s["hold"], lo=0, lo_open=True)
    s["tol"] = _num("success.tol", s["tol"], lo=0, lo_open=True)
    if s["hold"] >= c["t_final"]:
        raise CampaignError(f"success.hold ({s['hold']} s) must be shorter than t_final ({c['t_final']} s)")
    return c


# ---- one task -------------------------------------------------------------------------------------

_CTRL_CACHE: dict = {}
#: keys of a result row that carry its CPU time (s, the thread that ran it) and are not written to
#: runs.csv: the closed loop alone, and the whole run (closed loop, metrics, row)
SIM_CPU, RUN_CPU = "_sim_cpu_s", "_run_cpu_s"


def _nominal(c: dict):
    from cartpend_bringup import presets

    return presets.load_preset(c["preset"])[0]


def make_controller(c: dict, ctl: dict):
    """The controller ``ctl`` ({name, label, params}) designed on the campaign's nominal plant; one per
    process and design (cached), reset before every run."""
    from cartpend_control.registry import make_controller as make

    key = json.dumps([c["preset"], ctl["name"], ctl["params"], c["dt"], c["force_limit"],
                      c["rail_length"]], sort_keys=True, default=str)
    if key not in _CTRL_CACHE:
        _CTRL_CACHE[key] = make(ctl["name"], ctl["params"], _nominal(c), dt=c["dt"],
                                force_limit=c["force_limit"], rail_length=c["rail_length"])
    return _CTRL_CACHE[key]


def run_one(c: dict, ctl: dict, spec: RunSpec, t_min: float | None = None) -> dict:
    """The runs.csv row of run ``spec`` with controller ``ctl``: the Dask task (pure, no I/O)."""
    from cartpend_control import metrics

    cpu0 = time.thread_time()
    row = {"controller": ctl["label"], "run": spec.index, "seed": c["seed"], "stream": c["stream"],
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


# ---- minimum time (helper C's planner, when it is there) ------------------------------------------

def minimum_time(c: dict, log=None) -> float | None:
    """The rig's minimum swing-up time T_min (s) from hanging at rest: cartpend_control.planning.mintime's
    planner (``solve_min_time``) on the nominal plant, force limit and rail; cached in the cache
    directory (``CARTPEND_CACHE_DIR``). None (the t_min_ratio column stays empty) when the campaign
    does not start from hanging at rest (a ratio would mean nothing) or when the planner finds no
    plan."""
    import hashlib

    init = c["initial"]
    if "cycle" in init or any(init["centre"]) or any(init.get("half_width", [0.0] * 6)):
        return None
    from cartpend_control.numerics.cache import cache_dir
    from cartpend_control.planning import mintime

    solve = mintime.solve_min_time
    nominal = _nominal(c)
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
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"t_min_s": value}))
    except OSError:
        pass
    return value


# ---- runs.csv -------------------------------------------------------------------------------------

def columns(c: dict) -> list[str]:
    """The runs.csv header of campaign ``c``; ``replans`` (plans requested in the run) only when a
    controller keeps a list of its plans (``replan_swingup``), so that other campaigns' tables keep
    their columns (and --resume its directories)."""
    from cartpend_control.metrics import METRICS
    from cartpend_sim.model.params import PlantParams

    pert = ["scale", "delay_periods", "force_scale", "push_time_s", "push_impulse_Ns"] + \
        [f"x0_{n}" for n in ("q1", "q2", "q3", "q1d", "q2d", "q3d")] + \
        [f"rel_{n}" for n in PlantParams.names()]
    extra = ["replans"] if any(hasattr(make_controller(c, ctl), "plans") for ctl in c["controllers"]) else []
    return ["controller", "run", "seed", "stream"] + pert + list(METRICS) + \
        ["solver_failures", "catch_attempts"] + extra + \
        ["t_min_ratio", "call_ms_mean", "call_ms_max", "error"]


def _cell(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def read_runs(path) -> tuple[list[str], list[dict]]:
    """(header, rows) of a runs.csv; a torn last line (a killed writer) is dropped."""
    path = pathlib.Path(path)
    if not path.exists():
        return [], []
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    if not lines:
        return [], []
    reader = csv.reader(lines)
    header = next(reader)
    rows = [dict(zip(header, r)) for r in reader if len(r) == len(header)]
    return header, rows


class RunsFile:
    """runs.csv, appended one flushed line per finished run; sorted on :meth:`finish`."""

    def __init__(self, path: pathlib.Path, cols: list[str], resume: bool):
        self.path, self.cols = path, cols
        header, rows = read_runs(path) if resume else ([], [])
        if header and header != cols:
            raise CampaignError(f"{path} has other columns than this campaign writes: start a new "
                                f"--out directory")
        self.done = {(r["controller"], int(r["run"])) for r in rows}
        # rewrite what survived (drops a torn line), then append
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([r[k] for k in cols])
        os.replace(tmp, path)
        self.fh = path.open("a", newline="")

    def append(self, row: dict) -> bool:
        key = (row["controller"], int(row["run"]))
        if key in self.done:
            return False            # a retried task that had finished after all: keep one
        buf = io.StringIO()
        csv.writer(buf).writerow([_cell(row.get(k, "")) for k in self.cols])
        self.fh.write(buf.getvalue())
        self.fh.flush()
        self.done.add(key)
        return True

    def finish(self, order: list[str]) -> list[dict]:
        self.fh.close()
        header, rows = read_runs(self.path)
        rank = {lab: i for i, lab in enumerate(order)}
        rows.sort(key=lambda r: (rank.get(r["controller"], len(rank)), int(r["run"])))
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            for r in rows:
                w.writerow([r[k] for k in header])
        os.replace(tmp, self.path)
        return rows

    def close(self):
        if not self.fh.closed:
            self.fh.close()


# ---- summary --------------------------------------------------------------------------------------

def _f(v) -> float:
    try:
        return float(v) if v != "" else math.nan
    except (TypeError, ValueError):
        return math.nan


def summarise(c: dict, rows: list[dict]) -> dict:
    """summary.json content from the runs.csv rows (strings, as read back)."""
    from cartpend_control.metrics import METRICS, wilson_interval

    out = {}
    for ctl in c["controllers"]:
        mine = [r for r in rows if r["controller"] == ctl["label"]]
        n = len(mine)
        ok = sum(1 for r in mine if r["success"] == "1")
        lo, hi = wilson_interval(ok, n)
        ts = np.array([_f(r["swingup_time_s"]) for r in mine])
        fin = ts[np.isfinite(ts)]
        entry = {"name": ctl["name"], "params": ctl["params"], "runs": n, "successes": ok,
                 "success_rate": ok / n if n else math.nan,
                 "success_rate_wilson95": [lo, hi],
                 "errors": sum(1 for r in mine if r["error"]),
                 "swung_up": int(fin.size),
                 "swingup_time_median_s": float(np.median(fin)) if fin.size else None,
                 "swingup_time_p95_s": float(np.percentile(fin, 95)) if fin.size else None}
        for k, unit in METRICS.items():
            if unit == "-" or k == "swingup_time_s":
                continue
            v = np.array([_f(r[k]) for r in mine])
            v = v[np.isfinite(v)]
            entry[f"{k}_mean"] = float(v.mean()) if v.size else None
            if k in ("peak_force_N", "max_abs_q1_m", "cart_travel_m"):
                entry[f"{k}_max"] = float(v.max()) if v.size else None
        for k in ("call_ms_mean", "call_ms_max", "solver_failures", "t_min_ratio"):
            v = np.array([_f(r[k]) for r in mine])
            v = v[np.isfinite(v)]
            if k == "solver_failures":
                entry[k] = int(v.sum()) if v.size else 0
            elif k == "t_min_ratio":
                entry["t_min_ratio_median"] = float(np.median(v)) if v.size else None
            else:
                entry[f"{k}_median"] = float(np.median(v)) if v.size else None
        out[ctl["label"]] = entry
    return {"controllers": out}


# ---- engine ---------------------------------------------------------------------------------------

def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="run", file=sys.stderr, dynamic_ncols=True,
                            desc="cartpend evaluate")

    def update(self, n=1):
        if self.bar is not None:
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _connect(scheduler: str | None, scheduler_file: str | None, workers: int, timeout: float):
    """(client, cluster or None): an existing cluster, or a LocalCluster on 127.0.0.1 only."""
    from distributed import Client, LocalCluster

    if scheduler or scheduler_file:
        where = scheduler or f"scheduler file {scheduler_file}"
        if scheduler_file and not pathlib.Path(scheduler_file).is_file():
            raise CampaignError(f"scheduler file {scheduler_file} does not exist")
        try:
            if scheduler:
                client = Client(scheduler, timeout=timeout)
            else:
                client = Client(scheduler_file=scheduler_file, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {where} within {timeout:g} s "
                                f"({type(exc).__name__}: {exc})") from None
        return client, None
    import warnings

    with warnings.catch_warnings():
        # no dashboard; the scheduler's small HTTP server (health, metrics) takes a free port on
        # 127.0.0.1 when 8787 is taken, and says so: not worth a warning here
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, scheduler_port=0,
                               silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _check_controllers(c: dict) -> None:
    from cartpend_control.registry import CONTROLLERS

    for ctl in c["controllers"]:
        if ctl["name"] not in CONTROLLERS:
            raise CampaignError(f"unknown controller {ctl['name']!r}; available: {', '.join(CONTROLLERS)}")
        try:
            make_controller(c, ctl)
        except Exception as exc:  # noqa: BLE001 - a design that fails is bad input, named
            raise CampaignError(f"controller {ctl['label']!r} cannot be built on preset "
                                f"{c['preset']}: {exc}") from None


def run_campaign(c: dict, out, *, workers: int | None = None, scheduler: str | None = None,
                 scheduler_file: str | None = None, resume: bool = False, progress: bool = True,
                 figures: bool = True, timeout: float = 10.0, batch: int | None = None,
                 log=None) -> dict:
    """Run campaign ``c`` (from :func:`load_campaign`) into directory ``out``; the summary dict.

    ``workers`` 0: in this process, no Dask; N >= 1: a LocalCluster of N single-thread worker
    processes on 127.0.0.1 (default: one per core); ``scheduler`` / ``scheduler_file``: an existing
    Dask cluster (``timeout`` s to reach it). ``resume``: keep the runs of ``out/runs.csv`` and run
    only the missing ones (the campaign must be the same). ``batch``: runs per Dask task (default
    :func:`auto_batch`: about 5 s of work per task, at most runs / (4 workers), per controller).
    ``summary["cost"]``: tasks, runs per task and the CPU of the runs where they ran.
    """
    t_start = time.perf_counter()
    say = log or (lambda msg: print(msg, file=sys.stderr))
    out = pathlib.Path(out)
    if workers is not None and (scheduler or scheduler_file):
        raise CampaignError("give --workers or --scheduler/--scheduler-file, not both")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 0):
        raise CampaignError(f"workers must be a whole number >= 0, got {workers!r}")
    _check_controllers(c)
    out.mkdir(parents=True, exist_ok=True)
    camp_path = out / "campaign.json"
    text = json.dumps(c, indent=2, sort_keys=True) + "\n"
    if resume and camp_path.exists():
        if json.loads(camp_path.read_text()) != json.loads(text):
            raise CampaignError(f"{out} holds a different campaign ({camp_path}): --resume continues the "
                                f"same campaign only")
    elif not resume and (out / "runs.csv").exists():
        raise CampaignError(f"{out / 'runs.csv'} exists: add --resume to continue that campaign, or "
                            f"choose another --out")
    tmp = camp_path.with_suffix(".json.tmp")
    tmp.write_text(text)
    os.replace(tmp, camp_path)
    runs_file = RunsFile(out / "runs.csv", columns(c), resume)
    t_min = minimum_time(c, say)
    cost = {"runs": 0, "tasks": 0, "runs_per_task": {}, "sim_cpu_s": 0.0, "run_cpu_s": 0.0}

    def collect(rows: list[dict]) -> None:
        """Append finished rows (a row already written is skipped: exactly once) and count their CPU."""
        for row in rows:
            sim, whole = row.pop(SIM_CPU, math.nan), row.pop(RUN_CPU, math.nan)
            if runs_file.append(row):
                cost["runs"] += 1
                cost["sim_cpu_s"] += sim if math.isfinite(sim) else 0.0
                cost["run_cpu_s"] += whole if math.isfinite(whole) else 0.0
        bar.update(len(rows))

    try:
        todo = [(ctl, i) for ctl in c["controllers"] for i in range(c["runs"])
                if (ctl["label"], i) not in runs_file.done]
        if resume:
            say(f"cartpend evaluate: resuming, {len(runs_file.done)} runs done, {len(todo)} to go")
        need = sorted({i for _, i in todo})
        specs = {s.index: s for s in draw_runs(c, _nominal(c), need)} if need else {}
        n_workers = workers if workers is not None else (None if scheduler or scheduler_file
                                                         else min(_default_workers(), 64))
        bar = _Progress(len(todo), progress)
        try:
            if n_workers == 0:
                for ctl, i in todo:
                    collect([run_one(c, ctl, specs[i], t_min)])
                cost["tasks"] = len(todo)
                engine = "in process"
            else:
                engine = _run_dask_retrying(c, todo, specs, collect, cost, n_workers, scheduler,
                                            scheduler_file, timeout, t_min, batch, runs_file, say)
        finally:
            bar.close()
        rows = runs_file.finish([ctl["label"] for ctl in c["controllers"]])
    finally:
        runs_file.close()
    have = {(r["controller"], int(r["run"])) for r in rows}
    missing = [(ctl["label"], i) for ctl in c["controllers"] for i in range(c["runs"])
               if (ctl["label"], i) not in have]
    if missing:
        raise RuntimeError(f"campaign incomplete: {len(missing)} runs have no result")
    summary = summarise(c, rows)
    summary["campaign"] = {k: c[k] for k in ("preset", "runs", "seed", "stream", "t_final", "dt")}
    summary["t_min_s"] = t_min
    summary["engine"] = engine
    summary["runs_this_call"] = len(todo)
    summary["wall_time_s"] = time.perf_counter() - t_start
    # what the runs of this call cost in CPU where they ran (the thread of each run): the closed
    # loops alone and the whole rows (closed loop + metrics); bench_evaluate sets the campaign's
    # total CPU (client, scheduler, workers) against the first
    cost["sim_cpu_ms_per_run"] = cost["sim_cpu_s"] / cost["runs"] * 1e3 if cost["runs"] else None
    summary["cost"] = cost
    tmp = (out / "summary.json.tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    os.replace(tmp, out / "summary.json")
    if figures:
        from cartpend_bringup import evaluate_plots

        summary["figures"] = [str(p) for p in evaluate_plots.write_figures(c, rows, out)]
    return summary


#: Dask settings for a campaign (the cluster and the client). Dask's defaults sample every worker's
#: stack every 10 ms for its profiler, check each event loop every 20 ms, the memory every 100 ms
#: and the system every 500 ms: some 60 ms of CPU per second for a 1-worker LocalCluster on this
#: machine, idle, against 12 ms with these (bench_evaluate, components), i.e. 6 % against 1 % of
#: a worker's core. None of it serves a batch of closed loops (no dashboard, no spilling, tasks of
#: equal size: no work stealing, no replicas to manage). A LocalCluster gets them; workers and
#: schedulers started with ``dask worker`` / ``dask scheduler`` from the environment of
#: :func:`dask_env`.
DASK_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.tick.cycle": "5s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.work-stealing": False,
    "distributed.scheduler.active-memory-manager.start": False,
    "distributed.client.scheduler-info-interval": "10s",
    # a process starved on a loaded machine is not a dead peer: Dask's 30 s are minutes here
    "distributed.comm.timeouts.connect": "120s",
    "distributed.comm.timeouts.tcp": "300s",
}
#: times :func:`run_campaign` starts again (a new LocalCluster or connection) on the runs not yet
#: done when the connection to the scheduler is lost
RECONNECTS = 3
#: heartbeat period (s) of the workers of a LocalCluster: Dask's scheduler asks for 0.5 s up to 10
#: workers, 2 s from 50 (its ``heartbeat_interval``, which has no setting); 2 s halves the idle
#: CPU of a small cluster again (bench_evaluate). A dead worker is noticed by its closed connection,
#: not by a missed heartbeat (its time to live stays 5 min).
HEARTBEAT_S = 2.0
#: seconds of work per Dask task that :func:`auto_batch` aims at. A task of closed loops costs the
#: client, the scheduler and its worker some 28 ms of CPU beyond its runs (bench_evaluate; an empty
#: task 4 ms: the rest is the rows it returns, sized, serialised and fetched): 3 % of a 1 s task
#: (a campaign of cheap runs measured 10.3 % at 10 runs per task against 4.3 % at 150, in all),
#: 0.6 % of a 5 s one
TASK_TARGET_S = 5.0
#: :func:`auto_batch` gives every worker at least this many tasks (a short tail, a live progress
#: bar, little lost with a killed worker)
TASKS_PER_WORKER = 4


@contextlib.contextmanager
def _slow_heartbeats(seconds: float = HEARTBEAT_S):
    """Within: the schedulers of this process (a LocalCluster's) ask their workers for heartbeats no
    more often than every ``seconds`` (Dask's module function replaced, then restored)."""
    try:
        import distributed.scheduler as sched
    except ImportError:  # pragma: no cover
        yield
        return
    orig = getattr(sched, "heartbeat_interval", None)
    if not callable(orig):      # another Dask: its own heartbeats
        yield
        return
    sched.heartbeat_interval = lambda n: max(orig(n), seconds)
    try:
        yield
    finally:
        sched.heartbeat_interval = orig


def dask_env() -> dict:
    """:data:`DASK_CONFIG` as the environment variables a ``dask scheduler`` / ``dask worker`` reads."""
    out = {}
    for key, value in DASK_CONFIG.items():
        name = "DASK_" + "__".join(part.upper().replace("-", "_") for part in key.split("."))
        out[name] = str(value)
    return out


def run_cost(c: dict, ctl: dict, periods: int = 200, budget_s: float = 0.3) -> float:
    """Estimated CPU seconds of one run of ``ctl``: its closed loop on the nominal plant for 5 and
    for ``periods`` control periods in this thread; the difference gives the cost per period (the
    least of up to 3 tries within ``budget_s``: CPU time only grows with disturbances), the rest the
    cost of starting a run (plant, reset), and the estimate is start + the periods of a run.
    Sizes the Dask tasks only (:func:`auto_batch`); NaN when it cannot be measured."""
    from cartpend_bringup.evaluate_run import closed_loop, n_steps

    init = c["initial"]
    x0 = init["cycle"][0] if "cycle" in init else init["centre"]
    kw = dict(dt=c["dt"], substeps=c["substeps"], force_limit=c["force_limit"],
              rail=c["rail_length"], x0=x0)
    short, tries, spent = 5, [], 0.0
    try:
        ctrl = make_controller(c, ctl)
        closed_loop(_nominal(c), ctrl, 2 * c["dt"], **kw)             # warm-up (numba, caches)
        while len(tries) < 3 and (not tries or spent < budget_s):
            started = time.thread_time()
            closed_loop(_nominal(c), ctrl, short * c["dt"], **kw)
            t_short = time.thread_time() - started
            started = time.thread_time()
            closed_loop(_nominal(c), ctrl, periods * c["dt"], **kw)
            t_long = time.thread_time() - started
            spent += t_short + t_long
            tries.append((t_long - t_short, t_short))
    except Exception:  # noqa: BLE001 - only a task size: the default then
        return math.nan
    diff, t_short = min(tries)
    per_period = diff / (periods - short)
    if not per_period > 0:
        return spent / len(tries) / (periods + short) * n_steps(c)
    return max(0.0, t_short - short * per_period) + per_period * n_steps(c)


def auto_batch(runs: int, workers: int, run_cost_s: float | None = None) -> int:
    """Runs per task by default: about :data:`TASK_TARGET_S` of work (``run_cost_s`` the CPU of one
    run, :func:`run_cost`; unknown: 20 runs), at most ``runs / (TASKS_PER_WORKER workers)`` so that
    every worker gets some tasks (a short tail, progress, little lost with a killed worker), at
    least 1."""
    cap = max(1, runs // (TASKS_PER_WORKER * max(1, workers)))
    if run_cost_s is not None and math.isfinite(run_cost_s) and run_cost_s > 0:
        want = math.ceil(TASK_TARGET_S / run_cost_s)
    else:
        want = 20
    return max(1, min(cap, want))


def _run_dask(c, todo, specs, collect, cost, n_workers, scheduler, scheduler_file, timeout, t_min,
              batch) -> str:
    import dask
    from distributed import as_completed

    local = not (scheduler or scheduler_file)
    with dask.config.set(DASK_CONFIG), (_slow_heartbeats() if local else contextlib.nullcontext()):
        client, cluster = _connect(scheduler, scheduler_file, n_workers, timeout)
        pids = list(client.run(os.getpid).values()) if cluster is not None else []
        try:
            n = n_workers if cluster is not None else len(client.scheduler_info().get("workers", {}))
            groups: list[tuple[dict, list]] = []
            for ctl in c["controllers"]:
                idx = [i for cc, i in todo if cc is ctl]
                if not idx:
                    continue
                probe = math.nan if batch else run_cost(c, ctl)
                b = batch or auto_batch(len(idx), n, probe)
                cost["runs_per_task"][ctl["label"]] = b
                cost.setdefault("run_cost_probe_s", {})[ctl["label"]] = probe
                for j in range(0, len(idx), b):
                    groups.append((ctl, [specs[i] for i in idx[j:j + b]]))
            cost["tasks"] += len(groups)
            engine = (f"dask LocalCluster, {n_workers} worker processes" if cluster is not None
                      else f"dask scheduler {scheduler or scheduler_file}, {n} workers")
            engine += ", runs per task " + ", ".join(f"{k} {v}" for k, v in cost["runs_per_task"].items())
            futures = [client.submit(run_batch, c, ctl, group, t_min, pure=False, retries=2,
                                     key=f"cartpend-run-{ctl['label']}-{group[0].index}-{len(group)}-"
                                         f"{c['seed']}-{os.getpid()}")
                       for ctl, group in groups]
            for fut in as_completed(futures):
                collect(fut.result())
                fut.release()
            return engine
        finally:
            _close(client, cluster, pids)


def _lost_connection(exc: BaseException) -> bool:
    """Is ``exc`` the client's connection to the scheduler lost (its futures cancelled, a closed
    comm), rather than an error of the campaign?"""
    try:
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError
    except ImportError:  # pragma: no cover
        return False
    if isinstance(exc, CommClosedError):
        return True
    return isinstance(exc, FutureCancelledError) and "connection" in str(exc)


def _run_dask_retrying(c, todo, specs, collect, cost, n_workers, scheduler, scheduler_file, timeout,
                       t_min, batch, runs_file, say) -> str:
    """:func:`_run_dask`, again on the runs not yet in ``runs_file`` (a new LocalCluster, or a new
    connection to the scheduler) when the connection to the scheduler is lost, up to
    :data:`RECONNECTS` times. On a loaded machine (other processes at real-time priority, a paused
    VM) a process can be starved longer than a comm timeout; the finished runs are on disk."""
    for attempt in range(RECONNECTS + 1):
        left = [(ctl, i) for ctl, i in todo if (ctl["label"], i) not in runs_file.done]
        if not left:
            return "dask (reconnected)"
        try:
            return _run_dask(c, left, specs, collect, cost, n_workers, scheduler, scheduler_file,
                             timeout, t_min, batch)
        except Exception as exc:  # noqa: BLE001 - only a lost connection is retried
            if not _lost_connection(exc):
                raise
            if attempt == RECONNECTS:
                raise CampaignError(f"lost the connection to the Dask scheduler {RECONNECTS + 1} times "
                                    f"({type(exc).__name__}); the {len(runs_file.done)} finished runs "
                                    f"are in runs.csv: --resume continues") from None
            cost["reconnects"] = cost.get("reconnects", 0) + 1
            say(f"cartpend evaluate: lost the connection to the Dask scheduler ({type(exc).__name__}); "
                f"{len(runs_file.done)} runs on disk, starting again on the others")
    raise AssertionError("unreachable")  # pragma: no cover


def _close(client, cluster, pids) -> None:
    """Close the client and the LocalCluster; on a loaded machine a worker can take longer to exit
    than the nanny waits (TimeoutError after a finished campaign): then its process is killed."""
    quiet = [logging.getLogger(n) for n in ("tornado.application", "distributed")]
    levels = [q.level for q in quiet]
    for q in quiet:             # the same timeout, logged with its traceback by the event loop
        q.setLevel(logging.CRITICAL)
    try:
        for closing in (client, cluster):
            if closing is None:
                continue
            try:
                closing.close()
            except Exception:  # noqa: BLE001 - the runs are on disk: a slow shutdown fails nothing
                pass
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)
    if pids:
        import psutil

        for pid in pids:
            try:
                proc = psutil.Process(pid)
                if proc.ppid() == os.getpid():        # a worker this process started, still there
                    proc.kill()
            except psutil.Error:
                pass


# ---- replay ---------------------------------------------------------------------------------------

def replay(out, run: int, controller: str | None = None):
    """Re-simulate run ``run`` of the campaign in ``out`` from its seed: (t, x, f, row, recorded row).

    ``row`` are the metrics recomputed now, ``recorded`` the runs.csv row (None if absent)."""
    out = pathlib.Path(out)
    try:
        c = json.loads((out / "campaign.json").read_text())
    except OSError:
        raise CampaignError(f"{out} holds no campaign.json: not a cartpend evaluate directory") from None
    labels = [x["label"] for x in c["controllers"]]
    label = controller or labels[0]
    if label not in labels:
        raise CampaignError(f"controller {label!r} is not in that campaign ({', '.join(labels)})")
    if not (0 <= run < c["runs"]):
        raise CampaignError(f"run must be in 0..{c['runs'] - 1}, got {run}")
    ctl = next(x for x in c["controllers"] if x["label"] == label)
    spec = draw_runs(c, _nominal(c), [run])[0]
    ctrl = make_controller(c, ctl)
    x, f = simulate_spec(c, spec, ctrl)
    row = run_one(c, ctl, spec)
    _, rows = read_runs(out / "runs.csv")
    recorded = next((r for r in rows if r["controller"] == label and int(r["run"]) == run), None)
    t = np.arange(x.shape[0]) * c["dt"]
    return t, x, f, row, recorded


# ---- command line ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="cartpend evaluate",
        description="Robustness campaign: closed-loop runs of controllers on a preset with perturbations "
                    "drawn per run from a seed (offline, no ROS); in this process, on a local Dask cluster "
                    "or on an existing one. Writes DIR/runs.csv, DIR/summary.json and PNG figures. "
                    "Flags override the --campaign file. See docs/evaluate.md.")
    ap.add_argument("--campaign", metavar="FILE.yaml", help="campaign file (keys: docs/evaluate.md)")
    ap.add_argument("--preset", help="preset name (default lab)")
    ap.add_argument("--controller", help="controller name(s), comma separated (default nmpc)")
    ap.add_argument("--runs", type=int, help="runs per controller (default 200)")
    ap.add_argument("--seed", type=int, help="campaign seed (default 1)")
    ap.add_argument("--out", metavar="DIR", help="output directory (required unless --replay)")
    ap.add_argument("--t-final", type=float, help="run length, s (default 4.6)")
    ap.add_argument("--stream", choices=STREAMS, help="random stream layout (default per_run)")
    ap.add_argument("--plant", type=float, metavar="REL",
                    help="relative range of every nonzero plant parameter (default 0.10 = +-10 %%)")
    ap.add_argument("--noise", type=float, metavar="K", help="measurement noise, K x the bench sigma (0: off)")
    ap.add_argument("--delay", type=int, metavar="N", help="control periods of delay (default 1)")
    ap.add_argument("--initial", help="hanging | upright (default hanging)")
    ap.add_argument("--within", type=float, metavar="S", help="success: swung up within S s (default 2.5)")
    eng = ap.add_argument_group("engine")
    eng.add_argument("--workers", type=int, metavar="N",
                     help="local Dask worker processes (default: one per core); 0: in this process")
    eng.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    eng.add_argument("--scheduler-file", metavar="FILE", help="an existing Dask scheduler's file")
    eng.add_argument("--timeout", type=float, default=10.0, help="s to reach the scheduler (default 10)")
    eng.add_argument("--batch", type=int, metavar="N",
                     help="runs per Dask task (default: about 5 s of work per task, at most runs / "
                          "(4 workers))")
    eng.add_argument("--resume", action="store_true", help="keep DIR's finished runs, run the others")
    eng.add_argument("--no-progress", action="store_true", help="no progress bar")
    eng.add_argument("--no-figures", action="store_true", help="no PNG figures")
    rep = ap.add_argument_group("replay one run")
    rep.add_argument("--replay", metavar="DIR", help="re-simulate a run of the campaign in DIR")
    rep.add_argument("--run", type=int, metavar="K", help="run index to replay")
    rep.add_argument("--plot", metavar="OUT.png", help="replay: plot of the run (states, force)")
    rep.add_argument("--csv", metavar="OUT.csv",
                     help="replay: t,q1,q2,q3,q1d,q2d,q3d,effort (cartpend plot/animate read it)")
    return ap


#: replay: the largest relative difference of a run's figures from runs.csv that still matches
REPLAY_RTOL = 1e-3


def _replay_main(a, ap) -> int:
    if a.run is None:
        ap.error("--replay needs --run K")
    t, x, f, row, recorded = replay(a.replay, a.run, a.controller)
    keys = ("success", "swingup_time_s", "energy_J", "force_squared_integral_N2s", "peak_force_N",
            "max_abs_q1_m")
    print(f"run {a.run} ({row['controller']}): " + ", ".join(f"{k} {row[k]}" for k in keys))
    same = False
    if recorded is None:
        print("runs.csv has no row for this run yet")
    else:
        # the outcome exactly; the figures to REPLAY_RTOL: the last bits of a float differ with
        # the process's history (numpy's kernels depend on the arrays' alignment, a controller
        # reused in a worker keeps its solvers' memory), and a swing-up amplifies them (measured:
        # 1e-11 relative along a clean swing-up, 2e-5 in runs that re-plan)
        rel = 0.0
        for k in keys[2:]:
            now, then = float(row[k]), _f(recorded[k])
            if now != then:                   # equal infinities are a match
                d = abs(then - now) / max(abs(now), 1e-12)
                rel = max(rel, d if math.isfinite(d) else math.inf)
        outcome = all(_cell(row[k]) == recorded[k] for k in keys[:2])
        same = outcome and rel <= REPLAY_RTOL
        if same:
            print(f"matches runs.csv (the same outcome; the figures within {rel:.1e} relative)")
        else:
            print("DIFFERS from runs.csv: " + ", ".join(f"{k} {recorded[k]}" for k in keys)
                  + f" (largest relative difference {rel:.1e})")
    effort = np.append(f, f[-1])
    if a.csv:
        with open(a.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "q1", "q2", "q3", "q1d", "q2d", "q3d", "effort"])
            for k in range(len(t)):
                w.writerow([repr(float(t[k]))] + [repr(float(v)) for v in x[k]] + [repr(float(effort[k]))])
        print(f"wrote {a.csv}")
    if a.plot:
        from cartpend_bringup.plotting import Run, plot_run
        from cartpend_sim.model.params import PlantParams
        from cartpend_bringup.evaluate_run import draw_runs as _draws

        c = json.loads((pathlib.Path(a.replay) / "campaign.json").read_text())
        spec = _draws(c, _nominal(c), [a.run])[0]
        plot_run(Run(t=t, x=x, effort=effort, source=f"{a.replay} run {a.run}"), a.plot,
                 plant=PlantParams(**spec.plant),
                 title=f"cartpend evaluate: {row['controller']}, run {a.run} (seed {c['seed']})")
        print(f"wrote {a.plot}")
    return 0 if recorded is None or same else 1


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        if a.replay:
            return _replay_main(a, ap)
        if not a.out:
            ap.error("--out DIR is required")
        if a.runs is not None and a.runs < 0:
            ap.error(f"--runs must be >= 0, got {a.runs}")
        if a.workers is not None and a.workers < 0:
            ap.error(f"--workers must be >= 0, got {a.workers}")
        if a.workers is not None and (a.scheduler or a.scheduler_file):
            ap.error("give --workers or --scheduler/--scheduler-file, not both")
        if a.batch is not None and a.batch < 1:
            ap.error(f"--batch must be >= 1, got {a.batch}")
        c = load_campaign(a.campaign, preset=a.preset, controllers=a.controller, runs=a.runs,
                          seed=a.seed, t_final=a.t_final, stream=a.stream, plant=a.plant,
                          noise=a.noise, delay=a.delay, initial=a.initial, within=a.within)
        s = run_campaign(c, a.out, workers=a.workers, scheduler=a.scheduler,
                         scheduler_file=a.scheduler_file, resume=a.resume,
                         progress=not a.no_progress, figures=not a.no_figures, timeout=a.timeout,
                         batch=a.batch)
    except CampaignError as exc:
        print(f"cartpend evaluate: error: {exc}", file=sys.stderr)
        return 2
    for label, e in s["controllers"].items():
        lo, hi = e["success_rate_wilson95"]
        med = e["swingup_time_median_s"]
        print(f"{label}: {e['successes']}/{e['runs']} = {e['success_rate']:.1%} success "
              f"(95 % Wilson {lo:.1%}-{hi:.1%}), swing-up median "
              f"{'-' if med is None else f'{med:.2f} s'}, errors {e['errors']}")
    print(f"{s['engine']}: {s['runs_this_call']} runs in {s['wall_time_s']:.1f} s; wrote {a.out}/runs.csv, "
          f"summary.json" + (f", {len(s.get('figures', []))} figures" if s.get("figures") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
