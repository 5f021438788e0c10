"""What ``cartpend view`` knows, without ROS or matplotlib: the geometry, the newest state, the controller.

:class:`ViewModel` is fed by the viewer's subscription callbacks (on the executor's thread) and read by
the drawing loop (the main thread):

* ``on_joint_state`` keeps only the **newest** state in a one-slot mailbox (:class:`Latest`): a burst of
  states between two frames overwrites the slot, nothing queues; the counters say how many arrived,
  were drawn and were dropped;
* ``on_description`` takes the arm lengths and the rail from a URDF (``robot_description``,
  :func:`parse_robot_description`);
* ``on_force`` / ``on_status`` keep the commanded force and the controller's name and phase, and the
  swing-up clock (:class:`SwingupClock`): sim time from the selection of the current controller to the
  first moment from which both arms stay within 0.05 rad of upright for 2 s (the project's criterion,
  ``cartpend_control.metrics.time_to_upright``, online).

Bad input (a malformed URDF, a state with wrong joint names or non-finite values) is reported through
``log(key, level, text)`` and ignored: the last good geometry and state stay on screen.
"""
from __future__ import annotations

import math
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass

__all__ = ["Geometry", "Latest", "SwingupClock", "ViewModel", "ViewState", "parse_robot_description",
           "state_from_fields"]

JOINTS = ("cart_slider", "shoulder", "elbow")
#: rad and s of the swing-up criterion (cartpend_control.metrics.time_to_upright's defaults)
UPRIGHT_TOL, UPRIGHT_HOLD = 0.05, 2.0


@dataclass(frozen=True)
class Geometry:
    """What the drawing needs of the rig: arm lengths (m), half the rail (m), the force limit (N, 0:
    unknown), and where it came from."""
    link1_length: float
    link2_length: float
    rail_half: float
    force_limit: float = 0.0
    source: str = ""

    @property
    def lengths(self) -> tuple[float, float]:
        return self.link1_length, self.link2_length


def _xyz(joint) -> tuple[float, float, float]:
    origin = joint.find("origin")
    text = origin.get("xyz", "0 0 0") if origin is not None else "0 0 0"
    parts = text.split()
    if len(parts) != 3:
        raise ValueError(f"joint {joint.get('name')!r}: origin xyz {text!r} is not three numbers")
    return tuple(float(v) for v in parts)


