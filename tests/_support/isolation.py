"""The process environment of a cartpend test run, and the ROS domain ids its tests reserve.

Isolation: a test run must neither meet another test run nor a user's ROS 2 system (by default in domain 0)
nor anybody else's processes on this machine, and nothing may send discovery traffic off this machine.

* **In one process: discovery OFF.**  Importing this module sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF`` in
  the test process (``tests/conftest.py`` imports it before anything imports rclpy), so that every rclpy
  context a test initialises (the fixtures' and any a test makes itself) talks only within this process:
  no other process can reach it, whatever its domain.
* **Across processes: LOCALHOST on a reserved domain.**  The ``multiproc_env`` fixture
  (``tests/topic/conftest.py``) reserves a ROS domain id for the test and switches this process to
  ``LOCALHOST`` for the test's duration (its probe contexts must find the test's subprocesses).  A reserved
  id is never 0 (the default domain of every ROS 2 system) nor the ``ROS_DOMAIN_ID`` the caller exported;
  it is held with an exclusive ``flock`` on ``<tmp>/cartpend_test_domains/<id>.lock`` (released when the
  test ends, and by the kernel when the process dies, so a killed run leaves no stale reservation), so two
  concurrent test runs on this machine never share one; and it is taken only if a LOCALHOST probe sees no
  ROS node in it (somebody else's system running there).  Ids are tried in 215..232 first, then 1..101
  (the ranges whose DDS ports stay out of Linux's ephemeral port range).

Cache: ``CARTPEND_CACHE_DIR`` is always set, at import, to a fresh per-session directory under the system
temporary directory (removed at exit), whatever the caller's environment says: tests never read a user's
cache (``~/.cache/cartpend``) nor write to it.
"""
from __future__ import annotations

import atexit
import errno
import fcntl
import itertools
import os
import pathlib
import shutil
import tempfile
import time

# ---- environment, before rclpy is imported anywhere ------------------------------------------------
# The caller's domain (a user's running system is likely there): never reserved for a test.
_CALLER_DOMAIN = int(os.environ["ROS_DOMAIN_ID"]) if os.environ.get("ROS_DOMAIN_ID", "").isdigit() else 0
# Every context of this process: discovery OFF (multiproc_env opens LOCALHOST for one test at a time).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
os.environ.pop("ROS_STATIC_PEERS", None)

# A cache of this session's own (e.g. trajopt_swingup's solved trajectories): always set, an outer
# value is ignored, so that no test depends on or pollutes a user cache; removed at exit.
CACHE_DIR = tempfile.mkdtemp(prefix="cartpend_test_cache_")
atexit.register(shutil.rmtree, CACHE_DIR, ignore_errors=True)
os.environ["CARTPEND_CACHE_DIR"] = CACHE_DIR

# ---- domain ids --------------------------------------------------------------------------------------
LOCK_DIR = pathlib.Path(tempfile.gettempdir()) / "cartpend_test_domains"
#: candidate ids: 215..232 then 1..101 (DDS ports below Linux's ephemeral range), never 0, never the caller's
DOMAIN_CANDIDATES = tuple(d for d in (*range(215, 233), *range(1, 102)) if d != _CALLER_DOMAIN)
_FIRST_BLOCK = sum(1 for d in DOMAIN_CANDIDATES if d >= 215)
#: s a LOCALHOST probe waits for another participant's node to show up before a domain counts as empty
GRAPH_CHECK_SEC = 1.0


class DomainReservation:
    """A domain id held with an exclusive flock; :meth:`release` (or the process's death) frees it."""

    def __init__(self, domain_id: int, fd: int):
        self.domain_id, self._fd = domain_id, fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)      # closing the descriptor drops the flock
            self._fd = None


def _try_lock(domain_id: int):
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    fd = os.open(LOCK_DIR / f"{domain_id}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            return None
        raise
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return DomainReservation(domain_id, fd)


def domain_has_other_nodes(domain_id: int, wait_sec: float = GRAPH_CHECK_SEC) -> list:
    """Names of ROS nodes that a LOCALHOST participant of this process sees in ``domain_id`` within
    ``wait_sec`` s (its own excluded): somebody else's system running there."""
    import rclpy
    import rclpy.context
    import rclpy.node

    before = os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = rclpy.context.Context()
    try:
        rclpy.init(context=ctx, domain_id=domain_id)
    finally:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = before
    name = f"cartpend_test_domain_probe_{os.getpid()}"
    node = rclpy.node.Node(name, context=ctx)
    try:
        end = time.monotonic() + wait_sec
        while True:
            others = [f"{ns.rstrip('/')}/{n}" for n, ns in node.get_node_names_and_namespaces() if n != name]
            if others or time.monotonic() > end:
                return others
            time.sleep(0.05)
    finally:
        node.destroy_node()
        ctx.try_shutdown()


def reserve_domain_id(check_graph: bool = True) -> DomainReservation:
    """Reserve a domain id for this process (see the module docstring): locked, not 0, not the caller's,
    and (``check_graph``) with no ROS node of anybody else in it."""
    n = len(DOMAIN_CANDIDATES)
    # runs start apart in the first block (215..232), each walks on from its last id
    first = (os.getpid() + next(_reserve_calls)) % _FIRST_BLOCK
    busy = []
    for i in range(n):
        d = DOMAIN_CANDIDATES[(first + i) % n]
        res = _try_lock(d)
        if res is None:
            continue
        if check_graph:
            others = domain_has_other_nodes(d)
            if others:
                busy.append(f"{d} ({', '.join(others[:3])})")
                res.release()
                continue
        return res
    raise RuntimeError(f"no free ROS domain id for the test among {n} candidates (locked under {LOCK_DIR} "
                       f"by other test runs, or in use: {'; '.join(busy[:5])})")


_reserve_calls = itertools.count()
_test_reservations: list[DomainReservation] = []   # released at the end of the current test
_session_domain = reserve_domain_id(check_graph=False)
atexit.register(_session_domain.release)
os.environ["ROS_DOMAIN_ID"] = str(_session_domain.domain_id)


def next_domain_id(check_graph: bool = False) -> int:
    """A ROS domain id of the current test's own (reserved until the test ends; see the module docstring).

    Contexts of this process run with discovery OFF, for which the id only keeps the graph tidy;
    ``check_graph=True`` also requires that nobody else's node is seen in it (for LOCALHOST use)."""
    res = reserve_domain_id(check_graph=check_graph)
    _test_reservations.append(res)
    return res.domain_id


def release_test_domains() -> None:
    """Release the ids reserved by :func:`next_domain_id` during the current test (the autouse fixture of
    ``tests/conftest.py`` calls it after every test)."""
    while _test_reservations:
        _test_reservations.pop().release()
