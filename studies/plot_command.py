"""``workbench plot DIR``: the comparison figures of any run, sweep or study folder, drawn from
the files already there (nothing is simulated).

* a **run** folder (``trajectory.csv`` and ``manifest.json``, from ``workbench run``):
  ``trajectory.png`` and ``signals.png`` again (:func:`studies.plots.trajectory_figure`,
  :func:`studies.plots.signals_figure`), with a detector its panel: the statistic computed
  again at the manifest's threshold (:func:`run_detection`);
* a **sweep** folder (``runs.csv``; every folder a named study writes is one): in
  ``DIR/figures/`` the metric against beta per controller with 95 % CI bands
  (``<metric>_vs_beta.png``, one panel per attack and team size), the metric against team size
  (``<metric>_vs_robots.png``, one panel per attack and beta), and the J_p curves of every
  controller on one axes per (attack, M, beta) (``jp_compare.png``, seed 0, from ``curves/``
  or ``trajectories/``), and next to every ``table_*.csv`` its ``.md`` and ``.tex``
  (:func:`studies.tables.write_companions`);
* a **study** folder (``study.json``): every sweep folder it names (each must lie inside DIR).

A figure whose axis has a single value (one beta, one team size) is not drawn.  Files of the
same names are replaced; nothing else is touched.  Everything a figure is drawn from is read and
checked before the first file is written, so a damaged folder is refused (one line naming DIR)
with nothing written; a cell record that cannot be read at all (torn, to be run again by
``sweep --resume``) is skipped.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from workbench import config as wb_config
from workbench.detectors import detect
from workbench.errors import ConfigError
from workbench.io import read_json, record_files
from workbench.metrics import cost_to_go
from workbench.simulator import measured_poses
from workbench.trajectory import Trajectory
from workbench.validation import os_reason

from . import plots, tables
from .flags import parse_names
from .sweep import beta_label
from .sweep.store import read_json as read_cell_record  # cell records keep a diverged run's inf

#: Metrics drawn by default.
METRICS = ("IAE", "Jc")
#: Metrics ``--metric`` may name (columns of runs.csv).
ALLOWED_METRICS = ("IAE", "ITAE", "Jc", "completion_time", "compute_ms_median")
#: What a run's trajectory.csv holds (:meth:`workbench.trajectory.Trajectory.to_csv`).
TRAJECTORY_LAYOUT = "columns t, robot, pose, x1.., us1.., ua1.., beta_t, r, all numeric, every robot at every t"


def _refuse(path, text: str) -> ConfigError:
    return ConfigError("DIR", f"{path} {text}")


def _read_record(path: Path, what: str) -> dict:
    """A folder's JSON record (strict), or a ConfigError naming DIR."""
    try:
        record = read_json(path)
    except (OSError, ValueError, RecursionError) as exc:
        raise _refuse(path, f"is not a readable {what} ({type(exc).__name__})") from None
    if not isinstance(record, dict):
        raise _refuse(path, f"is not a {what} (a JSON object)")
    return record


def _read_csv(path: Path, **kwargs):
    """``pandas.read_csv(path)``, or a ConfigError naming DIR (unreadable, empty, not CSV)."""
    import pandas as pd

    try:
        return pd.read_csv(path, **kwargs)
    except (OSError, ValueError) as exc:  # EmptyDataError, ParserError, UnicodeDecodeError are ValueErrors
        raise _refuse(path, f"is not readable as CSV ({type(exc).__name__})") from None


def _check_targets(folder: Path, paths) -> None:
    """Every file about to be written is a file or absent, inside ``folder``, and its folder (or,
    for ``figures/`` not made yet, the nearest existing one) can be written
    (:func:`_check_writable`)."""
    root = folder.resolve()
    places = []
    for path in paths:
        if path.exists() and not path.is_file():
            raise _refuse(path, "is in the way and is not a file; move it away (nothing was written)")
        if not path.resolve().is_relative_to(root):
            raise _refuse(path, f"leads outside {folder} (a link?); nothing was written")
        place = path.parent
        while not place.exists() and place != folder:
            place = place.parent
        if place not in places:
            places.append(place)
    for place in places:
        _check_writable(place)


