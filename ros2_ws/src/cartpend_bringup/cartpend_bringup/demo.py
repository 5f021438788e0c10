"""``cartpend demo`` (``make demo``): the main job.

1. Picks the swing-up controller: ``--controller auto`` (the default) takes ``trajopt_swingup`` when it
   can be built for the preset and an offline simulation of it (the plant library, no ROS) ends
   upright, else ``energy_swingup``; the reason is printed.
2. Starts the ``simulator`` and ``controller`` executables as separate processes (the installed entry
   points, as ``ros2 run`` starts them) with ``--ros-args --params-file <preset>``, on a ROS domain of
   its own with LOCALHOST discovery; the pendulum starts hanging at rest, the controller holding the cart
   with ``pid_cart``.
3. Records every topic into ``OUT/bag`` (rosbag2, MCAP) from this process, from before the nodes start.
   Once the recorder is matched with every publisher of the two nodes, switches the controller to the
   swing-up through ``controller/select``: the bag holds the whole swing-up from its first command.
4. After ``--duration`` s of sim time from the switch, closes the bag, then stops the nodes
   (SIGINT, then SIGTERM, then SIGKILL, each with a timeout): no process is left running.
   With ``--view``, ``cartpend view`` runs beside it as a process of its own (started with the simulator,
   stopped with the nodes); without a display one line says so and the demo goes on without it.
5. Reads the bag back (rosbags), writes ``OUT/plots.png`` (the six states, force, energy, phase,
   phase portraits), ``OUT/demo.gif`` (animation) and ``OUT/summary.json``, and prints the summary.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

from cartpend_bringup import presets

HOLD = "pid_cart"          # holds the cart (at rest: zero force) until the recorder is ready
RECORDED = ("/joint_states", "/tip_position", "/simulator/status", "/force_command", "/controller/status",
            "/diagnostics")
HANGING_AT_REST = "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]"
#: s of wall time a lockstep simulator waits for an answer before it free-runs (a dead controller)
LOCKSTEP_COMMAND_TIMEOUT = 3.0


def log(text: str) -> None:
    print(text, flush=True)


# ---- processes ----------------------------------------------------------------------------------
def node_command(package: str, executable: str) -> list[str]:
    """The command that starts a node executable, as ``ros2 run <package> <executable>`` would."""
    from cartpend_bringup.cli import node_executable

    path = node_executable(package, executable)
    if path is None:
        raise FileNotFoundError(f"the {executable} executable of {package} is not installed: run 'make setup' "
                                "and '. ./env.sh'")
    return [path]


def child_env(domain_id: int) -> dict:
    """Environment of the demo's ROS processes: its own domain, LOCALHOST discovery."""
    env = dict(os.environ)
    env.pop("ROS_STATIC_PEERS", None)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start(cmd: list[str], env: dict, logfile: pathlib.Path) -> subprocess.Popen:
    fh = open(logfile, "w")
    try:
        return subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    finally:
        fh.close()


def stop(proc: subprocess.Popen, name: str, timeouts=(5.0, 3.0, 3.0)) -> str:
    """Stop ``proc``: SIGINT, then SIGTERM, then SIGKILL, each followed by a wait; returns how it ended."""
    if proc.poll() is not None:
        return f"{name} had exited (status {proc.returncode})"
    for sig, wait in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
            return f"{name} stopped by {sig.name} (status {proc.returncode})"
        except subprocess.TimeoutExpired:
            continue
    return f"{name} did not stop (pid {proc.pid})"


