r"""Compiled (numba) fast path of the plant: right-hand side and RK4 stepping.

The equations are the one body of :mod:`cartpend_sim.model.equations` (closed-form H,
Coriolis vector C(q, q') q', gravity, viscous friction, joint springs, H q'' solved by a
closed-form LDL^T factorisation, no inverse), the same functions the numpy model
:mod:`cartpend_sim.model.dynamics` evaluates, registered with numba and inlined here into scalar
code so that the hot loops allocate nothing; the RK4 step and rail end-stop law are those of
:mod:`cartpend_sim.integrate.stepper`.  The numpy modules stay the reference:
``tests/unit/test_fast.py`` checks this module against them to ~1e-12 (the differences are ~1e-15:
rounding).  numba is a required dependency: the simulator, the controllers' predictions and the
benchmarks run on these kernels.

Kernels for one state use libm's sin and cos.  The batch kernels copy blocks
of rows into structure-of-arrays scratch and use a sin/cos of their own
(``_sincos``: branch-free, within 1 ulp of 1) so that the compiler turns the
loop over rows into SIMD code, several rows per instruction (about 3x faster
than libm per core); a batch row therefore equals the one-state result to
~1e-16 relative, not bit for bit.

Everything works on one plant described by a small float64 vector of lumped
constants, built by :func:`pack`; states are x = [q1, q2, q3, q1', q2', q3']
(m, rad, rad, m/s, rad/s, rad/s) and the force is the horizontal actuator
force on the cart (N), held constant over a step.

Kernels (``numba.njit(cache=True)``, compiled on first call and cached on
disk next to this file)::

    rhs(packed, x, force, out)                       x' for one state, into out (6,)
    rhs_batch(packed, X, forces, out)                the same for X (N, 6), in parallel
    rhs_batch_serial(packed, X, forces, out)         the same on one thread
    rk4_step(packed, x, force, h) -> x_next          one classical RK4 step
    rk4_step_batch(packed, X, forces, h, out)        one step of every row, in parallel
    rk4_step_batch_serial(packed, X, forces, h, out) the same on one thread
    rk4_trajectory(packed, x0, force, h, n_steps)    (n_steps + 1, 6) states

For other compiled code (the controllers' kernels): ``unpack(packed)`` gives the constants as a
tuple ``c`` once per call, and ``rk4_scalar(c, x0, ..., x5, force, h)`` is one RK4 step on six
scalars (no allocation).

The batch kernels use ``numba.prange``; the number of threads is numba's,
i.e. ``NUMBA_NUM_THREADS`` (default: the number of cores) or
``numba.set_num_threads``.  :class:`FastPlant` is a thin, checked wrapper.
"""
from __future__ import annotations

import math
import os

import numpy as np
from numba import njit, prange
from numba.extending import register_jitable

from . import equations as eq
from .params import PlantParams
from .jit_cache import ensure_writable

ensure_writable(__file__)     # numba's cache: usable, or one line (jit_cache)

__all__ = [
    "PACKED_SIZE",
    "pack",
    "rhs",
    "rhs_batch",
    "rhs_batch_serial",
    "rk4_step",
    "rk4_step_batch",
    "rk4_step_batch_serial",
    "rk4_trajectory",
    "sincos_batch",
    "TRIG_LIMIT",
    "FastPlant",
    "unpack",
    "rk4_scalar",
]

# The kernels inline the one body of the equations (equations.py): registered here so that
# compiled code can call those plain-Python functions.
for _name in ("mass_matrix", "coriolis_vector", "gravity_vector", "friction_spring",
              "applied_force", "ldl_solve", "accel"):
    register_jitable(inline="always")(getattr(eq, _name))


def _cache_follows_equations():
    """numba's disk cache is keyed by this file's time stamp only, not by the equations it
    inlines: when equations.py is newer than this file, touch this file so that the cached kernels
    are recompiled instead of silently keeping the old equations."""
    here, body = os.path.realpath(__file__), os.path.realpath(eq.__file__)
    try:
        if os.stat(body).st_mtime > os.stat(here).st_mtime:
            os.utime(here)
    except OSError:          # a read-only install: its cache was made from the installed files
        pass


