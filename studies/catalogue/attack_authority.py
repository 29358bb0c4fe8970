"""``attack-authority``: IAE against the attack box, the defence box fixed.

ratio = attack bound / defence bound in :data:`RATIOS`; lqr, frozen, dslc, drhrl, drmpc;
beta = 0.5, 1; M = 2, 4 (DRMPC 2 only); 5 seeds; unattacked and under the attacker trained
alongside DSLC *at each bound* (the attack the paper's learner prepares for; a best response
per (controller, bound) would take 100 trainings of 32 closed-loop runs each on this grid).
``--attack`` replaces it (``linear``, ``best-response``), ``--ratios`` the ratios.  The
unattacked runs are made at every bound, because DSLC's learner and DRMPC plan against the
attack box even when no attack comes.  DRMPC runs on 2 robots only: its min-max over a larger
attack box costs far more per run as the box grows, which would make
the 4-robot cells take hours on two cores.

The breakdown ratio of a (controller, beta, M) is the smallest ratio at which the median IAE
exceeds 10 times the unattacked median at that ratio, or at least half the runs diverge
(:func:`studies.tables.breakdown_table`).  Writes ``table_attack_authority.csv``,
``breakdown_attack_authority.csv`` and ``figures/attack_authority_iae.png``; ``study.json``
records the ratios and the breakdown table.  ``--quick``: M = 2, ratios 0.25, 1, 2, 1 seed.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from workbench.io import atomic_write_text

from .. import plots, tables
from ..sweep import SweepSpec, beta_label
from .base import (PAPER_METRICS, Study, StudyResult, defence_bound, figure_folder, frame_text, ratios_of,
                   run_records, shown, split_findings, sweep_figures)

#: Attack bound / defence bound of the study.
RATIOS = (0.25, 0.5, 1.0, 1.5, 2.0)
TABLE = "table_attack_authority.csv"
BREAKDOWN = "breakdown_attack_authority.csv"
FIGURE = "attack_authority_iae.png"
#: The learner family, whose breakdown is compared with LQR's.
LEARNERS = ("frozen", "dslc", "drhrl")
#: "Grows with the attack box": the unattacked median IAE at the largest ratio above this
#: multiple of the median at the smallest.
GROWTH = 2.0


def write_tables(folder: Path, spec: SweepSpec) -> list[Path]:
    """``table_attack_authority.csv`` and ``breakdown_attack_authority.csv`` from runs.csv."""
    frame = tables.authority_table(run_records(folder), defence_bound(spec))
    path, brk = folder / TABLE, folder / BREAKDOWN
    atomic_write_text(path, tables.to_csv_text(frame))
    atomic_write_text(brk, tables.to_csv_text(tables.breakdown_table(frame)))
    return [path, brk]


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The IAE-against-ratio figure (when the table is written), then the sweep's comparison figures."""
    written = []
    if (folder / TABLE).exists():
        path = figure_folder(folder) / FIGURE
        brk = folder / BREAKDOWN
        plots.authority_figure(folder / TABLE, brk if brk.exists() else None, path)
        written.append(path)
    return written + sweep_figures(folder, spec)


def summary_text(folder: Path) -> str:
    """The attacked rows of the table and the breakdown ratios, for the terminal."""
    tab = pd.read_csv(folder / TABLE)
    tab = tab[tab.attack != "none"][["controller", "attack", "beta", "robots", "ratio", "IAE_mean", "IAE_ci95",
                                     "IAE_median", "n", "diverged"]]
    return (frame_text(tab) + "\n\nbreakdown ratio (median IAE > 10 x unattacked, or half the runs diverged):\n"
            + frame_text(pd.read_csv(folder / BREAKDOWN)))


def record(result: StudyResult) -> dict:
    """``study.json``'s ``ratios`` and ``breakdown`` (per sweep)."""
    return {"ratios": {sub or ".": ratios_of(spec) for sub, spec in result.specs.items()},
            "breakdown": {sub or ".": pd.read_csv(result.folders[sub] / BREAKDOWN).to_dict("records")
                          for sub in result.specs}}


def _ratio(v) -> float:
    """A breakdown ratio, ``not reached`` (empty) as infinity."""
    return math.inf if v != v else float(v)


def findings(result: StudyResult) -> list:
    """Per (beta, M):

    * each learner (frozen, dslc, drhrl) breaks down at a larger ratio than LQR (a ratio not
      reached counts as beyond the grid);
    * DSLC's online learning moves its breakdown beyond its untrained start's;
    * unattacked, DSLC's IAE does not grow with the attack box (the median at the largest
      ratio at most :data:`GROWTH` x the median at the smallest).
    """
    if not result.has(BREAKDOWN) or not result.has(TABLE):
        return []
    brk = result.table(BREAKDOWN)
    at = {(r.controller, r.beta, r.robots): _ratio(r.breakdown_ratio) for r in brk.itertuples()}
    out = []
    for first, second, claim in [(c, "lqr", f"{c} breaks down at a larger attack/defence ratio than LQR")
                                 for c in LEARNERS] + \
            [("dslc", "frozen", "DSLC's online learning moves its breakdown beyond its untrained start's")]:
        cells = [(f"M = {m}, beta = {beta_label(beta)}", value > at[(second, beta, m)],
                  f"breakdown {first} {shown(value)}, {second} {shown(at[(second, beta, m)])}")
                 for (ctrl, beta, m), value in at.items() if ctrl == first and (second, beta, m) in at]
        out += split_findings(claim + " (inf: not reached on the grid)", cells)
    tab = result.table(TABLE)
    calm = tab[(tab.attack == "none") & (tab.controller == "dslc")]
    cells = []
    for (beta, m), sel in calm.groupby(["beta", "robots"], sort=False):
        sel = sel.sort_values("ratio")
        if len(sel) > 1:
            lo, hi = float(sel.IAE_median.iloc[0]), float(sel.IAE_median.iloc[-1])
            cells.append((f"M = {m}, beta = {beta_label(beta)}", hi <= GROWTH * lo,
                          f"unattacked median IAE {shown(lo)} at ratio {shown(sel.ratio.iloc[0])}, "
                          f"{shown(hi)} at {shown(sel.ratio.iloc[-1])}"))
    out += split_findings(f"unattacked, DSLC's IAE does not grow with the attack box (at most {GROWTH:g} x "
                          f"from the smallest to the largest ratio)", cells)
    return out


STUDY = Study(
    name="attack-authority",
    help="IAE against attack bound / defence bound per controller, breakdown ratios",
    summary="IAE against the attack bound / defence bound ratio, DSLC-trained attacker per bound",
    sweeps={"": SweepSpec(controllers=("lqr", "frozen", "dslc", "drhrl", "drmpc"), robots=(2, 4), betas=(0.5, 1.0),
                          seeds=5, attacks=("none", "learned"), config=PAPER_METRICS, max_robots={"drmpc": 2})},
    order=110,
    kind="workbench",
    quick={"robots": (2,), "ratios": (0.25, 1.0, 2.0)},
    ratios=RATIOS,
    tables=write_tables,
    figures=figures,
    summary_text=summary_text,
    findings=findings,
    record=record,
)
