"""Bag directories of ``cartpend record``: reading one back, its loss report, removing one.

A bag is a rosbag2 directory with MCAP storage (``metadata.yaml`` and one ``.mcap`` file), readable by
``ros2 bag`` and rosbags. While it is written it lives in ``DIR.partial`` (:func:`partial_dir`) and is
renamed to ``DIR`` when complete, so ``DIR`` is either absent or a whole bag. The recorder stores what it
lost (gaps in the publishers' sequence numbers, per topic) in ``metadata.yaml`` under the custom data key
:data:`LOSS_KEY`; :func:`bag_loss` reads it back.
"""
from __future__ import annotations

import json
import pathlib
import shutil

from cartpend_bringup import msgdefs

#: the custom_data key of metadata.yaml that holds the recorder's loss report (JSON)
LOSS_KEY = "cartpend.record.loss"


def partial_dir(path) -> pathlib.Path:
    """``DIR.partial``, where the bag ``DIR`` is written until it is complete."""
    path = pathlib.Path(path)
    return path.with_name(path.name + ".partial")


def read_bag(path, topics=None):
    """Yield ``(topic, timestamp_ns, message)`` of a bag, decoded with our type store (rosbags)."""
    from rosbags.rosbag2 import Reader

    store = msgdefs.typestore()
    with Reader(path) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, stamp, data in reader.messages(connections=conns):
            yield conn.topic, stamp, store.deserialize_cdr(data, conn.msgtype)


def bag_loss(path) -> dict:
    """The loss report the recorder stored in a bag's metadata.yaml ({topic: counts}; {} if there is none)."""
    import yaml

    meta = yaml.safe_load((pathlib.Path(path) / "metadata.yaml").read_text())
    custom = (meta.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
    text = custom.get(LOSS_KEY)
    return json.loads(text) if text else {}


def remove_bag(path) -> None:
    """Remove a bag directory and any ``.partial`` sibling (used by the demo before a new run)."""
    path = pathlib.Path(path)
    for p in (path, partial_dir(path)):
        if p.exists():
            shutil.rmtree(p)
