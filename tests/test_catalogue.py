"""The catalogue of studies: discovery (a study is one module), the Study / Finding /
StudyResult records, and each study's findings on synthetic numbers with known answers."""

from __future__ import annotations

import json
import math
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from studies import catalogue, named
from studies.catalogue import (attack_authority, base, compute_time, exploitability, learning_ablation, paper,
                               table_performance)
from studies.catalogue.base import Finding, Study, StudyResult
from studies.sweep import SweepSpec
from workbench.errors import ConfigError

PNG = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------- the index
def test_every_module_with_a_study_is_in_the_index_in_order():
    folder = catalogue.__path__[0]
    modules = sorted(p.stem for p in __import__("pathlib").Path(folder).glob("*.py")
                     if "\nSTUDY = Study(" in p.read_text())
    assert sorted(name.replace("-", "_") for name in catalogue.STUDIES) == modules
    orders = [s.order for s in catalogue.STUDIES.values()]
    assert orders == sorted(orders) and len(set(orders)) == len(orders)
    assert list(catalogue.STUDIES)[:2] == ["table-performance", "compute-time"]
    for s in catalogue.STUDIES.values():
        assert s.kind in base.KINDS and s.help and "\n" not in s.help and len(s.help) <= 90
        assert callable(s.figures) and callable(s.summary_text) and callable(s.findings)
    # every study that reproduces a paper table says so, and only those
    assert {s.name for s in catalogue.STUDIES.values() if s.paper} == {
        s.name for s in catalogue.STUDIES.values() if s.kind == "paper"}


def test_unknown_study_is_one_line_naming_the_field():
    with pytest.raises(ConfigError, match=r"^study: must be one of table-performance, compute-time, .*; got 'x'$"):
        catalogue.get("x")
    assert catalogue.get("affine") is catalogue.STUDIES["affine"]


def test_adding_a_study_is_adding_a_module(tmp_path, monkeypatch):
    """A package with one study module: discover finds it; a module whose STUDY is named after
    another module, or two studies of one order, are refused."""
    pkg = tmp_path / "fakecat"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    study = textwrap.dedent("""
        from studies.sweep import SweepSpec
        from studies.catalogue.base import Study
        STUDY = Study(name={name!r}, help="one line", summary="s", order={order},
                      sweeps={{"": SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.5,), seeds=1,
                                             attacks=("linear",))}})
        """)
    (pkg / "my_study.py").write_text(study.format(name="my-study", order=5))
    (pkg / "helpers.py").write_text("X = 1\n")   # a module without STUDY is not a study
    monkeypatch.syspath_prepend(str(tmp_path))
    import fakecat

    found = catalogue.discover(fakecat.__path__, "fakecat")
    assert list(found) == ["my-study"] and found["my-study"].figures is base.standard_figures
    (pkg / "other.py").write_text(study.format(name="my-study", order=6))
    with pytest.raises(TypeError, match="fakecat.other.STUDY must be the Study named 'other'"):
        catalogue.discover(fakecat.__path__, "fakecat")
    (pkg / "other.py").write_text(study.format(name="other", order=5))
    for mod in [m for m in sys.modules if m.startswith("fakecat.")]:
        del sys.modules[mod]
    with pytest.raises(ValueError, match="share an order"):
        catalogue.discover(fakecat.__path__, "fakecat")


def test_study_refuses_a_bad_definition():
    spec = SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.5,), seeds=1, attacks=("linear",))
    with pytest.raises(ValueError, match="kind"):
        Study(name="s", help="h", summary="s", sweeps={"": spec}, order=1, kind="other")
    with pytest.raises(ValueError, match="one line"):
        Study(name="s", help="two\nlines", summary="s", sweeps={"": spec}, order=1)
    with pytest.raises(ValueError, match="SweepSpec"):
        Study(name="s", help="h", summary="s", sweeps={"": {}}, order=1)


