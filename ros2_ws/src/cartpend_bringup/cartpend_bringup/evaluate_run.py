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

The draw (:func:`draw_runs`, the one source of Monte Carlo perturbations of the project: campaigns,
benchmarks and tests): run ``i`` of a campaign seeded ``seed`` draws everything from its own generator
``default_rng([seed, i])``, so a run is the same whatever the number of runs, the order they run in or
the machine they run on. Its draws, in this order: plant parameters (every nonzero parameter in
``PlantParams.names()`` order times U(1 - r, 1 + r), a centre of mass clipped to its arm), then the
delay, the force-limit scale, the push (time, impulse), the initial state, each only if its range is not
a single value (a fixed value draws nothing), then the noise (6 normals per period).
:func:`drawn_plant` is that draw for code that needs only a plant (a foreign driver's parameters).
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
    """Everything that makes run ``index`` (of one campaign) what it is; the noise sequence is the
    generator state ``noise_state`` (after the run's other draws)."""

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
    or of the runs in ``indices``: run ``i`` from ``default_rng([c["seed"], i])`` (module docstring)."""
    levels = c.get("levels") or [1.0]
    out = []
    for i in sorted(set(range(c["runs"])) if indices is None else set(indices)):
        rng = np.random.default_rng([c["seed"], i])
        s = _draw_one(c, nominal, i, rng, levels[i % len(levels)])
        s.noise_state = rng.bit_generator.state
        out.append(s)
    return out


def drawn_plant(nominal: PlantParams, seed: int, index: int = 0, rel: float = 0.10) -> PlantParams:
    """The plant of run ``index`` of a campaign seeded ``seed`` with +-``rel`` on every nonzero
    parameter (and nothing else drawn before it): :func:`draw_runs`'s own draw."""
    c = {"runs": index + 1, "seed": seed, "levels": None, "initial": {"centre": [0.0] * 6},
         "perturb": {"plant": rel, "delay": 0, "force_scale": 1.0, "push": None, "noise": None}}
    return PlantParams(**draw_runs(c, nominal, [index])[0].plant)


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
                rng=None, force_scale: float = 1.0, push=None, timing=None):
    """One closed loop (module docstring); states (K+1, 6) and applied forces (K,) at t_k = k dt.

    ``sigma`` (6,) noise standard deviations (None: no noise, nothing drawn); the normals come from
    ``rng`` (6 per period). ``push`` = (time s, impulse N s) or None.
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
    if sigma is not None:
        rng = np.random.default_rng()
        rng.bit_generator.state = spec.noise_state
    push = None if not math.isfinite(spec.push_time) else (spec.push_time, spec.push_impulse)
    return closed_loop(p, ctrl, c["t_final"], dt=c["dt"], substeps=c["substeps"],
                       force_limit=c["force_limit"], rail=c["rail_length"], x0=spec.x0, sigma=sigma,
                       delay=spec.delay, rng=rng, force_scale=spec.force_scale,
                       push=push, timing=timing)
