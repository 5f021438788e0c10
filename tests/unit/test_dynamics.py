"""Equations of motion against an independent derivation, and the physics they must obey.

References: ``reference_model`` (sympy Lagrangian of the mass points, docs/model.md), finite
differences, the handout's closed-form H for massless arms, numpy's linear solver, and
tight-tolerance solutions (scipy DOP853, rtol = atol = 1e-12) of the state equation for the
trajectory-level balances (energy, power, momentum, centre of mass).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson, solve_ivp

from cartpend_bringup.presets import load_preset
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model import kinematics as kin
from cartpend_sim.model.params import PlantParams

from _support import reference_model as ref

HANDOUT = PlantParams()
HEAVY = PlantParams(bob_mass=20.0)
UNEQUAL = PlantParams(link1_length=1.3, link2_length=0.7, bob_mass=3.0, cart_friction=2.0,
                      joint1_stiffness=4.0, joint2_stiffness=1.5)
LAB = load_preset("lab")[0]
MASSIVE = PlantParams(cart_mass=3.0, bob_mass=0.7, link1_length=0.8, link2_length=0.5,
                      bob_inertia=0.01, gravity=9.81, cart_friction=1.5, joint1_friction=0.3,
                      joint2_friction=0.2, joint1_stiffness=2.0, joint2_stiffness=1.5,
                      link1_mass=0.6, link1_com=0.3, link1_inertia=0.04, link2_mass=0.4,
                      link2_com=0.35, link2_inertia=0.01)
NO_BOB_INERTIA = PlantParams(bob_inertia=0.0, link2_mass=0.3, link2_com=0.5, link2_inertia=0.02)

ALL = {"handout": HANDOUT, "heavy": HEAVY, "unequal": UNEQUAL, "lab": LAB, "massive": MASSIVE,
       "gz0": NO_BOB_INERTIA}
params_all = pytest.mark.parametrize("p", list(ALL.values()), ids=list(ALL))


def random_states(n, seed=0, qd_scale=2.0):
    """Random states with q3 = 0 and q3 = pi among them (straight and folded arm)."""
    rng = np.random.default_rng(seed)
    q = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(-np.pi, np.pi, n)])
    q[: n // 8, 2] = 0.0
    q[n // 8: n // 4, 2] = np.pi
    qd = qd_scale * rng.normal(size=(n, 3))
    return np.concatenate([q, qd], axis=-1)


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


# ---- the reference derivation itself ----------------------------------------------------------
def test_reference_christoffel_form_reproduces_the_euler_lagrange_equations():
    # H q'' + C q' + B q' + K q + dV/dq - [f, 0, 0] is identically sympy's d/dt dL/dq' - dL/dq - Q
    assert ref.derivation_residuals() == [0, 0, 0]


# ---- H, C, gravity against the reference ------------------------------------------------------
@params_all
def test_mass_matrix_matches_reference(p):
    x = random_states(64, seed=1)
    assert rel_err(dyn.mass_matrix(p, x[:, :3]), ref.mass_matrix(p, x[:, :3])) < 1e-13


@params_all
def test_coriolis_matrix_and_vector_match_reference(p):
    x = random_states(64, seed=2)
    q, qd = x[:, :3], x[:, 3:]
    C_ref = ref.coriolis_matrix(p, q, qd)
    assert rel_err(dyn.coriolis_matrix(p, q, qd), C_ref) < 1e-13
    assert rel_err(dyn.coriolis_vector(p, q, qd), np.einsum("nij,nj->ni", C_ref, qd)) < 1e-13


@params_all
def test_gravity_matches_reference(p):
    q = random_states(64, seed=3)[:, :3]
    assert rel_err(dyn.gravity_vector(p, q), ref.gravity_force(p, q)) < 1e-13


@params_all
def test_forward_and_inverse_dynamics_match_the_euler_lagrange_equations(p):
    # the reference solves sympy's Euler-Lagrange equations (friction, springs, force) for q''
    x = random_states(16, seed=4)
    forces = np.random.default_rng(4).normal(scale=20.0, size=16)
    for xi, f in zip(x, forces):
        qdd_ref = ref.forward_dynamics(p, xi[:3], xi[3:], f)
        qdd = dyn.forward_dynamics(p, xi[:3], xi[3:], f)
        assert np.allclose(qdd, qdd_ref, rtol=1e-10, atol=1e-10 * np.max(np.abs(qdd_ref)))
        tau = dyn.inverse_dynamics(p, xi[:3], xi[3:], qdd_ref)
        assert np.allclose(tau, [f, 0.0, 0.0], atol=1e-9 * max(1.0, abs(f)) * np.max(np.abs(
            ref.mass_matrix(p, xi[:3]))))


# ---- structure of H and C ---------------------------------------------------------------------
@params_all
def test_mass_matrix_is_symmetric_positive_definite(p):
    q = random_states(200, seed=5)[:, :3]
    H = dyn.mass_matrix(p, q)
    assert np.array_equal(H, np.swapaxes(H, -1, -2))
    eig = np.linalg.eigvalsh(H)
    assert np.all(eig[:, 0] > 0)
    assert np.all(eig[:, 0] > 1e-10 * eig[:, -1])


def _hdot_fd(p, q, qd, h=1e-6):
    """dH/dt along q' by central differences: (H(q + h q') - H(q - h q')) / 2h."""
    return (dyn.mass_matrix(p, q + h * qd) - dyn.mass_matrix(p, q - h * qd)) / (2 * h)


@params_all
def test_hdot_minus_2c_is_skew_symmetric(p):
    x = random_states(64, seed=6)
    q, qd = x[:, :3], x[:, 3:]
    N = _hdot_fd(p, q, qd) - 2 * dyn.coriolis_matrix(p, q, qd)
    scale = np.max(np.abs(dyn.mass_matrix(p, q))) * np.max(np.abs(qd))
    assert np.max(np.abs(N + np.swapaxes(N, -1, -2))) < 1e-7 * scale
    # not trivially: N itself is far from zero
    assert np.max(np.abs(N)) > 1e-2 * scale


def handout_coriolis(p, q, qd, *, typo):
    """The handout's C for massless arms, written out entry by entry; ``typo`` puts its MATLAB's
    C(2,3) = -m_B L2 L2 sin(q3) (q2' + q3') in place of -m_B L1 L2 sin(q3) (q2' + q3')."""
    mB, L1, L2 = p.bob_mass, p.link1_length, p.link2_length
    _, a, b = q
    _, w2, w3 = qd
    s2, s3, s23 = np.sin(a), np.sin(b), np.sin(a + b)
    c23_entry = -mB * (L2 * L2 if typo else L1 * L2) * s3 * (w2 + w3)
    return np.array([
        [0.0, -mB * (L1 * s2 * w2 + L2 * s23 * (w2 + w3)), -mB * L2 * s23 * (w2 + w3)],
        [0.0, -mB * L1 * L2 * s3 * w3, c23_entry],
        [0.0, mB * L1 * L2 * s3 * w2, 0.0],
    ])


def test_handout_typo_in_c23_is_caught_with_unequal_arms():
    p = PlantParams(link1_length=1.3, link2_length=0.7)  # massless arms, L1 != L2
    x = random_states(32, seed=7)
    x = x[np.abs(np.sin(x[:, 2])) > 0.1]
    for xi in x:
        q, qd = xi[:3], xi[3:]
        C_ref = ref.coriolis_matrix(p, q, qd)
        C_ok, C_typo = handout_coriolis(p, q, qd, typo=False), handout_coriolis(p, q, qd, typo=True)
        Hdot = _hdot_fd(p, q, qd)
        scale = np.max(np.abs(Hdot))
        # the corrected handout matrix is the reference and the model, and passes the skew test
        assert np.allclose(C_ok, C_ref, rtol=0, atol=1e-12 * scale)
        assert np.allclose(dyn.coriolis_matrix(p, q, qd), C_ok, rtol=0, atol=1e-12 * scale)
        N_ok = Hdot - 2 * C_ok
        assert np.max(np.abs(N_ok + N_ok.T)) < 1e-7 * scale
        # the typo'd one breaks skew-symmetry and does fictitious work q'(Hdot/2 - C)q' != 0
        N_typo = Hdot - 2 * C_typo
        expected = 2 * p.bob_mass * p.link2_length * (p.link1_length - p.link2_length) \
            * abs(np.sin(q[2]) * (qd[1] + qd[2]))
        assert abs((N_typo + N_typo.T)[1, 2]) == pytest.approx(expected, rel=1e-6)
        assert np.max(np.abs(C_typo - C_ref)) > 1e-3 * scale
        work = qd @ (0.5 * Hdot - C_typo) @ qd
        assert abs(work) == pytest.approx(
            p.bob_mass * p.link2_length * abs(p.link1_length - p.link2_length)
            * abs(np.sin(q[2]) * (qd[1] + qd[2]) * qd[1] * qd[2]), rel=1e-6)


def test_handout_typo_is_invisible_when_arms_are_equal():
    # why the typo test needs L1 != L2: with L1 = L2 both matrices coincide
    x = random_states(8, seed=8)
    for xi in x:
        assert np.array_equal(handout_coriolis(HANDOUT, xi[:3], xi[3:], typo=True),
                              handout_coriolis(HANDOUT, xi[:3], xi[3:], typo=False))


@pytest.mark.parametrize("p", [HANDOUT, HEAVY, UNEQUAL, PlantParams(cart_mass=2.5, bob_mass=0.3,
                                                                   link1_length=0.4,
                                                                   link2_length=0.9,
                                                                   bob_inertia=0.02)],
                         ids=["handout", "heavy", "unequal", "small"])
def test_massless_arms_reduce_exactly_to_the_handout_mass_matrix(p):
    mC, mB, L1, L2, Gz = p.cart_mass, p.bob_mass, p.link1_length, p.link2_length, p.bob_inertia
    q = random_states(64, seed=9)[:, :3]
    c2, c3, c23 = np.cos(q[:, 1]), np.cos(q[:, 2]), np.cos(q[:, 1] + q[:, 2])
    H = np.empty((64, 3, 3))
    H[:, 0, 0] = mC + mB
    H[:, 0, 1] = H[:, 1, 0] = mB * (L1 * c2 + L2 * c23)
    H[:, 0, 2] = H[:, 2, 0] = mB * L2 * c23
    H[:, 1, 1] = mB * (L1**2 + L2**2 + 2 * L1 * L2 * c3) + Gz
    H[:, 1, 2] = H[:, 2, 1] = mB * (L2**2 + L1 * L2 * c3) + Gz
    H[:, 2, 2] = mB * L2**2 + Gz
    np.testing.assert_allclose(dyn.mass_matrix(p, q), H, rtol=1e-15, atol=1e-15 * np.max(abs(H)))
    # and the handout's gravity f = [0, -m_B G (L1 s2 + L2 s23), -m_B G L2 s23]
    s2, s23 = np.sin(q[:, 1]), np.sin(q[:, 1] + q[:, 2])
    f = np.column_stack([0 * s2, -mB * p.gravity * (L1 * s2 + L2 * s23), -mB * p.gravity * L2 * s23])
    np.testing.assert_allclose(dyn.gravity_vector(p, q), f, rtol=1e-15, atol=1e-15 * np.max(abs(f)))


# ---- linear algebra and shapes ----------------------------------------------------------------
@params_all
def test_solve_mass_matrix_against_numpy(p):
    rng = np.random.default_rng(10)
    q = random_states(50, seed=10)[:, :3]
    H = ref.mass_matrix(p, q)
    rhs = rng.normal(size=(50, 3))
    z = dyn.solve_mass_matrix(p, q, rhs)
    z_np = np.linalg.solve(H, rhs[..., None])[..., 0]
    cond = np.linalg.cond(H)
    assert np.all(np.abs(z - z_np) <= 1e-12 * cond[:, None] * np.abs(z_np).max(axis=1, keepdims=True))
    rhs_k = rng.normal(size=(50, 3, 4))
    zk = dyn.solve_mass_matrix(p, q, rhs_k)
    assert zk.shape == (50, 3, 4)
    zk_np = np.linalg.solve(H, rhs_k)
    assert np.all(np.abs(zk - zk_np) <= 1e-12 * cond[:, None, None] * np.abs(zk_np).max())
    # a single state
    assert np.allclose(dyn.solve_mass_matrix(p, q[0], rhs[0]), z_np[0], rtol=1e-12)


def test_forward_then_inverse_dynamics_round_trip():
    for p in (HANDOUT, MASSIVE, LAB):
        x = random_states(100, seed=11)
        f = np.random.default_rng(11).normal(scale=5.0, size=100)
        qdd = dyn.forward_dynamics(p, x[:, :3], x[:, 3:], f)
        tau = dyn.inverse_dynamics(p, x[:, :3], x[:, 3:], qdd)
        scale = np.max(np.abs(ref.mass_matrix(p, x[:, :3]))) * max(1.0, np.max(np.abs(qdd)))
        np.testing.assert_allclose(tau[:, 0], f, atol=1e-12 * scale)
        np.testing.assert_allclose(tau[:, 1:], 0.0, atol=1e-12 * scale)


def test_batches_agree_with_per_item_evaluation():
    p = MASSIVE
    x = random_states(20, seed=12).reshape(4, 5, 6)
    f = np.random.default_rng(12).normal(size=(4, 5))
    q, qd = x[..., :3], x[..., 3:]
    batched = {
        "H": dyn.mass_matrix(p, q), "C": dyn.coriolis_matrix(p, q, qd),
        "Cv": dyn.coriolis_vector(p, q, qd), "g": dyn.gravity_vector(p, q),
        "qdd": dyn.forward_dynamics(p, q, qd, f), "tau": dyn.inverse_dynamics(p, q, qd, qd),
        "xd": dyn.state_derivative(p, x, f), "T": dyn.kinetic_energy(p, x),
        "V": dyn.potential_energy(p, x), "E": dyn.total_energy(p, x), "P": dyn.power(p, x, f),
        "px": dyn.horizontal_momentum(p, x), "com": dyn.center_of_mass(p, q),
    }
    shapes = {"H": (3, 3), "C": (3, 3), "Cv": (3,), "g": (3,), "qdd": (3,), "tau": (3,),
              "xd": (6,), "T": (), "V": (), "E": (), "P": (), "px": (), "com": (2,)}
    for k, v in batched.items():
        assert v.shape == (4, 5) + shapes[k], k
    for i in range(4):
        for j in range(5):
            xi, fi, qi, qdi = x[i, j], f[i, j], q[i, j], qd[i, j]
            single = {
                "H": dyn.mass_matrix(p, qi), "C": dyn.coriolis_matrix(p, qi, qdi),
                "Cv": dyn.coriolis_vector(p, qi, qdi), "g": dyn.gravity_vector(p, qi),
                "qdd": dyn.forward_dynamics(p, qi, qdi, fi), "tau": dyn.inverse_dynamics(p, qi, qdi, qdi),
                "xd": dyn.state_derivative(p, xi, fi), "T": dyn.kinetic_energy(p, xi),
                "V": dyn.potential_energy(p, xi), "E": dyn.total_energy(p, xi),
                "P": dyn.power(p, xi, fi), "px": dyn.horizontal_momentum(p, xi),
                "com": dyn.center_of_mass(p, qi),
            }
            for k, v in single.items():
                assert np.shape(v) == shapes[k], k
                np.testing.assert_allclose(batched[k][i, j], v, rtol=1e-14, atol=1e-14, err_msg=k)
    # a scalar force broadcasts over the batch
    np.testing.assert_array_equal(dyn.state_derivative(p, x, 2.0),
                                  dyn.state_derivative(p, x, np.full((4, 5), 2.0)))


def test_wrong_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        dyn.state_derivative(HANDOUT, np.zeros(5))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        dyn.mass_matrix(HANDOUT, np.zeros(4))


# ---- energy, power, momentum, centre of mass --------------------------------------------------
@params_all
def test_power_is_the_time_derivative_of_total_energy(p):
    rng = np.random.default_rng(13)
    x = random_states(40, seed=13)
    f = rng.normal(scale=10.0, size=40)
    xd = dyn.state_derivative(p, x, f)
    h = 1e-6
    dE = (ref.total_energy(p, x + h * xd) - ref.total_energy(p, x - h * xd)) / (2 * h)
    P = dyn.power(p, x, f)
    # explicitly: f q1' - q'^T B q'
    qd = x[:, 3:]
    P_expected = f * qd[:, 0] - np.einsum("ni,ij,nj->n", qd, dyn.friction_matrix(p), qd)
    np.testing.assert_allclose(P, P_expected, rtol=1e-14, atol=1e-12)
    scale = np.max(np.abs(ref.total_energy(p, x))) + np.max(np.abs(P))
    assert np.max(np.abs(P - dE)) < 1e-6 * scale
    assert np.max(np.abs(P)) > 1e-3 * scale  # the balance is not trivially 0 = 0


def _point_kinematics(p, q, qd, h=1e-6):
    """Positions and velocities (central differences along q') of the mass points, from
    forward_kinematics only: cart C, arm centres of mass (on the segments C-A and A-B), bob B."""
    def pts(qq):
        fk = kin.forward_kinematics(p, qq)
        com1 = fk.cart + p.link1_com / p.link1_length * (fk.elbow - fk.cart)
        com2 = fk.elbow + p.link2_com / p.link2_length * (fk.tip - fk.elbow)
        return np.stack([fk.cart, com1, com2, fk.tip], axis=-2)

    r = pts(q)
    v = (pts(q + h * qd) - pts(q - h * qd)) / (2 * h)
    masses = np.array([p.cart_mass, p.link1_mass, p.link2_mass, p.bob_mass])
    return masses, r, v


@params_all
def test_kinetic_energy_from_point_masses_and_rotations(p):
    x = random_states(40, seed=14)
    q, qd = x[:, :3], x[:, 3:]
    m, _, v = _point_kinematics(p, q, qd)
    w1, w2 = qd[:, 1], qd[:, 1] + qd[:, 2]
    T = 0.5 * np.einsum("k,nk->n", m, np.sum(v**2, axis=-1)) \
        + 0.5 * (p.link1_inertia * w1**2 + (p.link2_inertia + p.bob_inertia) * w2**2)
    np.testing.assert_allclose(dyn.kinetic_energy(p, x), T, rtol=1e-8)


@params_all
def test_potential_energy_from_point_heights_and_springs(p):
    x = random_states(40, seed=15)
    m, r, _ = _point_kinematics(p, x[:, :3], x[:, 3:])
    V = p.gravity * np.einsum("k,nk->n", m, r[..., 1]) \
        + 0.5 * (p.joint1_stiffness * x[:, 1] ** 2 + p.joint2_stiffness * x[:, 2] ** 2)
    np.testing.assert_allclose(dyn.potential_energy(p, x), V, rtol=1e-13, atol=1e-13 * np.abs(V).max())
    np.testing.assert_allclose(dyn.total_energy(p, x), ref.total_energy(p, x), rtol=1e-12,
                               atol=1e-12 * np.abs(V).max())


@params_all
def test_horizontal_momentum_is_mass_weighted_x_velocity(p):
    x = random_states(40, seed=16)
    m, _, v = _point_kinematics(p, x[:, :3], x[:, 3:])
    px = np.einsum("k,nk->n", m, v[..., 0])
    np.testing.assert_allclose(dyn.horizontal_momentum(p, x), px, rtol=1e-8,
                               atol=1e-9 * np.abs(px).max())


@params_all
def test_center_of_mass(p):
    q = random_states(40, seed=17)[:, :3]
    m, r, _ = _point_kinematics(p, q, np.zeros_like(q))
    com = np.einsum("k,nkd->nd", m, r) / m.sum()
    np.testing.assert_allclose(dyn.center_of_mass(p, q), com, rtol=1e-13, atol=1e-14)


# ---- trajectory-level physics: tight reference solutions of the model's state equation ---------
X0 = np.array([0.0, 0.0, np.pi / 4, 0.0, 0.0, 0.0])
T_FINAL = 10.0
GRID = np.linspace(0.0, T_FINAL, 20001)
_solutions: dict = {}


def solve(name, p, force=0.0, x0=X0):
    """DOP853 at rtol = atol = 1e-12 on dyn.state_derivative, sampled on GRID (dense output)."""
    if name not in _solutions:
        sol = solve_ivp(lambda t, x: dyn.state_derivative(p, x, force), (0.0, T_FINAL), x0,
                        method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
        assert sol.success, sol.message
        _solutions[name] = sol.sol(GRID).T
    return _solutions[name]


HANDOUT_RUNS = pytest.mark.parametrize("run", ["mB2", "mB20"])
RUN_PARAMS = {"mB2": HANDOUT, "mB20": HEAVY}


def dissipated_power(p, x):
    qd = x[:, 3:]
    return p.cart_friction * qd[:, 0] ** 2 + p.joint1_friction * qd[:, 1] ** 2 \
        + p.joint2_friction * qd[:, 2] ** 2


@HANDOUT_RUNS
def test_handout_run_energy_never_increases_and_matches_dissipation(run):
    p = RUN_PARAMS[run]
    x = solve(run, p)
    E = ref.total_energy(p, x)
    assert np.all(np.diff(E) <= 1e-9 * abs(E[0]))
    lost = E[0] - E
    dissipated = cumulative_simpson(dissipated_power(p, x), x=GRID, initial=0.0)
    assert lost[-1] > 0.05 * abs(E[0])  # the friction really acts
    assert np.max(np.abs(lost - dissipated)) < 1e-6 * lost[-1]


@HANDOUT_RUNS
def test_handout_run_conserves_horizontal_momentum_and_centre_of_mass(run):
    p = RUN_PARAMS[run]
    assert p.cart_friction == 0.0  # the handout has no cart friction
    x = solve(run, p)
    px = ref.horizontal_momentum(p, x)
    scale = p.bob_mass * p.reach * np.max(np.abs(x[:, 4:]))
    assert np.max(np.abs(px)) < 1e-9 * scale  # starts at rest: stays 0
    # centre of mass stays put: M q1 + P1 s2 + P2 s23 = const (first moments from the masses)
    M = p.cart_mass + p.bob_mass + p.link1_mass + p.link2_mass
    P1 = p.link1_mass * p.link1_com + (p.link2_mass + p.bob_mass) * p.link1_length
    P2 = p.link2_mass * p.link2_com + p.bob_mass * p.link2_length
    s2, s23 = np.sin(x[:, 1]), np.sin(x[:, 1] + x[:, 2])
    q1 = X0[0] + (P1 * (s2[0] - s2) + P2 * (s23[0] - s23)) / M
    assert np.max(np.abs(x[:, 0] - q1)) < 1e-8
    assert np.max(np.abs(x[:, 0])) > 1e-3  # the cart does move


def test_massive_arms_conserve_momentum_and_centre_of_mass():
    p = LAB.replace(cart_friction=0.0, joint1_friction=0.01, joint2_friction=0.01)
    x0 = np.array([0.1, 0.5, -0.8, 0.0, 0.0, 0.0])
    x = solve("lab_free_cart", p, x0=x0)
    px0 = ref.horizontal_momentum(p, x0)
    assert px0 == 0.0
    assert np.max(np.abs(ref.horizontal_momentum(p, x))) < 1e-9 * p.mass.M * np.abs(x[:, 3:]).max()
    m, r, _ = _point_kinematics(p, x[:, :3], np.zeros((len(x), 3)))
    com_x = np.einsum("k,nk->n", m, r[..., 0]) / m.sum()
    assert np.max(np.abs(com_x - com_x[0])) < 1e-8
    assert np.ptp(x[:, 0]) > 1e-3


@pytest.mark.parametrize("run", ["mB2", "mB20"])
def test_frictionless_unforced_motion_conserves_energy(run):
    p = RUN_PARAMS[run].replace(cart_friction=0.0, joint1_friction=0.0, joint2_friction=0.0)
    x = solve(run + "_frictionless", p)
    E = ref.total_energy(p, x)
    assert np.max(np.abs(E - E[0])) < 1e-9 * abs(E[0])
    T = ref.kinetic_energy(p, x)
    assert np.max(T) > 0.1 * abs(E[0])  # it does move


def test_energy_balance_with_constant_force_and_friction():
    p = MASSIVE  # arm masses, springs and friction on all three joints
    f = 3.0
    x = solve("massive_forced", p, force=f)
    E = ref.total_energy(p, x)
    qd = x[:, 3:]
    supplied = f * qd[:, 0] - dissipated_power(p, x)
    work = cumulative_simpson(supplied, x=GRID, initial=0.0)
    scale = cumulative_simpson(np.abs(f * qd[:, 0]) + dissipated_power(p, x), x=GRID, initial=0.0)[-1]
    assert np.max(np.abs(E - E[0] - work)) < 1e-6 * scale
    assert abs(E[-1] - E[0]) > 1e-2 * scale  # the force changes the energy
