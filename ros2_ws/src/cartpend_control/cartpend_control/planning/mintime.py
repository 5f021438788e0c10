r"""Minimum-time swing-up planner: free final time, force and rail limits, any upright end.

Problem (docs/swingup.md has the derivation and the measured figures)
--------------------------------------------------------------------
From a state x0 (any state within the rail: arms anywhere, moving) to upright at rest::

    min  T + effort_weight * int_0^T (u / force_limit)^2 dt
    s.t. x' = F(x, u)                          (the project model, CasADi symbols)
         |u(t)| <= force_fraction * force_limit
         |q1(t)| <= rail_length / 2 - rail_margin
         x(0) = x0,  x(T) = [c, q2f, q3f, 0, 0, 0]
         T in [min_time, max_time]

with the end angles any equivalent of upright: q2f = pi (mod 2 pi) and q3f = 0 (mod 2 pi),
i.e. q2 + q3 = pi (mod 2 pi) with arm 1 up -- the elbow may end a whole turn round (the arms
have no cables).  The cart's end position c is free within the usable rail, or fixed
(``cart_final``).  Each end equivalent (``ends``) is a separate local problem; each is
started from several initial guesses (a straight line, a counter-swing of either sign), and
the converged solution of least T is kept.

Transcription: Hermite-Simpson collocation in compressed form on N equal intervals of
h = T / N, as :func:`cartpend_control.planning.collocation.solve_swingup` (knot and midpoint forces, the
cubic Hermite state and quadratic force interpolants of :class:`SwingupSolution`), T a
decision variable.  The NLP is built once per plant and N (:class:`MinTimePlanner`) with
everything that changes between solves (start, end, bounds) in the variable and constraint
bounds, so that a re-plan costs only the IPOPT iterations.

The small effort term (default weight 1e-3) regularises the bang-bang optimum (singular
arcs, non-unique forces where the bound does not bind); it lengthens T by less than the
weight times T.  A converged solution is checked with the numpy model (Hermite-Simpson
defects <= 1e-6).  No rclpy.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from cartpend_sim.integrate.stepper import rk4
from cartpend_sim.model import dynamics as dyn
from cartpend_sim.model.angles import TWO_PI
from cartpend_sim.model.fast import FastPlant
from cartpend_sim.model.params import PlantParams

from ..numerics.casadi_model import casadi_model
from .plan import SwingupSolution, TrajectoryOptimizationError, hermite_simpson_defects

__all__ = ["MinTimePlanner", "PlanReport", "upright_ends", "solve_min_time"]


def upright_ends(x0, *, elbow_turns: bool = True, both_shoulder_ways: bool = True
                 ) -> list[tuple[float, float]]:
    """End angles (q2f, q3f) equivalent to upright, near the start x0.

    q2f: the odd multiples of pi just above and just below x0's q2 (one rotation direction
    each; only the nearer if ``both_shoulder_ways`` is false).  q3f: the multiple of 2 pi
    nearest x0's q3, and with ``elbow_turns`` also one turn more and one less.
    Sorted by the angular distance |q2f - q2| + |q3f - q3| (the nearest first).
    """
    q2, q3 = float(x0[1]), float(x0[2])
    k = math.floor((q2 - math.pi) / TWO_PI)
    below, above = math.pi + TWO_PI * k, math.pi + TWO_PI * (k + 1)
    q2s = [below, above] if both_shoulder_ways else \
        [below if q2 - below <= above - q2 else above]
    m = round(q3 / TWO_PI)
    q3s = [TWO_PI * m] + ([TWO_PI * (m - 1), TWO_PI * (m + 1)] if elbow_turns else [])
    ends = [(a, b) for a in q2s for b in q3s]
    return sorted(ends, key=lambda e: abs(e[0] - q2) + abs(e[1] - q3))


@dataclass
class PlanReport:
    """What a planner call did (also kept in ``SwingupSolution.settings['report']``).

    Attributes
    ----------
    duration : float              T of the kept plan, s
    end : (q2f, q3f)              its end angles, rad
    force_bound, rail_bound       N and m actually imposed (force_fraction * force_limit,
                                  rail_length / 2 - rail_margin; None: no rail)
    force_margin, rail_margin     N and m of headroom left to the feedback
    peak_force, peak_cart         max |u| (N) and max |q1| (m) of the plan (knots and midpoints)
    solve_time : float            wall time of all the solves, s
    tried : list of str           each (end, guess): IPOPT status, iterations, T
    """

    duration: float
    end: tuple[float, float]
    force_bound: float
    rail_bound: float | None
    force_margin: float
    rail_margin: float | None
    peak_force: float
    peak_cart: float
    solve_time: float
    tried: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"duration": self.duration, "end": list(self.end), "force_bound": self.force_bound,
                "rail_bound": self.rail_bound, "force_margin": self.force_margin,
                "rail_margin": self.rail_margin, "peak_force": self.peak_force,
                "peak_cart": self.peak_cart, "solve_time": self.solve_time, "tried": list(self.tried)}


class MinTimePlanner:
    """A compiled minimum-time swing-up NLP for one plant and mesh (module doc).

    Parameters
    ----------
    plant : PlantParams
    force_limit : float        N, actuator limit (forces are scaled by it)
    intervals : int            N, collocation intervals (>= 8)
    effort_weight : float      s, weight of int (u / force_limit)^2 dt in the objective (>= 0)
    max_iter : int             IPOPT iteration limit per solve
    tol : float                IPOPT tolerance

    Thread safety: one planner must not be used from two threads at once (CasADi functions
    keep work memory); build one per worker.
    """

    def __init__(self, plant: PlantParams, *, force_limit: float, intervals: int = 60,
                 effort_weight: float = 1e-3, max_iter: int = 300, tol: float = 1e-8):
        import casadi as ca

        if not (isinstance(force_limit, (int, float)) and math.isfinite(force_limit)
                and force_limit > 0):
            raise ValueError(f"force_limit must be a finite number > 0 N, got {force_limit!r}")
        if int(intervals) != intervals or intervals < 8:
            raise ValueError(f"intervals must be an integer >= 8, got {intervals!r}")
        if not (math.isfinite(effort_weight) and effort_weight >= 0):
            raise ValueError(f"effort_weight must be a finite number >= 0 s, got {effort_weight!r}")
        self.plant = plant
        self.force_limit = float(force_limit)
        self.N = N = int(intervals)
        self.effort_weight = float(effort_weight)
        f = casadi_model(plant)["state_derivative"]
        X = ca.SX.sym("X", 6, N + 1)
        V = ca.SX.sym("V", 1, N + 1)
        Vm = ca.SX.sym("Vm", 1, N)
        T = ca.SX.sym("T")
        h = T / N
        F = self.force_limit
        fk = f.map(N + 1)(X, F * V)
        Xm = 0.5 * (X[:, :-1] + X[:, 1:]) + h / 8.0 * (fk[:, :-1] - fk[:, 1:])
        fm = f.map(N)(Xm, F * Vm)
        defects = X[:, 1:] - X[:, :-1] - h / 6.0 * (fk[:, :-1] + 4.0 * fm + fk[:, 1:])
        effort = ca.sum2(h / 6.0 * (V[:, :-1] ** 2 + 4.0 * Vm ** 2 + V[:, 1:] ** 2))
        J = T + self.effort_weight * effort
        w = ca.vertcat(ca.vec(X), ca.vec(V), ca.vec(Vm), T)
        g = ca.vertcat(ca.vec(defects), ca.vec(Xm[0, :]))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": int(max_iter), "ipopt.tol": float(tol)}
        self._nlp = {"x": w, "f": J, "g": g}
        self._opts = opts
        self._solver = ca.nlpsol("mintime_swingup", "ipopt", self._nlp, opts)
        self._solvers = {int(max_iter): self._solver}
        self._nx = 6 * (N + 1)
        self._nw = int(w.shape[0])

    def _solver_with(self, max_iter: int):
        """The same NLP with another IPOPT iteration limit (built once per limit)."""
        import casadi as ca
        if max_iter not in self._solvers:
            self._solvers[max_iter] = ca.nlpsol("mintime_swingup", "ipopt", self._nlp,
                                                {**self._opts, "ipopt.max_iter": max_iter})
        return self._solvers[max_iter]

    # ------------------------------------------------------------------------------------------
    def guesses(self, x0, xf, T: float, which: Sequence[str]) -> list[tuple[str, np.ndarray]]:
        """Initial guesses (name, X (6, N + 1)), zero force.

        "straight": the straight line x0 -> xf with constant rates; "swing-": the same with q2
        first swung back, q2 += -sin(pi s) sin(2 pi s)-shaped counter-swing (a pump); "swing+":
        the counter-swing of the other sign.
        """
        N = self.N
        s = np.linspace(0.0, 1.0, N + 1)
        h = T / N
        out = []
        for name in which:
            amp = {"straight": 0.0, "swing-": -1.0, "swing+": 1.0}[name]
            X = x0[:, None] + (xf - x0)[:, None] * s[None, :]
            X[1] += amp * np.sin(2.0 * np.pi * s)
            X[3:] = np.gradient(X[:3], h, axis=1)
            X[3:, 0], X[3:, -1] = x0[3:], xf[3:]
            out.append((name, X))
        return out

    def rollout_guesses(self, x0, ends, *, vmax: float, rail_half: float, samples: int = 256,
                        per_end: int = 1, time_range=(0.5, 2.0), seed: int = 0):
        """Dynamically consistent guesses from simulated bang-bang forces, per end.

        ``samples`` force sequences at +-vmax force_limit with 2 to 6 switches at random times
        (seeded: deterministic) and random durations in ``time_range`` are integrated on the
        mesh (RK4, 4 steps per interval, batched) from x0; for each end the ``per_end`` runs
        ending nearest it (rates and the unwrapped end angles, a rail excess penalised) are
        returned as (name, X (6, N + 1), V (2 N + 1,), T) per end, a dict keyed by the end.
        """
        N = self.N
        rng = np.random.default_rng(seed)
        M = int(samples)
        T = rng.uniform(time_range[0], time_range[1], M)
        n_sw = rng.integers(2, 7, M)
        sw = np.sort(rng.uniform(0.0, 1.0, (M, 6)), axis=1)
        sign0 = np.where(rng.uniform(size=M) < 0.5, -1.0, 1.0)
        s_knot = np.linspace(0.0, 1.0, N + 1)
        s_mid = s_knot[:-1] + 0.5 / N

        def level(s):                 # (M, len(s)) force level at fraction s of each run
            cnt = np.sum((sw[:, None, :] < s[None, :, None]) &
                         (np.arange(6)[None, None, :] < n_sw[:, None, None]), axis=2)
            return sign0[:, None] * np.where(cnt % 2 == 0, 1.0, -1.0) * vmax

        Vk, Vm = level(s_knot), level(s_mid)
        X = np.empty((M, N + 1, 6))
        X[:, 0] = x0
        sub = 4
        s_sub = (np.arange(N * sub) + 0.5) / (N * sub)
        U = self.force_limit * level(s_sub)           # (M, N sub), the force of each substep
        xs = np.ascontiguousarray(np.repeat(x0[None, :], M, axis=0))
        hs = T / (N * sub)
        step = _batch_stepper(self.plant)
        with np.errstate(all="ignore"):
            for k in range(N):
                for j in range(sub):
                    xs = step(xs, U[:, k * sub + j], hs)
                X[:, k + 1] = xs
        bad = ~np.all(np.isfinite(X.reshape(M, -1)), axis=1)
        excess = np.maximum(np.max(np.abs(X[:, :, 0]), axis=1) - rail_half, 0.0) \
            if math.isfinite(rail_half) else np.zeros(M)
        out = {}
        for end in ends:
            xe = X[:, -1]
            d = (np.abs(xe[:, 1] - end[0]) + np.abs(xe[:, 2] - end[1])
                 + 0.2 * np.sum(np.abs(xe[:, 3:]), axis=1) + 10.0 * excess)
            d[bad] = np.inf
            picks = []
            for i in np.argsort(d)[:per_end]:
                if np.isfinite(d[i]):
                    picks.append((f"rollout({d[i]:.2f})", X[i].T.copy(),
                                  np.r_[Vk[i], Vm[i]], float(T[i])))
            out[tuple(end)] = picks
        return out

    def solve(self, x0, *, rail_length: float | None, force_fraction: float = 1.0,
              rail_margin: float = 0.0, cart_final: float | None = None,
              ends: Iterable[tuple[float, float]] | None = None,
              guesses: Sequence[str] = ("straight", "swing-", "swing+"),
              time_guess: float = 1.0, min_time: float = 0.05, max_time: float = 5.0,
              initial_guess: SwingupSolution | None = None,
              rollouts: int = 0, rollout_samples: int = 256, seed: int = 0,
              cart_final_bound: float | None = None, extra_starts: Sequence = (), max_iter: int | None = None,
              stop_after_first: bool = False) -> SwingupSolution:
        """The minimum-time swing-up from x0 (module doc); see :func:`solve_min_time`."""
        N, nx = self.N, self._nx
        x0 = np.asarray(x0, dtype=float).reshape(6)
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite, got {x0}")
        if not 0.0 < force_fraction <= 1.0:
            raise ValueError(f"force_fraction must be in (0, 1], got {force_fraction!r}")
        if not 0.0 < min_time < max_time:
            raise ValueError(f"need 0 < min_time < max_time, got {min_time!r}, {max_time!r}")
        rail_half = math.inf
        if rail_length is not None:
            rail_half = 0.5 * float(rail_length) - float(rail_margin)
            if not rail_half > 0:
                raise ValueError(f"rail_margin ({rail_margin:g} m) must be < rail_length / 2 "
                                 f"({0.5 * rail_length:g} m)")
            if abs(x0[0]) > rail_half:
                raise ValueError(f"x0 cart position {x0[0]:g} m is outside the usable rail "
                                 f"+-{rail_half:g} m (rail_length / 2 - rail_margin)")
        if cart_final is not None and abs(cart_final) > rail_half:
            raise ValueError(f"cart_final {cart_final:g} m is outside the usable rail +-{rail_half:g} m")
        ends = list(ends) if ends is not None else upright_ends(x0)
        vmax = float(force_fraction)
        solver = self._solver if max_iter is None else self._solver_with(int(max_iter))
        rolled = self.rollout_guesses(x0, ends, vmax=vmax, rail_half=rail_half,
                                      samples=rollout_samples, per_end=rollouts, seed=seed,
                                      time_range=(0.5 * time_guess, 2.0 * time_guess)) \
            if rollouts > 0 else {}

        lbx = np.full(self._nw, -np.inf)
        ubx = np.full(self._nw, np.inf)
        lbx[nx:nx + 2 * N + 1], ubx[nx:nx + 2 * N + 1] = -vmax, vmax
        lbx[-1], ubx[-1] = min_time, max_time
        lbg = np.r_[np.zeros(6 * N), np.full(N, -rail_half)]
        ubg = np.r_[np.zeros(6 * N), np.full(N, rail_half)]
        best = None
        tried = []
        started = time.perf_counter()
        for q2f, q3f in ends:
            xf = np.array([0.0 if cart_final is None else cart_final, q2f, q3f, 0.0, 0.0, 0.0])
            Xl = np.full((6, N + 1), -np.inf)
            Xu = np.full((6, N + 1), np.inf)
            Xl[0], Xu[0] = -rail_half, rail_half
            Xl[:, 0] = Xu[:, 0] = x0
            Xl[1:, -1] = Xu[1:, -1] = xf[1:]
            if cart_final is not None:
                Xl[0, -1] = Xu[0, -1] = cart_final
            elif cart_final_bound is not None:
                Xl[0, -1], Xu[0, -1] = -cart_final_bound, cart_final_bound
            lbx[:nx], ubx[:nx] = Xl.ravel(order="F"), Xu.ravel(order="F")
            starts = []
            if initial_guess is not None:
                tt = np.linspace(0.0, initial_guess.duration, N + 1)
                tm = tt[:-1] + 0.5 * (tt[1] - tt[0])
                ug = np.clip(np.r_[initial_guess.force(tt), initial_guess.force(tm)]
                             / self.force_limit, -vmax, vmax)
                Xg = initial_guess.state(tt).T.copy()
                Xg[:, 0] = x0
                starts.append(("initial_guess", Xg, ug, initial_guess.duration))
            starts += [(name, Xg, np.zeros(2 * N + 1), time_guess)
                       for name, Xg in self.guesses(x0, xf, time_guess, guesses)]
            starts += rolled.get((q2f, q3f), [])
            starts += [st[1:] for st in extra_starts if tuple(st[0]) == (q2f, q3f)]
            for name, Xg, Vg, Tg in starts:
                w0 = np.r_[Xg.ravel(order="F"), Vg, Tg]
                w0[nx:nx + 2 * N + 1] = np.clip(w0[nx:nx + 2 * N + 1], -vmax, vmax)
                sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
                stats = solver.stats()
                status = str(stats.get("return_status", "unknown"))
                it = int(stats.get("iter_count", -1))
                wo = np.asarray(sol["x"], dtype=float).ravel()
                tried.append(f"end ({q2f:+.3f}, {q3f:+.3f}) {name}: {status}, {it} it, "
                             f"T = {wo[-1]:.4f} s")
                if status == "Solve_Succeeded" and (best is None or wo[-1] < best[0][-1]):
                    best = (wo, status, it, float(sol["f"]), (q2f, q3f))
            if stop_after_first and best is not None:
                break
        solve_time = time.perf_counter() - started
        problem = (f"minimum-time swing-up on {N} intervals from x0 = {np.round(x0, 4).tolist()}, "
                   f"|u| <= {vmax * self.force_limit:g} N, |q1| <= {rail_half:g} m, "
                   f"T in [{min_time:g}, {max_time:g}] s")
        if best is None:
            raise TrajectoryOptimizationError(
                f"planning failed: IPOPT did not converge for any end and initial guess "
                f"({'; '.join(tried)}) for the {problem}", "no_convergence")
        wo, status, it, cost, end = best
        T = float(wo[-1])
        xk = wo[:nx].reshape(6, N + 1, order="F").T.copy()
        uk = self.force_limit * wo[nx:nx + N + 1]
        um = self.force_limit * wo[nx + N + 1:nx + 2 * N + 1]
        tk = np.linspace(0.0, T, N + 1)
        d = float(np.max(np.abs(hermite_simpson_defects(self.plant, tk, xk, uk, um))))
        if not d <= 1e-6:
            raise TrajectoryOptimizationError(
                f"planning failed: the collocation defects recomputed with the numpy model reach "
                f"{d:.3g} (allowed 1e-6) ({problem})", "defect_check")
        sol = SwingupSolution(t=tk, x=xk, u=uk, u_mid=um,
                              xdot=dyn.state_derivative(self.plant, xk, uk), duration=T,
                              objective="min_time", cost=cost, status=status, iterations=it,
                              solve_time=solve_time)
        xm = sol.x_mid
        report = PlanReport(
            duration=T, end=end, force_bound=vmax * self.force_limit,
            rail_bound=rail_half if math.isfinite(rail_half) else None,
            force_margin=(1.0 - vmax) * self.force_limit,
            rail_margin=float(rail_margin) if math.isfinite(rail_half) else None,
            peak_force=float(max(np.max(np.abs(uk)), np.max(np.abs(um)))),
            peak_cart=float(max(np.max(np.abs(xk[:, 0])), np.max(np.abs(xm[:, 0])))),
            solve_time=solve_time, tried=tried)
        sol.settings = {"force_bound": report.force_bound, "rail_bound": report.rail_bound,
                        "intervals": N, "horizon": T, "x0": x0.tolist(),
                        "x_final": xk[-1].tolist(), "report": report.as_dict()}
        return sol


def _batch_stepper(plant):
    """step(X (M, 6), u (M,), h (M,)) -> X after one RK4 step of each row (its own step h), on the
    compiled right-hand side."""
    rhs = FastPlant(plant).rhs_batch

    def step(X, u, h):
        return rk4(rhs, X, u, h[:, None])
    return step


def solve_min_time(plant: PlantParams, *, force_limit: float, rail_length: float | None,
                   x0=None, force_fraction: float = 1.0, rail_margin: float = 0.0,
                   cart_final: float | None = None, elbow_turns: bool = True,
                   intervals: int = 60, effort_weight: float = 1e-3,
                   guesses: Sequence[str] = ("straight", "swing-", "swing+"),
                   time_guess: float = 1.0, max_time: float = 5.0,
                   ends: Iterable[tuple[float, float]] | None = None, rollouts: int = 4,
                   rollout_samples: int = 1024, seed: int = 1) -> SwingupSolution:
    """Minimum-time swing-up from x0 (default hanging at rest) to any upright equivalent.

    Parameters
    ----------
    plant : PlantParams
    force_limit : float        actuator limit, N
    rail_length : float|None   total rail travel, m, centred on 0 (None: no rail)
    x0 : (6,)                  start state (default hanging at rest)
    force_fraction : float     the plan uses at most this fraction of force_limit (headroom)
    rail_margin : float        m kept free at each end of the rail
    cart_final : float|None    the cart's end position, m (None: free within the usable rail)
    elbow_turns : bool         allow ends with the elbow a whole turn round (q3 = +-2 pi)
    intervals : int            N, collocation intervals
    effort_weight : float      s, the regularising effort weight (0: pure minimum time)
    guesses : names            initial guesses per end ("straight", "swing-", "swing+")
    time_guess, max_time : s   the guesses' duration and the upper bound on T
    ends : [(q2f, q3f)]        end angles to try (default :func:`upright_ends`)
    rollouts : int             bang-bang rollout guesses per end (0: only ``guesses``); the
                               straight-line and counter-swing guesses alone miss the fastest
                               (elbow-turn) swing-up from rest: 1.013 s instead of 0.679 s on lab
    rollout_samples, seed      rollouts integrated per end, and their seed (deterministic)

    Returns
    -------
    SwingupSolution (objective "min_time"); ``settings["report"]`` is a :class:`PlanReport`
    as a dict: T, the end, the bounds and margins used, peaks, solve time, every try.

    Raises
    ------
    TrajectoryOptimizationError   no try converged (the message lists them), or the defect check
    ValueError                    invalid arguments
    """
    x0 = np.zeros(6) if x0 is None else np.asarray(x0, dtype=float)
    planner = MinTimePlanner(plant, force_limit=force_limit, intervals=intervals,
                             effort_weight=effort_weight)
    if ends is None:
        ends = upright_ends(x0, elbow_turns=elbow_turns)
    return planner.solve(x0, rail_length=rail_length, force_fraction=force_fraction,
                         rail_margin=rail_margin, cart_final=cart_final, ends=ends,
                         guesses=guesses, time_guess=time_guess, max_time=max_time,
                         rollouts=rollouts, rollout_samples=rollout_samples, seed=seed)
