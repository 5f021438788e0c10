#!/usr/bin/env python3
"""Benchmark of the realtime closed loop over DDS: simulator and controller as separate processes.

What a user meets first: ``simulator`` and ``controller`` started as the executables (as ``ros2 run``
starts them) on the lab preset in realtime, the controller swinging the pendulum up from hanging at rest.
Measured per run, from outside the nodes:

cpu_*        CPU-seconds per wall second of each node process over the run (utime + stime from the
             kernel's counters of that process, /proc/PID/stat), so 1.0 is one full core.
latency      state-to-command latency seen by an observer process: receive time of a force_command minus
             receive time of the joint_states whose stamp it carries (p50, p99, ms).
commands     force commands received per control period due (control_rate x run time).
success      both arms within 0.05 rad of upright and the cart within the rail over the last 2 s.
swingup_s    from the first command to the first stamp from which both arms stay within 0.05 rad of
             upright for 2 s (the table: the slowest run that got there).

Rows (each ``--runs`` times, interleaved so that the drifting load of a shared machine hits all alike):
``baseline``  the controller node of the commit named by ``BASELINE`` (extracted from git into a temporary
              directory and run on the same libraries), for a side-by-side figure in the same run;
``current``   the installed controller node;
``previous``  (with ``--previous REV``) both nodes, simulator and controller, with the Python packages of
              git revision REV (extracted into a temporary directory, put first on PYTHONPATH): a peer for a
              change to either node, measured side by side.
Each on the nominal plant, and as a "driver" (the simulator with +-10 % error on every nonzero plant
parameter, the bench's sensor noise, one extra physics tick of command delay: a cart the controller does
not know exactly), idle and with two CPU-bound processes (``hogs``) running.

Every ROS participant uses LOCALHOST discovery and a domain id of this run.  ``python bench/bench_realtime.py
[--runs N] [--hogs 0,2] [--which baseline,current]`` or from bench/run_all.py (``run() -> dict``).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

import benchlib
from cartpend_control import metrics

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
QUICK = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")
#: the controller node this bench compares against (the last commit before the realtime-loop work)
BASELINE = "11f7ff5"
BASELINE_PATH = "ros2_ws/src/cartpend_control/cartpend_control/nodes/controller.py"
PRESET = ROOT / "ros2_ws/src/cartpend_bringup/config/lab.yaml"
NOISE_SIGMA = [5e-4, 1e-3, 1e-3, 5e-3, 2e-2, 2e-2]     # the Monte Carlo benches' sensor noise
CLK = os.sysconf("SC_CLK_TCK")


#: s: a controller's start-up (imports, controller build, a planner process) on a loaded 2-core
#: machine took 50-120 s; the bench waits this long for the first command
START_TIMEOUT_S = 240.0


def cpu_seconds(pid: int) -> float:
    """utime + stime of process ``pid`` (s), from the kernel's counters."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK




