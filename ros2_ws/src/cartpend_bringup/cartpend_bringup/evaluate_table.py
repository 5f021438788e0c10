"""The table of a ``cartpend evaluate`` campaign: ``runs.csv`` and the summary made from it.

``runs.csv`` has one row per controller and run (columns: :func:`columns`, docs/evaluate.md
"Outputs"); :class:`RunsFile` appends one flushed line per finished run, so a killed campaign loses at
most the line being written (:func:`read_runs` drops a torn last line and ``--resume`` redoes that
run), and sorts the table by controller and run at the end. Every rewrite goes to a temporary file
that is then renamed: the table on disk is always whole. :func:`summarise` makes ``summary.json``'s
per-controller figures from the rows as read back.
"""
from __future__ import annotations

import csv
import io
import math
import os
import pathlib

import numpy as np

from cartpend_bringup.evaluate_campaign import CampaignError
from cartpend_bringup.evaluate_task import make_controller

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
    return ["controller", "run", "seed"] + pert + list(METRICS) + \
        ["solver_failures", "catch_attempts"] + extra + \
        ["t_min_ratio", "call_ms_mean", "call_ms_max", "error"]


def csv_cell(v) -> str:
    """A runs.csv cell of value ``v``: booleans 1/0, floats by repr (exact; NaN: empty), the rest str."""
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
        """Open ``path`` with header ``cols``: empty, or (``resume``) with the rows it holds, which
        must have the same columns (:class:`CampaignError` otherwise)."""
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
        """Write ``row`` as one flushed line; False (nothing written) if that run has a row already."""
        key = (row["controller"], int(row["run"]))
        if key in self.done:
            return False            # a retried task that had finished after all: keep one
        buf = io.StringIO()
        csv.writer(buf).writerow([csv_cell(row.get(k, "")) for k in self.cols])
        self.fh.write(buf.getvalue())
        self.fh.flush()
        self.done.add(key)
        return True

    def finish(self, order: list[str]) -> list[dict]:
        """Close the file and rewrite it sorted by controller (in ``order``) and run; the rows."""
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
        """Close the file (after :meth:`finish`, or when the campaign stopped early)."""
        if not self.fh.closed:
            self.fh.close()


# ---- summary --------------------------------------------------------------------------------------

def cell_float(v) -> float:
    """A runs.csv cell (a string as read back) as a float: NaN when empty or not a number."""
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
        ts = np.array([cell_float(r["swingup_time_s"]) for r in mine])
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
            v = np.array([cell_float(r[k]) for r in mine])
            v = v[np.isfinite(v)]
            entry[f"{k}_mean"] = float(v.mean()) if v.size else None
            if k in ("peak_force_N", "max_abs_q1_m", "cart_travel_m"):
                entry[f"{k}_max"] = float(v.max()) if v.size else None
        for k in ("call_ms_mean", "call_ms_max", "solver_failures", "t_min_ratio"):
            v = np.array([cell_float(r[k]) for r in mine])
            v = v[np.isfinite(v)]
            if k == "solver_failures":
                entry[k] = int(v.sum()) if v.size else 0
            elif k == "t_min_ratio":
                entry["t_min_ratio_median"] = float(np.median(v)) if v.size else None
            else:
                entry[f"{k}_median"] = float(np.median(v)) if v.size else None
        out[ctl["label"]] = entry
    return {"controllers": out}
