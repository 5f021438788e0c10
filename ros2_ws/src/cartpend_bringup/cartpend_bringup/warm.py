"""``python -m cartpend_bringup.warm``: build every cache the nodes, the demo and the presets need.

``make setup`` runs it (tools/setup.sh), so that the first ``make demo`` or node start after setup
does not compile or plan.  What it builds, each into its own keyed cache (a changed source, plant,
setting or compiler builds anew; docs/nodes.md "Start-up"):

* numba's compiled kernels (``__pycache__`` beside each source): the simulator's RK4 step with end
  stops, the controller node's predictor and state estimator, ``energy_swingup``'s rollouts, the
  demo's offline check;
* for each preset, its default controller as the controller node builds it, with its parts: the
  solved plans (``~/.cache/cartpend/*.npz``) and the compiled MPC code (``nmpc_rti/*.so``), and
  ``trajopt_swingup``'s recovery (``replan_swingup``: its rest plan and its compiled tracker);
* the demo's offline check of ``trajopt_swingup`` on ``lab``.

``--check`` (setup's smoke check, in a fresh process after the build): builds the same again and
fails unless every plan came from the cache and no numba kernel compiled.  Exit status 0 when all
is built (or, with ``--check``, all came from the caches); else 1, naming what did not.
"""
from __future__ import annotations

import argparse
import sys
import time

#: presets whose default controllers are built (each preset file's /**/controller section)
PRESETS = ("lab", "lab_nmpc", "handout", "handout_heavy")


def _preset(name: str):
    from cartpend_bringup import presets
    from cartpend_sim.model.params import PlantParams, load_params_files

    files = presets.preset_files(name)
    flat = load_params_files(files, ["controller"])
    plant = PlantParams.from_ros_params({k: v for k, v in flat.items() if k.startswith("plant.")})
    return flat, plant, presets.preset_path(name)


def _kw(flat) -> dict:
    rail = float(flat.get("rail_length", 0.0)) or None
    return dict(dt=1.0 / float(flat.get("control_rate", 200.0)), force_limit=float(flat.get("force_limit", 40.0)),
                rail_length=rail)


def _references(ctrl) -> list:
    """The plans a built controller (and its parts) hold: objects with ``loaded_from_cache``."""
    found = []
    for obj in (ctrl, getattr(ctrl, "reference", None), getattr(ctrl, "tracker", None)):
        if obj is not None and hasattr(obj, "loaded_from_cache") and obj not in found:
            found.append(obj)
    return found


def warm(presets=PRESETS, log=print) -> list[str]:
    """Build the caches (module doc); returns what could not be built (empty: all)."""
    import numpy as np

    from cartpend_bringup import demo
    from cartpend_control import registry
    from cartpend_control.estimation.estimator import warm_up

    problems, uncached = [], []
    started = time.perf_counter()
    lab_flat, lab_plant, lab_path = _preset("lab")
    t0 = time.perf_counter()
    warm_up(lab_plant)          # the predictor's and the estimator's kernels (plant values are arguments)
    log(f"warm: estimator and predictor kernels ({time.perf_counter() - t0:.1f} s)")
    for name in presets:
        flat, plant, _path = _preset(name)
        ctrl_name = flat.get("controller", "lqr_hanging")
        t0 = time.perf_counter()
        try:
            kw = _kw(flat)
            ctrl = registry.make_controller(ctrl_name, flat, plant, **kw)
            parts = [ctrl]
            if ctrl_name == "trajopt_swingup" and ctrl.params.get("recovery") == "replan":
                # its recovery, as the controller node builds it at start-up in real time
                parts.append(registry.make_controller("replan_swingup", flat, plant, **kw))
            for c in parts:
                c.reset(0.0, np.zeros(6))
                c(0.0, np.zeros(6))                  # the first call loads whatever it compiles
                uncached += [f"{name}: {c.name}" for r in _references(c) if not r.loaded_from_cache]
        except Exception as exc:  # noqa: BLE001 - reported, setup goes on with the others
            problems.append(f"{name}: {ctrl_name}: {type(exc).__name__}: {exc}")
            continue
        log(f"warm: {name}: {' + '.join(c.name for c in parts)} ({time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    ctrl = registry.make_controller("energy_swingup", lab_flat, lab_plant, **_kw(lab_flat))
    ctrl.reset(0.0, np.zeros(6))
    ctrl(0.0, np.zeros(6))
    ok, why = demo.check_offline("trajopt_swingup", lab_path, 10.0)
    if not ok:
        problems.append(f"the demo's offline check: {why}")
    log(f"warm: the demo's offline check and energy_swingup ({time.perf_counter() - t0:.1f} s)")
    _simulator_kernel(lab_flat, lab_plant)
    log(f"warm: done in {time.perf_counter() - started:.1f} s")
    warm.uncached = uncached
    return problems


def _simulator_kernel(flat, plant) -> None:
    """The simulator's RK4 step with the preset's end stops, as its core loads it."""
    import numpy as np

    from cartpend_sim.integrate.stepper import EndStops
    from cartpend_sim.model import fast

    rail = float(flat.get("rail_length", 0.0)) or None
    for stops in (EndStops.for_plant(plant, rail) if rail else None, None):
        fast.rk4_step(fast.pack(plant, stops), np.zeros(6), 0.0, 1e-3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cartpend_bringup.warm", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true",
                   help="fail unless everything came from the caches (setup's smoke check)")
    args = p.parse_args(argv)
    problems = warm()
    if args.check:
        from cartpend_sim.model.jit_cache import compiled_here

        compiled = compiled_here()
        if compiled:
            problems.append(f"{compiled} numba signature(s) compiled instead of loading from the cache")
        problems += [f"{u}: plan solved, not loaded from the cache" for u in warm.uncached]
    for text in problems:
        print(f"warm: ERROR: {text}", file=sys.stderr)
    if args.check and not problems:
        print("warm: check ok: every plan, compiled code and kernel came from the caches")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
