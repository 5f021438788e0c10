"""``cartpend view`` without ROS: the URDF's geometry, bad input, the newest-state mailbox under a 500 Hz
burst, the swing-up clock, and the drawing at the right pixels (Agg).

The pixel checks compute where the elbow and the bob must be from the angles and the arm lengths
(independently of the drawing code), map that point through the axes' own transform, and look at the
colour of that pixel in the rendered frame.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.colors import to_rgba

from cartpend_bringup.drawing import COLOURS
from cartpend_bringup.view import Renderer
from cartpend_bringup.view_model import (Geometry, Latest, SwingupClock, ViewModel, parse_robot_description)
from cartpend_sim.model.params import PlantParams
from cartpend_sim.urdf import JOINT_NAMES, robot_description

NAMES = ["cart_slider", "shoulder", "elbow"]


def lab_plant() -> PlantParams:
    from cartpend_bringup.presets import load_preset
    return load_preset("lab")[0]


def js(k: int, q, names=NAMES, effort=None, rate=500.0):
    """A JointState-like message: stamp k / rate s."""
    ns = int(round(k * 1e9 / rate))
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9)),
                           name=list(names), position=list(q), velocity=[0.0] * len(q),
                           effort=list(effort if effort is not None else [0.0] * len(q)))


def expected_points(q, L1, L2):
    """Elbow and bob, m (the contract's kinematics, written out here on purpose)."""
    ex, ey = q[0] + L1 * math.sin(q[1]), -L1 * math.cos(q[1])
    return (ex, ey), (ex + L2 * math.sin(q[1] + q[2]), ey - L2 * math.cos(q[1] + q[2]))


def colour_at(renderer: Renderer, xy, radius: int = 1) -> list[np.ndarray]:
    """RGB of the pixels within ``radius`` of the point ``xy`` (m)."""
    px = renderer.pixels()
    r, c = renderer.to_pixel(*xy)
    return [px[i, j, :3].astype(float) for i in range(r - radius, r + radius + 1)
            for j in range(c - radius, c + radius + 1)]


def shows(renderer: Renderer, xy, part: str, tol: float = 40.0) -> bool:
    want = np.array(to_rgba(COLOURS[part])[:3]) * 255
    return any(np.linalg.norm(p - want) < tol for p in colour_at(renderer, xy))


def test_geometry_from_the_simulators_urdf():
    plant = lab_plant()
    g = parse_robot_description(robot_description(plant, 1.0, 40.0))
    assert g.link1_length == pytest.approx(plant.link1_length, abs=1e-12)
    assert g.link2_length == pytest.approx(plant.link2_length, abs=1e-12)
    assert g.rail_half == pytest.approx(0.5) and g.force_limit == pytest.approx(40.0)


def test_urdf_joints_are_the_joint_state_names():
    """RViz's robot_state_publisher moves the URDF's joints by the JointState names: they must be equal."""
    import xml.etree.ElementTree as ET
    root = ET.fromstring(robot_description(lab_plant(), 1.0, 40.0))
    movable = [j.get("name") for j in root.iter("joint") if j.get("type") != "fixed"]
    assert movable == list(JOINT_NAMES) == NAMES


@pytest.mark.parametrize("text, says", [
    ("<robot", "not XML"),
    ("<html/>", "not a URDF"),
    ("<robot name='x'><joint name='shoulder' type='continuous'/></robot>", "no joint 'elbow'"),
    ("<robot name='x'><joint name='elbow' type='continuous'><child link='l2'/>"
     "<origin xyz='0 -0.3 0'/></joint></robot>", "no joint below"),
    ("<robot name='x'><joint name='elbow' type='continuous'><child link='l2'/><origin xyz='0 nan 0'/></joint>"
     "<joint name='m' type='fixed'><parent link='l2'/><origin xyz='0 -1 0'/></joint></robot>", "finite"),
])
def test_bad_robot_description_is_logged_and_ignored(text, says):
    logged = []
    fallback = Geometry(0.3, 0.25, 0.5, 40.0, "the lab preset")
    model = ViewModel(fallback, lambda key, level, line: logged.append((level, line)))
    assert not model.on_description(text)
    assert model.geometry is fallback and model.geometry_version == 0
    assert len(logged) == 1 and logged[0][0] == "error" and says in logged[0][1]


@pytest.mark.parametrize("msg, says", [
    (js(1, [0.0, 1.0, 0.0], names=["a", "b", "c"]), "lack one of"),
    (js(1, [0.0, math.nan, 0.0]), "not finite"),
    (js(1, [0.0, 1.0]), "names but"),
])
def test_bad_states_are_logged_and_the_last_good_one_stays(msg, says):
    logged = []
    model = ViewModel(Geometry(0.3, 0.25, 0.5), lambda key, level, line: logged.append(line))
    assert model.on_joint_state(js(0, [0.1, 0.2, 0.3]))
    assert not model.on_joint_state(msg)
    assert model.states.newest.q == (0.1, 0.2, 0.3) and model.rejected == 1
    assert len(logged) == 1 and says in logged[0]


def test_joints_by_name_in_any_order_extra_joints_ignored():
    model = ViewModel(Geometry(0.3, 0.25, 0.5))
    model.on_joint_state(js(0, [9.0, 0.3, 0.1, 0.2], names=["other", "elbow", "cart_slider", "shoulder"],
                            effort=[5.0, 0.0, -3.5, 0.0]))
    s = model.states.newest
    assert s.q == (0.1, 0.2, 0.3) and s.effort == -3.5


def test_latest_holds_one_item_and_counts():
    slot = Latest()
    assert slot.take() is None
    for i in range(5):
        slot.put(i)
        assert slot.pending == 1
    assert slot.take() == 4 and slot.take() is None
    assert (slot.received, slot.taken, slot.dropped, slot.pending) == (5, 1, 4, 0)


def test_frames_keep_up_with_a_500_hz_stream():
    """30 frames, each after the 17 states a 500 Hz stream brings in a 30 fps frame period: every frame
    draws the newest state, the others are dropped, and nothing waits (count-based)."""
    model = ViewModel(Geometry(0.3, 0.25, 0.5, 40.0, "test"))
    renderer = Renderer(model)
    per_frame, frames = 17, 30
    k = 0
    for _ in range(frames):
        for _ in range(per_frame):
            model.on_joint_state(js(k, [0.2 * math.sin(0.01 * k), 0.01 * k, 0.5 * math.cos(0.02 * k)]))
            k += 1
            assert model.states.pending <= 1
        assert renderer.frame()
        assert renderer.drawn.stamp == pytest.approx((k - 1) / 500.0)
        assert model.states.pending == 0
        assert not renderer.frame()         # nothing new: no frame
    st = model.states
    assert (st.received, st.taken, st.dropped) == (frames * per_frame, frames, frames * (per_frame - 1))
    assert renderer.frames == frames
    # and what is on the canvas is the newest state, not an older one of the burst
    q = renderer.drawn.q
    _elbow, bob = expected_points(q, 0.3, 0.25)
    assert shows(renderer, bob, "bob")


def test_frame_shows_the_arms_where_they_are_and_moves_with_the_state():
    plant = lab_plant()
    L1, L2 = plant.link1_length, plant.link2_length
    model = ViewModel(Geometry(1.0, 1.0, 1.0, 40.0, "wrong on purpose"))
    assert model.on_description(robot_description(plant, 1.0, 40.0))
    renderer = Renderer(model)
    first, second = [0.1, 2.0, 0.5], [-0.2, -1.0, -0.8]
    model.on_joint_state(js(0, first))
    renderer.frame()
    elbow, bob = expected_points(first, L1, L2)
    mid1 = ((first[0] + elbow[0]) / 2, elbow[1] / 2)
    mid2 = ((elbow[0] + bob[0]) / 2, (elbow[1] + bob[1]) / 2)
    assert shows(renderer, bob, "bob")
    assert shows(renderer, elbow, "arm2") or shows(renderer, elbow, "arm1")
    assert shows(renderer, mid1, "arm1") and shows(renderer, mid2, "arm2")
    model.on_joint_state(js(1, second))
    renderer.frame()
    elbow2, bob2 = expected_points(second, L1, L2)
    assert shows(renderer, bob2, "bob") and (shows(renderer, elbow2, "arm2") or shows(renderer, elbow2, "arm1"))
    assert not shows(renderer, bob, "bob") and not shows(renderer, mid2, "arm2")     # gone from there


def test_swingup_clock():
    clock = SwingupClock()
    clock.select("trajopt_swingup")
    t = np.arange(0.0, 6.0, 0.002)
    for ti in t:
        up = ti >= 1.5
        clock.state(float(ti), (0.0, math.pi if up else 1.0, 0.0))
        if ti < 3.49:
            assert clock.result is None
    assert clock.result == pytest.approx(1.5, abs=0.003)
    assert "upright after 1.50 s" in clock.text(6.0)
    clock.select("lqr_hanging")             # a new controller: a new clock
    clock.state(7.0, (0.0, 0.0, 0.0))
    assert clock.result is None and clock.t0 == 7.0


def test_rviz_config_shows_the_urdf_from_the_topic_and_tf():
    """The docker route's RViz config: RobotModel from the latched /robot_description, TF, fixed frame
    world (a link of the URDF)."""
    import pathlib
    import xml.etree.ElementTree as ET

    import yaml
    path = (pathlib.Path(__file__).resolve().parents[2] / "ros2_ws/src/cartpend_bringup/rviz/cartpend.rviz")
    cfg = yaml.safe_load(path.read_text())
    manager = cfg["Visualization Manager"]
    displays = {d["Class"]: d for d in manager["Displays"]}
    model = displays["rviz_default_plugins/RobotModel"]
    assert model["Description Source"] == "Topic"
    assert model["Description Topic"]["Value"] == "/robot_description"
    assert model["Description Topic"]["Durability Policy"] == "Transient Local"
    assert displays["rviz_default_plugins/TF"]["Enabled"] is True
    links = {link.get("name") for link in ET.fromstring(robot_description(lab_plant(), 1.0, 40.0)).iter("link")}
    assert manager["Global Options"]["Fixed Frame"] in links