def test_study_help_lists_the_catalogue():
    from click.testing import CliRunner

    text = CliRunner().invoke(named.study, ["--help"], terminal_width=200).output
    for name, s in catalogue.STUDIES.items():
        assert f"{name}" in text and s.help in text.replace("\n", " ").replace("  ", " ")


# ---------------------------------------------------------------------------- findings, generic
def test_finding_line_and_split():
    f = Finding("a claim", 1, "x = 1", where="M = 2")
    assert f.holds is True and f.line() == "[holds] a claim (M = 2): x = 1"
    out = base.split_findings("c", [("a", True, "1"), ("b", False, "2"), ("c", True, "3")])
    assert [(f.holds, f.evidence, f.where) for f in out] == [(True, "a: 1; c: 3", "2 of 3 cells"),
                                                            (False, "b: 2", "1 of 3 cells")]
    assert base.split_findings("c", []) == []


def _runs(cells, attack="linear") -> pd.DataFrame:
    """{(controller, robots, beta): [IAE per seed]} -> runs.csv-like rows (inf: diverged)."""
    rows = [{"controller": c, "robots": m, "beta": b, "seed": s, "attack": attack, "IAE": v,
             "status": "diverged" if math.isinf(v) else "ok"}
            for (c, m, b), vals in cells.items() for s, v in enumerate(vals)]
    return pd.DataFrame(rows)


def test_paired_findings_hold_where_the_paired_interval_lies_below_zero():
    """d = a - b per seed; for (M=2): d = (-1, -1.2, -0.8): mean -1, s = 0.2, h = t(0.975, 2) 0.2 / sqrt 3
    = 0.497, so the interval [-1.5, -0.5] lies below 0; for (M=4): d = (-1, 1, -0.5) straddles 0."""
    runs = _runs({("a", 2, 0.5): [1.0, 1.8, 3.2], ("b", 2, 0.5): [2.0, 3.0, 4.0],
                  ("a", 4, 0.5): [1.0, 4.0, 2.5], ("b", 4, 0.5): [2.0, 3.0, 3.0], ("a", 6, 0.5): [1.0]})
    out = base.paired_findings(runs, "a beats b", "a", "b")
    assert [f.holds for f in out] == [True, False]
    h = stats.t.ppf(0.975, 2) * 0.2 / math.sqrt(3)
    assert out[0].evidence == f"linear, M = 2, beta = 0.5: -1 [{-1 - h:.4g}, {-1 + h:.4g}], n = 3"
    assert out[1].evidence.startswith("linear, M = 4, beta = 0.5: -0.1667 [") and out[1].where == "1 of 2 cells"
    assert base.paired_findings(runs, "absent", "a", "c") == []


def test_independent_difference():
    holds, text = base.independent_difference(1.0, 0.3, 2.0, 0.4)
    assert holds and text == "-1 [-1.5, -0.5]"
    assert not base.independent_difference(1.0, 0.8, 2.0, 0.6)[0]      # -1 + 1 = 0 is not below 0
    assert base.independent_difference(1.0, math.nan, 2.0, math.nan)[0]   # one seed: the difference itself
    assert not base.independent_difference(math.inf, math.nan, 2.0, math.nan)[0]


def _result(tmp_path, frames: dict, name="x", sub="") -> StudyResult:
    folder = tmp_path / sub if sub else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    for csv, frame in frames.items():
        frame.to_csv(folder / csv, index=False)
    return StudyResult(name=name, root=tmp_path, folders={sub: folder}, specs={})


