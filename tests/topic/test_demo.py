"""The main job as a user runs it: ``cartpend demo`` in lockstep, with its own processes and sequence.

The demo starts the ``simulator`` and ``controller`` executables, holds the cart with ``pid_cart``,
records a bag, switches to the swing-up through ``controller/select`` and summarises.  Lockstep makes the
run independent of the machine's speed.  What is asserted comes from the bag, not from the demo's own
summary alone: the pendulum started hanging, ends upright and stays within the rail and the force limit,
and the plant never waited in vain (every state from the first command to the end of the recording is
answered by a force_command with its stamp: a controller that blocks its executor, as a switch that
built the new controller in the executor did, lets the lockstep plant free-run at 0 N).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]


def _bag_stamps(bag):
    from rosbags.highlevel import AnyReader

    from cartpend_bringup.msgdefs import typestore

    states, commands = {}, {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in ("/joint_states", "/force_command")]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            s = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            if conn.topic == "/joint_states":
                states[s] = list(msg.position) + list(msg.velocity) + [msg.effort[0]]
            else:
                commands[s] = msg.force
    return states, commands


def test_demo_in_lockstep_swings_up_and_balances_with_every_state_answered(multiproc_env, tmp_path):
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "cartpend_bringup.cli", "demo", "--mode", "lockstep", "--no-gif",
                        "--duration", "6", "-o", str(out)], env=multiproc_env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["upright_at_end"] is True and summary["time_to_upright_s"] is not None, summary
    assert summary["controller"] == "trajopt_swingup"

    states, commands = _bag_stamps(out / "bag")
    stamps = sorted(states)
    first_cmd = min(commands)
    answered = [s for s in stamps if s >= first_cmd]
    # the last state may be published after the controller's last answer was recorded
    missing = [s for s in answered[:-2] if s not in commands]
    assert not missing, f"{len(missing)} states never answered (plant free-ran), first at {missing[0]}"
    x = np.array([states[s] for s in stamps])
    assert abs(x[0, 1]) < 1e-9 and abs(x[0, 2]) < 1e-9                    # it started hanging at rest
    wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi   # noqa: E731
    assert abs(wrap(x[-1, 1] - math.pi)) < 0.05 and abs(wrap(x[-1, 2])) < 0.05   # upright at the end
    assert np.max(np.abs(x[:, 0])) < 0.5                                 # the lab rail: +-0.5 m
    assert np.max(np.abs(x[:, 6])) <= 40.0 + 1e-9                        # the lab force limit


def test_a_demo_whose_simulator_never_publishes_fails_with_one_message(multiproc_env, tmp_path):
    """A start-up that times out (here: 1 s for the simulator's first state, far too short) is a failed
    demo: exit 1 and what failed, never a traceback from reading back the empty recording."""
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "cartpend_bringup.cli", "demo", "--no-gif", "--startup-timeout", "1",
                        "-o", str(out)], env=multiproc_env, capture_output=True, text=True, timeout=600)
    text = p.stdout + p.stderr
    assert p.returncode == 1, text[-3000:]
    assert "FAILED: timed out after 1 s" in text
    assert "Traceback" not in text, text[-3000:]
