r"""An independent symbolic derivation of the plant, the reference the model must match.

Nothing here uses the model's code or its lumped mass properties: the Lagrangian is built with sympy
from the positions of the mass points and the rotational inertias, exactly as one would on paper
(see docs/model.md, section "Derivation"):

* the cart, a point mass m_C at C = (q1, 0), no rotation;
* arm 1, mass m1 at its centre of mass C + c1 [sin q2, -cos q2], inertia I1 about it, angular
  velocity q2';
* arm 2, mass m2 at A + c2 [sin(q2+q3), -cos(q2+q3)] with A = C + L1 [sin q2, -cos q2], inertia I2,
  angular velocity q2' + q3';
* the bob, mass m_B at B = A + L2 [sin(q2+q3), -cos(q2+q3)], inertia Gz, angular velocity q2' + q3'.

T = sum 1/2 m |v|^2 + sum 1/2 I w^2, V = G sum m y + 1/2 (k_A q2^2 + k_B q3^2), and the generalised
non-conservative forces are Q = [f_x, 0, 0] - diag(beta_C, beta_A, beta_B) q'.  The Euler-Lagrange
equations d/dt dL/dq' - dL/dq = Q are formed by sympy's own differentiation (not by the Christoffel
formula), and from them H = d^2 T / dq'^2, the gravity and spring forces dV/dq, and the remainder
(the velocity-product terms).  The Christoffel matrix is then formed from H by its textbook
definition (Spong, Hutchinson & Vidyasagar, "Robot Modeling and Control", Wiley 2006, ch. 7), and
checked against the remainder of the Euler-Lagrange equations in ``derivation_residuals``.

Every function is lambdified for numpy and takes a parameter object with the ``PlantParams``
attribute names (only the attributes are read: no model code runs).  Arrays are (..., 3) / (..., 6).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import sympy as sp

PARAM_NAMES = (
    "cart_mass", "bob_mass", "link1_length", "link2_length", "bob_inertia", "gravity",
    "cart_friction", "joint1_friction", "joint2_friction", "joint1_stiffness", "joint2_stiffness",
    "link1_mass", "link1_com", "link1_inertia", "link2_mass", "link2_com", "link2_inertia",
)


@lru_cache(maxsize=None)
def _derive():
    t = sp.Symbol("t", real=True)
    pars = sp.symbols(" ".join(PARAM_NAMES), real=True)
    (mC, mB, L1, L2, Gz, G, bC, bA, bB, kA, kB, m1, c1, I1, m2, c2, I2) = pars
    fx = sp.Symbol("f_x", real=True)
    qf = [sp.Function(f"q{i}", real=True)(t) for i in (1, 2, 3)]
    q1, q2, q3 = qf

    def down(angle):  # unit vector of an arm at `angle` from the downward vertical
        return sp.Matrix([sp.sin(angle), -sp.cos(angle)])

    rC = sp.Matrix([q1, 0])
    rA = rC + L1 * down(q2)
    rB = rA + L2 * down(q2 + q3)
    r1 = rC + c1 * down(q2)
    r2 = rA + c2 * down(q2 + q3)
    points = {"cart": (mC, rC), "arm1": (m1, r1), "arm2": (m2, r2), "bob": (mB, rB)}
    rotors = [(I1, q2.diff(t)), (I2, (q2 + q3).diff(t)), (Gz, (q2 + q3).diff(t))]

    T = sum(m * r.diff(t).dot(r.diff(t)) for m, r in points.values()) / 2 \
        + sum(inertia * w**2 for inertia, w in rotors) / 2
    Vg = G * sum(m * r[1] for m, r in points.values())
    Vs = (kA * q2**2 + kB * q3**2) / 2
    Lag = T - Vg - Vs
    qd_f = [qi.diff(t) for qi in qf]
    Q = [fx - bC * qd_f[0], -bA * qd_f[1], -bB * qd_f[2]]
    EL = [sp.diff(Lag.diff(qd_f[i]), t) - Lag.diff(qf[i]) - Q[i] for i in range(3)]

    # replace the functions of t by plain symbols
    q = sp.symbols("q1 q2 q3", real=True)
    qd = sp.symbols("qd1 qd2 qd3", real=True)
    qdd = sp.symbols("qdd1 qdd2 qdd3", real=True)
    subs = {}
    for i in range(3):
        subs[qf[i].diff(t, 2)] = qdd[i]
    for i in range(3):
        subs[qf[i].diff(t)] = qd[i]
    for i in range(3):
        subs[qf[i]] = q[i]

    def plain(e):
        return sp.expand(e.subs(subs))

    EL = [sp.expand(e.subs(subs)) for e in EL]
    T_s = plain(T)
    Vg_s, Vs_s = plain(Vg), plain(Vs)
    H = sp.Matrix(3, 3, lambda i, j: sp.trigsimp(sp.diff(T_s, qd[i], qd[j])))
    grav = sp.Matrix([sp.diff(Vg_s, qi) for qi in q])  # dV_g/dq
    # Christoffel symbols of the first kind, c_kji = (dH_kj/dq_i + dH_ki/dq_j - dH_ij/dq_k) / 2
    C = sp.zeros(3, 3)
    for k in range(3):
        for j in range(3):
            C[k, j] = sp.expand(sum(
                (H[k, j].diff(q[i]) + H[k, i].diff(q[j]) - H[i, j].diff(q[k])) / 2 * qd[i]
                for i in range(3)))
    points_s = {k: (m, sp.Matrix([plain(c) for c in r])) for k, (m, r) in points.items()}
    vel_s = {k: (m, sp.Matrix([plain(c) for c in r.diff(t)])) for k, (m, r) in points.items()}
    px = sp.diff(T_s, qd[0])
    tip = points_s["bob"][1]
    return dict(pars=pars, fx=fx, q=q, qd=qd, qdd=qdd, EL=EL, T=T_s, Vg=Vg_s, Vs=Vs_s, H=H,
                grav=grav, C=C, points=points_s, vel=vel_s, px=px, tip=tip)


@lru_cache(maxsize=None)
def _compiled():
    d = _derive()
    args = (d["pars"], d["q"], d["qd"])
    lam = {
        "H": sp.lambdify((d["pars"], d["q"]), d["H"].tolist(), "numpy"),
        "C": sp.lambdify(args, d["C"].tolist(), "numpy"),
        "grav": sp.lambdify((d["pars"], d["q"]), d["grav"].tolist(), "numpy"),
        "T": sp.lambdify(args, d["T"], "numpy"),
        "Vg": sp.lambdify((d["pars"], d["q"]), d["Vg"], "numpy"),
        "Vs": sp.lambdify((d["pars"], d["q"]), d["Vs"], "numpy"),
        "px": sp.lambdify(args, d["px"], "numpy"),
        # the Euler-Lagrange left-hand sides minus Q, as functions of q'' (linear in it)
        "EL": sp.lambdify((d["pars"], d["q"], d["qd"], d["qdd"], d["fx"]), d["EL"], "numpy"),
        "points": {k: (sp.lambdify((d["pars"],), m, "numpy"),
                       sp.lambdify((d["pars"], d["q"]), r.tolist(), "numpy"))
                   for k, (m, r) in d["points"].items()},
        "vel": {k: sp.lambdify(args, v.tolist(), "numpy") for k, (_, v) in d["vel"].items()},
    }
    return lam


def _pvals(p):
    return tuple(float(getattr(p, n)) for n in PARAM_NAMES)


def _cols(a, n):
    a = np.asarray(a, dtype=float)
    assert a.shape[-1] == n, a.shape
    return tuple(a[..., i] for i in range(n))


def _mat(rows, shape):
    """Lambdified sympy Matrix output (nested lists with scalar or array entries) -> (..., r, c)."""
    arr = np.array([[np.broadcast_to(np.asarray(e, dtype=float), shape) for e in row] for row in rows])
    return np.moveaxis(arr, (0, 1), (-2, -1))


def mass_matrix(p, q):
    """H(q) = d^2T/dq'^2, (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    return _mat(_compiled()["H"](_pvals(p), _cols(q, 3)), q.shape[:-1])


