"""The linearisation (CasADi automatic differentiation) against finite differences and the
hand-derived Jacobians; equilibria, stability and controllability.

Independent references: central finite differences of the state equation, the Jacobians derived
by hand (``hand_derived_linearize``), the reference model's Euler-Lagrange solution, and at
equilibria the textbook form A = [[0, I], [-H^-1 d2V/dq2, -H^-1 B]] with H and V from
``reference_model``.
"""
from __future__ import annotations

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.linearize import HANGING, UPRIGHT, equilibria, is_equilibrium, linearize
from cartpend_sim.model.params import PlantParams

from _support import reference_model as ref

HANDOUT = PlantParams()
HEAVY = PlantParams(bob_mass=20.0)
LAB = load_preset("lab")[0]
MASSIVE_SPRINGS = PlantParams(cart_mass=3.0, bob_mass=0.7, link1_length=0.8, link2_length=0.5,
                              bob_inertia=0.01, gravity=9.81, cart_friction=1.5,
                              joint1_friction=0.3, joint2_friction=0.2, joint1_stiffness=2.0,
                              joint2_stiffness=1.5, link1_mass=0.6, link1_com=0.3,
                              link1_inertia=0.04, link2_mass=0.4, link2_com=0.35,
                              link2_inertia=0.01)
HANDOUT_SPRINGS = PlantParams(link1_length=1.2, link2_length=0.8, joint1_stiffness=5.0,
                              joint2_stiffness=3.0, cart_friction=1.0)
ALL = {"handout": HANDOUT, "heavy": HEAVY, "lab": LAB, "massive_springs": MASSIVE_SPRINGS,
       "handout_springs": HANDOUT_SPRINGS}
params_all = pytest.mark.parametrize("p", list(ALL.values()), ids=list(ALL))

_equilibria_cache: dict = {}


def equilibria_of(p):
    """equilibria(p) at cart_x = 0, computed once per parameter set (the spring search is slow)."""
    if p not in _equilibria_cache:
        _equilibria_cache[p] = equilibria(p)
    return _equilibria_cache[p].copy()


def fd_jacobians(p, x, force, h=1e-6):
    """Central differences of dyn.state_derivative in x (per-coordinate step) and in the force."""
    A = np.empty((6, 6))
    for j in range(6):
        hj = h * max(1.0, abs(x[j]))
        e = np.zeros(6)
        e[j] = hj
        A[:, j] = (dyn.state_derivative(p, x + e, force) - dyn.state_derivative(p, x - e, force)) / (2 * hj)
    hf = 1.0  # the state equation is affine in the force: any step is exact up to round-off
    B = (dyn.state_derivative(p, x, force + hf) - dyn.state_derivative(p, x, force - hf)) / (2 * hf)
    return A, B[:, None]


def assert_jacobians_close(p, x, force):
    A, B = linearize(p, x, force)
    A_fd, B_fd = fd_jacobians(p, x, force)
    assert A.shape == (6, 6) and B.shape == (6, 1)
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(A_fd).max()))
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-7 * max(1e-3, np.abs(B_fd).max()))


@params_all
def test_linearisation_matches_finite_differences_at_random_states(p):
    rng = np.random.default_rng(0)
    for _ in range(12):
        x = np.concatenate([rng.uniform(-1, 1, 1), rng.uniform(-np.pi, np.pi, 2), rng.normal(size=3)])
        assert_jacobians_close(p, x, float(rng.normal(scale=5.0)))


@params_all
def test_linearisation_matches_finite_differences_at_every_equilibrium(p):
    for q in equilibria_of(p) + [0.3, 0.0, 0.0]:
        assert_jacobians_close(p, np.concatenate([q, np.zeros(3)]), 0.0)


