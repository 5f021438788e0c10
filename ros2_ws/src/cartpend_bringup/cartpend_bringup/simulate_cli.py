"""``cartpend simulate``: offline simulation of the plant, without ROS.

    cartpend simulate [--params-file FILE] [--preset NAME] [--x0 Q1 Q2 Q3 Q1D Q2D Q3D]
                      [--t-final T] [--dt-out DT] [--force SPEC] [--controller NAME]
                      [--method NAME] [--rtol R] [--atol A] [--dt H] [--csv OUT] [--plot OUT.png]

The plant and the simulator settings come from a preset and/or a ROS 2
parameter file (``/**`` and ``simulator`` sections; ``controller`` section
for the controller; an overlay preset after its base), checked by the same
schema as the nodes (docs/parameters.md): ``plant.*``, ``initial_state``
(six numbers), ``rail_length`` (m, end stops at +-rail_length/2),
``force_limit`` (N) and, with ``--controller``, ``control_rate`` (Hz).  Invalid input prints one line
``cartpend simulate: error: ...`` on stderr and exits with status 2.

The work is bounded: at most ``--max-rows`` output rows and ``--max-steps`` integration steps.  A run
that needs more (estimated before it starts from the step bound of the method: rk4's --dt, the default's
step cap, the control period, and for the explicit methods the fastest mode of the plant) is refused
with a line naming the limit; an adaptive open-loop run is also stopped after
``EVALUATIONS_PER_STEP * --max-steps`` right-hand-side evaluations.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np

PROG = "cartpend simulate"
HANDOUT_X0 = (0.0, 0.0, math.pi / 4, 0.0, 0.0, 0.0)
DEFAULT_CONTROL_RATE = 200.0  # Hz, when the parameters give no control_rate
DEFAULT_MAX_ROWS = 2_000_000     # output rows (2e6 x 7 float64 = 112 MB; a CSV of about 0.4 GB)
LIBRARY_MAX_ROWS = 20_000_000    # simulate()'s own bound on output samples
DEFAULT_MAX_STEPS = 2_000_000    # integration steps (rk4 at 1 ms: 2000 s of simulated time)
EVALUATIONS_PER_STEP = 16        # right-hand-side evaluations per adaptive step allowed (DOP853: 12-15)
#: rk4 steps must satisfy dt * |lambda|max <= RK4_STEP_BOUND (|lambda|max: fastest mode of the plant at
#: the hanging and upright equilibria); rk4 is stable up to about 2.8 but inaccurate long before
RK4_STEP_BOUND = 1.0
#: explicit adaptive methods cannot take steps longer than about this / |lambda|max (their stability limit)
EXPLICIT_STABILITY = 6.0
X0_BOUND = 1e3                   # |q1| m, |q2|, |q3| rad, |q1'| m/s, |q2'|, |q3'| rad/s


class UsageError(Exception):
    """Invalid command-line input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block, no SystemExit
        raise UsageError(message)


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _state_float(text: str) -> float:
    v = _finite_float(text)
    if not abs(v) <= X0_BOUND:
        raise argparse.ArgumentTypeError(f"expected a number in [-{X0_BOUND:g}, {X0_BOUND:g}], got {text!r}")
    return v


def _unit_interval(text: str) -> float:
    v = _positive_float(text)
    if not v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return v


def _tolerance(text: str) -> float:
    v = _positive_float(text)
    if not v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1] (state units), got {text!r}")
    return v


