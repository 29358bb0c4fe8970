"""Named studies: the paper's tables and figures as sweeps (``workbench study NAME``).

Each study is defined once, in :data:`STUDIES`, as one or more :class:`~studies.sweep.SweepSpec`
plus the figures drawn from the cells' curve files.  ``--quick`` shrinks a study (one seed,
t_sim = 2 s, the first and last beta, 100 and 1000 robots cut to 8 and 12) so that it runs in
seconds; it keeps the study's controllers and attack unless ``--controllers`` / ``--attack``
override them (the tests use ``--controllers lqr --attack linear``, which needs no learner).

==================== =====================================================================
table-performance    IAE / ITAE / J_c of dslc, drhrl, drmpc; M = 2, 4, 6; beta = 0.1 .. 1;
                     learned attack; J_p curves and trajectories
compute-time         per-call compute time of dslc and drmpc at the paper's (M, beta) pairs,
                     M = 2, 4, 6, 100 (drmpc up to 6 robots, as in the paper); linear attack
scalability          dslc policy trained on 2 robots (one per beta), deployed frozen on 100 and
                     1000 robots; beta = 0.1 .. 1; rbar_i curves
mismatched-beta      6 robots; policies trained at beta = 0.4 (deployed at 0.1, 0.2, 0.3, 0.5)
                     and 0.7 (deployed at 0.6, 0.8, 0.9, 1), frozen
attacker-linear      6 robots, u_a = K x attacker (the paper's K), beta = 0.5, 1
heterogeneous-beta   6 robots, dslc, the paper's four per-robot beta vectors
affine               Section VI affine formation (4 robots, arc-line reference), dslc vs drhrl,
                     beta = 0.5, 1
containment          Section VI containment (4 leaders, one joining at t = 10 s, 1 follower,
                     line-arc-line reference), dslc vs drhrl, beta = 0.5, 1
==================== =====================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import click
import numpy as np

from workbench.errors import ConfigError

from .sweep import SweepSpec, beta_label, parse_values, plan, run_sweep

BETAS = parse_values("0.1:1:0.1", "beta")
DEPLOYED = {"backends": {"dslc-deployed": "dslc"}, "options": {"dslc-deployed": {"policy": "@trained", "learn": False}}}
#: The paper's per-robot attack probabilities (Fig. six-robots-different).
HETEROGENEOUS = ((0.4, 0.8, 0.6, 0.6, 0.4, 0.4), (0.3, 0.2, 0.3, 0.5, 0.2, 0.6),
                 (0.3, 0.5, 0.4, 1.0, 0.9, 0.3), (0.9, 0.3, 0.5, 0.1, 0.1, 0.9))
#: The paper's computation-time table: (robots, beta) pairs.
COMPUTE_PAIRS = ((2, 0.1), (2, 0.4), (2, 0.7), (4, 0.2), (4, 0.5), (4, 0.8), (6, 0.3), (6, 0.6), (6, 0.9),
                 (100, 0.1), (100, 0.4), (100, 0.7))


@dataclass(frozen=True)
class Study:
    """A named study: its sweeps (sub-folder -> spec) and the figures drawn from them."""

    name: str
    summary: str
    sweeps: dict
    figures: tuple = ("jp", "trajectories")
    #: Metric columns printed in the closing summary.
    table: str = "performance"


STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("table-performance", "IAE/ITAE/J_c for 2, 4, 6 robots, beta = 0.1 .. 1",
          {"": SweepSpec(controllers=("dslc", "drhrl", "drmpc"), robots=(2, 4, 6), betas=BETAS, seeds=5,
                         attacks=("learned",), curves=True)}),
    Study("compute-time", "compute time per call at 2, 4, 6 and 100 robots",
          {"": SweepSpec(controllers=("dslc", "drmpc"), groups=COMPUTE_PAIRS, seeds=1, attacks=("linear",),
                         max_robots={"drmpc": 6})}, figures=("compute",), table="compute"),
    Study("scalability", "policy trained on 2 robots deployed on 100 and 1000",
          {"": SweepSpec(controllers=("dslc-deployed",), robots=(100, 1000), betas=BETAS, seeds=1, attacks=("learned",),
                         train_robots=2, curves=True, **DEPLOYED)}, figures=("rbar", "jp")),
    Study("mismatched-beta", "policies trained at beta = 0.4 and 0.7 deployed at other beta",
          {"trained-0.4": SweepSpec(controllers=("dslc-deployed",), robots=(6,), betas=(0.1, 0.2, 0.3, 0.5), seeds=1,
                                    attacks=("learned",), train_beta=0.4, curves=True, **DEPLOYED),
           "trained-0.7": SweepSpec(controllers=("dslc-deployed",), robots=(6,), betas=(0.6, 0.8, 0.9, 1.0), seeds=1,
                                    attacks=("learned",), train_beta=0.7, curves=True, **DEPLOYED)}),
    Study("attacker-linear", "the u_a = K x attacker",
          {"": SweepSpec(controllers=("dslc", "drhrl", "drmpc"), robots=(6,), betas=(0.5, 1.0), seeds=1,
                         attacks=("linear",), curves=True)}),
    Study("heterogeneous-beta", "per-robot beta vectors",
          {"": SweepSpec(controllers=("dslc",), robots=(6,), betas=HETEROGENEOUS, seeds=1, attacks=("learned",),
                         curves=True)}),
    Study("affine", "Section VI affine formation",
          {"": SweepSpec(controllers=("dslc", "drhrl"), robots=(4,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                         config={"task": {"kind": "affine"}, "reference": {"kind": "arc-line"}}, curves=True)}),
    Study("containment", "Section VI containment, a leader joining at t = 10 s",
          {"": SweepSpec(controllers=("dslc", "drhrl"), robots=(5,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                         config={"task": {"kind": "containment", "join_time": 10.0},
                                 "reference": {"kind": "line-arc-line"}}, curves=True)}),
)}

QUICK_DURATION = 2.0


def _quick(spec: SweepSpec) -> SweepSpec:
    """A seconds-long version of ``spec`` (see the module docstring)."""
    cut = {100: 8, 1000: 12}
    config = {**spec.config, "timing": {**spec.config.get("timing", {}), "duration": QUICK_DURATION}}
    train = {**spec.train_overrides, "timing": {"duration": QUICK_DURATION}}
    betas = spec.betas if len(spec.betas) <= 2 else (spec.betas[0], spec.betas[-1])
    groups = None
    if spec.groups is not None:
        firsts = {}
        for m, b in spec.groups:
            firsts.setdefault(m, (cut.get(m, m), b))
        groups = tuple(firsts.values())
    robots = tuple(dict.fromkeys(cut.get(m, m) for m in spec.robots))
    max_robots = {k: v for k, v in spec.max_robots.items()}
    return replace(spec, config=config, train_overrides=train, betas=betas, groups=groups, robots=robots, seeds=1,
                   max_robots=max_robots)


def resolve(name: str, *, seeds: int | None = None, quick: bool = False, controllers: str | None = None,
            attack: str | None = None) -> dict[str, SweepSpec]:
    """The sweeps of study ``name`` with the command's adjustments applied."""
    if name not in STUDIES:
        raise ConfigError("study", f"must be one of {', '.join(STUDIES)}; got {name!r}")
    out = {}
    for sub, spec in STUDIES[name].sweeps.items():
        if quick:
            spec = _quick(spec)
        if seeds is not None:
            spec = replace(spec, seeds=seeds)
        if controllers is not None:
            labels = tuple(s.strip() for s in controllers.split(",") if s.strip())
            spec = replace(spec, controllers=labels, backends={k: v for k, v in spec.backends.items() if k in labels},
                           options={k: v for k, v in spec.options.items() if k in labels},
                           max_robots={k: v for k, v in spec.max_robots.items() if k in labels})
        if attack is not None:
            spec = replace(spec, attacks=tuple(s.strip() for s in attack.split(",") if s.strip()))
        out[sub] = spec
    return out


