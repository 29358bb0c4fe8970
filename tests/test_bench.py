"""`workbench bench` at tiny sizes: the CSV and its columns, skipped rows, bad input (no timing
assertions)."""

import csv
import math
import sys
import types

import numpy as np
import pytest

from studies import bench as B
from studies.cli import main


def _read(path):
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


def test_bench_tiny_writes_documented_csv(tmp_path):
    out = tmp_path / "b"
    # DRMPC is asked for but excluded by --drmpc-max 0 (an IPOPT step costs ~1 s here): it must
    # appear as a skipped row with its reason, not vanish.
    code = main(["bench", "--robots", "2,3", "--repeats", "2", "--warmup", "1", "--drmpc-max", "0",
                 "--out", str(out), "--quiet"])
    assert code == 0
    cols, rows = _read(out / "bench.csv")
    assert tuple(cols) == B.COLUMNS
    assert (out / "bench.png").stat().st_size > 0
    assert (out / "bench.json").exists()
    assert {(r["backend"], int(r["robots"])) for r in rows} == {(b, m) for b in B.BACKENDS for m in (2, 3)}
    for r in rows:
        if r["backend"] == "drmpc":
            assert r["status"] == "skipped" and "--drmpc-max" in r["note"] and r["median_ms"] == ""
        else:
            assert r["status"] == "ok", r
            assert int(r["repeats"]) == 2
            p10, med, p90 = float(r["p10_ms"]), float(r["median_ms"]), float(r["p90_ms"])
            assert 0 < p10 <= med <= p90
            # per robot = per step / M, in microseconds
            assert float(r["median_us_per_robot"]) == pytest.approx(1e3 * med / int(r["robots"]), rel=1e-4)
            assert float(r["maxrss_mib"]) > 0
            if r["backend"] != "simulator":
                assert float(r["peak_mib"]) > 0


def test_run_bench_missing_backend_is_a_recorded_skip(monkeypatch):
    def missing(name, **opts):
        raise ImportError(f"No module named 'solvers.{name}'")

    monkeypatch.setattr("solvers.registry.make_controller", missing)
    rows = B.run_bench([2], repeats=1, warmup=0, backends=["drmpc"])
    assert len(rows) == 1 and rows[0]["status"] == "skipped" and "unavailable" in rows[0]["note"]


