"""The import structure of ros2_ws/src: one direction of imports, no cycles, no private names taken.

Every import is counted, the ones inside functions too (a lazy import is still a dependency).  The
rules, with the layers of :data:`LAYERS` (lowest first; the ROS-free libraries also never load rclpy,
tests/static/test_pure_core.py):

* **no cycle** among the modules of the workspace;
* **no upward or sideways import**: a module imports only modules of its own unit (the longest
  prefix of :data:`LAYERS` that names it) or of a unit in a lower layer; two units in one layer
  (planning and estimation, say) do not import each other;
* **a controller never imports another controller's module**: composition is the registry's
  (``cartpend_control.registry``), which builds the parts and passes them in;
* **no private name crosses a module boundary**: nothing imports ``_name`` from another project module
  nor reads ``module._name`` of one (here, in tests/ and in bench/).

Each rule is checked on the real tree and, so that the checker itself can fail, on a small planted
tree (``test_the_checker_finds_*``).
"""
from __future__ import annotations

import ast
import pathlib
from dataclasses import dataclass

ROOT = pathlib.Path(__file__).resolve().parents[2]
SRC = ROOT / "ros2_ws" / "src"

#: unit (module prefix) -> layer; a module belongs to the longest prefix that names it
LAYERS: dict[str, int] = {
    "cartpend_ros": 0,                      # both nodes' ROS glue: depends on no other cartpend package
    "cartpend_sim.schema": 0,
    "cartpend_sim.model": 1,
    "cartpend_sim.integrate": 2,
    "cartpend_sim.urdf": 2,
    "cartpend_sim": 3,                      # the simulator's ROS-free core (config, core, scheduling)
    "cartpend_sim.nodes": 5,
    "cartpend_control.base": 10,            # the controller interface
    "cartpend_control.metrics": 10,
    "cartpend_control.numerics": 10,        # the CasADi model, code generation, the cache
    "cartpend_control.design": 11,          # LQR, TVLQR, energy, region of attraction
    "cartpend_control.planning": 12,        # plans as data, the planners
    "cartpend_control.estimation": 12,      # prediction, Kalman filter, identification
    "cartpend_control.mpc": 13,             # the tracking MPC problem
    "cartpend_control.controllers": 14,     # one module per controller: see ISOLATED
    "cartpend_control.registry": 15,        # the one place controllers are composed
    "cartpend_control.controller_config": 15,
    "cartpend_control.controller_core": 16,
    "cartpend_control.nodes": 17,
    "cartpend_control": 17,                 # the package itself
    "cartpend_bringup": 20,
}
#: units whose modules must not import each other
ISOLATED = ("cartpend_control.controllers",)


@dataclass(frozen=True)
class Edge:
    source: str       # importing module
    target: str       # imported module (of the workspace)
    name: str         # the name taken from it ("" for a plain module import)
    line: int


