#!/usr/bin/env python3
"""Start-up of the nodes and the demo's wall time, against a bare rclpy node, in the same run.

time to first message
    From the start of a process (``subprocess.Popen``) to the first message a probe node of this
    process (already up, discovery settled) receives from it: a bare rclpy node that publishes
    JointState (``bare``: what any Python node costs here, DDS discovery included), the
    ``simulator`` (its first ``joint_states``) and the ``controller`` with the lab preset's default
    controller (its first ``controller/status``, and its first ``force_command`` answering the
    running simulator's states).  The three are measured in turn, ``RUNS`` times (3; 1 with
    ``CARTPEND_BENCH_QUICK=1``), warm caches; ratios are against the bare node of the same round.
demo
    ``cartpend demo`` (the lab preset, realtime, the GIF included) in a subprocess: its wall time, the
    simulated time it ran, and their ratio (the target is <= 2), from the run's summary.json.
    ``CARTPEND_BENCH_STARTUP_DEMO=0`` skips it.

Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST on a domain id of this run (170-199).
Runs alone (``python bench/bench_startup.py``) or from bench/run_all.py (``run() -> dict``).
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import benchlib

QUICK = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")
RUNS = 1 if QUICK else 3
TIMEOUT_S = 90.0
LAB = benchlib.CONFIG / "lab.yaml"

#: the bare node: rclpy, one JointState publisher at 100 Hz, nothing else
BARE = """
import rclpy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node("bare")
pub = node.create_publisher(JointState, "joint_states", 10)
def tick():
    msg = JointState(name=["cart_slider", "shoulder", "elbow"], position=[0.0] * 3, velocity=[0.0] * 3)
    msg.header.stamp = node.get_clock().now().to_msg()
    pub.publish(msg)
