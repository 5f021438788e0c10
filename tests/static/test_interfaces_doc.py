"""docs/interfaces.md against the code: every field of every message and service of cartpend_msgs, and every
topic and service the two nodes create (name and type), appear on the page, so the contract cannot drift
from the definitions without this failing."""
from __future__ import annotations

import re

import pytest

MSGS = "ros2_ws/src/cartpend_msgs"
NODES = {"simulator": "ros2_ws/src/cartpend_sim/cartpend_sim/nodes/simulator.py",
         "controller": "ros2_ws/src/cartpend_control/cartpend_control/nodes/controller.py"}
#: a ROS type in the node code (class name) -> its full name as the page writes it
PACKAGES = {"JointState": "sensor_msgs", "PointStamped": "geometry_msgs", "ClockMsg": "rosgraph_msgs",
            "DiagnosticArray": "diagnostic_msgs", "String": "std_msgs", "Float64MultiArray": "std_msgs",
            "SetBool": "std_srvs", "ForceCommand": "cartpend_msgs", "SimulatorStatus": "cartpend_msgs",
            "ControllerStatus": "cartpend_msgs", "Reset": "cartpend_msgs", "Step": "cartpend_msgs",
            "SelectController": "cartpend_msgs"}
CREATE = re.compile(r"create_(publisher|subscription|service)\(\s*(\w+),\s*(\"[^\"]+\"|\w+)")


def _fields(text: str) -> list[str]:
    """Field names of a .msg or one half of a .srv (``type name`` lines; comments and constants aside)."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line and "=" not in line:
            out.append(line.split()[1])
    return out


@pytest.fixture(scope="module")
def page(repo_root) -> str:
    return (repo_root / "docs" / "interfaces.md").read_text()


def _section(page: str, title: str) -> str:
    m = re.search(rf"^### `{title}`.*?(?=^#)", page, re.S | re.M)
    assert m, f"docs/interfaces.md has no section ### `{title}`"
    return m.group(0)


def test_every_message_field_is_documented(repo_root, page):
    msgs = sorted((repo_root / MSGS / "msg").glob("*.msg"))
    assert msgs
    for path in msgs:
        section = _section(page, path.stem)
        missing = [f for f in _fields(path.read_text()) if f"`{f}`" not in section]
        assert not missing, f"{path.name}: fields not in docs/interfaces.md: {missing}"


def test_every_service_field_is_documented(repo_root, page):
    srvs = sorted((repo_root / MSGS / "srv").glob("*.srv"))
    assert srvs
    for path in srvs:
        rows = [line for line in page.splitlines() if f"cartpend_msgs/srv/{path.stem} |" in line]
        assert len(rows) == 1, f"{path.stem}: one row of the services table expected, found {len(rows)}"
        missing = [f for f in _fields(path.read_text().replace("---", "")) if f"`{f}`" not in rows[0]]
        assert not missing, f"{path.name}: fields not in its row of docs/interfaces.md: {missing}"


@pytest.mark.parametrize("node", sorted(NODES))
def test_every_topic_and_service_of_the_nodes_is_documented_with_its_type(repo_root, page, node):
    code = (repo_root / NODES[node]).read_text()
    created = CREATE.findall(code)
    assert len(created) >= 4, f"{NODES[node]}: too few create_* calls found ({created}): the pattern is stale"
    for kind, cls, name in created:
        if not name.startswith('"'):
            continue                      # a name from a parameter (effort_topic): documented as such
        name = name.strip('"')
        full = f"{PACKAGES[cls]}/{'srv' if kind == 'service' else 'msg'}/{cls.replace('ClockMsg', 'Clock')}"
        label = f"{node} `{name}`" if name.startswith("~/") else f"`{name}`"
        rows = [line for line in page.splitlines() if line.startswith(f"| {label} |") and full in line]
        assert rows, f"{node} {kind} {name} ({full}) is not a row of docs/interfaces.md"
