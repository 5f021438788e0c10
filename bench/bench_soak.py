#!/usr/bin/env python3
"""Soak: the simulator, the controller and the recorder as processes, in real time, under a command flood
and a parameter storm; no crash, bounded memory, a complete bag.

    python bench/bench_soak.py                 # 60 s (what `make bench` runs)
    python bench/bench_soak.py --minutes 10    # the full soak

Processes (the installed executables, lab preset, a namespace of this run's own, LOCALHOST discovery, the
caller's ROS_DOMAIN_ID or one derived from the pid, never 0): ``simulator`` (realtime), ``controller``
(``lqr_hanging``), ``cartpend record`` of the namespace's topics, and

* a **command flood**, a process of its own (``--flood-child``): ``force_command`` at ``FLOOD_HZ`` (random
  forces, 1 in 10 NaN, +-inf or 1e308), each marked ``header.frame_id = "flood"`` and counted by its
  publisher (a history deep enough that a slow reader does not lose them at the writer; before it exits
  it waits until every reader has acknowledged every message);
* a **parameter storm** from this process: ``STORM_HZ`` random runtime parameter changes through the
  ``set_parameters`` services of both nodes, valid ones and invalid ones (NaN, inf, 1e308, negative, wrong
  types, unknown names); every answer is counted (accepted / refused) and a refusal must give a reason;
* a **probe** in this process taking the nodes' topics (reliable, deep, raw, in a thread of its own): the
  header stamps, and the publishers' sequence numbers, which count what each node published; when the
  simulator reports a halt (a non-finite state after an absurd plant value it accepted) the soak restores
  the preset's plant values and resets it, at most once a second, as an operator would.

Pass: both nodes and the recorder alive until the end and exiting 0 on SIGINT, no traceback and no
``[FATAL]`` in their output; no invalid value accepted and every refusal with a reason; RSS growth
(VmRSS from /proc, median of the last three samples minus the median of the first three after the
warm-up, a fifth of the run but at least 20 s and at most half of it) under 5 MB for each process; the bag
complete (readable, metadata.yaml) with exactly the flood messages the publisher counted, and for every node topic every
message published from the recorder's first one on (the writer's last sequence number, seen by the probe
and the recorder, minus those published before discovery matched the recorder with it), the recorder
reporting no loss (no gap in the sequence numbers, ``cartpend.record.loss`` in metadata.yaml), and every
message the probe saw (header stamps) in the bag.

Returns the usual ``run() -> dict`` of bench/run_all.py: ``processes`` (RSS rows), ``topics`` (count rows),
``storm`` and ``checks``.  ``python bench/bench_soak.py`` prints the tables and writes
bench/results/soak.json.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import random
import shutil
import signal
import statistics
from collections import Counter
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
FLOOD_HZ = 3000.0
STORM_HZ = 20.0
SAMPLE_S = 2.0            # RSS sampling period
RSS_LIMIT_MB = 5.0
NODE_TOPICS = ("joint_states", "tip_position", "simulator/status", "controller/status")


def _isolate() -> int:
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    given = os.environ.get("ROS_DOMAIN_ID", "")
    domain = int(given) if given.isdigit() and int(given) != 0 else 1 + (os.getpid() * 7 + 29) % 100
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    return domain


def _rss_mb(pid: int) -> float:
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s (/proc/PID/stat)."""
    try:
        fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def _udp_socket_drops(pid: int) -> int:
    """Datagrams the kernel dropped at the UDP sockets of process ``pid`` because their receive buffer was
    full (the ``drops`` column of /proc/net/udp for the socket inodes in /proc/PID/fd); -1 if unreadable."""
    try:
        inodes = set()
        for fd in pathlib.Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        drops = 0
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                lines = pathlib.Path(table).read_text().splitlines()[1:]
            except OSError:
                continue
            for line in lines:
                f = line.split()
                if len(f) >= 13 and f[9] in inodes:
                    drops += int(f[12])
        return drops
    except OSError:
        return -1


