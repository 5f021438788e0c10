#!/usr/bin/env python3
"""Benchmarks of the simulator node: real-time pacing and lockstep closed-loop throughput.

realtime
    The node (the same class, executor and spin loop as the ``simulator`` executable) at 1 kHz physics and
    500 Hz publishing on the lab rig, 60 s in all (10 s with ``CARTPEND_BENCH_QUICK=1``) per scheduler,
    the two realtime schedulers interleaved (``realtime_scheduler: thread`` then ``timer``, twice, half the
    time each, on a shared machine whose load drifts), each pair preceded by the OS floor of the moment (a
    bare Python thread sleeping to the same deadlines, no ROS); then the thread scheduler with
    ``realtime_priority: 20`` (SCHED_FIFO for the pacing thread, where the OS grants it) and both
    schedulers on the SingleThreadedExecutor.  Reported per run: the 1-minute load average, the
    real-time factor (simulated s per wall s over the run), the jitter of the publish period measured at
    the node's own publish instants (|period - 2 ms|: p50, p99, max), the steps dropped by slips, and the
    CPU share (process CPU time / wall time; the process holds only the simulator).
lockstep
    Closed-loop control periods per second with a trivial controller (a PD on the cart) answering every
    joint_states message over topics: simulator and controller in one process (one executor), and in two
    processes (the ``simulator`` executable plus the controller here), with rclpy's
    SingleThreadedExecutor and EventsExecutor.
lockstep paced (``max_realtime_factor``)
    The same one-process loop with ``max_realtime_factor`` 0 (unpaced), 0.5, 1 and 2: the measured
    real-time factor (simulated s per wall s over the run), the largest simulated time advanced in any
    100 ms of wall time (the bound is max_realtime_factor x (100 ms + the pacer's 20 ms slack) + one
    period) and the CPU share of the process.
step call
    The wall time of one ``simulator/step`` call of the largest request (2000 control periods, lockstep,
    a subscriber on joint_states), i.e. how long the executor is busy with it; and of a refused 100000.

Targets (issue 4): real-time factor 1.00 +- 0.01, p99 jitter <= 1 ms, lockstep >= 5,000 steps/s in one
process.  Every ROS participant runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain id of its
own.  Runs alone (``python bench/bench_simulator.py``) or from bench/run_all.py (``run() -> dict``).
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time

from cartpend_bringup.presets import load_preset

QUICK = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")
REALTIME_S = 10.0 if QUICK else 60.0
LOCKSTEP_S = 3.0 if QUICK else 8.0

#: the lab preset (config/lab.yaml): every plant.* parameter and the simulator settings benched here
_LAB_FLAT = load_preset("lab")[1]
LAB = {k: v for k, v in _LAB_FLAT.items() if k.startswith("plant.")}
LAB.update({k: _LAB_FLAT[k] for k in ("force_limit", "rail_length", "physics_rate", "publish_rate", "command_timeout")})


def _isolate() -> int:
    """LOCALHOST discovery and a domain id of this run (set before any ROS participant exists)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    domain = 1 + (os.getpid() * 7 + 13) % 100
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    return domain


_next_domain = [0]


def _domain() -> int:
    _next_domain[0] += 1
    return 1 + (int(os.environ["ROS_DOMAIN_ID"]) + _next_domain[0]) % 100


def _params(extra):
    from rclpy.parameter import Parameter
    out = []
    for k, v in {**LAB, **extra}.items():
        out.append(Parameter(k, value=[float(x) for x in v] if isinstance(v, list) else v))
    return out


def _executor(kind, context):
    import rclpy.executors
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    return rclpy.executors.SingleThreadedExecutor(context=context)


def _context(domain):
    import rclpy
    import rclpy.context
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    return ctx


def _percentiles(values):
    import numpy as np
    v = np.asarray(values)
    return float(np.percentile(v, 50)), float(np.percentile(v, 99)), float(v.max())


