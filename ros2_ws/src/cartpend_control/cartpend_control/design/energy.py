r"""Energy of the arms and collocated partial feedback linearisation (the swing-up's design terms).

Written on the one body of the equations (:mod:`cartpend_sim.model.equations`: mass matrix, applied
forces, energy), so that they are the model's own; a scalar fast path (:func:`arm_terms`) for one
state serves the controllers' hot loop, and the tests check it against the batched functions.
No rclpy.

Contents
--------
pendulum_energy         energy of the two arms in the cart frame, J
upright_energy          its value at rest upright, J
collocated_force        cart force that produces a given cart acceleration (collocated PFL)
acceleration_bounds     cart accelerations reachable within +-force_limit at a state
arm_terms               scalar fast path of the three above for one state
"""
from __future__ import annotations

import math

import numpy as np

from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams

__all__ = ["pendulum_energy", "upright_energy", "collocated_force", "acceleration_bounds", "arm_terms"]


def pendulum_energy(p: PlantParams, x) -> np.ndarray:
    r"""Energy of the two arms (and bob) seen from the cart, J.

        E_p = 1/2 [q2' q3'] H_pp(q) [q2' q3']^T + V(q)

    with H_pp the lower-right 2x2 block of H and V the potential (zero at the
    pivot height, plus springs).  Because the arm equations are those of a
    double pendulum whose pivot accelerates at a = q1'', its rate is

        dE_p/dt = -a (H12 q2' + H13 q3') - beta_A q2'^2 - beta_B q3'^2

    (the pseudo-force -m a of the accelerated frame does the work); the
    swing-up law is built on this.  Batched over leading dims.
    """
    x = np.asarray(x, dtype=float)
    q2, q3 = x[..., 1], x[..., 2]
    return eq.arm_energy(p.lumped, q2, q3, np.cos(q2), np.cos(q3), np.cos(q2 + q3), x[..., 4], x[..., 5])


def upright_energy(p: PlantParams) -> float:
    """E_p at rest upright (q2 = pi, q3 = 0), J: G (P1 + P2) + k_A pi^2 / 2."""
    x = np.array([0.0, np.pi, 0.0, 0.0, 0.0, 0.0])
    return float(pendulum_energy(p, x))


def _arm_terms(k, q2, q3, v1, w2, w3, s2, c2, s3, c3, s23, c23):
    """(E_p, w, alpha, beta) from the one body of the equations (any arithmetic)."""
    h11, h12, h13, h22, h23, h33 = eq.mass_matrix(k, c2, c3, c23)
    r1, r2, r3 = eq.applied_force(k, q2, q3, s2, s3, s23, v1, w2, w3)
    alpha, beta = eq.collocated(h11, h12, h13, h22, h23, h33, r1, r2, r3)
    return eq.arm_energy(k, q2, q3, c2, c3, c23, w2, w3), h12 * w2 + h13 * w3, alpha, beta


def _force_affine(p: PlantParams, x):
    """alpha, beta with f = alpha a + beta the force giving cart acceleration a."""
    x = np.asarray(x, dtype=float)
    q2, q3 = x[..., 1], x[..., 2]
    _, _, alpha, beta = _arm_terms(p.lumped, q2, q3, x[..., 3], x[..., 4], x[..., 5],
                                   np.sin(q2), np.cos(q2), np.sin(q3), np.cos(q3),
                                   np.sin(q2 + q3), np.cos(q2 + q3))
    return alpha, beta


def collocated_force(p: PlantParams, x, accel):
    r"""Cart force (N) that gives the cart acceleration ``accel`` (m/s^2) at state x.

    Collocated partial feedback linearisation (Spong 1994): eliminating the
    arm accelerations from H q'' = r + [f, 0, 0] gives

        f = (M - h_p1' H_pp^-1 h_p1) a + h_p1' H_pp^-1 r_p - r_1

    with r = f(q) - C q' - B q' - K q.  The factor of a (a Schur complement of
    H) is > 0, so f is increasing and affine in a.
    """
    alpha, beta = _force_affine(p, x)
    return alpha * np.asarray(accel, dtype=float) + beta


def acceleration_bounds(p: PlantParams, x, force_limit: float):
    """Cart accelerations (m/s^2) reachable at state x with |f| <= force_limit (N).

    Returns ``(a_min, a_max)``, from f = alpha a + beta (alpha > 0).
    """
    alpha, beta = _force_affine(p, x)
    return (-force_limit - beta) / alpha, (force_limit - beta) / alpha


def arm_terms(p: PlantParams, x) -> tuple[float, float, float, float]:
    """Scalar fast path for one state x (6,): ``(E_p, w, alpha, beta)``.

    E_p is :func:`pendulum_energy` (J), w = H12 q2' + H13 q3' the arms'
    horizontal momentum relative to the cart (kg m/s), and f = alpha a + beta
    the collocated force law of :func:`collocated_force` (kg, N).  The same
    equations on Python floats with ``math`` (about 10x faster than the batched
    numpy functions on a single state); tests check it against them.
    """
    q2, q3 = float(x[1]), float(x[2])
    return _arm_terms(p.lumped, q2, q3, float(x[3]), float(x[4]), float(x[5]),
                      math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3),
                      math.sin(q2 + q3), math.cos(q2 + q3))