_cache_follows_equations()

# Layout of the packed constants (indices into the vector made by ``pack``).
_M, _P1, _P2, _J1, _J2, _X = 0, 1, 2, 3, 4, 5      # lumped mass properties (see MassProperties)
_G = 6                                             # gravity, m/s^2
_BC, _BA, _BB = 7, 8, 9                            # viscous frictions beta_C, beta_A, beta_B
_KA, _KB = 10, 11                                  # joint stiffnesses k_A, k_B, N m/rad
_STOPS, _HALF, _KSTOP, _CSTOP = 12, 13, 14, 15     # end stops: flag, half_length m, N/m, N s/m
PACKED_SIZE = 16


def pack(p: PlantParams, end_stops=None) -> np.ndarray:
    """The plant's constants as the float64 vector the kernels take.

    Parameters
    ----------
    p : PlantParams
        The plant.
    end_stops : EndStops or None
        Optional rail end stops (:class:`cartpend_sim.integrate.stepper.EndStops`,
        or anything with ``half_length`` (m), ``stiffness`` (N/m) and
        ``damping`` (N s/m)); None for a rail without stops.

    Returns
    -------
    numpy.ndarray, shape (PACKED_SIZE,)
        [M, P1, P2, J1, J2, X, G, beta_C, beta_A, beta_B, k_A, k_B,
        has_stops (0 or 1), half_length, stop stiffness, stop damping].
    """
    if not isinstance(p, PlantParams):
        raise TypeError(f"pack needs a PlantParams, got {type(p).__name__}")
    out = np.zeros(PACKED_SIZE)
    out[:_STOPS] = p.lumped                        # the order of equations.constants
    if end_stops is not None:
        vals = []
        for name in ("half_length", "stiffness", "damping"):
            v = getattr(end_stops, name, None)
            if v is None or not (math.isfinite(float(v)) and float(v) > 0.0):
                raise ValueError(f"end_stops.{name} must be a finite number > 0, got {v!r}")
            vals.append(float(v))
        out[_STOPS] = 1.0
        out[[_HALF, _KSTOP, _CSTOP]] = vals
    return out


# ----------------------------------------------------------------------------------------------
# sin and cos for the batch kernels.  libm's sin/cos are scalar calls that keep the loops over
# rows from being vectorised, so the batch kernels use their own branch-free sin/cos: reduction of
# x to y = x - j pi/2 in [-pi/4, pi/4] (Cody-Waite, pi/2 split in three parts; j C1 and j C2 are
# exact for |j| < 2^23, |x| < 1.3e7), then the Taylor series of sin y to y^17 and of cos y to
# y^16, whose truncation errors (< 2e-18) are far below the rounding of a double.  Within 1 ulp
# of 1 for |x| < TRIG_LIMIT (checked in tests/unit/test_fast.py against numpy); rows whose angle
# is larger (stage angles then stay far below 1.3e7) are redone with libm.

def _pio2_parts():
    from decimal import Decimal, getcontext
    from fractions import Fraction

    getcontext().prec = 70
    pio2 = Fraction(Decimal("3.141592653589793238462643383279502884197169399375105820974944592307816"))
    pio2 /= 2

    def head(fr, bits):            # fr > 0 rounded down to `bits` significant bits
        m, e = math.frexp(float(fr))
        return math.ldexp(math.floor(m * 2.0**bits) / 2.0**bits, e)

    c1 = head(pio2, 30)
    c2 = head(pio2 - Fraction(c1), 30)
    c3 = float(pio2 - Fraction(c1) - Fraction(c2))
    return float(1 / pio2), c1, c2, c3


_TWO_OVER_PI, _PIO2_1, _PIO2_2, _PIO2_3 = _pio2_parts()
_S1, _S2, _S3, _S4, _S5, _S6, _S7, _S8 = ((-1.0) ** k / math.factorial(2 * k + 1) for k in range(1, 9))
_C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8 = ((-1.0) ** k / math.factorial(2 * k) for k in range(1, 9))
TRIG_LIMIT = 1.0e6     # rad: |angle| from which the kernels use libm's sin/cos


