"""The on-disk caches when they cannot be used: a read-only (here: impossible) directory, a corrupted file.

Each of the project's caches (the solved plans, ``numerics.cache``; the compiled MPC code,
``numerics.codegen``; numba's kernels, ``cartpend_sim.model.jit_cache``) must then rebuild or bypass
with one line on stderr, never raise; a changed source or compiler must change the key.  A directory
"that cannot be written" is one below a regular file: that fails for root too (permission bits do not).
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from cartpend_control.numerics import cache, codegen
from cartpend_sim.model import jit_cache


@pytest.fixture
def unwritable(tmp_path):
    """A directory path that cannot be created (its parent is a regular file)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    return blocker / "cache"


def _lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("cartpend cache: ")]


def _fresh_notes(monkeypatch):
    monkeypatch.setattr(jit_cache, "_NOTED", set())


# ---- solved plans (.npz) ---------------------------------------------------------------------------

def test_plan_cache_in_an_unwritable_directory_is_bypassed_with_one_line(unwritable, capsys, monkeypatch):
    _fresh_notes(monkeypatch)
    path = unwritable / "plan.npz"
    assert cache.save_arrays(path, "k", {"x": np.arange(3.0)}) is False
    assert cache.save_arrays(unwritable / "other.npz", "k", {"x": np.arange(3.0)}) is False
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and str(unwritable) in lines[0] and "CARTPEND_CACHE_DIR" in lines[0]
    assert cache.load_arrays(path, "k") is None          # a miss, silently


@pytest.mark.parametrize("damage", ["garbage", "truncated", "other_key"])
def test_a_corrupted_plan_file_is_a_miss_with_one_line_and_is_rewritten(tmp_path, capsys, monkeypatch, damage):
    _fresh_notes(monkeypatch)
    path = tmp_path / "plan.npz"
    arrays = {"x": np.linspace(0.0, 1.0, 1000)}
    assert cache.save_arrays(path, "key", arrays)
    if damage == "garbage":
        path.write_bytes(b"not an npz at all")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:300])
    else:
        cache.save_arrays(path, "another key", arrays)
    assert cache.load_arrays(path, "key") is None
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and str(path) in lines[0] and "rebuilding" in lines[0]
    assert cache.save_arrays(path, "key", arrays)        # rewritten: usable again
    np.testing.assert_array_equal(cache.load_arrays(path, "key")["x"], arrays["x"])


def test_source_digest_follows_the_source(tmp_path, monkeypatch):
    mod = tmp_path / "cartpend_digest_probe.py"
    mod.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    first = cache.source_digest("cartpend_digest_probe", "json")
    assert first == cache.source_digest("cartpend_digest_probe", "json")
    mod.write_text("X = 2\n")
    assert cache.source_digest("cartpend_digest_probe", "json") != first
    assert cache.source_digest("no_such_module_anywhere") != first     # by name only, no error


def test_plan_keys_include_the_solvers_source():
    from cartpend_control.planning import references

    for code in (references.TRAJOPT_CODE, references.REPLAN_CODE):
        version, digest = code.split(" ")
        assert "/" in version and len(digest) == 16


# ---- compiled code (.so) ----------------------------------------------------------------------------

needs_cc = pytest.mark.skipif(codegen.c_compiler() is None, reason="no C compiler")


def _function():
    import casadi as ca
    x = ca.SX.sym("x", 2)
    return ca.Function("cartpend_cache_probe", [x], [ca.sin(x[0]) + x[1] ** 2])


def _so_files(folder):
    return sorted(p.name for p in (folder / "nmpc_rti").glob("*.so")) if (folder / "nmpc_rti").exists() else []


@needs_cc
def test_compiled_code_in_an_unwritable_directory_compiles_elsewhere_with_one_line(unwritable, capsys,
                                                                                   monkeypatch):
    _fresh_notes(monkeypatch)
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(unwritable))
    f = codegen.compile_function(_function(), "probe")
    assert float(f([0.5, 2.0])) == pytest.approx(np.sin(0.5) + 4.0)
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and str(unwritable / "nmpc_rti") in lines[0] and "compiling into" in lines[0]


