"""``cartpend echo TOPIC``: print the messages of a topic as readable text (or CSV), like ``ros2 topic echo``.

The type is discovered from the graph (``get_topic_names_and_types``) or, while nobody publishes yet, taken
from the topics cartpend knows (``msgdefs.KNOWN_TOPICS``).  Text output is YAML-like, one ``---`` between
messages; ``--csv`` prints one row per message: for ``joint_states`` the contract columns
``t,q1,q2,q3,q1d,q2d,q3d,effort`` (readable by ``cartpend plot``), for other types every field flattened to
dotted names (arrays as ``name.0``, ``name.1``, ...).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time

from cartpend_bringup import msgdefs

JOINT_NAMES = ("cart_slider", "shoulder", "elbow")
JOINT_STATE_COLUMNS = ("t", "q1", "q2", "q3", "q1d", "q2d", "q3d", "effort")


def _is_msg(value) -> bool:
    return hasattr(type(value), "get_fields_and_field_types")


def _looks_like_yaml_scalar(text: str) -> bool:
    if text.lower() in ("true", "false", "null", "~", "yes", "no", ".nan", ".inf", "-.inf"):
        return True
    try:
        float(text)
        return True
    except ValueError:
        return False


def _fmt_scalar(v) -> str:
    """A field value as YAML would show it (strings quoted where they would read as something else)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (bytes, bytearray)) and len(v) == 1:   # ROS `byte` / `char` fields
        return str(v[0])
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        return repr(v)
    if isinstance(v, str):
        plain = v and v.strip() == v and not any(c in v for c in ":#\n'\"[]{},") and \
            not _looks_like_yaml_scalar(v)
        return v if plain else repr(v)
    return str(v)


def to_text(msg, indent: int = 0) -> list[str]:
    """Readable lines of a ROS message (YAML-like: nested fields indented, arrays as lists)."""
    pad = "  " * indent
    lines = []
    for field in msg.get_fields_and_field_types():
        value = getattr(msg, field)
        if _is_msg(value):
            lines.append(f"{pad}{field}:")
            lines.extend(to_text(value, indent + 1))
        elif isinstance(value, (list, tuple)) or (hasattr(value, "tolist") and not isinstance(value, (str, bytes))):
            items = list(value.tolist() if hasattr(value, "tolist") else value)
            if items and _is_msg(items[0]):
                lines.append(f"{pad}{field}:")
                for item in items:
                    sub = to_text(item, indent + 2)
                    sub[0] = "  " * (indent + 1) + "- " + sub[0].lstrip()
                    lines.extend(sub)
            else:
                lines.append(f"{pad}{field}: [{', '.join(_fmt_scalar(v) for v in items)}]")
        else:
            lines.append(f"{pad}{field}: {_fmt_scalar(value)}")
    return lines


def flatten(msg, prefix: str = "") -> dict[str, object]:
    """Field name (dotted, arrays indexed) -> scalar value, in field order."""
    out: dict[str, object] = {}
    for field in msg.get_fields_and_field_types():
        value = getattr(msg, field)
        key = prefix + field
        if _is_msg(value):
            out.update(flatten(value, key + "."))
        elif isinstance(value, (list, tuple)) or (hasattr(value, "tolist") and not isinstance(value, (str, bytes))):
            for i, item in enumerate(value.tolist() if hasattr(value, "tolist") else value):
                if _is_msg(item):
                    out.update(flatten(item, f"{key}.{i}."))
                else:
                    out[f"{key}.{i}"] = item
        else:
            out[key] = value
    return out


def joint_state_row(msg) -> list[float] | None:
    """``[t, q1, q2, q3, q1d, q2d, q3d, effort]`` of a contract JointState (None if not one)."""
    names = list(msg.name)
    try:
        idx = [names.index(j) for j in JOINT_NAMES]
        pos = [msg.position[i] for i in idx]
        vel = [msg.velocity[i] for i in idx]
    except (ValueError, IndexError):
        return None
    effort = msg.effort[idx[0]] if len(msg.effort) > idx[0] else math.nan
    return [msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, *pos, *vel, effort]


def _csv_cell(v) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (bytes, bytearray)) and len(v) == 1:
        return str(v[0])
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(c in s for c in ',"\n') else s


def discover_type(node, topic: str, wait_s: float, executor) -> str | None:
    """The type of ``topic`` from the graph (waiting up to ``wait_s``), else the known default."""
    deadline = time.monotonic() + wait_s
    while True:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if time.monotonic() >= deadline:
            return msgdefs.known_type(topic, node.get_namespace())
        executor.spin_once(timeout_sec=0.05)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cartpend echo",
                                description="Print the messages of a topic as readable text or CSV.")
    p.add_argument("topic", metavar="TOPIC", help="topic name, e.g. joint_states or /diagnostics")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--csv", action="store_true",
                   help="one CSV row per message (joint_states: t,q1,q2,q3,q1d,q2d,q3d,effort)")
    p.add_argument("--type", metavar="TYPE", help="message type (pkg/msg/Name) if it cannot be discovered")
    p.add_argument("-n", "--count", type=int, metavar="N", help="exit after N messages")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="exit with status 1 if no message arrives within S seconds")
    return p


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.count is not None and args.count < 1:
        parser.error(f"--count must be >= 1, got {args.count}")
    if args.timeout is not None and not args.timeout > 0:
        parser.error(f"--timeout must be > 0 s, got {args.timeout}")
    if args.type:
        try:
            msgdefs.normalize_type_name(args.type)
        except ValueError as exc:
            parser.error(str(exc))
    msgdefs.ensure_localhost_discovery()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    rclpy.init(args=["cartpend_echo"], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"cartpend_echo_{os.getpid()}")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        topic = msgdefs.absolute_topic(args.topic, node.get_namespace())
        type_name = args.type or discover_type(node, topic, 2.0, executor)
        if type_name is None:
            print(f"cartpend echo: error: the type of {topic} is unknown: nobody publishes it and it is not a "
                  f"cartpend topic; give --type pkg/msg/Name", file=sys.stderr)
            return 1
        try:
            cls = msgdefs.message_class(type_name)
        except ValueError as exc:
            print(f"cartpend echo: error: {exc}", file=sys.stderr)
            return 1
        from cartpend_bringup.recorder import qos_for

        state = {"n": 0, "header": False}
        limit = 1 if args.once else args.count
        out = sys.stdout

        def on_msg(msg) -> None:
            if limit is not None and state["n"] >= limit:
                return
            if args.csv:
                row = joint_state_row(msg) if topic.endswith("/joint_states") and hasattr(msg, "name") else None
                if row is not None:
                    if not state["header"]:
                        out.write(",".join(JOINT_STATE_COLUMNS) + "\n")
                    out.write(",".join(repr(float(v)) for v in row) + "\n")
                else:
                    flat = flatten(msg)
                    if not state["header"]:
                        out.write(",".join(flat) + "\n")
                    out.write(",".join(_csv_cell(v) for v in flat.values()) + "\n")
                state["header"] = True
            else:
                out.write("\n".join(to_text(msg)) + "\n---\n")
            out.flush()
            state["n"] += 1

        node.create_subscription(cls, topic, on_msg, qos_for(node, topic))
        start = time.monotonic()
        while not stop["flag"] and (limit is None or state["n"] < limit):
            executor.spin_once(timeout_sec=0.1)
            if args.timeout is not None and state["n"] == 0 and time.monotonic() - start > args.timeout:
                print(f"cartpend echo: no message on {topic} within {args.timeout:g} s", file=sys.stderr)
                return 1
        return 0
    except BrokenPipeError:  # `cartpend echo ... | head`
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
