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
records the ratios and the breakdown table.  ``--quick``: M = 2, ratios 0.25, 1, 2, 1 seed, without DRMPC (whose
min-max over the largest attack box takes most of the quick version's time otherwise).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from workbench.io import atomic_savefig, atomic_write_text

from .. import plots, tables
from ..sweep import SweepSpec, beta_label
from .base import (PAPER_METRICS, Study, StudyResult, defence_bound, frame_text, ratios_of,
                   run_records, shown, split_findings, table_figures)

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
#: The range of ratios in which every controller is claimed to break down.
BREAKDOWN_RANGE = (0.5, 2.0)
#: "About half of LQR's IAE": a learner's attacked median IAE at most this multiple of LQR's,
#: at every ratio up to :data:`SMALL_RATIO`.
HALF_OF_LQR = 0.7
SMALL_RATIO = 0.5


def write_tables(folder: Path, spec: SweepSpec) -> list[Path]:
    """``table_attack_authority.csv`` and ``breakdown_attack_authority.csv`` from runs.csv."""
    frame = tables.authority_table(run_records(folder), defence_bound(spec))
    path, brk = folder / TABLE, folder / BREAKDOWN
    atomic_write_text(path, tables.to_csv_text(frame))
    atomic_write_text(brk, tables.to_csv_text(tables.breakdown_table(frame)))
    return [path, brk]


#: Colours of the controllers in the attack-authority figure.
CONTROLLER_COLOURS = {"lqr": "tab:gray", "frozen": "tab:green", "dslc": "tab:blue", "drhrl": "tab:purple",
                      "drmpc": "tab:red"}



def authority_figure(table_csv, breakdown_csv, path, attack: str | None = None) -> None:
    """IAE against the authority ratio (attack bound / defence bound), one line per controller
    (mean and 95 % CI band under ``attack``, default :func:`studies.tables.attacked_name`;
    dotted: the unattacked median), log scale, one
    panel per (beta, robots).  Where seeds diverged: open marker = median, x at the top =
    median inf, nd = n diverged.  A vertical tick marks each controller's breakdown ratio."""
    tab = pd.read_csv(table_csv)
    brk = pd.read_csv(breakdown_csv) if breakdown_csv is not None else None
    attack = attack or tables.attacked_name(tab) or "none"
    panels, rows, cols = plots.panel_grid(tab)
    fig, axes = plt.subplots(rows, cols, figsize=(3.8 * cols, 3.1 * rows), squeeze=False, sharex=True)
    for ax, (beta, m) in zip(axes.ravel(), panels):
        sel = tab[(tab.beta == beta) & (tab.robots == m)]
        vals = np.concatenate([sel.IAE_mean.to_numpy(float), sel.IAE_median.to_numpy(float)])
        vals = vals[np.isfinite(vals) & (vals > 0)]
        for ctrl in dict.fromkeys(sel.controller):
            colour = CONTROLLER_COLOURS.get(ctrl, "k")
            line = sel[(sel.controller == ctrl) & (sel.attack == attack)].sort_values("ratio")
            base = sel[(sel.controller == ctrl) & (sel.attack == "none")].sort_values("ratio")
            r, mean, ci = line.ratio.to_numpy(float), line.IAE_mean.to_numpy(float), line.IAE_ci95.to_numpy(float)
            finite = np.isfinite(mean)
            ax.plot(r[finite], mean[finite], "-o", ms=3, lw=1.2, color=colour, label=ctrl)
            band = finite & np.isfinite(ci)
            if band.any():
                # a lower edge at or below 0 has no place on a log axis: it is cut at the panel's bottom
                floor = vals.min() / 3 if vals.size else 1e-9
                ax.fill_between(r[band], np.maximum(mean[band] - ci[band], floor), mean[band] + ci[band],
                                color=colour, alpha=0.10, lw=0)
            bad = ~finite
            med = line.IAE_median.to_numpy(float)
            for ri, mi, d in zip(r[bad], med[bad], line.diverged.to_numpy()[bad]):
                if np.isfinite(mi):
                    ax.plot(ri, mi, "o", ms=6, mfc="none", color=colour)
                    ax.annotate(f"{d}d", (ri, mi), fontsize=6, color=colour, xytext=(2, 2), textcoords="offset points")
                else:
                    ax.plot(ri, 0.96, "x", ms=6, color=colour, transform=ax.get_xaxis_transform(), clip_on=False)
                    ax.annotate(f"{d}d", (ri, 0.96), xycoords=ax.get_xaxis_transform(), fontsize=6, color=colour,
                                xytext=(2, -8), textcoords="offset points")
            if not base.empty:
                bm = base.IAE_median.to_numpy(float)
                ok = np.isfinite(bm)
                ax.plot(base.ratio.to_numpy(float)[ok], bm[ok], ":", lw=1.0, color=colour)
            if brk is not None:
                hit = brk[(brk.controller == ctrl) & (brk.beta == beta) & (brk.robots == m)]
                if len(hit) and np.isfinite(float(hit.breakdown_ratio.iloc[0])):
                    # one row of markers per controller, so that equal breakdown ratios stay visible
                    k = list(dict.fromkeys(sel.controller)).index(ctrl)
                    ax.plot(float(hit.breakdown_ratio.iloc[0]), 0.03 + 0.045 * k, "^", ms=5, color=colour,
                            transform=ax.get_xaxis_transform(), clip_on=False)
        ax.set_yscale("log")
        plots.log_ticks(ax, (1.0, 2.0, 5.0))
        if vals.size:
            ax.set_ylim(vals.min() / 3, vals.max() * 3)
        ax.set_title(f"beta = {beta:g}, M = {m}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("attack bound / defence bound")
    for ax in axes[:, 0]:
        ax.set_ylabel("IAE")
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, bbox_to_anchor=(0.5, -0.05))
    fig.suptitle(f"attack authority: IAE under the {attack} attack trained at each bound (mean, 95 % CI band)\n"
                 "dotted: unattacked median; triangle at the bottom: breakdown ratio; open marker: median where seeds "
                 "diverged (x at the top: median inf, nd = n diverged)", fontsize=8, y=1.02)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The IAE-against-ratio figure (when the table is written), then the sweep's comparison figures."""
    brk = folder / BREAKDOWN
    return table_figures(folder, spec, TABLE, FIGURE,
                         lambda table, path: authority_figure(table, brk if brk.exists() else None, path))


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
    * every controller breaks down at a ratio in :data:`BREAKDOWN_RANGE` (not reached on the
      grid does not hold);
    * under a small attack box the learners concede about half of LQR's IAE
      (:func:`_small_box_findings`);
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
    lo, hi = BREAKDOWN_RANGE
    largest = {(r.controller, r.beta, r.robots): getattr(r, "largest_ratio", math.nan) for r in brk.itertuples()}
    cells = [(f"{ctrl}, M = {m}, beta = {beta_label(beta)}", lo <= value <= hi,
              f"breakdown {shown(value)}" + (f" (not reached up to ratio {shown(largest[(ctrl, beta, m)])})"
                                             if math.isinf(value) else ""))
             for (ctrl, beta, m), value in at.items()]
    out += split_findings(f"every controller breaks down at an attack/defence ratio between {lo:g} and {hi:g}", cells)
    tab = result.table(TABLE)
    out += _small_box_findings(tab)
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


def _small_box_findings(tab: pd.DataFrame) -> list:
    """Per (learner, beta, M, ratio <= :data:`SMALL_RATIO`): the learner's attacked median IAE at
    most :data:`HALF_OF_LQR` x LQR's at the same ratio."""
    attacked = tab[(tab.attack != "none") & (tab.ratio <= SMALL_RATIO)]
    lqr = {(r.beta, r.robots, r.ratio): float(r.IAE_median) for r in attacked[attacked.controller == "lqr"].itertuples()}
    cells = []
    for r in attacked[attacked.controller.isin(LEARNERS)].itertuples():
        ref = lqr.get((r.beta, r.robots, r.ratio))
        if ref is None or not (ref > 0):
            continue
        share = float(r.IAE_median) / ref
        cells.append((f"{r.controller}, M = {r.robots}, beta = {beta_label(r.beta)}, ratio {shown(r.ratio)}",
                      share <= HALF_OF_LQR, f"median IAE {shown(r.IAE_median)} against LQR's {shown(ref)} "
                                            f"(x{shown(share)})"))
    return split_findings(f"under a small attack box (ratio <= {SMALL_RATIO:g}) the learner family concedes about "
                          f"half of LQR's IAE (median at most {HALF_OF_LQR:g} x LQR's)", cells)


STUDY = Study(
    name="attack-authority",
    help="IAE against attack bound / defence bound per controller, breakdown ratios",
    summary="IAE against the attack bound / defence bound ratio, DSLC-trained attacker per bound",
    sweeps={"": SweepSpec(controllers=("lqr", "frozen", "dslc", "drhrl", "drmpc"), robots=(2, 4), betas=(0.5, 1.0),
                          seeds=5, attacks=("none", "learned"), config=PAPER_METRICS, max_robots={"drmpc": 2})},
    order=110,
    kind="workbench",
    quick={"robots": (2,), "ratios": (0.25, 1.0, 2.0), "controllers": ("lqr", "frozen", "dslc", "drhrl")},
    ratios=RATIOS,
    tables=write_tables,
    figures=figures,
    summary_text=summary_text,
    findings=findings,
    record=record,
)