def baseline_command(tmp: pathlib.Path) -> list[str] | None:
    """A command that runs the baseline controller node (None if git cannot show it)."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE}:{BASELINE_PATH}"], check=True,
                             capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    (tmp / "baseline_controller.py").write_text(src)
    return [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(tmp)!r}); "
                                  "import baseline_controller as m; sys.exit(m.main())"]


def previous_tree(rev: str, tmp: pathlib.Path) -> str:
    """PYTHONPATH entries that make the cartpend Python packages those of git revision ``rev``."""
    dest = tmp / f"tree_{rev}"
    dest.mkdir(parents=True, exist_ok=True)
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "ros2_ws/src"], check=True,
                                 capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"bench_realtime: --previous {rev}: git cannot archive it ({exc})") from None
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    src = dest / "ros2_ws/src"
    return os.pathsep.join(str(p) for p in sorted(src.iterdir())
                           if p.is_dir() and (p / p.name / "__init__.py").exists())


def perturbed_plant(seed: int) -> dict:
    """plant.* of the lab preset with every nonzero value scaled by 1 + U(-0.1, 0.1): the project's one
    draw (run 0 of a campaign seeded ``seed``)."""
    from cartpend_bringup.evaluate_run import drawn_plant
    from cartpend_bringup.presets import load_preset
    nominal, flat = load_preset("lab")
    p = drawn_plant(nominal, seed, 0, 0.10)
    return {k: float(getattr(p, k[len("plant."):])) for k, v in sorted(flat.items())
            if k.startswith("plant.") and isinstance(v, (int, float)) and v != 0}


class Observer:
    """Receive times of states and commands, keyed by stamp; the latest states for the success test."""

    def __init__(self, node):
        from cartpend_msgs.msg import ForceCommand
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.state_rx: dict[int, int] = {}
        self.cmd: list[tuple[int, int]] = []     # (stamp ns, receive ns)
        self.states: list[tuple[float, list[float]]] = []
        node.create_subscription(JointState, "joint_states", self._on_state, qos)
        node.create_subscription(ForceCommand, "force_command", self._on_cmd, qos)
        from cartpend_msgs.msg import ControllerStatus
        #: the controller's phases in the order seen, each with the first message it had
        self.phases: list[tuple[str, str]] = []
        self.active = ""                           # the controller in control (status), "" before any
        node.create_subscription(ControllerStatus, "controller/status", self._on_status, qos)

    def _on_status(self, msg) -> None:
        self.active = msg.controller
        if not self.phases or self.phases[-1] != (msg.phase, msg.message[:160]):
            self.phases.append((msg.phase, msg.message[:160]))

    def _on_state(self, msg) -> None:
        now = time.monotonic_ns()
        s = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.state_rx[s] = now
        self.states.append((s * 1e-9, list(msg.position)))

    def _on_cmd(self, msg) -> None:
        now = time.monotonic_ns()
        self.cmd.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, now))


def _stamped(states):
    """(t (n,), x (n, 6)) of the observed (stamp s, positions) samples, rates zero (unused)."""
    t = np.array([s for s, _ in states], dtype=float)
    x = np.zeros((t.size, 6))
    if t.size:
        x[:, :3] = np.array([p for _, p in states], dtype=float)
    return t, x


def upright_over(states, seconds: float, rail_half: float) -> bool:
    """Upright (the criterion's tolerance) for the last ``seconds`` of the run, the cart within the rail."""
    t, x = _stamped(states)
    if t.size < 10:
        return False
    tail = t >= t[-1] - seconds
    return bool(metrics.upright_through_end(t, x, seconds) and np.all(np.abs(x[tail, 0]) < rail_half))


def upright_from(states, t0: float, hold: float = 2.0, tol: float = 0.05) -> float | None:
    """The swing-up criterion (:func:`cartpend_control.metrics.time_to_upright`) on the stamps >= t0;
    None if never."""
    t, x = _stamped(states)
    after = t >= t0
    tu = metrics.time_to_upright(t[after], x[after], hold, tol) if after.any() else float("inf")
    return tu if np.isfinite(tu) else None


def _disturb(kind, procs, node, ex, obs, controller_cmd, ctrl_args, env, logs) -> float | None:
    """Disturb the running loop; returns the stamp (s) from which recovery is measured."""
    if kind == "restart":
        t_kill = time.monotonic()
        procs["ctrl"].kill()
        procs["ctrl"].wait()
        drain = time.monotonic() + 0.5        # commands of the killed controller still on their way
        while time.monotonic() < drain:
            ex.spin_once(timeout_sec=0.05)
        n = len(obs.cmd)
        procs["ctrl"] = subprocess.Popen([*controller_cmd, *ctrl_args], env=env,
                                         stdout=open(f"{logs}/ctrl2.log", "w"), stderr=subprocess.STDOUT)
        end = time.monotonic() + START_TIMEOUT_S
        while len(obs.cmd) == n and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        obs.restart_gap_s = time.monotonic() - t_kill       # the plant ran without a controller this long
        return obs.cmd[n][0] * 1e-9 if len(obs.cmd) > n else None
    if kind == "reset":
        from cartpend_msgs.srv import Reset
        client = node.create_client(Reset, "simulator/reset")
        end = time.monotonic() + 10
        while not client.service_is_ready() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)
        fut = client.call_async(Reset.Request(use_initial_state=True))
        while not fut.done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)
        return obs.states[-1][0] if obs.states else None
    raise ValueError(f"unknown disturbance {kind!r}")


