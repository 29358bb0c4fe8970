"""``learning-ablation``: what learning adds.

dslc, drhrl and their untrained starts (``frozen-<init>``, and ``frozen-drhrl-certificate``,
DRHRL's own certificate start) from the certificate, nominal and random inits; the costate
learners and their frozen starts from the certificate and random (U[-0.5, 0.5)) inits; and
``lqr``, the beta = 0 local LQR the nominal start copies.  beta = 0, 0.5, 1; M = 2, 4, 8, 12;
linear and learned attacks; 5 seeds (``--quick``: M = 2, the three betas, one seed, 10 s).

The two certificate starts differ: DRHRL's is the beta = 0 certificate's graph-structured gain
K_s; DSLC's comes from the run's beta, and where the mean-square certificate does not exist
for that beta (with the ``paper`` cost preset: every beta > 0) the penalty falls back to the
beta = 0 certificate's P and DSLC's actor is the best response -R_s^-1 B_i' P_i to that P on
its own block, not K_s.  The two actors therefore coincide at beta = 0 only.

Writes ``table_learning_ablation.csv`` (:func:`studies.tables.ablation_table`) and
``figures/learning_ablation_iae.png`` (:func:`ablation_figure`).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from workbench.io import atomic_savefig, atomic_write_text

from .. import plots, tables
from ..sweep import SweepSpec
from .base import (PAPER_METRICS, Study, StudyResult, costate_labels, frame_text, paired_findings,
                   split_findings, stability_findings, table_figures)


def ablation_labels(inits=("certificate", "nominal", "random"), costate_inits=("certificate", "random")) -> dict:
    """label -> (back-end, options, (controller, init)) of the learning-ablation grid.

    dslc, drhrl and frozen for every init, the costate rows of
    :func:`~studies.catalogue.base.costate_labels` for ``costate_inits``, and the ``lqr``
    reference; ``frozen`` is DSLC's initial policy.  DRHRL's certificate start is not DSLC's
    (module docstring), so its own frozen start is the extra row ``frozen-drhrl`` /
    certificate (for nominal and random the two starts are the same policy: the same LQR, the
    same draws).
    """
    out = {}
    for init in inits:
        for ctrl in ("dslc", "drhrl", "frozen"):
            out[f"{ctrl}-{init}"] = (ctrl, {"init": init}, (ctrl, init))
        if init == "certificate":
            out["frozen-drhrl-certificate"] = ("frozen", {"init": init, "attacker": False}, ("frozen-drhrl", init))
    out.update(costate_labels(costate_inits))
    out["lqr"] = ("lqr", {}, ("lqr", ""))
    return out


ABLATION = ablation_labels()
TABLE = "table_learning_ablation.csv"
FIGURE = "learning_ablation_iae.png"
#: Line colour per init and line style per controller of the figure.
INIT_COLOURS = {"certificate": "tab:blue", "nominal": "tab:orange", "random": "tab:green", "zeros": "tab:red"}
CTRL_STYLES = {"dslc": ("-", "o"), "drhrl": ("--", "s"), "frozen": (":", "^"), "frozen-drhrl": ((0, (1, 3)), "v"),
               "lqr": ("-", "x")}
#: Colours of the costate rows (darker shades of the init's colour).
COSTATE_COLOURS = {"certificate": "navy", "nominal": "saddlebrown", "random": "darkgreen", "zeros": "darkred"}


def start_of(label: str) -> str:
    """The frozen row that is ``label``'s untrained start (``dslc-nominal`` -> ``frozen-nominal``,
    ``drhrl-certificate`` -> ``frozen-drhrl-certificate``, ``dslc-costate-random`` ->
    ``frozen-costate-random``)."""
    ctrl, rest = label.split("-", 1)
    return f"frozen-drhrl-{rest}" if ctrl == "drhrl" and rest.endswith("certificate") else f"frozen-{rest}"


#: The learners of the grid, each paired with its start in the findings.
LEARNERS = tuple(label for label, (backend, _, _) in ABLATION.items() if backend in ("dslc", "drhrl"))


def write_table(folder: Path, spec: SweepSpec) -> list[Path]:
    """``table_learning_ablation.csv`` from the folder's runs.csv (labels resolved through the
    study's back-ends and options)."""
    runs = pd.read_csv(folder / "runs.csv", keep_default_na=False, na_values=[""])
    rows = runs.to_dict("records")
    labels = {}
    for label in spec.controllers:
        known = ABLATION.get(label)
        if known is not None and spec.backend(label) == known[0]:
            labels[label] = known[2]
        elif "init" in spec.options.get(label, {}):
            labels[label] = (spec.backend(label), spec.options[label]["init"])
    for r in rows:
        r["init"] = "" if not isinstance(r.get("init"), str) else r["init"]
    path = folder / TABLE
    atomic_write_text(path, tables.to_csv_text(tables.ablation_table(rows, labels)))
    return [path]