node.create_timer(0.01, tick)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
"""








class Probe:
    """A node that notes when the first message of each topic arrives (monotonic s)."""

    def __init__(self, domain: int):
        import rclpy
        from cartpend_msgs.msg import ControllerStatus, ForceCommand
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import JointState

        from cartpend_ros.executor import make_executor

        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("startup_probe", context=self.ctx)
        self.first: dict[str, float] = {}
        for topic, kind in (("joint_states", JointState), ("force_command", ForceCommand),
                            ("controller/status", ControllerStatus)):
            self.node.create_subscription(kind, topic, lambda _m, t=topic: self.first.setdefault(t, time.monotonic()),
                                          qos_profile_sensor_data)
        self.ex = make_executor(context=self.ctx)
        self.ex.add_node(self.node)

    def quiet(self, topic: str) -> None:
        """Wait until no process publishes ``topic`` (the previous one has left the graph), then forget
        its messages: a message still on its way must not count for the next process."""
        end = time.monotonic() + 15.0
        while self.node.count_publishers(topic) and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.05)
        self.spin(0.2)
        self.first.pop(topic, None)

    def wait(self, topic: str, since: float, proc: subprocess.Popen, log: pathlib.Path) -> float:
        """Seconds from ``since`` to the first ``topic`` message (counted from :meth:`quiet`)."""
        end = since + TIMEOUT_S
        while topic not in self.first:
            if proc.poll() is not None:
                raise RuntimeError(f"{topic}: the process exited ({proc.returncode}):\n{log.read_text()[-2000:]}")
            if time.monotonic() > end:
                raise RuntimeError(f"no {topic} within {TIMEOUT_S:g} s")
            self.ex.spin_once(timeout_sec=0.01)
        return self.first[topic] - since

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


def _start(cmd: list[str], env: dict, log: pathlib.Path) -> tuple[subprocess.Popen, float]:
    t0 = time.monotonic()
    return subprocess.Popen(cmd, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL), t0


def startup_round(probe: Probe, env: dict, logs: pathlib.Path, k: int) -> dict:
    """One round: bare node, simulator, controller (with the simulator running); seconds each."""
    params = ["--ros-args", "--params-file", str(LAB)]
    row = {"round": k}
    for topic in ("joint_states", "force_command", "controller/status"):
        probe.quiet(topic)
    bare, t0 = _start([sys.executable, "-c", BARE], env, logs / f"bare{k}.log")
    try:
        row["bare_s"] = probe.wait("joint_states", t0, bare, logs / f"bare{k}.log")
    finally:
        benchlib.stop(bare)
    probe.quiet("joint_states")
    sim, t0 = _start([benchlib.executable("cartpend_sim", "simulator"), *params], env, logs / f"sim{k}.log")
    try:
        row["simulator_s"] = probe.wait("joint_states", t0, sim, logs / f"sim{k}.log")
        probe.spin(0.5)
        ctrl, t0 = _start([benchlib.executable("cartpend_control", "controller"), *params], env, logs / f"ctrl{k}.log")
        try:
            row["controller_status_s"] = probe.wait("controller/status", t0, ctrl, logs / f"ctrl{k}.log")
            row["controller_command_s"] = probe.wait("force_command", t0, ctrl, logs / f"ctrl{k}.log")
            # when the default controller (built after the node is up) took over: its first status
            end = time.monotonic() + TIMEOUT_S
            text = ""
            while time.monotonic() < end and "switched to controller" not in text:
                probe.spin(0.1)
                text = (logs / f"ctrl{k}.log").read_text()
            row["controller_default_active_s"] = time.monotonic() - t0 if "switched to" in text else None
        finally:
            benchlib.stop(ctrl)
    finally:
        benchlib.stop(sim)
    b = row["bare_s"]
    row["simulator_x_bare"] = row["simulator_s"] / b
    row["controller_x_bare"] = row["controller_command_s"] / b
    return row


def demo_run(env: dict, logs: pathlib.Path) -> dict:
    out = logs / "demo"
    t0 = time.monotonic()
    proc = subprocess.run(["cartpend", "demo", "--out", str(out), "--domain-id", env["ROS_DOMAIN_ID"]],
                          env=env, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    (logs / "demo.log").write_text(proc.stdout + proc.stderr)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    lines = {k: None for k in ("simulator up", "controller up", "in control")}
    for line in proc.stdout.splitlines():
        for key in lines:
            if key in line and "(" in line and " s)" in line:
                lines[key] = float(line.rsplit("(", 1)[1].split(" s)")[0])
    sim_s = 10.0
    return {"status": proc.returncode, "wall_s": round(wall, 2), "simulated_s": sim_s,
            "wall_x_simulated": round(wall / sim_s, 2), "run_wall_s": summary.get("run_wall_s"),
            "simulator_up_s": lines["simulator up"], "controller_up_s": lines["controller up"],
            "swingup_in_control_s": lines["in control"],
            "tail_s": round(wall - (summary.get("run_wall_s") or 0.0) - (lines["in control"] or 0.0), 2),
            "time_to_upright_s": summary.get("time_to_upright_s")}


def run() -> dict:
    domain = 170 + os.getpid() % 30
    env = benchlib.local_env(domain)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    logs = pathlib.Path(tempfile.mkdtemp(prefix="bench_startup-"))
    load = os.getloadavg()[0]
    probe = Probe(domain)
    try:
        rows = [startup_round(probe, env, logs, k) for k in range(RUNS)]
    finally:
        probe.close()
    result = {"load_1min_before": round(load, 2), "domain_id": domain, "logs": str(logs), "first_message": rows}
    for key in ("bare_s", "simulator_s", "controller_command_s", "simulator_x_bare", "controller_x_bare"):
        vals = sorted(r[key] for r in rows)
        result[f"median_{key}"] = round(vals[len(vals) // 2], 3)
    if os.environ.get("CARTPEND_BENCH_STARTUP_DEMO", "1") != "0":
        result["demo"] = [demo_run(env, logs)]
    result["load_1min_after"] = round(os.getloadavg()[0], 2)
    return result


if __name__ == "__main__":
    import run_all
    res = run()
    run_all.print_result("bench_startup", res)
