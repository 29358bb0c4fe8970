"""``workbench plot DIR``: the comparison figures of any run, sweep or study folder, drawn from
the files already there (nothing is simulated).

* a **run** folder (``trajectory.csv`` and ``manifest.json``, from ``workbench run``):
  ``trajectory.png`` and ``signals.png`` again (:func:`studies.plots.trajectory_figure`,
  :func:`studies.plots.signals_figure`);
* a **sweep** folder (``runs.csv``; every folder a named study writes is one): in
  ``DIR/figures/`` the metric against beta per controller with 95 % CI bands
  (``<metric>_vs_beta.png``, one panel per attack and team size), the metric against team size
  (``<metric>_vs_robots.png``, one panel per attack and beta), and the J_p curves of every
  controller on one axes per (attack, M, beta) (``jp_compare.png``, seed 0, from ``curves/``
  or ``trajectories/``), and next to every ``table_*.csv`` its ``.md`` and ``.tex``
  (:func:`studies.tables.write_companions`);
* a **study** folder (``study.json``): every sweep folder in it.

A figure whose axis has a single value (one beta, one team size) is not drawn.
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from workbench.errors import ConfigError

#: Metrics drawn by default.
METRICS = ("IAE", "Jc")
#: Metrics ``--metric`` may name (columns of runs.csv).
ALLOWED_METRICS = ("IAE", "ITAE", "Jc", "completion_time", "compute_ms_median")


def _read_record(path: Path, what: str) -> dict:
    """A folder's JSON record (strict), or a ConfigError naming DIR."""
    from workbench.io import read_json

    try:
        record = read_json(path)
    except (OSError, ValueError, RecursionError) as exc:
        raise ConfigError("DIR", f"{path} is not a readable {what} ({type(exc).__name__})") from None
    if not isinstance(record, dict):
        raise ConfigError("DIR", f"{path} is not a {what} (a JSON object)")
    return record


def trajectory_from_csv(path):
    """A :class:`~workbench.trajectory.Trajectory` rebuilt from a ``trajectory.csv`` (the run
    layout; ``x_n`` and the compute times are not in the file and come back empty / zero)."""
    import pandas as pd

    from workbench.trajectory import Trajectory

    frame = pd.read_csv(path)
    t = np.unique(frame.t.to_numpy(float))
    m = int(frame.robot.max()) + 1
    k = len(t)
    if len(frame) != k * m:
        raise ConfigError(str(path), f"expected {k} x {m} rows (t x robot), got {len(frame)}")
    frame = frame.sort_values(["t", "robot"], kind="stable")

    def block(cols):
        return frame[list(cols)].to_numpy(float).reshape(k, m, len(cols))

    def numbered(prefix):  # x1..x{NX}, us1..us{NU}, ua1..ua{NU}: the model's own dimensions
        return [c for c in frame.columns if c.startswith(prefix) and c[len(prefix):].isdigit()]

    cols = list(frame.columns)
    try:
        pose = cols[cols.index("robot") + 1: cols.index("x1")]
        us, ua = numbered("us"), numbered("ua")
        q, x = block(pose), block(numbered("x"))
        inputs = block((*us, *ua, "beta_t", "r"))
    except (KeyError, ValueError):
        raise ConfigError(str(path), "is not a run's trajectory.csv (columns t, robot, pose, x1.., us1.., ua1.., "
                                     "beta_t, r)") from None
    nu = len(us)
    n = int(np.isfinite(inputs[:, 0, 0]).sum())
    return Trajectory(t=t, q=q, x=x, x_n=np.zeros((k, m, 0)), q_ref=np.full((k, len(pose)), np.nan),
                      u_s=inputs[:n, :, :nu], u_a=inputs[:n, :, nu:2 * nu], beta_t=inputs[:n, :, 2 * nu],
                      r=inputs[:n, :, 2 * nu + 1], compute_s=np.zeros(n))


def plot_run(folder: Path) -> list[Path]:
    """trajectory.png and signals.png of a run folder, from its trajectory.csv and manifest.json."""
    from workbench import config as wb_config

    from . import plots
    from .sweep import beta_label

    manifest = _read_record(folder / "manifest.json", "run manifest")
    if not isinstance(manifest.get("config"), dict):
        raise ConfigError("DIR", f"{folder / 'manifest.json'} has no config table (not a run manifest)")
    cfg = wb_config.from_dict(manifest["config"])
    traj = trajectory_from_csv(folder / "trajectory.csv")
    p = cfg.problem
    traj.q_ref = np.stack([p.reference.sample(float(t)).q for t in traj.t])
    traj.status = manifest.get("status", "ok")
    title = (f"{manifest.get('controller', '?')}, {p.task.kind}, M = {p.robots}, "
             f"beta = {beta_label(p.attack.probability)}, {p.attack.model} attack")
    out = [folder / "trajectory.png", folder / "signals.png"]
    plots.trajectory_figure(traj, out[0], title=title, problem=p)
    plots.signals_figure(traj, out[1], title=title, robot=p.robot)
    return out


def _cells(folder: Path) -> list[dict]:
    from .sweep.store import read_json  # cell records keep a diverged run's inf

    records = (read_json(path) for path in sorted((folder / "cells").glob("*.json")))
    return [r for r in records if isinstance(r, dict) and "key" in r]