def test_linearisation_batch_agrees_with_single_states():
    p = MASSIVE_SPRINGS
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 4, 6))
    f = rng.normal(size=(3, 4))
    A, B = linearize(p, x, f)
    assert A.shape == (3, 4, 6, 6) and B.shape == (3, 4, 6, 1)
    for idx in np.ndindex(3, 4):
        Ai, Bi = linearize(p, x[idx], f[idx])
        np.testing.assert_allclose(A[idx], Ai, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(B[idx], Bi, rtol=1e-13, atol=1e-13)


def hand_derived_linearize(p, x, force):
    """The Jacobians derived by hand (the model's own before it used automatic differentiation).

    With r(q, q', u) = [u, 0, 0] + f(q) - C(q, q') q' - B q' - K q and q'' = H^-1 r:
    dq''/dq = H^-1 (dr/dq - sum_k (dH/dq_k) q'' e_k^T), dq''/dq' = H^-1 dr/dq', dq''/du = H^-1 e_1.
    """
    x = np.asarray(x, dtype=float)
    q, qd = x[..., :3], x[..., 3:]
    m, g = p.mass, p.gravity
    s2, c2 = np.sin(q[..., 1]), np.cos(q[..., 1])
    s3, c3 = np.sin(q[..., 2]), np.cos(q[..., 2])
    s23, c23 = np.sin(q[..., 1] + q[..., 2]), np.cos(q[..., 1] + q[..., 2])
    w2, w3 = qd[..., 1], qd[..., 2]
    w23 = w2 + w3
    qdd = dyn.forward_dynamics(p, q, qd, force)
    a0, a1, a2 = qdd[..., 0], qdd[..., 1], qdd[..., 2]
    shape = x.shape[:-1]
    R = np.zeros(shape + (3, 3))            # dr/dq minus (dH/dq_k) q''
    R[..., 0, 1] = (m.P1 * c2 * w2**2 + m.P2 * c23 * w23**2) \
        - (-(m.P1 * s2 + m.P2 * s23) * a1 - m.P2 * s23 * a2)
    R[..., 1, 1] = -g * (m.P1 * c2 + m.P2 * c23) - p.joint1_stiffness - (-(m.P1 * s2 + m.P2 * s23) * a0)
    R[..., 2, 1] = -g * m.P2 * c23 - (-m.P2 * s23 * a0)
    R[..., 0, 2] = m.P2 * c23 * w23**2 - (-m.P2 * s23 * (a1 + a2))
    R[..., 1, 2] = -g * m.P2 * c23 + m.X * c3 * w3 * (2 * w2 + w3) \
        - (-m.P2 * s23 * a0 - 2 * m.X * s3 * a1 - m.X * s3 * a2)
    R[..., 2, 2] = -g * m.P2 * c23 - p.joint2_stiffness - m.X * c3 * w2**2 \
        - (-m.P2 * s23 * a0 - m.X * s3 * a1)
    D = np.zeros(shape + (3, 3))            # dr/dq'
    D[..., 0, 0] = -p.cart_friction
    D[..., 0, 1] = 2 * (m.P1 * s2 * w2 + m.P2 * s23 * w23)
    D[..., 0, 2] = 2 * m.P2 * s23 * w23
    D[..., 1, 1] = 2 * m.X * s3 * w3 - p.joint1_friction
    D[..., 1, 2] = 2 * m.X * s3 * w23
    D[..., 2, 1] = -2 * m.X * s3 * w2
    D[..., 2, 2] = -p.joint2_friction
    rhs = np.concatenate([R, D, np.zeros(shape + (3, 1))], axis=-1)
    rhs[..., 0, 6] = 1.0
    sol = dyn.solve_mass_matrix(p, q, rhs)  # (..., 3, 7)
    A = np.zeros(shape + (6, 6))
    A[..., 0, 3] = A[..., 1, 4] = A[..., 2, 5] = 1.0
    A[..., 3:, :] = sol[..., :6]
    B = np.zeros(shape + (6, 1))
    B[..., 3:, 0] = sol[..., 6]
    return A, B


@params_all
def test_automatic_differentiation_matches_the_hand_derived_jacobians(p):
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-1, 1, (40, 1)), rng.uniform(-2 * np.pi, 2 * np.pi, (40, 2)),
                        rng.normal(scale=3.0, size=(40, 3))], axis=-1)
    f = rng.normal(scale=5.0, size=40)
    A, B = linearize(p, x, f)
    A_hand, B_hand = hand_derived_linearize(p, x, f)
    for J, J_hand in ((A, A_hand), (B, B_hand)):
        scale = np.abs(J_hand).max(axis=0)  # per entry, over the sample: rounding, not physics
        err = np.abs(J - J_hand)
        assert np.all(err <= 1e-12 * (np.abs(J_hand) + scale)), f"largest difference {err.max():.3e}"
    # the structure the derivation states: dq/dt = q' exactly, and the force acts on q'' only
    np.testing.assert_array_equal(A[:, :3, :], np.broadcast_to(np.eye(6, k=3)[:3], (40, 3, 6)))
    np.testing.assert_array_equal(B[:, :3, 0], 0.0)


