"""Find the preset configuration files ``config/<name>.yaml`` of cartpend_bringup.

A preset is a standard ROS 2 parameter file (a ``/**:`` section with ``ros__parameters``) that configures
the simulator, the controller and the offline command line alike.
"""
from __future__ import annotations

import pathlib

PACKAGE = "cartpend_bringup"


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
    """Path of the preset file ``config/<name>.yaml``.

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


def load_preset(name: str, node_names=()):
    """The plant and the flat parameters of preset ``name``.

    Parameters
    ----------
    name : str
        Preset name (``config/<name>.yaml``), e.g. ``"lab"``.
    node_names : iterable of str, optional
        Node sections that override ``/**`` (see ``cartpend_sim.model.params.load_ros_params``).

    Returns
    -------
    plant : cartpend_sim.model.params.PlantParams
        The ``plant.*`` parameters of the preset.
    flat : dict
        Every parameter of the preset as a flat dict with dotted names (``plant.cart_mass``,
        ``force_limit``, ``rail_length``, ...; SI units as in docs/model.md).

    Raises
    ------
    ValueError
        If there is no preset of that name (cartpend_sim's ParameterError, a ValueError, if the
        file is not a valid parameter file).
    """
    from cartpend_sim.model.params import PlantParams, load_ros_params

    flat = load_ros_params(preset_path(name), node_names)
    return PlantParams.from_ros_params(flat), flat
