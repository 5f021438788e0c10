r"""Linear design: zero-order-hold discretisation, continuous and discrete LQR, Bryson's rule.

Everything from the plant library's own model (:mod:`cartpend_sim.model.linearize`, the analytic
Jacobians).  scipy's Riccati solvers (what python-control's ``lqr``/``dlqr`` call without slycot);
python-control itself is not imported here: its import (scipy.signal with it) took 3-4 s of the
controller node's start-up, which a controller restarted mid-swing cannot spare.  The tests check
these against python-control.  No rclpy.
"""
from __future__ import annotations

import numpy as np

from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import PlantParams

__all__ = ["c2d_zoh", "check_lqr_weights", "lqr", "dlqr", "bryson", "upright_dlqr"]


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
    import scipy.linalg      # here: its import is 0.5-1 s of a node's start-up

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
    Solved with ``scipy.linalg.solve_continuous_are`` (module doc).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    Q, R = check_lqr_weights(Q, R, *B.shape)
    import scipy.linalg

    S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ S)
    return K, S, np.linalg.eigvals(A - B @ K)


def dlqr(Ad, Bd, Q, R):
    """Discrete-time LQR: u_k = -K x_k minimising sum x'Qx + u'Ru.

    Returns ``(K, S, E)``: gain (m, n), solution of the discrete algebraic
    Riccati equation S = A'SA - A'SB (R + B'SB)^-1 B'SA + Q, closed-loop
    eigenvalues of Ad - Bd K (inside the unit circle).  Solved with
    ``scipy.linalg.solve_discrete_are``.
    """
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float).reshape(Ad.shape[0], -1)
    Q, R = check_lqr_weights(Q, R, *Bd.shape)
    import scipy.linalg

    S = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    return K, S, np.linalg.eigvals(Ad - Bd @ K)


def bryson(max_values) -> np.ndarray:
    """Bryson's rule: diag(1 / max_i^2) for the largest acceptable value of each entry."""
    v = np.asarray(max_values, dtype=float)
    if np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"Bryson's rule needs finite maxima > 0, got {v}")
    return np.diag(1.0 / v**2)


def upright_dlqr(plant: PlantParams, dt: float, Q, R, cart_x: float = 0.0):
    """Discrete LQR about upright at rest (q = [cart_x, pi, 0]) at period dt (s).

    Returns ``(K, P, E)`` as :func:`dlqr`, for the ZOH discretisation of the
    analytic linearisation at upright.
    """
    x_up = np.array([cart_x, np.pi, 0.0, 0.0, 0.0, 0.0])
    A, B = linearize(plant, x_up, 0.0)
    Ad, Bd = c2d_zoh(A, B, dt)
    return dlqr(Ad, Bd, Q, R)