# ------------------------------------------------------------------------------------------ realtime
def bench_realtime(kind="events", seconds=REALTIME_S, priority=0, scheduler="thread") -> dict:
    import numpy as np
    from cartpend_sim.nodes.simulator import Simulator
    from cartpend_sim.reports import PUBLISH_LOG_SIZE

    ctx = _context(_domain())
    policy = os.sched_getscheduler(0), os.sched_getparam(0)
    sim = Simulator(context=ctx, parameter_overrides=_params({"mode": "realtime", "realtime_priority": priority,
                                                              "realtime_scheduler": scheduler}))
    executor = _executor(kind, ctx)
    executor.add_node(sim)
    # warm up (numba cache load, discovery), then measure from a clean mark
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
    n0, sim_t0, slipped0 = sim.report.publishes.count, sim.core.time, sim.mode.schedule.slipped
    wall0, cpu0 = time.monotonic(), _cpu()
    t_end = wall0 + seconds
    while time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
    wall1, cpu1 = time.monotonic(), _cpu()
    n1, sim_t1 = sim.report.publishes.count, sim.core.time
    slipped = sim.mode.schedule.slipped - slipped0
    granted = sim.sched_fifo_granted
    sim.destroy_node()
    executor.shutdown()
    ctx.try_shutdown()
    os.sched_setscheduler(0, *policy)   # back to normal scheduling for the other benchmarks
    count = n1 - n0
    assert count < PUBLISH_LOG_SIZE, "run longer than the publish log; raise PUBLISH_LOG_SIZE"
    idx = np.arange(n0, n1) % PUBLISH_LOG_SIZE
    periods_ms = np.diff(sim.report.publishes.instants[idx]) * 1e-6
    jitter = np.abs(periods_ms - 2.0)
    p50, p99, mx = _percentiles(jitter)
    return {"scheduler": scheduler, "executor": kind, "priority_asked": priority,
            "sched_fifo": priority if granted else 0, "load_1min": round(os.getloadavg()[0], 2),
            "seconds": round(wall1 - wall0, 2), "publishes": count,
            "real_time_factor": (sim_t1 - sim_t0) / (wall1 - wall0),
            "period_ms_p50": float(np.median(periods_ms)),
            "jitter_ms_p50": p50, "jitter_ms_p99": p99, "jitter_ms_max": mx,
            "late_over_1ms": int(np.sum(jitter > 1.0)), "slipped_steps": int(slipped),
            "cpu_share": (cpu1 - cpu0) / (wall1 - wall0)}


def bench_bare_sleep(seconds) -> dict:
    """The floor the OS gives: a bare Python thread (no ROS, no physics) sleeping to absolute 2 ms deadlines
    with ``sleep_until_ns``, as the pacing thread does, its instants measured like the node's."""
    import threading
    import numpy as np
    from cartpend_sim.pacing import sleep_until_ns
    from cartpend_sim.nodes.simulator import PACING_SPIN_NS
    instants = []

    def loop():
        t0 = time.monotonic_ns()
        for k in range(1, int(seconds * 500) + 1):
            sleep_until_ns(t0 + k * 2_000_000, PACING_SPIN_NS)
            instants.append(time.monotonic_ns())
    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    periods_ms = np.diff(instants) * 1e-6
    jitter = np.abs(periods_ms - 2.0)
    p50, p99, mx = _percentiles(jitter)
    return {"scheduler": "bare sleep (no ROS)", "executor": "-", "priority_asked": 0, "sched_fifo": 0,
            "load_1min": round(os.getloadavg()[0], 2), "seconds": seconds, "publishes": len(instants),
            "real_time_factor": float("nan"), "period_ms_p50": float(np.median(periods_ms)),
            "jitter_ms_p50": p50, "jitter_ms_p99": p99, "jitter_ms_max": mx,
            "late_over_1ms": int(np.sum(jitter > 1.0)), "slipped_steps": 0, "cpu_share": float("nan")}


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ------------------------------------------------------------------------------------------ lockstep
class _Controller:
    """Trivial controller: a PD on the cart position, answering every state with its stamp."""

    def __init__(self, node):
        from cartpend_msgs.msg import ForceCommand
        from sensor_msgs.msg import JointState
        self.count = 0
        self.cmd = ForceCommand()
        self.pub = node.create_publisher(ForceCommand, "force_command", 10)
        node.create_subscription(JointState, "joint_states", self.on_state, 10)

    def on_state(self, msg):
        self.count += 1
        self.cmd.header.stamp = msg.header.stamp
        self.cmd.force = -20.0 * msg.position[0] - 5.0 * msg.velocity[0]
        self.pub.publish(self.cmd)


def _measure(executor, ctrl, seconds):
    t_end = time.monotonic() + 20.0
    while ctrl.count < 20 and time.monotonic() < t_end:   # started and warm
        executor.spin_once(timeout_sec=0.05)
    if ctrl.count < 20:
        raise RuntimeError("the lockstep loop did not start (no joint_states answered)")
    c0, w0 = ctrl.count, time.monotonic()
    w_end = w0 + seconds
    while time.monotonic() < w_end:
        executor.spin_once(timeout_sec=0.05)
    return (ctrl.count - c0) / (time.monotonic() - w0)


