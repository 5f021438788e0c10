"""``cartpend view``: the cart, both arms and the bob moving live from ``joint_states``, in a matplotlib window.

Subscribes (names relative, so ``--ros-args -r __ns:=/rig1`` moves them; docs/interfaces.md):

* ``joint_states`` best effort, keep last 1 (the newest state, never a backlog; a subscription like the
  realtime controller's, so it never holds the publisher back), as CDR bytes (``cartpend_ros.cdr``);
* ``robot_description`` reliable, transient local (the latched URDF): arm lengths and rail.  If none
  arrives within ``--description-timeout`` s, one log line, and the preset's plant parameters;
* ``force_command`` best effort, keep last 1 (the commanded force, shown when the state carries no
  effort) and ``controller/status`` (the controller, its phase, and the swing-up clock).

``robot_description`` and ``controller/status`` are taken by callbacks on an rclpy executor in a thread
of its own; the two streams are not: before each frame the main thread takes the one sample their
keep-last-1 readers hold, the newest (:meth:`ViewNode.poll`), so no Python runs per arriving state.  The
main thread draws ``--fps`` frames a second by blitting (only the moving artists are redrawn over a saved
background), with the drawing of ``cartpend animate`` (:mod:`cartpend_bringup.drawing`).  The process
lowers its own scheduling priority (``--nice``, default 10) so that on a busy machine the nodes of the
loop go first.

``--screenshot FILE`` renders one frame of the newest state to a PNG (Agg, no display needed) and exits;
``--headless`` draws the frames off screen (Agg) as the window would (benchmarks); ``--duration S`` ends
the view after S s.  At the end one line gives frames, frames per second and the states received,
drawn and dropped.
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import signal
import sys
import threading
import time

from cartpend_bringup.view_model import Geometry, ViewModel

__all__ = ["Renderer", "ViewNode", "fallback_geometry", "gui_backend", "has_display", "main"]

#: GUI backends tried, in order, for the window
GUI_BACKENDS = ("TkAgg", "QtAgg", "GTK3Agg")
#: s between two renderings of the label (time, force, phase): text is most of a frame's cost
LABEL_PERIOD_S = 0.5


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def has_display() -> bool:
    """Whether a window can be opened: an X or Wayland display on Linux and the like; always on macOS and
    Windows."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def gui_backend() -> str | None:
    """The first of :data:`GUI_BACKENDS` that loads here (matplotlib switched to it), else None."""
    import matplotlib

    for name in GUI_BACKENDS:
        try:
            matplotlib.use(name, force=True)
            import matplotlib.pyplot as plt
            plt.figure().clf()
            plt.close("all")
            return name
        except Exception:  # noqa: BLE001 - a missing toolkit (no tkinter, no Qt): try the next
            continue
    return None


def fallback_geometry(preset: str | None, params_file: str | None) -> Geometry:
    """The geometry of the preset (default ``lab``) or parameter file: plant.link*_length, rail_length,
    force_limit."""
    from cartpend_bringup import presets
    from cartpend_sim.model.params import PlantParams, load_params_files

    files = presets.files_of(params_file) if params_file else presets.preset_files(preset or "lab")
    flat = load_params_files(files, ["simulator"])
    plant = PlantParams.from_ros_params({k: v for k, v in flat.items() if k.startswith("plant.")})
    rail = float(flat.get("rail_length") or 1.0)
    return Geometry(plant.link1_length, plant.link2_length, rail / 2.0, float(flat.get("force_limit") or 0.0),
                    f"the {params_file or preset or 'lab'} preset")