def ablation_figure(table_csv, path) -> None:
    """IAE (mean and 95 % CI band) against beta, one line per (controller, init), one panel per
    (attack, robots).  Where a seed diverged the mean is inf: the median is drawn instead as an
    open marker, with the diverged count."""
    tab = pd.read_csv(table_csv)
    for col in ("init", "critic"):   # controllers without an init or a critic (lqr, drmpc)
        if col not in tab:
            tab[col] = ""
        vals = tab[col].astype(object)
        tab[col] = vals.where(vals.notna(), "")
    panels = list(dict.fromkeys(zip(tab.attack, tab.robots)))
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.9 * rows + 1.0), squeeze=False, sharex=True)
    for ax, (attack, m) in zip(axes.ravel(), panels):
        _panel(ax, tab[(tab.attack == attack) & (tab.robots == m)])
        ax.set_title(f"{attack} attack, M={m}", fontsize=9)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("beta (attack probability)")
    for ax in axes.ravel()[:len(panels)]:
        ax.set_ylabel("IAE [|x| s]")
        plots.log_ticks(ax)
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    legend_rows = math.ceil(len(labels) / 5) if labels else 0
    fig.suptitle("learning ablation: IAE (mean, 95 % CI band; where seeds diverged: open marker = median, "
                 "x at the top = median inf; nd = n seeds diverged)", fontsize=9)
    # the legend gets its own strip below the panels, so that it never covers the x labels
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, min(0.5, (0.25 + 0.2 * legend_rows) / height), 1, 1))
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=7, frameon=False)
    atomic_savefig(path, fig)
    plt.close(fig)


def _panel(ax, sel: pd.DataFrame) -> None:
    """One (attack, robots) panel of :func:`ablation_figure`."""
    seen = np.concatenate([sel.IAE_mean.to_numpy(float), sel.IAE_median.to_numpy(float)])
    seen = seen[np.isfinite(seen) & (seen > 0)]
    for (ctrl, init, crit), line in sel.groupby(["controller", "init", "critic"], sort=False):
        line = line.sort_values("beta")
        ls, mk = CTRL_STYLES.get(ctrl, ("-.", "d"))
        costate = crit == "costate"
        colour = (COSTATE_COLOURS if costate else INIT_COLOURS).get(init, "k")
        b, mean, ci = line.beta.to_numpy(), line.IAE_mean.to_numpy(float), line.IAE_ci95.to_numpy(float)
        finite = np.isfinite(mean)
        name = f"{ctrl} costate" if costate else ctrl
        ax.plot(b[finite], mean[finite], ls=ls, marker="D" if costate else mk, ms=3, color=colour,
                lw=1.6 if costate else 1.1, label=f"{name}, {init}" if init else name)
        band = finite & np.isfinite(ci)
        if band.any():
            ax.fill_between(b[band], np.maximum(mean[band] - ci[band], 1e-9), mean[band] + ci[band],
                            color=colour, alpha=0.12, lw=0)
        bad = ~finite
        if bad.any():
            med = line.IAE_median.to_numpy(float)[bad]
            shown = np.isfinite(med)
            ax.plot(b[bad][shown], med[shown], ls="none", marker=mk, ms=6, mfc="none", color=colour)
            for bi, mi, d in zip(b[bad], med, line.diverged.to_numpy()[bad]):
                # a median that is inf (most seeds diverged) is marked at the top of the panel
                at, coords = ((bi, mi), "data") if np.isfinite(mi) else ((bi, 0.96), ax.get_xaxis_transform())
                if not np.isfinite(mi):
                    ax.plot(*at, marker="x", ms=6, color=colour, transform=coords, clip_on=False)
                ax.annotate(f"{d}d", at, xycoords=coords, fontsize=6, color=colour, xytext=(2, 2),
                            textcoords="offset points")
    ax.set_yscale("log")
    if seen.size:  # the means decide the scale; a wide band (few seeds) is cut by the panel
        ax.set_ylim(seen.min() / 3, seen.max() * 3)
    ax.grid(alpha=0.3)


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The IAE-against-beta figure of the table (when written), then the sweep's comparison figures."""
    return table_figures(folder, spec, TABLE, FIGURE, ablation_figure)


