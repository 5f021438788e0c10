"""The recorder counts what it lost: the publishers' sequence numbers against what reached the bag.

* ``SequenceGaps`` (no ROS): gaps in one publisher's numbers, a late join, a restarted publisher, several
  publishers at once, against sequences built with known drops.
* In one process (discovery OFF): the recorder's queue made 5 deep and its taking thread held up while a
  publisher sends 100 messages: what the bag holds plus what the recorder reports lost is exactly what was
  published, and the bag holds the newest messages, in order.
* ``cartpend record`` as a process under a burst from a keep-last-1 publisher (the message it has not yet
  delivered is overwritten by the next one, as the nodes' keep-last-10 histories do when a reader is
  slow): whatever this machine's load, bag count + reported loss = published, printed and in metadata.yaml.
"""
from __future__ import annotations

import random
import signal
import subprocess
import time

import pytest


def test_sequence_gaps_one_publisher_exact():
    from cartpend_bringup.sequence_gaps import SequenceGaps

    g = SequenceGaps()
    assert [g.add(s) for s in (1, 2, 3, 7, 8, 10)] == [0, 0, 0, 3, 0, 1]
    assert g.as_dict() == {"received": 6, "lost": 4, "publishers": 1, "before_first": 0, "untracked": 0,
                           "gaps": 2, "largest_gap": 3, "first": [1], "last": [10]}
    late = SequenceGaps()                      # joined after 4 messages: not lost, counted apart
    for s in (5, 6, 8):
        late.add(s)
    assert (late.lost, late.before_first, late.streams) == (1, 4, 1)
    restart = SequenceGaps()                   # a publisher restarted: its numbers begin again at 1
    for s in (1, 2, 3, 4, 5, 1, 2, 4):
        restart.add(s)
    assert (restart.lost, restart.streams, restart.before_first) == (1, 2, 0)
    none = SequenceGaps()                      # an rmw without numbers: counted, nothing claimed
    none.add(None)
    none.add(0)
    assert (none.received, none.untracked, none.lost, none.streams) == (2, 2, 0, 0)


@pytest.mark.parametrize("seed", range(200))
def test_sequence_gaps_against_known_drops(seed):
    """One to three publishers, interleaved, each at its own mean rate with jitter, random drops (runs of
    them too), a publisher that joins late with high numbers: the count is exact for one publisher and for
    several whose numbers are thousands apart (the flood and the controller on force_command); when their
    numbers overlap it is never more than the true loss.  Without write times (stamp None) the late
    joiner's numbers would be taken for a gap."""
    from cartpend_bringup.sequence_gaps import SequenceGaps

    rng = random.Random(seed)
    k = 1 + seed % 3
    apart = seed % 2 == 1
    n = [rng.randint(2, 300) for _ in range(k)]
    offset = [0] + [10_000 * (i + 1) for i in range(k - 1)] if apart else [0] * k
    period = [rng.choice([1e5, 2e6, 5e6, 1e8]) for _ in range(k)]      # ns between writes
    p = rng.random() * 0.6
    events = []                                                       # (write time, publisher, seq)
    for i in range(k):
        t = rng.uniform(0.0, 1e9) if apart else 0.0
        for j in range(n[i]):
            t += period[i] * rng.uniform(0.5, 1.5)
            events.append((t, i, offset[i] + 1 + j))
    events.sort()
    started = sorted(min(e[0] for e in events if e[1] == i) for i in range(k))
    g, lost, burst = SequenceGaps(), 0, 0
    for t, i, s in events:
        matched = sum(1 for t0 in started if t0 <= t)                  # publishers the recorder sees now
        if burst == 0 and rng.random() < 0.02:
            burst = rng.randint(1, 50)                                # a starved reader: a run of drops
        edge = s in (1 + offset[i], n[i] + offset[i])                 # first and last arrive
        if not edge and (burst > 0 or rng.random() < p):
            lost += 1
            burst = max(0, burst - 1)
        else:
            g.add(s, int(t), matched)
    assert g.streams == k
    assert g.before_first == sum(offset)
    if k == 1 or apart:
        assert g.lost == lost
    else:
        assert g.lost <= lost