# ---------------------------------------------------------------------------- each study's findings
def test_table_performance_findings(tmp_path):
    runs = _runs({("dslc", 2, 0.5): [1.0, 1.1, 1.2], ("drhrl", 2, 0.5): [2.0, 2.1, 2.2],
                  ("drmpc", 2, 0.5): [0.5, 0.6, 0.7], ("frozen", 2, 0.5): [1.0, 1.1, 1.2]}, attack="learned")
    perf = pd.DataFrame({"attack": "learned", "beta": [0.5, 1.0], "controller": "drmpc",
                         "unconverged_fraction_mean_M2": [0.0, 0.01], "unconverged_fraction_mean_M4": [0.0, np.nan]})
    out = table_performance.findings(_result(tmp_path, {"runs.csv": runs, "table_performance.csv": perf}))
    got = {(f.claim.split(" (")[0], f.holds) for f in out}
    assert got == {("DSLC has a lower IAE than DRHRL, as the paper's table claims", True),
                   ("DSLC has a lower IAE than DRMPC, as the paper's table claims", False),
                   ("DSLC's learning improves on its untrained start", False),   # equal: d = 0, not below
                   ("DRMPC's min-max solves converge", True), ("DRMPC's min-max solves converge", False)}
    converge = [f for f in out if f.claim.startswith("DRMPC")]
    assert [(f.holds, f.where) for f in converge] == [(True, "2 of 3 cells"), (False, "1 of 3 cells")]
    assert converge[1].evidence == "learned, M = 2, beta = 1: unconverged fraction 0.01"


def test_learning_ablation_findings_pair_each_learner_with_its_start(tmp_path):
    assert learning_ablation.start_of("drhrl-certificate") == "frozen-drhrl-certificate"
    assert learning_ablation.start_of("drhrl-costate-certificate") == "frozen-drhrl-costate-certificate"
    assert learning_ablation.start_of("dslc-costate-random") == "frozen-costate-random"
    assert learning_ablation.start_of("drhrl-nominal") == "frozen-nominal"
    assert all(learning_ablation.start_of(label) in learning_ablation.ABLATION for label in learning_ablation.LEARNERS)
    runs = _runs({("dslc-nominal", 2, 1.0): [1.0, 1.1, 0.9], ("frozen-nominal", 2, 1.0): [2.0, 2.1, 1.9],
                  ("drhrl-nominal", 2, 1.0): [2.5, math.inf, 2.4], ("lqr", 2, 1.0): [1.5, 1.5, 1.6]})
    out = {(f.claim, f.holds): f for f in learning_ablation.findings(_result(tmp_path, {"runs.csv": runs}))}
    learn = "learning improves on its start ({}) (paired IAE difference {} - {}, 95 % CI below 0; one seed: the difference)"
    assert (learn.format("dslc-nominal", "dslc-nominal", "frozen-nominal"), True) in out
    assert (learn.format("drhrl-nominal", "drhrl-nominal", "frozen-nominal"), False) in out   # worse, and a seed diverged
    assert ("DSLC is more robust than DRHRL (nominal) (paired IAE difference dslc-nominal - drhrl-nominal, "
            "95 % CI below 0; one seed: the difference)", True) in out   # drhrl diverged on one seed: every d_s < 0
    assert ("dslc-nominal beats the LQR reference (paired IAE difference dslc-nominal - lqr, 95 % CI below 0; one seed: the difference)",
            True) in out
    assert not any(claim.startswith("the costate learner") for claim, _ in out)   # no costate rows here
    assert not any(claim.startswith("the value learner cannot learn") for claim, _ in out)   # no random rows
    # the value learner from random: 2 of 3 diverged (most: holds), 1 of 3 (does not); the
    # threshold is half of a cell's runs, so 1 of 2 would hold as well
    runs = _runs({("dslc-random", 2, 0.5): [math.inf, math.inf, 30.0], ("drhrl-random", 2, 0.5): [math.inf, 9.0, 8.0],
                  ("dslc-random", 4, 0.5): [math.inf, 9.0]})
    most = [f for f in learning_ablation.findings(_result(tmp_path, {"runs.csv": runs}))
            if f.claim.startswith("the value learner cannot learn")]
    assert [(f.holds, f.evidence) for f in most] == [
        (True, "dslc-random, linear, M = 2: 2 of 3 runs diverged; dslc-random, linear, M = 4: 1 of 2 runs diverged"),
        (False, "drhrl-random, linear, M = 2: 1 of 3 runs diverged")]
    assert "4 of 8 value-learner runs from random diverged" in most[0].claim
    runs = _runs({("dslc-costate-random", 2, 1.0): [3.0, math.inf], ("drhrl-costate-random", 2, 1.0): [3.0, 4.0]})
    stable = [f for f in learning_ablation.findings(_result(tmp_path, {"runs.csv": runs}))
              if f.claim.startswith("the costate learner")]
    assert [(f.holds, f.evidence) for f in stable] == [(True, "drhrl-costate-random, linear, M = 2: 0 of 2 runs diverged"),
                                                       (False, "dslc-costate-random, linear, M = 2: 1 of 2 runs diverged")]