@pytest.mark.parametrize("args, field", [
    (["--robots", "2,x"], "--robots"),
    (["--robots", "0"], "--robots"),
    (["--repeats", "0"], "--repeats"),
    (["--repeats", "10001"], "--repeats: must be an integer in [1, 10000]"),
    (["--warmup", "99999999999"], "--warmup: must be an integer in [0, 10000]"),
    (["--iterations", "1001"], "--iterations: must be an integer in [1, 1000]"),
    (["--drmpc-max", "99999999999"], "--drmpc-max"),
    (["--backends", "dslc,nope"], "--backends"),
    (["--beta", "1.5"], "--beta"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, field):
    out = tmp_path / "never"
    assert main(["bench", *args, "--out", str(out), "--quiet"]) == 2
    assert field in capsys.readouterr().err
    assert not out.exists()


def test_loglog_exponent_known_answer():
    m = np.array([2, 100, 1000, 10000])
    t = 3.0 * m ** 1.5
    t[0] = 1e6  # below M = 100: ignored
    assert B.loglog_exponent(m, t) == pytest.approx(1.5)
    assert math.isnan(B.loglog_exponent([2, 100], [1.0, 2.0]))


def test_ratio_and_exponent_annotation():
    rows = [B._row("dslc", 100, [0.001] * 3), B._row("dslc", 1000, [0.01] * 3),
            B._row("drmpc", 100, [0.05] * 3), B._row("drmpc", 1000, status="skipped")]
    B._annotate(rows)
    assert rows[0]["exponent_m100"] == pytest.approx(1.0)
    assert rows[2]["ratio_drmpc_dslc"] == pytest.approx(50.0)
    assert math.isnan(rows[3]["ratio_drmpc_dslc"])


class _Toy:
    """A plug-in controller for the bench: u_s = -x_i[:, :NU]; records the options it was built with."""

    built: list = []

    def __init__(self, *, iterations: int = 1, gain: float = 1.0):
        _Toy.built.append({"iterations": iterations, "gain": gain})
        self.gain = gain

    def reset(self, problem, rng):
        self.nu = problem.robot.NU

    def act(self, obs):
        return -self.gain * obs.x[:, :self.nu]

    def summary(self):
        return {}


@pytest.fixture
def toy_backend(monkeypatch):
    from solvers import registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_BENCH", dict(registry._BENCH))
    module = types.ModuleType("bench_toy_plugin")
    module._Toy = _Toy
    monkeypatch.setitem(sys.modules, "bench_toy_plugin", module)
    registry.register("toy", "bench_toy_plugin", "_Toy", gain=0.5, bench_variants=(
        registry.BenchVariant("toy-learn", {"gain": 0.25}, iterations=True, ratio_to="toy-fixed"),
        registry.BenchVariant("toy-fixed", capped=True)))
    _Toy.built.clear()
    return registry


def test_a_registered_backend_declares_its_bench_rows(toy_backend):
    """A back-end registered with bench variants gets its rows with no edit to studies/bench.py:
    its options over the registered defaults, --iterations where declared, the --drmpc-max cap
    where declared, and the ratio column against the declared row."""
    assert {"toy-learn", "toy-fixed"} <= set(B.known_backends())
    rows = B.run_bench([2, 3], repeats=2, warmup=0, backends=["toy-learn", "toy-fixed"], iterations=4,
                       drmpc_max=2)
    by = {(r["backend"], r["robots"]): r for r in rows}
    assert by["toy-learn", 2]["status"] == "ok" and by["toy-learn", 2]["note"] == "iterations=4"
    assert by["toy-fixed", 2]["status"] == "ok" and by["toy-fixed", 2]["note"] == ""
    assert by["toy-fixed", 3]["status"] == "skipped" and "--drmpc-max 2" in by["toy-fixed", 3]["note"]
    assert {"iterations": 4, "gain": 0.25} in _Toy.built      # the variant's options over the defaults
    assert {"iterations": 1, "gain": 0.5} in _Toy.built       # no iterations knob: the default stays
    learn, fixed = by["toy-learn", 2], by["toy-fixed", 2]
    assert learn["ratio_drmpc_dslc"] == pytest.approx(learn["median_ms"] / fixed["median_ms"])
    assert math.isnan(by["toy-learn", 3]["ratio_drmpc_dslc"])  # nothing to divide by at M = 3


def test_bench_labels_must_be_unique(toy_backend):
    with pytest.raises(ValueError, match="already used"):
        toy_backend.register("toy2", "bench_toy_plugin", "_Toy", bench_variants=(toy_backend.BenchVariant("dslc"),))
    with pytest.raises(ValueError, match="already used"):
        toy_backend.register("toy3", "bench_toy_plugin", "_Toy",
                             bench_variants=(toy_backend.BenchVariant("simulator"),))


def test_costate_rows_beside_the_value_learners():
    """The costate learners have their own rows (labels containing ``costate``), compiled and
    reference, with the ratio to the value learner's row at the same M and the kernel in the note."""
    from conftest import kernel_unavailable
    from solvers import dslc_kernel
    from workbench import Problem

    labels = [b for b in B.BACKENDS if "costate" in b]
    assert {"dslc-costate", "dslc-costate-reference", "drhrl-costate"} <= set(labels)
    try:
        dslc_kernel.kernel_for(Problem(robots=2).model)
    except dslc_kernel.KernelUnavailable as exc:
        kernel_unavailable(str(exc))
    rows = B.run_bench([2], repeats=2, warmup=1, backends=["dslc", "dslc-costate", "dslc-costate-reference"])
    by = {r["backend"]: r for r in rows}
    assert all(r["status"] == "ok" for r in rows), rows
    assert "kernel=c" in by["dslc-costate"]["note"] and "kernel=reference" in by["dslc-costate-reference"]["note"]
    assert by["dslc-costate"]["ratio_drmpc_dslc"] == pytest.approx(by["dslc-costate"]["median_ms"]
                                                                  / by["dslc"]["median_ms"])
