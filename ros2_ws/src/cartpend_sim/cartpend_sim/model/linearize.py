r"""Equilibria and linearisation of x' = F(x, f_x).

The Jacobians A = dF/dx and B = dF/df_x come from CasADi's automatic differentiation of the one
body of the equations (:mod:`.equations`: q'' = H(q)^-1 (f(q) - C q' - B q' - K q + [f_x, 0, 0])
by the closed-form LDL^T solve), at any state (for time-varying LQR along a trajectory), not
only at equilibria.  At an equilibrium (q' = 0, q'' = 0) they reduce to the textbook
A = [[0, I], [H^-1 (df/dq - K), -H^-1 B]], B = [[0], [H^-1 e_1]].  The hand-derived Jacobians
(dq''/dq = H^-1 (dr/dq - sum_k (dH/dq_k) q'' e_k^T), dq''/dq' = H^-1 dr/dq') are kept in
tests/unit/test_linearize.py as a check of these, beside finite differences and the sympy model.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from . import dynamics as dyn
from . import equations as eq
from .params import PlantParams

__all__ = ["linearize", "equilibria", "is_equilibrium", "HANGING", "UPRIGHT"]

#: q2 = q3 = 0: both arms hanging down (stable)
HANGING = np.array([0.0, 0.0, 0.0])
#: q2 = pi, q3 = 0: both arms straight up (the balancing target)
UPRIGHT = np.array([0.0, np.pi, 0.0])


@lru_cache(maxsize=64)
def _jacobians(k: tuple):
    """casadi.Function (x (6), u) -> (dF/dx (6x6), dF/du (6x1)) for the constants k."""
    import casadi as ca

    x, u = ca.SX.sym("x", 6), ca.SX.sym("u")
    q2, q3 = x[1], x[2]
    qdd = eq.accel(k, q2, q3, ca.sin(q2), ca.cos(q2), ca.sin(q3), ca.cos(q3), ca.sin(q2 + q3),
                   ca.cos(q2 + q3), x[3], x[4], x[5], u)
    xdot = ca.vertcat(x[3:], *qdd)
    return ca.Function("linearize", [x, u], [ca.jacobian(xdot, x), ca.jacobian(xdot, u)])


def linearize(p: PlantParams, x, force=0.0):
    """Jacobians of the state derivative at (x, force), by automatic differentiation.

    Parameters
    ----------
    x : array_like (..., 6)   state [q, q'] (any state, not only equilibria)
    force : float or (...)    cart force, N

    Returns
    -------
    A : ndarray (..., 6, 6)   dF/dx
    B : ndarray (..., 6, 1)   dF/df_x
    """
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (6,):
        raise ValueError(f"state must have shape (..., 6) = [q1 q2 q3 q1' q2' q3'], got {x.shape}")
    shape = np.broadcast_shapes(x.shape[:-1], np.shape(force))
    X = np.broadcast_to(x, shape + (6,)).reshape(-1, 6)
    U = np.broadcast_to(np.asarray(force, dtype=float), shape).reshape(1, -1)
    A, B = _jacobians(p.lumped)(X.T, U)       # n states at once: (6, 6 n) and (6, n)
    n = X.shape[0]
    A = np.asarray(A).reshape(6, n, 6).transpose(1, 0, 2)
    B = np.asarray(B).T.reshape(n, 6, 1)
    return A.reshape(shape + (6, 6)), B.reshape(shape + (6, 1))


def is_equilibrium(p: PlantParams, x, force=0.0, tol=1e-9) -> bool:
    """True if x' = F(x, force) vanishes (to ``tol``, relative)."""
    xd = dyn.state_derivative(p, x, force)
    return bool(np.max(np.abs(xd)) <= tol * max(1.0, p.gravity))


def equilibria(p: PlantParams, cart_x: float = 0.0) -> np.ndarray:
    """All equilibrium configurations q (k, 3) with the cart at ``cart_x``.

    An equilibrium needs f_x = 0, q' = 0 and f(q) = K q in the two joint rows:
    k_A q2 = -G (P1 sin q2 + P2 sin(q2+q3)), k_B q3 = -G P2 sin(q2+q3).
    Without springs these are the four arrangements q2, q3 in {0, pi}
    (returned with angles in [0, pi]).  With springs, the roots are found by
    Newton's method from a grid of starts and returned sorted by energy.
    """
    kA, kB = p.joint1_stiffness, p.joint2_stiffness
    if kA == 0.0 and kB == 0.0:
        qs = [[cart_x, a, b] for a in (0.0, np.pi) for b in (0.0, np.pi)]
        return np.array(qs)
    m = p.mass
    g = p.gravity

    def res(v):
        a, b = v
        return np.array([kA * a + g * (m.P1 * np.sin(a) + m.P2 * np.sin(a + b)),
                         kB * b + g * m.P2 * np.sin(a + b)])

    def jac(v):
        a, b = v
        c23 = np.cos(a + b)
        return np.array([[kA + g * (m.P1 * np.cos(a) + m.P2 * c23), g * m.P2 * c23],
                         [g * m.P2 * c23, kB + g * m.P2 * c23]])

    # with springs, equilibria satisfy |q| <= G (P1 + P2) / k: a bounded search
    span_a = np.pi + (g * (m.P1 + m.P2) / kA if kA > 0 else np.pi)
    span_b = np.pi + (g * m.P2 / kB if kB > 0 else np.pi)
    found: list[np.ndarray] = []
    for a0 in np.linspace(-span_a, span_a, 41):
        for b0 in np.linspace(-span_b, span_b, 41):
            v = np.array([a0, b0])
            for _ in range(50):
                try:
                    step = np.linalg.solve(jac(v), res(v))
                except np.linalg.LinAlgError:
                    break
                v = v - step
                if np.max(np.abs(step)) < 1e-13:
                    break
            if np.max(np.abs(res(v))) < 1e-9 * max(1.0, g * (m.P1 + m.P2)):
                # an angle without a spring is only known modulo 2 pi: (-pi, pi]
                for i, k in enumerate((kA, kB)):
                    if k == 0.0:
                        v[i] = np.pi - (np.pi - v[i]) % (2 * np.pi)
                        if abs(v[i] + np.pi) < 1e-9:
                            v[i] = np.pi
                if not any(np.allclose(v, f, atol=1e-7) for f in found):
                    found.append(v)
    qs = np.array([[cart_x, v[0], v[1]] for v in found])
    energy = dyn.potential_energy(p, np.concatenate([qs, np.zeros_like(qs)], axis=-1))
    return qs[np.argsort(energy)]
