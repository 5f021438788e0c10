"""One run of a campaign: the perturbation draws and the offline closed loop (no ROS, no Dask).

This is the Monte Carlo of the benchmarks moved into the library: bench/bench_trajopt.py,
bench/bench_nmpc.py and bench/bench_controllers.py draw and simulate exactly this way, and
``cartpend evaluate`` (cartpend_bringup.evaluate) distributes it.

Closed loop (:func:`closed_loop`): the plant steps with RK4, ``substeps`` steps per control period
``dt`` (the numba ``FastPlant`` of ``cartpend_sim.model.fast``), with the rail end stops of
``EndStops.for_plant`` where there is a rail. At ``t_k = k dt`` the controller is
called on the measured state ``x_k + z_k sigma`` (``z_k`` standard normal, only if there is noise),
its force is clipped to +-force_limit (the controller's, nominal), delayed by ``delay`` periods
(a FIFO starting with zeros), clipped to the plant's own limit (``force_scale`` times the nominal) and
held over the period. A push is an impulse ``J`` (N s) on the bob, horizontal, applied at the start of
the period that contains its time: ``q' += H(q)^-1 Jtip(q)' [J, 0]``.

Random streams (``stream`` of the campaign), each run's draws in the order: plant parameters (every
nonzero parameter in ``PlantParams.names()`` order times U(1 - r, 1 + r), a centre of mass clipped to
its arm), then the delay, the force-limit scale, the push (time, impulse), the initial state, each
only if its range is not a single value (a fixed value draws nothing), then the noise:

* ``per_run`` (default): run i has its own generator ``default_rng([seed, i])``: runs are independent
  of each other and of how many there are;
* ``sequential``: one generator ``default_rng(seed)`` for the whole campaign, run after run, each
  consuming ``stream_steps`` (default: the run's number of periods) noise draws of 6: bench_trajopt's
  and bench_nmpc's Monte Carlo;
* ``batched``: the plants (and other draws) of every run from ``default_rng(seed)`` first, then the
  noise from ``default_rng(seed + 1)`` as one (runs, 6) draw per period: bench_controllers' Monte
  Carlo (its ``run_many``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model.fast import FastPlant
from cartpend_sim.model.params import PlantParams

STREAMS = ("per_run", "sequential", "batched")
UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])


def perturbed(p: PlantParams, rng: np.random.Generator, rel) -> tuple[PlantParams, dict]:
    """Every nonzero parameter times U(1 - r, 1 + r) (a centre of mass stays on its arm).

    ``rel`` a number (every parameter) or a mapping name -> r (the others: no draw, unchanged).
    Returns the plant and the drawn ratios {name: value / nominal}. With a number this is exactly
    the benchmarks' ``perturbed`` (one uniform per nonzero parameter, in ``PlantParams.names()`` order).
    """
    kw = {}
    for n in PlantParams.names():
        v = getattr(p, n)
        r = rel.get(n, 0.0) if isinstance(rel, dict) else rel
        if v != 0.0 and (not isinstance(rel, dict) or r > 0.0):
            kw[n] = v * (1.0 + rng.uniform(-r, r))
    for i in (1, 2):
        com, length = f"link{i}_com", f"link{i}_length"
        if com in kw:
            kw[com] = min(kw[com], kw.get(length, getattr(p, length)))
    return p.replace(**kw), {n: kw[n] / getattr(p, n) for n in kw}


@dataclass
class RunSpec:
    """Everything that makes run ``index`` (of one campaign) what it is, except the noise sequence:
    that is the generator ``noise_state`` (per_run / sequential) or the array ``noise_z`` (batched)."""

    index: int
    plant: dict                       # PlantParams fields of the true plant
    ratios: dict                      # drawn parameter / nominal
    x0: list
    delay: int
    force_scale: float
    push_time: float                  # s (nan: no push)
    push_impulse: float               # N s
    scale: float                      # perturbation level of a robustness sweep (1 without)
    noise_state: Any = None
    noise_z: Any = None
    extra: dict = field(default_factory=dict)

    def perturbation(self) -> dict:
        """The columns of runs.csv that describe the perturbation."""
        row = {"scale": self.scale, "delay_periods": self.delay, "force_scale": self.force_scale,
               "push_time_s": self.push_time, "push_impulse_Ns": self.push_impulse}
        for n, v in zip(("q1", "q2", "q3", "q1d", "q2d", "q3d"), self.x0):
            row[f"x0_{n}"] = v
        for n in PlantParams.names():
            row[f"rel_{n}"] = self.ratios.get(n, 1.0) - 1.0
        return row


# ---- draws ----------------------------------------------------------------------------------------

def _draw_range(rng, spec, integer=False):
    """A fixed value (number) draws nothing; [lo, hi] draws U(lo, hi) (integers inclusive)."""
    if isinstance(spec, (int, float)):
        return spec
    lo, hi = spec
    if integer:
        return int(lo) if lo == hi else int(rng.integers(int(lo), int(hi) + 1))
    if lo == hi:
        return float(lo)
    return float(rng.uniform(lo, hi))


def _draw_one(c: dict, nominal: PlantParams, i: int, rng, scale: float) -> RunSpec:
    pert = c["perturb"]
    rel = pert["plant"]
    if isinstance(rel, dict):
        rel = {k: v * scale for k, v in rel.items()}
        p, ratios = perturbed(nominal, rng, rel) if any(v > 0 for v in rel.values()) else (nominal, {})
    elif rel > 0:
        p, ratios = perturbed(nominal, rng, rel * scale)
    else:
        p, ratios = nominal, {}
    delay = _draw_range(rng, pert["delay"], integer=True)
    # a sweep level multiplies every deviation from nominal: the force-limit deficit 1 - scale,
    # the push impulse (nominal 0), below the initial offset from its centre
    fscale = 1.0 + (_draw_range(rng, pert["force_scale"]) - 1.0) * scale if scale != 1.0 \
        else _draw_range(rng, pert["force_scale"])
    push = pert["push"]
    if push is None:
        pt, pj = math.nan, 0.0
    else:
        pt = _draw_range(rng, push["time"])
        pj = _draw_range(rng, push["impulse"]) * scale
    init = c["initial"]
    if "cycle" in init:
        x0 = list(map(float, init["cycle"][i % len(init["cycle"])]))
    else:
        centre = np.asarray(init["centre"], dtype=float)
        half = np.asarray(init.get("half_width", [0.0] * 6), dtype=float) * scale
        x0 = (centre + rng.uniform(-half, half)).tolist() if np.any(half > 0) else centre.tolist()
    return RunSpec(index=i, plant=p.to_dict() if hasattr(p, "to_dict") else _fields(p), ratios=ratios,
                   x0=x0, delay=int(delay), force_scale=float(fscale), push_time=float(pt),
                   push_impulse=float(pj), scale=float(scale))


def _fields(p: PlantParams) -> dict:
    return {n: getattr(p, n) for n in PlantParams.names()}


def n_steps(c: dict) -> int:
    return int(round(c["t_final"] / c["dt"]))


def draw_runs(c: dict, nominal: PlantParams, indices=None) -> list[RunSpec]:
    """The RunSpec of every run of campaign ``c`` (a normalised campaign dict, see evaluate_campaign.py),
    or of the runs in ``indices`` (the sequential and batched streams still replay their prefix)."""
    runs, seed, stream = c["runs"], c["seed"], c["stream"]
    levels = c.get("levels") or [1.0]
    want = set(range(runs)) if indices is None else set(indices)
    K = n_steps(c)
    out = []
    if stream == "per_run":
        for i in sorted(want):
            rng = np.random.default_rng([seed, i])
            s = _draw_one(c, nominal, i, rng, levels[i % len(levels)])
            s.noise_state = rng.bit_generator.state
            out.append(s)
        return out
    rng = np.random.default_rng(seed)
    if stream == "sequential":
        stride = int(c.get("stream_steps") or K)
        noisy = c["perturb"]["noise"] is not None
        for i in range(runs if indices is None else max(want) + 1):
            s = _draw_one(c, nominal, i, rng, levels[i % len(levels)])
            if i in want:
                s.noise_state = rng.bit_generator.state
                out.append(s)
            if noisy:
                rng.standard_normal((stride, 6))     # the noise this run consumes
        return out
    if stream == "batched":
        specs = [_draw_one(c, nominal, i, rng, levels[i % len(levels)]) for i in range(runs)]
        if c["perturb"]["noise"] is not None:
            nrng = np.random.default_rng(seed + 1)
            idx = sorted(want)
            z = np.empty((len(idx), K, 6))
            for k in range(K):
                z[:, k] = nrng.standard_normal((runs, 6))[idx]
            for j, i in enumerate(idx):
                specs[i].noise_z = z[j]
        return [specs[i] for i in sorted(want)]
    raise ValueError(f"stream must be one of {', '.join(STREAMS)}, got {stream!r}")


# ---- closed loop ----------------------------------------------------------------------------------

def bob_impulse(p: PlantParams, x, impulse: float) -> np.ndarray:
    """The state after a horizontal impulse ``impulse`` (N s) on the bob: q' += H^-1 J' [impulse, 0]."""
    from cartpend_sim.model.dynamics import mass_matrix
    from cartpend_sim.model.kinematics import tip_jacobian

    x = np.array(x, dtype=float)
    J = np.asarray(tip_jacobian(p, x[:3]))[:2]        # (2, 3): d [x_B, y_B] / d q
    H = np.asarray(mass_matrix(p, x[:3]))
    x[3:] += np.linalg.solve(H, J.T @ np.array([impulse, 0.0]))
    return x


def closed_loop(plant: PlantParams, ctrl, t_final: float, *, dt: float, substeps: int,
                force_limit: float, rail: float | None, x0=None, sigma=None, delay: int = 0,
                rng=None, noise_z=None, force_scale: float = 1.0, push=None, timing=None):
    """One closed loop (module docstring); states (K+1, 6) and applied forces (K,) at t_k = k dt.

    ``sigma`` (6,) noise standard deviations (None: no noise, nothing drawn); the normals come from
    ``rng`` (6 per period) or the array ``noise_z`` (K, 6). ``push`` = (time s, impulse N s) or None.
    ``timing`` a list that receives the controller's wall time per call (s).
    """
    stops = EndStops.for_plant(plant, rail) if rail is not None else None
    fast = FastPlant(plant, stops)
    K = int(round(t_final / dt))
    x = np.zeros(6) if x0 is None else np.array(x0, dtype=float)
    xs, fs = np.empty((K + 1, 6)), np.empty(K)
    xs[0] = x
    ctrl.reset(0.0, x.copy())
    queue = [0.0] * delay
    h = dt / substeps
    plant_limit = force_limit * force_scale
    k_push = -1
    if push is not None and math.isfinite(push[0]) and push[1] != 0.0:
        k_push = int(math.ceil(push[0] / dt - 1e-9))
    clock = time.perf_counter
    for k in range(K):
        if k == k_push:
            x = bob_impulse(plant, x, push[1])
        if sigma is None:
            meas = x
        elif noise_z is not None:
            meas = x + noise_z[k] * sigma
        else:
            meas = x + rng.standard_normal(6) * sigma
        if timing is not None:
            started = clock()
            u = ctrl(k * dt, meas)
            timing.append(clock() - started)
        else:
            u = ctrl(k * dt, meas)
        u = min(max(float(u), -force_limit), force_limit)     # = np.clip, NaN kept
        queue.append(u)
        u = queue.pop(0)
        if force_scale != 1.0:
            u = min(max(u, -plant_limit), plant_limit)
        for _ in range(substeps):
            x = fast.step(x, u, h)
        xs[k + 1], fs[k] = x, u
    return xs, fs


def simulate_spec(c: dict, spec: RunSpec, ctrl, timing=None):
    """The closed loop of run ``spec`` of campaign ``c`` with controller ``ctrl``: (x, f)."""
    p = PlantParams(**spec.plant)
    noise = c["perturb"]["noise"]
    sigma = None if noise is None else np.asarray(noise, dtype=float) * spec.scale
    rng = None
    if sigma is not None and spec.noise_z is None:
        rng = np.random.default_rng()
        rng.bit_generator.state = spec.noise_state
    push = None if not math.isfinite(spec.push_time) else (spec.push_time, spec.push_impulse)
    return closed_loop(p, ctrl, c["t_final"], dt=c["dt"], substeps=c["substeps"],
                       force_limit=c["force_limit"], rail=c["rail_length"], x0=spec.x0, sigma=sigma,
                       delay=spec.delay, rng=rng, noise_z=spec.noise_z, force_scale=spec.force_scale,
                       push=push, timing=timing)