def coriolis_matrix(p, q, qd):
    """C(q, q') from the Christoffel symbols of the reference H, (..., 3, 3)."""
    q, qd = np.broadcast_arrays(np.asarray(q, float), np.asarray(qd, float))
    return _mat(_compiled()["C"](_pvals(p), _cols(q, 3), _cols(qd, 3)), q.shape[:-1])


def gravity_force(p, q):
    """Generalised gravity force -dV_g/dq (the model's gravity_vector convention), (..., 3)."""
    q = np.asarray(q, dtype=float)
    rows = _compiled()["grav"](_pvals(p), _cols(q, 3))
    return -_mat(rows, q.shape[:-1])[..., 0]


def kinetic_energy(p, x):
    x = np.asarray(x, dtype=float)
    v = _compiled()["T"](_pvals(p), _cols(x[..., :3], 3), _cols(x[..., 3:], 3))
    return np.broadcast_to(v, x.shape[:-1]) * 1.0


def potential_energy(p, x):
    """Gravity (height 0 at the rail) plus springs, J."""
    x = np.asarray(x, dtype=float)
    c = _compiled()
    q = _cols(x[..., :3], 3)
    return np.broadcast_to(c["Vg"](_pvals(p), q) + c["Vs"](_pvals(p), q), x.shape[:-1]) * 1.0


