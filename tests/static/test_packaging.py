"""Static checks of the packaging, so that the docker route (rosdep, colcon) works without a Docker engine.

- every top-level module a package's Python source imports is declared in its package.xml (rosdep key)
- every path the Dockerfile COPYs or names exists
- every console_scripts entry point names a module (and function) that exists
- the ament_python boilerplate is in place; env.sh and .ci/run are well-formed
"""
from __future__ import annotations

import ast
import os
import pathlib
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
SRC = ROOT / "ros2_ws" / "src"

# Python top-level module -> rosdep key. Extend it when a package starts importing something new.
MODULE_TO_ROSDEP = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
    "PIL": "python3-pil",
    "numba": "python3-numba",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
    "casadi": "python3-casadi",
    "control": "python3-control",
    "rosbags": "python3-rosbags",
    "mujoco": "python3-mujoco",
    "dask": "python3-dask",
    "distributed": "python3-distributed",
    "tqdm": "python3-tqdm",
    "psutil": "python3-psutil",
    "rclpy": "rclpy",
    "ament_index_python": "ament_index_python",
    "launch": "launch",
    "launch_ros": "launch_ros",
}
# ROS packages whose Python module has the package's name.
for _name in ("builtin_interfaces", "std_msgs", "sensor_msgs", "geometry_msgs", "diagnostic_msgs",
              "rosgraph_msgs", "std_srvs", "visualization_msgs", "action_msgs", "rcl_interfaces",
              "cartpend_msgs", "cartpend_ros", "cartpend_sim", "cartpend_control", "cartpend_bringup"):
    MODULE_TO_ROSDEP[_name] = _name

# Keys rosdep cannot resolve to an apt package on the docker image: docker/Dockerfile skips them in
# `rosdep install --skip-keys` and pip-installs the PyPI name instead.
PIP_ONLY_KEYS = {
    "python3-casadi": "casadi",
    "python3-control": "control",
    "python3-rosbags": "rosbags",
    "python3-mujoco": "mujoco",
    "python3-numba": "numba",
    "python3-dask": "dask",
    "python3-distributed": "distributed",
    "python3-tqdm": "tqdm",
}

# Console scripts whose module is written by another issue and may not exist yet. Keep this short:
# remove an entry as soon as its module lands.
PENDING_ENTRY_POINT_MODULES = {
    "cartpend_sim.nodes.simulator",  # the simulator node (simulator issue)
    "cartpend_control.nodes.controller",  # the controller node (controller issue)
}

RUN_DEPEND_TAGS = ("depend", "exec_depend", "build_export_depend")
TEST_DEPEND_TAGS = RUN_DEPEND_TAGS + ("test_depend",)


def package_dirs():
    return sorted(p.parent for p in SRC.glob("*/package.xml"))


def ament_python_packages():
    return [p for p in package_dirs() if build_type(p) == "ament_python"]


def parse_package_xml(pkg_dir: pathlib.Path) -> ET.Element:
    return ET.parse(pkg_dir / "package.xml").getroot()


def build_type(pkg_dir: pathlib.Path) -> str:
    node = parse_package_xml(pkg_dir).find("export/build_type")
    return node.text.strip() if node is not None else ""


def declared(pkg_dir: pathlib.Path, tags) -> set[str]:
    root = parse_package_xml(pkg_dir)
    return {e.text.strip() for tag in tags for e in root.findall(tag)}


