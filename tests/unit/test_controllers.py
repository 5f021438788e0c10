"""Controllers library (cartpend_control): interface, parameters, registry, design helpers,
pid_cart, lqr_hanging, lqr_upright.  Pure simulation (no rclpy).

References used instead of the code's own output:
* ZOH discretisation: scipy.signal.cont2discrete; LQR: the Riccati equations' residuals.
* Collocated PFL and the arm-energy power balance: the plant library's forward dynamics and a
  finite difference of the energy along a simulated trajectory.
* PID: the continuous-time closed loop M s^2 + beta s plant with C(s) = kp + ki/s and the filtered
  derivative on the measurement, simulated with scipy.signal.lsim.
* Balancing with a constant force disturbance: the static equilibrium of the closed loop.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from cartpend_bringup.presets import load_preset
from cartpend_sim.integrate.simulate import simulate
from cartpend_sim.integrate.stepper import EndStops
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import ParameterError, PlantParams

from cartpend_control import registry
from cartpend_sim.model.angles import wrap_angle

from cartpend_control.base import Controller, ControllerStatus, PHASES
from cartpend_control.controllers.lqr import LQRHanging, LQRUpright
from cartpend_control.design.energy import (acceleration_bounds, arm_terms, collocated_force, pendulum_energy,
                                            upright_energy)
from cartpend_control.design.lti import c2d_zoh, dlqr, lqr
from cartpend_control.controllers.pid import PIDCart

# the lab preset (config/lab.yaml)
LAB = load_preset("lab")[0]
RAIL, FLIM, DT = 1.0, 40.0, 0.005
STOPS = EndStops.for_plant(LAB, RAIL)
KW = dict(dt=DT, force_limit=FLIM, rail_length=RAIL)


def closed_loop(ctrl, x0, t_final, plant=LAB, h=DT, stops=STOPS, flim=FLIM, dt=DT):
    """ZOH closed loop through cartpend_sim's simulate (RK4, step h), sampled at the control rate."""
    return simulate(plant, x0, t_final, dt_out=dt, controller=ctrl, control_period=dt,
                    force_limit=flim, method="rk4", dt=h, end_stops=stops)


def settle_time(t, ok):
    """First time from which ``ok`` holds to the end (inf if it fails at the end)."""
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return float(t[bad[-1] + 1]) if bad.size else 0.0


def upright_errors(x):
    return np.abs(wrap_angle(x[:, 1] - np.pi)), np.abs(wrap_angle(x[:, 2]))


# ---- interface, parameters, registry -------------------------------------------------------------

def test_registry_lists_every_controller_and_rejects_unknown_names():
    assert registry.CONTROLLERS == ("pid_cart", "lqr_hanging", "lqr_upright", "energy_swingup",
                                    "trajopt_swingup", "tip_tracking", "nmpc", "nmpc_rti",
                                    "replan_swingup")
    with pytest.raises(ValueError) as err:
        registry.make_controller("lqr_sideways", {}, LAB, **KW)
    for name in registry.CONTROLLERS:
        assert name in str(err.value)


@pytest.mark.parametrize("name, cls", [("pid_cart", PIDCart), ("lqr_hanging", LQRHanging),
                                       ("lqr_upright", LQRUpright)])
def test_registry_builds_the_named_class(name, cls):
    c = registry.make_controller(name, {}, LAB, **KW)
    assert isinstance(c, cls) and isinstance(c, Controller) and c.name == name
    st = c.status()
    assert isinstance(st, ControllerStatus) and st.controller == name and st.phase in PHASES


def test_registry_reports_an_unimportable_controller_clearly(monkeypatch):
    real = registry.importlib.import_module
    missing = registry.module_of("trajopt_swingup")

    def import_module(name, *args):
        if name == missing:
            raise ModuleNotFoundError(f"No module named {name!r} (a broken install)")
        return real(name, *args)

    monkeypatch.setattr(registry.importlib, "import_module", import_module)
    with pytest.raises(registry.ControllerUnavailableError, match="trajopt_swingup.*not available.*broken"):
        registry.make_controller("trajopt_swingup", {}, LAB, **KW)


