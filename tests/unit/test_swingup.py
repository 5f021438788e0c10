"""energy_swingup: the energy law, the region-of-attraction estimate and the hybrid switch.

Pure simulation (no rclpy).  References: the plant's forward dynamics (the commanded cart
acceleration is what the force produces), the analytic energies at rest, a toy problem with a
known region (bisection of the ROA level), and independent closed-loop simulations with the
project's simulator from states inside the estimated catch region.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops, rk4_step
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import wrap_angle
from cartpend_sim.model.params import ParameterError

from cartpend_control.design.energy import pendulum_energy, upright_energy
from cartpend_control.design.roa import estimate_roa_level, sample_ellipsoid
from cartpend_control.registry import make_controller
from cartpend_control.controllers.energy_swingup import EnergySwingup
from _support.controllers import build
from cartpend_control.metrics import time_to_upright as swingup_time

LAB = load_preset("lab")[0]
RAIL, FLIM, DT = 1.0, 40.0, 0.005
STOPS = EndStops.for_plant(LAB, RAIL)
#: fewer ROA samples than the default keep the estimate at construction quick in tests
FAST = {"energy_swingup.roa_samples": 60}
DELTA_E = 2.0 * LAB.gravity * (LAB.mass.P1 + LAB.mass.P2)   # E_up - E_down, J


@pytest.fixture(scope="module")
def ctrl():
    return build("energy_swingup", LAB, FAST, dt=DT, force_limit=FLIM, rail_length=RAIL)


def closed_loop(c, x0, t_final):
    return simulate(LAB, x0, t_final, dt_out=DT, controller=c, control_period=DT, force_limit=FLIM,
                    method="rk4", dt=DT, end_stops=STOPS)


def test_roa_bisection_finds_a_known_region():
    """Toy problem: 'converges' iff |x| < 1 with P = I, so the level is c = 1."""
    P = np.eye(3)
    c = estimate_roa_level(P, lambda x: np.linalg.norm(x, axis=1) < 1.0, c_max=100.0,
                           n_samples=50, iterations=30)
    assert 0.98 < c <= 1.0
    rng = np.random.default_rng(0)
    inside = sample_ellipsoid(np.diag([1.0, 4.0, 9.0]), 2.0, 500, rng)
    assert np.all(np.einsum("ni,ij,nj->n", inside, np.diag([1.0, 4.0, 9.0]), inside) <= 2.0 + 1e-12)
    surface = sample_ellipsoid(np.diag([1.0, 4.0, 9.0]), 2.0, 20, rng, surface=True)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", surface, np.diag([1.0, 4.0, 9.0]), surface), 2.0)


def test_states_inside_the_estimated_catch_region_are_balanced(ctrl):
    """Independent check of the estimate: fresh samples at 0.9 c, the full hybrid controller, the
    project's simulator with end stops; all end balanced and on the rail."""
    assert ctrl.catch_level > 0
    rng = np.random.default_rng(12345)
    de = sample_ellipsoid(ctrl.lqr.S[:6, :6], 0.9 * ctrl.catch_level, 6, rng, surface=True)
    for d in de:
        x0 = ctrl.lqr.x_eq + d
        tr = closed_loop(ctrl, x0, 2.5)
        assert ctrl.status().phase == "balance"
        assert np.abs(tr.x[:, 0]).max() < RAIL / 2
        assert np.abs(wrap_angle(tr.x[-1, 1] - np.pi)) < 0.01 and np.abs(tr.x[-1, 2]) < 0.01


#: the swing-up law alone: catch disabled (a vanishing ellipsoid, no predicted test)
NO_CATCH = {**FAST, "energy_swingup.catch_scale": 1e-12, "energy_swingup.catch_horizon": 0.0}


def test_energy_law_pumps_to_the_upright_energy_within_the_limits():
    """The Astrom-Furuta energy term alone (no elbow damping) regulates E_p to the upright energy."""
    c = build("energy_swingup", LAB, {**NO_CATCH, "energy_swingup.elbow_damping": 0.0}, dt=DT, force_limit=FLIM,
                      rail_length=RAIL)
    tr = closed_loop(c, np.zeros(6), 6.0)
    err = pendulum_energy(LAB, tr.x) - upright_energy(LAB)
    assert err[0] == pytest.approx(-DELTA_E, rel=1e-12)
    reached = np.flatnonzero(np.abs(err) < 0.05 * DELTA_E)
    assert reached.size and tr.t[reached[0]] < 2.0
    assert np.abs(err[tr.t > 3.0]).max() < 0.15 * DELTA_E      # held near the upright energy
    assert np.abs(tr.force).max() <= FLIM
    assert np.abs(tr.x[:, 0]).max() < RAIL / 2                 # never reaches the end stops
    assert c.status().phase == "swingup"


