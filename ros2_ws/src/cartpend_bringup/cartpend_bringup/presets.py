"""Find the preset configuration files ``config/<name>.yaml`` of cartpend_bringup.

A preset is a standard ROS 2 parameter file: ``plant.*`` under ``/**`` (every node reads it), the
simulator's settings under ``/**/simulator`` and the controller's under ``/**/controller`` (each node
reads ``/**`` and its own section).  A preset may be an *overlay* on another, holding only what differs:
its line ``# cartpend-overlay-on: <base>`` names the base preset (or a ``.yaml`` path relative to the
file), and it is loaded after the base, as several ``--params-file`` arguments are for a node
(:func:`preset_files`, :func:`params_file_args`).  The offline command line reads the same files.
"""
from __future__ import annotations

import pathlib

PACKAGE = "cartpend_bringup"
#: the line of an overlay preset that names its base
OVERLAY_MARK = "# cartpend-overlay-on:"
#: the node sections of a preset, in the order a flat view of the whole preset merges them
NODE_SECTIONS = ("simulator", "controller")


def config_dir() -> pathlib.Path:
    """Directory holding the preset YAML files.

    The installed ``share/cartpend_bringup/config`` when ament_index_python finds the package,
    else the source tree's ``config/`` next to this module's package directory.
    """
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        pass
    else:
        try:
            installed = pathlib.Path(get_package_share_directory(PACKAGE)) / "config"
        except (PackageNotFoundError, ValueError, LookupError):
            installed = None
        if installed is not None and installed.is_dir():
            return installed
    return pathlib.Path(__file__).resolve().parent.parent / "config"


def available_presets() -> list[str]:
    """Names of the available presets, sorted."""
    directory = config_dir()
    if not directory.is_dir():
        return []
    return sorted(p.stem for p in directory.glob("*.yaml"))


def preset_path(name: str) -> pathlib.Path:
    """Path of the preset file ``config/<name>.yaml`` (an overlay's own file: see :func:`preset_files`).

    Raises
    ------
    ValueError
        If there is no preset of that name; the message lists the valid names.
    """
    names = available_presets()
    if name not in names:
        raise ValueError(
            f"unknown preset {name!r}: valid presets are "
            f"{', '.join(names) or '(none found in ' + str(config_dir()) + ')'}"
        )
    return config_dir() / f"{name}.yaml"


def overlay_base(path) -> pathlib.Path | None:
    """The base file an overlay parameter file names on its ``# cartpend-overlay-on:`` line, or None."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return None                 # the loader reports an unreadable file
    for line in text.splitlines():
        if line.startswith(OVERLAY_MARK):
            base = line[len(OVERLAY_MARK):].strip()
            return (path.parent / base) if base.endswith(".yaml") else preset_path(base)
    return None


def files_of(path) -> list[pathlib.Path]:
    """The parameter files to load for ``path``, bases first (``[path]`` for a file that is no overlay).

    Raises
    ------
    ValueError
        For an overlay chain that loops or names an unknown preset.
    """
    chain = [pathlib.Path(path)]
    while (base := overlay_base(chain[0])) is not None:
        if any(base.resolve() == p.resolve() for p in chain):
            raise ValueError(f"{chain[-1]}: the overlay chain loops at {base}")
        chain.insert(0, base)
    return chain


def preset_files(name: str) -> list[pathlib.Path]:
    """The files of preset ``name``, bases first: ``[lab.yaml, lab_nmpc.yaml]`` for ``lab_nmpc``."""
    return files_of(preset_path(name))


def params_file_args(files) -> list[str]:
    """``["--params-file", f1, "--params-file", f2, ...]`` for a node's ``--ros-args``."""
    return [a for f in files for a in ("--params-file", str(f))]


def load_preset(name: str, node_names=None):
    """The plant and the flat parameters of preset ``name`` (its bases first, for an overlay).

    Parameters
    ----------
    name : str
        Preset name (``config/<name>.yaml``), e.g. ``"lab"``.
    node_names : iterable of str, optional
        Node sections read over ``/**`` (see ``cartpend_sim.model.params.load_ros_params``); ``()``: only
        ``/**``.  Default: every node section (simulator, then controller), the whole preset.

    Returns
    -------
    plant : cartpend_sim.model.params.PlantParams
        The ``plant.*`` parameters of the preset.
    flat : dict
        The parameters as a flat dict with dotted names (``plant.cart_mass``, ``force_limit``,
        ``rail_length``, ...; SI units as in docs/parameters.md).

    Raises
    ------
    ValueError
        If there is no preset of that name (cartpend_sim's ParameterError, a ValueError, if the
        file is not a valid parameter file).
    """
    from cartpend_sim.model.params import PlantParams, load_params_files

    flat = load_params_files(preset_files(name), NODE_SECTIONS if node_names is None else node_names)
    return PlantParams.from_ros_params(flat), flat
