"""The parameter names a ROS 2 command line gives a node, read without rclpy.

rclpy has no public accessor for the parameter overrides of a node, and none that tells the names given to
one node from those given to every node (``/**``).  The nodes need both, only to refuse names they do not
have: an unknown ``plant.*`` name wherever it was given, and any unknown name given to the node alone (a
typo such as ``forse_limit`` in its own section of a params file), since a typo must not pass silently.
:func:`given_names` reads them from the arguments after ``--ros-args``: ``-p`` and the sections of each
``--params-file`` (read by :func:`cartpend_sim.model.params.load_ros_params`, the library's reader of
those files).
"""
from __future__ import annotations

import sys

from .model.params import load_ros_params

__all__ = ["given_names"]


def given_names(node_name: str, args: list[str] | None = None, *, shared: bool = True) -> list[str]:
    """The parameter names the command line gives node ``node_name``: ``-p name:=value`` (and
    ``-p node_name:name:=value``) and the ``/**`` and ``node_name`` sections of each ``--params-file``
    (``shared=False``: without the ``/**`` sections, i.e. the names meant for this node alone).

    Raises
    ------
    ParameterError
        For a params file that cannot be read as one (the message names it).
    """
    argv = list(sys.argv if args is None else args)
    names, inside, i = [], False, 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--ros-args":
            inside = True
        elif tok == "--":
            inside = False
        elif inside and tok in ("-p", "--param") and i + 1 < len(argv):
            i += 1
            target, _, _ = argv[i].partition(":=")
            node, sep, name = target.rpartition(":")
            if not sep or node.lstrip("/") == node_name:
                names.append(name)
        elif inside and tok == "--params-file" and i + 1 < len(argv):
            i += 1
            names.extend(load_ros_params(argv[i], [node_name], missing_ok=True, shared=shared))
        i += 1
    return names