def test_swings_up_and_balances_from_hanging_at_rest(ctrl):
    """The nominal lab plant (1 kHz RK4 physics, end stops, 200 Hz ZOH control): from hanging at
    rest the hybrid controller swings up and balances within 6 s, within the force limit, the cart
    never at the end stops."""
    tr = simulate(LAB, np.zeros(6), 8.5, dt_out=DT, controller=ctrl, control_period=DT,
                  force_limit=FLIM, method="rk4", dt=0.001, end_stops=STOPS)
    ts = swingup_time(tr.t, tr.x)
    assert ts < 6.0
    assert ctrl.status().phase == "balance" and ctrl.catch_attempts >= 1
    assert np.abs(tr.force).max() <= FLIM
    assert np.abs(tr.x[:, 0]).max() < RAIL / 2 - 0.05
    # at rest upright at the end: arms within 0.01 rad, the cart near the middle
    assert np.abs(wrap_angle(tr.x[-1, 1] - np.pi)) < 0.01 and np.abs(tr.x[-1, 2]) < 0.01
    assert abs(tr.x[-1, 0]) < 0.05


def _numpy_catch_rollout(x0, K, steps, half):
    """The predicted catch test on the numpy model (stepper.rk4_step): the saturated discrete LQR at
    DT, two RK4 steps a period, the cart within +-half, ending within 0.02 rad and 0.5 rad/s of upright."""
    x = np.array(x0, dtype=float)
    for _ in range(steps):
        e = np.array([x[0], wrap_angle(x[1] - np.pi), wrap_angle(x[2]), x[3], x[4], x[5]])
        u = float(np.clip(-K @ e, -FLIM, FLIM))
        for _ in range(2):
            x = rk4_step(LAB, x, u, DT / 2)
        if not (abs(x[0]) <= half and np.all(np.isfinite(x))):
            return False
    return bool(abs(wrap_angle(x[1] - np.pi)) < 0.02 and abs(wrap_angle(x[2])) < 0.02
                and abs(x[4]) < 0.5 and abs(x[5]) < 0.5)


def test_predicted_catch_test_against_independent_simulations(ctrl):
    """States outside the ellipsoid (V = 3 c): the predicted test accepts some and rejects
    others; every accepted state is balanced by the LQR law in the project's simulator (1 kHz RK4,
    end stops), which the test runs on its own."""
    S = ctrl.lqr.S[:6, :6]
    rng = np.random.default_rng(2024)
    de = sample_ellipsoid(S, 3.0 * ctrl.catch_level, 40, rng, surface=True)
    K = ctrl.lqr.K[0, :6]

    def lqr_law(t, x):
        return float(np.clip(-K @ ctrl.lqr.error(x), -FLIM, FLIM))

    verdicts = [ctrl.predicted_catch(ctrl.lqr.x_eq + d) for d in de]
    assert any(verdicts) and not all(verdicts)
    for d, ok in zip(de, verdicts):
        if not ok:
            continue
        tr = simulate(LAB, ctrl.lqr.x_eq + d, 2.0, dt_out=DT, controller=lqr_law, control_period=DT,
                      force_limit=FLIM, method="rk4", dt=0.001, end_stops=STOPS)
        assert np.abs(tr.x[:, 0]).max() < RAIL / 2
        assert np.abs(wrap_angle(tr.x[-1, 1] - np.pi)) < 0.05 and np.abs(tr.x[-1, 2]) < 0.05
    # the compiled test agrees with the same rollout written here on the numpy model
    pairs = list(zip(de, verdicts))
    for d, ok in [q for q in pairs if q[1]][:4] + [q for q in pairs if not q[1]][:4]:
        assert _numpy_catch_rollout(ctrl.lqr.x_eq + d, K, ctrl.catch_steps, ctrl.predict_half_rail) == ok
    # disabled: never predicts
    off = build("energy_swingup", LAB, {**FAST, "energy_swingup.catch_horizon": 0.0}, dt=DT, force_limit=FLIM,
                        rail_length=RAIL)
    assert not any(off.predicted_catch(off.lqr.x_eq + d) for d in de)


