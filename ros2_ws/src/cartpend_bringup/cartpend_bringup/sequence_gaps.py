"""What one recorded topic lost, from the sequence numbers its publishers put on every message.

:class:`SequenceGaps` is pure Python (no ROS): :class:`cartpend_bringup.recorder.BagRecorder` feeds it
each message's publisher sequence number and write time, and stores :meth:`SequenceGaps.as_dict` of every
topic in the bag (:func:`cartpend_bringup.bags.bag_loss` reads it back).
"""
from __future__ import annotations


class SequenceGaps:
    """What one topic lost, from the sequence numbers its publishers put on every message.

    DDS numbers the messages of each publisher (data writer) 1, 2, 3, ... and rmw hands that number to the
    subscriber with each message (``publication_sequence_number`` of the message info), with the time the
    publisher wrote it (``source_timestamp``).  A message the subscription never got (overwritten in the
    publisher's keep-last history before it was delivered, dropped from a full subscription queue, lost on
    a best-effort link) leaves a gap in the numbers.

    rclpy does not say which publisher a message came from, so the numbers are split into streams: a
    number continues the stream with the smallest gap before it (its last number below, its last write
    time not later), unless the subscription is matched with a publisher not seen yet (fewer streams than
    matched publishers) and the gap is more than ``SLACK``: then it starts a new stream, as does a number
    that no stream can continue (a new or restarted publisher).  With one publisher on the topic the count
    is exact; with several it is exact when their numbers are far apart (a flood thousands ahead of a
    slower publisher), and a lower bound when they overlap (a gap may be taken for another publisher's
    numbers).  Messages published before the subscription matched a publisher (a stream whose first
    number is above 1) are not lost, they were never sent to this subscriber: counted apart, as
    ``before_first``.  Messages without a number (an rmw that gives none) are counted as ``untracked``.
    """

    SLACK = 10

    def __init__(self):
        self._streams: list[list] = []   # [first seq, first stamp, last seq, last stamp] of each stream
        self.received = 0
        self.lost = 0
        self.untracked = 0
        self.gap_events = 0             # gaps (each one run of consecutive lost messages)
        self.largest_gap = 0
        self._recent = None             # the stream of the last message

    def _plausible(self, st, seq, publishers) -> bool:
        return seq - st[2] - 1 <= self.SLACK or publishers is None or self.streams >= publishers

    def add(self, seq, stamp=None, publishers=None) -> int:
        """Account for one received message with sequence number ``seq`` (written at ``stamp``, ns, if
        known; ``publishers``: how many the subscription is matched with now, if known); returns the gap
        before it."""
        self.received += 1
        if not seq:                     # None, or 0: numbers are not available
            self.untracked += 1
            return 0
        st = self._recent               # the common case: the next number of the last stream used
        if st is not None and st[2] == seq - 1 and (stamp is None or st[3] is None or st[3] <= stamp):
            st[2], st[3] = seq, stamp
            return 0
        candidates = sorted((st for st in self._streams
                             if st[2] < seq and (stamp is None or st[3] is None or st[3] <= stamp)),
                            key=lambda st: seq - st[2])
        for st in candidates:
            if self._plausible(st, seq, publishers):
                gap = seq - st[2] - 1
                self.lost += gap
                if gap:
                    self.gap_events += 1
                    self.largest_gap = max(self.largest_gap, gap)
                st[2], st[3] = seq, stamp
                self._recent = st
                return gap
        self._recent = [seq, stamp, seq, stamp]
        self._streams.append(self._recent)
        return 0

    @property
    def streams(self) -> int:
        return len(self._streams)

    @property
    def first(self) -> list[int]:
        return [st[0] for st in self._streams]

    @property
    def last(self) -> list[int]:
        return [st[2] for st in self._streams]

    @property
    def before_first(self) -> int:
        return sum(st[0] - 1 for st in self._streams)

    def as_dict(self) -> dict:
        """received, lost, publishers (streams), before_first, untracked, gaps (runs of lost messages) and
        the largest, and the first and last sequence number of each stream (a stream's last number is what
        that publisher had published by then)."""
        return {"received": self.received, "lost": self.lost, "publishers": self.streams,
                "before_first": self.before_first, "untracked": self.untracked, "gaps": self.gap_events,
                "largest_gap": self.largest_gap, "first": self.first, "last": self.last}