def _exploitability_table() -> pd.DataFrame:
    rows = []
    for ctrl, expl, ci, weaker in (("dslc", 5.0, 1.0, True), ("frozen", 4.0, 1.0, False), ("lqr", 13.0, 1.0, False)):
        for attack in ("none", "linear", "dslc-learned", "best-response"):
            rows.append({"defender": ctrl, "attack": attack, "beta": 0.5, "robots": 2, "IAE_mean": 1.0,
                         "exploitability": expl, "exploitability_ci95": ci, "best_response_weaker": weaker,
                         "best_response_margin": -1.0 if weaker else 0.5, "best_response_margin_ci95": 0.2})
    return pd.DataFrame(rows)


def test_exploitability_findings(tmp_path):
    out = exploitability.findings(_result(tmp_path, {exploitability.TABLE: _exploitability_table()}))
    by = {}
    for f in out:
        by.setdefault(f.claim.split(" (")[0], {})[f.holds] = f
    br = by["the best response is at least as damaging as every transferred attack"]
    assert br[True].evidence.startswith("frozen, M = 2, beta = 0.5") and "lqr" in br[True].evidence
    assert br[False].evidence.startswith("dslc, M = 2, beta = 0.5: margin over the strongest transferred attack -1 [")
    assert list(by["dslc is less exploitable than LQR"]) == [True]     # 5 - 13 + sqrt 2 < 0
    assert list(by["DSLC's online learning lowers its exploitability below its untrained start"]) == [False]
    assert exploitability.findings(_result(tmp_path / "empty", {})) == []


def test_attack_authority_findings(tmp_path):
    brk = pd.DataFrame({"controller": ["lqr", "frozen", "dslc", "drhrl"], "beta": 1.0, "robots": 2,
                        "breakdown_ratio": [0.5, 1.0, 1.0, math.nan], "largest_ratio": 2.0})
    # attacked medians at ratio 0.25: frozen 0.5 x LQR's, dslc 0.7 x (the bound itself holds),
    # drhrl 0.75 x; at ratio 1 (above the small-box range) drhrl's ratio is not examined
    calm = {"controller": "dslc", "attack": "none", "beta": 1.0, "robots": 2, "ratio": [0.25, 1.0, 2.0],
            "IAE_median": [2.0, 2.5, 100.0]}
    hit = {"controller": ["lqr", "frozen", "dslc", "drhrl", "lqr", "drhrl"], "attack": "dslc-learned", "beta": 1.0,
           "robots": 2, "ratio": [0.25] * 4 + [1.0] * 2, "IAE_median": [10.0, 5.0, 7.0, 7.5, 40.0, 400.0]}
    tab = pd.concat([pd.DataFrame(calm), pd.DataFrame(hit)], ignore_index=True)
    out = attack_authority.findings(_result(tmp_path, {attack_authority.BREAKDOWN: brk, attack_authority.TABLE: tab}))
    got = {(f.claim.split(" (")[0], f.holds) for f in out}
    assert got == {("frozen breaks down at a larger attack/defence ratio than LQR", True),
                   ("dslc breaks down at a larger attack/defence ratio than LQR", True),
                   ("drhrl breaks down at a larger attack/defence ratio than LQR", True),    # not reached: beyond
                   ("DSLC's online learning moves its breakdown beyond its untrained start's", False),
                   ("every controller breaks down at an attack/defence ratio between 0.5 and 2", True),
                   ("every controller breaks down at an attack/defence ratio between 0.5 and 2", False),
                   ("under a small attack box", True), ("under a small attack box", False),
                   ("unattacked, DSLC's IAE does not grow with the attack box", False)}
    between = {f.holds: f for f in out if f.claim.startswith("every controller")}
    assert between[True].where == "3 of 4 cells"   # 0.5 and 1 lie in [0.5, 2], the bounds included
    assert between[False].evidence == "drhrl, M = 2, beta = 1: breakdown inf (not reached up to ratio 2)"
    small = {f.holds: f for f in out if f.claim.startswith("under a small attack box")}
    assert small[True].where == "2 of 3 cells" and "drhrl" in small[False].evidence and "x0.75" in small[False].evidence


