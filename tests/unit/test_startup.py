"""Start-up work deferred and imported on demand, deterministically (no timing: bench/bench_startup.py).

* the controller node's builds (:class:`cartpend_control.nodes.builder.Builds`): in order, in one thread,
  the one asked for handed over once, the others kept ready, failures reported;
* ``hold``, what the node runs while its configured controller is built: 0 N, phase idle;
* the registry imports no controller module (nor CasADi) until a controller is asked for, and
  :func:`registry.check_params` rejects a bad setting without building anything.
"""
from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from cartpend_control import registry
from cartpend_control.nodes.builder import Builds
from cartpend_sim.model.params import ParameterError, PlantParams


class _Ctrl:
    def __init__(self, name):
        self.name = name


class _Gated:
    """A build function whose builds wait for a gate each, recording the order."""

    def __init__(self, fail=()):
        self.order, self.gates, self.fail = [], {}, set(fail)

    def gate(self, name):
        return self.gates.setdefault(name, threading.Event())

    def __call__(self, name):
        self.order.append(name)
        assert self.gate(name).wait(30.0)
        if name in self.fail:
            raise ValueError(f"cannot make {name}")
        return _Ctrl(name)


def _until(pred, timeout=30.0):
    ev = threading.Event()
    for _ in range(int(timeout / 0.01)):
        if pred():
            return True
        ev.wait(0.01)
    return pred()


def test_builds_run_in_order_and_hand_over_only_the_one_asked_for():
    build, errors = _Gated(), []
    b = Builds(build, errors.append)
    b.start(["a", "b"], want="a")
    assert _until(lambda: b.building == "a") and b.queue == ["b"]
    assert not b.wait(0.0) and b.take_pending() == (None, "")
    build.gate("a").set()
    assert b.wait(30.0)
    ctrl, err = b.take_pending()
    assert ctrl.name == "a" and err == "" and b.take_pending() == (None, "")
    assert _until(lambda: b.building == "b")
    build.gate("b").set()
    assert _until(lambda: "b" in b.ready)
    assert b.pending is None and b.take_ready("b").name == "b" and b.take_ready("b") is None
    assert build.order == ["a", "b"] and errors == []


def test_asking_for_a_queued_build_moves_the_switch_to_it_and_failures_are_reported():
    build, errors = _Gated(fail={"bad"}), []
    b = Builds(build, errors.append, reported=(ValueError,))
    b.start(["slow", "bad", "next"], want="slow")
    assert _until(lambda: b.building == "slow")
    assert b.want_if_queued("next") and b.want == "next"       # the latest selection wins
    assert not b.want_if_queued("elsewhere")
    b.start(["first"], first=True)                              # before what is queued
    assert b.queue == ["first", "bad", "next"]
    for name in ("slow", "first", "bad", "next"):
        build.gate(name).set()
    assert b.wait(30.0)
    assert b.take_pending()[0].name == "next"
    assert _until(lambda: "slow" in b.ready and "first" in b.ready)
    assert errors == ["building bad failed: cannot make bad"]   # a build nobody waited for


def test_a_failed_build_that_was_asked_for_is_its_error():
    b = Builds(lambda name: (_ for _ in ()).throw(RuntimeError("no plan")), lambda text: None)
    b.start(["x"], want="x")
    assert b.wait(30.0)
    ctrl, err = b.take_pending()
    assert ctrl is None and err == "cannot make controller 'x': RuntimeError: no plan"


def test_keep_holds_a_controller_for_an_immediate_switch_back():
    b = Builds(lambda name: _Ctrl(name), lambda text: None)
    b.keep(_Ctrl("lqr_upright"))
    b.start(["lqr_upright"], want="lqr_upright")     # ready already: nothing to build
    assert b.building is None and b.queue == [] and b.take_ready("lqr_upright").name == "lqr_upright"


def test_hold_commands_zero_and_names_what_is_built():
    plant = PlantParams()
    h = registry.make_hold(plant, dt=0.005, force_limit=40.0, building="trajopt_swingup")
    h.reset(0.0, np.zeros(6))
    assert h(0.0, np.array([0.1, 0.2, 0.3, 1.0, 2.0, 3.0])) == 0.0
    st = h.status()
    assert st.phase == "idle" and "trajopt_swingup" in st.message and h.name not in registry.CONTROLLERS


def test_the_slow_controllers_are_the_composed_ones():
    assert registry.slow_to_build("trajopt_swingup") and registry.slow_to_build("nmpc")
    assert not registry.slow_to_build("lqr_hanging") and not registry.slow_to_build("pid_cart")


def test_check_params_rejects_a_bad_setting_of_the_controller_or_a_part_without_building():
    plant = PlantParams()
    registry.check_params("trajopt_swingup", {}, plant, dt=0.005)
    with pytest.raises(ParameterError, match="trajopt_swingup.horizon"):
        registry.check_params("trajopt_swingup", {"trajopt_swingup.horizon": -1.0}, plant, dt=0.005)
    with pytest.raises(ParameterError, match="replan_swingup"):
        registry.check_params("trajopt_swingup", {"replan_swingup.force_fraction": 7.0}, plant, dt=0.005)


def test_importing_the_registry_imports_no_controller_nor_casadi():
    code = ("import sys; import cartpend_control.registry as r; "
            "print(sorted(m for m in sys.modules if m.startswith('cartpend_control.controllers.') or m == 'casadi'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_work_given_before_runs_in_the_thread_before_the_next_build_and_its_failure_is_reported():
    order, errors = [], []
    b = Builds(lambda name: order.append(name) or _Ctrl(name), errors.append)
    b.start([], before=lambda: order.append("warm"))
    b.start(["a"], want="a", before=lambda: 1 / 0)
    assert b.wait(30.0) and b.take_pending()[0].name == "a"
    assert _until(lambda: not b.queue and b.busy() is None)
    assert order[0] == "warm" and order[-1] == "a"
    assert _until(lambda: errors == ["start-up work failed: ZeroDivisionError: division by zero"])


def test_hold_needs_no_state_so_the_core_predicts_nothing_for_it():
    from cartpend_control.controller_config import CoreConfig
    from cartpend_control.controller_core import ControllerCore

    plant = PlantParams()
    core = ControllerCore(CoreConfig(), registry.make_hold(plant, dt=0.005, force_limit=40.0), plant, warm=False)
    assert not core.warmed
    cmd = core.on_state(1_000_000_000, np.zeros(3), np.zeros(3), None, now=1.05)   # 50 ms old
    assert cmd is not None and cmd.force == 0.0 and core.last_horizon == 0.0
    core.warm_up()
    assert core.warmed
