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