class ViewNode:
    """The viewer's subscriptions on ``context``, feeding ``model`` (:class:`ViewModel`).

    Two nodes.  ``node`` (spun by :class:`Spinner`, callbacks on the executor's thread) has the
    low-rate topics: ``robot_description`` and ``controller/status``.  ``streams`` is never spun: its
    ``joint_states`` and ``force_command`` subscriptions (best effort, keep last 1) are read by
    :meth:`poll`, which the drawing thread calls before each frame and which takes the one sample each
    reader holds, the newest: the middleware overwrites the rest, and no Python runs per arriving
    sample.  A callback per state (500 Hz) cost the view a quarter of a core at one frame a second,
    measured beside the simulator at load 4.5; the loop's nodes felt it on the 2 cores."""

    def __init__(self, context, model: ViewModel, name: str = "cartpend_view"):
        import rclpy.node
        from cartpend_msgs.msg import ControllerStatus, ForceCommand
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        self.model = model
        self.node = rclpy.node.Node(name, context=context)
        self.streams = rclpy.node.Node(name + "_streams", context=context)
        self.described = threading.Event()
        newest = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

        def on_description(msg) -> None:
            if model.on_description(msg.data):
                g = model.geometry
                log(f"view: geometry from robot_description: L1 = {g.link1_length:g} m, "
                    f"L2 = {g.link2_length:g} m, rail +-{g.rail_half:g} m")
            self.described.set()

        self._types = (JointState, ForceCommand)
        self.subscriptions = [
            self.node.create_subscription(String, "robot_description", on_description, latched),
            self.node.create_subscription(ControllerStatus, "controller/status",
                                          lambda m: model.on_status(m.controller, m.phase), newest),
        ]
        self._state_sub = self.streams.create_subscription(JointState, "joint_states", _never, newest, raw=True)
        self._force_sub = self.streams.create_subscription(ForceCommand, "force_command", _never, newest,
                                                           raw=True)

    @staticmethod
    def _take(sub, msg_type, limit: int = 4) -> list:
        out = []
        with sub.handle:
            for _ in range(limit):          # keep last 1: one sample at most, unless it came meanwhile
                taken = sub.handle.take_message(msg_type, True)
                if taken is None:
                    break
                out.append(taken[0])
        return out

    def poll(self) -> int:
        """Take the newest ``joint_states`` and ``force_command`` samples into the model (the drawing
        thread, before a frame); returns the states taken."""
        from cartpend_ros import cdr
        from cartpend_ros.subscriptions import decode_sample

        model = self.model
        JointState, ForceCommand = self._types
        for data in self._take(self._force_sub, ForceCommand):
            try:
                model.on_force(decode_sample(data, cdr.decode_force_command, ForceCommand,
                                             lambda m: (0, m.force, ""))[1])
            except ValueError as exc:
                model.log("force", "warn", f"view: ignoring a force_command message: {exc}")
        states = self._take(self._state_sub, JointState)
        for data in states:
            try:
                stamp, names, position, _velocity, effort, _frame = decode_sample(
                    data, cdr.decode_joint_state, JointState, _state_fields)
            except ValueError as exc:
                model.rejected += 1
                model.log("state", "warn", f"view: ignoring a joint_states message: {exc}")
                continue
            model.on_state_fields(stamp, names, position, effort)
        return len(states)

    def destroy(self) -> None:
        self.streams.destroy_node()
        self.node.destroy_node()


def _never(_msg) -> None:          # the streams node is never spun: its subscriptions are polled
    pass


def _state_fields(m):
    return (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, tuple(m.name), tuple(m.position),
            tuple(m.velocity), tuple(m.effort), "")


class Spinner:
    """An rclpy executor spinning ``node`` in a daemon thread until :meth:`stop`."""

    def __init__(self, node, context):
        from cartpend_ros.executor import make_executor

        self.context = context
        self.executor = make_executor(context)
        self.executor.add_node(node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, name="view-executor", daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception as exc:  # noqa: BLE001 - shutting down under the executor
                if self._stop.is_set() or not self.context.ok():
                    return
                log(f"view: executor: {type(exc).__name__}: {exc}")

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)


