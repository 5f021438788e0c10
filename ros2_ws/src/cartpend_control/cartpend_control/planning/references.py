r"""The plans the swing-up controllers start from, cached on disk, and the re-planner.

* :func:`trajopt_reference`: ``trajopt_swingup``'s plan, the least-effort (or fixed-horizon
  least-time) collocation swing-up from hanging at rest (:func:`~.collocation.solve_swingup`),
  tracked by its TVLQR.  Also the reference of ``nmpc`` and ``nmpc_rti`` (``reference: trajopt``).
* :class:`Replanner`: ``replan_swingup``'s planning, minimum-time swing-ups under its headroom
  (:class:`~.mintime.MinTimePlanner`): from hanging at rest (searched over every upright end and
  several guesses, cached: :meth:`Replanner.rest_reference`, also the MPCs' ``reference: mintime``)
  and from any state (:meth:`Replanner.plan_from`, what the planner worker runs).

Both take the controller's resolved settings (a mapping of its parameter names without the prefix,
as :func:`cartpend_control.base.parse_params` returns them), so that the registry composes a
controller from its plan without any controller building another.  Cache keys: a SHA-256 of the
plant, force limit, rail, control period and every setting that shapes the solution
(:mod:`cartpend_control.numerics.cache`); the TVLQR is recomputed on load.  No rclpy.
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping

import numpy as np

from cartpend_sim.model.params import PlantParams

from ..design.tvlqr import TVLQRPlan, design_tvlqr
from ..numerics.cache import cache_dir, cache_key, load_arrays, save_arrays, source_digest
from .collocation import solve_swingup
from .mintime import MinTimePlanner, upright_ends
from .plan import Reference, SwingupSolution, TrajectoryOptimizationError

__all__ = ["TRAJOPT_CODE", "REPLAN_CODE", "TRAJOPT_SOLVE_SETTINGS", "REST_PLAN_SETTINGS",
           "trajopt_reference", "Replanner", "load_solution", "store_solution"]

#: the modules whose code shapes a solved plan (the model's equations, the CasADi model, the plan's
#: data and the solvers): their source is part of the cache keys, so an edit of any re-solves
_PLAN_SOURCES = ("cartpend_sim.model.equations", "cartpend_sim.model.params", "cartpend_sim.integrate.stepper",
                 "cartpend_control.numerics.casadi_model", "cartpend_control.planning.plan")
#: trajopt_swingup's part of its cache key: a version (bump it when the formulation changes in a way
#: the sources do not show, a solver's version say) and the digest of the code that solves it
TRAJOPT_CODE = "trajopt_swingup/1 " + source_digest(*_PLAN_SOURCES, "cartpend_control.planning.collocation")
#: the same for replan_swingup's rest plan
REPLAN_CODE = "replan_swingup/2 " + source_digest(*_PLAN_SOURCES, "cartpend_control.planning.mintime",
                                                  "cartpend_control.planning.references")
#: the trajopt_swingup settings its solved trajectory depends on (the cache key); the others
#: (weights, fault threshold, recovery) only change the TVLQR or the controller
TRAJOPT_SOLVE_SETTINGS = ("horizon", "intervals", "objective", "force_fraction", "rail_margin",
                          "effort_weight", "warm_starts", "max_iter")
#: the replan_swingup settings its rest plan depends on
REST_PLAN_SETTINGS = ("force_fraction", "rail_margin", "cart_end", "end_margin", "elbow_turns",
                      "intervals", "effort_weight", "max_time", "rest_rollouts")


def load_solution(path, key: str) -> SwingupSolution | None:
    """The solution cached at ``path`` under ``key`` (None: a miss or an unreadable file)."""
    arrays = load_arrays(path, key)
    if arrays is None:
        return None
    try:
        return SwingupSolution.from_arrays(arrays)
    except (KeyError, ValueError):
        return None


def store_solution(path, key: str, solution: SwingupSolution) -> None:
    """Cache ``solution`` at ``path`` under ``key`` (atomically)."""
    save_arrays(path, key, solution.to_arrays())


def _weights(settings: Mapping[str, Any]) -> tuple[np.ndarray, float]:
    return np.diag(np.asarray(settings["q"], dtype=float)), float(settings["r"])


def _design(plant: PlantParams, sol: SwingupSolution, dt: float, Q: np.ndarray, R: float) -> TVLQRPlan:
    return design_tvlqr(plant, sol.state, sol.force, sol.duration, dt, Q, np.array([[R]]),
                        x_final=sol.x[-1])


def trajopt_reference(plant: PlantParams, settings: Mapping[str, Any], *, dt: float, force_limit: float,
                      rail_length: float | None = None) -> Reference:
    """``trajopt_swingup``'s plan (module doc) for its resolved ``settings`` (``horizon``,
    ``intervals``, ``objective``, ``force_fraction``, ``rail_margin``, ``effort_weight``,
    ``warm_starts``, ``max_iter``, ``cache``, ``q``, ``r``).

    Raises
    ------
    TrajectoryOptimizationError
        If the swing-up cannot be solved (no fallback).
    """
    key = cache_key(TRAJOPT_CODE, plant, force_limit, rail_length, dt,
                    {n: settings[n] for n in TRAJOPT_SOLVE_SETTINGS})
    path = cache_dir() / f"trajopt_swingup-{key[:32]}.npz" if settings["cache"] else None
    solution = load_solution(path, key) if path is not None and path.exists() else None
    cached = solution is not None
    if solution is None:
        solution = solve_swingup(
            plant, force_limit=force_limit, rail_length=rail_length, horizon=settings["horizon"],
            intervals=settings["intervals"], objective=settings["objective"],
            force_fraction=settings["force_fraction"], rail_margin=settings["rail_margin"],
            effort_weight=settings["effort_weight"], warm_starts=settings["warm_starts"],
            max_iter=settings["max_iter"])
        if path is not None:
            store_solution(path, key, solution)
    Q, R = _weights(settings)
    return Reference(solution, _design(plant, solution, dt, Q, R), Q, R, "trajopt_swingup",
                     loaded_from_cache=cached, cache_path=path)


class Replanner:
    """``replan_swingup``'s minimum-time planning for its resolved ``settings`` (module doc).

    Parameters
    ----------
    plant : PlantParams        the design model
    settings : Mapping         replan_swingup's resolved parameters (no prefix)
    dt, force_limit, rail_length
                               the control period (s), actuator limit (N), rail travel (m or None)

    The two NLPs (the rest plan's mesh and the re-plans') are built when first used: a planner
    worker process needs only the second, the node's own process neither.  One Replanner must not
    be used from two threads at once (CasADi functions keep work memory).
    """

    def __init__(self, plant: PlantParams, settings: Mapping[str, Any], *, dt: float, force_limit: float,
                 rail_length: float | None = None):
        self.plant = plant
        self.settings = dict(settings)
        self.dt, self.force_limit, self.rail_length = float(dt), float(force_limit), rail_length
        self.rail_half = math.inf if rail_length is None else 0.5 * rail_length
        self.Q, self.R = _weights(self.settings)
        self._cart_end = 0.0 if self.settings["cart_end"] == "centre" else None
        self._planners: dict[str, MinTimePlanner] = {}
        self._rest: Reference | None = None

    # -- the NLPs -----------------------------------------------------------------------------
    def _built_planner(self, key: str, intervals: int, max_iter: int) -> MinTimePlanner:
        if key not in self._planners:
            self._planners[key] = MinTimePlanner(
                self.plant, force_limit=self.force_limit, intervals=intervals,
                effort_weight=self.settings["effort_weight"], max_iter=max_iter)
        return self._planners[key]

    @property
    def planner(self) -> MinTimePlanner:
        """The planner of the rest plan (used on a cache miss)."""
        return self._built_planner("rest", self.settings["intervals"], 300)

    @property
    def replanner(self) -> MinTimePlanner:
        """The planner of re-plans (the worker's)."""
        return self._built_planner("replan", self.settings["replan_intervals"],
                                   self.settings["replan_max_iter"])

    def plan_kwargs(self) -> dict[str, Any]:
        """The bounds every plan is solved under (force headroom, rail margin, the cart's end)."""
        s = self.settings
        bound = None
        if self._cart_end is None and self.rail_length is not None:
            bound = max(self.rail_half - s["end_margin"], 0.0)
        return dict(rail_length=self.rail_length, force_fraction=s["force_fraction"],
                    rail_margin=s["rail_margin"], cart_final=self._cart_end,
                    cart_final_bound=bound, max_time=s["max_time"])

    def design(self, sol: SwingupSolution) -> TVLQRPlan:
        """The TVLQR of a plan at the control period, with replan_swingup's weights."""
        return _design(self.plant, sol, self.dt, self.Q, self.R)

    # -- the rest plan ------------------------------------------------------------------------
    def rest_reference(self) -> Reference:
        """The minimum-time plan from hanging at rest with its TVLQR (cached on disk and here)."""
        if self._rest is None:
            s = self.settings
            key = cache_key(REPLAN_CODE, self.plant, self.force_limit, self.rail_length, self.dt,
                            {n: s[n] for n in REST_PLAN_SETTINGS})
            path = cache_dir() / f"replan_swingup-{key[:32]}.npz" if s["cache"] else None
            sol = load_solution(path, key) if path is not None and path.exists() else None
            cached = sol is not None
            if sol is None:
                sol = self.solve_from_rest()
                if path is not None:
                    store_solution(path, key, sol)
            self._rest = Reference(sol, self.design(sol), self.Q, self.R, "replan_swingup",
                                   loaded_from_cache=cached, cache_path=path)
        return self._rest

    def solve_from_rest(self) -> SwingupSolution:
        """The minimum-time plan from hanging at rest (the cached nominal).

        Hanging at rest is mirror-symmetric, so only q2 -> +pi is searched.  (1) q3 -> 0
        from the straight line and both counter-swings, under the margins, guessed 1 s long
        (then 1.5, 2, 3 s until one converges: a small force bound swings up slower); (2) the elbow
        turning against the shoulder (q3 -> -2 pi) by continuation: the plan without margins
        (force_limit, the whole rail, the cart free) from ``rest_rollouts`` bang-bang
        rollouts, then the margins grown in four equal steps (and the cart's end fixed),
        each from the previous plan (a continuation stays on the same local optimum).
        The least T is kept.
        """
        s = self.settings
        kw = self.plan_kwargs()
        x0 = np.zeros(6)
        best, errors = None, []

        def keep(sol):
            nonlocal best
            if best is None or sol.duration < best.duration:
                best = sol

        # the guesses' duration: 1 s first; a small force bound needs more pumps and a longer
        # swing-up, which the 1 s guesses do not reach (IPOPT: not converged); the first longer
        # guess that converges is kept (16 N: 1.5 s gives 2.18 s; 2 s guesses would give 1.76 s)
        for time_guess in (1.0, 1.5, 2.0, 3.0):
            try:
                keep(self.planner.solve(x0, ends=[(math.pi, 0.0)], time_guess=time_guess,
                                        guesses=("straight", "swing-", "swing+"), **kw))
                break
            except TrajectoryOptimizationError as exc:
                errors.append(str(exc))
        if s["elbow_turns"] and s["rest_rollouts"] > 0:
            end = [(math.pi, -2.0 * math.pi)]
            # margins from none to the parameters in 4 equal steps, then the cart's end
            steps = [dict(kw, force_fraction=1.0 - a * (1.0 - s["force_fraction"]),
                          rail_margin=a * s["rail_margin"], cart_final=None,
                          cart_final_bound=None if a < 1.0 else kw["cart_final_bound"])
                     for a in (0.0, 0.25, 0.5, 0.75, 1.0)]
            if self._cart_end is not None:
                steps.append(kw)
            guess = None
            for i, kwi in enumerate(steps):
                try:
                    if i == 0:
                        guess = self.planner.solve(x0, ends=end, guesses=(),
                                                   rollouts=s["rest_rollouts"],
                                                   rollout_samples=512, **kwi)
                    else:
                        guess = self.planner.solve(x0, ends=end, guesses=(),
                                                   initial_guess=guess, **kwi)
                except TrajectoryOptimizationError as exc:
                    errors.append(str(exc))
                    break
            else:
                keep(guess)
        if best is None:
            raise TrajectoryOptimizationError("replan_swingup: no swing-up from hanging at rest: "
                                              + " | ".join(errors), "no_convergence")
        return best

    # -- re-plans -----------------------------------------------------------------------------
    def solve_from(self, x0, budget: float | None = None) -> SwingupSolution:
        """A minimum-time plan from an arbitrary state x0.

        Tries, in order, until ``plan_tries`` have converged: the straight-line guess to each
        upright end (:func:`upright_ends`, the nearest first), then a bang-bang rollout guess
        to each end (``replan_max_iter`` IPOPT iterations each); the least T of the converged plans
        is kept.  A start outside the usable rail (a cart already in the margin) widens the
        plan's rail to the start's |q1| + 1 cm.  Deterministic (seeded rollouts).  ``budget`` (s of
        wall time, real time only): no further try starts once it is spent, since a plan that late
        would be dropped anyway (a try already running finishes).

        Raises
        ------
        TrajectoryOptimizationError   nothing converged (the controller holds and re-plans)
        """
        s = self.settings
        kw = self.plan_kwargs()
        x0 = np.asarray(x0, dtype=float)
        if self.rail_length is not None:
            usable = self.rail_half - s["rail_margin"]
            if abs(x0[0]) > usable - 0.01:
                kw["rail_margin"] = max(self.rail_half - abs(x0[0]) - 0.01, 0.0)
                if not abs(x0[0]) < self.rail_half - kw["rail_margin"]:
                    raise TrajectoryOptimizationError(
                        f"replan_swingup: the start q1 = {x0[0]:+.3f} m is at the rail end",
                        "start_at_rail")
        ends = upright_ends(x0, elbow_turns=s["elbow_turns"])
        rail_half = self.rail_half - kw["rail_margin"]
        found, tried = [], []
        tries = [(end, "straight") for end in ends] + [(end, "rollout") for end in ends]
        rolled = None
        started = time.perf_counter()
        for end, kind in tries:
            if len(found) >= s["plan_tries"]:
                break
            if budget is not None and time.perf_counter() - started > budget:
                tried.append(f"wall-time budget {budget:.3f} s spent")
                break
            if kind == "rollout" and rolled is None:
                rolled = self.replanner.rollout_guesses(x0, ends, vmax=s["force_fraction"],
                                                        rail_half=rail_half, samples=256,
                                                        per_end=1, time_range=(0.4, 2.0), seed=0)
            extra = [(end, *g) for g in rolled.get(end, [])] if kind == "rollout" else []
            try:
                found.append(self.replanner.solve(
                    x0, ends=[end], guesses=("straight",) if kind == "straight" else (),
                    extra_starts=extra, **kw))
            except TrajectoryOptimizationError as exc:
                tried.append(f"({end[0]:+.2f}, {end[1]:+.2f}) {kind}: {exc.status}")
        if not found:
            raise TrajectoryOptimizationError(
                "replan_swingup: no plan converged from x0 = "
                f"{np.round(x0, 3).tolist()} ({'; '.join(tried)})", "no_convergence")
        return min(found, key=lambda sol: sol.duration)

    def plan_from(self, x_start, budget: float | None = None) -> tuple[SwingupSolution, TVLQRPlan, float]:
        """(solution, its TVLQR, wall time of both in s) of a re-plan from ``x_start``.

        Raises
        ------
        TrajectoryOptimizationError
            No plan (``status`` names why; ``wall`` the time spent); a start the planner refuses
            (non-finite, say) is status ``bad_start``.
        """
        started = time.perf_counter()
        try:
            sol = self.solve_from(x_start, budget)
        except ValueError as exc:     # a start the planner refuses (e.g. non-finite prediction)
            raise TrajectoryOptimizationError(f"replan_swingup: {exc}", "bad_start") from None
        except TrajectoryOptimizationError as exc:
            exc.wall = time.perf_counter() - started
            raise
        plan = self.design(sol)
        return sol, plan, time.perf_counter() - started

    def spec(self) -> tuple:
        """A hashable, picklable description from which :meth:`from_spec` rebuilds this planner in
        another process."""
        def frozen(v):
            if isinstance(v, (list, tuple, np.ndarray)):
                return tuple(float(a) for a in v)
            return v
        return (tuple(sorted(self.plant.to_ros_params().items())),
                tuple(sorted((k, frozen(v)) for k, v in self.settings.items())),
                self.dt, self.force_limit, self.rail_length)

    @classmethod
    def from_spec(cls, spec: tuple) -> "Replanner":
        plant_items, setting_items, dt, force_limit, rail_length = spec
        settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in setting_items}
        return cls(PlantParams.from_ros_params(dict(plant_items)), settings, dt=dt, force_limit=force_limit,
                   rail_length=rail_length)
