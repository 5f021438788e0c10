r"""The on-disk cache of solved plans and compiled code.

Location: ``$CARTPEND_CACHE_DIR`` if set, else ``~/.cache/cartpend``.  A cached plan is one ``.npz``
file named by the first 32 hex digits of its key, a SHA-256 (:func:`cache_key`) of everything the
result depends on: a code version string, the plant, the force limit, the rail, the control period
and the settings that shape it.  Files are written atomically (a temporary file, fsync, rename), so
a killed process never leaves a half-written entry, and every load checks the full key stored inside
the file; an unreadable or mismatching file is a miss.  No rclpy.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model.params import PlantParams

__all__ = ["cache_dir", "cache_key", "load_arrays", "save_arrays"]


def cache_dir() -> Path:
    """``$CARTPEND_CACHE_DIR`` if set, else ``~/.cache/cartpend``."""
    env = os.environ.get("CARTPEND_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "cartpend"


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [float(a) for a in v.ravel()]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, tuple):
        return [_jsonable(a) for a in v]
    return v


def cache_key(code: str, plant: PlantParams, force_limit: float, rail_length: float | None, dt: float,
              params: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of everything a cached result depends on.

    ``code``: the producer's version string (bump it when its formulation changes); ``params``: the
    settings that shape the result (JSON-serialisable values, numpy arrays allowed).
    """
    blob = json.dumps({"code": code, "plant": plant.to_ros_params(),
                       "force_limit": float(force_limit),
                       "rail_length": None if rail_length is None else float(rail_length),
                       "dt": float(dt), "params": {k: _jsonable(v) for k, v in params.items()}},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def save_arrays(path: Path, key: str, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` and ``key`` to ``path`` (.npz) atomically: all or nothing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, key=np.array(key), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def load_arrays(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored at ``path`` under ``key``; None if the file is missing, unreadable or was
    stored under another key."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                return None
            return {name: data[name] for name in data.files if name != "key"}
    except (OSError, ValueError, KeyError):
        return None