def jp_panels(folder: Path, seed: int = 0) -> list:
    """[(panel title, {controller: (t, J_p)})] per (attack, M, beta) of a sweep folder's seed-0
    cells, from ``curves/<key>.npz`` or else ``trajectories/<key>.csv``."""
    from workbench.metrics import cost_to_go

    cells = sorted(_cells(folder), key=lambda c: c.get("index", 0))  # the sweep's canonical order
    several = len({str(c.get("attack_bound")) for c in cells}) > 1
    panels: dict = {}
    for cell in cells:
        if cell.get("seed") != seed or cell.get("status") == "error":
            continue
        key = cell["key"]
        curve, csv = folder / "curves" / f"{key}.npz", folder / "trajectories" / f"{key}.csv"
        if curve.exists():
            with np.load(curve, allow_pickle=False) as z:
                t, jp = z["t"], z["Jp"]
        elif csv.exists():
            traj = trajectory_from_csv(csv)
            t, jp = traj.t, cost_to_go(traj)
        else:
            continue
        bound = f", attack bound {cell['attack_bound']}" if several else ""
        name = f"{cell['attack']} attack, M = {cell['robots']}, beta = {cell['beta']}{bound}"
        panels.setdefault(name, {})[cell["controller"]] = (t, jp)
    return [(name, lines) for name, lines in panels.items()]


def plot_sweep(folder: Path, metrics=METRICS, companions: bool = True) -> list[Path]:
    """The comparison figures and (``companions``) the table companions of one sweep folder
    (module docstring)."""
    import pandas as pd

    from . import plots, tables

    try:
        runs = pd.read_csv(folder / "runs.csv", keep_default_na=False, na_values=[""], dtype={"beta": str})
    except (OSError, ValueError) as exc:
        raise ConfigError("DIR", f"{folder / 'runs.csv'} is not readable as CSV ({type(exc).__name__})") from None
    missing = [c for c in ("controller", "attack", "beta", "robots", *metrics) if c not in runs]
    if missing:  # checked before figures/ is made
        raise ConfigError("DIR", f"{folder / 'runs.csv'} has no column {missing[0]!r} (not a sweep's runs.csv)")
    fig_dir = folder / "figures"
    fig_dir.mkdir(exist_ok=True)
    written = []
    bounds = "attack_bound" in runs and runs["attack_bound"].astype(str).nunique() > 1
    if bounds:  # a sweep over attack bounds: one panel per bound, one line per controller and attack
        if runs["attack"].nunique() > 1:
            runs["controller"] = runs["controller"] + ", " + runs["attack"]
        panels = (("attack_bound", "robots"), ("attack_bound", "beta"))
    else:
        panels = (("attack", "robots"), ("attack", "beta"))
    for metric in metrics:
        for x, panel, name in (("beta", panels[0], f"{metric}_vs_beta.png"),
                               ("robots", panels[1], f"{metric}_vs_robots.png")):
            path = fig_dir / name
            if plots.metric_figure(runs, path, metric=metric, x=x, panel=panel):
                written.append(path)
    panels = jp_panels(folder)
    if panels:
        path = fig_dir / "jp_compare.png"
        plots.jp_comparison_figure(panels, path)
        written.append(path)
    for table in sorted(folder.glob("table_*.csv")) if companions else ():
        written.extend(tables.write_companions(table))
    return written


def plot_folder(folder, metrics=METRICS) -> list[Path]:
    """Every figure :mod:`this module <studies.plot_command>` draws for ``folder``; a
    ConfigError naming DIR when it is none of a run, sweep or study folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError("DIR", f"{folder} is not a folder")
    if (folder / "trajectory.csv").exists() and (folder / "manifest.json").exists():
        return plot_run(folder)
    if (folder / "runs.csv").exists():
        return plot_sweep(folder, metrics)
    if (folder / "study.json").exists():
        record = _read_record(folder / "study.json", "study record")
        sweeps = record.get("sweeps")
        dirs = [folder if sub == "." else folder / sub for sub in sweeps] if isinstance(sweeps, dict) else []
        dirs = [d for d in dirs if (d / "runs.csv").exists()]
        if not dirs:
            raise ConfigError("DIR", f"{folder / 'study.json'} names no sweep folder with a runs.csv")
        return [path for d in dirs for path in plot_sweep(d, metrics)]
    raise ConfigError("DIR", f"{folder} is not a run, sweep or study folder (no trajectory.csv with manifest.json, "
                             "runs.csv or study.json)")


@click.command("plot")
@click.argument("folder", metavar="DIR", type=click.Path(file_okay=False))
@click.option("--metric", "metric", default=",".join(METRICS), show_default=True,
              help="Comma list of runs.csv metrics to draw: IAE, ITAE, Jc, completion_time, compute_ms_median.")
def plot(folder, metric):
    """Draw the comparison figures of a run, sweep or study folder DIR from its files: metric
    against beta per controller (95 % CI bands), against team size, J_p curves of every
    controller on one axes; trajectory.png and signals.png for a run folder.  Also writes the
    .md and .tex next to every table_*.csv."""
    from .options import parse_names

    metrics = parse_names(metric, "--metric", ALLOWED_METRICS)
    for path in plot_folder(folder, metrics):
        click.echo(str(path))
