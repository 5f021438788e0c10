"""The campaign of ``cartpend evaluate``: a YAML file and/or keyword overrides -> a validated,
normalised campaign dict.

:func:`load_campaign` is the one entry; :class:`CampaignError` names the rule a bad campaign breaks
and the value that broke it (the command line prints it as one line and exits 2). The keys, their
units and their defaults are in docs/evaluate.md ("Campaign file"); the normalised dict is what
``campaign.json`` holds and what :mod:`cartpend_bringup.evaluate_run` draws the runs from.
:func:`nominal_plant` is the campaign's nominal plant (its preset's), on which the controllers are
designed and around which the plants are drawn.
"""
from __future__ import annotations

import json
import math
import pathlib
from typing import Any


#: the benchmarks' measurement noise sigma on [q1 q2 q3 q1' q2' q3'] (m, rad, rad, m/s, rad/s, rad/s)
BENCH_NOISE = [0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3]
INITIAL = {"hanging": [0.0] * 6, "upright": [0.0, math.pi, 0.0, 0.0, 0.0, 0.0]}
DEFAULTS = {
    "preset": "lab", "controllers": ["nmpc"], "runs": 200, "seed": 1,
    "t_final": 4.6, "dt": None, "substeps": None, "levels": None,
    "perturb": {"plant": 0.10, "noise": 1.0, "delay": 1, "force_scale": 1.0, "push": None},
    "initial": "hanging",
    "success": {"criterion": "within", "within": 2.5, "hold": 2.0, "tol": 0.05},
}
CAMPAIGN_KEYS = set(DEFAULTS) | {"params"}
#: keys of earlier campaign files that no longer exist, and why
REMOVED_KEYS = {"stream": "every run i draws from its own generator default_rng([seed, i])",
                "stream_steps": "every run i draws from its own generator default_rng([seed, i])"}


def _check_keys(keys) -> None:
    removed = sorted(set(keys) & set(REMOVED_KEYS))
    if removed:
        raise CampaignError(f"campaign key {removed[0]!r} was removed: {REMOVED_KEYS[removed[0]]}")
    unknown = set(keys) - CAMPAIGN_KEYS
    if unknown:
        raise CampaignError(f"unknown campaign keys {sorted(unknown)}; valid: {sorted(CAMPAIGN_KEYS)}")


class CampaignError(ValueError):
    """A campaign that cannot run: the message names the rule and the value."""


def _num(name, v, *, lo=None, lo_open=False, integer=False):
    """``v`` as a finite number (an int if ``integer``), >= ``lo`` (> ``lo`` if ``lo_open``)."""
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
    """The controllers of a campaign as [{name, label, params}], from names (a list or "a,b") or
    mappings; the labels must be unique."""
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
    _check_keys(raw)
    _check_keys(k for k, v in overrides.items() if v is not None
                and k not in DEFAULTS["perturb"] and k not in DEFAULTS["success"])
    c = json.loads(json.dumps(DEFAULTS))
    perturb_raw = raw.pop("perturb", {}) or {}
    success_raw = raw.pop("success", {}) or {}
    c.update(raw)
    for k, v in overrides.items():
        if v is None:
            continue
        if k in DEFAULTS["perturb"]:
            perturb_raw[k] = v
        elif k in DEFAULTS["success"]:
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
    """Validate the merged campaign ``c`` and fill in what its preset gives (period, physics steps,
    force limit, rail); returns ``c``."""
    from cartpend_bringup import presets
    from cartpend_sim.model.params import PlantParams

    try:
        nominal, flat = presets.load_preset(str(c["preset"]))
    except ValueError as exc:
        raise CampaignError(f"preset {c['preset']!r}: {exc} (available: "
                            f"{', '.join(presets.available_presets())})") from None
    c["runs"] = _num("runs", c["runs"], lo=0, integer=True)
    c["seed"] = _num("seed", c["seed"], lo=0, integer=True)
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



def nominal_plant(c: dict):
    """The nominal plant (a ``PlantParams``) of campaign ``c``: its preset's, without perturbation."""
    from cartpend_bringup import presets

    return presets.load_preset(c["preset"])[0]