def test_unknown_parameter_under_the_prefix_is_rejected_with_the_valid_names():
    with pytest.raises(ParameterError) as err:
        PIDCart(LAB, {"pid_cart.kpp": 3.0}, **KW)
    msg = str(err.value)
    assert "pid_cart.kpp" in msg
    for n in PIDCart.PARAMS:
        assert f"pid_cart.{n}" in msg
    # other prefixes (plant, other controllers) are not this controller's business
    PIDCart(LAB, {"plant.cart_mass": 1.2, "lqr_upright.q": [1] * 6, "controller": "pid_cart"}, **KW)


@pytest.mark.parametrize("key, value, rule", [
    ("pid_cart.kp", -1.0, ">= 0"),
    ("pid_cart.derivative_filter", 0.0, "> 0"),
    ("pid_cart.kd", float("nan"), "finite"),
    ("pid_cart.setpoint", "0.3", "must be a number"),
    ("pid_cart.ki", True, "must be a number"),
])
def test_invalid_pid_values_name_the_rule(key, value, rule):
    with pytest.raises(ParameterError) as err:
        PIDCart(LAB, {key: value}, **KW)
    assert key in str(err.value) and rule in str(err.value)


@pytest.mark.parametrize("params, fragment", [
    ({"lqr_upright.q": [1.0] * 5}, "must be 6 numbers"),
    ({"lqr_upright.q": [1, 1, 1, 1, 1, -1]}, ">= 0"),
    ({"lqr_upright.r": 0.0}, "> 0"),
    ({"lqr_upright.integral": 1}, "true or false"),
    ({"lqr_upright.setpoint": 0.7}, "on the rail"),
    ({"lqr_upright.q": [0, 1, 1, 1, 1, 1]}, "q1 is a free integrator"),
])
def test_invalid_lqr_values_are_rejected(params, fragment):
    with pytest.raises(ParameterError, match=fragment):
        LQRUpright(LAB, params, **KW)


@pytest.mark.parametrize("kw, fragment", [
    (dict(dt=0.0, force_limit=40.0), "dt"), (dict(dt=0.005, force_limit=-1.0), "force_limit"),
    (dict(dt=0.005, force_limit=40.0, rail_length=0.0), "rail_length"),
])
def test_constructor_arguments_are_validated(kw, fragment):
    with pytest.raises(ParameterError, match=fragment):
        LQRHanging(LAB, {}, **kw)


def test_state_shape_and_finiteness_are_checked():
    c = LQRUpright(LAB, {}, **KW)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        c(0.0, np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        c(0.0, np.array([0, np.nan, 0, 0, 0, 0]))


def test_default_params_describe_every_parameter():
    d = LQRUpright.default_params(LAB, DT)
    assert set(d) == set(LQRUpright.parameter_names())
    # a default built from the plant is accepted back as an explicit value
    LQRUpright(LAB, d, **KW)


# ---- design helpers ------------------------------------------------------------------------------

def test_c2d_zoh_matches_scipy_cont2discrete():
    A, B = linearize(LAB, [0, np.pi, 0, 0, 0, 0])
    Ad, Bd = c2d_zoh(A, B, DT)
    Ad_ref, Bd_ref, *_ = scipy.signal.cont2discrete((A, B, np.eye(6), np.zeros((6, 1))), DT, "zoh")
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Bd, Bd_ref, rtol=1e-10, atol=1e-14)


def test_lqr_and_dlqr_solve_their_riccati_equations():
    A, B = linearize(LAB, [0, np.pi, 0, 0, 0, 0])
    Q, R = np.diag([10, 100, 100, 1, 1, 1.0]), np.array([[0.01]])
    K, S, E = lqr(A, B, Q, R)
    res = A.T @ S + S @ A - S @ B @ np.linalg.solve(R, B.T @ S) + Q
    assert np.abs(res).max() < 1e-6 * np.abs(S).max()
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)
    Ad, Bd = c2d_zoh(A, B, DT)
    Kd, Sd, Ed = dlqr(Ad, Bd, Q, R)
    res = Ad.T @ Sd @ Ad - Sd - Ad.T @ Sd @ Bd @ np.linalg.solve(R + Bd.T @ Sd @ Bd, Bd.T @ Sd @ Ad) + Q
    assert np.abs(res).max() < 1e-6 * np.abs(Sd).max()
    np.testing.assert_allclose(Kd, np.linalg.solve(R + Bd.T @ Sd @ Bd, Bd.T @ Sd @ Ad), rtol=1e-8)
    assert np.abs(np.linalg.eigvals(Ad - Bd @ Kd)).max() < 1.0
    # and the gains python-control (a library of the field, not imported by ours) computes
    import control
    np.testing.assert_allclose(K, np.asarray(control.lqr(A, B, Q, R)[0]), rtol=1e-6)
    np.testing.assert_allclose(Kd, np.asarray(control.dlqr(Ad, Bd, Q, R)[0]), rtol=1e-6)