def bench_lockstep_one_process(kind, seconds=LOCKSTEP_S) -> float:
    import rclpy.node
    from cartpend_sim.nodes.simulator import Simulator
    ctx = _context(_domain())
    sim = Simulator(context=ctx, parameter_overrides=_params({"mode": "lockstep", "command_timeout": 5.0}))
    node = rclpy.node.Node("bench_controller", context=ctx)
    ctrl = _Controller(node)
    executor = _executor(kind, ctx)
    executor.add_node(sim)
    executor.add_node(node)
    try:
        return _measure(executor, ctrl, seconds)
    finally:
        executor.shutdown()
        node.destroy_node()
        sim.destroy_node()
        ctx.try_shutdown()


def bench_lockstep_two_processes(kind, seconds=LOCKSTEP_S) -> float:
    import rclpy.node
    exe = shutil.which("simulator")
    if exe is None:
        raise RuntimeError("the simulator executable is not on PATH: run after '. ./env.sh'")
    domain = _domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               CARTPEND_EXECUTOR="single" if kind == "single" else "events")
    args = [exe, "--ros-args", "-p", "mode:=lockstep", "-p", "command_timeout:=5.0"]
    for k, v in LAB.items():
        args += ["-p", f"{k}:={v}"]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = _context(domain)
    node = rclpy.node.Node("bench_controller", context=ctx)
    ctrl = _Controller(node)
    executor = _executor(kind, ctx)
    executor.add_node(node)
    try:
        return _measure(executor, ctrl, seconds)
    finally:
        executor.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------------------------------------ paced lockstep
class _TimedController(_Controller):
    """The PD controller, also recording (monotonic ns, stamp ns) of every state it answers."""

    def __init__(self, node):
        super().__init__(node)
        self.log = []

    def on_state(self, msg):
        self.log.append((time.monotonic_ns(), msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec))
        super().on_state(msg)


def bench_lockstep_paced(max_rtf, seconds=LOCKSTEP_S, kind="events") -> dict:
    import numpy as np
    import rclpy.node
    from cartpend_sim.nodes.simulator import Simulator
    from cartpend_sim.scheduling import PACER_SLACK_NS
    ctx = _context(_domain())
    sim = Simulator(context=ctx, parameter_overrides=_params({"mode": "lockstep", "command_timeout": 5.0,
                                                               "max_realtime_factor": float(max_rtf)}))
    node = rclpy.node.Node("bench_controller", context=ctx)
    ctrl = _TimedController(node)
    executor = _executor(kind, ctx)
    executor.add_node(sim)
    executor.add_node(node)
    try:
        cpu0 = _cpu()
        rate = _measure(executor, ctrl, seconds)
        cpu = _cpu() - cpu0
    finally:
        sim.stop_pacing()
        executor.shutdown()
        node.destroy_node()
        sim.destroy_node()
        ctx.try_shutdown()
    log = np.array(ctrl.log[20:], dtype=np.int64)
    wall, stamp = log[:, 0], log[:, 1]
    rtf = float((stamp[-1] - stamp[0]) / (wall[-1] - wall[0]))
    window = 100_000_000
    ends = np.searchsorted(wall, wall + window, side="right") - 1
    advance_ms = float((stamp[ends] - stamp).max() * 1e-6)
    period_ms = 1e3 / LAB["publish_rate"]
    bound_ms = max_rtf * (window + PACER_SLACK_NS) * 1e-6 + period_ms if max_rtf > 0 else float("nan")
    return {"max_realtime_factor": max_rtf, "executor": kind, "load_1min": round(os.getloadavg()[0], 2),
            "seconds": seconds, "steps_per_s": rate, "real_time_factor": rtf,
            "max_sim_ms_in_100ms_wall": advance_ms, "bound_ms": bound_ms,
            "within_bound": bool(max_rtf == 0 or advance_ms <= bound_ms),
            "cpu_share": cpu / seconds}


