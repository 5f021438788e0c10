"""Load a run (a rosbag2 bag of the cartpend topics, or a CSV of states) and plot it.

``cartpend plot BAG|CSV -o OUT.png`` draws the six states against time (as the handout's figures do), the
force on the cart (commanded and applied), the mechanical energy, the controller phase and the three
phase portraits.  The energy is computed from the model when the plant is known (``--preset`` or
``--params-file``), else taken from the simulator's status messages when the bag has them.

CSV input: a header line, then one row per sample; the columns ``t,q1,q2,q3,q1d,q2d,q3d`` are required
(the form ``cartpend simulate --csv`` and ``cartpend echo joint_states --csv`` write), a force column
named ``effort``, ``force`` or ``f`` is optional.  Units: s, m, rad, m/s, rad/s, N.
"""
from __future__ import annotations

import argparse
import csv
import math
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

from cartpend_sim.model.angles import wrap_angle

STATE_LABELS = ("q1 cart [m]", "q2 shoulder [rad]", "q3 elbow [rad]",
                "q1' [m/s]", "q2' [rad/s]", "q3' [rad/s]")
JOINT_NAMES = ("cart_slider", "shoulder", "elbow")


@dataclass
class Run:
    """A recorded or simulated run, times in s relative to the first state (``t0`` absolute).

    Attributes
    ----------
    t : (n,) s                 times of the states
    x : (n, 6)                 states [q1 q2 q3 q1' q2' q3'] (m, rad, m/s, rad/s)
    effort : (n,) N            force applied to the cart (joint_states effort[0]); NaN if unknown
    cmd_t, cmd_force           force_command times (s) and forces (N)
    status_t, phase, controller  controller/status times, phases and controller names
    energy_t, energy           simulator/status times and energies (J)
    rtf                        simulator/status real-time factors (sim s per wall s)
    tip_t, tip                 tip_position times and positions (m, world frame)
    counts : dict              messages per topic (bags)
    t0 : float                 absolute time (s) of the first state
    source : str               path it came from
    """

    t: np.ndarray
    x: np.ndarray
    effort: np.ndarray
    cmd_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_force: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phase: list = field(default_factory=list)
    controller: list = field(default_factory=list)
    energy_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    energy: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rtf: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tip_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tip: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    counts: dict = field(default_factory=dict)
    t0: float = 0.0
    source: str = ""

    def crop(self, start: float, end: float = math.inf) -> "Run":
        """The part of the run with start <= t <= end (s), times shifted so that it starts at 0."""
        def sel(tt):
            return (tt >= start) & (tt <= end)

        s, c, st = sel(self.t), sel(self.cmd_t), sel(self.status_t)
        e, tp = sel(self.energy_t), sel(self.tip_t)
        return Run(t=self.t[s] - start, x=self.x[s], effort=self.effort[s],
                   cmd_t=self.cmd_t[c] - start, cmd_force=self.cmd_force[c],
                   status_t=self.status_t[st] - start,
                   phase=[p for p, k in zip(self.phase, st) if k],
                   controller=[p for p, k in zip(self.controller, st) if k],
                   energy_t=self.energy_t[e] - start, energy=self.energy[e],
                   rtf=self.rtf[e] if len(self.rtf) == len(self.energy_t) else self.rtf,
                   tip_t=self.tip_t[tp] - start, tip=self.tip[tp], counts=dict(self.counts),
                   t0=self.t0 + start, source=self.source)