def _check_writable(place: Path) -> None:
    """``place`` takes a new file: a probe file created and removed at once, which finds a
    permission denied, a read-only file system or a full disk and names which; a ConfigError
    naming DIR otherwise."""
    try:
        fd, name = tempfile.mkstemp(dir=place, prefix=".write-test-")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise _refuse(place, f"cannot be written: {os_reason(exc)} (nothing was written)") from None


def trajectory_from_csv(path):
    """A :class:`~workbench.trajectory.Trajectory` rebuilt from a ``trajectory.csv`` (the run
    layout, :data:`TRAJECTORY_LAYOUT`; ``x_n`` and the compute times are not in the file and
    come back empty / zero).  A file of another shape is a ConfigError naming DIR."""
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    path = Path(path)
    frame = _read_csv(path)
    cols = [str(c) for c in frame.columns]

    def numbered(prefix):  # x1..x{NX}, us1..us{NU}, ua1..ua{NU}: the model's own dimensions
        return [c for c in cols if c.startswith(prefix) and c[len(prefix):].isdigit()]

    us, ua, xs = numbered("us"), numbered("ua"), numbered("x")
    shaped = (not frame.empty and {"t", "robot", "x1", "beta_t", "r"} <= set(cols) and us and len(us) == len(ua)
              and cols.index("robot") + 3 <= cols.index("x1")  # p_x, p_y, theta at least
              and all(is_numeric_dtype(frame[c]) and not is_bool_dtype(frame[c]) for c in cols))
    if shaped:
        t_all, robot = frame["t"].to_numpy(float), frame["robot"].to_numpy(float)
        shaped = np.isfinite(t_all).all() and (robot >= 0).all() and (robot == np.round(robot)).all()
    if not shaped:
        raise _refuse(path, f"is not a run's trajectory.csv ({TRAJECTORY_LAYOUT})")
    t = np.unique(t_all)
    m, k = int(robot.max()) + 1, len(t)
    frame = frame.sort_values(["t", "robot"], kind="stable")
    if len(frame) != k * m or not (frame["robot"].to_numpy(float) == np.tile(np.arange(m), k)).all():
        raise _refuse(path, f"is not a run's trajectory.csv: expected each of robots 0..{m - 1} once at each of "
                            f"{k} times, got {len(frame)} rows")

    def block(names):
        return frame[list(names)].to_numpy(float).reshape(k, m, len(names))

    pose = cols[cols.index("robot") + 1: cols.index("x1")]
    q, x = block(pose), block(xs)
    inputs = block((*us, *ua, "beta_t", "r"))
    nu = len(us)
    n = int(np.isfinite(inputs[:, 0, 0]).sum())
    return Trajectory(t=t, q=q, x=x, x_n=np.zeros((k, m, 0)), q_ref=np.full((k, len(pose)), np.nan),
                      u_s=inputs[:n, :, :nu], u_a=inputs[:n, :, nu:2 * nu], beta_t=inputs[:n, :, 2 * nu],
                      r=inputs[:n, :, 2 * nu + 1], compute_s=np.zeros(n))


def plot_run(folder: Path) -> list[Path]:
    """trajectory.png and signals.png of a run folder, from its trajectory.csv and manifest.json."""
    manifest_path = folder / "manifest.json"
    manifest = _read_record(manifest_path, "run manifest")
    if not isinstance(manifest.get("config"), dict):
        raise _refuse(manifest_path, "has no config table (not a run manifest)")
    try:
        cfg = wb_config.from_dict(manifest["config"])
    except ConfigError as exc:
        raise _refuse(manifest_path, f"has an invalid config ({exc})") from None
    traj = trajectory_from_csv(folder / "trajectory.csv")
    p = cfg.problem
    want = (p.robots, p.robot.NQ, p.robot.NX, p.robot.NU)
    got = (traj.q.shape[1], traj.q.shape[2], traj.x.shape[2], traj.u_s.shape[2])
    if got != want:
        raise _refuse(folder / "trajectory.csv", f"does not match its manifest: (robots, NQ, NX, NU) = {got}, the "
                                                 f"manifest's {p.robot.kind} team has {want}")
    detection = run_detection(manifest, traj, cfg, manifest_path)   # checked before anything is written
    out = [folder / "trajectory.png", folder / "signals.png"]
    _check_targets(folder, out)
    traj.q_ref = np.stack([p.reference.sample(float(t)).q for t in traj.t])
    traj.status = manifest.get("status", "ok")
    title = (f"{manifest.get('controller', '?')}, {p.task.kind}, M = {p.robots}, "
             f"beta = {beta_label(p.attack.probability)}, {p.attack.model} attack")
    plots.trajectory_figure(traj, out[0], title=title, problem=p)
    plots.signals_figure(traj, out[1], title=title, robot=p.robot, detection=detection)
    record_files(folder, out)   # the run's manifest lists them: its next --no-plot removes them
    return out