def bench_step_call(kind="events") -> dict:
    import rclpy.node
    from cartpend_msgs.srv import Step
    from cartpend_sim.nodes.simulator import Simulator
    from std_srvs.srv import SetBool
    ctx = _context(_domain())
    sim = Simulator(context=ctx, parameter_overrides=_params({"mode": "lockstep", "command_timeout": 5.0}))
    node = rclpy.node.Node("bench_listener", context=ctx)
    from sensor_msgs.msg import JointState
    node.create_subscription(JointState, "joint_states", lambda msg: None, 10)
    executor = _executor(kind, ctx)
    executor.add_node(sim)
    executor.add_node(node)
    try:
        sim._on_pause(SetBool.Request(data=True), SetBool.Response())
        most = sim.mode.max_step_request()
        t0 = time.perf_counter()
        ok = sim._on_step(Step.Request(steps=most), Step.Response()).success
        t_most = time.perf_counter() - t0
        t0 = time.perf_counter()
        refused = not sim._on_step(Step.Request(steps=100_000), Step.Response()).success
        t_refused = time.perf_counter() - t0
    finally:
        executor.shutdown()
        node.destroy_node()
        sim.destroy_node()
        ctx.try_shutdown()
    return {"steps": most, "succeeded": ok, "call_s": t_most, "sim_s": most / LAB["publish_rate"],
            "refused_100000": refused, "refusal_s": t_refused, "load_1min": round(os.getloadavg()[0], 2)}


def run_pacing() -> dict:
    """The rows of the paced lockstep and the step call (also run alone: ``--only pacing``)."""
    paced = []
    for rtf in (0.0, 0.5, 1.0, 2.0):
        try:
            paced.append(bench_lockstep_paced(rtf))
        except Exception as exc:  # report, keep going
            paced.append({"max_realtime_factor": rtf, "error": f"{type(exc).__name__}: {exc}"})
    return {"lockstep_paced": paced, "step_call": bench_step_call()}


# ------------------------------------------------------------------------------------------ entry
def run() -> dict:
    _isolate()
    load = os.getloadavg()
    # the two realtime schedulers interleaved (the machine is shared: its load drifts during the run)
    realtime = []
    for _ in range(2):   # 2 x half the time each, with the OS floor of the same moment
        realtime.append(bench_bare_sleep(min(REALTIME_S / 4, 10.0)))
        for scheduler in ("thread", "timer"):
            realtime.append(bench_realtime("events", REALTIME_S / 2, scheduler=scheduler))
    realtime += [bench_realtime("events", REALTIME_S / 2, priority=20, scheduler="thread"),
                 bench_realtime("single", min(REALTIME_S, 10.0) / 2, scheduler="thread"),
                 bench_realtime("single", min(REALTIME_S, 10.0) / 2, scheduler="timer")]
    lockstep = []
    for where, fn in (("one process", bench_lockstep_one_process), ("two processes", bench_lockstep_two_processes)):
        for kind in ("events", "single"):
            try:
                rate = fn(kind)
                lockstep.append({"case": where, "executor": kind, "steps_per_s": rate})
            except Exception as exc:  # report, keep going
                lockstep.append({"case": where, "executor": kind, "steps_per_s": float("nan"),
                                 "error": f"{type(exc).__name__}: {exc}"})
    # the targets are judged on the default configuration (thread scheduler, events, no SCHED_FIFO): its worst run
    default = [r for r in realtime if r["scheduler"] == "thread" and r["executor"] == "events" and not r["sched_fifo"]
               and r["priority_asked"] == 0]
    best = max(default, key=lambda r: r["jitter_ms_p99"])
    one = [r["steps_per_s"] for r in lockstep if r["case"] == "one process" and r["executor"] == "events"][0]
    pacing = run_pacing()
    return {
        **pacing,
        "quick": QUICK,
        "load_average_1_5_15": [round(v, 2) for v in load],
        "cpu_count": os.cpu_count(),
        "realtime": realtime,
        "lockstep": lockstep,
        "targets": [
            {"figure": "real-time factor", "target": "1.00 +- 0.01", "measured": round(best["real_time_factor"], 4),
             "met": abs(best["real_time_factor"] - 1.0) <= 0.01},
            {"figure": "p99 publish jitter (ms)", "target": "<= 1", "measured": round(best["jitter_ms_p99"], 3),
             "met": best["jitter_ms_p99"] <= 1.0},
            {"figure": "lockstep steps/s, one process", "target": ">= 5000", "measured": round(one),
             "met": one >= 5000},
        ],
    }


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from run_all import print_result
    if "--only" in sys.argv and sys.argv[sys.argv.index("--only") + 1] == "pacing":
        _isolate()
        result = {"quick": QUICK, "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()], **run_pacing()}
    else:
        result = run()
    print_result("bench_simulator", result)
    if "--json" in sys.argv:
        print(json.dumps(result, indent=2))
