r"""CasADi Functions as compiled C, and zero-copy calls of them on numpy arrays.

* :func:`compile_function`: a Function generated as C, compiled with the system C compiler
  (``$CC``, ``cc`` or ``gcc``; ``-O2``) once and loaded as a CasADi ``external``; the shared object
  is cached under ``cache_dir()/nmpc_rti`` keyed by a SHA-256 of the generated source and of the
  compiler (its path and ``--version``), so that a changed plant, horizon, formulation or compiler
  compiles anew.  A cached object that does not load (corrupted, truncated) is compiled again; a
  cache directory that cannot be written compiles into a temporary one: one line on stderr each
  (:func:`cartpend_control.numerics.cache.note`), never an exception.  Used by ``nmpc_rti``'s preparation and by
  the identification's window.
* :class:`Buffered`: a Function called through its zero-copy buffer, bound once to numpy arrays
  (one per argument and result, column-major, :func:`fzeros`): a call costs microseconds instead of
  the tens of microseconds of CasADi's argument conversion.

No rclpy.
"""
from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from cartpend_sim.schema import ParameterError

from .cache import cache_dir, note

__all__ = ["CODE_VERSION", "Buffered", "c_compiler", "compiler_identity", "compile_function", "fzeros"]

#: bump when the generated code changes for reasons the source hash does not see
CODE_VERSION = "nmpc_rti/2"


def c_compiler() -> str | None:
    """The C compiler to use (``$CC``, ``cc`` or ``gcc`` on PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


@functools.lru_cache(maxsize=8)
def compiler_identity(cc: str) -> str:
    """What identifies the compiler ``cc`` in a cache key: its real path and the first line of its
    ``--version`` (empty if it does not answer)."""
    try:
        proc = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        first = (proc.stdout or proc.stderr).strip().splitlines()
        version = first[0] if first else ""
    except (OSError, subprocess.SubprocessError):
        version = ""
    return f"{os.path.realpath(cc)} {version}"


def _compile(cc: str, source: str, name: str, folder: Path, so: Path, label: str) -> None:
    """Compile ``source`` into ``so`` (atomically, through a temporary directory in ``folder``)."""
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(source)
        out = Path(tmp) / "out.so"
        proc = subprocess.run([cc, "-O2", "-fPIC", "-shared", "-o", str(out), str(c_file), "-lm"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise ParameterError(f"{label}.compiled: the C compiler {cc} failed on the generated "
                                 f"code: {proc.stderr.strip()[:300]}; set {label}.compiled: false")
        os.replace(out, so)


def _writable_folder(folder: Path) -> Path:
    """``folder`` if a file can be made in it, else a temporary directory (one line says so)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
        return folder
    except OSError as exc:
        tmp = Path(tempfile.mkdtemp(prefix="cartpend-code-"))
        note(f"cannot write {folder} ({exc.strerror or exc}): compiling into {tmp} for this process "
             "(set CARTPEND_CACHE_DIR to a writable directory)")
        return tmp


def compile_function(fn, label: str):
    """``fn`` (a casadi.Function) as C, compiled (-O2) and loaded as a CasADi ``external``; the shared
    object is cached under ``cache_dir()/nmpc_rti`` by the SHA-256 of the source and the compiler
    (module doc: an unusable cache is rebuilt or bypassed with one line).

    ``label``: the parameter prefix whose ``compiled`` setting asked for it (named in the errors).

    Raises
    ------
    ParameterError
        No C compiler, or the compiler failed (the message says to set ``<label>.compiled: false``).
    """
    import casadi as ca

    cc = c_compiler()
    if cc is None:
        raise ParameterError(f"{label}.compiled: true needs a C compiler (cc or gcc on PATH, or "
                             f"$CC); set {label}.compiled: false to evaluate in CasADi's virtual "
                             "machine (slower)")
    cg = ca.CodeGenerator(fn.name(), {"with_header": False})
    cg.add(fn)
    source = cg.dump()
    key = hashlib.sha256((CODE_VERSION + "\n" + compiler_identity(cc) + "\n" + source).encode()).hexdigest()[:24]
    folder = cache_dir() / "nmpc_rti"
    so = folder / f"{fn.name()}_{key}.so"
    if so.exists():
        try:
            return ca.external(fn.name(), str(so))
        except RuntimeError as exc:
            why = str(exc).strip().splitlines()[-1][:120] if str(exc).strip() else type(exc).__name__
            note(f"{so} does not load ({why}): compiling it again")
    folder = _writable_folder(folder)
    so = folder / so.name
    _compile(cc, source, fn.name(), folder, so, label)
    return ca.external(fn.name(), str(so))


def fzeros(*shape) -> np.ndarray:
    """A column-major array of zeros: an argument or result bound to a :class:`Buffered` call."""
    return np.zeros(shape, order="F")


class Buffered:
    """A CasADi Function called through its zero-copy buffer on numpy arrays (one per argument and
    result, column-major), so that a call costs microseconds.

    Write the inputs into the bound ``args`` arrays in place, then ``call()``; the results appear in
    the bound ``results`` arrays.
    """

    def __init__(self, fn, args: list[np.ndarray], results: list[np.ndarray]):
        self.fn = fn
        self.buffer, self.call = fn.buffer()
        for i, a in enumerate(args):
            if not (a.flags["F_CONTIGUOUS"] and a.size == fn.nnz_in(i)):
                raise ValueError(f"{fn.name()}: argument {i} must be a column-major array of "
                                 f"{fn.nnz_in(i)} entries (fzeros)")
            self.buffer.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, r in enumerate(results):
            if not (r.flags["F_CONTIGUOUS"] and r.size == fn.nnz_out(i)):
                raise ValueError(f"{fn.name()}: result {i} must be a column-major array of "
                                 f"{fn.nnz_out(i)} entries (fzeros)")
            self.buffer.set_res(i, memoryview(r.reshape(-1, order="F")))
        self._keep = (args, results)