def tail(path: pathlib.Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


# ---- controller choice -------------------------------------------------------------------------
def check_offline(name: str, params_file: pathlib.Path, duration: float) -> tuple[bool, str]:
    """Build controller ``name`` for the preset and simulate it offline from hanging at rest.

    Returns (works, reason): works if it builds and the run is upright by the end, within the rail.
    """
    import numpy as np

    from cartpend_control import registry
    from cartpend_control.metrics import time_to_upright
    from cartpend_sim.model.params import PlantParams, load_params_files

    flat = load_params_files(presets.files_of(params_file), ["controller"])   # an overlay after its base
    plant = PlantParams.from_ros_params({k: v for k, v in flat.items() if k.startswith("plant.")})
    rate = float(flat.get("control_rate", 200.0))
    limit = float(flat.get("force_limit", 40.0))
    rail = float(flat.get("rail_length", 0.0)) or None
    t0 = time.monotonic()
    try:
        ctrl = registry.make_controller(name, flat, plant, dt=1.0 / rate, force_limit=limit, rail_length=rail)
    except Exception as exc:  # any failure means: not usable here
        return False, f"cannot be built ({type(exc).__name__}: {exc})"
    built = time.monotonic() - t0
    # the closed loop of the libraries: controller every period (zero-order hold), RK4 at 1 kHz, end stops
    try:
        from cartpend_sim.integrate.stepper import EndStops
        from cartpend_sim.model.fast import FastPlant

        stops = EndStops.for_plant(plant, rail) if rail else None
        fast = FastPlant(plant, stops)
        period = 1.0 / rate
        sub = max(1, int(round(period / 1e-3)))
        x = np.zeros(6)
        ctrl.reset(0.0, x.copy())
        ts, xs = [0.0], [x.copy()]
        for k in range(int(round(duration / period))):
            f = float(np.clip(ctrl(k * period, x), -limit, limit))
            for _ in range(sub):
                x = fast.step(x, f, period / sub)
            ts.append((k + 1) * period)
            xs.append(np.array(x, dtype=float))
    except Exception as exc:
        return False, f"offline simulation failed ({type(exc).__name__}: {exc})"

    tu = time_to_upright(np.array(ts), np.array(xs))
    travel = float(np.max(np.abs(np.array(xs)[:, 0])))
    if not math.isfinite(tu):
        return False, f"offline simulation does not end upright within {duration:g} s"
    if rail is not None and travel > rail / 2:
        return False, f"offline simulation leaves the rail (|q1| up to {travel:.3f} m)"
    return True, f"built in {built:.1f} s; offline: upright after {tu:.2f} s, |q1| <= {travel:.3f} m"


def choose_controller(choice: str, params_file: pathlib.Path, duration: float) -> str:
    if choice != "auto":
        return choice
    ok, why = check_offline("trajopt_swingup", params_file, duration)
    log(f"demo: trajopt_swingup: {why}")
    if ok:
        return "trajopt_swingup"
    log("demo: falling back to energy_swingup")
    return "energy_swingup"


# ---- the run ------------------------------------------------------------------------------------
class Monitor:
    """Progress from the recorder's stream (no second subscription): first state and command stamps, the
    latest state (decoded only when asked), the controller phase."""

    def __init__(self, ns: str = ""):
        from cartpend_msgs.msg import ControllerStatus, ForceCommand, SimulatorStatus
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState

        self._decode = deserialize_message
        self._types = {ns + "/joint_states": JointState, ns + "/force_command": ForceCommand,
                       ns + "/controller/status": ControllerStatus, ns + "/simulator/status": SimulatorStatus}
        self.commands_applied = 0   # simulator statuses in a row that report commands arriving
        self._raw: dict[str, bytes] = {}
        self.first_state = self.first_command = None
        self.switched_at = None     # stamp (s) of the latest state when the swing-up was selected

    def __call__(self, topic: str, data: bytes) -> None:
        kind = self._types.get(topic)
        if kind is None:
            return
        self._raw[topic] = data
        if topic.endswith("/joint_states") and self.first_state is None:
            self.first_state = self._stamp(topic)
        elif topic.endswith("/force_command") and self.first_command is None:
            self.first_command = self._stamp(topic)
        elif topic.endswith("/simulator/status") and self.first_command is not None:
            st = self._decode(data, kind)
            receiving = not st.watchdog_tripped and "no force_command yet" not in st.message
            self.commands_applied = self.commands_applied + 1 if receiving else 0

    def _msg(self, suffix: str):
        for topic, data in self._raw.items():
            if topic.endswith(suffix):
                return self._decode(data, self._types[topic])
        return None

    def _stamp(self, topic: str) -> float:
        m = self._decode(self._raw[topic], self._types[topic])
        return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    @property
    def last_state(self) -> float | None:
        m = self._msg("/joint_states")
        return None if m is None else m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    @property
    def x(self):
        m = self._msg("/joint_states")
        return None if m is None else list(m.position) + list(m.velocity)

    @property
    def phase(self) -> str:
        m = self._msg("/controller/status")
        return "" if m is None else m.phase

    @property
    def controller(self) -> str:
        """The active controller named by the latest controller/status."""
        m = self._msg("/controller/status")
        return "" if m is None else m.controller

    def control_time(self) -> float:
        """Sim time since the swing-up controller was selected, s."""
        last = self.last_state
        if self.switched_at is None or last is None:
            return 0.0
        return last - self.switched_at


def _import_plotting() -> None:
    """In the plotting process, while the demo reads the bag back: the imports the plots need."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401

    import cartpend_bringup.plotting  # noqa: F401


def demo_domain_id(flag: int | None, env_value: str | None) -> int:
    """The run's ROS domain: ``--domain-id``, else an exported ``ROS_DOMAIN_ID`` (so that a user who set
    one can watch the run from another terminal), else 101 + pid % 100 (apart from the tests' 1..100)."""
    if flag is not None:
        return flag
    if env_value is not None and env_value.strip().isdigit() and 0 <= int(env_value) <= 232:
        return int(env_value)
    return 101 + os.getpid() % 100


def realtime_priority(choice: str) -> int:
    """The SCHED_FIFO priority for the nodes: ``auto`` is 30 where this process may use it, else 0."""
    if choice != "auto":
        value = int(choice)
        if not 0 <= value <= 99:
            raise ValueError(f"--realtime-priority must be auto or 0..99, got {choice!r}")
        return value
    import resource
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 30:
        return 30
    return 0


def start_view(params_file: pathlib.Path, env: dict, out: pathlib.Path) -> subprocess.Popen | None:
    """``cartpend view`` beside the run (its log in ``OUT/view.log``), or None (with one line) if there is no
    display to open it on."""
    from cartpend_bringup.view import has_display

    if not has_display():
        log("demo: --view: no display (DISPLAY and WAYLAND_DISPLAY are not set); going on without the view")
        return None
    cmd = [sys.executable, "-m", "cartpend_bringup.view", "--params-file", str(params_file)]
    log(f"demo: live view in a window of its own (log: {out / 'view.log'})")
    return start(cmd, env, out / "view.log")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cartpend demo",
        description="Swing-up and balance over ROS topics: simulator and controller as separate processes, "
                    "a rosbag2 (MCAP) of every topic, plots, an animation and a summary.")
    p.add_argument("--controller", default="auto", metavar="NAME",
                   help="auto (trajopt_swingup if it works for the preset, else energy_swingup), or a "
                        "controller name (default auto)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default="lab", help="preset of the plant and nodes (default lab)")
    src.add_argument("--params-file", metavar="FILE", help="ROS parameter file instead of a preset")
    p.add_argument("--duration", type=float, default=10.0, metavar="S",
                   help="sim seconds to run after the first force command (default 10)")
    p.add_argument("--mode", choices=("realtime", "sim_time", "lockstep"), default="realtime",
                   help="realtime (default: what a real cart needs), sim_time (lockstep paced to the wall clock at "
                        "most: sim time, real-time factor below 1 when the machine is slow) or lockstep (as fast "
                        "as the controller answers)")
    p.add_argument("-o", "--out", default="out/demo", metavar="DIR", help="output directory (default out/demo)")
    p.add_argument("--domain-id", type=int, metavar="N",
                   help="ROS domain id of the run (default: ROS_DOMAIN_ID if exported, else 101 + pid %% 100, "
                        "apart from the tests' 1..100)")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for each node to come up (default 60 s)")
    p.add_argument("--realtime-priority", default="auto", metavar="N",
                   help="SCHED_FIFO priority of the nodes' realtime threads in realtime mode: auto (30 where the OS "
                        "grants it: root, CAP_SYS_NICE or an RLIMIT_RTPRIO, else 0), 0 (normal scheduling) or "
                        "1..99 (default auto)")
    p.add_argument("--no-gif", action="store_true", help="skip the animation")
    p.add_argument("--view", action="store_true",
                   help="open 'cartpend view' (a live window) beside the run; without a display: one line, no view")
    return p


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 2.0):
        parser.error(f"--duration must be > 2 s (time to upright needs 2 s of balance), got {args.duration}")
    try:
        prio = realtime_priority(args.realtime_priority)
    except ValueError as exc:
        parser.error(str(exc))
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        parser.error(f"--domain-id must be in 0..232, got {args.domain_id}")
    try:
        params_file = pathlib.Path(args.params_file) if args.params_file else presets.preset_path(args.preset)
    except ValueError as exc:
        parser.error(str(exc))
    if not params_file.is_file():
        parser.error(f"--params-file {params_file} does not exist")
    if args.controller != "auto":
        from cartpend_control import registry
        if args.controller not in registry.CONTROLLERS:
            parser.error(f"unknown controller {args.controller!r}: use auto or one of "
                         f"{', '.join(registry.CONTROLLERS)}")
    wall0 = time.monotonic()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "bag"
    from cartpend_bringup.bags import remove_bag
    from cartpend_bringup.recorder import BagRecorder
    remove_bag(bag)
    for name in ("plots.png", "demo.gif", "summary.json"):
        (out / name).unlink(missing_ok=True)

    preset_name = args.params_file or args.preset
    domain_id = demo_domain_id(args.domain_id, os.environ.get("ROS_DOMAIN_ID"))
    env = child_env(domain_id)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    log(f"demo: {preset_name}, {args.mode} mode, ROS_DOMAIN_ID={domain_id}, LOCALHOST discovery; "
        f"output in {out}/")
    # the choice (an offline closed-loop run, seconds) in a thread while the simulator starts: it is needed
    # only when the controller node starts
    import concurrent.futures
    chooser = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="choose")
    choice = chooser.submit(choose_controller, args.controller, params_file, args.duration)
    controller = args.controller if args.controller != "auto" else "trajopt_swingup"
    if args.mode == "realtime":
        log(f"demo: realtime threads {'on SCHED_FIFO ' + str(prio) if prio else 'on normal scheduling'}"
            f"{'' if prio or args.realtime_priority != 'auto' else ' (the OS grants no realtime priority here)'}")

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from cartpend_sim.model.angles import wrap_angle as wrap
    from cartpend_ros.executor import make_executor

    interrupted = {"why": None}

    def on_signal(signum, _frame):
        interrupted["why"] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=["cartpend_demo"], domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("cartpend_demo")
    executor = make_executor()
    executor.add_node(node)
    procs: dict[str, subprocess.Popen] = {}
    viewer = None                 # the live view: not in procs, closing its window does not end the demo
    rec = mon = None
    failure = None
    # sim_time: lockstep paced to the wall clock at most (/clock published, both nodes on sim time, the
    # real-time factor below 1 when the machine is slow, the physics exact), as Gazebo runs
    lockstep = ["-p", "use_sim_time:=true"] if args.mode in ("lockstep", "sim_time") else []
    sim_mode = ["-p", "mode:=lockstep", "-p", "max_realtime_factor:=1.0"] if args.mode == "sim_time" else \
        ["-p", f"mode:={args.mode}"]
    if lockstep:
        # the lockstep plant waits for each answer; on a loaded machine one can take longer than the preset's
        # realtime watchdog (0.1 s), and a plant that then free-runs at 0 N drops the pendulum
        sim_mode += ["-p", f"command_timeout:={LOCKSTEP_COMMAND_TIMEOUT}"]
    rt = ["-p", f"realtime_priority:={prio}"] if args.mode == "realtime" and prio else []
    try:
        mon = Monitor()
        rec = BagRecorder(node, bag, None, presubscribe=True, log=lambda s: log("demo: " + s), on_message=mon)

        def spin_until(pred, timeout, what):
            end = time.monotonic() + timeout
            while not pred():
                if interrupted["why"]:
                    raise RuntimeError(f"interrupted by {interrupted['why']}")
                for name, p in procs.items():
                    if p.poll() is not None:
                        raise RuntimeError(f"{name} exited with status {p.returncode} while {what}:\n"
                                           + tail(out / f"{name}.log"))
                if time.monotonic() > end:
                    raise RuntimeError(f"timed out after {timeout:g} s {what}")
                executor.spin_once(timeout_sec=0.02)

        common = ["--ros-args", *presets.params_file_args(presets.files_of(params_file))]
        procs["simulator"] = start(node_command("cartpend_sim", "simulator") + common +
                                   sim_mode + ["-p", f"initial_state:={HANGING_AT_REST}"] + rt,
                                   env, out / "simulator.log")
        # both nodes start at once, the controller with the likely choice preloaded (a fallback chosen by the
        # offline check is built when it is selected): their start-ups overlap each other and the check
        procs["controller"] = start(node_command("cartpend_control", "controller") + common +
                                    ["-p", f"controller:={HOLD}", "-p", f"preload:=[{controller}]"] + lockstep + rt,
                                    env, out / "controller.log")
        spin_until(lambda: mon.first_state is not None, args.startup_timeout, "waiting for joint_states")
        log(f"demo: simulator up ({time.monotonic() - wall0:.1f} s)")
        if args.view:
            viewer = start_view(params_file, env, out)
        spin_until(choice.done, args.startup_timeout, "choosing the controller")
        controller = choice.result()
        log(f"demo: {controller} on {preset_name}")
        # the recorder hearing the controller is not the simulator hearing it: discovery matches each pair of
        # processes on its own, slowly on a loaded machine; a swing-up started before the simulator applies
        # the commands starts out of phase (its first 30-110 ms at 0 N were seen). So wait until the
        # simulator reports commands arriving (its watchdog not tripped) in two statuses in a row.
        spin_until(lambda: mon.first_command is not None and all(rec.matched(t) for t in RECORDED)
                   and mon.commands_applied >= 2,
                   args.startup_timeout, "waiting for the controller, the simulator to apply its commands and "
                   "the recorder's subscriptions")
        log(f"demo: controller up ({time.monotonic() - wall0:.1f} s), holding the cart with {HOLD}; "
            f"switching to {controller}")
        from cartpend_msgs.srv import SelectController
        client = node.create_client(SelectController, "controller/select")
        spin_until(client.service_is_ready, args.startup_timeout, "waiting for controller/select")
        future = client.call_async(SelectController.Request(name=controller))
        spin_until(future.done, args.startup_timeout, f"switching to {controller}")
        if not future.result().success:
            raise RuntimeError(f"controller/select {controller} failed: {future.result().message}")
        log(f"demo: {future.result().message}")
        # the controller builds the new one while the hold keeps control, then switches at a state
        spin_until(lambda: mon.controller == controller, args.startup_timeout,
                   f"waiting for the switch to {controller}")
        mon.switched_at = mon.last_state
        log(f"demo: {controller} in control ({time.monotonic() - wall0:.1f} s); running {args.duration:g} s "
            "of sim time")
        next_report = 0.0
        run_wall = time.monotonic()

        state = {"t": 0.0, "checked": 0.0}

        def done():
            nonlocal next_report
            now = time.monotonic()
            if now - state["checked"] < 0.05:       # decode the latest state 20 times a second at most
                return False
            state["checked"] = now
            t = state["t"] = mon.control_time()
            if t >= next_report:
                next_report += 1.0
                x = mon.x or [math.nan] * 6
                up = max(abs(wrap(x[1] - math.pi)), abs(wrap(x[2])))
                log(f"  t = {t:5.2f} s  phase {mon.phase or '?':9s} q1 = {x[0]:+.3f} m  "
                    f"max(|q2-pi|, |q3|) = {up:.3f} rad  ({rec.total()} messages recorded)")
            return t >= args.duration
        spin_until(done, 3.0 * args.duration + 30.0, "running")
        run_wall = time.monotonic() - run_wall
    except (RuntimeError, FileNotFoundError, FileExistsError, OSError) as exc:
        failure = str(exc)
        run_wall = None
    finally:
        chooser.shutdown(wait=True)
        # close the bag first (so the nodes' shutdown is not in it), then stop the nodes
        if rec is not None:
            for _ in range(100):
                before = rec.total()
                executor.spin_once(timeout_sec=0.01)
                if rec.total() == before:
                    break
            rec.close()
        if viewer is not None:
            log("demo: " + stop(viewer, "view"))
        for name in ("controller", "simulator"):
            if name in procs:
                log("demo: " + stop(procs[name], name))
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    if failure:
        log(f"demo: FAILED: {failure}")
        if not bag.exists():
            return 1

    # ---- read back, plot, summarise
    from cartpend_bringup.animate import animate_run
    from cartpend_bringup.plotting import load_bag, plot_run
    from cartpend_bringup.summary import format_summary, summarize
    from cartpend_sim.model.params import PlantParams, load_params_files

    # the plots are drawn in a process of their own while this one animates (the two take about as long on
    # the two cores); started now, so that it imports matplotlib while this one reads the bag back
    pool = None
    if not args.no_gif:
        import concurrent.futures
        import multiprocessing
        try:
            pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
            pool.submit(_import_plotting)
        except (OSError, RuntimeError) as exc:
            log(f"demo: plotting here (no second process: {exc})")
            pool = None
    log(f"demo: reading the bag back ({bag})")
    try:
        run = load_bag(bag)
    except ValueError as exc:
        if not failure:
            raise
        # a run that failed before the simulator published (seen: 60 s without joint_states beside
        # CPU-bound neighbours): nothing to plot; the failure above is what counts
        log(f"demo: nothing to plot: {exc}")
        if pool is not None:
            pool.shutdown()
        return 1
    plant = PlantParams.from_ros_params(load_params_files(presets.files_of(params_file)))
    # control starts with the first status of the selected controller (a stamp of the same clock as the
    # states: sim time in lockstep, ROS time in realtime)
    starts = [t for t, c in zip(run.status_t, run.controller) if c == controller]
    t_start = float(starts[0]) if starts else (
        float(mon.switched_at) - run.t0 if mon is not None and mon.switched_at else 0.0)
    summary = summarize(run, t_start=t_start)
    summary.update(controller=controller, preset=str(preset_name), mode=args.mode, domain_id=domain_id,
                   bag=str(bag), run_wall_s=run_wall)
    shown = run.crop(max(0.0, t_start - 0.2))
    plot_args = (shown, out / "plots.png")
    plot_kw = dict(plant=plant, title=f"cartpend demo: {controller} on {preset_name} ({args.mode}), from the bag")
    plotted = None
    if pool is not None:
        try:
            plotted = pool.submit(plot_run, *plot_args, **plot_kw)
        except RuntimeError as exc:      # the pool broke (its process died)
            log(f"demo: plotting here (the second process failed: {exc})")
    log("demo: plotting" + (" (in a second process) and animating" if plotted is not None else ""))
    if plotted is None:
        plot_run(*plot_args, **plot_kw)
    if not args.no_gif:
        rail = load_params_files(presets.files_of(params_file), ["simulator"]).get("rail_length")
        animate_run(shown, out / "demo.gif", lengths=(plant.link1_length, plant.link2_length),
                    rail_length=float(rail) if rail else None, title=f"{controller} on {preset_name}")
    if plotted is not None:
        try:
            plotted.result()
        except Exception as exc:  # noqa: BLE001 - the second process failed: plot here instead
            log(f"demo: plotting here (the second process failed: {type(exc).__name__}: {exc})")
            plot_run(*plot_args, **plot_kw)
    if pool is not None:
        pool.shutdown()
    summary["wall_s"] = round(time.monotonic() - wall0, 2)
    summary["outputs"] = {k: str(out / v) for k, v in
                          (("plots", "plots.png"), ("gif", "demo.gif"), ("summary", "summary.json"))
                          if (out / v).exists() or v == "summary.json"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    log("")
    log(format_summary(summary))
    log(f"wall time         {summary['wall_s']:.1f} s; files: {out}/bag, plots.png, "
        f"{'' if args.no_gif else 'demo.gif, '}summary.json")
    if failure:
        return 1
    return 0 if summary["time_to_upright_s"] is not None else 1