def run_detection(manifest: dict, traj, cfg, where="manifest.json"):
    """The detector's record of a saved run (a :class:`workbench.detectors.Detection`), or None
    when it had no detector: its statistic computed again from the saved poses and inputs at the
    threshold its manifest records, the measured poses rebuilt from the run's seed
    (:func:`workbench.simulator.measured_poses`)."""
    p, record = cfg.problem, manifest.get("detector")
    if not p.detector.on or not isinstance(record, dict):
        return None
    h = record.get("threshold")
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not h > 0:
        raise _refuse(where, f"has a detector record without a threshold > 0 (got {h!r})")
    traj.q_meas = measured_poses(p, traj.q, cfg.seed)
    return detect(traj, p, float(h), record)


def _plain_name(key) -> bool:
    """``key`` can name a file inside a folder (no separator, no ``..``)."""
    return (isinstance(key, str) and key not in ("", ".") and ".." not in key
            and not any(s in key for s in ("/", "\\", "\0")))


def _cell_problem(rec: dict) -> str | None:
    """What is wrong with the fields of a cell record that plot uses (None: nothing)."""
    if not _plain_name(rec.get("key")):
        return f"key {rec.get('key')!r} is not a plain file name"
    for name, kind in (("seed", int), ("index", int), ("robots", int), ("status", str), ("attack", str),
                       ("beta", str), ("controller", str)):
        value = rec.get(name, 0 if name == "index" else None)
        if name == "robots" and value is None:  # a cell whose team size the sweep left open (check_record)
            continue
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"{name} is {value!r}, not {kind.__name__}"
    return None


def _cells(folder: Path) -> list[dict]:
    """The cell records of a sweep folder; one that cannot be read (torn: ``sweep --resume`` runs
    it again) is skipped, one with unusable fields is a ConfigError naming DIR."""
    cells = []
    for path in sorted((folder / "cells").glob("*.json")):
        rec = read_cell_record(path) if path.is_file() else None
        if not isinstance(rec, dict):
            continue
        problem = _cell_problem(rec)
        if problem:
            raise _refuse(path, f"is not a cell record: {problem}")
        cells.append(rec)
    return cells


def _curve(path: Path):
    """``(t, J_p)`` of a ``curves/<key>.npz``, or a ConfigError naming DIR."""
    try:
        with np.load(path, allow_pickle=False) as z:
            t, jp = np.asarray(z["t"], float), np.asarray(z["Jp"], float)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise _refuse(path, f"is not a J_p curve (npz with t and Jp; {type(exc).__name__})") from None
    if t.ndim != 1 or t.shape != jp.shape or not np.isfinite(t).all():
        raise _refuse(path, f"is not a J_p curve (t and Jp of one length, t finite; got {t.shape} and {jp.shape})")
    return t, jp


