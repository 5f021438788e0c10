r"""Equations of motion of the cart with a double pendulum.

Generalised coordinates q = [q1, q2, q3] = [x (m), a (rad), b (rad)]: cart
position, shoulder angle from the downward vertical, elbow angle relative to
arm 1.  The state is x = [q, q'] (six numbers).  Every function accepts one
state or a batch: arrays of shape (..., 3) / (..., 6), and returns arrays with
the same leading shape.

    H(q) q'' + C(q, q') q' + B q' + K q = f(q) + [f_x, 0, 0]

with the lumped mass properties of ``MassProperties`` (M, P1, P2, J1, J2,
X = L1 P2)::

    H = [[M,               P1 c2 + P2 c23,      P2 c23      ],
         [P1 c2 + P2 c23,  J1 + J2 + 2 X c3,    J2 + X c3   ],
         [P2 c23,          J2 + X c3,           J2          ]]

For massless arms P1 = m_B L1, P2 = m_B L2, J1 = m_B L1^2, J2 = m_B L2^2 + Gz:
exactly the handout's H.  C is in Christoffel form (so Hdot - 2C is
skew-symmetric); with h = X sin q3::

    C = [[0, -(P1 s2 + P2 s23) q2' - P2 s23 q3',  -P2 s23 (q2' + q3')],
         [0, -h q3',                               -h (q2' + q3')     ],
         [0,  h q2',                                0                  ]]

C[1, 2] (the handout's C(2,3)) is -m_B L1 L2 sin q3 (q2' + q3') for massless
arms; the handout's MATLAB has L2 L2 there, a typo.  Gravity:
f = [0, -G (P1 s2 + P2 s23), -G P2 s23].  Derivation: docs/model.md.

The expressions themselves are written once, in :mod:`.equations` (shared with the compiled
kernels, the CasADi model and the controllers); this module is their numpy, batched front.
"""
from __future__ import annotations

import numpy as np

from . import equations as eq
from .params import PlantParams

__all__ = [
    "mass_matrix",
    "coriolis_matrix",
    "coriolis_vector",
    "gravity_vector",
    "friction_matrix",
    "stiffness_matrix",
    "solve_mass_matrix",
    "forward_dynamics",
    "inverse_dynamics",
    "state_derivative",
    "kinetic_energy",
    "potential_energy",
    "total_energy",
    "power",
    "horizontal_momentum",
    "center_of_mass",
]


def _split_q(q):
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (3,):
        raise ValueError(f"q must have shape (..., 3), got {q.shape}")
    return q


def _split_state(x):
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (6,):
        raise ValueError(f"state must have shape (..., 6) = [q1 q2 q3 q1' q2' q3'], got {x.shape}")
    return x[..., :3], x[..., 3:]


def _trig(q):
    a, b = q[..., 1], q[..., 2]
    return np.sin(a), np.cos(a), np.sin(b), np.cos(b), np.sin(a + b), np.cos(a + b)


def mass_matrix(p: PlantParams, q) -> np.ndarray:
    """Mass matrix H(q), shape (..., 3, 3); symmetric positive definite.

    Units: kg (row/col 1), kg m (coupling), kg m^2 (angles).
    """
    q = _split_q(q)
    _, c2, _, c3, _, c23 = _trig(q)
    h11, h12, h13, h22, h23, h33 = eq.mass_matrix(p.lumped, c2, c3, c23)
    H = np.empty(q.shape[:-1] + (3, 3))
    H[..., 0, 0] = h11
    H[..., 0, 1] = H[..., 1, 0] = h12
    H[..., 0, 2] = H[..., 2, 0] = h13
    H[..., 1, 1] = h22
    H[..., 1, 2] = H[..., 2, 1] = h23
    H[..., 2, 2] = h33
    return H


def coriolis_matrix(p: PlantParams, q, qd) -> np.ndarray:
    """Coriolis/centrifugal matrix C(q, q') in Christoffel form, (..., 3, 3).

    C[k, j] = sum_i Gamma_kji q'_i with Gamma_kji = (dH_kj/dq_i + dH_ki/dq_j
    - dH_ij/dq_k) / 2, so that Hdot - 2C is skew-symmetric.
    """
    q, qd = _split_q(q), _split_q(qd)
    m = p.mass
    s2, _, s3, _, s23, _ = _trig(q)
    w2, w3 = qd[..., 1], qd[..., 2]
    h = m.X * s3
    C = np.zeros(np.broadcast_shapes(q.shape, qd.shape)[:-1] + (3, 3))
    C[..., 0, 1] = -(m.P1 * s2 + m.P2 * s23) * w2 - m.P2 * s23 * w3
    C[..., 0, 2] = -m.P2 * s23 * (w2 + w3)
    C[..., 1, 1] = -h * w3
    C[..., 1, 2] = -h * (w2 + w3)
    C[..., 2, 1] = h * w2
    return C


def _vector(shape, entries) -> np.ndarray:
    out = np.empty(shape)
    out[..., 0], out[..., 1], out[..., 2] = entries
    return out


def coriolis_vector(p: PlantParams, q, qd) -> np.ndarray:
    """C(q, q') q', shape (..., 3), without forming C."""
    q, qd = _split_q(q), _split_q(qd)
    s2, _, s3, _, s23, _ = _trig(q)
    return _vector(np.broadcast_shapes(q.shape, qd.shape),
                   eq.coriolis_vector(p.lumped, s2, s3, s23, qd[..., 1], qd[..., 2]))


def gravity_vector(p: PlantParams, q) -> np.ndarray:
    """Generalised gravity force f(q) = -dV_g/dq, shape (..., 3) [N, N m, N m]."""
    q = _split_q(q)
    s2, _, _, _, s23, _ = _trig(q)
    return _vector(q.shape, eq.gravity_vector(p.lumped, s2, s23))


