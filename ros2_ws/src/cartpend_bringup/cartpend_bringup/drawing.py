"""The one drawing of the rig (rail, cart, arm 1, arm 2, bob, trace, force arrow) on a matplotlib axes.

Shared by ``cartpend animate`` (frames of a finished recording) and ``cartpend view`` (the live state):
:class:`RigDrawing` makes the artists once and :meth:`RigDrawing.update` moves them to a state, so both
draw the same picture.  No pyplot here: the caller makes the figure (Agg for files, a window for the
live view).  Colours (matplotlib's tab palette): cart blue, arm 1 orange, arm 2 green, bob red.

Geometry (docs/interfaces.md, ``joint_states``): pivot C on the cart at height 0, elbow
A = C + L1 [sin q2, -cos q2], bob B = A + L2 [sin(q2+q3), -cos(q2+q3)].
"""
from __future__ import annotations

import numpy as np

__all__ = ["COLOURS", "RigDrawing", "arm_points"]

#: matplotlib colour names of the parts (tests look for them in the pixels)
COLOURS = {"cart": "tab:blue", "arm1": "tab:orange", "arm2": "tab:green", "bob": "tab:red",
           "force": "tab:purple"}


def arm_points(q, lengths):
    """(elbow, bob) positions, m, for ``q`` = (q1, q2, q3) or an (n, >=3) array of them.

    Returns arrays of shape (2,) each for one state, (n, 2) each for many."""
    q = np.asarray(q, dtype=float)
    L1, L2 = lengths
    q1, q2, phi = q[..., 0], q[..., 1], q[..., 1] + q[..., 2]
    elbow = np.stack([q1 + L1 * np.sin(q2), -L1 * np.cos(q2)], axis=-1)
    bob = elbow + L2 * np.stack([np.sin(phi), -np.cos(phi)], axis=-1)
    return elbow, bob


class RigDrawing:
    """The artists of the rig on ``ax``, and :meth:`update` to move them.

    Parameters
    ----------
    ax : matplotlib Axes
    lengths : (L1, L2), m
    rail_half : half the rail's travel, m (the end stops are drawn there)
    animated : mark the moving artists ``animated`` (blitting: the caller draws them itself)
    force_scale : m of arrow per N (0: no force arrow)
    """

    def __init__(self, ax, lengths, rail_half: float, *, animated: bool = False, force_scale: float = 0.0,
                 title: str = ""):
        from matplotlib.patches import Rectangle

        self.ax = ax
        self.lengths = (float(lengths[0]), float(lengths[1]))
        reach = sum(self.lengths)
        self.cart_w, self.cart_h = 0.12 * max(reach, 0.4), 0.06 * max(reach, 0.4)
        self.force_scale = float(force_scale)
        ax.set_aspect("equal")
        self.set_limits(rail_half)
        ax.axhline(0.0, color="0.3", lw=2, xmin=0, xmax=1, zorder=0)
        self._rail = ax.plot([-rail_half, rail_half], [0, 0], color="k", lw=3, zorder=1)[0]
        self._stops = [ax.plot([s, s], [-self.cart_h, self.cart_h], color="k", lw=3)[0]
                       for s in (-rail_half, rail_half)]
        kw = {"animated": animated}
        self.cart = Rectangle((0, 0), self.cart_w, self.cart_h, fc=COLOURS["cart"], ec="k", zorder=3, **kw)
        ax.add_patch(self.cart)
        (self.arm1,) = ax.plot([], [], lw=3, color=COLOURS["arm1"], solid_capstyle="round", zorder=4, **kw)
        (self.arm2,) = ax.plot([], [], lw=3, color=COLOURS["arm2"], solid_capstyle="round", zorder=4, **kw)
        (self.bob,) = ax.plot([], [], "o", ms=10, color=COLOURS["bob"], zorder=5, **kw)
        (self.trace,) = ax.plot([], [], lw=0.6, color=COLOURS["bob"], alpha=0.4, zorder=2, **kw)
        (self.force,) = ax.plot([], [], lw=2, color=COLOURS["force"], zorder=6, **kw)
        self.label = ax.text(0.02, 0.95, "", transform=ax.transAxes, va="top", family="monospace",
                             fontsize=9, **kw)
        ax.set_title(title or "cartpend", fontsize=10)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")

    def set_limits(self, rail_half: float) -> None:
        reach = sum(self.lengths)
        self.ax.set_xlim(-rail_half - reach * 0.6 - self.cart_w, rail_half + reach * 0.6 + self.cart_w)
        self.ax.set_ylim(-reach * 1.15, reach * 1.15)
        self.rail_half = float(rail_half)

    def set_geometry(self, lengths, rail_half: float) -> None:
        """New arm lengths and rail (a new ``robot_description``): limits, rail and end stops."""
        self.lengths = (float(lengths[0]), float(lengths[1]))
        self.set_limits(rail_half)
        self._rail.set_data([-rail_half, rail_half], [0, 0])
        for stop, s in zip(self._stops, (-rail_half, rail_half)):
            stop.set_data([s, s], [-self.cart_h, self.cart_h])

    @property
    def artists(self) -> tuple:
        """The moving artists, in drawing order (what a blitting caller draws each frame)."""
        return self.trace, self.cart, self.arm1, self.arm2, self.bob, self.force, self.label

    def update(self, q, *, text: str = "", trace=None, force: float | None = None) -> tuple:
        """Move the artists to ``q`` = (q1, q2, q3); ``trace``: (n, 2) bob positions to draw as the trace
        (None: none); ``force``: N, an arrow from the cart (None: none).  Returns :attr:`artists`."""
        c = float(q[0])
        elbow, tip = arm_points(q[:3], self.lengths)
        self.cart.set_xy((c - self.cart_w / 2, -self.cart_h / 2))
        self.arm1.set_data([c, elbow[0]], [0.0, elbow[1]])
        self.arm2.set_data([elbow[0], tip[0]], [elbow[1], tip[1]])
        self.bob.set_data([tip[0]], [tip[1]])
        if trace is None or len(trace) == 0:
            self.trace.set_data([], [])
        else:
            self.trace.set_data(trace[:, 0], trace[:, 1])
        if force is None or not self.force_scale or not np.isfinite(force):
            self.force.set_data([], [])
        else:
            start = c + np.sign(force) * self.cart_w / 2
            y = -0.9 * self.cart_h          # just below the rail, so the arrow is not hidden by it
            self.force.set_data([start, start + force * self.force_scale], [y, y])
        self.label.set_text(text)
        return self.artists