def test_commanded_acceleration_is_realised_by_the_force():
    """In the swing-up phase the force is the collocated PFL of the law's acceleration, clipped only
    where the force limit binds: the plant's forward dynamics return that acceleration."""
    flim = 10.3  # about the median requested force over these states: binds for some
    c = build("energy_swingup", LAB, FAST, dt=DT, force_limit=flim, rail_length=RAIL)
    rng = np.random.default_rng(7)
    clipped = free = 0
    for x in rng.uniform([-0.3, -3, -3, -1, -8, -8], [0.3, 3, 3, 1, 8, 8], size=(100, 6)):
        c.reset(0.0, x)
        f = c(0.0, x)
        if c.status().phase != "swingup":
            continue
        a = dyn.forward_dynamics(LAB, x[:3], x[3:], f)[0]
        if not c.status().saturated:
            assert a == pytest.approx(c.swingup_acceleration(x), rel=1e-9, abs=1e-9)
            free += 1
        else:
            assert abs(f) == flim
            clipped += 1
    assert free > 20 and clipped > 20


def test_hybrid_switch_catches_and_falls_back_with_hysteresis():
    """The ellipsoid part of the switch (predicted test off): catch inside c_in, keep balancing
    between c_in and c_out, fall back after fallback_steps periods beyond c_out."""
    ctrl = build("energy_swingup", LAB, {**FAST, "energy_swingup.catch_horizon": 0.0,
                               "energy_swingup.fallback_steps": 3},
                         dt=DT, force_limit=FLIM, rail_length=RAIL)
    S = ctrl.lqr.S[:6, :6]
    rng = np.random.default_rng(3)
    x_up = ctrl.lqr.x_eq

    def at_level(v):
        return x_up + sample_ellipsoid(S, v, 1, rng, surface=True)[0]

    ctrl.reset(0.0, np.zeros(6))
    ctrl(0.0, np.zeros(6))
    assert ctrl.status().phase == "swingup"
    x = at_level(2.0 * ctrl.c_in)                     # outside c_in: stay in swing-up
    ctrl(0.005, x)
    assert ctrl.status().phase == "swingup"
    x = at_level(0.5 * ctrl.c_in)                     # inside: catch
    ctrl(0.01, x)
    assert ctrl.status().phase in ("catch", "balance") and "caught" in ctrl.status().message
    x = at_level(0.5 * (ctrl.c_in + ctrl.c_out))      # between c_in and c_out: keep balancing
    ctrl(0.015, x)
    assert ctrl.status().phase in ("catch", "balance")
    x = at_level(1.5 * ctrl.c_out)                    # beyond c_out: two periods are tolerated,
    ctrl(0.02, x)
    ctrl(0.025, x)
    assert ctrl.status().phase in ("catch", "balance")
    ctrl(0.03, x)                                     # the third returns to swing-up
    assert ctrl.status().phase == "swingup" and "lost" in ctrl.status().message
    ctrl.reset(0.0, x_up)
    ctrl(0.0, x_up)
    assert ctrl.status().phase == "balance"


def test_status_reports_the_energy_error(ctrl):
    ctrl.reset(0.0, np.zeros(6))
    ctrl(0.0, np.zeros(6))
    assert ctrl.status().energy_error == pytest.approx(-DELTA_E, rel=1e-12)
    x = np.array([0.0, math.pi, 0.0, 0.0, 0.0, 0.0])
    ctrl.reset(0.0, x)
    ctrl(0.0, x)
    assert abs(ctrl.status().energy_error) < 1e-12
    assert ctrl.status().controller == "energy_swingup"


def test_registry_and_parameters():
    c = make_controller("energy_swingup", FAST, LAB, dt=DT, force_limit=FLIM, rail_length=RAIL)
    assert isinstance(c, EnergySwingup)
    with pytest.raises(ParameterError, match="energy_swingup.gain.*valid names.*energy_swingup.accel_max"):
        build("energy_swingup", LAB, {**FAST, "energy_swingup.gain": 1.0}, dt=DT, force_limit=FLIM)
    with pytest.raises(ParameterError, match="energy_swingup.fallback_scale must be .*>= 1"):
        build("energy_swingup", LAB, {**FAST, "energy_swingup.fallback_scale": 0.5}, dt=DT, force_limit=FLIM)
    with pytest.raises(ParameterError, match="energy_swingup.catch_delay"):
        build("energy_swingup", LAB, {**FAST, "energy_swingup.catch_delay": 2}, dt=DT, force_limit=FLIM)
    with pytest.raises(ParameterError, match="energy_swingup.catch_horizon"):
        build("energy_swingup", LAB, {**FAST, "energy_swingup.catch_horizon": -1.0}, dt=DT, force_limit=FLIM)
    # the catching LQR reads lqr_upright.* from the same mapping
    with pytest.raises(ParameterError, match="lqr_upright.r"):
        build("energy_swingup", LAB, {**FAST, "lqr_upright.r": -1.0}, dt=DT, force_limit=FLIM)
