r"""Batched closed-loop simulation and a sampled region-of-attraction estimate.

:func:`simulate_batch` runs many initial states through a sampled (zero-order-hold) control law on
the compiled RK4 of :mod:`cartpend_sim.model.fast`; :func:`estimate_roa_level` bisects the largest
Lyapunov sublevel set whose sampled states converge (a sampled, not certified, estimate).  No rclpy.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from cartpend_sim.model.fast import FastPlant
from cartpend_sim.model.params import PlantParams

__all__ = ["simulate_batch", "sample_ellipsoid", "estimate_roa_level"]


def simulate_batch(p: PlantParams, x0, policy: Callable[[np.ndarray, int], np.ndarray], *,
                   dt: float, steps: int, force_limit: float, substeps: int = 2,
                   half_rail: float | None = None):
    """Closed loop of many initial states at once: ZOH control, RK4 physics.

    Uses the compiled stepper of ``cartpend_sim.model.fast`` (same equations and RK4 as
    ``integrate.stepper``).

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
    fast = FastPlant(p)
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
                xn = fast.step_batch(xn, f, h)
            nonfinite = ~np.all(np.isfinite(xn), axis=-1) | (np.max(np.abs(xn[:, 3:]), axis=-1) > 1e3)
            bad |= nonfinite
            x = np.where(bad[:, None], x, xn)
            if half_rail is not None:
                left |= np.abs(x[:, 0]) > half_rail
    return x, left, bad


def sample_ellipsoid(P, c: float, n: int, rng: np.random.Generator, *, surface: bool = False):
    """n points with x'Px <= c (uniform in volume), or on x'Px = c if ``surface``."""
    P = np.asarray(P, dtype=float)
    d = P.shape[0]
    L = np.linalg.cholesky(P)           # P = L L'
    u = rng.standard_normal((n, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.ones((n, 1)) if surface else rng.uniform(size=(n, 1)) ** (1.0 / d)
    y = u * r * math.sqrt(c)            # y'y <= c
    import scipy.linalg      # here: its import is 0.5-1 s of a node's start-up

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
