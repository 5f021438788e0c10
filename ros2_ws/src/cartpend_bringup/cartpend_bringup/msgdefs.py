"""Message types of the cartpend topics: names, Python classes, and the rosbags type store.

``KNOWN_TOPICS`` is the topic contract (docs/driver-contract.md) plus the status topics of our nodes; the
tools use it when a topic's type cannot be discovered from the graph.  ``typestore()`` is the rosbags
ROS2_JAZZY type store with the cartpend_msgs types registered from their ``.msg`` text, so a bag written
or read with it carries every custom type.  Pure Python: nothing here imports rclpy.
"""
from __future__ import annotations

import importlib
import os
import pathlib
from functools import lru_cache

#: topic name (as nodes in the root namespace see it) -> type name
KNOWN_TOPICS: dict[str, str] = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/force_command": "cartpend_msgs/msg/ForceCommand",
    "/tip_position": "geometry_msgs/msg/PointStamped",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/simulator/status": "cartpend_msgs/msg/SimulatorStatus",
    "/controller/status": "cartpend_msgs/msg/ControllerStatus",
    "/robot_description": "std_msgs/msg/String",
    "/rosout": "rcl_interfaces/msg/Log",
    "/parameter_events": "rcl_interfaces/msg/ParameterEvent",
}

#: topics with absolute names in the contract (they do not move with a namespace)
GLOBAL_TOPICS = ("/clock", "/diagnostics", "/rosout", "/parameter_events")

CUSTOM_PACKAGE = "cartpend_msgs"


def resolve_known(name: str, namespace: str = "/") -> str:
    """A KNOWN_TOPICS name as a node in ``namespace`` uses it (relative ones move with the namespace)."""
    return name if name in GLOBAL_TOPICS else absolute_topic(name.lstrip("/"), namespace)


def known_type(topic: str, namespace: str = "/") -> str | None:
    """The type of a cartpend topic (absolute name), or None.

    Relative contract names also match under any namespace (``/rig2/joint_states``), so that a namespaced
    system is recognised too; ``namespace`` is accepted for symmetry with :func:`resolve_known`.
    """
    if topic in KNOWN_TOPICS:
        return KNOWN_TOPICS[topic]
    for name, type_name in KNOWN_TOPICS.items():
        if name not in GLOBAL_TOPICS and topic.endswith(name):
            return type_name
    return None


def ensure_localhost_discovery() -> None:
    """Keep ROS discovery on this machine unless the user chose otherwise (env.sh does the same)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def absolute_topic(name: str, namespace: str = "/") -> str:
    """``joint_states`` -> ``/joint_states`` (relative names resolve in ``namespace``)."""
    if name.startswith("/"):
        return name
    ns = namespace if namespace.endswith("/") else namespace + "/"
    if not ns.startswith("/"):
        ns = "/" + ns
    return ns + name


def normalize_type_name(type_name: str) -> str:
    """``sensor_msgs/JointState`` or ``sensor_msgs/msg/JointState`` -> ``sensor_msgs/msg/JointState``."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"message type must look like pkg/msg/Name, got {type_name!r}")
    return "/".join(parts)


def message_class(type_name: str):
    """The Python class of a ROS message type name such as ``sensor_msgs/msg/JointState``.

    Raises
    ------
    ValueError
        If the package or the message is not importable (not built / not sourced).
    """
    pkg, sub, name = normalize_type_name(type_name).split("/")
    try:
        module = importlib.import_module(f"{pkg}.{sub}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {type_name} is not available in this environment "
                         f"(is {pkg} built and '. ./env.sh' sourced?)") from None


def msg_dir() -> pathlib.Path:
    """Directory with the ``.msg`` files of cartpend_msgs (installed share/, else the source tree)."""
    try:
        from ament_index_python.packages import get_package_share_directory
        d = pathlib.Path(get_package_share_directory(CUSTOM_PACKAGE)) / "msg"
        if d.is_dir():
            return d
    except Exception:  # not installed / no ament index: fall back to the sources
        pass
    return pathlib.Path(__file__).resolve().parents[2] / CUSTOM_PACKAGE / "msg"


def custom_definitions() -> dict[str, str]:
    """``{"cartpend_msgs/msg/ForceCommand": <.msg text>, ...}`` for every message of cartpend_msgs."""
    d = msg_dir()
    out = {f"{CUSTOM_PACKAGE}/msg/{p.stem}": p.read_text() for p in sorted(d.glob("*.msg"))}
    if not out:
        raise FileNotFoundError(f"no .msg files of {CUSTOM_PACKAGE} found in {d}")
    return out


@lru_cache(maxsize=1)
def typestore():
    """rosbags type store: ROS 2 Jazzy's standard types plus cartpend_msgs (registered from .msg text)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in custom_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store