def _hessian_fd(fun, q, h=1e-4):
    n = len(q)
    Hs = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            ei, ej = np.eye(n)[i] * h, np.eye(n)[j] * h
            Hs[i, j] = (fun(q + ei + ej) - fun(q + ei - ej) - fun(q - ei + ej)
                        + fun(q - ei - ej)) / (4 * h * h)
    return Hs


@params_all
def test_equilibrium_linearisation_has_the_textbook_form(p):
    # A = [[0, I], [-H^-1 d2V/dq2, -H^-1 B]], B = [[0], [H^-1 e1]], H and V from the reference
    for q in equilibria_of(p):
        x = np.concatenate([q, np.zeros(3)])
        H = ref.mass_matrix(p, q)
        V = lambda qq: float(ref.potential_energy(p, np.concatenate([qq, np.zeros(3)])))  # noqa: E731
        d2V = _hessian_fd(V, q)
        Bfr = np.diag([p.cart_friction, p.joint1_friction, p.joint2_friction])
        A_ref = np.block([[np.zeros((3, 3)), np.eye(3)],
                          [-np.linalg.solve(H, d2V), -np.linalg.solve(H, Bfr)]])
        B_ref = np.concatenate([np.zeros(3), np.linalg.solve(H, [1.0, 0.0, 0.0])])[:, None]
        A, B = linearize(p, x)
        np.testing.assert_allclose(A, A_ref, rtol=1e-6, atol=1e-6 * np.abs(A_ref).max())
        np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-15)


# ---- equilibria --------------------------------------------------------------------------------
@params_all
def test_equilibria_are_equilibria_of_the_reference_equations(p):
    eq = equilibria_of(p)
    assert eq.ndim == 2 and eq.shape[1] == 3 and len(eq) >= 1
    if p.joint1_stiffness == p.joint2_stiffness == 0.0:
        np.testing.assert_array_equal(equilibria(p, cart_x=-0.4)[:, 0], -0.4)
    for q in eq:
        assert q[0] == 0.0
        xd = ref.state_derivative(p, np.concatenate([q, np.zeros(3)]))
        assert np.max(np.abs(xd)) < 1e-9 * max(1.0, p.gravity)
        assert is_equilibrium(p, np.concatenate([q, np.zeros(3)]))
        # and a nearby state is not
        assert not is_equilibrium(p, np.concatenate([q + [0.0, 1e-3, 0.0], np.zeros(3)]))
    # all distinct
    for i in range(len(eq)):
        for j in range(i):
            assert np.max(np.abs(eq[i] - eq[j])) > 1e-6


