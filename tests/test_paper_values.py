"""The paper's values as data (studies.catalogue.paper): every CSV and its metadata, the
transcription checked against dslc-paper.tex parsed here independently, and compare() on
synthetic runs with known answers.

The .tex lives beside the clone (``../shared/paper/dslc-paper.tex``; ``DSLC_PAPER`` names it
elsewhere, e.g. from a worktree); without it the transcription checks are skipped.  Values are
compared exactly: each CSV value and each parsed one is the float of the same decimal text.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from itertools import product
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from studies.catalogue import STUDIES
from studies.catalogue import paper as pv

ROOT = Path(__file__).parents[1]
TEX = Path(os.environ.get("DSLC_PAPER", Path(__file__).parents[2] / "shared" / "paper" / "dslc-paper.tex"))
needs_tex = pytest.mark.skipif(not TEX.is_file(), reason=f"the paper's source is not at {TEX} (set DSLC_PAPER)")
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


@pytest.fixture(scope="module")
def tex_lines() -> list[str]:
    return TEX.read_text(encoding="utf-8").splitlines()


def _numbers(line: str) -> list[float]:
    """The numbers of a tabular row, citations and macros' digits left out."""
    line = re.sub(r"\\cite\{[^}]*\}", "", line)
    line = re.sub(r"\\(cmidrule|multirow|multicolumn)\{[^}]*\}(\[[^]]*\])?(\{[^}]*\})?", "", line)
    return [float(x) for x in NUMBER.findall(line)]


