"""Controllers built the one way the project composes them: through the registry.

``build("trajopt_swingup", LAB, {...}, dt=..., force_limit=..., rail_length=...)`` is
``cartpend_control.registry.make_controller`` with the plant first, as a test reads it.
"""
from __future__ import annotations

from cartpend_control.registry import make_controller


def build(name: str, plant, params=None, **kw):
    """Controller ``name`` for ``plant`` with flat ``params`` (default none) and ``dt``,
    ``force_limit``, ``rail_length`` as keywords."""
    return make_controller(name, dict(params or {}), plant, **kw)
