"""``hold``: zero force, while the configured controller is being built (not selectable).

The controller node starts with it when its configured controller takes seconds to build (a
swing-up with its plans, an MPC with compiled code): the node is up, subscribed and answering at
once, commanding 0 N (what the plant's own watchdog would do), and the configured controller takes
over at the first state after its build (the path of ``controller/select``).  Phase ``idle``; its
message names what is being built.  No rclpy.
"""
from __future__ import annotations

import numpy as np

from ..base import Controller

__all__ = ["Hold"]


class Hold(Controller):
    """Zero force until replaced (module doc); ``building``: the name of what is being built."""

    name = "hold"
    PARAMS = {}
    needs_state = False        # its force ignores the state: the node predicts nothing for it

    def __init__(self, plant, params=None, *, dt: float, force_limit: float, rail_length: float | None = None,
                 building: str = ""):
        super().__init__(plant, params or {}, dt=dt, force_limit=force_limit, rail_length=rail_length)
        self.building = str(building)
        self._message = f"0 N while {self.building} is built" if self.building else "0 N"

    def reset(self, t0: float, x0: np.ndarray) -> None:
        self._phase = "idle"

    def _control(self, t: float, x: np.ndarray) -> float:
        return 0.0
