"""``cartpend plan``: the minimum-time swing-up of a preset, printed, and optionally written and plotted.

    cartpend plan [--preset NAME] [--params-file FILE] [--x0 Q1 Q2 Q3 Q1D Q2D Q3D]
                  [--force-fraction F] [--rail-margin M] [--cart-end centre|free|X]
                  [--no-elbow-turns] [--intervals N] [--effort-weight W] [--rollouts R]
                  [--csv OUT] [--plot OUT.png]

The planner is :mod:`cartpend_control.planning.mintime` (docs/swingup.md): free final time, the force
bound force_fraction x force_limit, the rail bound rail_length / 2 - rail_margin, any end
equivalent to upright at rest (the elbow may end a turn round unless --no-elbow-turns).  It
prints T, the end, the bounds and margins used, the peaks and every IPOPT try.  ``--csv``
writes ``t,q1,q2,q3,q1d,q2d,q3d,u`` every 5 ms; ``--plot`` the states and the force.  Bad
input: one line ``cartpend plan: error: ...``, exit status 2; no plan found: exit status 1.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np


class UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cartpend plan",
        description="Minimum-time swing-up plan of a preset (no ROS): T, end, margins, peaks; "
                    "optionally a CSV and a plot.")
    p.add_argument("--preset", metavar="NAME", help="preset (default lab; 'cartpend presets' lists them)")
    p.add_argument("--params-file", metavar="FILE", help="ROS 2 parameter YAML, applied after --preset")
    p.add_argument("--x0", nargs=6, type=float, metavar=("Q1", "Q2", "Q3", "Q1D", "Q2D", "Q3D"),
                   help="start state, m rad rad m/s rad/s rad/s (default hanging at rest)")
    p.add_argument("--force-fraction", type=float, default=1.0,
                   help="the plan uses at most this fraction of force_limit, (0, 1] (default 1)")
    p.add_argument("--rail-margin", type=float, default=0.0,
                   help="m kept free at each rail end (default 0)")
    p.add_argument("--cart-end", default="free",
                   help="the cart's end: free (anywhere on the usable rail, default), centre, or a "
                        "position in m")
    p.add_argument("--no-elbow-turns", action="store_true",
                   help="end with q3 = 0 (no whole turn of the elbow)")
    p.add_argument("--intervals", type=int, default=60, help="collocation intervals (default 60)")
    p.add_argument("--effort-weight", type=float, default=1e-3,
                   help="s, weight of int (u/force_limit)^2 dt (default 1e-3)")
    p.add_argument("--rollouts", type=int, default=4,
                   help="bang-bang rollout guesses per end (default 4)")
    p.add_argument("--max-time", type=float, default=5.0, help="s, longest plan (default 5)")
    p.add_argument("--csv", metavar="OUT", help="write the plan sampled every 5 ms")
    p.add_argument("--plot", metavar="OUT.png", help="plot the states and the force")
    return p


def _setup(args):
    from cartpend_sim.model.params import PlantParams, load_params_files
    from cartpend_bringup.presets import files_of, preset_files

    paths = preset_files(args.preset or "lab")            # an overlay preset after its base
    if args.params_file:
        paths += files_of(args.params_file)
    flat = load_params_files(paths, ["simulator"])
    plant = PlantParams.from_ros_params(flat)
    force_limit = flat.get("force_limit")
    if isinstance(force_limit, bool) or not isinstance(force_limit, (int, float)) or \
            not (math.isfinite(force_limit) and force_limit > 0):
        raise UsageError(f"force_limit must be a finite number > 0 N in the parameters, got {force_limit!r}")
    rail = flat.get("rail_length")
    if rail is not None and (isinstance(rail, bool) or not isinstance(rail, (int, float))
                             or not (math.isfinite(rail) and rail >= 0)):
        raise UsageError(f"rail_length must be a finite number >= 0 m, got {rail!r}")
    return plant, float(force_limit), (float(rail) if rail else None)


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        from cartpend_sim.model.params import ParameterError
    except ImportError as exc:  # pragma: no cover
        print(f"cartpend plan: error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.intervals < 8:
            raise UsageError(f"--intervals must be an integer >= 8, got {args.intervals}")
        if args.rollouts < 0:
            raise UsageError(f"--rollouts must be >= 0, got {args.rollouts}")
        if args.cart_end in ("free", "centre"):
            cart_final = None if args.cart_end == "free" else 0.0
        else:
            try:
                cart_final = float(args.cart_end)
            except ValueError:
                raise UsageError(f"--cart-end must be free, centre or a number (m), got "
                                 f"{args.cart_end!r}") from None
        x0 = np.zeros(6) if args.x0 is None else np.array(args.x0, dtype=float)
        if not np.all(np.isfinite(x0)):
            raise UsageError("--x0 must be six finite numbers")
        plant, force_limit, rail = _setup(args)
        from cartpend_control.planning.mintime import MinTimePlanner, upright_ends
        from cartpend_control.planning.plan import TrajectoryOptimizationError
        planner = MinTimePlanner(plant, force_limit=force_limit, intervals=args.intervals,
                                 effort_weight=args.effort_weight)
        ends = upright_ends(x0, elbow_turns=not args.no_elbow_turns)
        try:
            sol = planner.solve(x0, rail_length=rail, force_fraction=args.force_fraction,
                                rail_margin=args.rail_margin, cart_final=cart_final, ends=ends,
                                guesses=("straight", "swing-", "swing+"), rollouts=args.rollouts,
                                rollout_samples=1024, seed=1, max_time=args.max_time)
        except TrajectoryOptimizationError as exc:
            print(f"cartpend plan: no plan: {exc}", file=sys.stderr)
            return 1
    except (UsageError, ParameterError, ValueError, OSError) as exc:
        print(f"cartpend plan: error: {exc}", file=sys.stderr)
        return 2
    rep = sol.settings["report"]
    print(f"minimum-time swing-up: T = {sol.duration:.4f} s")
    print(f"  from x0 = {np.round(x0, 4).tolist()} to q2 = {rep['end'][0]:+.4f} rad, "
          f"q3 = {rep['end'][1]:+.4f} rad, cart at {sol.x[-1, 0]:+.4f} m, at rest")
    print(f"  force bound {rep['force_bound']:g} N (margin {rep['force_margin']:g} N of "
          f"force_limit {force_limit:g} N); peak {rep['peak_force']:.2f} N")
    if rep["rail_bound"] is None:
        print("  no rail")
    else:
        print(f"  rail bound +-{rep['rail_bound']:g} m (margin {rep['rail_margin']:g} m of "
              f"+-{rail / 2:g} m); peak |q1| {rep['peak_cart']:.3f} m")
    print(f"  {sol.intervals} intervals, solve {rep['solve_time']:.2f} s, tries:")
    for t in rep["tried"]:
        print(f"    {t}")
    ts = np.arange(0.0, sol.duration + 1e-12, 0.005)
    if ts[-1] < sol.duration:
        ts = np.r_[ts, sol.duration]
    xs, us = sol.state(ts), sol.force(ts)
    if args.csv:
        data = np.column_stack([ts, xs, us])
        np.savetxt(args.csv, data, delimiter=",", header="t,q1,q2,q3,q1d,q2d,q3d,u", comments="",
                   fmt="%.9g")
        print(f"wrote {args.csv}")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axs = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
        axs[0].plot(ts, xs[:, 0])
        axs[0].set_ylabel("q1 (m)")
        axs[1].plot(ts, xs[:, 1], label="q2")
        axs[1].plot(ts, xs[:, 2], label="q3")
        axs[1].set_ylabel("angles (rad)")
        axs[1].legend(fontsize=8)
        axs[2].plot(ts, xs[:, 3], label="q1'")
        axs[2].plot(ts, xs[:, 4], label="q2'")
        axs[2].plot(ts, xs[:, 5], label="q3'")
        axs[2].set_ylabel("rates")
        axs[2].legend(fontsize=8)
        axs[3].plot(ts, us)
        axs[3].axhline(rep["force_bound"], color="C3", lw=0.8, ls="--")
        axs[3].axhline(-rep["force_bound"], color="C3", lw=0.8, ls="--")
        axs[3].set_ylabel("force (N)")
        axs[3].set_xlabel("t (s)")
        axs[0].set_title(f"minimum-time swing-up, T = {sol.duration:.3f} s")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
        plt.close(fig)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