def closed_loop(controller_cmd: list[str], *, driver_seed: int | None, hogs: int, duration: float,
                domain: int, controller: str = "trajopt_swingup", extra_ctrl: list[str] = (),
                extra_sim: list[str] = (), position_only: bool = False, disturb: str | None = None,
                disturb_at: float = 1.0, rt_priority: int = 0, pythonpath: str | None = None) -> dict:
    """One realtime run; returns the row of figures.

    ``position_only``: the controller hears a relay of the states without velocities (remapped topic),
    at the simulator's publish rate, from a process of its own at the nodes' priority
    (bench/position_relay.py).  ``disturb``: ``restart`` kills the controller with SIGKILL
    ``disturb_at`` s after its first command and starts it again; ``reset`` calls simulator/reset (to
    hanging at rest) then.  ``recovered_s``: from the disturbance (restart: from the new controller's
    first command) to the start of 2 s upright, None if not within the run.
    """
    import rclpy
    import rclpy.context
    from rclpy.experimental import EventsExecutor

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pythonpath, env.get("PYTHONPATH")) if p)
    sim_args = ["--ros-args", "--params-file", str(PRESET), "-p", "mode:=realtime"]
    if driver_seed is not None:
        for k, v in perturbed_plant(driver_seed).items():
            sim_args += ["-p", f"{k}:={v!r}"]
        sim_args += ["-p", f"sensor_noise_std:={NOISE_SIGMA!r}", "-p", "command_delay:=0.001",
                     "-p", f"noise_seed:={driver_seed}"]
    sim_args += list(extra_sim)
    if rt_priority:
        sim_args += ["-p", f"realtime_priority:={rt_priority}"]
        extra_ctrl = [*extra_ctrl, "-p", f"realtime_priority:={rt_priority}"]
    ctrl_args = ["--ros-args", "--params-file", str(PRESET), "-p", f"controller:={controller}", *extra_ctrl]
    if position_only:
        ctrl_args += ["-r", "joint_states:=driver/joint_states"]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("bench_realtime_observer", context=ctx)
    obs = Observer(node)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    procs: dict[str, subprocess.Popen] = {}
    hog_procs = []
    logs = tempfile.mkdtemp(prefix="bench_rt_")
    try:
        for _ in range(hogs):
            hog_procs.append(subprocess.Popen([sys.executable, "-S", "-c", "while True: pass"],
                                              stderr=subprocess.DEVNULL))
        procs["sim"] = subprocess.Popen([benchlib.executable("cartpend_sim", "simulator"), *sim_args], env=env,
                                        stdout=open(f"{logs}/sim.log", "w"), stderr=subprocess.STDOUT)
        if position_only:
            # the driver: a process of its own, at the nodes' priority (bench/position_relay.py)
            procs["relay"] = subprocess.Popen([sys.executable, str(HERE / "position_relay.py"), str(rt_priority)],
                                              env=env, stdout=open(f"{logs}/relay.log", "w"),
                                              stderr=subprocess.STDOUT)
        end = time.monotonic() + 60
        while not obs.states and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        procs["ctrl"] = subprocess.Popen([*controller_cmd, *ctrl_args], env=env,
                                         stdout=open(f"{logs}/ctrl.log", "w"), stderr=subprocess.STDOUT)
        end = time.monotonic() + START_TIMEOUT_S
        while not obs.cmd and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
            if procs["ctrl"].poll() is not None:
                raise RuntimeError("controller exited: " + open(f"{logs}/ctrl.log").read()[-2000:])
        if not obs.cmd:
            raise RuntimeError(f"no force_command within {START_TIMEOUT_S:g} s")
        # in real time the node answers with `hold` first and builds a composed controller after its first
        # command: the run is measured from when the configured controller is in control
        while obs.active != controller and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        if obs.active != controller:
            raise RuntimeError(f"{controller} not in control within {START_TIMEOUT_S:g} s (active: {obs.active!r})")
        n_states0 = len(obs.states)
        cpu0 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
        wall0 = time.monotonic()
        first_cmd = len(obs.cmd)
        t_disturb = None
        while time.monotonic() - wall0 < duration:
            ex.spin_once(timeout_sec=0.05)
            if disturb and t_disturb is None and time.monotonic() - wall0 >= disturb_at:
                t_disturb = _disturb(disturb, procs, node, ex, obs, controller_cmd, ctrl_args, env, logs)
                # the run goes on for `duration` after the disturbance; the figures are of that part
                # (a restarted controller is a new process: its own CPU counters)
                wall0 = time.monotonic()
                n_states0, first_cmd = len(obs.states), len(obs.cmd)
                cpu0 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
        wall = time.monotonic() - wall0
        cpu = {k: (cpu_seconds(p.pid) - cpu0.get(k, 0.0)) / wall for k, p in procs.items()}
        load1 = os.getloadavg()[0]
    finally:
        for p in list(procs.values()) + hog_procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in list(procs.values()) + hog_procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    lat = []
    for stamp, rx in obs.cmd[first_cmd:]:
        srx = obs.state_rx.get(stamp)
        if srx is not None:
            lat.append((rx - srx) * 1e-6)
    lat = np.array(lat) if lat else np.array([np.nan])
    phases = [p for i, (p, _) in enumerate(obs.phases) if i == 0 or obs.phases[i - 1][0] != p]
    extra = {"phases": " > ".join(phases[-12:]), "messages": [m for _, m in obs.phases if m][-6:]}
    if not disturb:
        # from the first command of the configured controller (control starts) to upright for 2 s; None: never
        t_first = (obs.cmd[first_cmd] if len(obs.cmd) > first_cmd else obs.cmd[0])[0] * 1e-9
        tu = upright_from(obs.states, t_first)
        extra["swingup_s"] = None if tu is None else round(tu - t_first, 3)
    else:
        tu = upright_from(obs.states, t_disturb) if t_disturb is not None else None
        extra["recovered_s"] = None if tu is None else round(tu - t_disturb, 3)
        if t_disturb is not None:
            # how much the arms still moved when control resumed: the range of the shoulder angle over the
            # last second before (a restart that takes long finds them calmed by friction)
            q2 = [q[1] for t, q in obs.states if t_disturb - 1.0 <= t <= t_disturb]
            extra["shoulder_range_before_rad"] = round(max(q2) - min(q2), 3) if q2 else None
        if disturb == "restart":
            extra["restart_gap_s"] = round(getattr(obs, "restart_gap_s", float("nan")), 2)
    return {
        **extra,
        "success": upright_over(obs.states, 2.0, 0.5),
        "cpu_ctrl": round(cpu["ctrl"], 3), "cpu_sim": round(cpu["sim"], 3),
        "lat_p50_ms": round(float(np.percentile(lat, 50)), 2), "lat_p99_ms": round(float(np.percentile(lat, 99)), 2),
        "cmd_per_period": round((len(obs.cmd) - first_cmd) / (wall * 200.0), 3),
        "states_per_s": round((len(obs.states) - n_states0) / wall, 1),
        "load1": round(load1, 2),
    }


