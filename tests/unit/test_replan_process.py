"""replan_swingup's planner process (real time) gives exactly the plan its thread gives (offline).

In real time the re-planner runs in a worker process, because CasADi keeps the GIL for a whole IPOPT
solve and a planner thread would stall the controller node's state path.  The process rebuilds the
planner from its picklable spec; same code, same inputs: the same plan, to the last bit.
"""
from __future__ import annotations

import numpy as np
import pytest

from cartpend_bringup.presets import load_preset
from cartpend_control.planning.worker import PlanWorker
from cartpend_control.registry import make_controller

pytestmark = pytest.mark.slow


def test_the_planner_process_returns_the_in_process_plan():
    plant, flat = load_preset("lab")
    ctrl = make_controller("replan_swingup", flat, plant, dt=0.005, force_limit=40.0, rail_length=1.0)
    x_start = np.array([0.0, 0.3, -0.2, 0.0, 0.5, 0.0])
    sol_thread, plan_thread, _ = ctrl.replanner.plan_from(x_start)
    worker = PlanWorker(ctrl.replanner)
    assert worker.set_realtime(True) == ""          # the process started and built its planner
    try:
        sol_proc, plan_proc, wall = worker.submit(x_start).result()
    finally:
        worker.shutdown()
    assert sol_proc.duration == sol_thread.duration
    np.testing.assert_array_equal(sol_proc.x, sol_thread.x)
    np.testing.assert_array_equal(sol_proc.u, sol_thread.u)
    np.testing.assert_array_equal(plan_proc.K, plan_thread.K)
    assert wall > 0.0
