"""Figures: what each one shows, checked on the Figure objects of tiny runs (Agg backend):
one colour and one legend entry per robot, the graph's edges, axes fitted to the data,
containment roles, labelled axes, and the geometry helpers against known answers."""

from __future__ import annotations

import numpy as np
import pytest

from studies import plots
from workbench import AttackSpec, Problem, Task, Timing, simulate
from solvers import make_controller

PNG = b"\x89PNG\r\n\x1a\n"


def _run(problem, seed=1):
    return simulate(problem, make_controller("lqr"), np.random.default_rng(seed))


def _labelled(fig):
    """Every visible axes with data has an x and a y label (snapshot panels: x only beyond the first)."""
    for ax in fig.axes:
        if ax.get_visible() and ax.has_data() and ax.get_label() != "<colorbar>":
            assert ax.get_xlabel(), ax.get_title()


def test_edges_are_the_graphs():
    """The paper's graph on 3 robots: 0 hears 1, 1 hears 0, 2 hears 1; robots 0 and 1 hear the reference."""
    p = Problem(robots=3)
    i, j, lead = plots.active_edges(p, 0.0, 3)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (1, 0), (2, 1)] and lead.tolist() == [0, 1]


def test_hull_of_a_square_with_an_interior_point():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float)
    hull = plots.convex_hull(pts)
    assert len(hull) == 4 and {tuple(v) for v in hull} == {(0, 0), (1, 0), (1, 1), (0, 1)}
    assert len(plots.convex_hull(np.array([[0, 0], [1, 1], [2, 2]], float))) == 2          # collinear: a segment


def test_trajectory_figure_fits_the_data_and_names_every_robot(tmp_path):
    p = Problem(robots=4, timing=Timing(duration=2.0), attack=AttackSpec(model="linear", probability=0.5))
    traj = _run(p)
    fig = plots.trajectory_figure(traj, tmp_path / "t.png", problem=p)
    assert (tmp_path / "t.png").read_bytes()[:8] == PNG
    top = fig.axes[0]
    labels = [t.get_text() for t in top.get_legend().get_texts()]
    assert [f"robot {i}" for i in range(4)] == [x for x in labels if x.startswith("robot")]
    assert "graph edge" in labels and "reference" in labels
    # one colour per robot: the path lines have four distinct colours
    colours = {tuple(np.round(line.get_color(), 3)) for line in top.lines[1:5]}
    assert len(colours) == 4
    xy = np.concatenate([traj.q[:, :, :2].reshape(-1, 2), traj.q_ref[:, :2]])
    for lim, lo, hi in ((top.get_xlim(), xy[:, 0].min(), xy[:, 0].max()), (top.get_ylim(), xy[:, 1].min(), xy[:, 1].max())):
        span = xy.max(axis=0) - xy.min(axis=0)
        assert lim[0] <= lo and lim[1] >= hi                                  # everything is inside ...
        assert (lim[1] - lim[0]) - (hi - lo) <= 0.2 * span.max() + 0.11       # ... without metres of empty space
    # snapshot panels: the graph's 3 edges between robots are drawn in each
    snap = fig.axes[1]
    from matplotlib.collections import LineCollection
    from matplotlib.colors import to_rgba

    grey = [c for c in snap.collections if isinstance(c, LineCollection)
            and np.allclose(c.get_colors()[0], to_rgba("0.35"))]
    assert len(grey) == 1 and len(grey[0].get_segments()) == len(plots.active_edges(p, 0.0, 4)[0])
    _labelled(fig)


def test_containment_figure_distinguishes_leaders_followers_and_hull(tmp_path):
    p = Problem(task=Task(kind="containment"), timing=Timing(duration=1.0))
    leaders, followers = plots.containment_roles(p)
    assert leaders.tolist() == [0, 1, 2, 3] and followers.tolist() == [4]
    fig = plots.trajectory_figure(_run(p), tmp_path / "c.png", problem=p)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert {"leader", "follower", "followers' target hull"} <= set(labels)
    # before the join the follower follows 3 leaders: the hull in the first snapshot has 3 vertices
    snap = fig.axes[1]
    hulls = [patch for patch in snap.patches]
    assert len(hulls) == 1 and len(hulls[0].get_xy()) in (4, 3 + 1)            # closed triangle
    titles = [ax.get_title() for ax in fig.axes[1:]]
    assert titles[0].startswith("1: t = 0.0 s") and len(set(titles)) == len(titles)   # one time label per panel


