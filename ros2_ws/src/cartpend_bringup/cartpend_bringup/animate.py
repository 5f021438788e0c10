"""``cartpend animate BAG|CSV -o OUT.gif``: an animated GIF of the cart and the double pendulum.

Draws the rail, the cart, arm 1 (C to A), arm 2 (A to B) and the bob B, sampled at ``--fps`` frames per
second of run time.  The arm lengths come from ``--preset`` / ``--params-file`` when given, else they are
fitted to the bag's ``tip_position`` messages (the tip relation is linear in L1 and L2), else the ``lab``
preset's.  The rail is drawn with ``--rail-length`` (m), the preset's ``rail_length``, or just wider than
the cart's travel.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from cartpend_bringup.plotting import Run, load_run, plant_from_args


def fit_link_lengths(run: Run) -> tuple[float, float] | None:
    """(L1, L2) in m fitted by least squares to the recorded tip positions, or None.

    r_B - [q1, 0] = L1 [sin q2, -cos q2] + L2 [sin(q2+q3), -cos(q2+q3)], with the state interpolated at the
    tip stamps; needs motion (the fit is singular for a pendulum at rest with q3 = 0).
    """
    if len(run.tip_t) < 10 or len(run.t) < 2:
        return None
    q = np.stack([np.interp(run.tip_t, run.t, run.x[:, i]) for i in range(3)], axis=1)
    a, phi = q[:, 1], q[:, 1] + q[:, 2]
    A = np.concatenate([np.stack([np.sin(a), np.sin(phi)], axis=1),
                        np.stack([-np.cos(a), -np.cos(phi)], axis=1)])
    b = np.concatenate([run.tip[:, 0] - q[:, 0], run.tip[:, 1]])
    if np.linalg.cond(A) > 1e6:
        return None
    (L1, L2), *_ = np.linalg.lstsq(A, b, rcond=None)
    if not (L1 > 0 and L2 > 0):
        return None
    return float(L1), float(L2)


def _rail_from_file(preset, params_file):
    from cartpend_bringup import presets
    from cartpend_sim.model.params import load_params_files

    try:
        files = presets.files_of(params_file) if params_file else presets.preset_files(preset or "lab")
        value = load_params_files(files, ["simulator"]).get("rail_length")
        return float(value) if value else None
    except Exception:
        return None


def _palette(rgba: np.ndarray) -> np.ndarray:
    """(256, 3) uint8: the 256 most frequent exact colours of a drawn frame (white, the artists'
    colours, their antialiased edges), padded with the first."""
    packed = _packed(rgba)
    colours, counts = np.unique(packed, return_counts=True)
    top = colours[np.argsort(-counts, kind="stable")[:256]]
    top = np.concatenate([top, np.repeat(top[:1], 256 - len(top))])
    return np.stack([(top >> 16) & 255, (top >> 8) & 255, top & 255], axis=1).astype(np.uint8)


def _packed(rgba: np.ndarray) -> np.ndarray:
    rgb = rgba[..., :3].astype(np.int32)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


class _Indexer:
    """Frames as indices into one palette: exact colours exactly, the others to the nearest (Pillow's own
    mapping onto a given palette shifts even the white background), through a table of every colour
    seen so far (a frame adds a few new ones)."""

    def __init__(self, palette: np.ndarray):
        self.palette = palette.astype(np.int32)
        self.table = np.full(1 << 24, -1, dtype=np.int16)

    def __call__(self, rgba: np.ndarray) -> np.ndarray:
        packed = _packed(rgba)
        idx = self.table[packed]
        if (idx < 0).any():
            new = np.unique(packed[idx < 0])
            rgb = np.stack([(new >> 16) & 255, (new >> 8) & 255, new & 255], axis=1)
            d = ((rgb[:, None, :] - self.palette[None, :, :]) ** 2).sum(axis=2)
            self.table[new] = np.argmin(d, axis=1)
            idx = self.table[packed]
        return idx.astype(np.uint8)


def animate_run(run: Run, out, *, lengths: tuple[float, float], rail_length: float | None = None,
                fps: float = 20.0, speed: float = 1.0, progress: bool = True, title: str = "") -> pathlib.Path:
    """Write an animated GIF of ``run`` to ``out``.

    Parameters
    ----------
    lengths : (L1, L2) arm lengths, m
    rail_length : total rail travel, m (None: from the data)
    fps : frames per second of the GIF
    speed : run seconds per GIF second
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from cartpend_bringup.drawing import RigDrawing, arm_points

    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_t = np.arange(0.0, run.t[-1] + 1e-9, speed / fps)
    q = np.stack([np.interp(frame_t, run.t, run.x[:, i]) for i in range(3)], axis=1)
    phases = None
    if run.phase:
        idx = np.clip(np.searchsorted(run.status_t, frame_t, side="right") - 1, 0, len(run.phase) - 1)
        phases = [run.phase[i] for i in idx]
    half = rail_length / 2.0 if rail_length else max(0.5, float(np.max(np.abs(run.x[:, 0]))) + 0.1)

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    rig = RigDrawing(ax, lengths, half, title=title, animated=True)
    fig.tight_layout()

    _elbow, tip = arm_points(q, lengths)
    n = len(frame_t)
    tty = sys.stderr.isatty()
    marks = set(range(0, n, 10)) if tty else {n // 4, n // 2, (3 * n) // 4}
    # one figure, drawn once: each frame restores the still background and draws only the moving artists
    # on it (blitting), then maps the pixels onto one palette (the first frame's exact colours: the same
    # throughout); a full draw and a palette search per frame took most of the demo's tail
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    frames, palette = [], None
    for k in range(n):
        lo = max(0, k - int(fps))
        moving = rig.update(q[k], trace=tip[lo:k + 1],
                            text=f"t = {frame_t[k]:5.2f} s" + (f"  {phases[k]}" if phases else ""))
        fig.canvas.restore_region(background)
        for artist in moving:
            ax.draw_artist(artist)
        rgba = np.asarray(fig.canvas.buffer_rgba())
        if palette is None:
            palette = _palette(rgba)
            indexed = _Indexer(palette)
        frame = Image.fromarray(indexed(rgba), mode="P")
        frame.putpalette(palette.ravel().tolist())
        frames.append(frame)
        if progress and (k == n - 1 or k in marks):
            if tty:
                print(f"\ranimate: frame {k + 1}/{n}", end="", file=sys.stderr, flush=True)
            else:
                print(f"animate: frame {k + 1}/{n}", file=sys.stderr, flush=True)
    plt.close(fig)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(round(1000.0 / fps)), loop=0)
    if progress and tty:
        print(file=sys.stderr)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cartpend animate",
                                description="Animated GIF of the cart and pendulum of a run (bag or CSV).")
    p.add_argument("input", metavar="BAG|CSV", help="bag directory (or .mcap) or CSV file")
    p.add_argument("-o", "--output", required=True, metavar="OUT.gif", help="GIF to write")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", metavar="NAME", help="plant preset for the arm lengths (e.g. lab)")
    src.add_argument("--params-file", metavar="FILE", help="ROS parameter file with plant.* and rail_length")
    p.add_argument("--rail-length", type=float, metavar="M", help="total rail travel to draw, m")
    p.add_argument("--fps", type=float, default=20.0, help="GIF frames per second (default 20)")
    p.add_argument("--speed", type=float, default=1.0, help="run seconds per GIF second (default 1)")
    p.add_argument("--title", default="", help="title above the drawing")
    return p


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("fps", "speed", "rail_length"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    try:
        run = load_run(args.input)
        plant = plant_from_args(args.preset, args.params_file)
        if plant is not None:
            lengths = (plant.link1_length, plant.link2_length)
        else:
            lengths = fit_link_lengths(run)
            if lengths is None:
                lab = plant_from_args("lab", None)
                lengths = (lab.link1_length, lab.link2_length)
                print("cartpend animate: arm lengths of the lab preset (give --preset or --params-file)",
                      file=sys.stderr)
    except (ValueError, OSError) as exc:
        print(f"cartpend animate: error: {exc}", file=sys.stderr)
        return 1
    rail = args.rail_length or (_rail_from_file(args.preset, args.params_file)
                                if (args.preset or args.params_file) else None)
    out = animate_run(run, args.output, lengths=lengths, rail_length=rail, fps=args.fps, speed=args.speed,
                      title=args.title)
    print(f"cartpend animate: {out}")
    return 0
