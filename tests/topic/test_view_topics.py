"""``cartpend view`` over topics: its node (in this process, discovery OFF) gets the geometry from a latched
``robot_description`` and the state from ``joint_states``, and a screenshot shows the arms where they are;
``cartpend view --screenshot`` as a process (LOCALHOST, a reserved domain) draws a published state with the
preset's geometry when no robot_description comes, saying so in one line.

Pixel checks: the elbow and bob positions are computed here from the angles and the URDF's lengths, mapped
through the axes' transform, and the PNG's pixel there must have the part's colour.
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
from matplotlib.colors import to_rgba

from cartpend_bringup.drawing import COLOURS
from cartpend_bringup.view import Renderer, ViewNode
from cartpend_bringup.view_model import Geometry, ViewModel
from cartpend_sim.model.params import PlantParams
from cartpend_sim.urdf import robot_description

NAMES = ["cart_slider", "shoulder", "elbow"]


def _plant(**kw) -> PlantParams:
    from cartpend_bringup.presets import load_preset
    from dataclasses import replace
    return replace(load_preset("lab")[0], **kw)


def _points(q, L1, L2):
    ex, ey = q[0] + L1 * math.sin(q[1]), -L1 * math.cos(q[1])
    return (ex, ey), (ex + L2 * math.sin(q[1] + q[2]), ey - L2 * math.cos(q[1] + q[2]))


def _is(png: np.ndarray, rc, part: str, tol: float = 40.0) -> bool:
    want = np.array(to_rgba(COLOURS[part])[:3])
    r, c = rc
    patch = png[r - 1:r + 2, c - 1:c + 2, :3].reshape(-1, 3)
    scale = 255.0 if png.dtype == np.uint8 else 1.0
    return bool(np.any(np.linalg.norm(patch / scale - want, axis=1) * 255 < tol))


def _state(q, k: int):
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + k // 500, (k % 500) * 2_000_000
    msg.name, msg.position, msg.velocity, msg.effort = NAMES, list(q), [0.0] * 3, [1.5, 0.0, 0.0]
    return msg


def test_screenshot_of_a_published_state(ros_context, tmp_path):
    import matplotlib.image
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    plant = _plant(link1_length=0.35, link2_length=0.2)          # not the fallback's lengths
    pub_node = ros_context.make_node("fake_sim")
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub_desc = pub_node.create_publisher(String, "robot_description", latched)
    pub_js = pub_node.create_publisher(JointState, "joint_states", 10)
    pub_desc.publish(String(data=robot_description(plant, 1.0, 40.0)))   # before the viewer exists: latched
    model = ViewModel(Geometry(0.3, 0.25, 0.5, 40.0, "the lab preset"))
    view = ViewNode(ros_context.context, model)
    ros_context.adopt(view.node)
    ros_context.adopt(view.streams)
    ex = ros_context.make_executor(pub_node, view.node)
    assert ros_context.spin_until(ex, lambda: model.geometry_version == 1)
    assert model.geometry.lengths == (0.35, 0.2)

    shots = []
    for k, q in enumerate(([0.1, 2.0, 0.5], [-0.2, -1.0, -0.8])):
        assert ros_context.spin_until(ex, lambda: (pub_js.publish(_state(q, k)) or view.poll() >= 0) and
                                      model.states.newest is not None and model.states.newest.q == tuple(q))
        renderer = Renderer(model)
        renderer.frame(force=True)
        path = tmp_path / f"view{k}.png"
        renderer.save(path)
        png = matplotlib.image.imread(str(path))
        elbow, bob = _points(q, 0.35, 0.2)
        e_px, b_px = renderer.to_pixel(*elbow), renderer.to_pixel(*bob)
        assert _is(png, b_px, "bob"), f"no bob at pixel {b_px} for q = {q}"
        assert _is(png, e_px, "arm2") or _is(png, e_px, "arm1"), f"no elbow at pixel {e_px} for q = {q}"
        assert model.states.newest.effort == 1.5
        shots.append((png, e_px, b_px))
    (png1, e1, b1), (png2, _e2, _b2) = shots
    assert e1 != _e2 and b1 != _b2
    assert not _is(png2, b1, "bob") and not _is(png2, e1, "arm2")        # the arms moved away from there


def test_a_burst_of_states_leaves_one_to_draw(ros_context):
    """500 states published before the view looks (a 500 Hz second between two frames): the view takes
    the newest, and its reader held no more than that one (keep last 1: nothing queues)."""
    from sensor_msgs.msg import JointState

    pub_node = ros_context.make_node("fake_sim")
    pub = pub_node.create_publisher(JointState, "joint_states", 10)
    model = ViewModel(Geometry(0.3, 0.25, 0.5, 40.0, "test"))
    view = ViewNode(ros_context.context, model)
    ros_context.adopt(view.node)
    ros_context.adopt(view.streams)
    ex = ros_context.make_executor(pub_node, view.node)
    # matched first: one state goes through
    assert ros_context.spin_until(ex, lambda: pub.publish(_state([0.0, 0.0, 0.0], 0)) or view.poll() > 0)
    taken_before = model.states.received
    burst = 500
    for k in range(1, burst + 1):
        pub.publish(_state([0.001 * k, 0.0, 0.0], k))
    takes = []
    assert ros_context.spin_until(ex, lambda: takes.append(view.poll()) or
                                  (model.states.newest is not None and model.states.newest.q[0] == 0.5))
    taken = model.states.received - taken_before
    assert 1 <= taken <= 4 and max(takes) <= 1, (taken, takes)     # one per poll, the newest; the rest dropped
    renderer = Renderer(model)
    assert renderer.frame() and renderer.drawn.q[0] == 0.5
    assert view.poll() == 0 and not renderer.frame()                # nothing left behind


def test_view_screenshot_process_falls_back_to_the_preset(multiproc_env, probe_context, tmp_path):
    """No robot_description on the graph: one line, the lab preset's geometry, the published state drawn."""
    import matplotlib.image
    import rclpy
    import rclpy.executors
    from sensor_msgs.msg import JointState

    out = tmp_path / "shot.png"
    proc = subprocess.Popen([sys.executable, "-m", "cartpend_bringup.view", "--screenshot", str(out),
                             "--description-timeout", "1", "--timeout", "60"],
                            env=multiproc_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node("fake_sim", context=probe_context)
    pub = node.create_publisher(JointState, "joint_states", 10)
    ex = rclpy.executors.SingleThreadedExecutor(context=probe_context)
    ex.add_node(node)
    q = [0.05, 2.3, -0.4]
    try:
        k = 0
        while proc.poll() is None and k < 20000:      # until the viewer has its state and exits (<= 200 s)
            pub.publish(_state(q, k))
            k += 1
            ex.spin_once(timeout_sec=0.01)
        output = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ex.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, output
    assert output.count("no robot_description within 1 s") == 1, output
    plant = _plant()
    elbow, bob = _points(q, plant.link1_length, plant.link2_length)
    png = matplotlib.image.imread(str(out))
    # the pixel mapping of the same figure: a renderer with the preset's geometry
    from cartpend_bringup.view import fallback_geometry
    ref = Renderer(ViewModel(fallback_geometry("lab", None)))
    ref.frame(force=True)
    assert _is(png, ref.to_pixel(*bob), "bob"), output
    assert _is(png, ref.to_pixel(*elbow), "arm2") or _is(png, ref.to_pixel(*elbow), "arm1")
