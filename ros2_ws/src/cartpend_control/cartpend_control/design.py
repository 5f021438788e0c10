r"""Design helpers shared by the controllers: LQR, discretisation, energy, PFL, ROA.

Everything here is computed from the plant library's own model
(``cartpend_sim.model``): its linearisation and the one body of its equations
(``cartpend_sim.model.equations``: mass matrix, applied forces, energy).  Plain
numpy/scipy (python-control for ``lqr`` / ``dlqr``); no rclpy.

Contents
--------
c2d_zoh                 exact zero-order-hold discretisation (matrix exponential)
lqr, dlqr               continuous / discrete LQR gains, Riccati solutions, closed-loop poles
bryson                  diagonal weight from maximum acceptable values (Bryson's rule)
pendulum_energy         energy of the two arms in the cart frame, J
upright_energy          its value at rest upright, J
collocated_force        cart force that produces a given cart acceleration (collocated PFL)
acceleration_bounds     cart accelerations reachable within +-force_limit at a state
arm_terms               scalar fast path of the three above for one state (the controllers' hot loop)
simulate_batch          batched fixed-step closed loop (ZOH control, RK4 physics)
estimate_roa_level      largest Lyapunov sublevel set x'Px < c whose sampled states converge
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import scipy.linalg

from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams

__all__ = [
    "c2d_zoh",
    "lqr",
    "dlqr",
    "bryson",
    "pendulum_energy",
    "upright_energy",
    "collocated_force",
    "acceleration_bounds",
    "arm_terms",
    "simulate_batch",
    "estimate_roa_level",
]


def c2d_zoh(A, B, dt: float):
    """Zero-order-hold discretisation of x' = A x + B u with period dt (s).

    Ad = e^{A dt}, Bd = int_0^dt e^{A s} ds B, from one matrix exponential of
    the block matrix [[A, B], [0, 0]] dt (Van Loan).  Batched: A (..., n, n)
    and B (..., n, m) give Ad (..., n, n) and Bd (..., n, m); a 1-D B is one
    input column.

    Returns
    -------
    Ad : ndarray (..., n, n), Bd : ndarray (..., n, m)
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(A.shape[0], 1)
    n, m = B.shape[-2], B.shape[-1]
    blk = np.zeros(A.shape[:-2] + (n + m, n + m))
    blk[..., :n, :n] = A * dt
    blk[..., :n, n:] = B * dt
    E = scipy.linalg.expm(blk)
    return E[..., :n, :n], E[..., :n, n:]


def check_lqr_weights(Q, R, n: int, m: int):
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    R = np.atleast_2d(np.asarray(R, dtype=float))
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"weights must be Q ({n}x{n}) and R ({m}x{m}), got {Q.shape} and {R.shape}")
    if np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) < -1e-12 * max(1.0, np.abs(Q).max()):
        raise ValueError("Q must be symmetric positive semidefinite")
    if np.min(np.linalg.eigvalsh(0.5 * (R + R.T))) <= 0.0:
        raise ValueError("R must be symmetric positive definite")
    return Q, R


def lqr(A, B, Q, R):
    """Continuous-time LQR: u = -K x minimising int x'Qx + u'Ru dt.

    Returns ``(K, S, E)``: gain (m, n), solution of the continuous algebraic
    Riccati equation A'S + SA - SBR^-1B'S + Q = 0, closed-loop eigenvalues.
    Solved with ``scipy.linalg.solve_continuous_are`` (what python-control's ``lqr`` calls without
    slycot); python-control itself is not imported here: its import (scipy.signal with it) took 3-4 s
    of the controller node's start-up, which a controller restarted mid-swing cannot spare.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    Q, R = check_lqr_weights(Q, R, *B.shape)
    S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ S)
    return K, S, np.linalg.eigvals(A - B @ K)


def dlqr(Ad, Bd, Q, R):
    """Discrete-time LQR: u_k = -K x_k minimising sum x'Qx + u'Ru.

    Returns ``(K, S, E)``: gain (m, n), solution of the discrete algebraic
    Riccati equation S = A'SA - A'SB (R + B'SB)^-1 B'SA + Q, closed-loop
    eigenvalues of Ad - Bd K (inside the unit circle).  Solved with
    ``scipy.linalg.solve_discrete_are`` (see :func:`lqr` on python-control).
    """
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float).reshape(Ad.shape[0], -1)
    Q, R = check_lqr_weights(Q, R, *Bd.shape)
    S = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    return K, S, np.linalg.eigvals(Ad - Bd @ K)


def bryson(max_values) -> np.ndarray:
    """Bryson's rule: diag(1 / max_i^2) for the largest acceptable value of each entry."""
    v = np.asarray(max_values, dtype=float)
    if np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"Bryson's rule needs finite maxima > 0, got {v}")
    return np.diag(1.0 / v**2)


# ---- energy and collocated partial feedback linearisation --------------------------------------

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