@pytest.mark.parametrize("plant", [LAB, PlantParams()], ids=["lab", "handout"])
def test_collocated_force_gives_the_requested_cart_acceleration(plant):
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, size=(50, 6))
    a = rng.uniform(-10, 10, size=50)
    f = collocated_force(plant, x, a)
    qdd = dyn.forward_dynamics(plant, x[:, :3], x[:, 3:], f)
    np.testing.assert_allclose(qdd[:, 0], a, rtol=1e-9, atol=1e-9)
    lo, hi = acceleration_bounds(plant, x, 7.0)
    np.testing.assert_allclose(collocated_force(plant, x, lo), -7.0, atol=1e-8)
    np.testing.assert_allclose(collocated_force(plant, x, hi), 7.0, atol=1e-8)
    for i in range(5):  # the scalar fast path agrees
        e_p, w, alpha, beta = arm_terms(plant, x[i])
        assert e_p == pytest.approx(float(pendulum_energy(plant, x[i])), rel=1e-12, abs=1e-12)
        H = dyn.mass_matrix(plant, x[i, :3])
        assert w == pytest.approx(H[0, 1] * x[i, 4] + H[0, 2] * x[i, 5], rel=1e-12, abs=1e-12)
        assert alpha * a[i] + beta == pytest.approx(f[i], rel=1e-10, abs=1e-9)


def test_arm_energy_obeys_the_accelerated_frame_power_balance():
    """dE_p/dt = -q1'' w - beta_A q2'^2 - beta_B q3'^2: the chain rule dE_p/dt = grad E_p . x'
    (central difference along x' from the plant's state derivative) at random states and forces."""
    p = LAB.replace(joint1_friction=0.01, joint2_friction=0.02, joint1_stiffness=0.3)
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 3, size=(40, 6))
    f = rng.uniform(-20, 20, size=40)
    xd = dyn.state_derivative(p, x, f)
    eps = 1e-6
    dE = (pendulum_energy(p, x + eps * xd) - pendulum_energy(p, x - eps * xd)) / (2 * eps)
    H = dyn.mass_matrix(p, x[:, :3])
    w = H[:, 0, 1] * x[:, 4] + H[:, 0, 2] * x[:, 5]
    rate = -xd[:, 3] * w - p.joint1_friction * x[:, 4] ** 2 - p.joint2_friction * x[:, 5] ** 2
    np.testing.assert_allclose(dE, rate, rtol=1e-6, atol=1e-6 * np.abs(rate).max())
    assert upright_energy(LAB) == pytest.approx(LAB.gravity * (LAB.mass.P1 + LAB.mass.P2), rel=1e-12)


# ---- pid_cart ------------------------------------------------------------------------------------

def test_pid_matches_the_continuous_linear_closed_loop_on_a_pure_cart():
    """With a negligible pendulum the plant is M q1'' + beta q1' = f: compare with the textbook
    PID (derivative on the measurement through 1 / (Tf s + 1)) simulated by scipy.signal.lsim."""
    p = PlantParams(cart_mass=1.5, bob_mass=1e-6, bob_inertia=1e-9, link1_length=0.1, link2_length=0.1,
                    cart_friction=2.0, joint1_friction=0.0, joint2_friction=0.0, gravity=9.81)
    dt = 0.001
    c = PIDCart(p, {"pid_cart.setpoint": 0.2}, dt=dt, force_limit=1e6)
    pr = c.params
    kp, ki, kd, tf = pr["kp"], pr["ki"], pr["kd"], pr["derivative_filter"]
    M, b = p.mass.M, p.cart_friction
    # Y/R = (kp s + ki)(Tf s + 1) / [ (M s^2 + b s) s (Tf s + 1) + (kp s + ki)(Tf s + 1) + kd s^2 ]
    num = np.polymul([kp, ki], [tf, 1.0])
    den = np.polyadd(np.polyadd(np.polymul(np.polymul([M, b, 0.0], [1.0, 0.0]), [tf, 1.0]), num),
                     [kd, 0.0, 0.0])
    t = np.arange(0.0, 4.0 + dt / 2, dt)
    _, y_ref, _ = scipy.signal.lsim((num, den), 0.2 * np.ones_like(t), t)
    tr = simulate(p, np.zeros(6), 4.0, dt_out=dt, controller=c, control_period=dt, method="rk4", dt=dt)
    assert np.abs(tr.x[:, 0] - y_ref).max() < 2e-3 * 0.2 + 2e-4