@pytest.mark.ros
def test_recorder_counts_what_its_full_queue_dropped(ros_context, tmp_path, monkeypatch):
    """Recorder queue of 5, its thread held up (the recorder's lock) while 100 messages are published and
    delivered: the bag holds the newest ones in order, and bag + lost (+ published before the match) = 100."""
    from cartpend_msgs.msg import ForceCommand
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from cartpend_bringup import bag_recover, bags, recorder

    monkeypatch.setattr(recorder, "SUBSCRIPTION_DEPTH", 5)
    node = ros_context.make_node("rec_host")
    source = ros_context.make_node("source")
    pub = source.create_publisher(ForceCommand, "/loss/force_command",
                                  QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    probe_got = []
    source.create_subscription(ForceCommand, "/loss/force_command", probe_got.append,
                               QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    executor = ros_context.make_executor(node, source)
    rec = recorder.BagRecorder(node, tmp_path / "bag", ["/loss/force_command"], log=lambda s: None)
    try:
        assert ros_context.spin_until(executor, lambda: pub.get_subscription_count() >= 2
                                      and rec.matched("/loss/force_command") >= 1, timeout_sec=30.0)
        with rec._lock:                  # the taking thread blocks at its next write; the queue overflows
            for k in range(100):
                pub.publish(ForceCommand(force=float(k)))
            assert ros_context.spin_until(executor, lambda: len(probe_got) == 100, timeout_sec=30.0)
            executor.spin_once(timeout_sec=0.2)
        path = rec.close()
    finally:
        if not rec._closed:
            rec.close()
    loss = rec.loss()["/loss/force_command"]
    forces = [m.force for _t, _s, m in bags.read_bag(path)]
    assert len(forces) == rec.counts["/loss/force_command"] == loss["received"]
    assert forces == sorted(forces) and forces[-1] == 99.0          # the newest are kept, in order
    assert loss["received"] + loss["lost"] + loss["before_first"] == 100
    assert loss["lost"] >= 100 - 5 - 1 - loss["before_first"]     # 5 queued, 1 taken before the hold
    assert loss["publishers"] == 1
    assert bags.bag_loss(path) == {"/loss/force_command": loss}
    # the bag's MCAP message records carry the publisher's sequence numbers: force k was its (k+1)-th message
    found = bag_recover.scan_mcap(next(path.glob("*.mcap")))
    seqs = [m[3] for m in found["messages"]]
    assert seqs == [int(f) + 1 for f in forces]
    assert sum(b - a - 1 for a, b in zip(seqs, seqs[1:])) == loss["lost"]


@pytest.mark.ros
@pytest.mark.multiproc
@pytest.mark.timeout(300)
def test_cartpend_record_reports_its_loss_under_a_burst(tmp_path, multiproc_env):
    """A keep-last-1 reliable publisher sends 3000 messages as fast as it can to ``cartpend record`` (another
    process): whatever the recorder got, bag count + reported lost + not sent to it (before the match) =
    3000, the same in the printed summary and in metadata.yaml; the bag's counts are increasing."""
    import rclpy
    import rclpy.context
    import rclpy.node
    from cartpend_msgs.msg import ForceCommand
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from cartpend_bringup import bags
    from cartpend_bringup.cli import node_executable

    topic = f"/burst_{id(tmp_path) % 100000}/force_command"
    bag = tmp_path / "bag"
    rec = subprocess.Popen([node_executable("cartpend_bringup", "cartpend"), "record", "-o", str(bag), topic],
                           env=multiproc_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(multiproc_env["ROS_DOMAIN_ID"]))
    try:
        node = rclpy.node.Node("burst", context=ctx)
        pub = node.create_publisher(ForceCommand, topic, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        end = time.monotonic() + 120.0
        while pub.get_subscription_count() < 1 and time.monotonic() < end:
            time.sleep(0.02)
        assert pub.get_subscription_count() >= 1, "the recorder did not subscribe"
        for k in range(3000):
            pub.publish(ForceCommand(force=float(k)))
        # a reliable writer repairs its last message until the recorder acknowledges it; a repair waits
        # for the writer's next heartbeat (Fast DDS: every 3 s), so a fixed 2 s sleep lost it now and
        # then (seen in CI: 2404 received, the last one 2998 or earlier)
        from rclpy.duration import Duration
        assert pub.wait_for_all_acked(Duration(seconds=60)), "the recorder never acknowledged the burst"
        out, err = None, None
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=120)
        node.destroy_node()
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate(timeout=10)
        ctx.try_shutdown()
    assert rec.returncode == 0, err
    assert "Traceback" not in err
    loss = bags.bag_loss(bag)[topic]
    forces = [m.force for _t, _s, m in bags.read_bag(bag)]
    assert len(forces) == loss["received"] and forces == sorted(forces) and forces[-1] == 2999.0
    assert loss["received"] + loss["lost"] + loss["before_first"] == 3000
    assert f"{topic}: {len(forces)}, lost {loss['lost']} " in err
    assert ("warning" in err) == (loss["lost"] > 0)
