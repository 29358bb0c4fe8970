"""``compute-time``: the paper's computation-time table (tab:computation_time).

Per-call compute time of DSLC and DRMPC at the paper's (M, beta) pairs, M = 2, 4, 6 and 100
(DRMPC up to 6 robots, as in the paper), under the linear attack.  The sweep writes
``compute_time.csv`` (:func:`studies.tables.compute_time_table`); the study adds
``figures/compute_time.png``.  The paper's values: ``compute_time.csv`` in ``compute_time.toml``.

Findings: DSLC's time per call below DRMPC's at every pair (as the paper's table shows), and
DSLC's time growing at most linearly with M (the paper: "approximately linearly").
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import matplotlib.ticker
import pandas as pd

from workbench.io import atomic_savefig

from .. import plots
from ..sweep import SweepSpec, beta_label
from . import paper
from .base import PAPER_METRICS, Study, StudyResult, figure_folder, frame_text, shown, split_findings, sweep_figures

#: The paper's computation-time table: (robots, beta) pairs.
PAIRS = ((2, 0.1), (2, 0.4), (2, 0.7), (4, 0.2), (4, 0.5), (4, 0.8), (6, 0.3), (6, 0.6), (6, 0.9),
         (100, 0.1), (100, 0.4), (100, 0.7))
TABLE = "compute_time.csv"
FIGURE = "compute_time.png"
#: "Approximately linear": the time per robot at the largest team at most this multiple of the smallest's.
LINEAR_SLACK = 2.0


def compute_figure(runs_csv, path) -> None:
    """Median compute time per call [ms] against team size, one line per controller."""
    runs = pd.read_csv(runs_csv)
    runs = runs[runs["status"] != "error"]
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for ctrl, sel in runs.groupby("controller", sort=False):
        means = sel.groupby("robots")["compute_ms_median"].mean()
        ax.plot(means.index, means.values, "o-", label=ctrl)
    ax.set_xlabel("robots M")
    ax.set_ylabel("compute time per call [ms]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(sorted(runs["robots"].unique()))
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    plots.log_ticks(ax)
    ax.set_title("median compute time per controller call (mean over seeds and beta)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """``compute_time.png``, then the sweep's comparison figures."""
    path = figure_folder(folder) / FIGURE
    compute_figure(folder / "runs.csv", path)
    return [path] + sweep_figures(folder, spec)


def summary_text(folder: Path) -> str:
    """``compute_time.csv`` for the terminal."""
    return frame_text(pd.read_csv(folder / TABLE))


def findings(result: StudyResult) -> list:
    """DSLC faster than DRMPC per (attack, M, beta); DSLC's time at most linear in M."""
    if not result.has(TABLE):
        return []
    tab = result.table(TABLE)
    out = []
    if {"dslc", "drmpc"} <= set(tab.columns):
        cells = [(f"{r.attack}, M = {r.robots}, beta = {beta_label(r.beta)}", r.dslc < r.drmpc,
                  f"dslc {shown(r.dslc)} ms, drmpc {shown(r.drmpc)} ms")
                 for r in tab.itertuples() if r.dslc == r.dslc and r.drmpc == r.drmpc]
        out += split_findings("DSLC computes faster per call than DRMPC, as the paper's table shows", cells)
    if "dslc" in tab.columns and tab.robots.nunique() > 1:
        per = tab.groupby("robots")["dslc"].mean()
        small, large = per.index.min(), per.index.max()
        growth = (per[large] / large) / (per[small] / small)
        out += split_findings(f"DSLC's compute time grows at most linearly with M (time per robot at M = {large} "
                              f"at most {LINEAR_SLACK:g} x that at M = {small})",
                              [(f"M = {small} .. {large}", growth <= LINEAR_SLACK,
                                f"{shown(per[small])} ms at M = {small}, {shown(per[large])} ms at M = {large}, "
                                f"per-robot ratio {shown(growth)}")])
    return out


STUDY = Study(
    name="compute-time",
    help="paper's compute-time table: dslc, drmpc per call at its (M, beta), up to M 100",
    summary="compute time per call at 2, 4, 6 and 100 robots",
    sweeps={"": SweepSpec(controllers=("dslc", "drmpc"), groups=PAIRS, seeds=1, attacks=("linear",),
                          config=PAPER_METRICS, max_robots={"drmpc": 6})},
    order=20,
    kind="paper",
    paper=paper.tables_of("compute-time"),
    figures=figures,
    summary_text=summary_text,
    findings=findings,
)