def total_energy(p, x):
    return kinetic_energy(p, x) + potential_energy(p, x)


def horizontal_momentum(p, x):
    """dT/dq1' (= total horizontal linear momentum), kg m/s."""
    x = np.asarray(x, dtype=float)
    v = _compiled()["px"](_pvals(p), _cols(x[..., :3], 3), _cols(x[..., 3:], 3))
    return np.broadcast_to(v, x.shape[:-1]) * 1.0


def point_positions(p, q):
    """{name: (mass kg, position (..., 2) m)} for cart, arm1 (com), arm2 (com), bob."""
    q = np.asarray(q, dtype=float)
    out = {}
    for k, (mf, rf) in _compiled()["points"].items():
        r = _mat(rf(_pvals(p), _cols(q, 3)), q.shape[:-1])[..., 0]
        out[k] = (float(mf(_pvals(p))), r)
    return out


def forward_dynamics(p, q, qd, force=0.0):
    """q'' solving the Euler-Lagrange equations EL(q, q', q'', f) = 0 (linear in q''), one state.

    The equations are evaluated at q'' = 0 and at the unit vectors to get their coefficient matrix
    and offset, then solved with numpy: no use of H or C.
    """
    c = _compiled()
    pv = _pvals(p)
    q, qd = tuple(map(float, q)), tuple(map(float, qd))
    e0 = np.array(c["EL"](pv, q, qd, (0.0, 0.0, 0.0), float(force)), dtype=float)
    Mx = np.empty((3, 3))
    for j in range(3):
        u = [0.0, 0.0, 0.0]
        u[j] = 1.0
        Mx[:, j] = np.array(c["EL"](pv, q, qd, tuple(u), float(force)), dtype=float) - e0
    return np.linalg.solve(Mx, -e0)


def state_derivative(p, x, force=0.0):
    x = np.asarray(x, dtype=float)
    return np.concatenate([x[3:], forward_dynamics(p, x[:3], x[3:], force)])


def derivation_residuals():
    """EL - (H q'' + C q' + B q' + K q + dV_g/dq - [f, 0, 0]), symbolically simplified.

    Identically [0, 0, 0] when the Christoffel form reproduces the Euler-Lagrange equations.
    """
    d = _derive()
    (mC, mB, L1, L2, Gz, G, bC, bA, bB, kA, kB, m1, c1, I1, m2, c2, I2) = d["pars"]
    q, qd, qdd = d["q"], sp.Matrix(d["qd"]), sp.Matrix(d["qdd"])
    Kq = sp.Matrix([0, kA * q[1], kB * q[2]])
    assembled = d["H"] * qdd + d["C"] * qd + sp.diag(bC, bA, bB) * qd + Kq + d["grav"] \
        - sp.Matrix([d["fx"], 0, 0])
    return [sp.simplify(sp.expand(sp.expand_trig(d["EL"][i] - assembled[i]))) for i in range(3)]