def _udp_rcvbuf_errors() -> int:
    """The machine's UDP RcvbufErrors counter (/proc/net/snmp): datagrams dropped at full receive buffers."""
    try:
        rows = [ln.split() for ln in pathlib.Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
        return int(rows[1][rows[0].index("RcvbufErrors")])
    except (OSError, IndexError, ValueError):
        return -1


def _die_with_parent():
    """preexec_fn of every process the soak starts: SIGINT when the soak process dies, however it dies
    (prctl PR_SET_PDEATHSIG), so that a soak killed or crashed leaves nothing running."""
    _LIBC.prctl(1, int(signal.SIGINT))


try:
    import ctypes
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:          # not Linux: no parent-death signal
    _LIBC = None


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _cdr_stamp_ns(data: bytes) -> int:
    """header.stamp (ns) of a serialised message that starts with a std_msgs/Header (little-endian CDR)."""
    if data[1] != 1:
        raise ValueError("not little-endian CDR")
    return int.from_bytes(data[4:8], "little", signed=True) * 1_000_000_000 + int.from_bytes(data[8:12], "little")


def _cdr_frame_id(data: bytes) -> str:
    """header.frame_id of a serialised message that starts with a std_msgs/Header (little-endian CDR)."""
    n = int.from_bytes(data[12:16], "little")
    return bytes(data[16:16 + max(0, n - 1)]).decode("utf-8", "replace")


def _unused(_data) -> None:
    raise AssertionError("a probe subscription was spun by an executor")


class _TakeThread:
    """Takes every message of ``subs`` ({topic: raw subscription of a node in no executor}) in a thread of
    its own, all that is queued at each wake-up, and calls ``on_msg(bytes, message_info, topic)``: far less
    work per message than an executor callback, so the probe keeps up on a loaded machine."""

    def __init__(self, context, subs: dict, on_msg):
        import threading

        self._context, self._subs, self._on_msg = context, subs, on_msg
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="soak-probe", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        wait_set = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, self._context.handle)
        while not self._stop.is_set():
            wait_set.clear_entities()
            for sub in self._subs.values():
                wait_set.add_subscription(sub.handle)
            wait_set.wait(50_000_000)
            ready = set(wait_set.get_ready_entities("subscription"))
            for topic, sub in self._subs.items():
                if sub.handle.pointer not in ready:
                    continue
                with sub.handle:
                    while (got := sub.handle.take_message(sub.msg_type, True)) is not None:
                        self._on_msg(got[0], got[1], topic)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