def _stamp(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def is_bag(path) -> bool:
    path = pathlib.Path(path)
    return (path.is_dir() and (path / "metadata.yaml").exists()) or path.suffix in (".mcap", ".db3")


def load_bag(path) -> Run:
    """Read a bag written by ``cartpend record`` / ``ros2 bag record`` (rosbags, our type store)."""
    from cartpend_bringup.bags import read_bag

    rows, effort = [], []
    cmd, status, energy, tip = [], [], [], []
    counts: dict[str, int] = {}
    for topic, _stamp_ns, msg in read_bag(path):
        counts[topic] = counts.get(topic, 0) + 1
        name = topic.rsplit("/", 1)[-1]
        if topic.endswith("/joint_states"):
            names = list(msg.name)
            try:
                idx = [names.index(j) for j in JOINT_NAMES]
            except ValueError:
                continue
            pos, vel = np.asarray(msg.position), np.asarray(msg.velocity)
            if len(pos) != len(names) or len(vel) != len(names):
                continue
            rows.append([_stamp(msg.header), *pos[idx], *vel[idx]])
            eff = np.asarray(msg.effort)
            effort.append(float(eff[idx[0]]) if len(eff) > idx[0] else math.nan)
        elif topic.endswith("/force_command"):
            cmd.append((_stamp(msg.header), float(msg.force)))
        elif topic.endswith("controller/status"):
            status.append((_stamp(msg.header), msg.phase, msg.controller))
        elif topic.endswith("simulator/status"):
            energy.append((_stamp(msg.header), float(msg.energy), float(msg.real_time_factor)))
        elif name == "tip_position":
            tip.append((_stamp(msg.header), msg.point.x, msg.point.y))
    if not rows:
        raise ValueError(f"{path}: the bag has no joint_states messages with the joints {', '.join(JOINT_NAMES)}")
    data = np.array(rows)
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    t0 = float(data[0, 0])
    run = Run(t=data[:, 0] - t0, x=data[:, 1:7], effort=np.asarray(effort)[order], counts=counts, t0=t0,
              source=str(path))
    if cmd:
        c = np.array(sorted(cmd))
        run.cmd_t, run.cmd_force = c[:, 0] - t0, c[:, 1]
    if status:
        status.sort(key=lambda s: s[0])
        run.status_t = np.array([s[0] for s in status]) - t0
        run.phase = [s[1] for s in status]
        run.controller = [s[2] for s in status]
    if energy:
        e = np.array(sorted(energy))
        run.energy_t, run.energy, run.rtf = e[:, 0] - t0, e[:, 1], e[:, 2]
    if tip:
        tp = np.array(sorted(tip))
        run.tip_t, run.tip = tp[:, 0] - t0, tp[:, 1:3]
    return run


def load_csv(path) -> Run:
    """Read a CSV of states (see the module docstring for the columns)."""
    path = pathlib.Path(path)
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader)]
            body = [row for row in reader if row and not row[0].startswith("#")]
    except StopIteration:
        raise ValueError(f"{path}: empty CSV file") from None
    need = ["t", "q1", "q2", "q3", "q1d", "q2d", "q3d"]
    missing = [c for c in need if c not in header]
    if missing:
        raise ValueError(f"{path}: CSV needs the columns {','.join(need)}; missing {','.join(missing)} "
                         f"(header is {','.join(header)})")
    try:
        values = np.array([[float(v) for v in row] for row in body], dtype=float)
    except ValueError as exc:
        raise ValueError(f"{path}: every CSV cell must be a number: {exc}") from None
    if values.ndim != 2 or values.shape[0] == 0:
        raise ValueError(f"{path}: no data rows")
    col = {h: i for i, h in enumerate(header)}
    t = values[:, col["t"]]
    x = values[:, [col[c] for c in need[1:]]]
    fcol = next((c for c in ("effort", "force", "f") if c in col), None)
    effort = values[:, col[fcol]] if fcol else np.full(len(t), math.nan)
    return Run(t=t - t[0], x=x, effort=effort, t0=float(t[0]), source=str(path))


