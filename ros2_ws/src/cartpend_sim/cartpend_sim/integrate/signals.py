r"""Open-loop force signals f(t) on the cart, in N, for ``simulate``.

Every signal is a callable ``f(t)``: a float for a scalar t (s), an array for
an array of times (vectorised), and reports ``discontinuities``, the times (s)
where f or its first derivative jumps, so that an adaptive integrator can
restart there instead of stepping over them.

Signals (t in s, f in N)

* ``Constant(value)``:                    f = value
* ``Step(value, time)``:                  f = 0 for t < time, value for t >= time
* ``Sine(amplitude, omega, phase=0)``:     f = A sin(W t + P)   (W in rad/s, P in rad)
* ``Chirp(amplitude, f0, f1, duration)``: a linear frequency sweep from f0 to f1 (Hz)
  over [0, T]; the instantaneous frequency is f0 + (f1 - f0) t / T, so the phase is

      phi(t) = 2 pi (f0 t + (f1 - f0) t^2 / (2 T)),   f = A sin(phi(t))  for 0 <= t < T,

  and f = 0 from T on (and before 0).
* ``Samples(t, f)``: linear interpolation of samples (t_i, f_i), held at the
  first and last value outside [t_0, t_n]; read from a CSV file by
  ``Samples.from_csv``.

At a discontinuity a signal takes the value after the jump (right-continuous),
so that a segment that starts there sees the new value.

``parse_force_spec`` turns the command line's SPEC strings (docs/cli.md, "Offline command line")
(``constant:value=F``, ``step:value=F,time=T``, ``sine:amplitude=A,omega=W[,phase=P]``,
``chirp:amplitude=A,f0=F0,f1=F1,duration=T``, ``csv:PATH``) into these signals.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..schema import Param

__all__ = [
    "ForceSignal",
    "Constant",
    "Step",
    "Sine",
    "Chirp",
    "Samples",
    "parse_force_spec",
    "FORCE_SPEC_HELP",
    "SIGNAL_PARAMS",
]

#: One-line summary of the SPEC grammar, for error messages and --help.
FORCE_SPEC_HELP = (
    "constant:value=F | step:value=F,time=T | sine:amplitude=A,omega=W[,phase=P] | "
    "chirp:amplitude=A,f0=F0,f1=F1,duration=T | csv:PATH "
    "(F, A in N; T, duration in s; W in rad/s; P in rad; F0, F1 in Hz; PATH a CSV file of t,f samples)"
)


#: The values of each kind of signal as entries of the parameter schema (unit, rule; the default None marks
#: a required key): the constructors and ``parse_force_spec`` check them with its one validator.
SIGNAL_PARAMS: dict[str, dict[str, Param]] = {
    "constant": {"value": Param(None, "N", "the force")},
    "step": {"value": Param(None, "N", "the force from the step on"), "time": Param(None, "s", "time of the step")},
    "sine": {"amplitude": Param(None, "N", "amplitude"), "omega": Param(None, "rad/s", "angular frequency"),
             "phase": Param(0.0, "rad", "phase at t = 0")},
    "chirp": {"amplitude": Param(None, "N", "amplitude"),
              "f0": Param(None, "Hz", "frequency at t = 0", low=0.0),
              "f1": Param(None, "Hz", "frequency at t = duration", low=0.0),
              "duration": Param(None, "s", "length of the sweep", low=0.0, low_open=True)},
}


def _check_fields(signal, kind: str) -> None:
    """Replace each value of a (frozen) signal by its entry's checked value (ParameterError names it)."""
    for name, spec in SIGNAL_PARAMS[kind].items():
        object.__setattr__(signal, name, spec.check(f"{kind} {name}", getattr(signal, name)))