def parse_robot_description(text: str) -> Geometry:
    """The :class:`Geometry` of a URDF of the rig (as ``cartpend_sim.urdf`` writes it, or a driver's
    with the same joints): L1 = the distance of joint ``elbow`` from its parent's origin, L2 = that of
    the joint whose parent is ``elbow``'s child (the bob's mount), the rail from the limits of
    ``cart_slider``, the force limit from its ``effort``.

    Raises
    ------
    ValueError
        Naming what is wrong: not XML, no ``elbow`` joint, no joint below it, lengths not finite and > 0.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"robot_description is not XML ({exc})") from None
    if root.tag != "robot":
        raise ValueError(f"robot_description is not a URDF (root element <{root.tag}>)")
    joints = {j.get("name"): j for j in root.iter("joint")}
    elbow = joints.get("elbow")
    if elbow is None:
        raise ValueError(f"robot_description has no joint 'elbow' (joints: {', '.join(sorted(map(str, joints)))})")
    child = elbow.find("child")
    child_link = child.get("link") if child is not None else None
    below = [j for j in joints.values()
             if j.find("parent") is not None and j.find("parent").get("link") == child_link]
    if not below:
        raise ValueError(f"robot_description: no joint below link {child_link!r} (the bob's mount)")
    L1 = math.dist((0.0, 0.0, 0.0), _xyz(elbow))
    L2 = math.dist((0.0, 0.0, 0.0), _xyz(below[0]))
    if not (math.isfinite(L1) and math.isfinite(L2) and L1 > 0 and L2 > 0):
        raise ValueError(f"robot_description: arm lengths must be finite and > 0, got {L1!r} m and {L2!r} m")
    rail_half, force_limit = 0.5, 0.0
    slider = joints.get("cart_slider")
    limit = slider.find("limit") if slider is not None else None
    if limit is not None:
        lo, hi = float(limit.get("lower", "nan")), float(limit.get("upper", "nan"))
        if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            rail_half = (hi - lo) / 2.0
        effort = float(limit.get("effort", "0") or 0.0)
        force_limit = effort if math.isfinite(effort) and effort > 0 else 0.0
    return Geometry(L1, L2, rail_half, force_limit, "robot_description")


@dataclass(frozen=True)
class ViewState:
    """One state to draw: stamp (s), q1 (m), q2, q3 (rad), the applied force (N, None: not given)."""
    stamp: float
    q: tuple[float, float, float]
    effort: float | None = None


def state_from_fields(stamp_ns: int, names, position, effort) -> ViewState:
    """A :class:`ViewState` of a JointState's fields: joints by name, any order, extra joints ignored.

    Raises
    ------
    ValueError
        If a joint of ``cart_slider``, ``shoulder``, ``elbow`` is missing or a position is not finite.
    """
    names = list(names)
    if len(position) < len(names):
        raise ValueError(f"joint_states has {len(names)} names but {len(position)} positions")
    try:
        idx = [names.index(j) for j in JOINTS]
    except ValueError:
        raise ValueError(f"joint_states names {names} lack one of {', '.join(JOINTS)}") from None
    q = tuple(float(position[i]) for i in idx)
    if not all(math.isfinite(v) for v in q):
        raise ValueError(f"joint_states position not finite: {q}")
    f = float(effort[idx[0]]) if len(effort) > idx[0] else None
    return ViewState(stamp_ns * 1e-9, q, f if f is not None and math.isfinite(f) else None)


class Latest:
    """A one-slot mailbox: :meth:`put` replaces what is there, :meth:`take` returns the newest item once
    (None if nothing new came since the last take).  Counters: ``received``, ``taken``, ``dropped``
    (overwritten before anybody took them).  Thread-safe; it never holds more than one item."""

    def __init__(self):
        self._lock = threading.Lock()
        self._item = None
        self._fresh = False
        self.received = self.taken = self.dropped = 0

    def put(self, item) -> None:
        with self._lock:
            if self._fresh:
                self.dropped += 1
            self._item, self._fresh = item, True
            self.received += 1

    def take(self):
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            self.taken += 1
            return self._item

    @property
    def newest(self):
        """The newest item, taken or not (None before the first)."""
        return self._item

    @property
    def pending(self) -> int:
        """Items waiting: 0 or 1."""
        return int(self._fresh)


class SwingupClock:
    """The swing-up time, online: starts at the first state after the active controller changed (or the
    first state at all), ends at the start of the first 2 s of states all upright within 0.05 rad."""

    def __init__(self, tol: float = UPRIGHT_TOL, hold: float = UPRIGHT_HOLD):
        self.tol, self.hold = tol, hold
        self.controller = None
        self.t0 = None            # stamp (s) the clock started at
        self._restart = True
        self._upright_since = None
        self.result = None        # s from t0 to upright, once reached

    def select(self, controller: str) -> None:
        """The active controller named by a status; a change restarts the clock."""
        if controller != self.controller:
            self.controller = controller
            self._restart = True

    def state(self, stamp: float, q) -> None:
        if self._restart or (self.t0 is not None and stamp < self.t0):   # a new controller, a reset clock
            self.t0, self._upright_since, self.result, self._restart = stamp, None, None, False
        up = (abs(math.remainder(q[1] - math.pi, 2 * math.pi)) < self.tol
              and abs(math.remainder(q[2], 2 * math.pi)) < self.tol)
        if not up:
            self._upright_since = None
            return
        if self._upright_since is None:
            self._upright_since = stamp
        if self.result is None and stamp - self._upright_since >= self.hold - 1e-9:
            self.result = self._upright_since - self.t0

    def text(self, stamp: float | None) -> str:
        if self.t0 is None or stamp is None:
            return ""
        if self.result is not None:
            return f"upright after {self.result:.2f} s"
        return f"{stamp - self.t0:5.2f} s since {self.controller or 'start'}"


def _no_log(key: str, level: str, text: str) -> None:
    pass


class ViewModel:
    """The viewer's state; every ``on_*`` is safe to call from another thread than the drawing's."""

    def __init__(self, fallback: Geometry, log=_no_log):
        self.geometry = fallback
        self.geometry_version = 0           # +1 on each accepted robot_description
        self.log = log
        self.states = Latest()
        self.rejected = 0                   # states refused (names, non-finite, undecodable)
        self.command = None                 # N, the last force_command
        self.controller = self.phase = ""
        self.clock = SwingupClock()

    def on_description(self, text: str) -> bool:
        try:
            geometry = parse_robot_description(text)
        except ValueError as exc:
            self.log("urdf", "error", f"view: ignoring robot_description: {exc}; keeping "
                                      f"{self.geometry.source or 'the current geometry'}")
            return False
        self.geometry = geometry
        self.geometry_version += 1
        return True

    def on_state_fields(self, stamp_ns: int, names, position, effort) -> bool:
        try:
            state = state_from_fields(stamp_ns, names, position, effort)
        except (ValueError, TypeError) as exc:
            self.rejected += 1
            self.log("state", "warn", f"view: ignoring a joint_states message: {exc}")
            return False
        self.clock.state(state.stamp, state.q)
        self.states.put(state)
        return True

    def on_joint_state(self, msg) -> bool:
        """A ``sensor_msgs/JointState`` (or anything with its fields)."""
        s = msg.header.stamp
        return self.on_state_fields(s.sec * 1_000_000_000 + s.nanosec, msg.name, msg.position, msg.effort)

    def on_force(self, force: float) -> None:
        self.command = float(force) if math.isfinite(force) else None

    def on_status(self, controller: str, phase: str) -> None:
        self.controller, self.phase = controller, phase
        self.clock.select(controller)

    def text(self, state: ViewState | None) -> str:
        """The label of a frame: time, force, controller and phase, swing-up clock."""
        if state is None:
            return "waiting for joint_states"
        force = state.effort if state.effort is not None else self.command
        lines = [f"t = {state.stamp:8.2f} s   F = " + (f"{force:+6.1f} N" if force is not None else "   ? N")]
        if self.controller or self.phase:
            lines.append(f"{self.controller} {self.phase}".strip())
        clock = self.clock.text(state.stamp)
        if clock:
            lines.append(clock)
        return "\n".join(lines)
