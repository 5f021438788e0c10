r"""The equations of motion, written once, over abstract arithmetic.

Every function here uses only ``+ - * /`` on its arguments, so the same body serves every user:
numpy arrays (:mod:`.dynamics`, batched by broadcasting), Python floats (``design.arm_terms``),
numba scalars inside the compiled kernels (:mod:`.fast` registers these functions with
``numba.extending.register_jitable`` and inlines them) and CasADi ``SX``/``MX`` symbols
(``trajopt.casadi_model``, :mod:`.linearize`'s automatic differentiation).  Sines and cosines are
arguments: each user computes them with its own ``sin``/``cos`` (numpy, libm, the kernels'
branch-free ``_sincos``, ``casadi.sin``); ``s23``/``c23`` are sin/cos of q2 + q3.

``k`` is the tuple of lumped constants made by :func:`constants` (any sequence whose first twelve
entries are, in this order)::

    M, P1, P2, J1, J2, X     mass properties (params.MassProperties), kg, kg m, kg m^2
    G                        gravity, m/s^2
    bC, bA, bB               viscous frictions, N s/m, N m s/rad
    kA, kB                   joint springs, N m/rad

With q = [x, a, b] and q' = [v1, v2, v3] the equations are

    H(q) q'' = f(q) - C(q, q') q' - B q' - K q + [f_x, 0, 0]

(docs/model.md derives them; the sympy model in tests/_support/reference_model.py is the
independent oracle).  The operation order is part of the contract: :mod:`.fast` matches
:mod:`.dynamics` to rounding because both evaluate these same expressions.
"""
from __future__ import annotations

__all__ = [
    "constants",
    "mass_matrix",
    "coriolis_vector",
    "gravity_vector",
    "friction_spring",
    "applied_force",
    "ldl_solve",
    "accel",
    "potential",
    "arm_energy",
    "collocated",
]


def constants(p) -> tuple:
    """The twelve lumped constants of a ``PlantParams`` as a tuple of floats (see the module)."""
    m = p.mass
    return (float(m.M), float(m.P1), float(m.P2), float(m.J1), float(m.J2), float(m.X),
            float(p.gravity), float(p.cart_friction), float(p.joint1_friction),
            float(p.joint2_friction), float(p.joint1_stiffness), float(p.joint2_stiffness))


def mass_matrix(k, c2, c3, c23):
    """The six distinct entries (h11, h12, h13, h22, h23, h33) of the symmetric H(q)."""
    M, P1, P2, J1, J2, X = k[0], k[1], k[2], k[3], k[4], k[5]
    h12 = P1 * c2 + P2 * c23
    h13 = P2 * c23
    h22 = J1 + J2 + 2.0 * X * c3
    h23 = J2 + X * c3
    return M, h12, h13, h22, h23, J2


def coriolis_vector(k, s2, s3, s23, v2, v3):
    """C(q, q') q' (Christoffel form), three entries [N, N m, N m]."""
    P1, P2, X = k[1], k[2], k[5]
    w23 = v2 + v3
    h = X * s3
    return -P1 * s2 * v2 * v2 - P2 * s23 * w23 * w23, -h * v3 * (2.0 * v2 + v3), h * v2 * v2


def gravity_vector(k, s2, s23):
    """f(q) = -dV_g/dq, three entries (the first is 0.0)."""
    P1, P2, G = k[1], k[2], k[6]
    return 0.0, -G * (P1 * s2 + P2 * s23), -G * P2 * s23


def friction_spring(k, q2, q3, v1, v2, v3):
    """B q' + K q, three entries."""
    bC, bA, bB, kA, kB = k[7], k[8], k[9], k[10], k[11]
    return bC * v1, bA * v2 + kA * q2, bB * v3 + kB * q3


def applied_force(k, q2, q3, s2, s3, s23, v1, v2, v3):
    """r = f(q) - C q' - B q' - K q: the generalised force without the actuator, three entries."""
    g1, g2, g3 = gravity_vector(k, s2, s23)
    c1, c2, c3 = coriolis_vector(k, s2, s3, s23, v2, v3)
    d1, d2, d3 = friction_spring(k, q2, q3, v1, v2, v3)
    return g1 - c1 - d1, g2 - c2 - d2, g3 - c3 - d3


def ldl_solve(h11, h12, h13, h22, h23, h33, r1, r2, r3):
    """z with H z = r, by the closed-form LDL^T factorisation of the SPD H (no inverse)."""
    d1 = h11
    l21 = h12 / d1
    l31 = h13 / d1
    d2 = h22 - l21 * h12
    l32 = (h23 - l31 * h12) / d2
    d3 = h33 - l31 * h13 - l32 * l32 * d2
    y2 = r2 - l21 * r1
    y3 = r3 - l31 * r1 - l32 * y2
    z3 = y3 / d3
    z2 = y2 / d2 - l32 * z3
    z1 = r1 / d1 - l21 * z2 - l31 * z3
    return z1, z2, z3


def accel(k, q2, q3, s2, c2, s3, c3, s23, c23, v1, v2, v3, f):
    """q'' (three entries) for the cart force f (N): H q'' = r + [f, 0, 0]."""
    r1, r2, r3 = applied_force(k, q2, q3, s2, s3, s23, v1, v2, v3)
    h11, h12, h13, h22, h23, h33 = mass_matrix(k, c2, c3, c23)
    return ldl_solve(h11, h12, h13, h22, h23, h33, r1 + f, r2, r3)


def potential(k, q2, q3, c2, c23):
    """V = gravity (zero at the pivot height) + joint springs, J."""
    P1, P2, G, kA, kB = k[1], k[2], k[6], k[10], k[11]
    return -G * (P1 * c2 + P2 * c23) + 0.5 * (kA * q2 * q2 + kB * q3 * q3)


def arm_energy(k, q2, q3, c2, c3, c23, v2, v3):
    """E_p = [q2' q3'] H_pp [q2' q3']^T / 2 + V: the arms' energy seen from the cart, J."""
    _, _, _, h22, h23, h33 = mass_matrix(k, c2, c3, c23)
    return 0.5 * (h22 * v2 * v2 + 2.0 * h23 * v2 * v3 + h33 * v3 * v3) + potential(k, q2, q3, c2, c23)


def collocated(h11, h12, h13, h22, h23, h33, r1, r2, r3):
    r"""(alpha, beta) with f = alpha a + beta the cart force giving cart acceleration a.

    The arm rows h_p1 a + H_pp q_p'' = r_p give q_p'' = H_pp^-1 (r_p - h_p1 a) (2x2, closed form);
    the cart row then gives f = (h11 - h_p1' H_pp^-1 h_p1) a + h_p1' H_pp^-1 r_p - r1.
    """
    det = h22 * h33 - h23 * h23
    u2 = (h33 * h12 - h23 * h13) / det      # H_pp^-1 h_p1
    u3 = (-h23 * h12 + h22 * h13) / det
    v2 = (h33 * r2 - h23 * r3) / det        # H_pp^-1 r_p
    v3 = (-h23 * r2 + h22 * r3) / det
    return h11 - (h12 * u2 + h13 * u3), h12 * v2 + h13 * v3 - r1