# ---------------------------------------------------------------------------- figures
def _load_curves(folder: Path, key: str):
    path = folder / "curves" / f"{key}.npz"
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _pick(values: list, most: int = 3) -> list:
    if len(values) <= most:
        return list(values)
    return [values[0], values[len(values) // 2], values[-1]]


def figures(study: Study, folder: Path, spec: SweepSpec) -> list[Path]:
    """Draw the study's figures for one sweep folder; returns the PNG paths written."""
    from . import plots

    written = []
    fig_dir = folder / "figures"
    fig_dir.mkdir(exist_ok=True)
    cells = [c for c in plan(spec) if c.seed == 0]
    if "compute" in study.figures:
        path = fig_dir / "compute_time.png"
        compute_figure(folder / "runs.csv", path)
        written.append(path)
    groups = {}
    for c in cells:
        groups.setdefault((c.attack, c.robots, c.label), []).append(c)
    for (attack, m, label), sel in groups.items():
        curves = {c.key: _load_curves(folder, c.key) for c in sel}
        curves = {k: v for k, v in curves.items() if v is not None}
        if not curves:
            continue
        mname = "task" if m is None else m
        if "jp" in study.figures:
            lines = {f"beta={beta_label(c.beta)}": (curves[c.key]["t"], curves[c.key]["Jp"])
                     for c in sel if c.key in curves}
            path = fig_dir / f"jp_{attack}_M{mname}_{label}.png"
            plots.curves_figure(lines, path, ylabel="J_p", title=f"cost to go, {label}, M={mname}, {attack} attack")
            written.append(path)
        if "trajectories" in study.figures:
            for c in _pick([c for c in sel if c.key in curves and "q" in curves[c.key]], 4):
                d = curves[c.key]
                traj = SimpleNamespace(t=d["t"], q=d["q"], q_ref=d["q_ref"], robots=d["q"].shape[1], status=str(d["status"]))
                path = fig_dir / f"trajectory_{c.key}.png"
                plots.trajectory_figure(traj, path, title=f"{label}, M={traj.robots}, beta={beta_label(c.beta)}, {attack}")
                written.append(path)
        if "rbar" in study.figures:
            sel_c = [c for c in sel if c.key in curves]
            path = fig_dir / f"rbar_{attack}_M{mname}_{label}.png"
            rbar_figure([(f"beta={beta_label(c.beta)}", curves[c.key]) for c in sel_c], path,
                        title=f"rbar_i, {label}, M={mname}, {attack} attack")
            written.append(path)
    return written


def rbar_figure(panels: list, path, title: str = "") -> None:
    """rbar_i(t) = |x_Ni|^2_Qi + |u_s,i|^2_Rs, one panel per beta: thin lines for (up to 100)
    robots, the team mean in black."""
    import matplotlib.pyplot as plt

    from workbench.io import atomic_savefig

    n = max(1, len(panels))
    cols = min(n, 5)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.4 * rows), squeeze=False, sharex=True)
    for ax, (label, d) in zip(axes.ravel(), panels):
        t = d["t"][: d["rbar"].shape[0]]
        ax.plot(t, d["rbar"], lw=0.4, alpha=0.5)
        ax.plot(t, d["rbar_mean"], "k", lw=1.2, label="mean")
        ax.set_title(label, fontsize=8)
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title, y=1.03)
    atomic_savefig(path, fig)
    plt.close(fig)