@needs_cc
def test_a_corrupted_compiled_object_is_compiled_again_with_one_line(tmp_path, capsys, monkeypatch):
    _fresh_notes(monkeypatch)
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(tmp_path))
    codegen.compile_function(_function(), "probe")
    (so,) = (tmp_path / "nmpc_rti").glob("*.so")
    so.write_bytes(b"\x7fELF truncated")
    capsys.readouterr()
    f = codegen.compile_function(_function(), "probe")
    assert float(f([0.0, 3.0])) == pytest.approx(9.0)
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and str(so) in lines[0] and "compiling it again" in lines[0]
    assert so.stat().st_size > 1000                      # the cache holds a good object again


@needs_cc
def test_another_compiler_is_another_key(tmp_path, monkeypatch):
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(tmp_path))
    codegen.compile_function(_function(), "probe")
    first = _so_files(tmp_path)
    monkeypatch.setattr(codegen, "compiler_identity", lambda cc: "/usr/bin/other-cc 99.0")
    codegen.compile_function(_function(), "probe")
    second = _so_files(tmp_path)
    assert len(first) == 1 and len(second) == 2


def test_compiler_identity_names_the_compiler():
    cc = codegen.c_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    ident = codegen.compiler_identity(cc)
    assert ident.split(" ")[0].startswith("/") and len(ident.split(" ", 1)) == 2


# ---- numba's kernels ----------------------------------------------------------------------------------

@pytest.fixture
def numba_config(monkeypatch):
    import numba
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(jit_cache, "_CHECKED", set())
    _fresh_notes(monkeypatch)
    return numba.config


def test_numba_without_a_writable_directory_compiles_into_a_temporary_one_with_one_line(
        unwritable, numba_config, monkeypatch, capsys):
    source = unwritable.parent / "kernels.py"            # its __pycache__ cannot be made either
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(unwritable))
    jit_cache.ensure_writable(str(source))
    jit_cache.ensure_writable(str(source))
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cartpend-numba-" in lines[0] and "CARTPEND_CACHE_DIR" in lines[0]
    assert "cartpend-numba-" in numba_config.CACHE_DIR


def test_numba_with_a_read_only_tree_uses_the_project_cache_quietly(tmp_path, unwritable, numba_config,
                                                                   monkeypatch, capsys):
    monkeypatch.setenv("CARTPEND_CACHE_DIR", str(tmp_path / "cache"))
    jit_cache.ensure_writable(str(unwritable.parent / "kernels.py"))
    assert numba_config.CACHE_DIR == str(tmp_path / "cache" / "numba")
    assert not _lines(capsys.readouterr().err)


def test_a_corrupted_numba_index_is_removed_with_one_line_and_a_good_one_kept(tmp_path, numba_config,
                                                                              monkeypatch, capsys):
    import importlib

    pkg = tmp_path / "probe_pkg"
    pkg.mkdir()
    (pkg / "kernels_probe.py").write_text(
        "from numba import njit\n\n@njit(cache=True)\ndef twice(x):\n    return 2.0 * x\n")
    monkeypatch.syspath_prepend(str(pkg))
    mod = importlib.import_module("kernels_probe")
    try:
        assert mod.twice(2.0) == 4.0                   # compiled and cached: a real index
    finally:
        sys.modules.pop("kernels_probe", None)
    (good,) = (pkg / "__pycache__").glob("kernels_probe.*.nbi")
    bad = pkg / "__pycache__" / "kernels_probe.other-9.py311.nbi"
    bad.write_bytes(b"\x80\x04garbage")
    jit_cache.ensure_writable(str(pkg / "kernels_probe.py"))
    assert good.exists() and not bad.exists()
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 1 and str(bad) in lines[0] and "compile again" in lines[0]
