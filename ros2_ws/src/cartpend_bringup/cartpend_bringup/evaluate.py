"""``cartpend evaluate``: robustness campaigns of closed-loop runs, in this process or on Dask.

    cartpend evaluate --preset lab --controller nmpc,trajopt_swingup --runs 200 --seed 1 --out DIR
                      [--campaign FILE.yaml] [--workers N | --scheduler tcp://HOST:PORT |
                      --scheduler-file FILE] [--resume]
    cartpend evaluate --replay DIR --run K [--controller NAME] [--plot OUT.png] [--csv OUT.csv]

Library: :func:`load_campaign` (a YAML file and/or keyword overrides -> a normalised campaign dict),
:func:`run_campaign` (campaign, out dir -> summary dict), :func:`replay` (one run re-simulated from
its seed). The campaign format, the outputs and the engine are described in docs/evaluate.md.

This module runs a campaign and is its command line; the parts, one job each:
:mod:`~cartpend_bringup.evaluate_campaign` (the campaign file: loading, validation),
:mod:`~cartpend_bringup.evaluate_run` (the draws and the closed loop of one run),
:mod:`~cartpend_bringup.evaluate_task` (one run or a batch: the runs.csv rows, the controller cache),
:mod:`~cartpend_bringup.evaluate_table` (runs.csv and the summary),
:mod:`~cartpend_bringup.evaluate_dask` (the Dask engine) and
:mod:`~cartpend_bringup.evaluate_plots` (the figures). ``load_campaign``, ``CampaignError``,
``make_controller`` and ``read_runs`` are imported here too, the library's front door
(``from cartpend_bringup import evaluate``).

Outputs in DIR: ``campaign.json`` (the normalised campaign: the same file gives the same runs),
``runs.csv`` (one row per controller and run: run index, seed, perturbation, metrics; rows are
appended as runs finish, one flushed line each, and sorted when the campaign completes),
``summary.json`` (per controller: runs, successes, success rate and its 95 % Wilson interval, swing-up
time quantiles, means of the metrics) and the PNG figures of :mod:`cartpend_bringup.evaluate_plots`.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

from cartpend_bringup.evaluate_campaign import CampaignError, load_campaign, nominal_plant
from cartpend_bringup.evaluate_dask import default_workers, run_dask_retrying
from cartpend_bringup.evaluate_run import draw_runs, simulate_spec
from cartpend_bringup.evaluate_table import RunsFile, cell_float, columns, csv_cell, read_runs, summarise
from cartpend_bringup.evaluate_task import RUN_CPU, SIM_CPU, make_controller, minimum_time, run_one

#: the library's front door: what ``from cartpend_bringup import evaluate`` offers
__all__ = ["CampaignError", "load_campaign", "make_controller", "read_runs", "replay", "run_campaign",
           "main"]


# ---- a campaign -----------------------------------------------------------------------------------

class _Progress:
    """The progress bar of a campaign on stderr (tqdm), or nothing when disabled or empty."""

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


def _check_controllers(c: dict) -> None:
    """Every controller of ``c`` is in the registry and can be designed on its preset, else a
    :class:`CampaignError` that names it."""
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
    :func:`~cartpend_bringup.evaluate_dask.auto_batch`: about 5 s of work per task, at most
    runs / (4 workers), per controller).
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
        specs = {s.index: s for s in draw_runs(c, nominal_plant(c), need)} if need else {}
        n_workers = workers if workers is not None else (None if scheduler or scheduler_file
                                                         else min(default_workers(), 64))
        bar = _Progress(len(todo), progress)
        try:
            if n_workers == 0:
                for ctl, i in todo:
                    collect([run_one(c, ctl, specs[i], t_min)])
                cost["tasks"] = len(todo)
                engine = "in process"
            else:
                engine = run_dask_retrying(c, todo, specs, collect, cost, n_workers, scheduler,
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
    summary["campaign"] = {k: c[k] for k in ("preset", "runs", "seed", "t_final", "dt")}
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
    spec = draw_runs(c, nominal_plant(c), [run])[0]
    ctrl = make_controller(c, ctl)
    x, f = simulate_spec(c, spec, ctrl)
    row = run_one(c, ctl, spec)
    _, rows = read_runs(out / "runs.csv")
    recorded = next((r for r in rows if r["controller"] == label and int(r["run"]) == run), None)
    t = np.arange(x.shape[0]) * c["dt"]
    return t, x, f, row, recorded


# ---- command line ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The parser of ``cartpend evaluate``."""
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
    """``--replay DIR --run K``: re-simulate, print the metrics and whether they match runs.csv
    (exit 1 if not), and write ``--csv`` / ``--plot``."""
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
            now, then = float(row[k]), cell_float(recorded[k])
            if now != then:                   # equal infinities are a match
                d = abs(then - now) / max(abs(now), 1e-12)
                rel = max(rel, d if math.isfinite(d) else math.inf)
        outcome = all(csv_cell(row[k]) == recorded[k] for k in keys[:2])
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

        c = json.loads((pathlib.Path(a.replay) / "campaign.json").read_text())
        spec = draw_runs(c, nominal_plant(c), [a.run])[0]
        plot_run(Run(t=t, x=x, effort=effort, source=f"{a.replay} run {a.run}"), a.plot,
                 plant=PlantParams(**spec.plant),
                 title=f"cartpend evaluate: {row['controller']}, run {a.run} (seed {c['seed']})")
        print(f"wrote {a.plot}")
    return 0 if recorded is None or same else 1


def main(argv: list[str] | None = None) -> int:
    """``cartpend evaluate``: 0 when the campaign (or a matching replay) completed, 1 for a replay
    that differs from runs.csv, 2 on bad input (one line on stderr)."""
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
                          seed=a.seed, t_final=a.t_final, plant=a.plant,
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