def test_compute_time_findings(tmp_path):
    tab = pd.DataFrame({"attack": "linear", "robots": [2, 4, 100], "beta": [0.1, 0.2, 0.1],
                        "dslc": [1.0, 2.0, 60.0], "drmpc": [50.0, 1.0, math.nan]})
    out = compute_time.findings(_result(tmp_path, {compute_time.TABLE: tab}))
    faster = [f for f in out if f.claim.startswith("DSLC computes faster")]
    assert [(f.holds, f.where) for f in faster] == [(True, "1 of 2 cells"), (False, "1 of 2 cells")]
    linear = [f for f in out if "linearly" in f.claim]
    # (60 / 100) / (1 / 2) = 1.2 <= 2: at most linear; at 200 ms the ratio is 4
    assert len(linear) == 1 and linear[0].holds is True and "per-robot ratio 1.2" in linear[0].evidence
    out = compute_time.findings(_result(tmp_path, {compute_time.TABLE: tab.assign(dslc=[1.0, 2.0, 200.0])}))
    assert [f.holds for f in out if "linearly" in f.claim] == [False]


# ---------------------------------------------------------------------------- run and read back
def test_run_study_returns_what_it_wrote_and_reads_back(tmp_path, capsys):
    """A quick compute-time run: every table and figure written is listed in StudyResult.written,
    every PNG of figures/ is among them, and read_result rebuilds the same specs from study.json."""
    res = named.run_study("compute-time", tmp_path / "ct", quick=True, controllers="lqr", workers=1, progress=False,
                          quiet=True)
    folder = res.folders[""]
    written = set(res.written[""])
    assert all(p.is_file() for p in written)
    assert set((folder / "figures").glob("*.png")) <= written and folder / "figures" / "compute_time.png" in written
    assert (folder / "figures" / "compute_time.png").read_bytes()[:8] == PNG
    back = catalogue.read_result("compute-time", tmp_path / "ct")
    assert back.specs[""].fingerprint() == res.specs[""].fingerprint() and back.quick
    assert back.runs().equals(res.runs())
    with pytest.raises(ConfigError, match="^study.json: .* is not a readable record of study 'affine'"):
        catalogue.read_result("affine", tmp_path / "ct")
    with pytest.raises(ConfigError, match="^study.json: .* is not a readable record"):
        catalogue.read_result("compute-time", tmp_path)          # no study.json there
    # run again: finished, nothing written
    again = named.run_study("compute-time", tmp_path / "ct", quick=True, controllers="lqr", workers=1,
                            progress=False, quiet=True)
    assert again.written == {} and again.sweeps[""].finished_before
    assert json.loads((tmp_path / "ct" / "study.json").read_text())["study"] == "compute-time"


def test_paper_tables_are_beside_their_modules():
    for s in catalogue.STUDIES.values():
        for name in s.paper:
            assert paper.load(name).study == s.name
    assert np.all([paper.load(n).kind in paper.KINDS for n in paper.names()])
