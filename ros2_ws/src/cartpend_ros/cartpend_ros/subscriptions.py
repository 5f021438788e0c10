"""Raw subscriptions that drain their backlog, and reading their samples.

Both nodes take their hot input as serialised bytes (``raw=True``: :mod:`cartpend_ros.cdr` reads the few
fields they use) through :func:`subscribe_draining`, and turn each sample into those fields with
:func:`decode_sample`, which also takes a message object (a caller in the same process, a test).
"""
from __future__ import annotations

from rclpy.exceptions import InvalidHandle
from rclpy.serialization import deserialize_message

from .cdr import CdrError

__all__ = ["decode_sample", "subscribe_draining"]


def decode_sample(data, decode, msg_type, fields):
    """The fields a node reads from a sample of a raw subscription: ``decode(data)`` (one of
    :mod:`cartpend_ros.cdr`'s readers) for the bytes; ``fields(msg)`` of rclpy's own deserialisation for
    bytes that reader does not read, and of a message object (a caller in the same process).

    Raises
    ------
    ValueError
        With the middleware's reason, for bytes that neither reads.
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            return decode(data)
        except CdrError:          # not plain CDR: the middleware's own deserialisation
            try:
                data = deserialize_message(bytes(data), msg_type)
            except Exception as exc:
                raise ValueError(f"undecodable sample ({exc})") from None
    return fields(data)


def subscribe_draining(node, msg_type, topic: str, callback, qos, limit: int = 100):
    """A raw subscription of ``node`` whose callback, after the sample it was called for, also takes the
    samples that wait behind it (at most ``limit``), each passed to ``callback`` in order.  Returns the
    subscription.

    rclpy's EventsExecutor queues one event per arriving sample, without bound, and each event whose
    sample is still there costs a Python callback: a flood faster than the callbacks (a few kHz beside a
    parameter storm) grew that queue, the process's memory (11 MB a minute, measured) and the delay of
    every other callback for as long as it lasted.  Taken here, the waiting samples leave the events
    behind them empty, and an empty event costs the executor a take that returns nothing (no Python).
    What is lost under a flood is what the subscription's history (keep last ``depth``) drops, as the
    QoS says."""
    sub = None

    def on_sample(data) -> None:
        callback(data)
        try:
            handle = sub.handle
            with handle:
                for _ in range(limit):
                    taken = handle.take_message(msg_type, True)
                    if taken is None:
                        return
                    callback(taken[0])
        except InvalidHandle:        # the node was destroyed by the callback or meanwhile: nothing to take
            return

    sub = node.create_subscription(msg_type, topic, on_sample, qos, raw=True)
    return sub