def jp_panels(folder: Path, seed: int = 0) -> list:
    """[(panel title, {controller: (t, J_p)})] per (attack, M, beta) of a sweep folder's seed-0
    cells, from ``curves/<key>.npz`` or else ``trajectories/<key>.csv``."""
    cells = sorted(_cells(folder), key=lambda c: c.get("index", 0))  # the sweep's canonical order
    several = len({str(c.get("attack_bound")) for c in cells}) > 1
    panels: dict = {}
    for cell in cells:
        if cell["seed"] != seed or cell["status"] == "error":
            continue
        key = cell["key"]
        curve, csv = folder / "curves" / f"{key}.npz", folder / "trajectories" / f"{key}.csv"
        if curve.exists():
            t, jp = _curve(curve)
        elif csv.exists():
            traj = trajectory_from_csv(csv)
            t, jp = traj.t, cost_to_go(traj)
        else:
            continue
        bound = f", attack bound {cell.get('attack_bound')}" if several else ""
        name = f"{cell['attack']} attack, M = {cell['robots']}, beta = {cell['beta']}{bound}"
        panels.setdefault(name, {})[cell["controller"]] = (t, jp)
    return [(name, lines) for name, lines in panels.items()]


@dataclass
class _SweepPlan:
    """Everything one sweep folder's figures are drawn from, read and checked (nothing written)."""

    folder: Path
    runs: object
    metrics: tuple
    panels: tuple
    jp: list
    tables: list = field(default_factory=list)


def _plan_sweep(folder: Path, metrics=METRICS, companions: bool = True) -> _SweepPlan:
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    runs_path = folder / "runs.csv"
    runs = _read_csv(runs_path, keep_default_na=False, na_values=[""], dtype={"beta": str})
    missing = [c for c in ("controller", "attack", "beta", "robots", *metrics) if c not in runs]
    if missing:
        raise _refuse(runs_path, f"has no column {missing[0]!r} (not a sweep's runs.csv)")
    if runs.empty:
        raise _refuse(runs_path, "has no runs")
    for name in ("robots", *metrics):
        if not is_numeric_dtype(runs[name]) or is_bool_dtype(runs[name]):
            bad = next((v for v in runs[name] if not isinstance(v, (int, float))), runs[name].iloc[0])
            raise _refuse(runs_path, f"column {name!r} is not numeric (holds {bad!r})")
    for name in ("controller", "attack", "beta", "robots"):  # every run row names its cell
        blank = runs[name].isna() | (runs[name].astype(str).str.strip() == "")
        if blank.any():
            raise _refuse(runs_path, f"line {int(blank.to_numpy().argmax()) + 2} has no {name!r} (a damaged row)")
    robots = runs["robots"].to_numpy(dtype=float)
    if not ((robots >= 1) & (robots == robots.round())).all():
        raise _refuse(runs_path, f"line {int(((robots < 1) | (robots != robots.round())).argmax()) + 2} has "
                                 f"robots = {robots[(robots < 1) | (robots != robots.round())][0]:g}, not a team size")
    fig_dir = folder / "figures"
    if fig_dir.exists() and not fig_dir.is_dir():
        raise _refuse(fig_dir, "is not a folder; move it away (nothing was written)")
    bounds = "attack_bound" in runs and runs["attack_bound"].astype(str).nunique() > 1
    if bounds:  # a sweep over attack bounds: one panel per bound, one line per controller and attack
        if runs["attack"].nunique() > 1:
            runs["controller"] = runs["controller"].astype(str) + ", " + runs["attack"].astype(str)
        panels = (("attack_bound", "robots"), ("attack_bound", "beta"))
    else:
        panels = (("attack", "robots"), ("attack", "beta"))
    tables = []
    for table in sorted(folder.glob("table_*.csv")) if companions else ():
        if not table.is_file():
            raise _refuse(table, "is not a file")
        _read_csv(table, keep_default_na=False, na_values=[""])  # what write_companions reads
        tables.append(table)
    targets = [fig_dir / f"{m}_vs_{x}.png" for m in metrics for x in ("beta", "robots")]
    targets += [fig_dir / "jp_compare.png", *(t.with_suffix(s) for t in tables for s in (".md", ".tex"))]
    if not fig_dir.resolve().is_relative_to(folder.resolve()):
        raise _refuse(fig_dir, f"leads outside {folder} (a link?); nothing was written")
    _check_targets(folder, targets)
    return _SweepPlan(folder, runs, tuple(metrics), panels, jp_panels(folder), tables)