def workspace_modules(src: pathlib.Path) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every Python package of the workspace (setup.py, tests out)."""
    out = {}
    for pkg in sorted(p for p in src.iterdir() if (p / "package.xml").exists()):
        for path in sorted(pkg.rglob("*.py")):
            rel = path.relative_to(pkg)
            if rel.parts[0] in ("setup.py", "test", "tests") or "build" in rel.parts:
                continue
            parts = list(rel.with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            if parts:
                out[".".join(parts)] = path
    return out


def _resolve(name: str, modules) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(module: str, path: pathlib.Path, modules) -> list[Edge]:
    """Every import of a workspace module by ``module`` (function-level ones included)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    edges = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name, modules)
                if target:
                    edges.append(Edge(module, target, "", node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            for alias in node.names:
                full = f"{origin}.{alias.name}"
                if full in modules:                           # from package import module
                    edges.append(Edge(module, full, "", node.lineno))
                    continue
                target = _resolve(origin, modules)
                if target:
                    edges.append(Edge(module, target, alias.name, node.lineno))
    return edges


def unit_of(module: str) -> str:
    best = ""
    for unit in LAYERS:
        if (module == unit or module.startswith(unit + ".")) and len(unit) > len(best):
            best = unit
    if not best:
        raise AssertionError(f"{module} belongs to no unit of LAYERS: add it there")
    return best


def layering_violations(edges) -> list[str]:
    out = []
    for e in edges:
        if e.target == e.source:
            continue
        us, ut = unit_of(e.source), unit_of(e.target)
        if us in ISOLATED and ut == us and e.source != e.target:
            out.append(f"{e.source}:{e.line} imports {e.target}: a controller never imports another "
                       "controller's module (compose in cartpend_control.registry)")
        elif us != ut and not LAYERS[ut] < LAYERS[us]:
            out.append(f"{e.source}:{e.line} imports {e.target} ({ut}, layer {LAYERS[ut]}) from {us} "
                       f"(layer {LAYERS[us]}): imports go downwards only")
    return out


def cycles(edges) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        if e.source != e.target:
            graph.setdefault(e.source, set()).add(e.target)
            graph.setdefault(e.target, set())
    index, low, stack, on, found = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _shown(path: pathlib.Path) -> str:
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return path.name


def private_names(files, modules) -> list[str]:
    """``from m import _x`` and ``m._x`` of a workspace module ``m`` other than the file's own."""
    out = []
    for path, own in files:
        tree = ast.parse(path.read_text(), str(path))
        package = own.rpartition(".")[0] if own else ""
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = (own if path.name == "__init__.py" else package).split(".")
                    origin = ".".join(base[:len(base) - (node.level - 1)] + ([node.module] if node.module else []))
                else:
                    origin = node.module or ""
                if not origin.startswith("cartpend"):
                    continue
                for alias in node.names:
                    full = f"{origin}.{alias.name}"
                    if full in modules:
                        aliases[alias.asname or alias.name] = full
                    elif alias.name.startswith("_") and _resolve(origin, modules) != own:
                        out.append(f"{_shown(path)}:{node.lineno} imports {alias.name} from {origin}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("cartpend") and alias.asname:
                        aliases[alias.asname] = alias.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and aliases[node.value.id] != own):
                out.append(f"{_shown(path)}:{node.lineno} reads {node.value.id}.{node.attr}")
    return out


# ---- the real tree -------------------------------------------------------------------------------

def _edges():
    modules = workspace_modules(SRC)
    return modules, [e for m, p in modules.items() for e in imports_of(m, p, modules)]


def test_the_workspace_has_no_import_cycle():
    _, edges = _edges()
    assert cycles(edges) == []


def test_imports_go_downwards_and_controllers_do_not_import_each_other():
    modules, edges = _edges()
    assert {"cartpend_control.controllers.trajopt", "cartpend_control.planning.plan",
            "cartpend_control.registry"} <= set(modules)            # the tree the rules are about
    assert layering_violations(edges) == []


def test_no_private_name_crosses_a_module_boundary():
    modules, _ = _edges()
    files = [(p, m) for m, p in modules.items()]
    files += [(p, "") for folder in ("tests", "bench") for p in sorted((ROOT / folder).rglob("*.py"))]
    assert private_names(files, modules) == []


# ---- the checker on a planted tree ---------------------------------------------------------------

def _plant(tmp_path, files: dict[str, str]) -> pathlib.Path:
    src = tmp_path / "src"
    for pkg in {f.split("/")[0] for f in files}:
        (src / pkg).mkdir(parents=True, exist_ok=True)
        (src / pkg / "package.xml").write_text("<package/>")
    for rel, text in files.items():
        path = src / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return src


def test_the_checker_finds_a_cycle_an_upward_import_and_a_controller_importing_another(tmp_path):
    src = _plant(tmp_path, {
        "cartpend_control/cartpend_control/__init__.py": "",
        "cartpend_control/cartpend_control/base.py": "def f():\n    from .design import lti\n",
        "cartpend_control/cartpend_control/design/__init__.py": "",
        "cartpend_control/cartpend_control/design/lti.py": "from .. import base\n",
        "cartpend_control/cartpend_control/controllers/__init__.py": "",
        "cartpend_control/cartpend_control/controllers/a.py": "from .b import B\n",
        "cartpend_control/cartpend_control/controllers/b.py": "B = 1\n",
    })
    modules = workspace_modules(src)
    edges = [e for m, p in modules.items() for e in imports_of(m, p, modules)]
    assert cycles(edges) == [["cartpend_control.base", "cartpend_control.design.lti"]]
    found = layering_violations(edges)
    assert any("base:2 imports cartpend_control.design.lti" in v for v in found)       # upward, in a function
    assert any("controllers.a:1 imports cartpend_control.controllers.b" in v for v in found)
    assert not any("design.lti" in v.split(" imports ")[0] for v in found)           # downward is fine


def test_the_checker_finds_private_names(tmp_path):
    src = _plant(tmp_path, {
        "cartpend_sim/cartpend_sim/__init__.py": "",
        "cartpend_sim/cartpend_sim/a.py": "_hidden = 1\n",
        "cartpend_sim/cartpend_sim/b.py": "from .a import _hidden\nfrom . import a\nx = a._hidden\n",
    })
    modules = workspace_modules(src)
    files = [(p, m) for m, p in modules.items()]
    found = private_names(files, modules)
    assert len(found) == 2 and "imports _hidden" in found[0] and "reads a._hidden" in found[1]


# ---- sizes: a module a reader can hold in mind ---------------------------------------------------

#: lines; a module that outgrows this is split by job (the nodes stay far below: see the next test)
MAX_MODULE_LINES = 600
#: lines of the simulator node: it translates messages, parameters and timers, nothing more
MAX_SIMULATOR_NODE_LINES = 400


def test_no_module_of_the_workspace_is_over_600_lines():
    modules = workspace_modules(SRC)
    long = {m: n for m, p in modules.items() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}


def test_the_simulator_node_stays_thin():
    path = SRC / "cartpend_sim" / "cartpend_sim" / "nodes" / "simulator.py"
    assert len(path.read_text().splitlines()) <= MAX_SIMULATOR_NODE_LINES
