"""What every benchmark module shares: the workspace on ``sys.path`` and where things are.

``make bench`` runs the modules after ``. ./env.sh`` (the workspace's packages and messages are then
importable); a module run alone without it (``python bench/bench_model.py``) still finds the pure
Python packages through :func:`use_source_tree`, which every module calls by importing this one.
"""
from __future__ import annotations

import sys
from pathlib import Path

#: the repository root
ROOT = Path(__file__).resolve().parent.parent
#: this folder (the benchmark modules)
HERE = ROOT / "bench"
#: where ``run_all.py`` and the modules write their JSON
RESULTS = HERE / "results"
#: the presets (ROS parameter files)
CONFIG = ROOT / "ros2_ws" / "src" / "cartpend_bringup" / "config"

_PACKAGES = ("cartpend_sim", "cartpend_control", "cartpend_bringup")


def executable(package: str, name: str) -> str:
    """The installed node executable ``name`` of ``package``; exits with what to do if there is none."""
    from cartpend_bringup.cli import node_executable
    path = node_executable(package, name)
    if path is None:
        raise SystemExit(f"bench: {name} of {package} is not installed: run make setup")
    return path


def local_env(domain: int, *, display: bool = True) -> dict:
    """os.environ for a process the bench starts: its own ROS domain, discovery on this machine only,
    unbuffered output; ``display=False`` also hides the X/Wayland display (headless)."""
    import os
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    if not display:
        env.pop("DISPLAY", None)
        env.pop("WAYLAND_DISPLAY", None)
    return env


def stop(proc, timeout: float = 10.0) -> None:
    """SIGINT, then SIGKILL after ``timeout`` s; waits for the process."""
    import signal
    import subprocess
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def use_source_tree() -> None:
    """Put the workspace's pure Python packages on ``sys.path`` (after whatever is there: an installed
    workspace from env.sh wins), and this folder first, so that benchmark modules import each other."""
    for pkg in _PACKAGES:
        src = str(ROOT / "ros2_ws" / "src" / pkg)
        if src not in sys.path:
            sys.path.append(src)
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))


use_source_tree()