class Renderer:
    """The figure of the view and :meth:`frame`, which draws the newest state of ``model`` by blitting.

    ``window``: a pyplot figure on the GUI backend already chosen (:func:`gui_backend`); else an Agg
    canvas (headless, screenshots, tests)."""

    def __init__(self, model: ViewModel, *, window: bool = False, trace_s: float = 1.0, fps: float = 30.0,
                 title: str = "cartpend view"):
        from cartpend_bringup.drawing import RigDrawing

        self.model, self.window = model, window
        if window:
            import matplotlib.pyplot as plt
            self.fig = plt.figure(figsize=(6.4, 4.0))
            self.fig.canvas.manager.set_window_title(title)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
            self.fig = Figure(figsize=(6.4, 4.0), dpi=100)
            FigureCanvasAgg(self.fig)
        self.canvas = self.fig.canvas
        self.ax = self.fig.add_subplot()
        g = model.geometry
        self._version = model.geometry_version
        self.rig = RigDrawing(self.ax, g.lengths, g.rail_half, animated=True, title=title,
                              force_scale=self._force_scale(g))
        self.fig.tight_layout()
        self.trace = collections.deque(maxlen=max(2, int(trace_s * (fps or 30.0))))
        self.frames = 0
        self.drawn = None             # the state of the last frame
        self._background = None       # the figure without the moving artists and the label
        self._labelled = None         # the same with the label drawn on it
        self._label = (None, -math.inf)     # (text, time) of the label in _labelled
        self.canvas.mpl_connect("draw_event", self._on_draw)

    @staticmethod
    def _force_scale(g: Geometry) -> float:
        # the force limit spans half the rail
        return g.rail_half / g.force_limit if g.force_limit > 0 else g.rail_half / 40.0

    def _on_draw(self, _event) -> None:     # a full draw (the first, a resize): new background
        self._background = self.canvas.copy_from_bbox(self.ax.bbox)
        self._labelled = None

    def _draw_label(self, text: str, force: bool) -> None:
        """The label onto the background, at most :data:`LABEL_PERIOD_S` apart: text is most of the cost
        of a frame (glyph layout and rendering: 46 ms a frame with the label drawn in every frame, 3.6 ms
        with it drawn 5 times a second, measured in one process at load 5.4 on the 2 cores; a profile of
        the view beside the simulator still gave the label 7 % of a core at 5 a second, so 2 now)."""
        now = time.monotonic()
        old, when = self._label
        if self._labelled is not None and (text == old or (now - when < LABEL_PERIOD_S and not force)):
            return
        self.canvas.restore_region(self._background)
        self.rig.label.set_text(text)
        self.ax.draw_artist(self.rig.label)
        self._labelled = self.canvas.copy_from_bbox(self.ax.bbox)
        self._label = (text, now)

    def _full_draw(self) -> None:
        self.canvas.draw()                  # calls _on_draw: the background without the moving artists

    def frame(self, force: bool = False) -> bool:
        """Draw the newest state if a new one came (or ``force``); returns whether a frame was drawn.

        Takes only the newest state: whatever arrived between two frames and was overwritten is counted
        as dropped by the model's mailbox, never queued."""
        state = self.model.states.take()
        if state is None:
            if not force:
                return False
            state = self.model.states.newest
        model = self.model
        if model.geometry_version != self._version:     # a new robot_description: new limits, new background
            self._version = model.geometry_version
            g = model.geometry
            self.rig.set_geometry(g.lengths, g.rail_half)
            self.rig.force_scale = self._force_scale(g)
            self.trace.clear()
            self._background = None
        if self._background is None:
            self._full_draw()
        self._draw_label(model.text(state), force)
        self.canvas.restore_region(self._labelled)
        if state is not None:
            from cartpend_bringup.drawing import arm_points
            _elbow, tip = arm_points(state.q, self.rig.lengths)
            self.trace.append(tip)
            import numpy as np
            f = state.effort if state.effort is not None else model.command
            for artist in self.rig.update(state.q, text=self._label[0], trace=np.array(self.trace), force=f):
                if artist is not self.rig.label:
                    self.ax.draw_artist(artist)
        if self.window:
            self.canvas.blit(self.ax.bbox)      # the axes only: every moving artist is inside them
        self.frames += 1
        self.drawn = state
        return True

    def pixels(self):
        """The last frame as an (h, w, 4) uint8 RGBA array (a copy)."""
        import numpy as np
        return np.array(self.canvas.buffer_rgba(), copy=True)

    def to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """(row, column) in :meth:`pixels` of the point (x, y) m of the drawing."""
        px, py = self.ax.transData.transform((x, y))
        h = int(self.canvas.get_width_height()[1])
        return int(round(h - py - 0.5)), int(round(px - 0.5))

    def save(self, path) -> None:
        """The last frame as a PNG (what is on screen, the moving artists included)."""
        import matplotlib.image
        matplotlib.image.imsave(str(path), self.pixels())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cartpend view",
        description="Live view of the cart and pendulum from joint_states, robot_description, force_command "
                    "and controller/status (a matplotlib window; --screenshot for a PNG without a display).",
        epilog="ROS arguments go after --ros-args (e.g. --ros-args -r __ns:=/rig1).")
    p.add_argument("--screenshot", metavar="FILE.png", help="render one frame of the newest state to a PNG and exit")
    p.add_argument("--duration", type=float, metavar="S", help="end the view after S s (default: until closed)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second to draw (default 30; 0 with "
                                                           "--headless: as fast as it can)")
    p.add_argument("--headless", action="store_true", help="draw the frames off screen (Agg), no window "
                                                          "(for benchmarks)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", metavar="NAME", help="preset whose geometry to use until (or if no) "
                                                      "robot_description arrives (default lab)")
    src.add_argument("--params-file", metavar="FILE", help="parameter file instead of a preset")
    p.add_argument("--description-timeout", type=float, default=2.0, metavar="S",
                   help="wait this long for robot_description before using the preset's geometry (default 2)")
    p.add_argument("--timeout", type=float, default=15.0, metavar="S",
                   help="--screenshot: wait this long for a state (default 15)")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower this process's priority by N (default 10: the nodes of the loop go first; 0: no)")
    p.add_argument("--stats", metavar="FILE.json", help="write the frame and state counters to FILE at the end")
    return p


