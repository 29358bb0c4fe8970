"""Figures in the manner of the paper's: trajectories with formation snapshots, J_p curves,
rbar_i curves.  Headless (Agg) and written atomically."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from workbench.io import atomic_savefig  # noqa: E402
from workbench.robots import get as robot_model  # noqa: E402

from .tables import mean_ci, median  # noqa: E402


#: Robots named in a legend at most; larger teams get a colour bar instead.
LEGEND_ROBOTS = 12
#: Robots drawn in the per-robot signal panels at most (evenly spaced).
SIGNAL_ROBOTS = 12
#: The overview panel of trajectory.png keeps equal axis scales while the data's aspect ratio
#: is within these bounds; outside them a 0.5 m formation would be lost in empty space.
EQUAL_ASPECT = (1 / 3.5, 3.5)
#: Fill and edge of the followers' target hull (a colour no robot palette uses).
HULL_COLOUR, HULL_EDGE = "#f2c14e", "#a67c00"


def robot_colours(m: int) -> np.ndarray:
    """One colour per robot [m, 4]: tab10 / tab20 for small teams, viridis beyond."""
    if m <= 10:
        return plt.cm.tab10(np.arange(m) % 10)
    if m <= 20:
        return plt.cm.tab20(np.arange(m) % 20)
    return plt.cm.viridis(np.linspace(0, 1, m))


def _fit(ax, xy: np.ndarray, margin: float = 0.08, floor: float = 0.05) -> None:
    """Axis limits around the points ``xy`` [N, 2] with a relative margin (at least ``floor`` m)."""
    xy = xy[np.isfinite(xy).all(axis=1)]
    if not len(xy):
        return
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = np.maximum(margin * (hi - lo).max(), floor)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)


def _fit_square(ax, xy: np.ndarray, margin: float = 0.15, floor: float = 0.1) -> None:
    """Equal-scale square limits around the points ``xy`` [N, 2] (a snapshot panel)."""
    xy = xy[np.isfinite(xy).all(axis=1)]
    if not len(xy):
        return
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre, half = (lo + hi) / 2, max((hi - lo).max() / 2 * (1 + 2 * margin), floor)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")


def active_edges(problem, t: float, m: int):
    """Graph edges active at time ``t``: (i [E], j [E]) with j in N_i and w_ij != 0, and the
    robots that receive the reference (c_i != 0)."""
    c = problem.coupling(t)
    live = c.mask & (c.weights != 0)
    i, k = np.nonzero(live)
    return i, c.neighbours[i, k], np.flatnonzero(c.leader_weight != 0)


def containment_roles(problem):
    """(leaders, followers) robot indices of a containment task, else None."""
    if problem is None or problem.task.kind != "containment":
        return None
    m = problem.robots
    followers = np.arange(m - problem.task.followers, m)
    return np.arange(m - problem.task.followers), followers


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``points`` [N, 2] in order (N <= 2: the points)."""
    if len(points) < 3:
        return points
    from scipy.spatial import ConvexHull

    try:
        return points[ConvexHull(points).vertices]
    except Exception:  # collinear leaders: the hull is a segment
        order = np.lexsort(points.T[::-1])
        return points[order[[0, -1]]]


def _snapshot(ax, traj, k: int, problem, colours, roles, size: float = 28, labels: bool = False) -> None:
    """Robots at sample ``k``: the graph's edges between them, the links from the reference to
    the robots that hear it, and for containment the leaders (triangles), the followers
    (circles) and the followers' target hull (shaded: the convex hull of the leaders they
    follow at that time)."""
    pts = traj.q[k, :, :2]                                                      # [M, 2]
    ref = traj.q_ref[k, :2]
    m = pts.shape[0]
    if problem is not None:
        from matplotlib.collections import LineCollection

        i, j, lead = active_edges(problem, float(traj.t[k]), m)
        # one collection per kind of link: a 20000-robot team has ~10^5 edges per panel
        ax.add_collection(LineCollection(np.stack([pts[i], pts[j]], axis=1), colors="0.35", lw=0.8, zorder=2),
                          autolim=False)
        lead = np.asarray(lead, dtype=int)
        ax.add_collection(LineCollection(np.stack([np.broadcast_to(ref, (len(lead), 2)), pts[lead]], axis=1),
                                         colors="0.55", lw=0.7, linestyles=":", zorder=2), autolim=False)
    ax.scatter(*ref, marker="*", s=size * 3, color="k", zorder=5)
    if roles is None:
        ax.scatter(pts[:, 0], pts[:, 1], s=size, color=colours, edgecolor="k", linewidth=0.4, zorder=4)
        return
    leaders, followers = roles
    followed = leaders
    if problem is not None:  # the leaders the followers listen to at this time
        i, j, _ = active_edges(problem, float(traj.t[k]), m)
        followed = np.unique(j[np.isin(i, followers)])
    hull = convex_hull(pts[followed])
    if len(hull) >= 3:
        ax.fill(hull[:, 0], hull[:, 1], color=HULL_COLOUR, alpha=0.3, lw=0, zorder=1)
    ax.plot(*np.vstack([hull, hull[:1]]).T, color=HULL_EDGE, lw=1.0, zorder=1)
    ax.scatter(pts[leaders, 0], pts[leaders, 1], marker="^", s=size * 1.4, color=colours[leaders], edgecolor="k",
               linewidth=0.5, zorder=4)
    ax.scatter(pts[followers, 0], pts[followers, 1], marker="o", s=size, color=colours[followers], edgecolor="k",
               linewidth=1.2, zorder=4)


