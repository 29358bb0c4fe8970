"""``scalability``: a DSLC policy trained on 2 robots, deployed frozen on 100 and 1000 robots
(the paper's Fig. deploy-100-robots), next to the weights its training started from
(``frozen``); beta = 0.1 .. 1 under the attacker learned alongside DSLC.  Figures: the rbar_i
curves of every robot (:func:`rbar_figure`) and J_p.  The paper's claim (``scalability.csv``
in ``scalability.toml``): the policy stabilizes 100 and 1000 robots under every attack.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from workbench.io import atomic_savefig

from .. import plots
from ..sweep import SweepSpec, beta_label
from . import paper
from .base import (BETAS, DEPLOYED_AND_FROZEN, PAPER_METRICS, Study, StudyResult, curve_groups, figure_folder,
                   jp_figures, stability_findings, sweep_figures, team_name)


def rbar_figure(panels: list, path, title: str = "") -> None:
    """rbar_i(t) = |x_Ni|^2_Qi + |u_s,i|^2_Rs, one panel per beta: thin lines for (up to 100)
    robots, the team mean in black; log y scale with labelled decades on every panel."""
    n = max(1, len(panels))
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.8 * rows + 0.4), squeeze=False, sharex=True)
    for ax, (label, d) in zip(axes.ravel(), panels):
        t = d["t"][: d["rbar"].shape[0]]
        rbar = np.asarray(d["rbar"], float)
        ax.plot(t, rbar, lw=0.4, alpha=0.5)
        ax.plot(t, d["rbar_mean"], "k", lw=1.2, label="team mean")
        positive = rbar[np.isfinite(rbar) & (rbar > 0)]
        if positive.size:
            ax.set_yscale("log")
            top = positive.max()
            ax.set_ylim(max(positive.min(), top * 1e-8) / 2, top * 2)
            plots.log_ticks(ax)
        ax.set_title(label, fontsize=8)
        ax.set_ylabel(r"$\bar r_i = |x_{N_i}|^2_{Q_i} + |u_{s,i}|^2_{R_s}$", fontsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    if panels:
        axes.ravel()[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title + " (thin: robots, black: team mean)", fontsize=9)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def rbar_figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """``rbar_<attack>_M<M>_<label>.png`` per (attack, M, label) of the seed-0 cells."""
    written = []
    fig_dir = figure_folder(folder)
    for attack, m, label, sel, curves in curve_groups(folder, spec):
        path = fig_dir / f"rbar_{attack}_M{team_name(m)}_{label}.png"
        rbar_figure([(f"beta = {beta_label(c.beta)}", curves[c.key]) for c in sel], path,
                    title=f"rbar_i(t), {label}, M = {team_name(m)}, {attack} attack, seed 0")
        written.append(path)
    return written


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The rbar_i and J_p curves, then the sweep's comparison figures."""
    return rbar_figures(folder, spec) + jp_figures(folder, spec) + sweep_figures(folder, spec)


def findings(result: StudyResult) -> list:
    """The paper's claim, per (controller, attack, M): no run diverged."""
    return stability_findings(result.runs(), "the policy trained on 2 robots stabilizes the team, as the paper claims",
                              controllers=("dslc-deployed",)) + \
        stability_findings(result.runs(), "its untrained start stabilizes the team as well", controllers=("frozen",))


STUDY = Study(
    name="scalability",
    help="dslc trained on 2 robots, deployed on 100 and 1000, beside its untrained start",
    summary="policy trained on 2 robots deployed on 100 and 1000, next to its untrained start",
    sweeps={"": SweepSpec(controllers=("dslc-deployed", "frozen"), robots=(100, 1000), betas=BETAS, seeds=1,
                          attacks=("learned",), train_robots=2, config=PAPER_METRICS, curves=True,
                          **DEPLOYED_AND_FROZEN)},
    order=30,
    kind="paper",
    paper=paper.tables_of("scalability"),
    figures=figures,
    findings=findings,
)
