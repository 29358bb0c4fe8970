"""Named studies: their definitions match the paper, and every one writes its CSV tables and
non-empty PNG figures (run quick, with the LQR baseline and the linear attacker)."""

from __future__ import annotations

import pandas as pd
import pytest

from studies import named
from studies.sweep import plan

PNG = b"\x89PNG\r\n\x1a\n"


def test_real_studies_use_the_papers_settings():
    tp = named.STUDIES["table-performance"].sweeps[""]
    assert tp.controllers == ("dslc", "drhrl", "drmpc") and tp.robots == (2, 4, 6)
    assert tp.betas == tuple(k / 10 for k in range(1, 11)) and tp.seeds == 5 and tp.attacks == ("learned",)
    ct = named.STUDIES["compute-time"].sweeps[""]
    assert {m for m, _ in ct.groups} == {2, 4, 6, 100}
    assert not any(c.label == "drmpc" and c.robots == 100 for c in plan(ct))     # "--" in the paper
    sc = named.STUDIES["scalability"].sweeps[""]
    assert sc.robots == (100, 1000) and sc.train_robots == 2 and sc.options["dslc-deployed"] == {"policy": "@trained", "learn": False}
    mb = named.STUDIES["mismatched-beta"].sweeps
    assert mb["trained-0.4"].train_beta == 0.4 and mb["trained-0.7"].train_beta == 0.7
    assert named.STUDIES["attacker-linear"].sweeps[""].attacks == ("linear",)
    assert all(len(b) == 6 for b in named.STUDIES["heterogeneous-beta"].sweeps[""].betas)
    assert named.STUDIES["containment"].sweeps[""].config["task"]["join_time"] == 10.0


def test_quick_shrinks_and_overrides():
    specs = named.resolve("scalability", quick=True, controllers="lqr", attack="linear")
    spec = specs[""]
    assert spec.controllers == ("lqr",) and spec.options == {} and spec.attacks == ("linear",)
    assert spec.robots == (8, 12) and spec.seeds == 1 and len(spec.betas) == 2
    assert spec.config["timing"]["duration"] == named.QUICK_DURATION


@pytest.mark.parametrize("name", list(named.STUDIES))
def test_named_study_writes_tables_and_figures(name, tmp_path, capsys):
    from studies.cli import main

    out = tmp_path / name
    assert main(["study", name, "--quick", "--controllers", "lqr", "--attack", "linear", "--workers", "1",
                 "--quiet", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert name in printed
    folders = [out / sub if sub else out for sub in named.STUDIES[name].sweeps]
    for folder in folders:
        runs = pd.read_csv(folder / "runs.csv")
        assert len(runs) > 0 and set(runs.status) == {"ok"}
        for table in ("table_performance.csv", "compute_time.csv", "manifest.json"):
            assert (folder / table).stat().st_size > 0
        pngs = list((folder / "figures").glob("*.png"))
        assert pngs
        for png in pngs:
            data = png.read_bytes()
            assert data[:8] == PNG and len(data) > 2000
    assert (out / "study.json").exists()


def test_table_performance_layout_has_the_papers_rows_and_columns(tmp_path):
    res = named.run_study("table-performance", tmp_path / "tp", quick=True, controllers="lqr,lqr-central",
                          attack="linear", workers=1, progress=False, seeds=2, draw=False)
    perf = pd.read_csv(res[""].out / "table_performance.csv")
    # rows: beta x controller (beta outer), columns: IAE, ITAE, J_c per team size
    assert list(perf[["beta", "controller"]].itertuples(index=False, name=None)) == [
        (0.1, "lqr"), (0.1, "lqr-central"), (1.0, "lqr"), (1.0, "lqr-central")]
    expected = ["attack", "beta", "controller"]
    for m in (2, 4, 6):
        expected += [f"{k}_{s}_M{m}" for k in ("IAE", "ITAE", "Jc") for s in ("mean", "ci95")] + [f"n_M{m}", f"diverged_M{m}"]
    assert list(perf.columns) == expected
    assert (perf["n_M2"] == 2).all()
    assert perf["IAE_ci95_M2"].notna().all()


@pytest.fixture(autouse=True, scope="module")
def _register():
    from solvers import registry

    registry.register("lqr-central", "solvers.lqr", "LQRController", mode="central")


def test_compute_time_layout(tmp_path):
    res = named.run_study("compute-time", tmp_path / "ct", quick=True, controllers="lqr", workers=1, progress=False, draw=False)
    ct = pd.read_csv(res[""].out / "compute_time.csv")
    assert list(ct.columns) == ["attack", "robots", "beta", "lqr"]
    assert list(ct.robots) == [2, 4, 6, 8] and (ct.lqr > 0).all()


@pytest.mark.slow
def test_quick_table_performance_with_the_real_controllers(tmp_path):
    """The real back-ends and the learned attacker (a DSLC training run per robots x beta)."""
    pytest.importorskip("solvers.dslc")
    pytest.importorskip("solvers.drmpc")
    res = named.run_study("table-performance", tmp_path / "real", quick=True, workers=2, progress=False)
    runs = pd.read_csv(res[""].out / "runs.csv")
    assert set(runs.controller) == {"dslc", "drhrl", "drmpc"}
    assert (runs.status != "error").all()
    assert len(list((res[""].out / "policies").glob("*.npz"))) == 6
