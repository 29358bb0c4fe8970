"""The compiled-kernel cache is trusted only after a check (``workbench.native``): a library is
loaded only if its folder and file are this user's and writable by nobody else, and its record
names its build and its sha256; anything else is rebuilt or refused with a note, never loaded
(a truncated library would kill the process with SIGBUS, a planted one run its constructor).
Compiles are bounded in time and a failed build names its cause."""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
import stat
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import kernel_unavailable

from workbench import native
from workbench.native import CompilerUnavailable, LibraryRejected, compile_library, load_library, record_path

SOURCE = "double twice(double x) { return 2.0 * x; }\n"
OTHER = "double thrice(double x) { return 3.0 * x; }\n"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A private cache folder and a private fallback, both under tmp_path; a compiler that works."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(folder))
    monkeypatch.setattr(native, "fallback_dir", lambda: tmp_path / "fallback")
    monkeypatch.setattr(native, "_HUNG", {})
    monkeypatch.setattr(native, "_REFUSED", set())
    try:
        compile_library(SOURCE, prefix="probe")
    except CompilerUnavailable as exc:
        kernel_unavailable(str(exc))
    return folder


def _twice(lib) -> float:
    f = load_library(lib).twice
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
    return f(1.25)


def _mode(p) -> int:
    return stat.S_IMODE(os.lstat(p).st_mode)


# ----------------------------------------------------------------------------- the record
def test_library_has_a_record_and_private_modes_whatever_the_umask(tmp_path, monkeypatch):
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path / "a" / "b" / "kernels"))
    monkeypatch.setattr(native, "_HUNG", {})
    old = os.umask(0)
    try:
        lib = compile_library(SOURCE, prefix="t")
    except CompilerUnavailable as exc:
        kernel_unavailable(str(exc))
    finally:
        os.umask(old)
    for d in (tmp_path / "a", tmp_path / "a" / "b", lib.parent):
        assert _mode(d) == 0o700, d                          # created 0700 although the umask is 000
    assert _mode(lib) == 0o700 and _mode(record_path(lib)) == 0o600
    text = record_path(lib).read_text()
    assert f"sha256 {native._sha256(lib)}" in text and lib.stem.split("_")[-1] in text
    assert native.verify_library(lib) == "" and _twice(lib) == 2.5
    assert not [p for p in lib.parent.iterdir() if p.name.startswith(native.BUILD_PREFIX)]


def test_truncated_library_is_refused_and_rebuilt(cache):
    lib = compile_library(SOURCE, prefix="t")
    good = lib.read_bytes()
    with open(lib, "r+b") as f:
        f.truncate(len(good) // 3)
    with pytest.raises(LibraryRejected, match="truncated or replaced"):
        load_library(lib)                                    # never dlopened: no SIGBUS
    assert compile_library(SOURCE, prefix="t") == lib         # rebuilt in place
    assert lib.read_bytes() == good and _twice(lib) == 2.5


def test_library_without_record_is_rebuilt(cache):
    lib = compile_library(SOURCE, prefix="t")
    record_path(lib).unlink()
    with pytest.raises(LibraryRejected, match="missing"):
        load_library(lib)
    compile_library(SOURCE, prefix="t")
    assert native.verify_library(lib) == ""


def test_foreign_library_copied_with_its_record_is_rebuilt(cache):
    """Another build's library and record under this build's name (a kernel of another robot
    model copied over): the record names another key, so it is rebuilt, not loaded."""
    lib = compile_library(SOURCE, prefix="t")
    other = compile_library(OTHER, prefix="t")
    shutil.copy(other, lib)
    shutil.copy(record_path(other), record_path(lib))
    with pytest.raises(LibraryRejected, match="another build"):
        load_library(lib)
    assert compile_library(SOURCE, prefix="t") == lib and _twice(lib) == 2.5


def test_symlinked_library_or_record_is_replaced_by_a_regular_file(cache, tmp_path):
    lib = compile_library(SOURCE, prefix="t")
    elsewhere = tmp_path / "elsewhere.so"
    shutil.copy(lib, elsewhere)
    for target in (lib, record_path(lib)):
        keep = target.read_bytes()
        planted = tmp_path / f"planted-{target.name}"
        planted.write_bytes(keep)
        target.unlink()
        target.symlink_to(planted)
        with pytest.raises(LibraryRejected, match="symlink"):
            load_library(lib)
        compile_library(SOURCE, prefix="t")
        assert not target.is_symlink() and native.verify_library(lib) == ""


def test_world_writable_library_is_rebuilt(cache):
    lib = compile_library(SOURCE, prefix="t")
    lib.chmod(0o777)
    with pytest.raises(LibraryRejected, match="writable by group or others"):
        load_library(lib)
    compile_library(SOURCE, prefix="t")
    assert _mode(lib) == 0o700 and native.verify_library(lib) == ""


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o722])
def test_group_or_world_writable_cache_folder_is_not_used(cache, tmp_path, mode):
    """The default cache gets the fallback's rule: a folder others can write to is not used
    (a warning says why), the private fallback is."""
    lib = compile_library(SOURCE, prefix="t")
    cache.chmod(mode)
    with pytest.warns(RuntimeWarning, match="writable by group or others"):
        moved = compile_library(SOURCE, prefix="t")
    assert moved.parent == tmp_path / "fallback" and _twice(moved) == 2.5
    with pytest.raises(LibraryRejected, match="folder"):
        load_library(lib)


