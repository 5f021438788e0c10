"""Where numba keeps the compiled kernels, and a cache that cannot be used costing one line, not a traceback.

numba (``@njit(cache=True)``) caches each kernel next to its source (``__pycache__``), else in a user
directory, keyed by the source file's time stamp and size and by numba's version, so that an edited
kernel compiles anew.  Two cases would end in a traceback instead:

* **nowhere to write** (a read-only checkout and home): numba refuses to decorate a cached function
  (``RuntimeError: cannot cache function``) when the module is imported.  :func:`ensure_writable`
  then points numba at ``$CARTPEND_CACHE_DIR/numba`` (``~/.cache/cartpend/numba``), else at a
  temporary directory for this process (one line: it compiles at every start);
* **a corrupted index** (``*.nbi``, a file numba unpickles at the first call): :func:`ensure_writable`
  removes the index files of the module that do not read back (one line each), and numba compiles
  those kernels again.

Every module with cached kernels calls :func:`ensure_writable` with its ``__file__`` before its first
``@njit``.  :func:`note` is the one-line report every cache of the project uses.  No rclpy.
"""
from __future__ import annotations

import os
import pickle
import sys
import tempfile
from pathlib import Path

__all__ = ["compiled_here", "ensure_writable", "note", "numba_cache_dir"]

#: the lines :func:`note` has written in this process (each is written once)
_NOTED: set[str] = set()
#: source directories already checked in this process
_CHECKED: set[str] = set()


def note(text: str) -> None:
    """One line ``cartpend cache: <text>`` on stderr, once per process (a node's log shows it)."""
    if text not in _NOTED:
        _NOTED.add(text)
        print(f"cartpend cache: {text}", file=sys.stderr, flush=True)


def _writable(folder: Path) -> bool:
    """True if a file can be made in ``folder`` (created if missing); a real try, not permission bits
    (root passes those everywhere)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
        return True
    except OSError:
        return False


def numba_cache_dir() -> Path:
    """The project's directory for numba's cache when the source tree is read-only."""
    env = os.environ.get("CARTPEND_CACHE_DIR")
    return (Path(env) if env else Path.home() / ".cache" / "cartpend") / "numba"


def _index_reads(path: Path) -> bool:
    """True if ``path`` (a numba ``.nbi``) reads back as numba writes it: a pickled version, then a
    pickled (stamp, overloads) pair."""
    try:
        with open(path, "rb") as fh:
            pickle.load(fh)
            stamp, overloads = pickle.loads(fh.read())
        return isinstance(overloads, dict)
    except Exception:  # noqa: BLE001 - whatever a damaged pickle raises
        return False


def _drop_corrupted(folder: Path, stem: str) -> None:
    for index in folder.glob(f"{stem}.*.nbi"):
        if not _index_reads(index):
            try:
                index.unlink()
                note(f"{index} is corrupted: removed, its kernels compile again")
            except OSError as exc:
                note(f"{index} is corrupted and cannot be removed ({exc.strerror or exc})")


def ensure_writable(source_file: str) -> None:
    """Make sure numba can cache the kernels of the module ``source_file`` (module doc)."""
    import numba

    src = Path(source_file).resolve()
    if str(src) in _CHECKED:
        return
    _CHECKED.add(str(src))
    configured = getattr(numba.config, "CACHE_DIR", "")
    if configured:
        folder = Path(configured)
        if not _writable(folder):
            tmp = Path(tempfile.mkdtemp(prefix="cartpend-numba-"))
            note(f"numba's cache directory {folder} cannot be written: compiling into {tmp} for this process")
            numba.config.CACHE_DIR = str(tmp)
        return
    in_tree = src.parent / "__pycache__"
    if _writable(in_tree):
        _drop_corrupted(in_tree, src.stem)
        return
    folder = numba_cache_dir()
    if not _writable(folder):
        tmp = Path(tempfile.mkdtemp(prefix="cartpend-numba-"))
        note(f"neither {in_tree} nor {folder} can be written: compiled kernels go to {tmp} for this "
             "process, so each start compiles them (seconds; set CARTPEND_CACHE_DIR to a writable directory)")
        folder = tmp
    numba.config.CACHE_DIR = str(folder)


def compiled_here(prefixes=("cartpend_sim", "cartpend_control")) -> int:
    """Signatures numba compiled in this process (instead of loading them from its cache), over the
    kernels of the modules named by ``prefixes`` that are imported (setup's cache check)."""
    import numba.core.registry as reg

    n = 0
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(tuple(prefixes)):
            continue
        for obj in vars(mod).values():
            if isinstance(obj, reg.CPUDispatcher):
                n += sum(obj.stats.cache_misses.values())
    return n
