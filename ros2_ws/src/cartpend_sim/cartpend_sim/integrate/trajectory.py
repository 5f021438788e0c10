"""The result of :func:`cartpend_sim.integrate.simulate.simulate`: a sampled trajectory, and its CSV.

The CSV layout (``t,q1,q2,q3,q1d,q2d,q3d``, one row per output sample, full precision) is the one
the offline command line writes (``cartpend simulate --csv``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["CSV_HEADER", "IntegrationError", "Trajectory"]

CSV_HEADER = "t,q1,q2,q3,q1d,q2d,q3d"


class IntegrationError(RuntimeError):
    """The solver gave up (for example, step size underflow) with a finite state."""


@dataclass
class Trajectory:
    """A sampled trajectory.

    Attributes
    ----------
    t : ndarray (n,)
        Sample times k dt_out, s, from 0 to t_final inclusive.
    x : ndarray (n, 6)
        States [q1 m, q2 rad, q3 rad, q1' m/s, q2' rad/s, q3' rad/s].
    force : ndarray (n,)
        Actuator force on the cart at each sample, after force_limit, N (the
        held command for a closed loop; the end-stop force is not included).
    method : str
        Integration method used (``DOP853``, ``rk4``, ...).
    nfev : int
        Number of right-hand-side evaluations.
    contact : ndarray (n,) of bool or None
        Cart beyond an end stop (|q1| > half_length) at each sample; None
        without end stops.
    contact_onsets : tuple of float
        Times (s) the cart hit an end stop (event times for the adaptive
        methods, the end of the first step in contact for rk4).
    rtol, atol, dt, max_step : float or None
        Solver settings used (None where they do not apply).
    default : bool
        True if this is the accurate default method.
    """

    t: np.ndarray
    x: np.ndarray
    force: np.ndarray
    method: str
    nfev: int
    contact: Optional[np.ndarray] = None
    contact_onsets: tuple = ()
    rtol: Optional[float] = None
    atol: Optional[float] = None
    dt: Optional[float] = None
    max_step: Optional[float] = None
    default: bool = False

    @property
    def q(self) -> np.ndarray:
        """Positions (n, 3): m, rad, rad."""
        return self.x[:, :3]

    @property
    def qd(self) -> np.ndarray:
        """Velocities (n, 3): m/s, rad/s, rad/s."""
        return self.x[:, 3:]

    def describe_method(self) -> str:
        """For example ``DOP853 (default) rtol=1e-10 atol=1e-10 max_step=0.0422 s``."""
        parts = [self.method + (" (default)" if self.default else "")]
        if self.rtol is not None:
            parts.append(f"rtol={self.rtol:g} atol={self.atol:g}")
        if self.max_step is not None and math.isfinite(self.max_step):
            parts.append(f"max_step={self.max_step:.3g} s")
        if self.dt is not None:
            parts.append(f"dt={self.dt:g} s")
        return " ".join(parts)

    def to_csv(self, path) -> None:
        """Write ``t,q1,q2,q3,q1d,q2d,q3d`` rows, one per sample, at full precision (repr).

        ``path`` is a file name or an open text file.
        """
        lines = [CSV_HEADER]
        for ti, xi in zip(self.t.tolist(), self.x.tolist()):
            lines.append(",".join(repr(float(v)) for v in (ti, *xi)))
        text = "\n".join(lines) + "\n"
        if hasattr(path, "write"):
            path.write(text)
        else:
            Path(path).write_text(text)