@njit(cache=True, inline="always", error_model="numpy")
def _sincos(x):
    """(sin x, cos x) for |x| < TRIG_LIMIT; NaN for NaN and +-inf."""
    j = np.floor(x * _TWO_OVER_PI + 0.5)
    y = ((x - j * _PIO2_1) - j * _PIO2_2) - j * _PIO2_3
    # the two polynomials in z = y^2, by Estrin's scheme (shorter dependency chains than Horner)
    z = y * y
    z2 = z * z
    z4 = z2 * z2
    ps = ((_S1 + z * _S2) + z2 * (_S3 + z * _S4)) + z4 * ((_S5 + z * _S6) + z2 * (_S7 + z * _S8))
    pc = ((_C1 + z * _C2) + z2 * (_C3 + z * _C4)) + z4 * ((_C5 + z * _C6) + z2 * (_C7 + z * _C8))
    s = y + (y * z) * ps
    c = 1.0 + z * pc
    quadrant = j - 4.0 * np.floor(j * 0.25)          # 0, 1, 2, 3 (NaN for NaN or inf)
    odd = quadrant == 1.0 or quadrant == 3.0
    sn = c if odd else s
    cs = s if odd else c
    sn = -sn if quadrant >= 2.0 else sn
    cs = -cs if (quadrant == 1.0 or quadrant == 2.0) else cs
    return sn, cs


@njit(cache=True)
def sincos_batch(x, s, c):
    """The kernels' (sin x, cos x) for an array x, into s and c (exposed for its test)."""
    for i in range(x.shape[0]):
        if abs(x[i]) < TRIG_LIMIT:
            s[i], c[i] = _sincos(x[i])
        else:
            s[i], c[i] = math.sin(x[i]), math.cos(x[i])


# ----------------------------------------------------------------------------------------------
# The equations for one state.  Operation order follows the numpy reference (dynamics.py,
# stepper.py) so that the two agree to rounding.

@njit(cache=True, inline="always", error_model="numpy")
def unpack(pk):
    """The packed vector as a tuple of scalars (read once per kernel call, outside the loops)."""
    if pk.shape[0] != PACKED_SIZE:
        raise ValueError("packed constants must have shape (16,): build them with fast.pack(p)")
    return (pk[_M], pk[_P1], pk[_P2], pk[_J1], pk[_J2], pk[_X], pk[_G], pk[_BC], pk[_BA], pk[_BB],
            pk[_KA], pk[_KB], pk[_STOPS] != 0.0, pk[_HALF], pk[_KSTOP], pk[_CSTOP])


@njit(cache=True, inline="always", error_model="numpy")
def _small(a, b):
    """True if both angles (rad) are in the range of the kernels' own sin/cos."""
    return abs(a) < TRIG_LIMIT and abs(b) < TRIG_LIMIT


@njit(cache=True, inline="always", error_model="numpy")
def _accel(c, q1, q2, q3, v1, v2, v3, f, own_trig):
    """q'' (3 scalars) for one state and actuator force f (N), end stops included.

    ``own_trig``: use ``_sincos`` (True) or libm.  Branch-free apart from that flag, so that the
    batch loops vectorise.  The equations are :func:`.equations.accel`, inlined.
    """
    stops, half, kstop, cstop = c[12], c[13], c[14], c[15]
    # EndStops.force: F = -sign(q1) max(0, k d + c sign(q1) q1') when d = |q1| - half > 0
    d = abs(q1) - half
    s = 1.0 if q1 > 0.0 else -1.0
    push = kstop * d + cstop * s * v1
    f = f + (-s * push if (stops and d > 0.0 and push > 0.0) else 0.0)
    if own_trig:
        s2, c2 = _sincos(q2)
        s3, c3 = _sincos(q3)
    else:
        s2, c2, s3, c3 = math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3)
    # sin/cos of q2 + q3 by the addition theorems (a few ulp from sin(q2 + q3))
    s23 = s2 * c3 + c2 * s3
    c23 = c2 * c3 - s2 * s3
    return eq.accel(c, q2, q3, s2, c2, s3, c3, s23, c23, v1, v2, v3, f)


