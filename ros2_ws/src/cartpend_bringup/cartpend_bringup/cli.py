"""The ``cartpend`` command line: the everyday ROS tools for people without the ``ros2`` tool, and more.

Subcommands (``cartpend COMMAND --help`` for each):
  simulate      offline simulation without ROS (``cartpend_bringup.simulate_cli``)
  run           run a node: ``cartpend run sim|control [--ros-args ...]`` (as ``ros2 run`` would)
  echo          print a topic as text or CSV
  record        record topics into a rosbag2 (MCAP) bag
  plot          plot a bag or CSV run (states, force, energy, phase portraits)
  animate       animated GIF of a bag or CSV run
  view          live view of the cart and pendulum from the topics (a matplotlib window, or --screenshot)
  demo          the main job: swing-up and balance over ROS topics, bag, plots, summary
  check-driver  conformance check of a running node against the driver contract
  presets       list the preset configuration files

Every command keeps ROS discovery on this machine unless ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set.
Bad arguments give a one-line error and exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from cartpend_bringup import presets

#: `cartpend run` targets: name -> (package, executable, module with main)
NODES = {
    "sim": ("cartpend_sim", "simulator", "cartpend_sim.nodes.simulator"),
    "control": ("cartpend_control", "controller", "cartpend_control.nodes.controller"),
}
NODE_ALIASES = {"simulator": "sim", "controller": "control"}


def _lazy(module: str, attr: str = "main"):
    """A handler that imports ``module`` only when the command runs (keeps ``cartpend --help`` fast)."""
    def handler(argv: list[str]) -> int:
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            print(f"cartpend: {module} is not available ({exc}); run 'make setup' and '. ./env.sh'",
                  file=sys.stderr)
            return 1
        return int(getattr(mod, attr)(argv) or 0)
    return handler


def _simulate(argv: list[str]) -> int:
    # the offline command line lives in cartpend_bringup.simulate_cli (older trees: cartpend_sim.integrate.cli)
    candidates = ("cartpend_bringup.simulate_cli", "cartpend_sim.integrate.cli")
    for module in candidates:
        try:
            simulate_main = importlib.import_module(module).main
            break
        except ModuleNotFoundError as exc:
            if exc.name not in (module, module.rsplit(".", 1)[0]):
                raise  # a real missing dependency of the simulate command: show it
    else:
        print("cartpend simulate: not available yet (no cartpend_bringup.simulate_cli)", file=sys.stderr)
        return 2
    return int(simulate_main(argv) or 0)


def node_executable(package: str, executable: str) -> str | None:
    """Path of an installed node executable (``<prefix>/lib/<package>/<exe>``, as ros2 run finds it),
    else the ``executable`` on PATH, else None."""
    try:
        from ament_index_python.packages import get_package_prefix
        path = os.path.join(get_package_prefix(package), "lib", package, executable)
        if os.access(path, os.X_OK):
            return path
    except Exception:
        pass
    import shutil
    return shutil.which(executable)


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="cartpend run",
        description="Run a cartpend node, as 'ros2 run' would: everything after the node name is passed "
                    "to it, e.g. 'cartpend run sim --ros-args --params-file lab.yaml -p mode:=lockstep'.")
    parser.add_argument("node", choices=sorted(NODES) + sorted(NODE_ALIASES),
                        help="sim (cartpend_sim simulator) or control (cartpend_control controller)")
    parser.add_argument("node_args", nargs=argparse.REMAINDER, metavar="...",
                        help="arguments of the node (--ros-args ...)")
    if argv and argv[0] in ("-h", "--help"):
        parser.parse_args(argv)
    if not argv:
        parser.error("the node to run is required: sim or control")
    args = parser.parse_args(argv[:1])
    rest = argv[1:]
    package, executable, module = NODES[NODE_ALIASES.get(args.node, args.node)]
    path = node_executable(package, executable)
    if path is not None:
        os.execv(path, [path, *rest])   # does not return
    # not installed as an executable: run its main in this process
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        print(f"cartpend run: the {executable} node is not available ({exc})", file=sys.stderr)
        return 1
    sys.argv = [executable, *rest]
    return int(mod.main() or 0)


def _presets(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="cartpend presets", description="List the preset configuration files.")
    parser.add_argument("--path", action="store_true", help="print the file path of each preset")
    args = parser.parse_args(argv)
    for name in presets.available_presets():
        print(f"{name}\t{presets.preset_path(name)}" if args.path else name)
    return 0


COMMANDS = {
    "simulate": (_simulate, "simulate the plant offline (no ROS); see 'cartpend simulate --help'"),
    "run": (_run, "run a node (sim | control) with --ros-args, as 'ros2 run' would"),
    "echo": (_lazy("cartpend_bringup.echo"), "print the messages of a topic (text or --csv)"),
    "record": (_lazy("cartpend_bringup.record"), "record topics into a rosbag2 (MCAP) bag until Ctrl-C"),
    "plot": (_lazy("cartpend_bringup.plotting"), "plot a bag or CSV: states, force, energy, phase portraits"),
    "animate": (_lazy("cartpend_bringup.animate"), "animated GIF of the cart and pendulum of a bag or CSV"),
    "view": (_lazy("cartpend_bringup.view"),
             "live view of the cart and pendulum from joint_states (window, or --screenshot FILE.png)"),
    "demo": (_lazy("cartpend_bringup.demo"), "the main job: swing-up and balance over ROS topics, bag, plots"),
    "check-driver": (_lazy("cartpend_bringup.check_driver"),
                     "check a running simulator or cart driver against the driver contract"),
    "presets": (_presets, "list the preset configuration files"),
    "plan": (_lazy("cartpend_bringup.plan_cli"),
             "minimum-time swing-up plan of a preset: T, margins, CSV and plot; docs/swingup.md"),
    "evaluate": (_lazy("cartpend_bringup.evaluate"),
                 "robustness campaign of controllers (offline; in process or on Dask); docs/evaluate.md"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cartpend",
        description="Cart double pendulum: offline simulation, ROS 2 tools (run, echo, record, plot, "
                    "animate, check-driver) and the demo.",
        epilog="'cartpend COMMAND --help' describes each command.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        # each subcommand parses its own arguments
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Hard rule: nothing we start sends discovery traffic off this machine unless the user opened it.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = build_parser()
    if not argv or argv[0] not in COMMANDS:
        # argparse prints the help, or a short error for an unknown command (exit 2)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
    handler, _ = COMMANDS[argv[0]]
    try:
        return handler(argv[1:])
    except KeyboardInterrupt:
        print(f"cartpend {argv[0]}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0


if __name__ == "__main__":
    sys.exit(main())