def _check_args(parser, args) -> None:
    for name in ("duration", "description_timeout", "timeout"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if not (math.isfinite(args.fps) and args.fps >= 0) or (args.fps == 0 and not args.headless):
        parser.error(f"--fps must be > 0 (0 only with --headless), got {args.fps}")
    if args.screenshot and args.headless:
        parser.error("--screenshot and --headless exclude each other")


#: set by SIGINT / SIGTERM: the view ends at the next frame (counters printed, a clean exit)
STOP = threading.Event()


def _on_stop_signal(_signum, _frame) -> None:
    STOP.set()


def _wait(predicate, timeout: float, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end or STOP.is_set():
            return False
        time.sleep(step)
    return True


def run_view(args, model: ViewModel, node: ViewNode, window: bool) -> dict:
    """The frames until the end (``--duration``, the window closed, Ctrl-C); returns the counters: frames
    and frames per second from the first frame with a state (the wait for the first state left out)."""
    renderer = Renderer(model, window=window, fps=args.fps or 30.0)
    if window:
        import matplotlib.pyplot as plt
        plt.show(block=False)
    node.poll()
    renderer.frame(force=True)
    started = time.monotonic()
    end = started + args.duration if args.duration else math.inf
    period = 1.0 / args.fps if args.fps else 0.0
    due = started
    described = node.described.is_set()
    first = None                  # (time, frames before) of the first frame with a state: fps from there
    if window:
        import matplotlib.pyplot as plt
    try:
        while time.monotonic() < end and not STOP.is_set():
            if window and not plt.fignum_exists(renderer.fig.number):
                break                           # the window was closed
            if not described and (node.described.is_set() or time.monotonic() - started > args.description_timeout):
                described = True
                if not node.described.is_set():
                    log(f"view: no robot_description within {args.description_timeout:g} s: drawing "
                        f"{model.geometry.source}'s geometry")
            try:
                node.poll()
                if renderer.frame() and first is None:
                    first = (time.monotonic(), renderer.frames - 1)
                if window:
                    # the window's events, all that are pending, without waiting: Tk's own event loop
                    # (start_event_loop) sleeps in 20 ms steps, which held the window to 20 fps
                    renderer.canvas.flush_events()
            except Exception:  # noqa: BLE001 - the window closed under a frame: the end, not an error
                if window and not plt.fignum_exists(renderer.fig.number):
                    break
                raise
            # frames on a fixed grid: a late frame is made up by the next one (no wait), and the grid
            # restarts only when more than a period behind, so the rate holds at --fps on average
            now = time.monotonic()
            due = (due + period if due + period >= now - period else now) if period else now
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    except KeyboardInterrupt:
        pass
    now = time.monotonic()
    wall = now - first[0] if first else 0.0
    frames = renderer.frames - first[1] if first else 0
    st = model.states
    return {"frames": frames, "wall_s": round(wall, 3), "fps": round(frames / wall, 2) if wall > 0 else 0.0,
            "states_received": st.received, "states_drawn": st.taken, "states_dropped": st.dropped,
            "states_rejected": model.rejected}


def screenshot(args, model: ViewModel, node: ViewNode) -> int:
    if not _wait(lambda: node.poll() >= 0 and model.states.newest is not None, args.timeout):
        log("cartpend view: interrupted" if STOP.is_set() else
            f"cartpend view: no joint_states within {args.timeout:g} s; nothing to draw")
        return 1
    if not _wait(node.described.is_set, args.description_timeout):
        log(f"view: no robot_description within {args.description_timeout:g} s: drawing "
            f"{model.geometry.source}'s geometry")
    renderer = Renderer(model)
    renderer.frame(force=True)
    renderer.save(args.screenshot)
    s = renderer.drawn
    log(f"cartpend view: {args.screenshot} (t = {s.stamp:.3f} s, q = {s.q[0]:+.3f} m, {s.q[1]:+.3f}, "
        f"{s.q[2]:+.3f} rad)")
    return 0


def main(argv: list[str]) -> int:
    argv = list(argv)
    ros_args = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    window = not (args.screenshot or args.headless)
    if window and not has_display():
        log("cartpend view: no display (DISPLAY and WAYLAND_DISPLAY are not set): use --screenshot FILE.png, "
            "or ssh -X")
        return 2
    try:
        fallback = fallback_geometry(args.preset, args.params_file)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    import matplotlib
    if window:
        backend = gui_backend()
        if backend is None:
            log("cartpend view: no GUI toolkit for matplotlib (tried "
                f"{', '.join(GUI_BACKENDS)}; on Debian/Ubuntu: apt install python3-tk)")
            return 2
    else:
        matplotlib.use("Agg", force=True)
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    import rclpy.context
    import rclpy.logging

    from cartpend_ros.logs import ThrottledLog

    from rclpy.signals import SignalHandlerOptions

    STOP.clear()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_stop_signal)
    context = rclpy.context.Context()
    rclpy.init(args=["cartpend_view", *ros_args], context=context, signal_handler_options=SignalHandlerOptions.NO)
    model = node = spinner = None
    try:
        node_logger = rclpy.logging.get_logger("cartpend_view")
        model = ViewModel(fallback, ThrottledLog(node_logger, 2.0))
        node = ViewNode(context, model)
        spinner = Spinner(node.node, context)
        if args.screenshot:
            return screenshot(args, model, node)
        stats = run_view(args, model, node, window)
        log(f"cartpend view: {stats['frames']} frames in {stats['wall_s']:.1f} s ({stats['fps']:.1f} fps); "
            f"states received {stats['states_received']}, drawn {stats['states_drawn']}, dropped "
            f"{stats['states_dropped']}, rejected {stats['states_rejected']}")
        if args.stats:
            with open(args.stats, "w") as fh:
                json.dump(stats, fh)
        return 0
    finally:
        if spinner is not None:
            spinner.stop()
        if node is not None:
            node.destroy()
        context.try_shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
