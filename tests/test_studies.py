"""Named studies: their definitions match the paper, and every one writes its CSV tables and
non-empty PNG figures (run quick, with the LQR baseline and the linear attacker)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from studies import catalogue, named
from studies.catalogue import base, learning_ablation
from studies.sweep import plan

PNG = b"\x89PNG\r\n\x1a\n"


def test_real_studies_use_the_papers_settings():
    tp = catalogue.STUDIES["table-performance"].sweeps[""]
    assert tp.controllers[:3] == ("dslc", "drhrl", "frozen") and tp.controllers[-1] == "drmpc" and tp.robots == (2, 4, 6)
    # the costate rows beside them: the authors' critic and rates, from the certificate and from U[-0.5, 0.5)
    costate = tp.controllers[3:-1]
    assert {tp.backend(c) for c in costate} == {"dslc", "drhrl", "frozen"} and len(costate) == 7
    for label in costate:
        opts = tp.options[label]
        assert opts["critic"] == "costate" and opts["init"] in ("certificate", "random")
        assert opts.get("init_scale") == (0.5 if opts["init"] == "random" else None)
        if tp.backend(label) != "frozen":
            assert (opts["eta_c"], opts["eta_s"], opts["eta_a"]) == (0.4, 0.2, 0.2)
    assert tp.betas == tuple(k / 10 for k in range(0, 11)) and tp.seeds == 5 and tp.attacks == ("learned",)
    ct = catalogue.STUDIES["compute-time"].sweeps[""]
    assert {m for m, _ in ct.groups} == {2, 4, 6, 100}
    assert not any(c.label == "drmpc" and c.robots == 100 for c in plan(ct))     # "--" in the paper
    sc = catalogue.STUDIES["scalability"].sweeps[""]
    assert sc.robots == (100, 1000) and sc.train_robots == 2 and sc.options["dslc-deployed"] == {"policy": "@trained", "learn": False}
    mb = catalogue.STUDIES["mismatched-beta"].sweeps
    assert mb["trained-0.4"].train_beta == 0.4 and mb["trained-0.7"].train_beta == 0.7
    # the frozen row: the deployed policy's untrained start, deployed the same way
    for spec in (sc, mb["trained-0.4"], mb["trained-0.7"]):
        assert "frozen" in spec.controllers and spec.backend("frozen") == "frozen"
        assert spec.options["frozen"] == {"policy": "@initial"}
    # the paper's IAE is integrated from t = 0, in every study
    for study in catalogue.STUDIES.values():
        for spec in study.sweeps.values():
            assert spec.config["metrics"]["iae_start"] == 0.0, study.name
    assert catalogue.STUDIES["attacker-linear"].sweeps[""].attacks == ("linear",)
    assert all(len(b) == 6 for b in catalogue.STUDIES["heterogeneous-beta"].sweeps[""].betas)
    assert catalogue.STUDIES["containment"].sweeps[""].config["task"]["join_time"] == 10.0


def test_learning_ablation_grid_is_the_issues():
    ab = catalogue.STUDIES["learning-ablation"].sweeps[""]
    assert ab.robots == (2, 4, 8, 12) and ab.betas == (0.0, 0.5, 1.0) and ab.seeds == 5
    assert ab.attacks == ("linear", "learned")
    pairs = {learning_ablation.ABLATION[label][2] for label in ab.controllers}
    costate = [label for label in ab.controllers if ab.options.get(label, {}).get("critic") == "costate"]
    assert {(ab.backend(c), ab.options[c]["init"]) for c in costate} == {
        (c, i) for c in ("dslc", "drhrl", "frozen") for i in ("certificate", "random")}
    assert {(c, i) for c in ("dslc", "drhrl", "frozen") for i in ("certificate", "nominal", "random")} <= pairs
    assert pairs - {(c, i) for c in ("dslc", "drhrl", "frozen") for i in ("certificate", "nominal", "random")} == {
        ("frozen-drhrl", "certificate"), ("lqr", "")}
    for label in ab.controllers:
        backend, opts, (_, init) = learning_ablation.ABLATION[label]
        assert ab.backend(label) == backend and ab.options.get(label, {}).get("init", "") == init
    quick = named.resolve("learning-ablation", quick=True)[""]
    assert quick.robots == (2,) and quick.betas == (0.0, 0.5, 1.0) and quick.controllers == ab.controllers
    assert quick.seeds == 1


def test_quick_shrinks_and_overrides():
    specs = named.resolve("scalability", quick=True, controllers="lqr", attack="linear", iae_start=1.0)
    spec = specs[""]
    assert spec.controllers == ("lqr",) and spec.options == {} and spec.attacks == ("linear",)
    assert spec.robots == (8, 12) and spec.seeds == 1 and len(spec.betas) == 2
    assert spec.config["timing"]["duration"] == base.QUICK_DURATION >= 10.0
    assert spec.train_overrides["timing"]["duration"] >= 10.0
    assert spec.config["metrics"]["iae_start"] == 1.0


@pytest.mark.parametrize("name", list(catalogue.STUDIES))
def test_named_study_writes_tables_and_figures(name, tmp_path, capsys):
    from studies.cli import main

    out = tmp_path / name
    assert main(["study", name, "--quick", "--controllers", "lqr", "--attack", "linear", "--workers", "1",
                 "--quiet", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert name in printed
    study = catalogue.STUDIES[name]
    swept = study.sweeps if study.quick_sweeps is None else study.quick_sweeps   # --quick's sweeps
    folders = [out / sub if sub else out for sub in swept]
    for folder in folders:
        runs = pd.read_csv(folder / "runs.csv")
        assert len(runs) > 0 and set(runs.status) == {"ok"}
        for table in ("table_performance.csv", "compute_time.csv", "manifest.json"):
            assert (folder / table).stat().st_size > 0
        # a study may draw one figure for all its sweeps in the study folder (stealth's frontier)
        pngs = list((folder / "figures").glob("*.png")) or list((out / "figures").glob("*.png"))
        assert pngs
        for png in pngs:
            data = png.read_bytes()
            assert data[:8] == PNG and len(data) > 2000
    assert json.loads((out / "study.json").read_text())["iae_start"] == {
        (sub or "."): 0.0 for sub in swept}
    for folder in folders:
        assert json.loads((folder / "manifest.json").read_text())["iae_start"] == 0.0


def test_table_performance_layout_has_the_papers_rows_and_columns(tmp_path):
    res = named.run_study("table-performance", tmp_path / "tp", quick=True, controllers="lqr,lqr-central",
                          attack="linear", workers=1, progress=False, seeds=2, draw=False)
    perf = pd.read_csv(res.folders[""] / "table_performance.csv")
    # rows: beta x controller (beta outer), columns: IAE, ITAE, J_c per team size
    assert list(perf[["beta", "controller"]].itertuples(index=False, name=None)) == [
        (0.0, "lqr"), (0.0, "lqr-central"), (1.0, "lqr"), (1.0, "lqr-central")]
    expected = ["attack", "beta", "controller"]
    for m in (2, 4, 6):
        expected += [f"{k}_{s}_M{m}" for k in ("IAE", "ITAE", "Jc") for s in ("mean", "ci95", "median")]
        expected += [f"n_M{m}", f"diverged_M{m}"]
    assert list(perf.columns) == expected
    assert (perf["n_M2"] == 2).all()
    assert perf["IAE_ci95_M2"].notna().all()
    runs = pd.read_csv(res.folders[""] / "runs.csv")
    sel = runs[(runs.controller == "lqr") & (runs.robots == 2) & (runs.beta == 1.0)]
    assert perf.loc[2, "IAE_median_M2"] == pytest.approx(np.median(sel.IAE), rel=1e-8)


@pytest.fixture(autouse=True, scope="module")
def _register():
    from solvers import registry

    registry.register("lqr-central", "solvers.lqr", "LQRController", mode="central")


def test_compute_time_layout(tmp_path):
    res = named.run_study("compute-time", tmp_path / "ct", quick=True, controllers="lqr", workers=1, progress=False, draw=False)
    ct = pd.read_csv(res.folders[""] / "compute_time.csv")
    assert list(ct.columns) == ["attack", "robots", "beta", "lqr"]
    assert list(ct.robots) == [2, 4, 6, 8] and (ct.lqr > 0).all()


@pytest.mark.slow
def test_quick_table_performance_with_the_real_controllers(tmp_path):
    """The real back-ends and the learned attacker (a DSLC training run per robots x beta)."""
    pytest.importorskip("solvers.dslc")
    pytest.importorskip("solvers.drmpc")
    res = named.run_study("table-performance", tmp_path / "real", quick=True, workers=2, progress=False)
    runs = pd.read_csv(res.folders[""] / "runs.csv")
    assert set(runs.controller) == set(res.specs[""].controllers) >= {"dslc", "drhrl", "frozen", "drmpc"}
    assert (runs.status != "error").all()
    assert len([p for p in (res.folders[""] / "policies").glob("*.npz") if not p.name.endswith(".initial.npz")]) == 6


def test_learning_ablation_table_and_what_it_measures(tmp_path):
    """A slice of the quick ablation (2 robots, three beta, the linear attack, 2 seeds, dslc
    and frozen from the certificate, with the value and the costate critic): the table has the
    issue's columns, one row per (controller, init, critic, attack, beta, robots); frozen has drift
    0 and dslc > 0; the figure is drawn."""
    res = named.run_study("learning-ablation", tmp_path / "ab", quick=True, seeds=2, attack="linear", workers=1,
                          progress=False, controllers="dslc-certificate,frozen-certificate,dslc-costate-certificate,"
                                                    "frozen-costate-certificate")
    folder = res.folders[""]
    tab = pd.read_csv(folder / learning_ablation.TABLE)
    expected = ["controller", "init", "critic", "attack", "beta", "robots"]
    for metric in ("IAE", "ITAE", "Jc", "drift_actor", "drift_critic", "drift_attacker"):
        expected += [f"{metric}_{s}" for s in ("mean", "ci95", "median")]
    assert list(tab.columns) == expected + ["n", "diverged"]
    assert len(tab) == 2 * 3 * 2 and set(tab.init) == {"certificate"} and (tab.n == 2).all()
    assert list(tab.controller.unique()) == ["dslc", "frozen"] and set(tab.critic) == {"value", "costate"}
    frozen, dslc = tab[tab.controller == "frozen"], tab[tab.controller == "dslc"]
    assert (frozen.drift_actor_mean == 0).all() and (frozen.drift_attacker_median == 0).all()
    assert (dslc.drift_actor_mean > 0).all() and (dslc.drift_critic_mean > 0).all()
    runs = pd.read_csv(folder / "runs.csv")
    one = runs[(runs.controller == "dslc-certificate") & (runs.robots == 2) & (runs.beta == 0.5)]
    row = dslc[(dslc.robots == 2) & (dslc.beta == 0.5) & (dslc.critic == "value")].iloc[0]
    assert row.IAE_mean == pytest.approx(one.IAE.mean(), rel=1e-8) and row.n == len(one) == 2
    png = folder / "figures" / "learning_ablation_iae.png"
    assert png.read_bytes()[:8] == PNG and png.stat().st_size > 10000


def test_study_config_sets_the_controllers_options_not_the_trainers(tmp_path):
    """A study's --config: [controller.NAME] tables become the base options of the labels with that
    back-end (a label's own options win), other settings join the sweep's config; the learned
    attacker's trainer is untouched; a table naming no back-end of the study is an error."""
    from workbench.errors import ConfigError

    cfg = {"controller": {"drhrl": {"terminal": "critic", "eta_c": 1.0, "init": "zeros"}},
           "costs": {"preset": "consistent"}}
    spec = named.resolve("learning-ablation", config=cfg)[""]
    assert spec.options["drhrl-nominal"] == {"terminal": "critic", "eta_c": 1.0, "init": "nominal"}
    assert spec.options["dslc-nominal"] == {"init": "nominal"} and spec.train_options == {}
    assert spec.config["costs"] == {"preset": "consistent"} and "robots" not in spec.config
    for key, extra in (("robots", {"robots": 7}), ("seed", {"seed": 3}), ("attack.probability",
                       {"attack": {"probability": 0.3}})):    # the study's own: refused, not dropped
        with pytest.raises(ConfigError, match=f"^{key}: a study sets its own"):
            named.resolve("learning-ablation", config={**cfg, **extra})
    with pytest.raises(ConfigError, match="controller.drhlr"):
        named.resolve("learning-ablation", config={"controller": {"drhlr": {"eta_c": 1.0}}})
    toml = tmp_path / "bad.toml"
    toml.write_text("[controller.frozen]\neta_c = 1.0\n")
    from studies.cli import main

    assert main(["study", "learning-ablation", "--quick", "--config", str(toml), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
