"""ControllerCore (the controller node without ROS) against exact references.

The plant is integrated independently (scipy's DOP853 at rtol 1e-12 of the model library's forward
dynamics, commands taking effect at known times), the controller is a probe that records the (t, x) it
is evaluated at, so that what the core hands the controller can be compared with the true state at the
time the command acts: the latency compensation, the estimator for position-only drivers, the control
grid, jump and gap handling, and the fault rules.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_control.controller_core import ControllerCore, parse_joint_state, StateParseError
from cartpend_control.controller_config import CoreConfig
from cartpend_sim.model import dynamics as dyn

PLANT = load_preset("lab")[0]
NS = 1_000_000_000


class Probe:
    """A controller that records its calls and returns a known force law f(t) = 5 sin(7 t) + 2 (N)."""

    name = "probe"

    def __init__(self):
        self.calls = []
        self.resets = []

    def reset(self, t0, x0):
        self.resets.append((t0, np.array(x0)))

    def __call__(self, t, x):
        self.calls.append((t, np.array(x)))
        return 5.0 * math.sin(7.0 * t) + 2.0

    def status(self):
        from cartpend_control.base import ControllerStatus
        return ControllerStatus(self.name, "probe", math.nan, False, "")


def exact_flow(x0, t0, t1, force):
    """The state at t1 from x0 at t0 under a constant force: DOP853 at rtol 1e-12 (independent of RK4)."""
    if t1 <= t0:
        return np.array(x0, dtype=float)
    sol = solve_ivp(lambda _t, x: dyn.state_derivative(PLANT, x, force), (t0, t1), x0, method="DOP853",
                    rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


def core(**cfg):
    """A core with the probe controller; its evaluation clock stands still (evaluations take 0 s), so the
    latency horizon is exactly the state's age plus latency_extra."""
    probe = Probe()
    return ControllerCore(CoreConfig(**cfg), probe, PLANT, clock=lambda: 0.0), probe


def test_parse_accepts_position_only_and_rejects_what_it_cannot_use():
    q, qd, f = parse_joint_state(["elbow", "cart_slider", "shoulder"], [3.0, 1.0, 2.0], [], [])
    assert q.tolist() == [1.0, 2.0, 3.0] and qd is None and f is None
    q, qd, f = parse_joint_state(["cart_slider", "shoulder", "elbow"], [1, 2, 3], [4, 5, 6], [7, 0, 0])
    assert qd.tolist() == [4, 5, 6] and f == 7.0
    for args, why in [((["cart_slider", "shoulder"], [1, 2], [], []), "must name the joints"),
                      ((["cart_slider", "shoulder", "elbow"], [1, 2], [], []), "one position per name"),
                      ((["cart_slider", "shoulder", "elbow"], [1, 2, 3], [1, 2], []), "velocity must be empty"),
                      ((["cart_slider", "shoulder", "elbow"], [1, math.nan, 3], [], []), "finite")]:
        with pytest.raises(StateParseError, match=why):
            parse_joint_state(*args)


