import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def kernel_unavailable(reason: str):
    """Skip a compiled-kernel test, or fail it when ``CI=true``: the kernels are the default
    path, and CI must not hide them behind a missing compiler."""
    if _ci():
        pytest.fail(f"compiled kernel unavailable with CI=true: {reason}")
    pytest.skip(f"compiled kernel unavailable here: {reason}")


@pytest.fixture(scope="session")
def compiler():
    """A working C compiler (skips, or fails with ``CI=true``, without one)."""
    from workbench.native import CompilerUnavailable, compile_library

    try:
        compile_library("int probe(void) { return 1; }\n", prefix="probe")
    except CompilerUnavailable as exc:
        kernel_unavailable(str(exc))