def test_pid_has_no_derivative_kick_and_respects_the_limit():
    c = PIDCart(LAB, {"pid_cart.setpoint": 0.3}, **KW)
    c.reset(0.0, np.zeros(6))
    assert c(0.0, np.zeros(6)) == pytest.approx(c.params["kp"] * 0.3)  # P only at the step
    c = PIDCart(LAB, {"pid_cart.setpoint": 0.45, "pid_cart.kp": 500.0}, **KW)
    c.reset(0.0, np.zeros(6))
    assert c(0.0, np.zeros(6)) == FLIM and c.status().saturated


def test_pid_back_calculation_limits_windup():
    """Under a tight force limit the back-calculation term cuts the overshoot of a large move."""
    def overshoot(tt):
        c = PIDCart(LAB, {"pid_cart.setpoint": 0.3, "pid_cart.tracking_time": tt},
                    dt=DT, force_limit=2.0, rail_length=RAIL)
        tr = closed_loop(c, np.zeros(6), 8.0, flim=2.0)
        assert np.abs(tr.force).max() <= 2.0 + 1e-12
        return tr.x[:, 0].max() - 0.3

    with_aw = overshoot(PIDCart.PARAMS["tracking_time"].resolve_default(LAB, DT))
    without = overshoot(1e9)
    assert without > 0.05 and with_aw < 0.5 * without


# ---- lqr_hanging vs pid_cart: the crane problem on lab -------------------------------------------

def _move(ctrl):
    tr = closed_loop(ctrl, np.zeros(6), 6.0)
    e2, e3 = np.abs(wrap_angle(tr.x[:, 1])), np.abs(wrap_angle(tr.x[:, 2]))
    cart_ok = np.abs(tr.x[:, 0] - 0.3) < 0.01
    return tr, e2, e3, cart_ok


def test_lqr_hanging_moves_0p3_m_in_3_s_leaving_under_0p01_rad_of_sway():
    tr, e2, e3, cart_ok = _move(LQRHanging(LAB, {"lqr_hanging.setpoint": 0.3}, **KW))
    ts = settle_time(tr.t, cart_ok & (e2 < 0.02) & (e3 < 0.02))
    assert ts <= 3.0
    late = tr.t >= 3.0
    assert max(e2[late].max(), e3[late].max()) < 0.01
    assert np.abs(tr.force).max() <= FLIM and np.abs(tr.x[:, 0]).max() < RAIL / 2


def test_pid_cart_ignores_the_sway_that_lqr_hanging_suppresses():
    trp, e2p, e3p, okp = _move(PIDCart(LAB, {"pid_cart.setpoint": 0.3}, **KW))
    trl, e2l, e3l, okl = _move(LQRHanging(LAB, {"lqr_hanging.setpoint": 0.3}, **KW))
    # the cart gets there (within 1 cm from 4.5 s on) but the arms keep swinging
    assert settle_time(trp.t, okp) <= 4.5
    late = trp.t >= 4.5
    sway_pid = max(e2p[late].max(), e3p[late].max())
    sway_lqr = max(e2l[late].max(), e3l[late].max())
    assert sway_pid > 0.1
    assert sway_pid > 20 * sway_lqr


# ---- lqr_upright ---------------------------------------------------------------------------------