def friction_matrix(p: PlantParams) -> np.ndarray:
    """Viscous friction B = diag(beta_C, beta_A, beta_B)."""
    return np.diag([p.cart_friction, p.joint1_friction, p.joint2_friction])


def stiffness_matrix(p: PlantParams) -> np.ndarray:
    """Joint springs K = diag(0, k_A, k_B) (rest angle 0)."""
    return np.diag([0.0, p.joint1_stiffness, p.joint2_stiffness])


def _friction_spring(p: PlantParams, q, qd) -> np.ndarray:
    return _vector(np.broadcast_shapes(q.shape, qd.shape),
                   eq.friction_spring(p.lumped, q[..., 1], q[..., 2], qd[..., 0], qd[..., 1], qd[..., 2]))


def solve_mass_matrix(p: PlantParams, q, rhs) -> np.ndarray:
    """Solve H(q) z = rhs for z, (..., 3), by a closed-form LDL^T factorisation.

    No explicit inverse is formed; vectorised over the batch.  ``rhs`` may
    also have shape (..., 3, k) to solve several right-hand sides.
    """
    q = _split_q(q)
    rhs = np.asarray(rhs, dtype=float)
    _, c2, _, c3, _, c23 = _trig(q)
    h = eq.mass_matrix(p.lumped, c2, c3, c23)
    multi = rhs.ndim == q.ndim + 1
    if multi:
        h = [np.asarray(v)[..., None] for v in h]
        r = rhs[..., 0, :], rhs[..., 1, :], rhs[..., 2, :]
    else:
        r = rhs[..., 0], rhs[..., 1], rhs[..., 2]
    return np.stack(np.broadcast_arrays(*eq.ldl_solve(*h, *r)), axis=-2 if multi else -1)


def forward_dynamics(p: PlantParams, q, qd, force=0.0) -> np.ndarray:
    """Joint accelerations q'' (..., 3) [m/s^2, rad/s^2, rad/s^2].

    ``force`` is the horizontal force on the cart, N (scalar or shape (...)).
    """
    q, qd = _split_q(q), _split_q(qd)
    s2, c2, s3, c3, s23, c23 = _trig(q)
    qdd = eq.accel(p.lumped, q[..., 1], q[..., 2], s2, c2, s3, c3, s23, c23,
                   qd[..., 0], qd[..., 1], qd[..., 2], np.asarray(force, dtype=float))
    return np.stack(np.broadcast_arrays(*qdd), axis=-1)


def inverse_dynamics(p: PlantParams, q, qd, qdd) -> np.ndarray:
    """Generalised force that produces q'': H q'' + C q' + B q' + K q - f(q).

    Only its first entry can be supplied by the actuator; the other two are
    the torques the (unactuated) joints would need.
    """
    q, qd, qdd = _split_q(q), _split_q(qd), _split_q(qdd)
    H = mass_matrix(p, q)
    return np.einsum("...ij,...j->...i", H, qdd) + coriolis_vector(p, q, qd) \
        + _friction_spring(p, q, qd) - gravity_vector(p, q)


def state_derivative(p: PlantParams, x, force=0.0) -> np.ndarray:
    """x' = [q', q''] for state x (..., 6) and cart force (N)."""
    q, qd = _split_state(x)
    qdd = forward_dynamics(p, q, qd, force)
    return np.concatenate([np.broadcast_to(qd, qdd.shape), qdd], axis=-1)


def kinetic_energy(p: PlantParams, x) -> np.ndarray:
    """T = q'^T H(q) q' / 2, J."""
    q, qd = _split_state(x)
    H = mass_matrix(p, q)
    return 0.5 * np.einsum("...i,...ij,...j->...", qd, H, qd)


def potential_energy(p: PlantParams, x) -> np.ndarray:
    """V = gravity (zero at the pivot height) + springs, J."""
    q, _ = _split_state(x)
    _, c2, _, _, _, c23 = _trig(q)
    return eq.potential(p.lumped, q[..., 1], q[..., 2], c2, c23)


def total_energy(p: PlantParams, x) -> np.ndarray:
    """E = T + V, J."""
    return kinetic_energy(p, x) + potential_energy(p, x)


def power(p: PlantParams, x, force=0.0) -> np.ndarray:
    """dE/dt = f_x q1' - q'^T B q' (W): the power balance of the plant.

    The force does work on the cart; viscous friction dissipates; gravity and
    springs are in E, and the Coriolis terms do no work (q'^T (Hdot - 2C) q' = 0).
    """
    _, qd = _split_state(x)
    dissipated = p.cart_friction * qd[..., 0] ** 2 + p.joint1_friction * qd[..., 1] ** 2 \
        + p.joint2_friction * qd[..., 2] ** 2
    return np.asarray(force, dtype=float) * qd[..., 0] - dissipated


def horizontal_momentum(p: PlantParams, x) -> np.ndarray:
    """p_x = dT/dq1' = first row of H times q' (kg m/s).

    Conserved when beta_C = 0 and the cart force is zero (no horizontal
    external force acts on the system).
    """
    q, qd = _split_state(x)
    return np.einsum("...j,...j->...", mass_matrix(p, q)[..., 0, :], qd)


def center_of_mass(p: PlantParams, q) -> np.ndarray:
    """Centre of mass of the whole system (cart at height 0), (..., 2), m."""
    q = _split_q(q)
    m = p.mass
    s2, c2, _, _, s23, c23 = _trig(q)
    x = (m.M * q[..., 0] + m.P1 * s2 + m.P2 * s23) / m.M
    y = -(m.P1 * c2 + m.P2 * c23) / m.M
    return np.stack([x, y], axis=-1)