def summary_text(folder: Path) -> str:
    """The table's IAE statistics and actor drift, for the terminal."""
    frame = pd.read_csv(folder / TABLE)
    return frame_text(frame[["controller", "init", "critic", "attack", "beta", "robots", "IAE_mean", "IAE_ci95",
                             "IAE_median", "drift_actor_mean", "n", "diverged"]])


def findings(result: StudyResult) -> list:
    """Per (attack, M, beta), each as the paired IAE difference over the seeds lying below 0:

    * every learner improves on its untrained start (:func:`start_of`);
    * DSLC has a lower IAE than DRHRL from the same init and critic (the paper's claim that
      the attacker-actor-critic yields the more robust policy);
    * every learner beats the LQR reference;

    and, per (controller, attack, M), the costate learners from the authors' random start keep
    the team stable (no run diverged), while the value learners from their random start
    diverge in most runs (:func:`random_start_findings`).
    """
    runs = result.runs()
    out = []
    for label in LEARNERS:
        out += paired_findings(runs, f"learning improves on its start ({label})", label, start_of(label))
    for label in LEARNERS:
        if label.startswith("dslc-"):
            other = "drhrl-" + label[len("dslc-"):]
            out += paired_findings(runs, f"DSLC is more robust than DRHRL ({label[len('dslc-'):]})", label, other)
    for label in LEARNERS:
        out += paired_findings(runs, f"{label} beats the LQR reference", label, "lqr")
    return out + stability_findings(runs, "the costate learner from the authors' random start keeps the team stable",
                                    controllers=("dslc-costate-random", "drhrl-costate-random")) + \
        random_start_findings(runs)


#: The value learners from a random start (the paper's text's critic).
VALUE_RANDOM = ("dslc-random", "drhrl-random")
#: "Most runs diverge": at least this fraction of a cell's runs.
MOST = 0.5


def random_start_findings(runs: pd.DataFrame) -> list:
    """The value learner cannot learn from a random start: per (controller, attack, M) of
    :data:`VALUE_RANDOM`, at least :data:`MOST` of the runs (over beta and seeds) diverge;
    the evidence also gives the count over every such run."""
    ok = runs[(runs["status"] != "error") & runs["controller"].isin(VALUE_RANDOM)]
    if ok.empty:
        return []
    cells = []
    for (ctrl, attack, m), sel in ok.groupby(["controller", "attack", "robots"], sort=False):
        bad = int((sel["status"] == "diverged").sum())
        cells.append((f"{ctrl}, {attack}, M = {m}", bad >= MOST * len(sel), f"{bad} of {len(sel)} runs diverged"))
    total = int((ok["status"] == "diverged").sum())
    return split_findings(f"the value learner cannot learn from a random start: most runs diverge (at least "
                          f"{MOST:g} of a cell's; {total} of {len(ok)} value-learner runs from random diverged)", cells)


STUDY = Study(
    name="learning-ablation",
    help="what learning adds: dslc, drhrl, frozen x inits x critics and lqr, M 2-12",
    summary="what learning adds: dslc, drhrl and frozen from each init, 2-12 robots",
    sweeps={"": SweepSpec(controllers=tuple(ABLATION), robots=(2, 4, 8, 12), betas=(0.0, 0.5, 1.0), seeds=5,
                          attacks=("linear", "learned"), config=PAPER_METRICS,
                          backends={k: v[0] for k, v in ABLATION.items()},
                          options={k: v[1] for k, v in ABLATION.items() if v[1]})},
    order=90,
    kind="workbench",
    quick={"robots": (2,), "betas": (0.0, 0.5, 1.0)},
    tables=write_table,
    figures=figures,
    summary_text=summary_text,
    findings=findings,
)