@njit(cache=True, error_model="numpy")
def _accel_scalar(c, q1, q2, q3, v1, v2, v3, f):
    """``_accel`` with libm sin/cos, compiled once for all scalar paths.

    One state at a time is latency-bound, and there libm is faster than ``_sincos``.
    """
    return _accel(c, q1, q2, q3, v1, v2, v3, f, False)


@njit(cache=True, error_model="numpy")
def rk4_scalar(c, x0, x1, x2, x3, x4, x5, f, h):
    """One classical RK4 step (force held), 6 scalars in, 6 out; the stepper's operation order."""
    hh = 0.5 * h
    a0, a1, a2 = _accel_scalar(c, x0, x1, x2, x3, x4, x5, f)
    k10, k11, k12, k13, k14, k15 = x3, x4, x5, a0, a1, a2
    y0, y1, y2 = x0 + hh * k10, x1 + hh * k11, x2 + hh * k12
    y3, y4, y5 = x3 + hh * k13, x4 + hh * k14, x5 + hh * k15
    a0, a1, a2 = _accel_scalar(c, y0, y1, y2, y3, y4, y5, f)
    k20, k21, k22, k23, k24, k25 = y3, y4, y5, a0, a1, a2
    y0, y1, y2 = x0 + hh * k20, x1 + hh * k21, x2 + hh * k22
    y3, y4, y5 = x3 + hh * k23, x4 + hh * k24, x5 + hh * k25
    a0, a1, a2 = _accel_scalar(c, y0, y1, y2, y3, y4, y5, f)
    k30, k31, k32, k33, k34, k35 = y3, y4, y5, a0, a1, a2
    y0, y1, y2 = x0 + h * k30, x1 + h * k31, x2 + h * k32
    y3, y4, y5 = x3 + h * k33, x4 + h * k34, x5 + h * k35
    a0, a1, a2 = _accel_scalar(c, y0, y1, y2, y3, y4, y5, f)
    k40, k41, k42, k43, k44, k45 = y3, y4, y5, a0, a1, a2
    w = h / 6.0
    return (x0 + w * (k10 + 2.0 * k20 + 2.0 * k30 + k40),
            x1 + w * (k11 + 2.0 * k21 + 2.0 * k31 + k41),
            x2 + w * (k12 + 2.0 * k22 + 2.0 * k32 + k42),
            x3 + w * (k13 + 2.0 * k23 + 2.0 * k33 + k43),
            x4 + w * (k14 + 2.0 * k24 + 2.0 * k34 + k44),
            x5 + w * (k15 + 2.0 * k25 + 2.0 * k35 + k45))


# ----------------------------------------------------------------------------------------------
# Blocks of a batch, in structure-of-arrays scratch (one row of ``buf`` per quantity) so that the
# compiler vectorises the loops across rows (SIMD).  The RK4 stages are separate loops with the
# same arithmetic, in the same order, as ``rk4_scalar``, so a row differs from the one-state result only
# through ``_sincos`` (~1e-16).  Rows with an angle beyond TRIG_LIMIT are redone with ``rk4_scalar``
# itself.  All input is read before out is written, so out = X is safe.

_BLOCK = 128
# rows of the scratch buffer
_X0, _Y0, _S0, _A0, _F = 0, 6, 12, 18, 21
_NBUF = 22


@njit(cache=True, error_model="numpy")
def _accel_rows(c, buf, m):
    """buf[_A0:_A0+3, :m] = q'' of the states buf[_Y0:_Y0+6, :m] with forces buf[_F]."""
    q1, q2, q3, v1, v2, v3 = buf[_Y0], buf[_Y0 + 1], buf[_Y0 + 2], buf[_Y0 + 3], buf[_Y0 + 4], buf[_Y0 + 5]
    f, a1, a2, a3 = buf[_F], buf[_A0], buf[_A0 + 1], buf[_A0 + 2]
    for i in range(m):                     # the vectorised loop
        a1[i], a2[i], a3[i] = _accel(c, q1[i], q2[i], q3[i], v1[i], v2[i], v3[i], f[i], True)