def test_lockstep_answers_every_state_and_evaluates_on_the_grid():
    c, probe = core(lockstep=True, control_rate=200.0)
    x = np.array([0.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    answered = []
    for k in range(10):                                  # states at 500 Hz
        cmd = c.on_state(int(2_000_000 * k), x[:3], x[3:], None, now=0.0)
        answered.append(cmd)
    assert all(a is not None for a in answered)
    t_eval = [t for t, _ in probe.calls]
    # grid 0, 5, 10, 15 ms of stamps: evaluated at the first state at or after each grid point
    assert t_eval == pytest.approx([0.0, 0.006, 0.010, 0.016])
    assert [a.evaluated for a in answered] == [True, False, False, True, False, True, False, False, True, False]


def test_realtime_publishes_evaluations_only():
    c, probe = core(lockstep=False, control_rate=200.0, latency_compensation=False)
    x = np.zeros(6)
    out = [c.on_state(int(2_000_000 * k), x[:3], x[3:], None, now=0.002 * k + 1e-4) for k in range(10)]
    assert [o is not None for o in out] == [True, False, False, True, False, True, False, False, True, False]


@pytest.mark.parametrize("delay_s", [0.004, 0.010])
def test_latency_compensation_hands_the_controller_the_state_when_the_command_acts(delay_s):
    """Lockstep with a known plant delay D (latency_extra = D, like the simulator's command_delay): each
    command computed from the state stamped t_k acts from t_k + D.  The core must evaluate the controller
    at (t_k + D, x(t_k + D)); x(t_k + D) comes from an exact integration of the delayed loop."""
    dt = 0.005
    c, probe = core(lockstep=True, control_rate=200.0, latency_extra=delay_s)
    x = np.array([0.05, 0.3, -0.2, 0.1, -0.5, 0.8])
    schedule = [(-math.inf, 0.0)]                        # (time it takes effect, force)

    def force_at(t):
        return [f for ts, f in schedule if ts <= t + 1e-12][-1]
    truth, measured = {}, []
    for k in range(40):
        t = k * dt
        measured.append(x.copy())
        cmd = c.on_state(round(t * NS), x[:3], x[3:], force_at(t), now=t)
        assert cmd.evaluated
        schedule.append((t + delay_s, cmd.force))
        a = t
        for b in sorted({t + dt} | {ts for ts, _ in schedule if t < ts <= t + dt}):
            x = exact_flow(x, a, b, force_at(a))
            truth[round(b, 9)] = x.copy()
            a = b
    assert [round(tc - k * dt, 12) for k, (tc, _) in enumerate(probe.calls)] == [delay_s] * 40
    errs = [np.max(np.abs(xc - truth[round(tc, 9)])) for tc, xc in probe.calls if round(tc, 9) in truth]
    assert len(errs) >= 38
    assert max(errs) < 1e-7, max(errs)                   # RK4 at 1 ms steps against DOP853
    # what the controller would have been given without compensation: the state D old
    stale = [np.max(np.abs(measured[k] - truth[round(k * dt + delay_s, 9)])) for k in range(1, 30)]
    assert min(stale) > 1e3 * max(errs)


def test_a_reset_is_made_at_the_state_predicted_to_when_the_first_command_acts():
    """The first state a node reads can be old (measured: 94 ms at a controller's start).  The
    controller is reset at the first evaluation's (t_act, x_pred), not at the stale stamp, so its
    first call comes at its reset time (a plan in time starts when its force starts acting); the
    state is the flow over the age (DOP853), a moving arm's too."""
    c, probe = core(lockstep=False, control_rate=200.0)
    x = np.array([0.01, 0.3, -0.2, 0.1, 1.5, -1.0])
    c.on_state(0, x[:3], x[3:], 2.0, now=0.094)          # 94 ms old; the driver applies 2 N
    (t0, x0), = probe.resets
    (t1, x1), = probe.calls
    assert t0 == t1 == pytest.approx(0.094 + min(0.094, 0.005))     # age + transport bound
    assert np.array_equal(x0, x1)
    assert np.allclose(x0, exact_flow(x, 0.0, t0, 2.0), atol=1e-6)
    assert not np.allclose(x0, x, atol=1e-2)               # the arm moved meanwhile
    # lockstep: the plant waits, the reset is at the state itself
    c, probe = core(lockstep=True, control_rate=200.0)
    c.on_state(0, x[:3], x[3:], 2.0, now=0.094)
    assert probe.resets[0][0] == 0.0 and np.array_equal(probe.resets[0][1], x)


def test_realtime_horizon_covers_the_age_of_the_state():
    c, probe = core(lockstep=False, control_rate=200.0, latency_extra=0.002)
    x = np.array([0.0, 0.2, 0.0, 0.0, 1.0, 0.0])
    c.on_state(0, x[:3], x[3:], 0.0, now=0.0)               # first: establishes the clock offset 0
    cmd = c.on_state(5_000_000, x[:3], x[3:], 0.0, now=0.008)   # arrives 3 ms after its stamp
    assert cmd is not None
    t_call, _ = probe.calls[-1]
    assert t_call == pytest.approx(0.005 + 0.003 + 0.002, abs=2e-4)


def test_a_foreign_driver_clock_is_measured_relative_to_its_freshest_state():
    c, probe = core(lockstep=False, control_rate=200.0)
    x = np.zeros(6)
    offset = 1234.5                                          # the driver's clock is 1234.5 s behind ours
    for k in range(4):
        c.on_state(round(0.005 * k * NS), x[:3], x[3:], 0.0, now=0.005 * k + offset + (0.004 if k == 3 else 0.0005))
    stats = c.latency_stats()
    assert stats["foreign_clock"] is True
    t_call = probe.calls[-1][0]
    assert t_call == pytest.approx(0.015 + 0.0035, abs=2e-4)     # 3.5 ms older than the freshest


def test_a_jump_after_a_50_ms_gap_resets_and_a_consistent_gap_does_not():
    """Issue 12: the trapezoid check covers gaps up to 20 ms; longer gaps (up to state_timeout) are
    checked against the model, so a teleport after 50 ms is caught and a free swing over 50 ms is not."""
    c, probe = core(lockstep=True, control_rate=200.0)
    x0 = np.array([0.0, 1.0, 0.5, 0.0, 0.0, 0.0])
    c.on_state(0, x0[:3], x0[3:], 0.0, now=0.0)
    x1 = exact_flow(x0, 0.0, 0.05, 0.0)                      # the true motion over the gap
    c.on_state(50_000_000, x1[:3], x1[3:], 0.0, now=0.05)
    assert c.counts["jumps"] == 0 and len(probe.resets) == 1
    x2 = exact_flow(x1, 0.05, 0.10, 0.0)
    x2[1] += 0.3                                             # teleported by 0.3 rad during the gap
    c.on_state(100_000_000, x2[:3], x2[3:], 0.0, now=0.10)
    assert c.counts["jumps"] == 1 and len(probe.resets) == 2
    assert probe.resets[-1][0] == pytest.approx(0.10)


def test_missed_states_are_counted_from_stamp_gaps():
    c, _ = core(lockstep=False, control_rate=200.0)
    x = np.zeros(6)
    stamps = [0, 2, 4, 6, 12, 14, 20]                        # ms: 2 missing after 6, 2 after 14
    for s in stamps:
        c.on_state(s * 1_000_000, x[:3], x[3:], 0.0, now=s * 1e-3)
    assert c.counts["missed"] == 4


def test_stale_state_gives_zero_force_and_fresh_state_resets():
    c, probe = core(lockstep=False, control_rate=200.0, state_timeout=0.1)
    x = np.zeros(6)
    assert c.on_state(0, x[:3], x[3:], 0.0, now=0.0).force != 0.0
    cmd = c.on_deadline(now=0.2)
    assert cmd.force == 0.0 and c.stale and c.phase() == "fault"
    cmd = c.on_state(200_000_000, x[:3], x[3:], 0.0, now=0.2001)
    assert not c.stale and cmd is not None and cmd.force != 0.0
    assert len(probe.resets) == 2


def test_a_failing_controller_gives_zero_force_and_is_counted():
    c, probe = core(lockstep=True)
    probe.__call__ = None

    class Bad(Probe):
        def __call__(self, t, x):
            raise RuntimeError("boom")
    c.install(Bad())
    cmd = c.on_state(0, np.zeros(3), np.zeros(3), 0.0, now=0.0)
    assert cmd.force == 0.0 and c.counts["errors"] == 1 and "boom" in c.fault_message


def test_position_only_states_at_100_hz_are_estimated_and_filled_between_samples():
    """A driver publishing positions only at 100 Hz; control at 200 Hz.  The estimator supplies the
    rates: after 0.3 s the states handed to the controller match the exact trajectory, and the deadline
    path evaluates between samples on the prediction."""
    c, probe = core(lockstep=False, control_rate=200.0, latency_compensation=True)
    x = np.array([0.0, 0.4, -0.3, 0.0, 0.0, 0.0])
    t = 0.0
    f_applied = 0.0
    errs_late = []
    for k in range(80):                                      # 0.8 s at 100 Hz
        t = 0.01 * k
        cmd = c.on_state(round(t * NS), x[:3], None, f_applied, now=t)
        if cmd is not None:
            f_applied = cmd.force
        mid = c.on_deadline(now=t + 0.0055)                  # between samples, a period after the last
        # the plant: the command published at t acts from t (no delay), the mid one from t + 5.5 ms
        if mid is not None:
            x_mid = exact_flow(x, t, t + 0.0055, f_applied)
            t_call, x_call = probe.calls[-1]
            if t > 0.3:
                errs_late.append(np.max(np.abs(x_call - x_mid)))
            f_applied = mid.force
            x = exact_flow(x_mid, t + 0.0055, t + 0.01, f_applied)
        else:
            x = exact_flow(x, t, t + 0.01, f_applied)
    assert c.counts["estimated"] == 80
    assert len(errs_late) > 20
    assert max(errs_late) < 0.02, max(errs_late)          # rates estimated to within 0.02 (rad/s, m/s)


def _swing(t):
    """A smooth state trajectory (m, rad and their rates): the arms swinging, the cart moving."""
    return np.array([0.1 * math.sin(3 * t), 1.0 * math.cos(5 * t), 0.4 * math.sin(9 * t),
                     0.3 * math.cos(3 * t), -5.0 * math.sin(5 * t), 3.6 * math.cos(9 * t)])


@pytest.mark.parametrize("drop", [(), (7, 8, 23)])
def test_states_read_from_their_stamp_alone_between_grid_points_give_the_same_loop(drop):
    """Realtime, 500 Hz states with velocities, 200 Hz control: a node that passes only the states that
    reach the grid to on_state (between_grid counts the others from their stamps) sends exactly the
    commands, at exactly the stamps, of a node that passes every state, and counts the same states and
    missed states (with states lost on the way, too)."""
    full, probe_full = core(lockstep=False, control_rate=200.0, latency_extra=0.001)
    lazy, probe_lazy = core(lockstep=False, control_rate=200.0, latency_extra=0.001)
    out_full, out_lazy, skipped = [], [], 0
    for k in range(60):
        if k in drop:
            continue
        t = 0.002 * k
        x, ns, now = _swing(t), 2_000_000 * k, 0.002 * k + 3e-4
        cmd = full.on_state(ns, x[:3], x[3:], 0.0, now=now)
        if cmd is not None:
            out_full.append((cmd.stamp_ns, cmd.force))
        if lazy.between_grid(ns, now):
            skipped += 1
            continue
        cmd = lazy.on_state(ns, x[:3], x[3:], 0.0, now=now)
        if cmd is not None:
            out_lazy.append((cmd.stamp_ns, cmd.force))
    assert out_lazy == out_full and len(out_full) >= 23
    assert [c[0] for c in probe_lazy.calls] == [c[0] for c in probe_full.calls]
    assert skipped >= 60 - len(drop) - len(out_full) - 1
    for key in ("states", "missed", "jumps", "resets"):
        assert lazy.counts[key] == full.counts[key], key
    assert lazy.counts["missed"] == len(drop)


def test_between_grid_never_skips_in_lockstep_with_the_estimator_or_before_a_reset():
    x = np.zeros(6)
    c, _ = core(lockstep=True, control_rate=200.0)
    c.on_state(0, x[:3], x[3:], 0.0, now=0.0)
    assert not c.between_grid(2_000_000, now=0.002)                 # lockstep answers every state
    c, _ = core(lockstep=False, control_rate=200.0)
    assert not c.between_grid(0, now=0.0)                           # no state yet
    c.on_state(0, x[:3], None, 0.0, now=0.0)                        # positions only: the estimator
    assert not c.between_grid(2_000_000, now=0.002)
    c, _ = core(lockstep=False, control_rate=200.0, state_timeout=0.1)
    c.on_state(0, x[:3], x[3:], 0.0, now=0.0)
    assert c.between_grid(2_000_000, now=0.002)
    assert not c.between_grid(2_000_000, now=0.002)                 # not newer than the latest used
    assert not c.between_grid(150_000_000, now=0.15)                # a broken time base: on_state resets
    c.install(Probe())
    assert not c.between_grid(4_000_000, now=0.004)                 # a new controller: reset at this state


def test_deadline_wait_says_when_the_deadline_can_act_and_it_acts_then():
    """The node wakes for the control deadline only when deadline_wait runs out: with a fast stream never
    (each state moves it on), after the last state at the fill (two periods) and then every period,
    and at state_timeout with zero force."""
    c, probe = core(lockstep=False, control_rate=200.0, state_timeout=0.1, latency_compensation=False)
    assert c.deadline_wait(now=0.0) == math.inf                    # no state yet
    x = np.zeros(6)
    for k in range(5):
        c.on_state(2_000_000 * k, x[:3], x[3:], 0.0, now=0.002 * k)
    now = 0.008
    assert c.deadline_wait(now) == pytest.approx(0.010)            # two periods after the last state
    assert c.on_deadline(now + 0.0099) is None
    calls = len(probe.calls)
    cmd = c.on_deadline(now + 0.0101)
    assert cmd is not None and cmd.evaluated and len(probe.calls) == calls + 1
    assert c.deadline_wait(now + 0.0101) == pytest.approx(0.9 * 0.005)
    assert c.deadline_wait(now + 0.05) == 0.0
    assert c.on_deadline(0.008 + 0.1001).force == 0.0 and c.stale  # stale: zero force
    assert c.deadline_wait(0.2) == 0.0                             # every period while stale
    assert core(lockstep=True)[0].deadline_wait(0.0) == math.inf