def _collapse(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip()


# ---------------------------------------------------------------------------- data and metadata
def test_every_csv_is_described_and_loads():
    """Each NAME.csv of the catalogue is described once, by the .toml of the study module it
    lies beside; names() lists them in the paper's order."""
    folder = ROOT / "studies" / "catalogue"
    described = {}
    for path in sorted(folder.glob("*.toml")):
        assert (folder / f"{path.stem}.py").is_file(), f"{path.name} lies beside no study module"
        for name in tomllib.loads(path.read_text())["tables"]:
            assert name not in described
            described[name] = path.stem.replace("_", "-")
    assert sorted(f.stem for f in folder.glob("*.csv")) == sorted(described)
    assert sorted(pv.names()) == sorted(described)
    assert [pv.load(n).tex_lines for n in pv.names()] == sorted(pv.load(n).tex_lines for n in pv.names())
    for name in pv.names():
        t = pv.load(name)
        assert t.study == described[name] and t.name == name
        assert t.kind in pv.KINDS and t.study in STUDIES and t.label and t.caption
        assert t.tex_lines[0] < t.tex_lines[1]
        frame = t.to_pandas()
        assert len(frame) > 0 and list(frame.columns[-5:]) == list(pv.VALUE_COLUMNS)
        assert set(frame.metric) <= set(t.units), f"{name}: every metric needs its unit"
        assert set(t.run_columns) <= set(frame.metric) and set(t.controllers) <= set(frame.controller)
        assert all(isinstance(c.tex_line, int) and c.what and c.value for c in t.conditions)
        assert frame.value.notna().all() and (frame.value > 0).all()
        claims = frame.unit == pv.CLAIM
        assert (frame.metric[claims] == "stabilized").all() and (frame.value[claims] == 1).all()
        frame.iloc[0, 0] = "changed"  # to_pandas is a copy
        assert t.frame.iloc[0, 0] != "changed"


def test_unknown_table_names_the_known_ones():
    with pytest.raises(ValueError, match=f"must be one of {', '.join(pv.names())}; got 'table-performance'"):
        pv.load("table-performance")


def test_kinds_and_studies_of_the_paper_tables():
    kinds = {name: pv.load(name).kind for name in pv.names()}
    assert {n for n, k in kinds.items() if k == "experiment"} == {
        "affine_experiment", "containment_experiment", "general_formation_experiment",
        "affine_completion", "containment_completion", "general_formation_completion"}
    studies = {name: pv.load(name).study for name in pv.names()}
    assert studies["table_performance"] == "table-performance" and studies["compute_time"] == "compute-time"
    assert studies["affine_experiment"] == "affine" and studies["containment_experiment"] == "containment"
    assert pv.tables_of("affine") == ("affine_experiment", "affine_completion")
    assert pv.tables_of("learning-ablation") == ()
    assert sorted(n for s in STUDIES for n in pv.tables_of(s)) == sorted(pv.names())
    # a study's paper field names exactly the tables beside it
    assert all(s.paper == pv.tables_of(s.name) for s in STUDIES.values())
    assert {s.name for s in STUDIES.values() if s.kind == "paper"} == {t.study for t in map(pv.load, pv.names())}
    # the general-formation experiments have no study of their own setting
    assert not pv.load("general_formation_experiment").same_setting


def test_shapes():
    perf = pv.load("table_performance").to_pandas()
    betas = [f"{b / 10:g}" for b in range(1, 11)]
    want = set(product(["dslc", "drhrl", "drmpc"], betas, [2, 4, 6], ["IAE", "ITAE", "Jc"]))
    assert len(perf) == 270 == len(want)
    assert set(map(tuple, perf[["controller", "beta", "robots", "metric"]].itertuples(index=False))) == want
    ct = pv.load("compute_time").to_pandas()
    assert (ct.controller == "dslc").sum() == 12 and (ct.controller == "drmpc").sum() == 9   # DRMPC: "--" at M = 100
    assert 100 not in set(ct.robots[ct.controller == "drmpc"])
    sizes = {"affine_experiment": 4, "containment_experiment": 4, "general_formation_experiment": 16,
             "affine_completion": 4, "containment_completion": 4, "general_formation_completion": 16,
             "scalability": 2, "mismatched_beta": 8, "heterogeneous_beta": 4, "attacker_linear": 1}
    assert {n: len(pv.load(n).frame) for n in sizes} == sizes
    # the paper bolds the best method in each (beta, M, metric) column: 90 columns
    assert perf.bold.sum() == 90
    best = perf.loc[perf.groupby(["beta", "robots", "metric"]).value.idxmin()]
    assert best.bold.all()


def test_package_data_is_declared():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert {"*.csv", "*.toml"} <= set(data["studies.catalogue"])


# ---------------------------------------------------------------------------- against the .tex
@needs_tex
def test_captions_and_labels_are_the_papers(tex_lines):
    text = _collapse("\n".join(tex_lines))
    for name in pv.names():
        t = pv.load(name)
        assert _collapse(t.caption) in text, name
        first, last = t.tex_lines
        assert f"\\label{{{t.label}}}" in "\n".join(tex_lines[first - 1:last]), name
        for c in t.conditions:
            assert 1 <= c.tex_line <= len(tex_lines)


@needs_tex
def test_performance_table_against_the_tex(tex_lines):
    """All 270 values and their bold flags, from the tabular rows of access-control-performance."""
    start = next(i for i, line in enumerate(tex_lines) if "\\label{access-control-performance}" in line)
    begin = max(i for i in range(start) if "\\begin{tabular}" in tex_lines[i])
    parsed, beta = {}, None
    for i in range(begin, start):
        line = tex_lines[i]
        if (m := re.search(r"\\beta=(\d+(?:\.\d+)?)", line)):
            beta = m.group(1)
        if (m := re.search(r"(DSLC|DRHRL|DRMPC)", line)) is None or "&" not in line:
            continue
        cells = line.split("&")[2:]
        assert len(cells) == 9, line
        for k, cell in enumerate(cells):
            (value,) = _numbers(cell)
            key = (m.group(1).lower(), beta, (2, 4, 6)[k // 3], ("IAE", "ITAE", "Jc")[k % 3])
            parsed[key] = (value, "textbf" in cell, i + 1)
    perf = pv.load("table_performance").to_pandas()
    assert len(parsed) == 270
    for r in perf.itertuples():
        assert parsed[(r.controller, r.beta, r.robots, r.metric)] == (r.value, r.bold, r.tex_line)
    # spot checks read off the table by eye
    spot = perf.set_index(["controller", "beta", "robots", "metric"]).value
    assert spot[("dslc", "0.1", 2, "IAE")] == 0.57 and spot[("drmpc", "0.8", 6, "Jc")] == 4833.78
    assert spot[("drhrl", "0.3", 4, "ITAE")] == 59 and spot[("dslc", "0.7", 6, "Jc")] == 4.38


@needs_tex
def test_compute_time_table_against_the_tex(tex_lines):
    start = next(i for i, line in enumerate(tex_lines) if "\\label{tab:computation_time}" in line)
    end = next(i for i in range(start, len(tex_lines)) if "\\end{tabular}" in tex_lines[i])
    parsed, robots = {}, None
    for i in range(start, end):
        m = re.match(r"\s*(?:\\multirow\{\d+\}\{\*\}\{(\d+)\})?\s*&\s*([\d.]+)\s*&\s*\$?([\d.]+)\s*\$?\s*&\s*\$?([\d.]+|--)",
                     tex_lines[i])
        if m is None:
            continue
        robots = int(m.group(1)) if m.group(1) else robots
        parsed[("dslc", m.group(2), robots)] = (float(m.group(3)), i + 1)
        if m.group(4) != "--":
            parsed[("drmpc", m.group(2), robots)] = (float(m.group(4)), i + 1)
    table = pv.load("compute_time").to_pandas()
    assert len(parsed) == len(table) == 21
    for r in table.itertuples():
        assert parsed[(r.controller, r.beta, r.robots)] == (r.value, r.tex_line)


@needs_tex
def test_every_value_is_on_its_line(tex_lines):
    """Every numeric value of every CSV is one of the numbers of the .tex line it names, in bold
    there where the CSV says bold."""
    for name in pv.names():
        for r in pv.load(name).to_pandas().itertuples():
            line = tex_lines[r.tex_line - 1]
            if r.unit == pv.CLAIM:
                assert re.search(r"stabiliz|effectiveness", line), (name, r.tex_line)
                continue
            assert r.value in _numbers(line), (name, r.value, r.tex_line)
            bolds = [float(x) for x in re.findall(r"\\textbf\{\s*(-?\d+(?:\.\d+)?)\}", line)]
            if r.bold:
                assert r.value in bolds, (name, r.value, r.tex_line)
            else:   # the same number may stand bold elsewhere on the line
                assert _numbers(line).count(r.value) > bolds.count(r.value), (name, r.value, r.tex_line)


@needs_tex
def test_small_tables_row_by_row(tex_lines):
    """The experiment tables in the order the .tex rows give them."""
    gf = pv.load("general_formation_experiment").to_pandas()
    for line_no in sorted(set(gf.tex_line)):
        sel = gf[gf.tex_line == line_no]
        order = [(4, "I"), (4, "II"), (6, "I"), (6, "II")]
        got = [sel[(sel.robots == m) & (sel.scenario == s)].value.item() for m, s in order]
        assert got == _numbers(tex_lines[line_no - 1].split("&", 2)[2])
    for name in ("affine_experiment", "containment_experiment"):
        t = pv.load(name).to_pandas()
        for line_no in sorted(set(t.tex_line)):
            sel = t[t.tex_line == line_no]
            assert [sel[sel.beta == b].value.item() for b in ("0.5", "1")] == _numbers(tex_lines[line_no - 1])
    done = pd.concat([pv.load(n).to_pandas() for n in ("containment_completion", "affine_completion",
                                                        "general_formation_completion")])
    for line_no in sorted(set(done.tex_line)):
        sel = done[done.tex_line == line_no]
        beta, dslc, drhrl = _numbers(tex_lines[line_no - 1])[-3:]
        assert set(sel.beta) == {f"{beta:g}"}
        assert (sel[sel.controller == "dslc"].value.item(), sel[sel.controller == "drhrl"].value.item()) == (dslc, drhrl)


@needs_tex
def test_figure_settings_against_the_tex(tex_lines):
    first, last = pv.load("heterogeneous_beta").tex_lines
    caption = next(line for line in tex_lines[first - 1:last] if "\\caption" in line)
    vectors = [";".join(f"{float(v):g}" for v in vec.split(","))
               for vec in re.findall(r"\\vec\s*\\beta=\(([\d.,]+)\)", caption)]
    assert vectors == list(pv.load("heterogeneous_beta").frame.beta)
    mb_table = pv.load("mismatched_beta")
    line = tex_lines[mb_table.conditions[0].tex_line - 1]
    m = re.findall(r"learned under \$\\beta = ([\d.]+)\$[^$]*\$\\beta = ([\d.,]+)\$", line)
    mb = mb_table.to_pandas()
    assert [(t, b.split(",")) for t, b in m] == [(t, list(mb.beta[mb.train_beta == t])) for t in ("0.4", "0.7")]


# ---------------------------------------------------------------------------- compare
def _paper(rows, keys=("controller", "beta", "robots"), **meta) -> pv.PaperTable:
    frame = pd.DataFrame(rows, columns=[*keys, "metric", "value", "unit", "bold", "tex_line"])
    base = dict(name="synthetic", label="l", caption="c", tex_lines=(1, 2), kind="simulation",
                study="table-performance", same_setting=True, keys=tuple(keys), frame=frame)
    return pv.PaperTable(**{**base, **meta})


def _runs(cells) -> pd.DataFrame:
    """cells: (controller, beta, robots, [(IAE, status), ...]) -> runs.csv-like rows."""
    rows = [{"controller": c, "beta": b, "robots": m, "seed": s, "attack": "learned", "IAE": v, "status": st}
            for c, b, m, vals in cells for s, (v, st) in enumerate(vals)]
    return pd.DataFrame(rows)


def test_compare_labels_known_cells():
    ok, dv, err = "ok", "diverged", "error"
    paper = _paper([("dslc", "0.1", 2, "IAE", 10.0, "u", False, 1),    # mean 10 +- h: within the CI
                    ("dslc", "0.2", 2, "IAE", 10.0, "u", False, 1),    # mean 19, h 2.48; median 19: factor 1.9
                    ("dslc", "0.3", 2, "IAE", 10.0, "u", False, 1),    # one run at 30: factor 3
                    ("dslc", "0.4", 2, "IAE", 10.0, "u", False, 1),    # no runs
                    ("dslc", "0.5", 2, "IAE", 10.0, "u", False, 1),    # two of three diverged
                    ("dslc", "0.6", 2, "IAE", 10.0, "u", False, 1),    # one of three diverged, median 11
                    ("dslc", "0.7", 2, "IAE", 10.0, "u", False, 1),    # errors only
                    ("dslc", "0.8", 2, "IAE", 10.0, "u", False, 1),    # one run at 20: factor exactly 2
                    ("dslc", "0.9", 2, "IAE", 10.0, "u", False, 1),    # one run at 5: factor exactly 2
                    ("drhrl", "0.4;0.8", 2, "IAE", 4.0, "u", False, 1)])  # a per-robot beta vector
    runs = _runs([("dslc", 0.1, 2, [(9.0, ok), (10.0, ok), (11.0, ok)]),
                  ("dslc", 0.2, 2, [(18.0, ok), (19.0, ok), (20.0, ok)]),
                  ("dslc", 0.3, 2, [(30.0, ok)]),
                  ("dslc", 0.5, 2, [(math.inf, dv), (math.inf, dv), (5.0, ok)]),
                  ("dslc", 0.6, 2, [(9.0, ok), (math.inf, dv), (11.0, ok)]),
                  ("dslc", 0.7, 2, [(10.0, err)]),
                  ("dslc", 0.8, 2, [(20.0, ok)]),
                  ("dslc", 0.9, 2, [(5.0, ok)]),
                  ("drhrl", "0.4;0.8", 2, [(4.0, ok), (4.0, ok)]),
                  ("dslc", 0.1, 4, [(1e3, ok)])])     # another team size: not in the cell
    runs = pd.concat([runs, _runs([("dslc", 0.1, 2, [(1e3, ok)])]).assign(attack="linear")], ignore_index=True)
    out = pv.compare(_paper(paper.frame.values.tolist(), select={"attack": "learned"}), runs)
    assert list(out.agreement) == ["within_ci", "within_factor", "outside", "no_data", "diverged", "within_factor",
                                   "no_data", "within_factor", "within_factor", "within_ci"]
    assert list(out.n) == [3, 3, 1, 0, 3, 3, 0, 1, 1, 2] and list(out.diverged) == [0, 0, 0, 0, 2, 1, 0, 0, 0, 0]
    half = stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3)     # s = 1, n = 3
    assert out.ci95[0] == pytest.approx(half, rel=1e-12) and out["mean"][1] == pytest.approx(19.0)
    assert out.ratio[1] == pytest.approx(1.9) and out["median"][5] == 11.0 and math.isinf(out["mean"][5])
    assert math.isnan(out.ci95[2]) and math.isnan(out["median"][3])
    # without select, the linear-attack run joins the first cell and moves its mean far away
    wide = pv.compare(paper, runs)
    assert wide.n[0] == 4 and wide["mean"][0] > 200
    # a tighter factor moves the factor-1.9 cell outside
    assert pv.compare(paper, runs, factor=1.5).agreement[1] == "outside"
    assert pv.agreement_counts(out) == {"no_data": 2, "diverged": 1, "claim_holds": 0, "within_ci": 2,
                                        "within_factor": 4, "outside": 1}


def test_compare_claims_labels_and_column_maps():
    paper = _paper([("dslc", 100, "stabilized", 1.0, "claim", False, 1),
                    ("dslc", 1000, "stabilized", 1.0, "claim", False, 1),
                    ("dslc", 12, "stabilized", 1.0, "claim", False, 1)],
                   keys=("controller", "robots"), controllers={"dslc": "dslc-deployed"})
    runs = pd.DataFrame({"controller": ["dslc-deployed"] * 4 + ["dslc"], "robots": [100, 100, 1000, 1000, 12],
                         "beta": [0.1, 1.0, 0.1, 1.0, 0.5], "status": ["ok", "ok", "ok", "diverged", "ok"]})
    out = pv.compare(paper, runs)
    assert list(out.agreement) == ["claim_holds", "diverged", "no_data"] and list(out.n) == [2, 2, 0]
    timing = _paper([("dslc", "0.1", 2, "compute_ms", 1.0, "ms", False, 1)], run_columns={"compute_ms": "compute_ms_median"})
    runs = pd.DataFrame({"controller": ["dslc"] * 2, "beta": [0.1, 0.1], "robots": [2, 2], "status": ["ok", "ok"],
                         "compute_ms_median": [1.5, np.nan]})
    out = pv.compare(timing, runs)
    assert (out["median"][0], out.missing[0], out.agreement[0]) == (1.5, 1, "within_factor")


def test_compare_refuses_bad_input():
    paper = pv.load("table_performance")
    with pytest.raises(ValueError, match="factor"):
        pv.compare(paper, pd.DataFrame(), factor=1.0)
    runs = pd.DataFrame({"controller": ["dslc"], "beta": [0.1], "robots": [2], "status": ["ok"], "IAE": [1.0]})
    with pytest.raises(ValueError, match="attack, ITAE, Jc"):
        pv.compare(paper, runs)


def test_compare_on_the_performance_table_counts_every_cell():
    paper = pv.load("table_performance")
    frame = paper.to_pandas()
    # runs at exactly the paper's values, 3 seeds each with a spread: every cell within its CI
    cells = frame.pivot_table(index=["controller", "beta", "robots"], columns="metric", values="value").reset_index()
    runs = pd.concat([cells.assign(**{m: cells[m] * f for m in ("IAE", "ITAE", "Jc")}, seed=s)
                      for s, f in enumerate((0.9, 1.0, 1.1))], ignore_index=True).assign(status="ok", attack="learned")
    out = pv.compare(paper, runs)
    assert len(out) == 270 and (out.agreement == "within_ci").all()