@njit(cache=True, error_model="numpy")
def _load(X, F, lo, m, buf):
    for i in range(m):
        r = lo + i
        for j in range(6):
            buf[_X0 + j, i] = X[r, j]
            buf[_Y0 + j, i] = X[r, j]
        buf[_F, i] = F[r]


@njit(cache=True, error_model="numpy")
def _rk4_block(c, X, F, h, out, lo, hi):
    """One RK4 step of rows lo..hi-1 of X into out."""
    m = hi - lo
    buf = np.empty((_NBUF, m))
    _load(X, F, lo, m, buf)
    hh = 0.5 * h
    for stage in range(4):
        _accel_rows(c, buf, m)                          # a of the stage state y (y = x first)
        step = hh if stage < 2 else h
        for j in range(6):
            # k_j of this stage: velocity of y for the positions, a for the velocities; the
            # positions (j < 3) are updated first, while y still holds this stage's velocities
            kj = buf[_Y0 + 3 + j] if j < 3 else buf[_A0 + j - 3]
            sj, xj, yj = buf[_S0 + j], buf[_X0 + j], buf[_Y0 + j]
            if stage == 0:                              # s = k1 + 2 k2 + 2 k3 + k4, in this order
                for i in range(m):
                    sj[i] = kj[i]
            elif stage == 3:
                for i in range(m):
                    sj[i] = sj[i] + kj[i]
            else:
                for i in range(m):
                    sj[i] = sj[i] + 2.0 * kj[i]
            if stage < 3:                               # the next stage's state
                for i in range(m):
                    yj[i] = xj[i] + step * kj[i]
    w = h / 6.0
    for j in range(6):
        sj, xj = buf[_S0 + j], buf[_X0 + j]
        for i in range(m):
            sj[i] = xj[i] + w * sj[i]
    for i in range(m):
        if not _small(buf[_X0 + 1, i], buf[_X0 + 2, i]):
            r = rk4_scalar(c, buf[_X0, i], buf[_X0 + 1, i], buf[_X0 + 2, i], buf[_X0 + 3, i],
                     buf[_X0 + 4, i], buf[_X0 + 5, i], buf[_F, i], h)
            for j in range(6):
                buf[_S0 + j, i] = r[j]
    for i in range(m):
        for j in range(6):
            out[lo + i, j] = buf[_S0 + j, i]


@njit(cache=True, error_model="numpy")
def _rhs_block(c, X, F, out, lo, hi):
    """State derivatives of rows lo..hi-1 of X into out."""
    m = hi - lo
    buf = np.empty((_NBUF, m))
    _load(X, F, lo, m, buf)
    _accel_rows(c, buf, m)
    for i in range(m):
        if not _small(buf[_X0 + 1, i], buf[_X0 + 2, i]):
            buf[_A0, i], buf[_A0 + 1, i], buf[_A0 + 2, i] = _accel_scalar(
                c, buf[_X0, i], buf[_X0 + 1, i], buf[_X0 + 2, i], buf[_X0 + 3, i],
                buf[_X0 + 4, i], buf[_X0 + 5, i], buf[_F, i])
    for i in range(m):
        for j in range(3):
            out[lo + i, j] = buf[_X0 + 3 + j, i]
            out[lo + i, 3 + j] = buf[_A0 + j, i]


@njit(cache=True)
def _check_batch(X, forces, out):
    n = X.shape[0]
    if X.shape[1] != 6 or out.shape[0] != n or out.shape[1] != 6 or forces.shape[0] != n:
        raise ValueError("X and out must have shape (N, 6) and forces shape (N,)")


# ----------------------------------------------------------------------------------------------
# Public kernels

@njit(cache=True, error_model="numpy")
def rhs(packed, x, force, out):
    """x' = [q', q''] for one state x (6,) and cart force (N), written into out (6,).

    End stops are included when ``packed`` has them.  Shapes are checked;
    arrays must be float64.
    """
    c = unpack(packed)
    if x.shape[0] != 6 or out.shape[0] != 6:
        raise ValueError("x and out must have shape (6,)")
    a0, a1, a2 = _accel_scalar(c, x[0], x[1], x[2], x[3], x[4], x[5], force)
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = a0
    out[4] = a1
    out[5] = a2