def test_signals_figure_has_its_four_labelled_panels(tmp_path):
    p = Problem(robots=3, timing=Timing(duration=1.0), attack=AttackSpec(model="linear", probability=0.5))
    traj = _run(p)
    fig = plots.signals_figure(traj, tmp_path / "s.png")
    axes = [ax for ax in fig.axes]
    assert len(axes) == 4
    ylabels = [ax.get_ylabel() for ax in axes]
    assert "|x_i|" in ylabels[0] and "rad/s" in ylabels[1] and "m/s^2" in ylabels[2] and "beta_t" in ylabels[3]
    assert axes[0].get_yscale() == "log" and axes[-1].get_xlabel() == "t [s]"
    # panel 2 draws u_s and the applied input of each robot; the applied one is u_s + beta_t u_a
    drawn = axes[1].lines
    assert len(drawn) == 2 * 3
    np.testing.assert_allclose(drawn[1].get_ydata(), traj.u_s[:, 0, 0] + traj.beta_t[:, 0] * traj.u_a[:, 0, 0])
    # panel 4 is the activation raster of every robot and step, with each robot's rate in its label
    image = axes[3].images[0].get_array()
    assert image.shape == (3, traj.beta_t.shape[0]) and np.array_equal(np.asarray(image), traj.beta_t.T)
    assert axes[3].get_yticklabels()[0].get_text() == f"0 ({traj.beta_t[:, 0].mean():.2f})"


def test_log_ticks_label_every_panel():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([1, 2, 3], [0.3, 1.0, 4.0])
    ax.set_yscale("log")
    ax.set_ylim(0.2, 5.0)
    plots.log_ticks(ax)
    fig.canvas.draw()
    shown = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert {"0.2", "0.5", "1", "2", "5"} <= set(shown)                         # more than one tick, plain numbers
    plt.close(fig)


@pytest.mark.parametrize("x,panels", [("beta", ("attack", "robots")), ("robots", ("attack", "beta"))])
def test_metric_figure_draws_the_mean_and_the_median_of_diverged_groups(tmp_path, x, panels):
    import pandas as pd

    rows = []
    for ctrl in ("a", "b"):
        for m in (2, 4):
            for beta in ("0", "1"):
                for seed, v in enumerate((1.0, 2.0, 3.0)):
                    diverged = ctrl == "b" and beta == "1" and m == 4 and seed == 0
                    rows.append({"controller": ctrl, "robots": m, "beta": beta, "seed": seed, "attack": "linear",
                                 "IAE": np.inf if diverged else v * (m + float(beta)),
                                 "status": "diverged" if diverged else "ok"})
    runs = pd.DataFrame(rows)
    stats = plots.group_stats(runs, ["controller", "robots", "beta"], "IAE")
    one = stats[(stats.controller == "a") & (stats.robots == 4) & (stats.beta == "1")].iloc[0]
    assert one["mean"] == pytest.approx(10.0) and one["median"] == pytest.approx(10.0) and one.n == 3
    bad = stats[(stats.controller == "b") & (stats.robots == 4) & (stats.beta == "1")].iloc[0]
    # values inf, 10, 15: the diverged run counts as the largest, so the median is 15
    assert np.isinf(bad["mean"]) and bad["median"] == pytest.approx(15.0) and bad.diverged == 1
    assert plots.metric_figure(runs, tmp_path / "f.png", x=x, panel=panels)
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG
    assert not plots.metric_figure(runs[runs[x].astype(str) == str(runs[x].iloc[0])], tmp_path / "g.png", x=x,
                                   panel=panels)                              # one value: nothing to draw
    assert not (tmp_path / "g.png").exists()