def compute_figure(runs_csv, path) -> None:
    """Median compute time per call [ms] against team size, one line per controller."""
    import matplotlib.pyplot as plt
    import pandas as pd

    from workbench.io import atomic_savefig

    runs = pd.read_csv(runs_csv)
    runs = runs[runs["status"] != "error"]
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for ctrl, sel in runs.groupby("controller", sort=False):
        means = sel.groupby("robots")["compute_ms_median"].mean()
        ax.plot(means.index, means.values, "o-", label=ctrl)
    ax.set_xlabel("robots M")
    ax.set_ylabel("compute time per call [ms]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    atomic_savefig(path, fig)
    plt.close(fig)


def summary_text(study: Study, folder: Path) -> str:
    """A short table for the terminal: IAE/ITAE/J_c means, or compute times."""
    import pandas as pd

    if study.table == "compute":
        frame = pd.read_csv(folder / "compute_time.csv")
    else:
        frame = pd.read_csv(folder / "table_performance.csv")
        keep = ["attack", "beta", "controller"] + [c for c in frame.columns if "_mean_" in c]
        frame = frame[keep]
    return frame.to_string(index=False, float_format=lambda v: f"{v:.4g}")


def run_study(name: str, out=None, *, seeds: int | None = None, quick: bool = False, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False, quiet: bool = False, progress: bool = True,
              controllers: str | None = None, attack: str | None = None, draw: bool = True) -> dict:
    """Run study ``name`` into ``out`` (default ``results/NAME``); returns {sub-folder: SweepResult}.
    ``draw=False`` skips the figures."""
    from workbench.io import atomic_write_json

    from .sweep import validate

    specs = resolve(name, seeds=seeds, quick=quick, controllers=controllers, attack=attack)
    for spec in specs.values():  # every sweep is checked before any of them writes
        validate(spec, plan(spec))
    study = STUDIES[name]
    root = Path(out) if out is not None else Path("results") / name
    results = {}
    for sub, spec in specs.items():
        folder = root / sub if sub else root
        results[sub] = run_sweep(spec, folder, workers=workers, scheduler=scheduler, resume=resume, quiet=quiet,
                                 progress=progress, command=f"study {name}")
        if draw:
            figures(study, results[sub].out, spec)
    atomic_write_json(root / "study.json", {"study": name, "summary": study.summary, "quick": quick,
                                            "sweeps": {sub or ".": spec.to_dict() for sub, spec in specs.items()}})
    return results


@click.command("study")
@click.argument("name", type=click.Choice(list(STUDIES)))
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output folder (default results/NAME).")
@click.option("--seeds", type=int, default=None, help="Seeds per cell (default: the study's).")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: number of cores).")
@click.option("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT.")
@click.option("--quick", is_flag=True, help="Seconds-long version: 1 seed, t_sim = 2 s, fewer beta, smaller teams.")
@click.option("--controllers", default=None, help="Replace the study's controllers (comma list).")
@click.option("--attack", default=None, help="Replace the study's attack model.")
@click.option("--resume", is_flag=True, help="Run only missing cells.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of a progress bar.")
def study(name, out, seeds, workers, scheduler, quick, controllers, attack, resume, quiet):
    """Run one of the paper's studies and write its CSV tables and PNG figures:
    table-performance, compute-time, scalability, mismatched-beta, attacker-linear,
    heterogeneous-beta, affine, containment."""
    if seeds is not None and seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {seeds}")
    results = run_study(name, out, seeds=seeds, quick=quick, workers=workers, scheduler=scheduler, resume=resume,
                        quiet=quiet, controllers=controllers, attack=attack)
    for sub, res in results.items():
        click.echo(f"\n{name}{' / ' + sub if sub else ''}: {len(res.rows)} runs "
                   f"({res.counts['ok']} ok, {res.counts['diverged']} diverged, {res.counts['error']} error) -> {res.out}")
        click.echo(summary_text(STUDIES[name], res.out))
