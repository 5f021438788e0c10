"""The QoS of the streams the nodes publish (joint_states, force_command, tip_position, the status topics).

Reliable, volatile, and deep enough to repair a loss: see :func:`stream_qos`.  The contract is
docs/interfaces.md ("History depth").
"""
from __future__ import annotations

import math

from rclpy.qos import QoSProfile, ReliabilityPolicy

__all__ = ["REPAIR_WINDOW_S", "stream_qos"]

#: s: how long a stream's writer keeps its messages for readers that missed one
REPAIR_WINDOW_S = 4.0


def stream_qos(rate_hz: float) -> QoSProfile:
    """QoS of a stream published at ``rate_hz`` (Hz): reliable, volatile, keep the last
    ``REPAIR_WINDOW_S`` of messages (at least 10).

    A reliable reader that missed a sample (a recorder short of CPU for a moment) asks for it when the
    writer's next heartbeat tells it what the writer holds, every 3 s in Fast DDS by default; a
    keep-last-10 writer at 500 Hz had dropped it 20 ms after publishing (the soak's recorder lost
    0.02-0.7 % of joint_states that way).  Best-effort readers (the realtime controller) never wait for
    repairs, so the depth costs them nothing."""
    return QoSProfile(depth=max(10, math.ceil(REPAIR_WINDOW_S * rate_hz)), reliability=ReliabilityPolicy.RELIABLE)