def imported_modules(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def python_sources(pkg_dir: pathlib.Path):
    for path in sorted(pkg_dir.rglob("*.py")):
        rel = path.relative_to(pkg_dir)
        if rel.name == "setup.py" or "__pycache__" in rel.parts:
            continue  # setup.py runs at build time (setuptools comes with the build tools)
        yield path, rel


def test_there_are_five_packages():
    assert [p.name for p in package_dirs()] == ["cartpend_bringup", "cartpend_control", "cartpend_msgs", "cartpend_ros",
                                               "cartpend_sim"]


@pytest.mark.parametrize("pkg_dir", package_dirs(), ids=lambda p: p.name)
def test_package_xml_is_format_3_apache(pkg_dir):
    root = parse_package_xml(pkg_dir)
    assert root.get("format") == "3"
    assert root.findtext("name") == pkg_dir.name
    assert root.findtext("license") == "Apache-2.0"


@pytest.mark.parametrize("pkg_dir", ament_python_packages(), ids=lambda p: p.name)
def test_python_imports_are_declared_in_package_xml(pkg_dir):
    stdlib = set(sys.stdlib_module_names)
    own = {pkg_dir.name}
    problems = []
    for path, rel in python_sources(pkg_dir):
        is_test = rel.parts[0] in ("test", "tests")
        allowed = declared(pkg_dir, TEST_DEPEND_TAGS if is_test else RUN_DEPEND_TAGS)
        for module in sorted(imported_modules(path) - stdlib - own):
            key = MODULE_TO_ROSDEP.get(module)
            if key is None:
                problems.append(f"{rel}: imports {module!r}, which has no rosdep mapping: add "
                                f"'{module}': '<rosdep key>' to MODULE_TO_ROSDEP in {pathlib.Path(__file__).name} "
                                f"(and the key to {pkg_dir.name}/package.xml)")
            elif key not in allowed:
                tag = "test_depend" if is_test else "exec_depend"
                problems.append(f"{rel}: imports {module!r}: add <{tag}>{key}</{tag}> to {pkg_dir.name}/package.xml")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("pkg_dir", ament_python_packages(), ids=lambda p: p.name)
def test_ament_python_boilerplate(pkg_dir):
    name = pkg_dir.name
    assert (pkg_dir / "resource" / name).is_file(), f"missing ament index marker resource/{name}"
    assert (pkg_dir / name / "__init__.py").is_file()
    cfg = (pkg_dir / "setup.cfg").read_text()
    assert f"script_dir=$base/lib/{name}" in cfg and f"install_scripts=$base/lib/{name}" in cfg


def console_scripts(setup_py: pathlib.Path) -> list[str]:
    tree = ast.parse(setup_py.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    return [ast.literal_eval(elt) for elt in value.elts]
    return []


def _entry_points():
    for pkg_dir in ament_python_packages():
        for spec in console_scripts(pkg_dir / "setup.py"):
            yield pytest.param(pkg_dir, spec, id=f"{pkg_dir.name}:{spec.split('=')[0].strip()}")


@pytest.mark.parametrize("pkg_dir,spec", list(_entry_points()))
def test_console_script_module_exists(pkg_dir, spec):
    exe, target = (s.strip() for s in spec.split("=", 1))
    module, _, func = target.partition(":")
    base = pkg_dir.joinpath(*module.split("."))
    source = base.with_suffix(".py") if base.with_suffix(".py").is_file() else base / "__init__.py"
    if not source.is_file():
        if module in PENDING_ENTRY_POINT_MODULES:
            pytest.skip(f"{exe}: module {module} is pending (PENDING_ENTRY_POINT_MODULES)")
        pytest.fail(f"console script {exe!r} names module {module}, but {base}.py does not exist")
    tree = ast.parse(source.read_text())
    functions = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    assert func in functions, f"console script {exe!r}: {source.relative_to(ROOT)} has no function {func}()"


def test_expected_console_scripts():
    scripts = {spec.split("=")[0].strip(): pkg.name for pkg in ament_python_packages()
               for spec in console_scripts(pkg / "setup.py")}
    assert scripts.get("cartpend") == "cartpend_bringup"
    assert scripts.get("simulator") == "cartpend_sim"
    assert scripts.get("controller") == "cartpend_control"


DOCKERFILE = ROOT / "docker" / "Dockerfile"


def dockerfile_instructions():
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            yield word.upper(), rest.strip()


def test_dockerfile_copy_sources_exist():
    copied = []
    for word, rest in dockerfile_instructions():
        if word in ("COPY", "ADD"):
            args = [a for a in rest.split() if not a.startswith("--")]
            assert len(args) >= 2, f"malformed {word} {rest}"
            copied += args[:-1]
    assert copied, "the Dockerfile copies nothing"
    missing = [c for c in copied if not (ROOT / c).exists()]
    assert not missing, f"docker/Dockerfile COPYs paths that do not exist (context is the repo root): {missing}"


def test_dockerfile_named_paths_exist():
    text = DOCKERFILE.read_text()
    named = set(re.findall(r"(?<![\w/.-])((?:ros2_ws|docker|tools|bench|tests)/[\w./-]*[\w])", text))
    named |= set(re.findall(r"(?<![\w/.-])(requirements[\w.-]*\.(?:txt|lock))", text))
    missing = sorted(n for n in named if not (ROOT / n).exists())
    assert not missing, f"docker/Dockerfile names paths that do not exist: {missing}"


def test_dockerfile_uses_official_jazzy_and_skips_pip_only_keys():
    instructions = list(dockerfile_instructions())
    assert instructions[0][0] in ("FROM", "ARG")
    assert any(w == "FROM" and r.split()[0].startswith("ros:jazzy") for w, r in instructions)
    text = DOCKERFILE.read_text()
    assert "rosdep install" in text and "colcon build" in text
    used = set()
    for pkg_dir in package_dirs():
        used |= declared(pkg_dir, TEST_DEPEND_TAGS) & set(PIP_ONLY_KEYS)
    for key in sorted(used):
        assert key in text, f"docker/Dockerfile must --skip-keys {key} (rosdep cannot install it)"
        assert re.search(rf"pip[^\n]*install[^\n]*\b{PIP_ONLY_KEYS[key]}\b", re.sub(r"\\\n", " ", text)), \
            f"docker/Dockerfile must pip install {PIP_ONLY_KEYS[key]} (for rosdep key {key})"


def test_ci_run_is_executable_and_runs_make_test():
    ci = ROOT / ".ci" / "run"
    assert os.access(ci, os.X_OK), ".ci/run must be executable"
    text = ci.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in text
    assert [line for line in text.splitlines() if line.strip() == "make test"], ".ci/run must run `make test`"
    subprocess.run(["bash", "-n", str(ci)], check=True)


def test_env_sh_is_valid_bash():
    env_sh = ROOT / "env.sh"
    assert env_sh.is_file()
    subprocess.run(["bash", "-n", str(env_sh)], check=True)