def _summarise(rows, keys):
    out = []
    seen = []
    for r in rows:
        k = tuple(r.get(x) for x in keys)
        if k not in seen:
            seen.append(k)
    for k in seen:
        sel = [r for r in rows if tuple(r.get(x) for x in keys) == k]
        ok = [r for r in sel if "cpu_ctrl" in r]
        row = dict(zip(keys, k))
        row["success"] = f"{sum(bool(r['success']) for r in sel)}/{len(sel)}"
        rec = [r["recovered_s"] for r in sel if r.get("recovered_s") is not None and r["recovered_s"] <= 5.0]
        row["recovered_5s"] = f"{len(rec)}/{len(sel)}" if any("recovered_s" in r for r in sel) else None
        for key, agg in (("swingup_s", np.max), ("cpu_ctrl", np.median), ("cpu_sim", np.median),
                         ("lat_p50_ms", np.median),
                         ("lat_p99_ms", np.max), ("cmd_per_period", np.median)):
            vals = [r[key] for r in ok if r.get(key) is not None and np.isfinite(r[key])]
            row[key] = round(float(agg(vals)), 3) if vals else None
        out.append(row)
    return out


def run(runs: int | None = None, hogs=(0, 2), which=("baseline", "current"), driver=(False, True),
        duration: float | None = None, extras: bool = True, recovery_tries: int | None = None,
        controller: str = "trajopt_swingup", recovery_controller: str = "trajopt_swingup",
        rt_priority: int = 0, position_runs: int | None = None, previous: str | None = None) -> dict:
    """Rows: baseline vs current node (nominal plant and driver, idle and with hogs), then with the current
    node a position-only driver at 200 Hz, and the recovery tries (controller restart with SIGKILL
    mid-swing, simulator reset under a running controller) with two hogs."""
    runs = runs or 1
    duration = duration or (6.0 if QUICK else 8.0)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_rt_baseline_"))
    cmds = {"current": [benchlib.executable("cartpend_control", "controller")]}
    base = baseline_command(tmp)
    if base is not None:
        cmds["baseline"] = base
    trees = {}
    if previous:
        cmds["previous"] = cmds["current"]
        trees["previous"] = previous_tree(previous, tmp)
    rows = []
    domain = [150 + os.getpid() % 50]

    def one(name, **kw):
        domain[0] = 150 + (domain[0] - 149) % 50
        try:
            row = closed_loop(cmds[name], domain=domain[0], rt_priority=rt_priority, pythonpath=trees.get(name),
                              **kw)
        except RuntimeError as exc:
            row = {"success": False, "error": str(exc)[-300:]}
        return row

    for i in range(runs):
        for h in hogs:
            for drv in driver:
                for name in which:
                    if name not in cmds:
                        continue
                    row = one(name, driver_seed=(1000 + i) if drv else None, hogs=h, duration=duration,
                              controller=controller)
                    rows.append({"node": name, "plant": "driver" if drv else "nominal", "hogs": h, "run": i, **row})
                    print(json.dumps(rows[-1]), flush=True)
    extra_rows = []
    if extras:
        for i in range(runs if position_runs is None else position_runs):
            row = one("current", driver_seed=2000 + i, hogs=2, duration=duration, controller=controller,
                      position_only=True, extra_sim=["-p", "publish_rate:=200.0"])
            extra_rows.append({"case": "position-only 200 Hz driver", "hogs": 2, "run": i, **row})
            print(json.dumps(extra_rows[-1]), flush=True)
        tries = recovery_tries or (2 if QUICK else 3)     # the 10 per kind: --tries 10
        for kind in ("restart", "reset"):
            for i in range(tries):
                row = one("current", driver_seed=None, hogs=2, duration=7.0, controller=recovery_controller,
                          disturb=kind, disturb_at=0.6 + 0.1 * (i % 5))
                extra_rows.append({"case": f"{kind} mid-swing ({recovery_controller})", "hogs": 2, "run": i, **row})
                print(json.dumps(extra_rows[-1]), flush=True)
    return {"summary": _summarise(rows, ("node", "plant", "hogs")),
            "extras": _summarise(extra_rows, ("case", "hogs")) if extra_rows else [],
            "runs": rows + extra_rows, "baseline": BASELINE, "previous": previous, "duration_s": duration,
            "controller": controller,
            "realtime_priority": rt_priority,
            "load_note": "load1 per run in 'runs'; the machine is shared, so compare rows of the same run"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--hogs", default="0,2")
    ap.add_argument("--which", default="baseline,current")
    ap.add_argument("--driver", default="no,yes", help="no,yes: nominal plant and/or perturbed driver")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--json", type=pathlib.Path, default=None)
    ap.add_argument("--no-extras", action="store_true", help="skip the position-only and recovery rows")
    ap.add_argument("--tries", type=int, default=None, help="recovery tries per kind (default 10)")
    ap.add_argument("--controller", default="trajopt_swingup")
    ap.add_argument("--recovery-controller", default="trajopt_swingup",
                    help="the controller restarted / reset under (default: the lab default, which recovers "
                         "through replan_swingup)")
    ap.add_argument("--position-runs", type=int, default=None, help="position-only runs (default --runs)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority for both nodes (realtime_priority; 0: normal scheduling)")
    ap.add_argument("--previous", default=None, metavar="REV",
                    help="also run both nodes from git revision REV (row 'previous'; add it to --which)")
    a = ap.parse_args(argv)
    res = run(a.runs, tuple(int(h) for h in a.hogs.split(",")), tuple(a.which.split(",")),
              tuple(d == "yes" for d in a.driver.split(",")), a.duration, not a.no_extras, a.tries,
              a.controller, a.recovery_controller, a.rt_priority, a.position_runs, a.previous)
    sys.path.insert(0, str(HERE))
    from run_all import format_table
    print(format_table(res["summary"]))
    if res["extras"]:
        print(format_table(res["extras"]))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
