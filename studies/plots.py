"""Figures in the manner of the paper's: trajectories with formation snapshots, J_p curves,
rbar_i curves.  Headless (Agg) and written atomically."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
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
