"""Tests of workbench/native.py (the C compiler and the kernel cache) and of the back-ends'
fallback when no compiler works."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from conftest import kernel_unavailable

from workbench.native import CompilerUnavailable, compile_library

SOURCE = "double twice(double x) { return 2.0 * x; }\n"


def test_compile_library_builds_once_and_caches(tmp_path, monkeypatch):
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path))
    try:
        lib = compile_library(SOURCE, prefix="t")
    except CompilerUnavailable as exc:
        kernel_unavailable(f"{exc}")
    assert lib.parent == tmp_path and lib.name.startswith("t_")
    f = ctypes.CDLL(str(lib)).twice
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
    assert f(1.25) == 2.5
    mtime = lib.stat().st_mtime_ns
    assert compile_library(SOURCE, prefix="t") == lib and lib.stat().st_mtime_ns == mtime  # cache hit
    assert compile_library(SOURCE + "\n", prefix="t") != lib                               # new source, new library
    assert not list(tmp_path.glob(".build-*")) and not list(tmp_path.glob("tmp*")), "no build folders left behind"


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path))
    with pytest.raises(CompilerUnavailable, match="not found"):
        compile_library(SOURCE, cc="/nonexistent/cc")


def test_broken_source_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path))
    try:
        compile_library(SOURCE, prefix="ok")
    except CompilerUnavailable as exc:
        kernel_unavailable(f"{exc}")
    with pytest.raises(CompilerUnavailable, match="failed"):
        compile_library("this is not C", prefix="bad")


def test_drmpc_falls_back_to_casadi_without_a_compiler(tmp_path, monkeypatch):
    """No compiler: DRMPC's SQP uses the reference evaluation (CasADi + numpy), says why in
    its manifest, warns if "c" was asked for, and still solves."""
    from solvers import drmpc
    from workbench import AttackSpec, Problem, Timing, simulate

    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    drmpc.CACHE.clear()
    try:
        p = Problem(robots=2, timing=Timing(duration=0.1), attack=AttackSpec(model="linear", probability=0.5))
        with pytest.warns(RuntimeWarning, match="kernel = 'c' unavailable"):
            c = drmpc.DRMPCController(kernel="c")
            c.reset(p, np.random.default_rng(0))
        kernel = c.manifest()["kernel"]
        assert kernel["requested"] == "c" and kernel["used"] == "reference" and "not found" in kernel["note"]
        traj = simulate(p, c, np.random.default_rng(1))
        assert traj.status == "ok" and c.summary()["solver_failures"] == 0
    finally:
        drmpc.CACHE.clear()


def test_fallback_directory_trusted_only_if_private(tmp_path):
    """The fallback cache lives in the world-writable temporary directory: a library there is
    loaded only if the directory is this user's and nobody else can write to it."""
    from workbench.native import _private

    d = tmp_path / "cache"
    d.mkdir()
    d.chmod(0o700)
    assert _private(d)
    d.chmod(0o777)
    assert not _private(d)          # anyone could have planted a library
    d.chmod(0o720)
    assert not _private(d)          # group-writable
    (tmp_path / "file").write_text("")
    assert not _private(tmp_path / "file") and not _private(tmp_path / "missing")
    link = tmp_path / "link"
    link.symlink_to(d)
    assert not _private(link)       # lstat: a symlink is not the directory