@njit(cache=True, parallel=True, error_model="numpy")
def rhs_batch(packed, X, forces, out):
    """x' for every row of X (N, 6) with forces (N,) (N), into out (N, 6); parallel."""
    c = unpack(packed)
    _check_batch(X, forces, out)
    n = X.shape[0]
    nblocks = (n + _BLOCK - 1) // _BLOCK
    for b in prange(nblocks):
        _rhs_block(c, X, forces, out, b * _BLOCK, min(n, (b + 1) * _BLOCK))


@njit(cache=True, error_model="numpy")
def rhs_batch_serial(packed, X, forces, out):
    """``rhs_batch`` on one thread (cheaper for small batches)."""
    c = unpack(packed)
    _check_batch(X, forces, out)
    n = X.shape[0]
    for lo in range(0, n, _BLOCK):
        _rhs_block(c, X, forces, out, lo, min(n, lo + _BLOCK))


@njit(cache=True, error_model="numpy")
def rk4_step(packed, x, force, h):
    """One classical RK4 step of length h (s) from x (6,), force (N) held; returns a new (6,)."""
    c = unpack(packed)
    if x.shape[0] != 6:
        raise ValueError("x must have shape (6,)")
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = rk4_scalar(
        c, x[0], x[1], x[2], x[3], x[4], x[5], force, h)
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def rk4_step_batch(packed, X, forces, h, out):
    """One RK4 step (h in s) of every row of X (N, 6), forces (N,) in N, into out (N, 6).

    Rows are independent: blocks of rows run in parallel (numba prange), each vectorised.
    ``out`` may be ``X`` itself.
    """
    c = unpack(packed)
    _check_batch(X, forces, out)
    n = X.shape[0]
    nblocks = (n + _BLOCK - 1) // _BLOCK
    for b in prange(nblocks):
        _rk4_block(c, X, forces, h, out, b * _BLOCK, min(n, (b + 1) * _BLOCK))


@njit(cache=True, error_model="numpy")
def rk4_step_batch_serial(packed, X, forces, h, out):
    """``rk4_step_batch`` on one thread (cheaper for small batches)."""
    c = unpack(packed)
    _check_batch(X, forces, out)
    n = X.shape[0]
    for lo in range(0, n, _BLOCK):
        _rk4_block(c, X, forces, h, out, lo, min(n, lo + _BLOCK))


@njit(cache=True, error_model="numpy")
def _trajectory(packed, x0, forces, h, n_steps):
    c = unpack(packed)
    if x0.shape[0] != 6:
        raise ValueError("x0 must have shape (6,)")
    if forces.shape[0] != 1 and forces.shape[0] != n_steps:
        raise ValueError("force must be a scalar or have shape (n_steps,)")
    out = np.empty((n_steps + 1, 6))
    x0_, x1, x2, x3, x4, x5 = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5]
    out[0, 0], out[0, 1], out[0, 2], out[0, 3], out[0, 4], out[0, 5] = x0_, x1, x2, x3, x4, x5
    const = forces.shape[0] == 1
    for k in range(n_steps):
        f = forces[0] if const else forces[k]
        x0_, x1, x2, x3, x4, x5 = rk4_scalar(c, x0_, x1, x2, x3, x4, x5, f, h)
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2] = x0_, x1, x2
        out[k + 1, 3], out[k + 1, 4], out[k + 1, 5] = x3, x4, x5
    return out