# ---- the command flood, a process of its own ---------------------------------------------------------
def _flood_child(ns: str, seed: int) -> int:
    """Publish ForceCommand on ``ns``/force_command at FLOOD_HZ until SIGINT/SIGTERM; print ``ready`` once
    the recorder and the simulator are matched, and at the end one JSON line: sent, nonfinite, all_acked.

    The publisher's history holds 20000 messages (7 s at 3 kHz): a reliable writer keeps each until every
    matched reader has acknowledged it, so a starved recorder loses nothing here; before exiting it waits
    until everything is acknowledged (``wait_for_all_acked``)."""
    import rclpy
    import rclpy.node
    from cartpend_msgs.msg import ForceCommand
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    stop = {"now": False}

    def on_signal(_signum, _frame):
        stop["now"] = True
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.node.Node("soak_flood", namespace=ns)
    pub = node.create_publisher(ForceCommand, "force_command",
                                QoSProfile(depth=20000, history=HistoryPolicy.KEEP_LAST,
                                           reliability=ReliabilityPolicy.RELIABLE))
    end = time.monotonic() + 120.0
    while pub.get_subscription_count() < 2 and time.monotonic() < end and not stop["now"]:
        time.sleep(0.02)
    if pub.get_subscription_count() < 2:
        print(f"the flood publisher matched {pub.get_subscription_count()} of 2 subscriptions", flush=True)
        return 1
    time.sleep(1.0)                 # discovery matches each side on its own: let the readers match us too
    print("ready", flush=True)
    rng = random.Random(seed)
    sent = nonfinite = 0
    period = 1.0 / FLOOD_HZ
    next_t = time.monotonic()
    msg = ForceCommand()
    msg.header.frame_id = "flood"
    while not stop["now"]:
        if rng.random() < 0.1:
            msg.force = rng.choice([math.nan, math.inf, -math.inf, 1e308])
            nonfinite += 1
        else:
            msg.force = rng.gauss(0.0, 30.0)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(sent, 1_000_000_000)
        pub.publish(msg)
        sent += 1
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0.0005:
            time.sleep(delay)
        elif delay < -0.1:              # far behind (a busy machine): do not burst to catch up
            next_t = time.monotonic()
    acked = pub.wait_for_all_acked(Duration(seconds=60))
    print(json.dumps({"sent": sent, "nonfinite": nonfinite, "all_acked": bool(acked)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _stop_flood(proc) -> dict:
    """SIGINT to the flood process; its counts (``sent`` -1 if it gave none) and exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
    result = {"sent": -1, "nonfinite": -1, "all_acked": None}
    for line in (out or "").splitlines():
        if line.startswith("{"):
            result.update(json.loads(line))
    result["exit"] = proc.returncode
    return result


# ---- the parameter storm ---------------------------------------------------------------------------
def _storm_choices(rng: random.Random):
    """(node, name, value) of one random change: about half valid, half invalid."""
    # invalid for every parameter below (NaN, infinities, absurd magnitudes, negatives, wrong types)
    bad_numbers = [math.nan, math.inf, -math.inf, 1e308, -1e308, -1.0]
    sim_valid = [("force_limit", lambda: rng.uniform(20.0, 40.0)),
                 ("command_timeout", lambda: rng.uniform(0.05, 0.5)),
                 ("sensor_noise_std", lambda: rng.uniform(0.0, 1e-3)),
                 ("end_stops", lambda: True)]
    sim_invalid = ["force_limit", "command_timeout", "sensor_noise_std", "rail_length", "command_delay",
                   "plant.cart_mass", "plant.bob_mass", "plant.gravity", "plant.foo", "status_rate"]
    ctl_valid = [("controller", lambda: "lqr_hanging")]
    ctl_invalid = ["controller", "control_rate", "force_limit", "state_timeout", "jump_threshold", "no_such"]
    kind = rng.random()
    if kind < 0.3:
        name, value = rng.choice(sim_valid)
        return "simulator", name, value(), True
    if kind < 0.4:
        name, value = rng.choice(ctl_valid)
        return "controller", name, value(), True
    node, names = ("simulator", sim_invalid) if kind < 0.75 else ("controller", ctl_invalid)
    name = rng.choice(names)
    value = rng.choice(bad_numbers + ["a string", [1.0, 2.0], "no_such_controller"])
    if name == "controller" and not isinstance(value, str):
        value = "no_such_controller"
    return node, name, value, False


def _parameter_msg(name, value):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue

    v = ParameterValue()
    if isinstance(value, bool):
        v.type, v.bool_value = ParameterType.PARAMETER_BOOL, value
    elif isinstance(value, float):
        v.type, v.double_value = ParameterType.PARAMETER_DOUBLE, value
    elif isinstance(value, str):
        v.type, v.string_value = ParameterType.PARAMETER_STRING, value
    elif isinstance(value, list):
        v.type, v.double_array_value = ParameterType.PARAMETER_DOUBLE_ARRAY, value
    return Parameter(name=name, value=v)


# ---- the run ---------------------------------------------------------------------------------------
def soak(seconds: float = 60.0, seed: int = 12, out_dir: pathlib.Path | None = None) -> dict:
    """Run the soak (see the module docstring); whatever happens, no process it started outlives it."""
    procs: dict[str, subprocess.Popen] = {}
    try:
        return _soak(seconds, seed, out_dir, procs)
    finally:
        _stop_all(procs)


def _stop_all(procs: dict) -> None:
    """SIGINT, then SIGKILL after 10 s, to every started process (its session) that still runs."""
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except OSError:
                pass
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except OSError:
                pass
            p.wait(timeout=10)


def _soak(seconds: float, seed: int, out_dir: pathlib.Path | None, procs: dict) -> dict:
    domain = _isolate()
    import rclpy
    import rclpy.context
    import rclpy.node
    from cartpend_msgs.msg import ControllerStatus, SimulatorStatus
    from cartpend_msgs.srv import Reset
    from geometry_msgs.msg import PointStamped
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from cartpend_bringup import presets
    from cartpend_bringup.cli import node_executable
    from rclpy.serialization import deserialize_message

    from cartpend_bringup.bags import bag_loss
    from cartpend_bringup.sequence_gaps import SequenceGaps

    rng = random.Random(seed)
    ns = f"/soak_{os.getpid()}"
    lab = str(presets.preset_path("lab"))
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="cartpend_soak_")) if out_dir is None else out_dir
    bag = tmp / "bag"
    env = dict(os.environ, PYTHONUNBUFFERED="1", FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    logs = {name: open(tmp / f"{name}.log", "w+") for name in ("simulator", "controller", "recorder", "flood")}

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.node.Node("soak_probe", context=ctx, namespace=ns)
    deep = QoSProfile(depth=20000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    # the probe: raw messages (the stamp read from the CDR bytes, nothing decoded but the simulator's
    # status) with the publisher's sequence numbers, which count what each node published
    seen = {t: [] for t in NODE_TOPICS}
    seen_seq = {t: [] for t in NODE_TOPICS}       # the publisher's sequence number of each of them
    probe_gaps = {t: SequenceGaps() for t in NODE_TOPICS}
    halted = {"now": False}
    kinds = {"joint_states": JointState, "tip_position": PointStamped, "simulator/status": SimulatorStatus,
             "controller/status": ControllerStatus}

    def on_msg(data, info, t):
        seq = info.get("publication_sequence_number")
        seen[t].append(_cdr_stamp_ns(data))
        seen_seq[t].append(seq)
        probe_gaps[t].add(seq, info.get("source_timestamp") or None, 1)
        if t == "simulator/status":
            halted["now"] = bool(deserialize_message(data, SimulatorStatus).halted)
    probe_node = rclpy.node.Node("soak_probe_topics", context=ctx, namespace=ns)   # in no executor
    probe = _TakeThread(ctx, {t: probe_node.create_subscription(k, t, _unused, deep, raw=True)
                              for t, k in kinds.items()}, on_msg)
    clients = {n: node.create_client(SetParameters, f"{ns}/{n}/set_parameters") for n in ("simulator", "controller")}
    reset_client = node.create_client(Reset, f"{ns}/simulator/reset")
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)

    topics = [f"{ns}/{t}" for t in (*NODE_TOPICS, "force_command")]
    procs["recorder"] = subprocess.Popen([node_executable("cartpend_bringup", "cartpend"), "record", "-o", str(bag),
                                          "--quiet", *topics], env=env, stdout=logs["recorder"],
                                         stderr=subprocess.STDOUT, start_new_session=True,
                                         preexec_fn=_die_with_parent if _LIBC is not None else None)

    def spin_until(pred, timeout):
        end = time.monotonic() + timeout
        while not pred() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        return pred()

    # the recorder subscribes to the named topics at once: wait until it is in the graph with them
    if not spin_until(lambda: sum(1 for _n, _ns in node.get_node_names_and_namespaces()
                                  if _n.startswith("cartpend_record_") and _n.endswith("_recorder")) >= 1, 60.0):
        raise RuntimeError("the recorder did not start")
    common = ["--ros-args", "--params-file", lab, "-r", f"__ns:={ns}"]
    procs["simulator"] = subprocess.Popen([node_executable("cartpend_sim", "simulator"), *common],
                                          env=env, stdout=logs["simulator"], stderr=subprocess.STDOUT,
                                          start_new_session=True,
                                         preexec_fn=_die_with_parent if _LIBC is not None else None)
    procs["controller"] = subprocess.Popen([node_executable("cartpend_control", "controller"), *common,
                                            "-p", "controller:=lqr_hanging"], env=env, stdout=logs["controller"],
                                           stderr=subprocess.STDOUT, start_new_session=True,
                                         preexec_fn=_die_with_parent if _LIBC is not None else None)
    if not spin_until(lambda: all(seen[t] for t in NODE_TOPICS) and all(c.service_is_ready()
                                                                           for c in clients.values()), 120.0):
        raise RuntimeError(f"the nodes did not start: {[(t, len(v)) for t, v in seen.items()]}")

    # the flood: a process of its own (this one's Python thread would compete with the probe and the storm)
    procs["flood"] = subprocess.Popen([sys.executable, str(pathlib.Path(__file__).resolve()), "--flood-child", ns,
                                       "--seed", str(seed + 1)], env=env, stdout=subprocess.PIPE,
                                      stderr=logs["flood"], text=True, start_new_session=True,
                                         preexec_fn=_die_with_parent if _LIBC is not None else None)
    ready = procs["flood"].stdout.readline().strip()
    if ready != "ready":
        raise RuntimeError(f"the flood process did not start: {ready!r}")
    storm = {"sent": 0, "accepted": 0, "refused": 0, "refused_without_reason": 0, "unanswered": 0,
             "invalid_accepted": 0, "halts_reset": 0}
    reset_pending = None
    next_reset = 0.0
    lab_plant = {k: v for k, v in presets.load_preset("lab")[1].items()
                 if k in ("plant.cart_mass", "plant.bob_mass", "plant.gravity")}
    invalid_accepted = []
    pending = []
    rss = {name: [] for name in procs}
    t0 = time.monotonic()
    warmup = min(max(20.0, seconds / 5.0), seconds / 2.0)   # a short run keeps half for the RSS trend
    next_storm, next_sample = t0, t0
    died = {}
    rcvbuf_errors_start = _udp_rcvbuf_errors()
    try:
        while time.monotonic() - t0 < seconds:
            executor.spin_once(timeout_sec=0.005)
            now = time.monotonic()
            if now >= next_storm:
                next_storm += 1.0 / STORM_HZ
                target, name, value, valid = _storm_choices(rng)
                req = SetParameters.Request(parameters=[_parameter_msg(name, value)])
                pending.append((clients[target].call_async(req), now, target, name, value, valid))
                storm["sent"] += 1
            for item in list(pending):
                fut, sent_at, target, name, value, valid = item
                if fut.done():
                    pending.remove(item)
                    res = fut.result().results[0]
                    if res.successful:
                        storm["accepted"] += 1
                        if not valid:
                            storm["invalid_accepted"] += 1
                            invalid_accepted.append(f"{target} {name}={value!r}")
                    else:
                        storm["refused"] += 1
                        if not res.reason.strip():
                            storm["refused_without_reason"] += 1
                elif now - sent_at > 10.0:
                    pending.remove(item)
                    storm["unanswered"] += 1
            # a halted simulator (a non-finite state after an accepted absurd value) is reset, as an
            # operator would, so that the soak keeps its message flow
            if halted["now"] and (reset_pending is None or reset_pending.done()) and now >= next_reset:
                # the plant parameters back to the preset's, then the reset
                restore = SetParameters.Request(parameters=[_parameter_msg(k, float(v)) for k, v in lab_plant.items()])
                fut = clients["simulator"].call_async(restore)
                spin_until(fut.done, 10.0)
                halted["now"] = False
                reset_pending = reset_client.call_async(Reset.Request(use_initial_state=True))
                storm["halts_reset"] += 1
                next_reset = now + 1.0
            if now >= next_sample:
                next_sample += SAMPLE_S
                for name, p in procs.items():
                    if p.poll() is not None and name not in died:
                        died[name] = (round(now - t0, 1), p.returncode)
                    rss[name].append((now - t0, _rss_mb(p.pid)))
            if died:
                break
    finally:
        elapsed = time.monotonic() - t0
        cpu = {name: _cpu_s(p.pid) for name, p in procs.items()}
        udp_drops = {name: _udp_socket_drops(p.pid) for name, p in procs.items()}
        probe_drops = _udp_socket_drops(os.getpid())
        rcvbuf_errors = _udp_rcvbuf_errors() - rcvbuf_errors_start
        flood = _stop_flood(procs["flood"])
    codes = {"flood": flood["exit"]}
    load = os.getloadavg()[0]
    # answers still due (a request arriving during a node's shutdown is another test: not this soak's)
    spin_until(lambda: all(f.done() for f, *_ in pending), 10.0)
    # the flood is over: the nodes stop first, the probe drains, then the recorder closes the bag
    for name in ("controller", "simulator"):
        p = procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name in ("controller", "simulator"):
        try:
            codes[name] = procs[name].wait(timeout=30)
        except subprocess.TimeoutExpired:
            procs[name].kill()
            codes[name] = "killed after 30 s"
    last = -1
    while sum(map(len, seen.values())) != last:
        last = sum(map(len, seen.values()))
        spin_until(lambda: False, 1.0)
    time.sleep(1.0)
    procs["recorder"].send_signal(signal.SIGINT)
    try:
        codes["recorder"] = procs["recorder"].wait(timeout=120)
    except subprocess.TimeoutExpired:
        procs["recorder"].kill()
        codes["recorder"] = "killed after 120 s"
    probe.stop()
    executor.shutdown(timeout_sec=1.0)
    probe_node.destroy_node()
    node.destroy_node()
    ctx.try_shutdown()
    outputs = {}
    for name, f in logs.items():
        f.flush()
        f.seek(0)
        outputs[name] = f.read()
        f.close()

    # ---- the bag against the counts -------------------------------------------------------------------
    bag_stamps = {t: [] for t in NODE_TOPICS}
    bag_flood = bag_other_fc = 0
    bag_ok, bag_error, rec_loss = True, "", {}
    try:
        from rosbags.rosbag2 import Reader
        with Reader(bag) as reader:          # raw: the stamps and frame_id read from the CDR bytes
            for conn, _t, data in reader.messages():
                short = conn.topic[len(ns) + 1:]
                if short == "force_command":
                    if _cdr_frame_id(data) == "flood":
                        bag_flood += 1
                    else:
                        bag_other_fc += 1
                elif short in bag_stamps:
                    bag_stamps[short].append(_cdr_stamp_ns(data))
        bag_ok = (bag / "metadata.yaml").is_file()
        rec_loss = {t[len(ns) + 1:]: v for t, v in bag_loss(bag).items()}
    except Exception as exc:  # a bag that cannot be read is a failed soak, reported as such
        bag_ok, bag_error = False, f"{type(exc).__name__}: {exc}"
    fc_loss = rec_loss.get("force_command", {})
    topic_rows = [{"topic": "force_command (flood)", "published": flood["sent"], "before_match": 0,
                   "bag": bag_flood, "missing_in_bag": flood["sent"] - bag_flood,
                   "recorder_lost": fc_loss.get("lost", ""), "probe": "", "probe_lost": "", "probe_not_in_bag": ""}]
    topics_equal = bag_flood == flood["sent"] and flood.get("all_acked") is True
    for t in NODE_TOPICS:
        # published: the writer's last sequence number (the probe's view); the recorder was subscribed
        # before the nodes started, but discovery matches it with each writer some messages after that
        # writer's first (before_match, from the recorder's first sequence number); every later message
        # must be in the bag.  The probe's messages from the recorder's first on (multisets of header
        # stamps: a reset repeats stamps) must all be in the bag too; the probe may have matched the
        # writer earlier than the recorder did.
        loss = rec_loss.get(t, {})
        published = max(probe_gaps[t].last + loss.get("last", []), default=0)
        before = loss.get("before_first", 0)
        missing = published - before - len(bag_stamps[t])
        first = min(loss.get("first") or [1])
        probe = Counter(stamp for stamp, seq in zip(seen[t], seen_seq[t]) if seq is None or seq >= first)
        got = Counter(bag_stamps[t])
        not_in_bag = sum((probe - got).values())
        topics_equal &= (missing == 0 and loss.get("lost") == 0 and not_in_bag == 0 and published > 0
                         and probe_gaps[t].streams == 1)
        topic_rows.append({"topic": t, "published": published, "before_match": before, "bag": len(bag_stamps[t]),
                           "missing_in_bag": missing, "recorder_lost": loss.get("lost", ""), "probe": len(seen[t]),
                           "probe_lost": probe_gaps[t].lost, "probe_not_in_bag": not_in_bag})
    topic_rows.append({"topic": "force_command (controller)", "published": "", "before_match": "",
                       "bag": bag_other_fc, "missing_in_bag": "", "recorder_lost": "", "probe": "", "probe_lost": "",
                       "probe_not_in_bag": ""})

    proc_rows, rss_ok = [], True
    for name, samples in rss.items():
        if name == "flood":            # the load generator, not a process under test
            continue
        after = [mb for t, mb in samples if t >= warmup and math.isfinite(mb)]
        growth = statistics.median(after[-3:]) - statistics.median(after[:3]) if len(after) >= 6 else math.nan
        ok = math.isfinite(growth) and growth < RSS_LIMIT_MB
        rss_ok &= ok
        proc_rows.append({"process": name, "rss_start_MB": round(samples[0][1], 1) if samples else math.nan,
                          "rss_after_warmup_MB": (round(statistics.median(after[:3]), 2) if len(after) >= 3
                                                  else math.nan),
                          "rss_end_MB": round(statistics.median(after[-3:]), 2) if len(after) >= 3 else math.nan,
                          "growth_MB": round(growth, 3), "cpu_percent": round(100 * cpu[name] / elapsed, 1),
                          "udp_drops": udp_drops.get(name), "exit": codes.get(name),
                          "traceback": "Traceback" in outputs[name], "fatal": "[FATAL]" in outputs[name]})
    alive = not died and all(codes[n] == 0 for n in codes)
    checks = {
        "no_crash": alive,
        "no_traceback_or_fatal_in_logs": not any("Traceback" in o or "[FATAL]" in o for o in outputs.values()),
        "rss_growth_under_5MB": rss_ok,
        "bag_complete": bag_ok,
        "bag_counts_equal": topics_equal,
        "every_refusal_has_a_reason": storm["refused_without_reason"] == 0,
        "no_invalid_value_accepted": storm["invalid_accepted"] == 0,
    }
    result = {
        "seconds": round(elapsed, 1),
        "domain_id": domain,
        "load_average_1min_at_end": round(load, 2),
        "flood_rate_Hz": round(flood["sent"] / elapsed, 1),
        "flood_nonfinite": flood["nonfinite"],
        # kernel drops at full UDP receive buffers during the run: the machine's (every process's) and, per
        # process, at its own sockets (udp_drops in the process rows)
        "udp_rcvbuf_errors_machine": rcvbuf_errors,
        "probe_udp_drops": probe_drops,
        "processes": proc_rows,
        "topics": topic_rows,
        "storm": dict(storm, rate_Hz=round(storm["sent"] / elapsed, 1)),
        "invalid_accepted_examples": invalid_accepted[:5],
        "checks": checks,
        "passed": all(checks.values()),
    }
    if died:
        result["died"] = died
    if bag_error:
        result["bag_error"] = bag_error
    if not result["passed"]:
        result["log_tails"] = {n: o[-1500:] for n, o in outputs.items()}
        fatal = {n: o[o.index("[FATAL]"):][:1500] for n, o in outputs.items() if "[FATAL]" in o}
        if fatal:
            result["fatal"] = fatal
    if out_dir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        result["bag"] = str(bag)
    return result


def run() -> dict:
    """60 s (30 s with CARTPEND_BENCH_QUICK=1: shorter leaves too few RSS samples after the warm-up), for
    bench/run_all.py."""
    quick = os.environ.get("CARTPEND_BENCH_QUICK", "") not in ("", "0")
    return soak(30.0 if quick else 60.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0, help="length of the soak (default 1)")
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--keep", type=pathlib.Path, metavar="DIR",
                        help="keep the bag and the process logs in DIR (must not exist)")
    parser.add_argument("--output", type=pathlib.Path, default=HERE / "results" / "soak.json")
    parser.add_argument("--flood-child", metavar="NS", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.flood_child:
        return _flood_child(args.flood_child, args.seed)
    if not (math.isfinite(args.minutes) and 0.25 <= args.minutes <= 24 * 60):
        parser.error(f"--minutes must be in [0.25, 1440], got {args.minutes}")
    if args.keep is not None:
        args.keep.mkdir(parents=True)
    result = soak(60.0 * args.minutes, seed=args.seed, out_dir=args.keep)
    sys.path.insert(0, str(HERE))
    from run_all import print_result
    print_result("bench_soak", result)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"\nbench_soak: wrote {args.output}")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