def trajectory_figure(traj, path, title: str = "", problem=None, snapshots: int = 5, max_paths: int = 60):
    """Robot paths and formation snapshots.

    Top: every robot's path in its own colour (legend up to :data:`LEGEND_ROBOTS` robots, a
    colour bar beyond), the reference (dashed), and the team at ``snapshots`` evenly spaced
    times, numbered 1, 2, ... at the reference (star); equal axis scales unless the paths are
    much longer than wide (then the panel says "not to scale").  Bottom: one panel per
    snapshot, equal scales, fitted to the team at that time: the communication graph's edges
    between robots (solid) and from the reference to the robots that hear it (dotted); for
    containment the leaders (triangles), the followers (circles, thick edge) and the
    followers' target hull (gold: the convex hull of the leaders they follow then).
    ``problem`` (the run's :class:`~workbench.problem.Problem`) supplies the graph and the
    roles; without it only positions are drawn.
    """
    from matplotlib.lines import Line2D

    m = traj.robots
    show = np.unique(np.linspace(0, m - 1, min(m, max_paths)).astype(int))
    colours = robot_colours(m)
    roles = containment_roles(problem)
    n = len(traj.t)
    ks = np.unique(np.linspace(0, n - 1, min(snapshots, n)).astype(int))
    fig = plt.figure(figsize=(max(7.5, 1.9 * len(ks)), 6.4))
    grid = fig.add_gridspec(2, len(ks), height_ratios=(2.2, 1.0), hspace=0.45, wspace=0.35)
    ax = fig.add_subplot(grid[0, :])
    ax.plot(traj.q_ref[:, 0], traj.q_ref[:, 1], "k--", lw=1.2, zorder=3)
    for i in show:
        ax.plot(traj.q[:, i, 0], traj.q[:, i, 1], color=colours[i], lw=1.0)
    for number, k in enumerate(ks, 1):
        _snapshot(ax, traj, k, problem, colours, roles, size=10)
        # numbered at the reference, offset across the reference's heading so that labels of
        # nearby snapshots sit on alternate sides instead of on top of each other
        heading = traj.q_ref[k, 2]
        side = 1 if number % 2 else -1
        off = side * 12 * np.array([-np.sin(heading), np.cos(heading)])
        ax.annotate(str(number), traj.q_ref[k, :2], xytext=off, textcoords="offset points", fontsize=8,
                    ha="center", va="center", bbox=dict(boxstyle="circle,pad=0.15", fc="w", ec="0.5", lw=0.5))
    xy = np.concatenate([traj.q[:, show, :2].reshape(-1, 2), traj.q_ref[:, :2]])
    _fit(ax, xy, margin=0.04)
    span = np.ptp(xy[np.isfinite(xy).all(axis=1)], axis=0) if len(xy) else np.ones(2)
    ratio = span[1] / max(span[0], 1e-9)
    scaled = EQUAL_ASPECT[0] <= ratio <= EQUAL_ASPECT[1]
    if scaled:
        ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]" + ("" if scaled else "  (axes not to scale)"))
    ax.grid(alpha=0.25)
    ax.set_title(title or f"{m} robots, status {traj.status}", fontsize=9)
    handles = [Line2D([], [], color="k", ls="--", label="reference")]
    if m <= LEGEND_ROBOTS:
        handles += [Line2D([], [], color=colours[i], lw=2, label=f"robot {i}") for i in range(m)]
    if roles is not None:
        handles += [Line2D([], [], marker="^", ls="none", mfc="w", mec="k", label="leader"),
                    Line2D([], [], marker="o", ls="none", mfc="w", mec="k", mew=1.2, label="follower"),
                    Line2D([], [], color=HULL_COLOUR, lw=5, alpha=0.6, label="followers' target hull")]
    if problem is not None:
        handles += [Line2D([], [], color="0.35", lw=0.8, label="graph edge"),
                    Line2D([], [], color="0.55", lw=0.7, ls=":", label="hears the reference")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    if m > LEGEND_ROBOTS:
        sm = plt.cm.ScalarMappable(cmap=plt.cm.viridis, norm=plt.Normalize(0, m - 1))
        fig.colorbar(sm, ax=ax, fraction=0.03, pad=0.2).set_label("robot index", fontsize=8)
    for col, k in enumerate(ks):
        sub = fig.add_subplot(grid[1, col])
        _snapshot(sub, traj, k, problem, colours, roles)
        _fit_square(sub, np.vstack([traj.q[k, :, :2], traj.q_ref[k, :2]]))
        sub.set_title(f"{col + 1}: t = {traj.t[k]:.1f} s", fontsize=8)
        sub.tick_params(labelsize=6)
        sub.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        sub.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        sub.set_xlabel("p_x [m]", fontsize=7)
        if col == 0:
            sub.set_ylabel("p_y [m]", fontsize=7)
    atomic_savefig(path, fig)
    plt.close(fig)
    return fig


def _shown_robots(m: int, most: int = SIGNAL_ROBOTS) -> np.ndarray:
    return np.unique(np.linspace(0, m - 1, min(m, most)).astype(int))


def signals_figure(traj, path, title: str = "", robot=None, detection=None):
    """Signals over time, one colour per robot (as in :func:`trajectory_figure`):

    1. the error norm |x_i(t)| of each robot (log scale; its entries mix the pose units);
    2. one panel per input channel of the robot model ``robot`` (default: the dynamic unicycle:
       yaw rate [rad/s] and acceleration [m/s^2]): the defence input u_s (solid) and the
       applied input u = u_s + beta_t u_a (thin, dotted), held over each control interval;
    3. with a residual detector (``detection``, a :class:`workbench.detectors.Detection`; default
       ``traj.detection``), its statistic g_i of each robot at the time its alarm would be raised
       (t_{k+1} for step k) and the threshold h (dashed; symmetric-log scale, linear below h);
    4. the attack activations beta_t of every robot (dark: attack applied at that step), with
       each robot's activation rate.

    At most :data:`SIGNAL_ROBOTS` robots (evenly spaced) are drawn in panels 1-3; panel 4
    shows every robot.
    """
    if detection is None:
        detection = getattr(traj, "detection", None)
    if robot is None:
        robot = robot_model()
    m = traj.robots
    show = _shown_robots(m)
    colours = robot_colours(m)
    n = traj.u_s.shape[0]
    t_in = traj.t[:n]
    nu = traj.u_s.shape[2]
    det = 1 if detection is not None else 0
    fig, axes = plt.subplots(2 + nu + det, 1, figsize=(7.6, 4.6 + 1.8 * (nu + det)), sharex=True,
                             gridspec_kw={"height_ratios": (1.3, *([1.0] * (nu + det)),
                                                            0.45 + 0.6 * min(m, 20) / 20)})
    err = np.sqrt((traj.x ** 2).sum(axis=2))                                    # [n + 1, M]
    ax = axes[0]
    for i in show:
        ax.plot(traj.t, err[:, i], color=colours[i], lw=1.0, label=f"robot {i}")
    positive = err[:, show][np.isfinite(err[:, show]) & (err[:, show] > 0)]
    if positive.size:
        ax.set_yscale("log")
        ax.set_ylim(max(positive.min(), positive.max() * 1e-6) / 1.5, positive.max() * 1.5)
        log_ticks(ax)
    ax.set_ylabel(f"|x_i|  [{', '.join(dict.fromkeys(robot.pose_units))}]", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    applied = traj.applied_input
    channels = [(axes[1 + ch], ch, f"{robot.input_names[ch].replace('_', ' ')} channel u_{ch + 1} "
                                   f"[{robot.input_units[ch]}]") for ch in range(nu)]
    for ax, ch, name in channels:
        for i in show:
            ax.plot(t_in, traj.u_s[:, i, ch], color=colours[i], lw=1.0, drawstyle="steps-post")
            ax.plot(t_in, applied[:, i, ch], color=colours[i], lw=0.7, ls=":", drawstyle="steps-post")
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    axes[1].legend(handles=[Line2D([], [], color="0.2", lw=1.0, label="u_s (defence)"),
                            Line2D([], [], color="0.2", lw=0.7, ls=":", label="u = u_s + beta_t u_a (applied)")],
                   fontsize=7, loc="upper right")
    if det:
        _detector_panel(axes[1 + nu], traj, detection, show, colours)
    ax = axes[-1]
    if n:
        dt = np.diff(traj.t[: n + 1]).mean() if n else 1.0
        ax.imshow(traj.beta_t.T, aspect="auto", interpolation="nearest", cmap="Greys", vmin=0, vmax=1,
                  extent=(t_in[0], t_in[-1] + dt, m - 0.5, -0.5))
    ticks = _shown_robots(m, 8)
    ax.set_yticks(ticks)
    rate = traj.beta_t.mean(axis=0) if n else np.zeros(m)
    ax.set_yticklabels([f"{i} ({rate[i]:.2f})" for i in ticks], fontsize=6)
    ax.set_ylabel("beta_t per robot\n(activation rate)", fontsize=8)
    ax.set_xlabel("t [s]")
    if m <= LEGEND_ROBOTS:
        axes[0].legend(fontsize=6, ncol=min(6, len(show)), loc="upper right")
    shown = "" if len(show) == m else f" ({len(show)} of {m} robots in the signal panels)"
    fig.suptitle((title or f"{m} robots") + shown, fontsize=9)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)
    return fig


def _detector_panel(ax, traj, detection, show, colours) -> None:
    """The detector statistic g_i per shown robot against the alarm time t_{k+1}, the threshold,
    and the detection's kind and calibration in the legend."""
    g = detection.statistic                                                     # [n, M]
    k = g.shape[0]
    t_alarm = traj.t[1:k + 1]
    for i in show:
        ax.plot(t_alarm, g[:, i], color=colours[i], lw=0.9)
    h = detection.threshold
    cal = detection.calibration or {}
    how = (f"calibrated: alpha = {cal.get('false_alarm', float('nan')):g}, achieved "
           f"{cal.get('achieved_rate', float('nan')):.3g} on {cal.get('runs', 0)} runs"
           if cal.get("source") == "calibrated" else "given")
    ax.axhline(h, color="k", ls="--", lw=1.0, label=f"threshold h = {h:.3g} ({how})")
    ax.set_yscale("symlog", linthresh=max(h, 1e-12))
    shown = g[:, show]
    top = np.nanmax(shown[np.isfinite(shown)]) if np.isfinite(shown).any() else h
    ax.set_ylim(0, max(top * 1.5, 2 * h))
    ax.set_ylabel(f"{detection.kind} statistic g_i\n(alarm when g_i > h)", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")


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
        log_ticks(ax)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def log_ticks(ax, subs=None) -> None:
    """Log-scale y ticks written as plain numbers: at 1, 2, 5 per decade when the axis spans
    at most three decades, else at every decade (``subs`` overrides), minor ticks unlabelled."""
    if subs is None:
        lo, hi = ax.get_ylim()
        subs = (1.0, 2.0, 5.0) if lo > 0 and np.log10(hi / lo) <= 3 else (1.0,)
    ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=subs))
    ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def panel_grid(tab, keys=("beta", "robots"), most: int = 2):
    """The panels of a table figure: (the distinct ``keys`` tuples of ``tab`` in first-seen
    order, rows, columns) with at most ``most`` columns."""
    panels = list(dict.fromkeys(zip(*(tab[k] for k in keys))))
    cols = min(most, len(panels)) or 1
    rows = math.ceil(len(panels) / cols) or 1
    return panels, rows, cols