def _count(limit: int):
    def parse(text: str) -> int:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not (math.isfinite(v) and v == int(v) and 1 <= v <= limit):
            raise argparse.ArgumentTypeError(f"expected a whole number in [1, {limit:g}], got {text!r}")
        return int(v)
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cartpend simulate`` (every flag with its unit)."""
    from cartpend_sim.integrate.signals import FORCE_SPEC_HELP
    from cartpend_sim.integrate.simulate import DEFAULT_RK4_STEP, METHODS

    parser = _Parser(
        prog=PROG,
        description=(
            "Simulate the cart with a double pendulum offline (no ROS) and write the six states "
            "[q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s] as CSV and/or a plot. Without --csv a "
            "short summary is printed. Defaults: the handout preset, x0 = [0, 0, pi/4, 0, 0, 0], "
            "10 s, samples every 0.01 s, no force, and the accurate default integrator (DOP853 at "
            "rtol = atol = 1e-10 with a step cap: 1e-6 in positions and 1e-5 in velocities over the "
            "handout's 10 s runs, with a margin of more than 1e4)."),
        epilog=(
            "Parameter files are ROS 2 parameter YAML (a '/**:' or 'simulator:' section with "
            "'ros__parameters:'); they set plant.* (see docs/model.md), initial_state, rail_length (m, end "
            "stops at +-rail_length/2), force_limit (N, clips every force) and control_rate (Hz, with "
            "--controller; 'controller' section too). More accuracy for chaotic motion: --rtol 1e-12 "
            "--atol 1e-12 (errors 10-70x smaller for 1.5-2x the evaluations of the default); a quick look: "
            "--method RK45 "
            "(scipy's rtol 1e-3, atol 1e-6, the handout's ode45) or --method rk4 --dt 1e-3."),
    )
    parser.add_argument("--params-file", metavar="FILE",
                        help="ROS 2 parameter YAML file (plant.* and simulator settings); applied after --preset")
    parser.add_argument("--preset", metavar="NAME",
                        help="preset configuration (handout, handout_heavy, lab, ...; 'cartpend presets' lists "
                             "them); default: handout when no --params-file is given")
    parser.add_argument("--x0", nargs=6, type=_state_float, metavar=("Q1", "Q2", "Q3", "Q1D", "Q2D", "Q3D"),
                        help="initial state: cart position m, shoulder angle rad (from hanging down), elbow angle "
                             "rad (relative to arm 1), and their rates m/s, rad/s, rad/s; default: the parameters' "
                             "initial_state, else the handout's 0 0 0.7853981633974483 0 0 0; each within "
                             f"+-{X0_BOUND:g}")
    parser.add_argument("--t-final", type=_positive_float, default=10.0, metavar="T",
                        help="end time, s (default 10)")
    parser.add_argument("--dt-out", type=_positive_float, default=0.01, metavar="DT",
                        help="output sample spacing, s, at most T: one CSV row at every multiple of DT from 0 to T "
                             "(default 0.01)")
    parser.add_argument("--force", metavar="SPEC",
                        help="open-loop force on the cart, N: " + FORCE_SPEC_HELP)
    parser.add_argument("--controller", metavar="NAME",
                        help="closed loop with this controller of cartpend_control (pid_cart, lqr_hanging, "
                             "lqr_upright, energy_swingup, ...), sampled at the parameters' control_rate (Hz, "
                             f"default {DEFAULT_CONTROL_RATE:g}) under zero-order hold; not with --force")
    parser.add_argument("--method", metavar="NAME",
                        help=f"integrator: {', '.join(METHODS)} (case-insensitive; scipy solve_ivp names take "
                             "--rtol/--atol, default scipy's 1e-3/1e-6; rk4 takes --dt); default: the accurate "
                             "DOP853 setting described above")
    parser.add_argument("--rtol", type=_unit_interval, metavar="R",
                        help="relative tolerance of an adaptive method, in (0, 1) (without --method: replaces the "
                             "default's 1e-10; one of --rtol/--atol alone sets both)")
    parser.add_argument("--atol", type=_tolerance, metavar="A",
                        help="absolute tolerance of an adaptive method, in state units (m, rad, m/s, rad/s), "
                             "in (0, 1]")
    parser.add_argument("--dt", type=_positive_float, metavar="H",
                        help=f"step of the fixed-step rk4 method, s (default {DEFAULT_RK4_STEP:g}), at most T and "
                             f"{RK4_STEP_BOUND:g}/|lambda|max of the plant (its fastest mode: 0.017 s for the "
                             "handout); --dt without --method selects rk4")
    parser.add_argument("--csv", metavar="OUT",
                        help="write the samples to OUT ('-' for stdout) with the header t,q1,q2,q3,q1d,q2d,q3d "
                             "(s, m, rad, rad, m/s, rad/s, rad/s), full precision")
    parser.add_argument("--plot", metavar="OUT.png",
                        help="write a figure of the six states versus time (and the force, if non-zero) to OUT.png")
    parser.add_argument("--max-rows", type=_count(LIBRARY_MAX_ROWS), default=DEFAULT_MAX_ROWS, metavar="N",
                        help=f"refuse runs with more than N output rows, floor(T/DT)+1 (default {DEFAULT_MAX_ROWS:g}, "
                             f"at most {LIBRARY_MAX_ROWS:g})")
    parser.add_argument("--max-steps", type=_count(1e12), default=DEFAULT_MAX_STEPS, metavar="N",
                        help=f"refuse runs that need more than N integration steps (default {DEFAULT_MAX_STEPS:g}); "
                             f"an adaptive open-loop run stops after {EVALUATIONS_PER_STEP} N right-hand-side "
                             "evaluations")
    return parser


class _EvaluationBudget:
    """The open-loop force (or 0 N) as simulate() evaluates it once per right-hand-side evaluation,
    counting the evaluations and stopping the run past ``limit`` (the exception is re-raised after
    simulate() returns in case a solver swallowed it)."""

    def __init__(self, inner, limit: int, t_final: float):
        self.inner, self.limit, self.t_final = inner, int(limit), t_final
        self.count = 0
        self.error: Optional[UsageError] = None
        self.discontinuities = tuple(getattr(inner, "discontinuities", ()))

    def __call__(self, t):
        self.count += 1
        if self.count > self.limit:
            if self.error is None:
                self.error = UsageError(
                    f"stopped after {self.limit} right-hand-side evaluations ({EVALUATIONS_PER_STEP} x --max-steps, "
                    "and one per output row) "
                    f"at t = {float(t):.6g} s of {self.t_final:g} s; shorten --t-final or raise --max-steps")
            raise self.error
        return 0.0 if self.inner is None else self.inner(t)


def _fastest_mode(plant) -> float:
    """|lambda|max (1/s) of the plant linearised at the hanging and the upright equilibria (no rail)."""
    from cartpend_sim.model.linearize import linearize

    rate = 0.0
    for x in (np.zeros(6), np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])):
        A = linearize(plant, x, 0.0)[0]
        rate = max(rate, float(np.max(np.abs(np.linalg.eigvals(A)))))
    return rate


def _check_work(args, plant, control_period: Optional[float]) -> None:
    """Refuse, before integrating, a run beyond --max-rows or (by a lower bound on its steps) --max-steps."""
    from cartpend_sim.integrate.simulate import DEFAULT_METHOD, DEFAULT_RK4_STEP, damping_step_cap, method_name

    T, DT = args.t_final, args.dt_out
    if DT > T:
        raise UsageError(f"--dt-out {DT:g} s is longer than --t-final {T:g} s")
    rows = math.floor(T / DT + 1e-9) + 1
    if rows > args.max_rows:
        raise UsageError(f"--t-final {T:g} s / --dt-out {DT:g} s gives {rows:.4g} output rows, more than "
                         f"--max-rows {args.max_rows}; use a larger --dt-out or raise --max-rows")
    name = method_name(args.method)
    if name is None and args.dt is not None and args.rtol is None and args.atol is None:
        name = "rk4"
    fastest = _fastest_mode(plant)
    bounds = []                             # (largest step, s, what bounds it)
    if name == "rk4":
        dt = DEFAULT_RK4_STEP if args.dt is None else args.dt
        if dt > T:
            raise UsageError(f"--dt {dt:g} s is longer than --t-final {T:g} s")
        if fastest > 0 and dt * fastest > RK4_STEP_BOUND:
            raise UsageError(f"--dt {dt:g} s is too long for rk4 on this plant: its fastest mode is "
                             f"{fastest:.4g} 1/s, so --dt must be at most {RK4_STEP_BOUND / fastest:.3g} s")
        bounds.append((dt, f"rk4 steps of --dt {dt:g} s"))
    else:
        if name is None:
            cap = damping_step_cap(plant)
            if math.isfinite(cap):
                bounds.append((cap, f"{DEFAULT_METHOD} with steps of at most {cap:.3g} s"))
        if (name or DEFAULT_METHOD) in ("RK45", "RK23", "DOP853") and fastest > 0:
            bounds.append((EXPLICIT_STABILITY / fastest, f"{name or DEFAULT_METHOD}, stable for steps up to about "
                                                          f"{EXPLICIT_STABILITY / fastest:.3g} s on this plant"))
    if control_period is not None:
        bounds.append((control_period, f"one step at least per control period of {control_period:g} s"))
    if bounds:
        h, why = min(bounds)
        steps = T / h
        if steps > args.max_steps:
            raise UsageError(f"--t-final {T:g} s needs at least {steps:.3g} integration steps ({why}), more "
                             f"than --max-steps {args.max_steps}; shorten --t-final or raise --max-steps")



# ---------------------------------------------------------------------------

def _load_params(args) -> tuple[dict[str, Any], dict[str, Any], str]:
    """Flat parameters for the simulator and for the controller (``/**`` and the node's own section, an
    overlay preset after its base), and a description of the source."""
    from cartpend_bringup.presets import files_of, preset_files
    from cartpend_sim.model.params import load_params_files

    sources = []
    if args.preset is not None:
        sources.append(("preset", args.preset))
    if args.params_file is not None:
        sources.append(("file", args.params_file))
    if not sources:
        sources.append(("preset", "handout"))
    files, names = [], []
    for kind, value in sources:
        if kind == "preset":
            files += preset_files(value)  # ValueError listing the valid names
            names.append(f"preset {value}")
        else:
            files += files_of(value)
            names.append(str(value))
    for path in files:
        try:
            open(path, "rb").read().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise UsageError(f"{path} is not a YAML parameter file: it is not UTF-8 text "
                             f"(byte {exc.start} is 0x{exc.object[exc.start]:02x})") from None
        except OSError:
            pass                     # the loader names the file and the reason
    sim = load_params_files(files, ["simulator"])
    ctl = load_params_files(files, ["controller"]) if args.controller is not None else {}
    return sim, ctl, " + ".join(names)


def _checked(flat: dict, key: str, entries) -> Any:
    """``flat[key]`` checked by its schema entry (the nodes' own check), or None if absent."""
    return entries[key].check(key, flat[key]) if key in flat else None


def _sim_settings(sim: dict) -> None:
    """The simulator's settings in ``sim``, checked together as the simulator node checks them."""
    from cartpend_sim.sim_core import SIM_PARAMS, SimConfig

    SimConfig(**{k: v for k, v in sim.items() if k in SIM_PARAMS})


def _make_controller(name: str, flat: dict, plant, *, dt: float, force_limit: float, rail_length):
    """``cartpend_control.registry.make_controller``, imported lazily (the library is optional here)."""
    prefix = f"controller {name} is not available: "
    try:
        from cartpend_control.registry import make_controller
    except Exception as exc:
        raise UsageError(f"{prefix}{type(exc).__name__}: {exc}") from None
    try:
        return make_controller(name, flat, plant, dt=dt, force_limit=force_limit, rail_length=rail_length)
    except ImportError as exc:  # the registry's ControllerUnavailableError
        reason = str(exc)
        for known in (f"controller {name!r} is not available: ", prefix):
            reason = reason[len(known):] if reason.startswith(known) else reason
        raise UsageError(prefix + reason) from None


def run(args) -> int:
    from cartpend_sim.integrate.signals import parse_force_spec
    from cartpend_sim.integrate.simulate import method_name, simulate
    from cartpend_sim.integrate.stepper import EndStops
    from cartpend_sim.model import dynamics as dyn
    from cartpend_sim.model.params import PlantParams

    from cartpend_sim.sim_core import SIM_PARAMS

    sim, ctl, source = _load_params(args)
    plant = PlantParams.from_ros_params(sim)
    _sim_settings(sim)
    x0 = np.array(args.x0, dtype=float) if args.x0 is not None else _checked(sim, "initial_state", SIM_PARAMS)
    if x0 is None:
        x0 = np.array(HANDOUT_X0)
    rail = _checked(sim, "rail_length", SIM_PARAMS)
    end_stops = EndStops.for_plant(plant, rail) if rail is not None else None
    force = parse_force_spec(args.force) if args.force is not None else None
    if force is not None and args.controller is not None:
        raise UsageError("--force and --controller exclude each other (open or closed loop)")

    controller = control_period = None
    force_limit = _checked(sim, "force_limit", SIM_PARAMS)
    if args.controller is not None:
        try:
            from cartpend_control.controller_config import NODE_PARAMS
        except Exception as exc:
            raise UsageError(f"controller {args.controller} is not available: {type(exc).__name__}: {exc}") from None
        rate = _checked(ctl, "control_rate", NODE_PARAMS)
        control_period = 1.0 / (rate if rate is not None else DEFAULT_CONTROL_RATE)
        limit_c = _checked(ctl, "force_limit", NODE_PARAMS)
        if limit_c is not None:
            force_limit = limit_c if force_limit is None else min(force_limit, limit_c)
        if force_limit is None:
            raise UsageError("--controller needs force_limit (N) in the parameters (preset or --params-file)")
        controller = _make_controller(args.controller, ctl, PlantParams.from_ros_params(ctl),
                                      dt=control_period, force_limit=force_limit, rail_length=rail)

    _check_work(args, plant, control_period)
    budget = None
    if controller is None:
        name = method_name(args.method)
        if name != "rk4" and not (name is None and args.dt is not None):
            # adaptive open loop: count the right-hand-side evaluations (0 N is the same right-hand side)
            # (simulate() also evaluates it once at every output row, for the force column)
            rows = math.floor(args.t_final / args.dt_out + 1e-9) + 1
            budget = force = _EvaluationBudget(force, EVALUATIONS_PER_STEP * args.max_steps + rows, args.t_final)
    wall = time.perf_counter()
    try:
        traj = simulate(plant, x0, args.t_final, dt_out=args.dt_out, force=force, controller=controller,
                        control_period=control_period, force_limit=force_limit, method=args.method,
                        rtol=args.rtol, atol=args.atol, dt=args.dt, end_stops=end_stops)
    except Exception:
        if budget is not None and budget.error is not None:
            raise budget.error from None
        raise
    if budget is not None and budget.error is not None:
        raise budget.error
    wall = time.perf_counter() - wall

    if args.csv is not None:
        if args.csv == "-":
            traj.to_csv(sys.stdout)
        else:
            traj.to_csv(args.csv)
    if args.plot is not None:
        plot_trajectory(traj, args.plot, title=f"cartpend simulate: {source}")
    if args.csv is None:
        e0, e1 = dyn.total_energy(plant, traj.x[0]), dyn.total_energy(plant, traj.x[-1])
        xf = traj.x[-1]
        loop = ("closed loop, " + args.controller + f" at {1.0 / control_period:g} Hz") if controller else \
            ("open loop, force " + args.force if args.force is not None else "no force")
        print(f"{PROG}: {source}; t = 0 .. {traj.t[-1]:g} s, {traj.t.size} samples; {loop}")
        print(f"final state at t = {traj.t[-1]:g} s: q1 = {xf[0]:.9g} m, q2 = {xf[1]:.9g} rad, q3 = {xf[2]:.9g} rad, "
              f"q1' = {xf[3]:.9g} m/s, q2' = {xf[4]:.9g} rad/s, q3' = {xf[5]:.9g} rad/s")
        print(f"energy: {float(e0):.9g} J at t = 0, {float(e1):.9g} J at t = {traj.t[-1]:g} s")
        if traj.contact is not None:
            hits = ", ".join(f"{t:.4g}" for t in traj.contact_onsets[:5])
            more = " ..." if len(traj.contact_onsets) > 5 else ""
            print(f"end stops at +-{end_stops.half_length:g} m: "
                  + (f"contact onsets at t = {hits}{more} s" if hits else "no contact"))
        print(f"method: {traj.describe_method()}; {traj.nfev} right-hand-side evaluations; wall time {wall:.3g} s")
    return 0


def plot_trajectory(traj, path: str, title: str = "") -> None:
    """Figure of the six states versus time (3 x 2: positions left, velocities right; angles in degrees),
    plus the force on the cart when it is not zero, written to ``path`` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    show_force = bool(np.any(traj.force != 0.0))
    rows = 4 if show_force else 3
    fig = plt.figure(figsize=(10, 2.6 * rows))
    grid = fig.add_gridspec(rows, 2)
    deg = 180.0 / math.pi
    labels = [("q1 (cart) [m]", 1.0), ("q2 (shoulder) [deg]", deg), ("q3 (elbow) [deg]", deg),
              ("q1' [m/s]", 1.0), ("q2' [deg/s]", deg), ("q3' [deg/s]", deg)]
    for i, (label, scale) in enumerate(labels):
        ax = fig.add_subplot(grid[i % 3, i // 3])
        ax.plot(traj.t, traj.x[:, i] * scale, lw=1.2)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.4)
        if i % 3 == 2 and not show_force:
            ax.set_xlabel("t [s]")
    if show_force:
        ax = fig.add_subplot(grid[3, :])
        ax.plot(traj.t, traj.force, lw=1.2, color="tab:red")
        ax.set_ylabel("force f_x [N]")
        ax.set_xlabel("t [s]")
        ax.grid(True, alpha=0.4)
    fig.suptitle(f"{title}\n{traj.describe_method()}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``cartpend simulate``; returns the exit status (0 ok, 1 simulation failed, 2 bad input)."""
    from cartpend_sim.integrate.simulate import IntegrationError
    from cartpend_sim.integrate.stepper import NonFiniteStateError
    from cartpend_sim.model.params import ParameterError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        return run(args)
    except (UsageError, ParameterError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (NonFiniteStateError, IntegrationError) as exc:
        print(f"{PROG}: simulation failed: {_one_line(exc)}", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
