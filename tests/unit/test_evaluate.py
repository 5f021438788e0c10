"""cartpend evaluate (cartpend_bringup.evaluate and its evaluate_* modules): draws, reproducibility, resume, bad input.

Small campaigns of lqr_upright from near upright (cheap), in this process (workers = 0); the Dask
engine with an external scheduler and a killed worker is tests/multiproc/test_evaluate_dask.py.
"""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cartpend_bringup import evaluate as ev
from cartpend_bringup import evaluate_dask
from cartpend_bringup.evaluate_campaign import BENCH_NOISE, nominal_plant
from cartpend_bringup.evaluate_run import bob_impulse, draw_runs, drawn_plant, simulate_spec
from cartpend_bringup.evaluate_table import columns, csv_cell
from cartpend_bringup.evaluate_task import RUN_CPU, SIM_CPU, run_one
from cartpend_sim.integrate.stepper import EndStops, rk4_step
from cartpend_sim.model.dynamics import horizontal_momentum
from cartpend_sim.model.params import PlantParams

TIMING = {"call_ms_mean", "call_ms_max"}      # wall time: the only columns that may differ

CAMPAIGN = """\
preset: lab
controllers: [lqr_upright]
runs: 6
seed: 5
t_final: 1.5
initial: {centre: [0, 3.141592653589793, 0, 0, 0, 0], half_width: [0.02, 0.05, 0.05, 0, 0, 0]}
perturb: {plant: 0.1, noise: 1.0, delay: [0, 1], force_scale: [0.9, 1.0],
          push: {time: [0.2, 0.6], impulse: [-0.02, 0.02]}}
success: {criterion: final, hold: 0.5}
"""


