r"""Time-varying discrete LQR along a nominal trajectory, and the upright LQR it ends in.

The plant x' = F(x, u) is linearised along a nominal (x*(t), u*(t)) with the
model's own analytic Jacobians (``cartpend_sim.model.linearize.linearize``),
and each control period [t_k, t_k + dt] is discretised by a zero-order hold
(the controller's force is held over the period)::

    A_k, B_k = linearize(x*(t_k + dt/2), u*_k)          (midpoint of the period)
    [[Ad_k, Bd_k], [0, I]] = expm([[A_k, B_k], [0, 0]] dt)   (Van Loan)

so that the deviation e_k = x_k - x*(t_k) obeys e_{k+1} ~ Ad_k e_k + Bd_k (u_k - u*_k).
The finite-horizon cost sum_k e_k'Q e_k + du_k'R du_k + e_n'P_n e_n is
minimised by du_k = -K_k e_k with the backward Riccati recursion
(e.g. Anderson & Moore, *Optimal Control: Linear Quadratic Methods*, ch. 2)::

    K_k = (R + Bd_k' P_{k+1} Bd_k)^-1 Bd_k' P_{k+1} Ad_k
    P_k = Q + Ad_k' P_{k+1} (Ad_k - Bd_k K_k)

started from P_n = the infinite-horizon discrete LQR solution about the
final (upright) equilibrium, so that the tracking gains blend into the
balancing gain at the end of the nominal.  No rclpy; plain numpy/scipy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from cartpend_sim.model.linearize import linearize
from cartpend_sim.model.params import PlantParams

from .lti import c2d_zoh, check_lqr_weights, upright_dlqr

__all__ = ["tvlqr", "TVLQRPlan", "design_tvlqr"]


def tvlqr(Ad, Bd, Q, R, P_final):
    """Finite-horizon time-varying discrete LQR by the backward Riccati recursion.

    Parameters
    ----------
    Ad : (n_steps, n, n), Bd : (n_steps, n, m)   discrete model of each step
    Q : (n, n), R : (m, m)                       stage weights
    P_final : (n, n)                             terminal cost

    Returns
    -------
    K : (n_steps, m, n) gains (du_k = -K_k e_k);  P : (n_steps + 1, n, n) cost-to-go
    """
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float)
    n_steps, n, m = Bd.shape
    Q, R = check_lqr_weights(Q, R, n, m)
    K = np.empty((n_steps, m, n))
    P = np.empty((n_steps + 1, n, n))
    P[-1] = P_final
    for k in range(n_steps - 1, -1, -1):
        A, B, Pn = Ad[k], Bd[k], P[k + 1]
        PB = Pn @ B
        K[k] = np.linalg.solve(R + B.T @ PB, PB.T @ A)
        Pk = Q + A.T @ Pn @ (A - B @ K[k])
        P[k] = 0.5 * (Pk + Pk.T)
    return K, P


@dataclass(frozen=True)
class TVLQRPlan:
    """A nominal sampled at the control period, with its tracking gains.

    Attributes
    ----------
    dt : float                  control period, s
    t : (n_steps + 1,)          t_k = k dt, s (time since the start of the nominal)
    x : (n_steps + 1, 6)        nominal state at t_k; the last entry is the final equilibrium
    u : (n_steps,)              feed-forward force over [t_k, t_k + dt), N (the average of u*)
    K : (n_steps, 1, 6)         TVLQR gains
    P : (n_steps + 1, 6, 6)     cost-to-go matrices (P[-1] = the upright dlqr P)
    K_final : (1, 6)            the upright dlqr gain used after the nominal
    """

    dt: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    K: np.ndarray
    P: np.ndarray
    K_final: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def duration(self) -> float:
        """n_steps dt, s."""
        return self.n_steps * self.dt


def design_tvlqr(plant: PlantParams, state: Callable, force: Callable, duration: float, dt: float,
                 Q, R, x_final=None) -> TVLQRPlan:
    """Sample a continuous nominal at the control period and design its TVLQR.

    Parameters
    ----------
    plant : PlantParams           model for the linearisation
    state : callable t -> (..., 6)   nominal state x*(t), t in [0, duration] (vectorised)
    force : callable t -> (...)      nominal force u*(t), N (vectorised)
    duration : float              length of the nominal, s
    dt : float                    control period, s
    Q : (6, 6), R : (1, 1)        weights (also those of the final upright dlqr)
    x_final : (6,) or None        final equilibrium (default: state(duration))

    Returns
    -------
    TVLQRPlan; n_steps = ceil(duration / dt) (to 1e-9), steps past the end of
    the nominal hold it at x_final with zero feed-forward.
    """
    n_steps = int(np.ceil(duration / dt - 1e-9))
    t = np.arange(n_steps + 1) * dt
    x_final = np.asarray(state(duration) if x_final is None else x_final, dtype=float)

    def clamp_state(tt):
        tt = np.asarray(tt, dtype=float)
        xs = np.asarray(state(np.minimum(tt, duration)), dtype=float)
        return np.where((tt > duration)[..., None], x_final, xs)

    def clamp_force(tt):
        tt = np.asarray(tt, dtype=float)
        return np.where(tt > duration, 0.0, np.asarray(force(np.minimum(tt, duration)), dtype=float))

    x = clamp_state(t)
    # Average of u* over each period (5-point Gauss-Legendre): the best ZOH
    # approximation of a smooth u*(t) in the mean.
    nodes, wts = np.polynomial.legendre.leggauss(5)
    tq = t[:-1, None] + 0.5 * dt * (1.0 + nodes[None, :])
    u = 0.5 * np.sum(wts[None, :] * clamp_force(tq), axis=1)
    tm = t[:-1] + 0.5 * dt
    A, B = linearize(plant, clamp_state(tm), u)
    Ad, Bd = c2d_zoh(A, B, dt)
    K_final, P_final, _ = upright_dlqr(plant, dt, Q, R, cart_x=float(x_final[0]))
    K, P = tvlqr(Ad, Bd, Q, R, P_final)
    return TVLQRPlan(dt=float(dt), t=t, x=x, u=u, K=K, P=P, K_final=K_final)
