r"""The on-disk cache of solved plans and compiled code.

Location: ``$CARTPEND_CACHE_DIR`` if set, else ``~/.cache/cartpend``.  A cached plan is one ``.npz``
file named by the first 32 hex digits of its key, a SHA-256 (:func:`cache_key`) of everything the
result depends on: a code version string, the plant, the force limit, the rail, the control period
and the settings that shape it.  Files are written atomically (a temporary file, fsync, rename), so
a killed process never leaves a half-written entry, and every load checks the full key stored inside
the file; an unreadable or mismatching file is a miss (rebuilt and rewritten).  A cache that cannot be
used (a read-only or full cache directory, a corrupted file) costs the rebuild and one line on stderr
(:func:`note`, as for numba's cache: :mod:`cartpend_sim.model.jit_cache`), never an exception: the result
is used from memory.  :func:`source_digest` keys a cached result by the source of the code that
produced it, so that an edited producer rebuilds it.  No rclpy.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model.jit_cache import note
from cartpend_sim.model.params import PlantParams

__all__ = ["cache_dir", "cache_key", "load_arrays", "note", "save_arrays", "source_digest"]


def cache_dir() -> Path:
    """``$CARTPEND_CACHE_DIR`` if set, else ``~/.cache/cartpend``."""
    env = os.environ.get("CARTPEND_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "cartpend"


def source_digest(*modules: str) -> str:
    """SHA-256 (first 16 hex digits) of the source files of the named modules (dotted names), found
    without importing them: part of a cache key, so that editing the code that produced a cached
    result rebuilds it.  A module whose source cannot be read counts by its name only."""
    h = hashlib.sha256()
    for name in modules:
        h.update(name.encode() + b"\0")
        try:
            spec = importlib.util.find_spec(name)
            origin = spec.origin if spec is not None else None
            if origin:
                h.update(Path(origin).read_bytes())
        except (ImportError, OSError, ValueError):
            pass
    return h.hexdigest()[:16]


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


def save_arrays(path: Path, key: str, arrays: Mapping[str, np.ndarray]) -> bool:
    """Write ``arrays`` and ``key`` to ``path`` (.npz) atomically: all or nothing.  False (and one
    line, :func:`note`) if the cache directory cannot be written: the caller keeps its result."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    except OSError as exc:
        note(f"cannot write {path.parent} ({exc.strerror or exc}): results are not cached, "
             "so each start computes them again (set CARTPEND_CACHE_DIR to a writable directory)")
        return False
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, key=np.array(key), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):       # a full disk, a directory made read-only meanwhile
            note(f"cannot write {path} ({exc.strerror or exc}): not cached")
            return False
        raise
    return True


def load_arrays(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored at ``path`` under ``key``; None if the file is missing (silently), or
    unreadable, corrupted or stored under another key (one line, :func:`note`: it is rebuilt)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                note(f"{path} was stored under another key: rebuilding it")
                return None
            return {name: data[name] for name in data.files if name != "key"}
    except (OSError, ValueError, KeyError, EOFError) as exc:
        note(f"{path} is unreadable ({type(exc).__name__}): rebuilding it")
        return None
    except Exception as exc:  # noqa: BLE001 - a damaged zip raises what it likes (BadZipFile, zlib.error)
        note(f"{path} is corrupted ({type(exc).__name__}): rebuilding it")
        return None