def _rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _score_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The 95 % Wilson interval from its definition, not its closed form: the p in [0, 1] that the score
    test accepts, (k/n - p)^2 <= z^2 p (1 - p) / n, whose two ends are found by bisection."""
    def excess(p):
        return (k / n - p) ** 2 - z * z * p * (1.0 - p) / n

    def root(a, b):            # excess changes sign on [a, b]
        for _ in range(200):
            m = 0.5 * (a + b)
            a, b = (m, b) if (excess(m) > 0) == (excess(a) > 0) else (a, m)
        return 0.5 * (a + b)
    p = k / n
    return (0.0 if k == 0 else root(0.0, p)), (1.0 if k == n else root(p, 1.0))


def test_score_interval_gives_the_textbook_wilson_values():
    # Wilson (1927); Brown, Cai and DasGupta (2001): 0/10 -> [0, 0.2775], 199/200 -> [0.9722, 0.9991]
    assert _score_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert _score_interval(199, 200) == pytest.approx((0.97222, 0.99912), abs=1e-4)


@pytest.fixture
def campaign_file(tmp_path):
    p = tmp_path / "campaign.yaml"
    p.write_text(CAMPAIGN)
    return p


def test_same_campaign_file_gives_the_same_runs(campaign_file, tmp_path):
    c = ev.load_campaign(campaign_file)
    s1 = ev.run_campaign(c, tmp_path / "a", workers=0, progress=False, figures=False)
    s2 = ev.run_campaign(ev.load_campaign(campaign_file), tmp_path / "b", workers=0, progress=False,
                         figures=True)
    a, b = _rows(tmp_path / "a" / "runs.csv"), _rows(tmp_path / "b" / "runs.csv")
    assert len(a) == 6 and a == b
    assert [int(r["run"]) for r in a] == list(range(6))
    assert all(r["error"] == "" for r in a)
    # every perturbation was drawn, and differs between runs
    for col in ("rel_cart_mass", "x0_q2", "push_time_s", "push_impulse_Ns", "force_scale"):
        assert len({r[col] for r in a}) == 6, col
    assert {r["delay_periods"] for r in a} <= {"0", "1"}
    e = s1["controllers"]["lqr_upright"]
    # the outcomes, judged again here from each run's own trajectory with the campaign's criterion written
    # out (final: both arms within 0.05 rad of upright over the last 0.5 s; the cart never at an end stop)
    ctrl = ev.make_controller(c, c["controllers"][0])
    judged = []
    for spec in draw_runs(c, nominal_plant(c)):
        x, _ = simulate_spec(c, spec, ctrl)
        last = x[-int(round(0.5 / c["dt"])):]
        upright = np.all(np.abs(_wrap(last[:, 1] - math.pi)) < 0.05) and np.all(np.abs(_wrap(last[:, 2])) < 0.05)
        judged.append(bool(upright and np.max(np.abs(x[:, 0])) < c["rail_length"] / 2))
    assert [r["success"] == "1" for r in a] == judged
    k = sum(judged)
    assert 0 < k < 6, "seed 5 should give both outcomes (4 of 6), else the count tests nothing"
    assert e["runs"] == 6 and e["successes"] == k and e["success_rate"] == k / 6
    assert e["success_rate_wilson95"] == pytest.approx(_score_interval(k, 6), abs=1e-9)
    assert s1["controllers"] == s2["controllers"] or all(
        s1["controllers"]["lqr_upright"][k] == s2["controllers"]["lqr_upright"][k]
        for k in ("runs", "successes", "success_rate", "swingup_time_median_s", "energy_J_mean"))
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["controllers"]["lqr_upright"]["successes"] == e["successes"]
    for name in ("success_vs_parameters.png", "swingup_time_hist.png", "robustness.png"):
        assert (tmp_path / "b" / name).stat().st_size > 10_000
    # another seed: other draws
    c3 = ev.load_campaign(campaign_file, seed=6)
    ev.run_campaign(c3, tmp_path / "c", workers=0, progress=False, figures=False)
    assert _rows(tmp_path / "c" / "runs.csv")[0]["rel_cart_mass"] != a[0]["rel_cart_mass"]


def test_per_run_stream_does_not_depend_on_the_number_of_runs(campaign_file):
    c6 = ev.load_campaign(campaign_file)
    c20 = ev.load_campaign(campaign_file, runs=20)
    nominal = nominal_plant(c6)
    a = draw_runs(c6, nominal)
    b = draw_runs(c20, nominal, [0, 3, 5])
    for s in b:
        assert s.plant == a[s.index].plant and s.x0 == a[s.index].x0
        assert s.noise_state == a[s.index].noise_state


def test_resume_after_an_interrupt_loses_and_repeats_nothing(campaign_file, tmp_path, monkeypatch):
    c = ev.load_campaign(campaign_file)
    ev.run_campaign(c, tmp_path / "full", workers=0, progress=False, figures=False)
    real = ev.run_one
    calls = []

    def interrupted(c, ctl, spec, t_min=None):
        if spec.index == 4:
            raise KeyboardInterrupt
        calls.append(spec.index)
        return real(c, ctl, spec, t_min)

    monkeypatch.setattr(ev, "run_one", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ev.run_campaign(c, tmp_path / "cut", workers=0, progress=False, figures=False)
    cut = tmp_path / "cut" / "runs.csv"
    assert [int(r["run"]) for r in _rows(cut)] == [0, 1, 2, 3]
    # a writer killed in the middle of a line leaves a torn last line: it is dropped, the run redone
    with cut.open("a") as fh:
        fh.write("lqr_upright,4,5,per_run,1.0,0,0.93")
    monkeypatch.setattr(ev, "run_one", lambda c, ctl, spec, t_min=None: (calls.append(spec.index),
                                                                         real(c, ctl, spec, t_min))[1])
    calls.clear()
    s = ev.run_campaign(c, tmp_path / "cut", workers=0, progress=False, figures=False, resume=True,
                        log=lambda m: None)
    assert calls == [4, 5]                         # only the missing runs ran
    assert s["runs_this_call"] == 2
    assert _rows(cut) == _rows(tmp_path / "full" / "runs.csv")
    # resuming a complete campaign runs nothing
    calls.clear()
    ev.run_campaign(c, tmp_path / "cut", workers=0, progress=False, figures=False, resume=True,
                    log=lambda m: None)
    assert calls == []


def test_resume_refuses_another_campaign_and_a_rerun_without_resume(campaign_file, tmp_path):
    c = ev.load_campaign(campaign_file, runs=2)
    ev.run_campaign(c, tmp_path / "d", workers=0, progress=False, figures=False)
    with pytest.raises(ev.CampaignError, match="different campaign"):
        ev.run_campaign(ev.load_campaign(campaign_file, runs=2, seed=9), tmp_path / "d", workers=0,
                        progress=False, figures=False, resume=True)
    with pytest.raises(ev.CampaignError, match="--resume"):
        ev.run_campaign(c, tmp_path / "d", workers=0, progress=False, figures=False)


def test_replay_resimulates_a_run_from_its_seed(campaign_file, tmp_path):
    c = ev.load_campaign(campaign_file, runs=3)
    ev.run_campaign(c, tmp_path / "r", workers=0, progress=False, figures=False)
    t, x, f, row, recorded = ev.replay(tmp_path / "r", 2)
    assert recorded is not None
    for k in ("success", "swingup_time_s", "energy_J", "peak_force_N", "max_abs_q1_m", "rel_gravity"):
        assert csv_cell(row[k]) == recorded[k], k
    assert x.shape == (301, 6) and f.shape == (300,) and t[-1] == pytest.approx(1.5)
    out = subprocess.run([sys.executable, "-m", "cartpend_bringup.evaluate", "--replay",
                          str(tmp_path / "r"), "--run", "2", "--csv", str(tmp_path / "r2.csv")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "matches runs.csv" in out.stdout
    assert (tmp_path / "r2.csv").read_text().startswith("t,q1,q2,q3,q1d,q2d,q3d,effort\n")
    # a figure 1 % off in runs.csv: the replay says so and fails
    runs = tmp_path / "r" / "runs.csv"
    lines = runs.read_text().splitlines()
    head = lines[0].split(",")
    i_run, i_energy = head.index("run"), head.index("energy_J")
    for j, line in enumerate(lines[1:], start=1):
        cells = line.split(",")
        if cells[i_run] == "2":
            cells[i_energy] = repr(float(cells[i_energy]) * 1.01)
            lines[j] = ",".join(cells)
    runs.write_text("\n".join(lines) + "\n")
    out = subprocess.run([sys.executable, "-m", "cartpend_bringup.evaluate", "--replay",
                          str(tmp_path / "r"), "--run", "2"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and "DIFFERS from runs.csv" in out.stdout
    assert "largest relative difference 1.0e-02" in out.stdout


def _reference_loop(p, ctrl, x0, K, dt, sub, F, rail, z):
    """An independent closed loop: numpy RK4 with end stops, noise z (K, 6) * sigma, one period of delay."""
    sigma = np.array(BENCH_NOISE)
    stops = EndStops.for_plant(p, rail)
    x = np.array(x0, dtype=float)
    ctrl.reset(0.0, x.copy())
    pending, xs = 0.0, [x]
    for k in range(K):
        u = float(np.clip(ctrl(k * dt, x + z[k] * sigma), -F, F))
        u, pending = pending, u
        for _ in range(sub):
            x = rk4_step(p, x, u, dt / sub, stops)
        xs.append(x)
    return np.array(xs)


def _perturb(p, rng):
    kw = {n: getattr(p, n) * (1 + rng.uniform(-0.1, 0.1)) for n in PlantParams.names() if getattr(p, n)}
    for i in (1, 2):
        kw[f"link{i}_com"] = min(kw[f"link{i}_com"], kw[f"link{i}_length"])
    return p.replace(**kw)


def test_the_one_draw_reimplemented_from_its_description():
    """The draw (module docstring of evaluate_run), re-implemented here from its description: run i
    from default_rng([seed, i]), its plant (one uniform per nonzero parameter), then 6 normals per
    period; the same plants and noise give the same trajectories (to the numba/numpy stepper
    difference), and drawn_plant is that plant."""
    R, T = 3, 0.5
    x0 = [0.0, math.pi + 0.1, -0.1, 0.0, 0.0, 0.0]
    c = ev.load_campaign(None, controllers="lqr_upright", runs=R, seed=11, t_final=T,
                         initial=x0, within=None, hold=0.2)
    ctrl = ev.make_controller(c, c["controllers"][0])
    nominal = nominal_plant(c)
    K = int(round(T / c["dt"]))
    specs = draw_runs(c, nominal)
    assert [s.index for s in specs] == list(range(R))
    for i, spec in enumerate(specs):
        rng = np.random.default_rng([11, i])
        plant = _perturb(nominal, rng)
        z = np.array([rng.standard_normal(6) for _ in range(K)])
        assert PlantParams(**spec.plant) == plant
        assert drawn_plant(nominal, 11, i, 0.10) == plant
        x, _ = simulate_spec(c, spec, ctrl)
        ref = _reference_loop(plant, ctrl, x0, K, c["dt"], c["substeps"], c["force_limit"],
                              c["rail_length"], z)
        assert np.max(np.abs(x - ref)) < 1e-9
    assert drawn_plant(nominal, 11, 0, 0.10) != drawn_plant(nominal, 12, 0, 0.10)


def test_a_removed_stream_layout_is_a_clear_error():
    with pytest.raises(ev.CampaignError, match="campaign key 'stream' was removed: every run i draws"):
        ev.load_campaign(None, controllers="lqr_upright", stream="sequential")


def test_push_adds_its_impulse_to_the_horizontal_momentum():
    p = nominal_plant(ev.load_campaign(None, controllers="lqr_upright"))
    x = np.array([0.1, 0.4, -0.3, 0.2, -1.0, 0.5])
    y = bob_impulse(p, x, 0.03)
    assert np.all(y[:3] == x[:3])
    assert horizontal_momentum(p, y) - horizontal_momentum(p, x) == pytest.approx(0.03, rel=1e-10)


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "cartpend_bringup.cli", "evaluate", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args,message", [
    (["--controller", "no_such_controller"], "unknown controller 'no_such_controller'"),
    (["--runs", "-3"], "--runs must be >= 0"),
    (["--workers", "-1"], "--workers must be >= 0"),
    (["--preset", "no_such_preset"], "preset 'no_such_preset'"),
    (["--initial", "sideways"], "initial must be one of"),
])
def test_bad_input_is_one_clear_error(tmp_path, args, message):
    out = _cli("--out", str(tmp_path / "o"), "--controller", "lqr_upright", *args)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr


def test_bad_campaign_file_and_unreachable_scheduler(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("runs: 3\nperturbs: {plant: 0.1}\n")
    out = _cli("--campaign", str(bad), "--out", str(tmp_path / "o"), "--controller", "lqr_upright")
    assert out.returncode == 2 and "unknown campaign keys ['perturbs']" in out.stderr
    bad.write_text("perturb: {delay: [2, 1]}\n")
    out = _cli("--campaign", str(bad), "--out", str(tmp_path / "o"), "--controller", "lqr_upright")
    assert out.returncode == 2 and "low must be <= high" in out.stderr
    import socket

    with socket.socket() as s:                     # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = _cli("--controller", "lqr_upright", "--initial", "upright", "--runs", "2", "--out",
               str(tmp_path / "s"), "--scheduler", f"tcp://127.0.0.1:{port}", "--timeout", "2")
    assert out.returncode == 2, out.stderr
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port} within 2 s" in out.stderr
    assert "Traceback" not in out.stderr


def test_cost_accounting_counts_every_run_once(campaign_file, tmp_path):
    """summary['cost']: every run of the call once, its closed loop's CPU inside the whole row's."""
    c = ev.load_campaign(campaign_file)
    s = ev.run_campaign(c, tmp_path / "a", workers=0, progress=False, figures=False)
    cost = s["cost"]
    assert cost["runs"] == c["runs"] == cost["tasks"]
    assert 0.0 < cost["sim_cpu_s"] <= cost["run_cpu_s"]
    with open(tmp_path / "a" / "runs.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert SIM_CPU not in header and RUN_CPU not in header     # accounting, not a column
    s2 = ev.run_campaign(c, tmp_path / "a", workers=0, progress=False, figures=False, resume=True)
    assert s2["cost"]["runs"] == 0 and s2["runs_this_call"] == 0      # nothing left to run


def test_auto_batch_aims_at_the_task_target():
    # about TASK_TARGET_S of work per task, at most runs / (TASKS_PER_WORKER workers), at least 1
    assert evaluate_dask.TASK_TARGET_S == 5.0 and evaluate_dask.TASKS_PER_WORKER == 4
    assert evaluate_dask.auto_batch(10_000, 2, evaluate_dask.TASK_TARGET_S / 24.5) == 25
    assert evaluate_dask.auto_batch(10_000, 2, 0.042) == 120             # 5 s / 42 ms
    assert evaluate_dask.auto_batch(200, 2, 0.042) == 25                 # capped: 4 tasks per worker
    assert evaluate_dask.auto_batch(200, 1, 0.042) == 50
    assert evaluate_dask.auto_batch(200, 2, 8.0) == 1                    # an nmpc run is a task of its own
    assert evaluate_dask.auto_batch(5, 4, 0.001) == 1
    assert evaluate_dask.auto_batch(10_000, 2, math.nan) == 20           # unknown cost: the former default
    c = ev.load_campaign(None, controllers="lqr_upright", initial="upright", t_final=3.0)
    cost = evaluate_dask.run_cost(c, c["controllers"][0])
    assert math.isfinite(cost) and cost > 0


def test_dask_env_gives_dask_the_campaign_settings():
    """The environment of dask_env(), read the way `dask worker` reads its environment, is
    DASK_CONFIG."""
    import dask.config

    read = dask.config.collect_env(evaluate_dask.dask_env())
    for key, value in evaluate_dask.DASK_CONFIG.items():
        node = read
        for part in key.split("."):
            node = node[part.replace("-", "_")] if part.replace("-", "_") in node else node[part]
        assert node == value, key


def test_a_lost_scheduler_connection_runs_the_rest_again(campaign_file, tmp_path, monkeypatch):
    """The client loses its scheduler after 2 of 4 runs (Dask's CommClosedError, as a process starved
    past a comm timeout sees it): run_campaign starts the engine again on exactly the 2 runs left,
    and the table equals an uninterrupted campaign; a connection lost every time is one clear error."""
    from distributed.comm.core import CommClosedError

    c = ev.load_campaign(campaign_file, runs=4, t_final=0.8)
    ev.run_campaign(c, tmp_path / "full", workers=0, progress=False, figures=False)
    asked = []

    def engine(c, todo, specs, collect, cost, *args):
        asked.append([i for _, i in todo])
        cost["tasks"] += len(todo)
        for n, (ctl, i) in enumerate(todo):
            if len(asked) == 1 and n == 2:
                raise CommClosedError("in <TCP (closed) ConnectionPool.gather local=... remote=...>")
            collect([run_one(c, ctl, specs[i])])
        return "fake dask"

    monkeypatch.setattr(evaluate_dask, "run_dask", engine)
    said = []
    s = ev.run_campaign(c, tmp_path / "lost", workers=1, progress=False, figures=False, log=said.append)
    assert asked == [[0, 1, 2, 3], [2, 3]]
    assert s["cost"]["reconnects"] == 1 and s["cost"]["runs"] == 4
    assert any("lost the connection" in m for m in said)
    assert _rows(tmp_path / "lost" / "runs.csv") == _rows(tmp_path / "full" / "runs.csv")

    def never(c, todo, specs, collect, cost, *args):
        raise CommClosedError("gone")

    monkeypatch.setattr(evaluate_dask, "run_dask", never)
    with pytest.raises(ev.CampaignError, match="lost the connection to the Dask scheduler .* --resume"):
        ev.run_campaign(c, tmp_path / "never", workers=1, progress=False, figures=False,
                        log=lambda m: None)

    def broken(c, todo, specs, collect, cost, *args):
        raise ValueError("not a connection")

    monkeypatch.setattr(evaluate_dask, "run_dask", broken)      # any other error is not retried
    with pytest.raises(ValueError, match="not a connection"):
        ev.run_campaign(c, tmp_path / "broken", workers=1, progress=False, figures=False,
                        log=lambda m: None)


def test_replans_column_only_for_controllers_that_plan(campaign_file):
    c = ev.load_campaign(campaign_file)
    assert "replans" not in columns(c)
    row = run_one(c, c["controllers"][0], draw_runs(c, nominal_plant(c), [0])[0])
    assert math.isnan(row["replans"])