def test_symlinked_cache_folder_is_not_used(tmp_path, monkeypatch):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(tmp_path / "link"))
    monkeypatch.setattr(native, "fallback_dir", lambda: tmp_path / "fallback")
    monkeypatch.setattr(native, "_HUNG", {})
    monkeypatch.setattr(native, "_REFUSED", set())
    try:
        with pytest.warns(RuntimeWarning, match="symlink"):
            lib = compile_library(SOURCE, prefix="t")
    except CompilerUnavailable as exc:
        kernel_unavailable(str(exc))
    assert lib.parent == tmp_path / "fallback" and not list(real.iterdir())


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown to another user needs root")
def test_cache_folder_or_library_of_another_user_is_not_used(cache, tmp_path):
    lib = compile_library(SOURCE, prefix="t")
    os.chown(lib, 65534, 65534)
    with pytest.raises(LibraryRejected, match="owned by uid 65534"):
        load_library(lib)
    compile_library(SOURCE, prefix="t")                      # replaced by this user's build
    assert os.lstat(lib).st_uid == os.getuid()
    os.chown(cache, 65534, 65534)
    with pytest.warns(RuntimeWarning, match="owned by uid 65534"):
        assert compile_library(SOURCE, prefix="t").parent == tmp_path / "fallback"


def test_no_usable_folder_is_a_clear_error(tmp_path, monkeypatch):
    bad = tmp_path / "bad"
    bad.mkdir()
    bad.chmod(0o777)
    monkeypatch.setenv("DSLC_KERNEL_CACHE", str(bad))
    monkeypatch.setattr(native, "fallback_dir", lambda: bad)
    monkeypatch.setattr(native, "_HUNG", {})
    monkeypatch.setattr(native, "_REFUSED", {str(bad)})
    if shutil.which(os.environ.get("CC") or "gcc") is None:
        kernel_unavailable("no compiler")
    with pytest.raises(CompilerUnavailable, match="no usable cache folder.*writable by group or others"):
        compile_library(SOURCE, prefix="t")


# ----------------------------------------------------------------------------- builds
def test_stale_build_folders_are_cleaned_fresh_ones_kept(cache):
    stale, fresh = cache / f"{native.BUILD_PREFIX}killed", cache / f"{native.BUILD_PREFIX}running"
    for d in (stale, fresh):
        d.mkdir()
        (d / "code.c").write_text(SOURCE)
    old = time.time() - 2 * native.STALE_BUILD_AGE
    os.utime(stale, (old, old))
    compile_library(SOURCE + "\n", prefix="t")                # a build cleans the folder first
    assert not stale.exists() and fresh.exists()


def _fake_cc(tmp_path, body: str) -> str:
    cc = tmp_path / "fake-cc"
    cc.write_text("#!/bin/sh\n" + body)
    cc.chmod(0o755)
    return str(cc)


def test_hanging_compiler_waits_one_timeout_in_total(cache, tmp_path, monkeypatch):
    """A compiler that never returns costs one timeout (here 1 s, ``DSLC_COMPILE_TIMEOUT``),
    its children killed with it; the next build in the process gives up at once."""
    cc = _fake_cc(tmp_path, 'case "$1" in -dump*) echo x86_64-linux-gnu; exit 0;; esac\nsleep 60 &\nsleep 60\n')
    monkeypatch.setenv("DSLC_COMPILE_TIMEOUT", "1")
    t0 = time.monotonic()
    with pytest.raises(CompilerUnavailable, match="did not finish within 1 s"):
        compile_library(SOURCE, cc=cc, prefix="h")
    first = time.monotonic() - t0
    t0 = time.monotonic()
    with pytest.raises(CompilerUnavailable, match="did not finish within 1 s"):
        compile_library(OTHER, cc=cc, prefix="h")
    assert first < 10 and time.monotonic() - t0 < 0.5
    assert not [p for p in cache.iterdir() if p.name.startswith(native.BUILD_PREFIX)]


def test_compiler_hanging_on_its_version_query_is_bounded(cache, tmp_path, monkeypatch):
    cc = _fake_cc(tmp_path, "sleep 60\n")
    monkeypatch.setenv("DSLC_COMPILE_TIMEOUT", "1")
    t0 = time.monotonic()
    with pytest.raises(CompilerUnavailable, match="did not finish"):
        compile_library(SOURCE, cc=cc, prefix="h")
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize("value", ["0", "-3", "nan", "soon"])
def test_bad_compile_timeout_names_the_variable(cache, monkeypatch, value):
    monkeypatch.setenv("DSLC_COMPILE_TIMEOUT", value)
    with pytest.raises(CompilerUnavailable, match="DSLC_COMPILE_TIMEOUT: must be a positive number"):
        compile_library(OTHER, prefix="t")


