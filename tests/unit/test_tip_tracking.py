"""tip_tracking: the path, the IK-based reference, and the closed-loop tracking spec on lab.

Spec (docs/swingup.md): default path (horizontal line at the hanging tip height, amplitude 0.15 m,
period 4 s, 4 s ramp), nominal lab plant, 200 Hz ZOH: after the ramp and one period, tip position
error RMS <= 2.5 mm and max <= 4 mm, within the force limit and the rail.  References: finite
differences, the forward kinematics, an RK4 simulation of the model (cartpend_sim.integrate.simulate).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model.kinematics import tip_jacobian, tip_position
from cartpend_sim.model.params import ParameterError

from cartpend_control.controllers.tip_tracking import TipTracking, path_point

LAB = load_preset("lab")[0]
RAIL, FORCE, DT = 1.0, 40.0, 0.005


@pytest.mark.parametrize("kind", ["line", "circle", "lissajous"])
def test_path_derivatives_match_finite_differences(kind):
    kw = dict(kind=kind, centre=(0.1, -0.5), amplitude=(0.12, 0.04), period=3.0, ramp=2.0)
    t = np.linspace(0.05, 8.0, 157)
    h = 1e-5
    r, v, a = path_point(t=t, **kw)
    rp, _, _ = path_point(t=t + h, **kw)
    rm, _, _ = path_point(t=t - h, **kw)
    np.testing.assert_allclose(v, (rp - rm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(a, (rp - 2 * r + rm) / h**2, atol=2e-4)
    # the ramp starts at the centre at rest and ends on the steady path
    r0, v0, a0 = path_point(t=0.0, **kw)
    np.testing.assert_allclose(r0, [0.1, -0.5], atol=1e-15)
    np.testing.assert_allclose(np.r_[v0, a0], 0.0, atol=1e-15)
    steady = dict(kw, ramp=0.0)
    np.testing.assert_allclose(path_point(t=t[t > 2.0], **kw)[0], path_point(t=t[t > 2.0], **steady)[0],
                               atol=1e-15)


def test_reference_is_the_leaning_hanging_pendulum():
    c = TipTracking(LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    t = np.linspace(0.0, 12.0, 301)
    q = c.reference_configuration(t)
    r, _, a = path_point(t=t, kind="line", centre=(0.0, -LAB.reach), amplitude=(0.15, 0.0),
                         period=4.0, ramp=4.0)
    tip = tip_position(LAB, q)                               # forward kinematics, not the IK
    np.testing.assert_allclose(tip[:, 0], r[:, 0], atol=1e-12)     # the tip x is on the path
    np.testing.assert_allclose(q[:, 2], 0.0, atol=1e-6)           # straight arms
    # the lean (the IK at full reach is conditioned like sqrt(eps): 1e-8 rad)
    np.testing.assert_allclose(np.tan(q[:, 1]), -a[:, 0] / LAB.gravity, atol=1e-7)
    # the tip stays within L (1 - cos theta) of the hanging height: second order in the lean
    assert np.max(np.abs(tip[:, 1] + LAB.reach)) < 0.5 * LAB.reach * np.max(q[:, 1] ** 2) + 1e-9


def test_reference_velocities_and_accelerations():
    c = TipTracking(LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    t = np.array([0.7, 3.1, 5.0, 9.37])
    x, qdd = c.reference(t)
    h = 1e-3      # the IK's 1e-8 rad jitter at full reach bounds how small h can be
    qp, qm = c.reference_configuration(t + h), c.reference_configuration(t - h)
    q0 = c.reference_configuration(t)
    np.testing.assert_allclose(x[:, :3], q0, atol=1e-7)
    np.testing.assert_allclose(x[:, 3:], (qp - qm) / (2 * h), atol=1e-4)
    np.testing.assert_allclose(qdd[:, :2], ((qp - 2 * q0 + qm) / h**2)[:, :2], atol=2e-2)
    assert np.max(np.abs(qdd[:, 2])) < 1e-2           # straight arms: no elbow motion
    # the joint velocities produce the path's tip velocity (x) through the tip Jacobian
    _, v, _ = path_point(t=t, kind="line", centre=(0.0, -LAB.reach), amplitude=(0.15, 0.0),
                         period=4.0, ramp=4.0)
    v_tip = np.einsum("nij,nj->ni", tip_jacobian(LAB, x[:, :3])[:, :2], x[:, 3:])
    np.testing.assert_allclose(v_tip[:, 0], v[:, 0], atol=1e-5)


def _run(ctrl, t_final):
    return simulate(LAB, np.zeros(6), t_final, dt_out=DT, controller=ctrl, control_period=DT,
                    force_limit=FORCE, method="rk4", dt=1e-3, end_stops=EndStops.for_plant(LAB, RAIL))


def _tip_error(ctrl, tr):
    p = ctrl.params
    r, _, _ = path_point(t=tr.t, kind=p["path"], centre=p["centre"], amplitude=p["amplitude"],
                         period=p["period"], ramp=p["ramp"])
    steady = tr.t >= p["ramp"] + p["period"]
    tip = tip_position(LAB, tr.x[:, :3])
    return tip[steady], r[steady]


def test_line_meets_the_tracking_spec():
    ctrl = TipTracking(LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    p = ctrl.params
    tr = _run(ctrl, p["ramp"] + 3 * p["period"])
    tip, r = _tip_error(ctrl, tr)
    err = np.linalg.norm(tip - r, axis=1)
    assert math.sqrt(np.mean(err**2)) <= 2.5e-3
    assert np.max(err) <= 4e-3
    assert np.max(np.abs(tr.force)) < FORCE and np.max(np.abs(tr.x[:, 0])) < RAIL / 2
    assert ctrl.status().phase == "tracking" and ctrl.status().message == ""


def test_feedforward_is_what_makes_it_accurate():
    """On a slow line (period 6 s) the inverse-dynamics feed-forward cuts the error several times."""
    errs = {}
    for ff in (True, False):
        ctrl = TipTracking(LAB, {"tip_tracking.period": 6.0, "tip_tracking.ramp": 3.0,
                                 "tip_tracking.feedforward": ff},
                           dt=DT, force_limit=FORCE, rail_length=RAIL)
        tip, r = _tip_error(ctrl, _run(ctrl, 3.0 + 2 * 6.0))
        errs[ff] = np.max(np.abs(tip[:, 0] - r[:, 0]))
    assert errs[True] < errs[False] / 3


def test_circle_height_is_not_trackable_with_passive_arms():
    """Asked for a 5 cm circle, the tip's x follows but its height stays at the hanging height:
    with passive arms only the lean (second order) can lift the tip."""
    ctrl = TipTracking(LAB, {"tip_tracking.path": "circle", "tip_tracking.amplitude": [0.05, 0.05]},
                       dt=DT, force_limit=FORCE, rail_length=RAIL)
    p = ctrl.params
    tr = _run(ctrl, p["ramp"] + 2 * p["period"])
    tip, r = _tip_error(ctrl, tr)
    assert np.max(np.abs(tip[:, 0] - r[:, 0])) < 2e-3
    assert np.max(np.abs(tip[:, 1] + LAB.reach)) < 1e-3      # never lifted
    assert np.max(r[:, 1] + LAB.reach) > 0.09                # while the circle rises 0.1 m
    assert "only the tip's x is tracked" in ctrl.status().message


def test_infeasible_paths_are_rejected():
    with pytest.raises(ParameterError, match="too fast"):
        TipTracking(LAB, {"tip_tracking.period": 0.5}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    with pytest.raises(ParameterError, match="beyond the rail"):
        TipTracking(LAB, {"tip_tracking.centre": [0.4, -LAB.reach]}, dt=DT, force_limit=FORCE,
                    rail_length=RAIL)
    with pytest.raises(ParameterError, match="tip_tracking.path"):
        TipTracking(LAB, {"tip_tracking.path": "square"}, dt=DT, force_limit=FORCE)


def test_fault_on_large_deviation():
    ctrl = TipTracking(LAB, {}, dt=DT, force_limit=FORCE, rail_length=RAIL)
    ctrl.reset(0.0, np.zeros(6))
    assert ctrl(0.0, np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])) == 0.0
    assert ctrl.status().phase == "fault"
    ctrl.reset(0.0, np.zeros(6))
    assert ctrl.status().phase == "tracking"