# ---- batched closed-loop simulation and region of attraction ------------------------------------

def simulate_batch(p: PlantParams, x0, policy: Callable[[np.ndarray, int], np.ndarray], *,
                   dt: float, steps: int, force_limit: float, substeps: int = 2,
                   half_rail: float | None = None):
    """Closed loop of many initial states at once: ZOH control, RK4 physics.

    Uses the compiled stepper of ``cartpend_sim.model.fast`` when numba is
    available (same equations and RK4 as ``integrate.stepper``), else numpy.

    Parameters
    ----------
    x0 : (N, 6)            initial states
    policy : callable      ``policy(x (N, 6), k) -> force (N,)`` N, called at t_k = k dt
    dt : float             control period, s
    steps : int            number of control periods
    force_limit : float    N, the requested force is clipped to +-force_limit
    substeps : int         RK4 steps per control period
    half_rail : float|None m; a state with |q1| > half_rail is marked as left the rail

    Returns
    -------
    x : (N, 6)          final states (frozen at their last finite value)
    left_rail : (N,)    bool, the cart passed |q1| > half_rail at some control instant
    diverged : (N,)     bool, the state became non-finite or |q'| exceeded 1e3
    """
    from cartpend_sim.integrate.stepper import rk4_step

    step = _batch_stepper(p)
    x = np.array(x0, dtype=float, copy=True)
    n = x.shape[0]
    left = np.zeros(n, dtype=bool)
    bad = np.zeros(n, dtype=bool)
    h = dt / substeps
    with np.errstate(all="ignore"):
        for k in range(steps):
            f = np.clip(policy(x, k), -force_limit, force_limit)
            xn = x
            for _ in range(substeps):
                xn = step(xn, f, h) if step is not None else rk4_step(p, xn, f, h)
            nonfinite = ~np.all(np.isfinite(xn), axis=-1) | (np.max(np.abs(xn[:, 3:]), axis=-1) > 1e3)
            bad |= nonfinite
            x = np.where(bad[:, None], x, xn)
            if half_rail is not None:
                left |= np.abs(x[:, 0]) > half_rail
    return x, left, bad


def _batch_stepper(p):
    """The compiled batch RK4 step of ``cartpend_sim.model.fast`` if numba is there, else None."""
    try:
        from cartpend_sim.model.fast import FastPlant
    except ImportError:
        return None
    fast = FastPlant(p)
    return lambda X, F, h: fast.step_batch(X, np.asarray(F, dtype=float), h)


def sample_ellipsoid(P, c: float, n: int, rng: np.random.Generator, *, surface: bool = False):
    """n points with x'Px <= c (uniform in volume), or on x'Px = c if ``surface``."""
    P = np.asarray(P, dtype=float)
    d = P.shape[0]
    L = np.linalg.cholesky(P)           # P = L L'
    u = rng.standard_normal((n, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.ones((n, 1)) if surface else rng.uniform(size=(n, 1)) ** (1.0 / d)
    y = u * r * math.sqrt(c)            # y'y <= c
    return scipy.linalg.solve_triangular(L.T, y.T, lower=False).T  # x = L'^-1 y


def estimate_roa_level(P, converged: Callable[[np.ndarray], np.ndarray], *, c_max: float,
                       n_samples: int = 200, iterations: int = 10, seed: int = 0,
                       success_fraction: float = 1.0) -> float:
    r"""Largest c such that sampled states with x'Px <= c converge (bisection on log c).

    Method: for a trial level c, draw ``n_samples`` deviations, half uniform in
    the ellipsoid x'Px <= c and half on its surface, run the nonlinear closed
    loop from each (``converged(dx (N, 6)) -> bool (N,)``) and accept c if at
    least ``success_fraction`` of them converge.  Bisection in log c between
    0 and ``c_max``; the seeded samples make the result deterministic.  This is
    a sampled (not certified) estimate of the region of attraction.

    Returns
    -------
    c : float  the accepted level (0.0 if even the smallest trial level failed)
    """
    rng = np.random.default_rng(seed)
    lo, hi = 0.0, float(c_max)
    c = hi
    if _accept(P, c, converged, n_samples, rng, success_fraction):
        return c
    lo_log, hi_log = math.log(c_max) - 12.0, math.log(c_max)
    for _ in range(iterations):
        mid = 0.5 * (lo_log + hi_log)
        if _accept(P, math.exp(mid), converged, n_samples, rng, success_fraction):
            lo_log, lo = mid, math.exp(mid)
        else:
            hi_log = mid
    return lo


def _accept(P, c, converged, n, rng, fraction) -> bool:
    inner = sample_ellipsoid(P, c, n - n // 2, rng)
    outer = sample_ellipsoid(P, c, n // 2, rng, surface=True)
    ok = converged(np.concatenate([inner, outer]))
    return float(np.mean(ok)) >= fraction