@pytest.mark.parametrize("p", [HANDOUT, LAB], ids=["handout", "lab"])
def test_without_springs_the_four_arrangements(p):
    eq = equilibria(p)
    got = {(round(float(a), 12), round(float(b), 12)) for _, a, b in eq}
    assert got == {(0.0, 0.0), (round(np.pi, 12), 0.0), (0.0, round(np.pi, 12)),
                   (round(np.pi, 12), round(np.pi, 12))}
    np.testing.assert_array_equal(HANGING, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(UPRIGHT, [0.0, np.pi, 0.0])


@pytest.mark.parametrize("p", [MASSIVE_SPRINGS, HANDOUT_SPRINGS], ids=["massive", "handout"])
def test_with_springs_the_hanging_equilibrium_is_included_and_lowest(p):
    eq = equilibria_of(p)
    assert np.any(np.all(np.abs(eq - HANGING) < 1e-12, axis=1))
    V = ref.potential_energy(p, np.concatenate([eq, np.zeros_like(eq)], axis=1))
    assert np.argmin(V) == 0 and np.allclose(eq[0], HANGING, atol=1e-12)
    # sorted by energy; mirror-image equilibria have equal energies, which the reference model computes
    # to within rounding (-3.6e-15 J was seen), so ties are equal to 1e-12 relative
    assert np.all(np.diff(V) >= -1e-12 * (1.0 + np.max(np.abs(V))))


def test_stiff_springs_leave_only_the_hanging_equilibrium():
    # with k_A, k_B > G (P1 + 2 P2) the potential is strictly convex (docs/model.md, section 9):
    # one equilibrium, q = 0
    p = PlantParams(joint1_stiffness=200.0, joint2_stiffness=200.0)
    P1, P2 = p.bob_mass * p.link1_length, p.bob_mass * p.link2_length
    assert min(p.joint1_stiffness, p.joint2_stiffness) > p.gravity * (P1 + 2 * P2)
    eq = equilibria(p)
    assert eq.shape == (1, 3)
    np.testing.assert_allclose(eq[0], HANGING, atol=1e-12)


# ---- stability and controllability -------------------------------------------------------------
def _eig_at(p, q):
    A, _ = linearize(p, np.concatenate([q, np.zeros(3)]))
    return np.linalg.eigvals(A)


@pytest.mark.parametrize("p", [LAB, MASSIVE_SPRINGS, PlantParams(cart_friction=5.0)],
                         ids=["lab", "massive_springs", "handout_cart_friction"])
def test_hanging_is_stable_with_friction(p):
    ev = _eig_at(p, HANGING)
    ev = ev[np.argsort(np.abs(ev))]
    # one zero eigenvalue: the cart position itself (nothing pulls the cart back to a place)
    assert abs(ev[0]) < 1e-9 * np.abs(ev).max()
    assert np.all(ev[1:].real < 0)


def test_handout_hanging_is_marginal_in_the_cart_and_damped_in_the_arms():
    # beta_C = 0: position and momentum give a double zero eigenvalue; the rest decays
    ev = _eig_at(HANDOUT, HANGING)
    ev = ev[np.argsort(np.abs(ev))]
    assert np.all(np.abs(ev[:2]) < 1e-6)
    assert np.all(ev[2:].real < 0)


@params_all
def test_upright_is_unstable(p):
    ev = _eig_at(p, UPRIGHT)
    assert np.max(ev.real) > 0.1


def test_frictionless_hanging_oscillates_and_upright_has_a_real_pair():
    p = PlantParams(joint1_friction=0.0, joint2_friction=0.0)
    ev = _eig_at(p, HANGING)
    # marginal: all eigenvalues on the imaginary axis, two arm modes of oscillation
    assert np.max(np.abs(ev.real)) < 1e-9
    assert np.sum(np.abs(ev.imag) > 1e-3) == 4
    ev = _eig_at(p, UPRIGHT)
    pos = ev[ev.real > 1e-6]
    assert len(pos) >= 1 and np.all(np.abs(pos.imag) < 1e-9)   # a saddle: real, mirrored
    assert np.any(np.isclose(ev, -pos[0], rtol=1e-8))


def _pbh_margin(A, B):
    """Smallest over the eigenvalues lambda of A of sigma_min([A - lambda I, B / |B|]) (PBH test:
    (A, B) is controllable iff this is non-zero; round-off is ~1e-13 |A| here)."""
    Bn = B / np.linalg.norm(B)
    return min(np.linalg.svd(np.hstack([A - lam * np.eye(6), Bn]), compute_uv=False)[-1]
               for lam in np.linalg.eigvals(A))


@params_all
def test_upright_is_controllable(p):
    A, B = linearize(p, np.concatenate([UPRIGHT, np.zeros(3)]))
    assert _pbh_margin(A, B) > 1e-3
    # Kalman rank on a scaled system (state scaled so that the columns are comparable)
    Ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(6)])
    Ctrb = Ctrb / np.linalg.norm(Ctrb, axis=0)
    assert np.linalg.matrix_rank(Ctrb, tol=1e-10) == 6


def test_a_system_with_an_uncontrollable_mode_fails_the_pbh_check():
    # the check itself can fail: a decoupled extra state is not controllable
    A = np.diag([1.0, -1.0, 2.0, -2.0, 3.0, 0.5])
    B = np.array([[1.0], [1.0], [1.0], [1.0], [1.0], [0.0]])
    assert _pbh_margin(A, B) < 1e-12
