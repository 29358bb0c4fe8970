"""Figures in the manner of the paper's: trajectories with formation snapshots, J_p curves,
rbar_i curves.  Headless (Agg) and written atomically."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from workbench.io import atomic_savefig  # noqa: E402


def trajectory_figure(traj, path, title: str = "", snapshots: int = 5, max_paths: int = 60) -> None:
    """Robot paths, the reference, and formation snapshots at evenly spaced times."""
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    m = traj.robots
    show = np.linspace(0, m - 1, min(m, max_paths)).astype(int)
    ax.plot(traj.q_ref[:, 0], traj.q_ref[:, 1], "k--", lw=1.2, label="reference")
    colours = plt.cm.viridis(np.linspace(0, 1, len(show)))
    for c, i in zip(colours, show):
        ax.plot(traj.q[:, i, 0], traj.q[:, i, 1], color=c, lw=0.9)
    ks = np.linspace(0, len(traj.t) - 1, snapshots).astype(int)
    for k in ks:
        pts = traj.q[k, show, :2]
        ax.scatter(pts[:, 0], pts[:, 1], s=14, color=colours, edgecolor="k", linewidth=0.3, zorder=3)
        ax.scatter(*traj.q_ref[k, :2], marker="*", s=60, color="k", zorder=4)
        ax.annotate(f"t={traj.t[k]:.1f}s", traj.q_ref[k, :2], fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"{m} robots, status {traj.status}")
    ax.legend(loc="best", fontsize=8)
    atomic_savefig(path, fig)
    plt.close(fig)


def curves_figure(curves: dict[str, tuple[np.ndarray, np.ndarray]], path, ylabel: str, title: str = "",
                  logy: bool = False) -> None:
    """Several labelled curves (t, y) on one axis, e.g. J_p(t) per controller."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (t, y) in curves.items():
        ax.plot(t, y, label=label, lw=1.2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    if logy:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    atomic_savefig(path, fig)
    plt.close(fig)


#: Colours of the attacks in the exploitability figure.
ATTACK_COLOURS = {"none": "0.6", "linear": "tab:blue", "dslc-learned": "tab:orange", "best-response": "tab:red"}
#: Colours of the controllers in the attack-authority figure.
CONTROLLER_COLOURS = {"lqr": "tab:gray", "frozen": "tab:green", "dslc": "tab:blue", "drhrl": "tab:purple",
                      "drmpc": "tab:red"}


def _log_ticks(ax) -> None:
    """Log-scale y ticks at 1, 2, 5 per decade, written as plain numbers."""
    ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def _panels(tab, keys=("beta", "robots"), most: int = 2):
    import math

    panels = list(dict.fromkeys(zip(*(tab[k] for k in keys))))
    cols = min(most, len(panels)) or 1
    rows = math.ceil(len(panels) / cols) or 1
    return panels, rows, cols


def exploitability_figure(table_csv, path) -> None:
    """IAE of every defender under each attack: grouped bars (mean, 95 % CI whiskers), log
    scale, one panel per (beta, robots).  Where a seed diverged the mean is inf: the bar shows
    the median, hatched, with ``nd`` (n runs diverged) above it.  A best-response bar drawn
    without fill did less damage than a transferred attack (its training did not converge)."""
    import pandas as pd

    tab = pd.read_csv(table_csv)
    panels, rows, cols = _panels(tab)
    attacks = list(dict.fromkeys(tab.attack))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False)
    width = 0.8 / max(1, len(attacks))
    for ax, (beta, m) in zip(axes.ravel(), panels):
        sel = tab[(tab.beta == beta) & (tab.robots == m)]
        defenders = list(dict.fromkeys(sel.defender))
        seen = []
        for j, attack in enumerate(attacks):
            for i, d in enumerate(defenders):
                line = sel[(sel.defender == d) & (sel.attack == attack)]
                if line.empty:
                    continue
                r = line.iloc[0]
                x = i + (j - (len(attacks) - 1) / 2) * width
                mean, ci, med = float(r.IAE_mean), float(r.IAE_ci95), float(r.IAE_median)
                finite = np.isfinite(mean)
                height = mean if finite else med
                if not np.isfinite(height):
                    ax.annotate(f"{int(r.diverged)}d", (x, 0.97), xycoords=ax.get_xaxis_transform(), ha="center",
                                fontsize=6, color=ATTACK_COLOURS.get(attack, "k"))
                    continue
                weaker = attack == "best-response" and str(r.get("best_response_weaker")) == "True"
                colour = ATTACK_COLOURS.get(attack, "k")
                ax.bar(x, height, width, color="none" if weaker else colour, edgecolor=colour,
                       hatch=None if finite else "///", lw=1.0, label=attack if i == 0 else None)
                seen.append(height)
                if finite and np.isfinite(ci):
                    ax.errorbar(x, mean, yerr=[[min(ci, mean * 0.999)], [ci]], color="k", lw=0.7, capsize=1.5)
                    seen.append(mean + ci)
                if not finite:
                    ax.annotate(f"{int(r.diverged)}d", (x, height), fontsize=6, ha="center", xytext=(0, 2),
                                textcoords="offset points")
        ax.set_xticks(range(len(defenders)))
        ax.set_xticklabels(defenders, fontsize=8)
        ax.set_yscale("log")
        _log_ticks(ax)
        if seen:
            ax.set_ylim(min(seen) / 2, max(seen) * 2)
        ax.set_title(f"beta = {beta:g}, M = {m}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("IAE")
    from matplotlib.patches import Patch

    handles = [Patch(color=ATTACK_COLOURS.get(a, "k"), label=a) for a in attacks]
    handles.append(Patch(facecolor="none", edgecolor=ATTACK_COLOURS["best-response"],
                         label="best-response weaker than a transferred attack"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, bbox_to_anchor=(0.5, -0.05))
    fig.suptitle("exploitability: IAE per defender and attack (mean, 95 % CI)\nhatched: median where seeds diverged "
                 "(nd = n diverged); open best-response bar: weaker than a transferred attack (training failed)",
                 fontsize=8, y=1.02)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def authority_figure(table_csv, breakdown_csv, path, attack: str | None = None) -> None:
    """IAE against the authority ratio (attack bound / defence bound), one line per controller
    (mean and 95 % CI band under ``attack``, default :func:`studies.tables.attacked_name`;
    dotted: the unattacked median), log scale, one
    panel per (beta, robots).  Where seeds diverged: open marker = median, x at the top =
    median inf, nd = n diverged.  A vertical tick marks each controller's breakdown ratio."""
    import pandas as pd

    from .tables import attacked_name

    tab = pd.read_csv(table_csv)
    brk = pd.read_csv(breakdown_csv) if breakdown_csv is not None else None
    attack = attack or attacked_name(tab) or "none"
    panels, rows, cols = _panels(tab)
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
        _log_ticks(ax)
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