def _draw_sweep(plan: _SweepPlan) -> list[Path]:
    fig_dir = plan.folder / "figures"
    fig_dir.mkdir(exist_ok=True)
    written = []
    for metric in plan.metrics:
        for x, panel, name in (("beta", plan.panels[0], f"{metric}_vs_beta.png"),
                               ("robots", plan.panels[1], f"{metric}_vs_robots.png")):
            path = fig_dir / name
            if plots.metric_figure(plan.runs, path, metric=metric, x=x, panel=panel):
                written.append(path)
    if plan.jp:
        path = fig_dir / "jp_compare.png"
        plots.jp_comparison_figure(plan.jp, path)
        written.append(path)
    for table in plan.tables:
        written.extend(tables.write_companions(table))
    record_files(plan.folder, written)   # the sweep's manifest lists them: its --force puts them aside
    return written


def plot_sweep(folder: Path, metrics=METRICS, companions: bool = True) -> list[Path]:
    """The comparison figures and (``companions``) the table companions of one sweep folder
    (module docstring); the folder is checked whole before anything is written."""
    return _draw_sweep(_plan_sweep(Path(folder), metrics, companions))


def study_sweeps(folder: Path) -> list[Path]:
    """The sweep folders (with a runs.csv) a study folder's ``study.json`` names, each required
    to lie inside ``folder`` (a ConfigError naming DIR otherwise)."""
    record = _read_record(folder / "study.json", "study record")
    sweeps = record.get("sweeps")
    root, dirs = folder.resolve(), []
    for sub in sweeps if isinstance(sweeps, dict) else ():
        where = (folder / sub).resolve() if isinstance(sub, str) and sub and "\0" not in sub else None
        if where is None or not where.is_relative_to(root):
            raise _refuse(folder / "study.json", f"names sweep folder {sub!r}, which is not inside {folder}")
        if (where / "runs.csv").exists() and where not in dirs:
            dirs.append(where)
    if not dirs:
        raise _refuse(folder / "study.json", "names no sweep folder with a runs.csv")
    return [folder / d.relative_to(root) for d in dirs]


def plot_folder(folder, metrics=METRICS) -> list[Path]:
    """Every figure :mod:`this module <studies.plot_command>` draws for ``folder``; a
    ConfigError naming DIR when it is none of a run, sweep or study folder, or is damaged."""
    folder = Path(folder)
    if not folder.is_dir():
        raise _refuse(folder, "is not a folder")
    if (folder / "trajectory.csv").exists() and (folder / "manifest.json").exists():
        return plot_run(folder)
    if (folder / "runs.csv").exists():
        return plot_sweep(folder, metrics)
    if (folder / "study.json").exists():
        plans = [_plan_sweep(d, metrics) for d in study_sweeps(folder)]  # every sweep checked first
        return [path for plan in plans for path in _draw_sweep(plan)]
    raise _refuse(folder, "is not a run, sweep or study folder (no trajectory.csv with manifest.json, "
                          "runs.csv or study.json)")


@click.command("plot")
@click.argument("folder", metavar="DIR", type=click.Path(file_okay=False))
@click.option("--metric", "metric", default=",".join(METRICS), show_default=True,
              help="Comma list of runs.csv metrics to draw: IAE, ITAE, Jc, completion_time, compute_ms_median.")
def plot(folder, metric):
    """Draw the comparison figures of a run, sweep or study folder DIR from the files in it
    (nothing is simulated).

    \b
    sweep folder (runs.csv): writes into DIR/figures/
      <metric>_vs_beta.png, <metric>_vs_robots.png (95 % CI bands)
      and jp_compare.png, and the .md and .tex next to each table_*.csv
    study folder (study.json): the same in each sweep folder it names
      (each inside DIR)
    run folder (trajectory.csv, manifest.json): writes DIR/trajectory.png
      and DIR/signals.png

    Files of the same names are replaced; nothing else is written.  A damaged folder is
    refused, with one line naming DIR, before anything is written."""
    metrics = parse_names(metric, "--metric", ALLOWED_METRICS)
    try:
        written = plot_folder(folder, metrics)
    except OSError as exc:  # checked writable before; the disk filled or the folder changed meanwhile
        raise _refuse(folder, f"could not be written to ({os_reason(exc)}); every file written is whole "
                              f"(atomic), the rest were not written") from None
    for path in written:
        click.echo(str(path))