def load_run(path) -> Run:
    """A :class:`Run` from a bag directory / .mcap file or a .csv file."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"{path} does not exist")
    if is_bag(path):
        return load_bag(path)
    if path.suffix.lower() == ".csv":
        return load_csv(path)
    if path.is_dir() and path.name.endswith(".partial"):
        raise ValueError(f"{path} is a recording that was interrupted (killed): make a complete bag of it with "
                         f"'cartpend record --recover {path}' and plot that")
    raise ValueError(f"{path} is neither a bag (a directory with metadata.yaml, or .mcap) nor a .csv file")


def model_energy(plant, x) -> np.ndarray:
    """Total mechanical energy (J) of the states x (n, 6) from the plant model."""
    from cartpend_sim.model.dynamics import total_energy

    return np.asarray(total_energy(plant, np.asarray(x, dtype=float)))


def plant_from_args(preset: str | None, params_file: str | None):
    """The PlantParams of ``--preset`` / ``--params-file`` (None if neither is given)."""
    if preset is None and params_file is None:
        return None
    from cartpend_bringup import presets
    from cartpend_sim.model.params import PlantParams, load_params_files

    files = presets.files_of(params_file) if params_file is not None else presets.preset_files(preset)
    return PlantParams.from_ros_params(load_params_files(files))     # an overlay after its base


def plot_run(run: Run, out, plant=None, title: str | None = None) -> pathlib.Path:
    """Write the figure of a run to ``out`` (PNG): states, force, energy, phase, phase portraits."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(4, 3, figsize=(14, 13), constrained_layout=True)
    fig.suptitle(title or f"cartpend run: {pathlib.Path(run.source).name}")
    for i in range(6):
        ax = axes[i // 3, i % 3]
        ax.plot(run.t, run.x[:, i], lw=1.0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(STATE_LABELS[i])
        ax.grid(True, alpha=0.3)
    if np.nanmax(np.abs(run.x[:, 1])) > 2.0:
        axes[0, 1].axhline(np.pi, color="0.5", ls="--", lw=0.8)
        axes[0, 1].axhline(-np.pi, color="0.5", ls="--", lw=0.8)

    ax = axes[2, 0]
    if len(run.cmd_t):
        ax.step(run.cmd_t, run.cmd_force, where="post", lw=0.8, label="commanded (force_command)")
    if np.any(np.isfinite(run.effort)):
        ax.plot(run.t, run.effort, lw=0.8, label="applied (joint_states effort[0])")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force on the cart [N]")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)

    ax = axes[2, 1]
    if plant is not None:
        ax.plot(run.t, model_energy(plant, run.x), lw=1.0, label="model E = T + V")
        e_up = float(model_energy(plant, np.array([[0.0, np.pi, 0.0, 0.0, 0.0, 0.0]]))[0])
        ax.axhline(e_up, color="0.5", ls="--", lw=0.8, label="upright at rest")
        ax.legend(fontsize=8)
    elif len(run.energy_t):
        ax.plot(run.energy_t, run.energy, lw=1.0, label="simulator/status energy")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "energy: give --preset or --params-file", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [J]")
    ax.grid(True, alpha=0.3)

    ax = axes[2, 2]
    if run.phase:
        names = list(dict.fromkeys(run.phase))
        ax.step(run.status_t, [names.index(p) for p in run.phase], where="post")
        ax.set_yticks(range(len(names)), names)
        ax.set_ylabel("controller phase")
    else:
        ax.plot(run.t, np.degrees(np.abs(wrap_angle(run.x[:, 1] - np.pi))), lw=0.8, label="|q2 - pi|")
        ax.plot(run.t, np.degrees(np.abs(wrap_angle(run.x[:, 2]))), lw=0.8, label="|q3|")
        ax.set_ylabel("distance from upright [deg]")
        ax.legend(fontsize=8)
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)

    for j in range(3):
        ax = axes[3, j]
        ax.plot(run.x[:, j], run.x[:, j + 3], lw=0.7)
        ax.plot(run.x[:1, j], run.x[:1, j + 3], "o", ms=4, label="start")
        ax.plot(run.x[-1:, j], run.x[-1:, j + 3], "s", ms=4, label="end")
        ax.set_xlabel(STATE_LABELS[j])
        ax.set_ylabel(STATE_LABELS[j + 3])
        ax.set_title(f"phase portrait of q{j + 1}", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cartpend plot",
        description="Plot a run (bag or CSV): the six states, force, energy, phase and phase portraits.")
    p.add_argument("input", metavar="BAG|CSV", help="bag directory (or .mcap) or CSV file")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="image to write")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", metavar="NAME", help="plant preset, for the energy (e.g. lab)")
    src.add_argument("--params-file", metavar="FILE", help="ROS parameter file with plant.*, for the energy")
    p.add_argument("--title", help="figure title")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        plant = plant_from_args(args.preset, args.params_file)
        run = load_run(args.input)
    except (ValueError, OSError) as exc:
        print(f"cartpend plot: error: {exc}", file=sys.stderr)
        return 1
    out = plot_run(run, args.output, plant=plant, title=args.title)
    print(f"cartpend plot: {len(run.t)} states over {run.t[-1]:.3f} s -> {out}")
    return 0