@pytest.mark.parametrize("s2, s3", [(1, 1), (1, -1), (-1, 1), (-1, -1)])
def test_lqr_upright_balances_from_0p1_rad_on_both_arms(s2, s3):
    c = LQRUpright(LAB, {}, **KW)
    tr = closed_loop(c, [0.0, np.pi + 0.1 * s2, 0.1 * s3, 0, 0, 0], 3.5)
    e2, e3 = upright_errors(tr.x)
    assert settle_time(tr.t, (e2 < 0.01) & (e3 < 0.01) & (np.abs(tr.x[:, 0]) < 0.02)) <= 3.0
    assert np.abs(tr.x[:, 0]).max() < RAIL / 2 - 0.1
    assert np.abs(tr.force).max() <= FLIM
    assert c.status().phase == "balance"
    assert abs(c.status().energy_error) < 1e-3


def test_lqr_upright_poles_and_discretisation():
    c = LQRUpright(LAB, {}, **KW)
    assert np.abs(c.poles).max() < 1.0
    A, B = linearize(LAB, [0, np.pi, 0, 0, 0, 0])
    assert np.abs(np.linalg.eigvals(A)).max() > 10  # open loop: a fast unstable mode
    np.testing.assert_allclose(c.Ad, scipy.linalg.expm(A * DT), rtol=1e-10, atol=1e-12)


def test_lqr_upright_wraps_angles_and_tracks_the_set_point():
    c = LQRUpright(LAB, {"lqr_upright.setpoint": 0.2}, **KW)
    x = np.array([0.1, np.pi + 0.05, -0.03, 0.0, 0.1, 0.0])
    x_turned = x + np.array([0, 2 * np.pi, -4 * np.pi, 0, 0, 0])
    c.reset(0.0, x)
    u = c(0.0, x)
    c.reset(0.0, x)
    assert c(0.0, x_turned) == pytest.approx(u, rel=1e-12)
    tr = closed_loop(c, [0.0, np.pi, 0, 0, 0, 0], 5.0)
    assert abs(tr.x[-1, 0] - 0.2) < 0.005


def test_lqr_upright_integral_action_removes_the_offset_of_a_constant_force():
    """A constant 1 N disturbance on the cart: at rest upright the force balance needs u = -1 N, so
    plain LQR settles with q1 - r = d / K_q1; with integral action the offset vanishes."""
    d = 1.0

    class Disturbed:
        def __init__(self, c):
            self.c = c

        def reset(self, t0, x0):
            self.c.reset(t0, x0)

        def __call__(self, t, x):
            return self.c(t, x) + d

    plain = LQRUpright(LAB, {}, **KW)
    integ = LQRUpright(LAB, {"lqr_upright.integral": True}, **KW)
    x0 = [0.0, np.pi, 0, 0, 0, 0]
    tr_p = closed_loop(Disturbed(plain), x0, 6.0, flim=None)
    tr_i = closed_loop(Disturbed(integ), x0, 6.0, flim=None)
    assert tr_p.x[-1, 0] == pytest.approx(d / plain.K[0, 0], rel=0.02)
    assert abs(tr_i.x[-1, 0]) < 0.05 * abs(d / plain.K[0, 0])


def test_lqr_upright_gives_up_far_from_upright():
    c = LQRUpright(LAB, {}, **KW)
    c.reset(0.0, np.zeros(6))
    assert c(0.0, np.zeros(6)) == 0.0
    assert c.status().phase == "fault" and "fault_angle" in c.status().message
    assert c(0.005, np.array([0, np.pi + 0.05, 0, 0, 0, 0])) != 0.0
    assert c.status().phase == "balance"


def test_controllers_are_deterministic_and_reset_clears_their_state():
    rng = np.random.default_rng(3)
    xs = rng.normal(size=(50, 6)) * [0.1, 0.1, 0.1, 0.2, 0.5, 0.5]
    for cls, off in ((PIDCart, 0.0), (LQRHanging, 0.0), (LQRUpright, np.pi)):
        a, b = cls(LAB, {}, **KW), cls(LAB, {}, **KW)
        xs_c = xs + [0, off, 0, 0, 0, 0]
        for c in (a, b):
            c.reset(0.0, xs_c[0])
        ua = [a(k * DT, x) for k, x in enumerate(xs_c)]
        ub = [b(k * DT, x) for k, x in enumerate(xs_c)]
        a.reset(0.0, xs_c[0])
        ua2 = [a(k * DT, x) for k, x in enumerate(xs_c)]
        assert ua == ub == ua2