class ForceSignal:
    """Base class: ``f(t)`` in N for t in s, scalar or array.

    Subclasses implement ``_eval(t: ndarray) -> ndarray`` and may give a faster
    ``_scalar(t: float) -> float``.  At a discontinuity the value is the one
    after the jump (right-continuous).
    """

    #: times (s) where f or df/dt is discontinuous, sorted
    discontinuities: tuple[float, ...] = ()

    def __call__(self, t):
        if np.ndim(t) == 0:
            return self._scalar(float(t))
        return self._eval(np.asarray(t, dtype=float))

    def _scalar(self, t: float) -> float:
        return float(self._eval(np.asarray(t, dtype=float)))

    def _eval(self, t: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class Constant(ForceSignal):
    """f(t) = value (N)."""

    value: float

    def __post_init__(self):
        _check_fields(self, "constant")

    def _scalar(self, t):
        return self.value

    def _eval(self, t):
        return np.full(t.shape, self.value)


@dataclass(frozen=True)
class Step(ForceSignal):
    """f(t) = 0 for t < time, value (N) for t >= time (s)."""

    value: float
    time: float
    discontinuities: tuple[float, ...] = field(init=False, default=())

    def __post_init__(self):
        _check_fields(self, "step")
        object.__setattr__(self, "discontinuities", (self.time,))

    def _scalar(self, t):
        return self.value if t >= self.time else 0.0

    def _eval(self, t):
        return np.where(t >= self.time, self.value, 0.0)


@dataclass(frozen=True)
class Sine(ForceSignal):
    """f(t) = amplitude sin(omega t + phase): N, rad/s, rad."""

    amplitude: float
    omega: float
    phase: float = 0.0

    def __post_init__(self):
        _check_fields(self, "sine")

    def _scalar(self, t):
        return self.amplitude * math.sin(self.omega * t + self.phase)

    def _eval(self, t):
        return self.amplitude * np.sin(self.omega * t + self.phase)


@dataclass(frozen=True)
class Chirp(ForceSignal):
    """Linear frequency sweep from f0 to f1 (Hz) over [0, duration] s, amplitude in N.

    f = A sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T))) for 0 <= t < T, else 0; the
    instantaneous frequency (1/2 pi) dphi/dt = f0 + (f1 - f0) t / T goes from f0
    at t = 0 to f1 at t = T.
    """

    amplitude: float
    f0: float
    f1: float
    duration: float
    discontinuities: tuple[float, ...] = field(init=False, default=())

    def __post_init__(self):
        _check_fields(self, "chirp")
        object.__setattr__(self, "discontinuities", (self.duration,))

    def phase(self, t):
        """phi(t) = 2 pi (f0 t + (f1 - f0) t^2 / (2 T)), rad."""
        return 2.0 * np.pi * (self.f0 * t + (self.f1 - self.f0) * t * t / (2.0 * self.duration))

    def _scalar(self, t):
        if 0.0 <= t < self.duration:
            return self.amplitude * math.sin(float(self.phase(t)))
        return 0.0

    def _eval(self, t):
        inside = (t >= 0.0) & (t < self.duration)
        return np.where(inside, self.amplitude * np.sin(self.phase(t)), 0.0)


class Samples(ForceSignal):
    """Linear interpolation of samples (t_i s, f_i N), held at the ends.

    Parameters
    ----------
    t, f : array_like (n,)
        Sample times, finite and strictly increasing, and forces, finite; n >= 1.
    source : str, optional
        Where the samples come from (a file name), for messages.
    """

    def __init__(self, t, f, source: str = "samples"):
        t = np.asarray(t, dtype=float).ravel()
        f = np.asarray(f, dtype=float).ravel()
        if t.size == 0 or t.shape != f.shape:
            raise ValueError(
                f"{source}: need the same number (>= 1) of times and forces, got {t.size} and {f.size}")
        bad = np.flatnonzero(~np.isfinite(t) | ~np.isfinite(f))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{source}: sample {i + 1} (t = {t[i]!r}, f = {f[i]!r}) is not finite; "
                             "times (s) and forces (N) must be finite numbers")
        steps = np.diff(t)
        if steps.size and not np.all(steps > 0):
            i = int(np.flatnonzero(~(steps > 0))[0])
            raise ValueError(f"{source}: sample times must be strictly increasing, but sample {i + 2} "
                             f"has t = {t[i + 1]!r} s after t = {t[i]!r} s")
        self.t = t
        self.f = f
        self.source = source
        self.discontinuities = tuple(float(v) for v in t)

    def __repr__(self):
        return f"Samples({self.source}, n={self.t.size}, t in [{self.t[0]:g}, {self.t[-1]:g}] s)"

    def _eval(self, t):
        return np.interp(t, self.t, self.f)

    def _scalar(self, t):
        return float(np.interp(t, self.t, self.f))

    @classmethod
    def from_csv(cls, path) -> "Samples":
        """Read samples from a CSV file: two columns t (s), f (N), with an optional header row
        (for example ``t,f``).

        Raises
        ------
        ValueError
            If a row does not have two numbers, or the times are not finite and
            strictly increasing.
        OSError
            If the file cannot be read.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise OSError(f"cannot read force samples {path}: {exc.strerror or exc}") from None
        ts, fs = [], []
        first = True
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
            cells = [c.strip() for c in row]
            if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
                continue
            if len(cells) != 2:
                raise ValueError(f"{path}:{lineno}: expected two columns t,f, got {len(cells)}: {row!r}")
            try:
                tv, fv = float(cells[0]), float(cells[1])
            except ValueError:
                if first:  # a header row, for example "t,f"
                    first = False
                    continue
                raise ValueError(f"{path}:{lineno}: expected two numbers t (s), f (N), got {row!r}") from None
            first = False
            ts.append(tv)
            fs.append(fv)
        if not ts:
            raise ValueError(f"{path}: no samples; expected rows of t (s), f (N), optionally after a header t,f")
        return cls(ts, fs, source=str(path))


_CLASSES = {"constant": Constant, "step": Step, "sine": Sine, "chirp": Chirp}


def parse_force_spec(spec: str) -> ForceSignal:
    """Build a force signal from a SPEC string of the command line.

    Parameters
    ----------
    spec : str
        ``constant:value=F``, ``step:value=F,time=T``, ``sine:amplitude=A,omega=W[,phase=P]``,
        ``chirp:amplitude=A,f0=F0,f1=F1,duration=T`` or ``csv:PATH``
        (N, s, rad/s, rad, Hz as in the module docstring).

    Raises
    ------
    ValueError
        On an unknown kind, an unknown, repeated or missing key, or a value
        that is not a finite number; the message says what is allowed.
    """
    if not isinstance(spec, str):
        raise ValueError(f"force SPEC must be a string, got {spec!r}; allowed: {FORCE_SPEC_HELP}")
    kind, sep, rest = spec.strip().partition(":")
    kind = kind.strip().lower()
    if kind == "csv":
        path = rest.strip()
        if not path:
            raise ValueError(f"force SPEC {spec!r}: csv needs a file name, as in csv:PATH")
        return Samples.from_csv(path)
    if kind not in _CLASSES:
        raise ValueError(f"unknown force kind {kind!r} in SPEC {spec!r}; allowed: {FORCE_SPEC_HELP}")
    entries = SIGNAL_PARAMS[kind]
    required = [k for k, p in entries.items() if p.default is None]
    optional = {k: p.default for k, p in entries.items() if p.default is not None}
    allowed = ", ".join(list(required) + [f"{k} (optional)" for k in optional])
    values: dict[str, float] = {}
    for item in rest.split(",") if rest.strip() else []:
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"force SPEC {spec!r}: expected key=value, got {item!r}; {kind} takes {allowed}")
        if key not in required and key not in optional:
            raise ValueError(f"force SPEC {spec!r}: unknown key {key!r} for {kind}; {kind} takes {allowed}")
        if key in values:
            raise ValueError(f"force SPEC {spec!r}: key {key!r} given twice")
        try:
            v = float(raw)
        except ValueError:
            raise ValueError(f"force SPEC {spec!r}: {key} must be a finite number, got {raw.strip()!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"force SPEC {spec!r}: {key} must be a finite number, got {raw.strip()!r}")
        values[key] = v
    missing = [k for k in required if k not in values]
    if missing:
        raise ValueError(f"force SPEC {spec!r}: missing {', '.join(missing)}; {kind} takes {allowed}")
    try:
        return _CLASSES[kind](**values)     # the entries' rules (f0 >= 0 Hz, duration > 0 s, ...)
    except ValueError as exc:
        raise ValueError(f"force SPEC {spec!r}: {exc}") from None