def test_full_disk_is_named(cache, tmp_path):
    cc = _fake_cc(tmp_path, 'case "$1" in -dump*) echo x86_64-linux-gnu; exit 0;; esac\n'
                            'echo "code.so: fatal error: error writing to /tmp/ccX.s: No space left on device" >&2\n'
                            "exit 1\n")
    with pytest.raises(CompilerUnavailable, match="no space left on device"):
        compile_library(SOURCE, cc=cc, prefix="d")


def test_unwritable_build_source_is_named(cache, monkeypatch):
    real = Path.write_text

    def full(self, *a, **k):
        if self.name == "code.c":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(CompilerUnavailable, match="cannot write the build folder.*no space left on device"):
        compile_library(OTHER, prefix="t")
    assert not [p for p in cache.iterdir() if p.name.startswith(native.BUILD_PREFIX)]


# ----------------------------------------------------------------------------- the back-ends' loaders
def test_dslc_kernel_refuses_a_library_without_its_symbols(cache):
    from solvers import dslc_kernel

    lib = compile_library(SOURCE, prefix="dslc")
    with pytest.raises(dslc_kernel.KernelUnavailable, match="not this kernel's library"):
        dslc_kernel.Kernel(lib, "test", (4, 2, 2))


def test_dslc_kernel_refuses_an_unchecked_library(cache):
    from solvers import dslc_kernel

    lib = compile_library(SOURCE, prefix="dslc")
    with open(lib, "r+b") as f:
        f.truncate(100)
    with pytest.raises(OSError, match="truncated or replaced"):
        dslc_kernel.Kernel(lib, "test", (4, 2, 2))


def _scenario_kernel(problem):
    """(kernel used, note) of DRMPC's SQP evaluation on ``problem``."""
    from solvers import drmpc

    drmpc.CACHE.clear()
    c = drmpc.DRMPCController(kernel="auto")
    c.reset(problem, np.random.default_rng(0))
    k = c.manifest()["kernel"]
    return k["used"], k["note"]


@pytest.fixture(scope="module")
def drmpc_libs(tmp_path_factory):
    """The evaluation kernels of the kinematic and the dynamic unicycle (with their records) in
    the default cache, where the other DRMPC tests build them: {robot kind: library}."""
    from solvers.drmpc import sqp
    from workbench import Problem

    out = {}
    real = sqp.native.compile_library
    with pytest.MonkeyPatch.context() as mp:
        for kind in ("kinematic-unicycle", "unicycle"):
            seen = []
            mp.setattr(sqp.native, "compile_library", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1])
            used, note = _scenario_kernel(Problem(robots=2, robot_kind=kind))
            if used != "c":
                kernel_unavailable(f"DRMPC kernel not built: {note}")
            out[kind] = seen[-1]
    return out


def test_drmpc_kernel_of_another_robot_copied_over_is_rebuilt(cache, drmpc_libs):
    """The kinematic unicycle's evaluation kernel (and its record) copied over the unicycle's:
    refused by the record, rebuilt, and the unicycle's own is used."""
    from workbench import Problem

    kin, uni = drmpc_libs["kinematic-unicycle"], drmpc_libs["unicycle"]
    planted = cache / uni.name
    for src, dst in ((kin, planted), (record_path(kin), record_path(planted))):
        shutil.copy(src, dst)
    assert _scenario_kernel(Problem(robots=2)) == ("c", "compiled C (CasADi-generated step derivatives + recursions)")
    assert planted.read_bytes() == uni.read_bytes() and native.verify_library(planted) == ""


def test_drmpc_kernel_with_other_sizes_or_without_symbols_is_refused(cache, drmpc_libs, monkeypatch):
    """A library that passes the cache's check but reports another model's sizes, or has no
    DRMPC symbols, is a fallback to the reference with a note, never called."""
    from solvers.drmpc import sqp
    from workbench import Problem

    kin = drmpc_libs["kinematic-unicycle"]
    monkeypatch.setattr(sqp.native, "compile_library", lambda *a, **k: kin)
    used, note = _scenario_kernel(Problem(robots=2))
    assert used == "reference" and "built for (NX, NU, K4, NP, work, structs) = (3, 2" in note
    plain = compile_library(SOURCE, prefix="drmpc_eval")
    monkeypatch.setattr(sqp.native, "compile_library", lambda *a, **k: plain)
    used, note = _scenario_kernel(Problem(robots=2))
    assert used == "reference" and "not a DRMPC evaluation kernel" in note


def test_relative_cache_folder_gives_absolute_library_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DSLC_KERNEL_CACHE", "rel-cache")
    monkeypatch.setattr(native, "_HUNG", {})
    try:
        lib = compile_library(SOURCE, prefix="t")
    except CompilerUnavailable as exc:
        kernel_unavailable(str(exc))
    assert lib.is_absolute() and lib.parent == tmp_path / "rel-cache" and _mode(lib.parent) == 0o700
