"""The model and the controllers are plain Python: importing every library module of cartpend_sim and
cartpend_control (everything but their ``nodes`` packages), and cartpend_ros's CDR codec and logs, loads no rclpy,
in a fresh interpreter."""
import pathlib
import subprocess
import sys

SRC = pathlib.Path(__file__).resolve().parents[2] / "ros2_ws" / "src"


def library_modules():
    out = []
    for pkg in ("cartpend_sim", "cartpend_control"):
        root = SRC / pkg
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            if "nodes" in rel.parts:
                continue
            out.append(".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts))
    return out + ["cartpend_ros", "cartpend_ros.cdr", "cartpend_ros.logs"]   # the package imports none of its modules


def test_library_modules_import_without_rclpy():
    modules = library_modules()
    assert "cartpend_control.controller_core" in modules and "cartpend_sim.sim_core" in modules
    code = ("import importlib, sys\n"
            f"for m in {modules!r}:\n"
            "    importlib.import_module(m)\n"
            "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))\n"
            "print(' '.join(bad))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", f"rclpy loaded by a library module: {res.stdout.strip()}"


def test_the_nodes_do_load_rclpy():
    """The check above can fail: importing the nodes' ROS glue does load rclpy."""
    code = "import sys, cartpend_ros.run; print('rclpy' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "True"