# ---------------------------------------------------------------------------- comparisons
#: Axis labels (with units) of the runs.csv metrics.
METRIC_LABELS = {"IAE": "IAE [|x| s]", "ITAE": "ITAE [|x| s^2]", "Jc": "J_c [(|x|^2 + 0.5 |u|^2) s]",
                 "completion_time": "completion time [s]", "compute_ms_median": "compute time per call [ms]"}
#: Panels of one comparison figure at most (the panel values are thinned to first, middle, last).
MOST_PANELS = 6


def group_stats(runs, keys, metric: str):
    """Mean, 95 % CI half-width, median, n and diverged count of ``metric`` per ``keys`` group
    of a runs.csv frame (``error`` runs left out; :func:`studies.tables.mean_ci`)."""
    import pandas as pd

    ok = runs[runs["status"] != "error"]
    out = []
    for key, sel in ok.groupby(list(keys), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        values = sel[metric].to_numpy(float)
        mean, ci, n = mean_ci(values)
        out.append({**dict(zip(keys, key)), "mean": mean, "ci95": ci, "median": median(values), "n": n,
                    "diverged": int((sel["status"] == "diverged").sum())})
    return pd.DataFrame(out, columns=[*keys, "mean", "ci95", "median", "n", "diverged"])


def _thin(values: list, most: int) -> list:
    if len(values) <= most:
        return list(values)
    idx = np.unique(np.linspace(0, len(values) - 1, most).round().astype(int))
    return [values[i] for i in idx]


def _line_with_band(ax, x, mean, ci, med, diverged, colour, style, label) -> None:
    """Mean with its 95 % CI band; where a run diverged (mean inf) the median as an open marker
    with ``nd`` (n diverged), or an x at the top of the panel when the median is inf too."""
    ls, mk = style
    order = np.argsort(x)
    x, mean, ci, med, diverged = x[order], mean[order], ci[order], med[order], diverged[order]
    finite = np.isfinite(mean)
    ax.plot(x[finite], mean[finite], ls=ls, marker=mk, ms=3.5, lw=1.2, color=colour, label=label)
    band = finite & np.isfinite(ci)
    if band.any():
        lo = mean[band] - ci[band]
        floor = np.nanmin(mean[finite]) / 10 if ax.get_yscale() == "log" else -np.inf
        ax.fill_between(x[band], np.maximum(lo, floor), mean[band] + ci[band], color=colour, alpha=0.13, lw=0)
    for xi, mi, d in zip(x[~finite], med[~finite], diverged[~finite]):
        if np.isfinite(mi):
            ax.plot(xi, mi, marker=mk, ms=7, mfc="none", ls="none", color=colour)
            ax.annotate(f"{d}d", (xi, mi), fontsize=6, color=colour, xytext=(3, 3), textcoords="offset points")
        else:
            ax.plot(xi, 0.95, marker="x", ms=6, color=colour, transform=ax.get_xaxis_transform(), clip_on=False)
            ax.annotate(f"{d}d", (xi, 0.95), xycoords=ax.get_xaxis_transform(), fontsize=6, color=colour,
                        xytext=(3, -9), textcoords="offset points")


_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"), ((0, (3, 1, 1, 1)), "v"), ((0, (1, 1)), "P"))


def metric_figure(runs, path, metric: str = "IAE", x: str = "beta", panel: tuple = ("attack", "robots"),
                  title: str = "") -> bool:
    """``metric`` against ``x`` (``beta`` or ``robots``), one line per controller (mean over
    seeds and its 95 % Student-t band), one panel per ``panel`` values (at most
    :data:`MOST_PANELS`, thinned evenly).  Log y scale when every value is positive.  Where a
    seed diverged the mean is inf: the median is drawn as an open marker with ``nd`` (n runs
    diverged), an x at the top when the median is inf as well.  Returns False (nothing
    written) when ``x`` has fewer than two numeric values."""
    runs = runs.copy()
    runs[x] = [float(v) if _numeric(v) else math.nan for v in runs[x]]
    runs = runs[np.isfinite(runs[x].to_numpy(float))]
    if runs[x].nunique() < 2:
        return False
    stats = group_stats(runs, [*panel, "controller", x], metric)
    keys = list(dict.fromkeys(zip(*(stats[k] for k in panel))))
    if len(panel) == 2:  # thin the second panel key, keep every value of the first
        firsts = list(dict.fromkeys(k[0] for k in keys))
        seconds = _thin(list(dict.fromkeys(k[1] for k in keys)), max(1, MOST_PANELS // max(1, len(firsts))))
        keys = [k for k in keys if k[1] in seconds]
    keys = keys[:MOST_PANELS]
    cols = min(3, len(keys))
    rows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.9 * cols, 3.1 * rows + 0.6), squeeze=False, sharex=True)
    controllers = list(dict.fromkeys(stats.controller))
    colours = {c: plt.cm.tab10(i % 10) for i, c in enumerate(controllers)}
    values = np.concatenate([stats["mean"].to_numpy(float), stats["median"].to_numpy(float)])
    values = values[np.isfinite(values)]
    logy = values.size and (values > 0).all() and values.max() / values.min() > 3
    for ax, key in zip(axes.ravel(), keys):
        sel = stats[np.logical_and.reduce([stats[k] == v for k, v in zip(panel, key)])]
        if logy:
            ax.set_yscale("log")
        for i, ctrl in enumerate(controllers):
            line = sel[sel.controller == ctrl]
            if line.empty:
                continue
            _line_with_band(ax, line[x].to_numpy(float), line["mean"].to_numpy(float), line.ci95.to_numpy(float),
                            line["median"].to_numpy(float), line.diverged.to_numpy(int), colours[ctrl],
                            _STYLES[i % len(_STYLES)], ctrl)
        seen = np.concatenate([sel["mean"].to_numpy(float), sel["median"].to_numpy(float)])
        seen = seen[np.isfinite(seen)]
        if logy and seen.size:
            ax.set_ylim(seen.min() / 2, seen.max() * 2)
            log_ticks(ax)
        ax.set_title(", ".join(_panel_text(k, v) for k, v in zip(panel, key)), fontsize=9)
        ax.grid(alpha=0.3, which="major")
        if x == "robots":
            xs = np.unique(sel[x].to_numpy(float))
            if xs.size and xs.max() / max(xs.min(), 1) > 8:
                ax.set_xscale("log")
            ax.set_xticks(xs)
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    for ax in axes.ravel()[len(keys):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("beta (attack probability)" if x == "beta" else "robots M")
    for ax in axes.ravel()[:len(keys)]:
        ax.set_ylabel(METRIC_LABELS.get(metric, metric))
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    for ax in axes.ravel()[1:len(keys)]:  # controllers missing from the first panel
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.suptitle(title or f"{metric} against {'beta' if x == 'beta' else 'team size'}: mean over seeds, "
                 "95 % CI band; open marker: median where seeds diverged (nd = n diverged)", fontsize=9)
    fig.tight_layout(rect=(0, 0.07 if rows == 1 else 0.04, 1, 1))
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=min(6, len(labels)), fontsize=8, frameon=False)
    atomic_savefig(path, fig)
    plt.close(fig)
    return True


def _numeric(v) -> bool:
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return True


def _panel_text(key: str, value) -> str:
    if key == "beta":
        return f"beta = {float(value):g}" if _numeric(value) else f"beta = {value}"
    return {"attack": f"{value} attack", "robots": f"M = {value}",
            "attack_bound": f"attack bound {value}"}.get(key, f"{key} = {value}")


def jp_comparison_figure(panels: list, path, title: str = ""):
    """J_p(t) of several controllers on one axes per panel: ``panels`` is a list of (panel
    title, {controller: (t [s], J_p)}).  Linear scale, or log when J_p spans more than two
    decades."""
    panels = panels[:MOST_PANELS]
    cols = min(3, len(panels)) or 1
    rows = math.ceil(len(panels) / cols) or 1
    fig, axes = plt.subplots(rows, cols, figsize=(3.9 * cols, 3.0 * rows + 0.5), squeeze=False)
    controllers = list(dict.fromkeys(c for _, lines in panels for c in lines))
    colours = {c: plt.cm.tab10(i % 10) for i, c in enumerate(controllers)}
    for ax, (name, lines) in zip(axes.ravel(), panels):
        ends = []
        for i, (ctrl, (t, jp)) in enumerate(lines.items()):
            ls = _STYLES[controllers.index(ctrl) % len(_STYLES)][0]
            ax.plot(t, jp, color=colours[ctrl], ls=ls, lw=1.3, label=ctrl)
            if len(jp) and np.isfinite(jp[-1]):
                ends.append(jp[-1])
        positive = [e for e in ends if e > 0]
        if len(positive) >= 2 and max(positive) / min(positive) > 100:
            ax.set_yscale("symlog", linthresh=min(positive) / 10)
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    for ax in axes.ravel()[:len(panels)]:
        ax.set_ylabel(r"$J_p(t) = \int_0^t r\,d\tau$")
    fig.suptitle(title or "cost to go J_p(t), seed 0", fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    handles = [plt.Line2D([], [], color=colours[c], ls=_STYLES[i % len(_STYLES)][0], lw=1.3, label=c)
               for i, c in enumerate(controllers)]
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)), fontsize=8, frameon=False)
    atomic_savefig(path, fig)
    plt.close(fig)
    return fig