def rk4_trajectory(packed, x0, force, h: float, n_steps: int) -> np.ndarray:
    """``n_steps`` RK4 steps of length h (s) from x0 (6,).

    Parameters
    ----------
    packed : numpy.ndarray
        From :func:`pack`.
    x0 : array_like, shape (6,)
        Initial state.
    force : float or array_like, shape (n_steps,)
        Cart force (N): constant, or the value held over each step.
    h : float
        Step, s.
    n_steps : int
        Number of steps (>= 0).

    Returns
    -------
    numpy.ndarray, shape (n_steps + 1, 6)
        The states at t = 0, h, ..., n_steps h; row 0 is x0.
    """
    n_steps = int(n_steps)
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    forces = np.ascontiguousarray(np.atleast_1d(np.asarray(force, dtype=np.float64)))
    if forces.ndim != 1 or forces.shape[0] not in (1, n_steps):
        raise ValueError(f"force must be a scalar or have shape ({n_steps},), got shape {np.shape(force)}")
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    return _trajectory(packed, x0, forces, float(h), n_steps)


# ----------------------------------------------------------------------------------------------

class FastPlant:
    """Checked convenience wrapper around the kernels for one plant.

    Parameters
    ----------
    p : PlantParams
        The plant.
    end_stops : EndStops or None
        Optional rail end stops (same contact law as the numpy stepper).
    serial_below : int
        ``step_batch`` and ``rhs_batch`` use the one-thread kernel for batches
        smaller than this.  One thread steps ~1e7 rows/s, so 16,384 rows are
        ~1.5 ms of work; below that, waking the other threads costs a large
        part of the gain, and on a machine with more runnable processes than
        cores a parallel call can wait a whole scheduler time slice (ms).

    Examples
    --------
    >>> fp = FastPlant(PlantParams())
    >>> x1 = fp.step([0, 0, np.pi / 4, 0, 0, 0], 0.0, 1e-3)
    """

    def __init__(self, p: PlantParams, end_stops=None, serial_below: int = 16384):
        self.params = p
        self.end_stops = end_stops
        self.packed = pack(p, end_stops)
        self.serial_below = int(serial_below)

    def rhs(self, x, force=0.0) -> np.ndarray:
        """x' (6,) for one state x (6,) and cart force (N)."""
        x = self._state(x)
        out = np.empty(6)
        rhs(self.packed, x, float(force), out)
        return out

    def rhs_batch(self, X, forces=0.0) -> np.ndarray:
        """x' (N, 6) for states X (N, 6) and forces scalar or (N,) (N)."""
        X, F = self._batch(X, forces)
        out = np.empty_like(X)
        kernel = rhs_batch_serial if X.shape[0] < self.serial_below else rhs_batch
        kernel(self.packed, X, F, out)
        return out

    def step(self, x, force, h: float) -> np.ndarray:
        """One RK4 step of length h (s) from state x (6,) with cart force (N) held."""
        return rk4_step(self.packed, self._state(x), float(force), float(h))

    def step_batch(self, X, forces, h: float, out=None) -> np.ndarray:
        """One RK4 step of every row of X (N, 6); forces scalar or (N,) (N).

        ``out`` (N, 6) float64 C-contiguous, may be X itself; a new array if None.
        """
        X, F = self._batch(X, forces)
        if out is None:
            out = np.empty_like(X)
        elif not (isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == X.shape
                  and out.flags.c_contiguous and out.flags.writeable):
            raise ValueError(f"out must be a writeable C-contiguous float64 array of shape {X.shape}")
        kernel = rk4_step_batch_serial if X.shape[0] < self.serial_below else rk4_step_batch
        kernel(self.packed, X, F, float(h), out)
        return out

    def trajectory(self, x0, force, h: float, n_steps: int) -> np.ndarray:
        """States (n_steps + 1, 6) of n_steps RK4 steps; see :func:`rk4_trajectory`."""
        return rk4_trajectory(self.packed, self._state(x0), force, h, n_steps)

    @staticmethod
    def _state(x) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (6,):
            raise ValueError(f"state must have shape (6,) = [q1 q2 q3 q1' q2' q3'], got {x.shape}")
        return x

    @staticmethod
    def _batch(X, forces):
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 6:
            raise ValueError(f"states must have shape (N, 6), got {X.shape}")
        F = np.asarray(forces, dtype=np.float64)
        if F.ndim == 0:
            F = np.full(X.shape[0], float(F))
        elif F.shape != (X.shape[0],):
            raise ValueError(f"forces must be a scalar or have shape ({X.shape[0]},), got {F.shape}")
        return X, np.ascontiguousarray(F)
