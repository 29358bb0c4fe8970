"""Paper tables: statistics against hand-computed answers on small synthetic frames, and the
.md / .tex companions (mean +- CI [median], diverged count, booktabs)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from studies import tables


def _rows(values, controller="a", robots=2, beta="0.5", statuses=None):
    statuses = statuses or ["ok"] * len(values)
    return [{"controller": controller, "robots": robots, "beta": beta, "seed": s, "attack": "linear",
             "attack_bound": "1", "task": "formation", "IAE": v, "ITAE": 2 * v, "Jc": 3 * v, "status": st,
             "compute_ms_median": 1.0} for s, (v, st) in enumerate(zip(values, statuses))]


def test_mean_ci_is_the_student_t_interval():
    mean, half, n = tables.mean_ci([1.0, 2.0, 3.0])
    assert (mean, n) == (2.0, 3)
    assert half == pytest.approx(stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3), rel=1e-12)   # s = 1
    assert math.isnan(tables.mean_ci([4.0])[1])                                           # one seed: no interval


def test_one_diverged_seed_shows_as_inf_with_its_median_and_count():
    rows = _rows([1.0, 2.0, math.inf], statuses=["ok", "ok", "diverged"]) + _rows([1.0, 3.0, 5.0], controller="b")
    frame = tables.performance_table(rows)
    a, b = frame.iloc[0], frame.iloc[1]
    assert math.isinf(a.IAE_mean_M2) and math.isnan(a.IAE_ci95_M2)
    assert a.IAE_median_M2 == 2.0 and a.diverged_M2 == 1 and a.n_M2 == 3
    assert b.IAE_mean_M2 == 3.0 and b.IAE_median_M2 == 3.0 and b.diverged_M2 == 0
    md = tables.markdown_table(frame)
    header, _, row_a, row_b = md.splitlines()[:4]
    assert [c.strip() for c in header.strip("|").split("|")][3:7] == ["IAE M=2", "ITAE M=2", "Jc M=2", "div M=2"]
    cells_a = [c.strip() for c in row_a.strip("|").split("|")]
    cells_b = [c.strip() for c in row_b.strip("|").split("|")]
    assert cells_a[3] == "inf [2]" and cells_a[6] == "1/3"                # shown, not hidden
    half = stats.t.ppf(0.975, 2) * 2.0 / math.sqrt(3)                      # s = 2 for 1, 3, 5
    assert cells_b[3] == f"3 ± {half:.2g} [3]" and cells_b[6] == "0/3"
    assert "diverged run counts with the metric inf" in md


def test_error_runs_are_not_counted():
    rows = _rows([1.0, 2.0, math.nan], statuses=["ok", "ok", "error"])
    line = tables.performance_table(rows).iloc[0]
    assert line.n_M2 == 2 and line.IAE_mean_M2 == 1.5 and line.diverged_M2 == 0


def test_stat_groups_find_every_statistic_of_each_table():
    rows = _rows([1.0, 2.0]) + _rows([2.0, 4.0], robots=4)
    perf = tables.performance_table(rows)
    groups = tables.stat_groups(perf.columns)
    assert [(g["name"], g["suffix"]) for g in groups] == [(m, s) for s in ("_M2", "_M4") for m in ("IAE", "ITAE", "Jc")]
    assert all(g["median"] and g["n"] and g["diverged"] for g in groups)
    explo = pd.DataFrame([{"defender": "a", "attack": "none", "IAE_mean": 1.0, "IAE_ci95": 0.1, "IAE_median": 1.0,
                           "n": 2, "diverged": 0, "exploitability": 0.5, "exploitability_ci95": 0.2,
                           "exploitability_median": 0.4, "worst_attack": "linear"}])
    groups = tables.stat_groups(explo.columns)
    assert [(g["name"], g["mean"]) for g in groups] == [("IAE", "IAE_mean"), ("exploitability", "exploitability")]
    header, rows_, _ = tables.table_cells(explo)
    assert header == ["defender", "attack", "IAE", "exploitability", "div", "worst_attack"]
    assert rows_[0] == ["a", "none", "1 +- 0.1 [1]", "0.5 +- 0.2 [0.4]", "0/2", "linear"]


def test_latex_is_booktabs_with_a_span_per_team_size(tmp_path):
    rows = _rows([1.0, 2.0, math.inf], statuses=["ok", "ok", "diverged"]) + _rows([2.0, 4.0, 6.0], robots=4)
    frame = tables.performance_table(rows)
    tex = tables.latex_table(frame, caption="x_y")
    assert "\\toprule" in tex and "\\midrule" in tex and "\\bottomrule" in tex
    assert "\\multicolumn{4}{c}{$M = 2$}" in tex and "\\cmidrule(lr){4-7} \\cmidrule(lr){8-11}" in tex
    body = tex.split("\\midrule\n")[1].split("\\bottomrule")[0].strip().splitlines()
    assert len(body) == 1 and body[0].count("&") == 3 + 2 * 4 - 1            # 3 keys + 2 x (3 metrics + div)
    assert "$\\infty$ [2]" in body[0] and "$\\pm$" in body[0] and "x\\_y" in tex
    csv = tmp_path / "table_performance.csv"
    written = tables.write_table(frame, csv)
    assert [p.name for p in written] == ["table_performance.csv", "table_performance.md", "table_performance.tex"]
    again = pd.read_csv(csv)
    assert np.isinf(again.IAE_mean_M2[0]) and again.diverged_M2[0] == 1
