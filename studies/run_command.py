"""``workbench run``: one closed-loop run written to a folder (trajectory, metrics, manifest,
figures).

``metrics.csv`` has the column names and order of a sweep's ``runs.csv``
(:data:`studies.sweep.RUN_COLUMNS`: the cell's controller, robots, beta, seed, attack, attack
bound and task, then the metrics and the controller-summary columns), followed by the
back-end's other counters.  The closing summary prints undefined values as ``-`` and warns in
words when a solver struggled (:func:`solver_warnings`).
"""

from __future__ import annotations

import math
import sys

import click
import pandas as pd

from workbench import config as wb_config
from workbench.io import OutputSet, atomic_write_json, atomic_write_text

from . import flags as O, outputs as Out, plots, provenance, runner, tables
from .sweep import RUN_COLUMNS, SUMMARY_COLUMNS, beta_label, bound_label
from .sweep.store import DETECTION_COLUMNS

#: The summary warns when more than this fraction of DRMPC's attacked solves did not converge.
UNCONVERGED_WARNING = 0.05
#: A progress bar appears only after the run has taken this long [s] (and only on a terminal).
PROGRESS_DELAY = 3.0
#: The figures a run draws (``--no-plot`` skips them).
FIGURES = ("trajectory.png", "signals.png")
#: Every file a run writes into its folder.
RUN_FILES = ("trajectory.csv", "metrics.csv", "manifest.json", *FIGURES)


def metrics_row(cfg, controller: str, metrics, reason: str = "") -> dict:
    """One metrics.csv row: runs.csv's columns (``RUN_COLUMNS``) for this run, then the
    back-end's remaining counters (``Metrics.extra``) in their own order."""
    p = cfg.problem
    d = metrics.to_dict()
    values = {"controller": controller, "robots": p.robots, "beta": beta_label(p.attack.probability),
              "seed": cfg.seed, "attack": p.attack.model, "attack_bound": bound_label(p.limits.attack_bound),
              "task": p.task.kind, "IAE": d["iae"], "ITAE": d["itae"], "Jc": d["jc"],
              "completion_time": d["completion_time"], "compute_ms_median": d["compute_ms_median"],
              "compute_ms_p90": d["compute_ms_p90"], "status": d["status"], "diverged_at": d["diverged_at"],
              "message": reason}
    values.update({k: d[k] for k in DETECTION_COLUMNS})
    extra = dict(metrics.extra)
    values.update({k: extra.pop(k, "" if k in ("init", "critic") else math.nan) for k in SUMMARY_COLUMNS})
    # a column runs.csv gains later and this function does not know yet stays empty, as in runs.csv
    row = {k: values.get(k, "") for k in RUN_COLUMNS}
    row.update({k: v for k, v in extra.items() if k not in row})
    return row


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def solver_warnings(summary: dict, manifest: dict, unconverged: float = UNCONVERGED_WARNING) -> list[str]:
    """Sentences saying where a back-end struggled in one run, from its per-run ``summary()``
    (``Metrics.extra``) and its ``manifest()``.

    * DRMPC: more than ``unconverged`` of the attacked solves unconverged
      (``unconverged_fraction``); local solves that failed (``solver_failures``); QP
      re-solves by the fallback QP solver (``qp_fallbacks``); no terminal certificate
      (``terminal_penalty_feasible`` False in the manifest).
    * DSLC / DRHRL / frozen: a terminal penalty in use that is not a certificate
      (``terminal_penalty.used`` and not ``feasible``); non-finite learner updates
      (``learner_nonfinite``); stability-bound violations (``stability_violations``);
      exhausted retries (``retries_exhausted``).
    """
    out = []
    frac = _number(summary.get("unconverged_fraction"))
    if math.isfinite(frac) and frac > unconverged:
        n = _number(summary.get("attacked_solves"))
        of = f" of {n:.0f}" if math.isfinite(n) else ""
        out.append(f"{100 * frac:.1f} % of the attacked solves{of} did not converge (more than "
                   f"{100 * unconverged:g} %): the min-max plan is not certified at those steps")
    for key, text in (("solver_failures", "local solves failed (the solver returned no solution)"),
                      ("qp_fallbacks", "QP solves fell back to the backup QP solver"),
                      ("learner_nonfinite", "learner updates were not finite"),
                      ("stability_violations", "learner steps violated the stability bound"),
                      ("retries_exhausted", "learning steps exhausted their retries")):
        v = _number(summary.get(key))
        if math.isfinite(v) and v > 0:
            out.append(f"{v:.0f} {text}")
    if manifest.get("terminal_penalty_feasible") is False:
        note = manifest.get("terminal_penalty_note") or ""
        out.append("no terminal certificate: the terminal penalty is a fallback" + (f" ({note})" if note else ""))
    pen = manifest.get("terminal_penalty")
    if isinstance(pen, dict) and pen.get("used") and pen.get("feasible") is False:
        out.append("the learner's terminal penalty is not a certificate at this beta"
                   + (f" ({pen.get('reason')})" if pen.get("reason") else ""))
    return out


def fmt(value, spec: str = ".4g", unit: str = "") -> str:
    """A number for the terminal: ``-`` when undefined (NaN or missing), ``inf`` when infinite."""
    v = _number(value)
    if math.isnan(v):
        return "-"
    return f"{v:{spec}}" + (f" {unit}" if unit else "")


class ProgressAttack:
    """The run's attack, advancing a progress bar once per control step.

    The simulator calls its attack once per step, after the (timed) controller call, so the bar
    costs nothing in the measured compute time.  Every other attribute is the attack's own.
    """

    def __init__(self, attack, bar):
        self._attack, self._bar = attack, bar

    def __call__(self, t, x, x_n):
        self._bar.update(1)
        return self._attack(t, x, x_n)

    def __getattr__(self, name):
        return getattr(self._attack, name)


def progress_bar(total: int, label: str, quiet: bool):
    """tqdm on stderr, shown only on a terminal, only after :data:`PROGRESS_DELAY` s, never with ``quiet``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="step", file=sys.stderr, delay=PROGRESS_DELAY, leave=False,
                dynamic_ncols=True, disable=quiet or not sys.stderr.isatty())


@click.command()
@O.problem_options
@O.iae_option
@click.option("--controller", default="lqr", show_default=True, help="Back-end name (see `workbench controllers`).")
@click.option("--policy", type=click.Path(dir_okay=False), default=None, help="Saved policy .npz to deploy (learners).")
@click.option("--no-learn", is_flag=True,
              help="Deploy the policy without online learning (dslc, drhrl; frozen never learns).")
@click.option("--init", "init", default=None,
              help="Initial weights of a learner (dslc, drhrl, frozen): certificate (default), nominal, random, zeros.")
@click.option("--critic", "critic", default=None,
              help="Critic of a learner (dslc, drhrl, frozen): value (default; the paper's text) or costate "
                   "(the authors' public code).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--no-plot", is_flag=True,
              help="Skip trajectory.png and signals.png (an earlier run's in OUT are removed, other files of "
                   "those names kept).")
@click.option("--quiet", is_flag=True, help="No summary on stdout and no progress bar.")
def run(controller, policy, no_learn, init, critic, out, no_plot, quiet, config_path, **flags):
    """Simulate one closed-loop run and write trajectory.csv, metrics.csv (runs.csv's columns),
    manifest.json, trajectory.png and signals.png to OUT.  A progress bar appears on stderr
    when the run takes longer than a few seconds."""
    O.check_flags_accepted(controller, **{"--policy": ("policy", policy), "--no-learn": ("learn", no_learn),
                                          "--init": ("init", init), "--critic": ("critic", critic)})
    cfg = O.load_config(config_path, **flags)
    opts = {k: v for k, v in (("policy", policy), ("learn", False if no_learn else None), ("init", init),
                              ("critic", critic)) if v is not None}
    O.check_policy_option(policy, cfg, controller)
    ctrl, attack = runner.build(cfg, controller, opts)  # bad options are named before the folder rule
    Out.check_out_dir(out, files=RUN_FILES)
    started = provenance.now()
    with progress_bar(cfg.problem.timing.n_control, controller, quiet) as bar:
        result = runner.run(cfg, controller, opts, built=(ctrl, ProgressAttack(attack, bar)))
    path = Out.prepare_out_dir(out, files=RUN_FILES)
    written = ["trajectory.csv", "metrics.csv", *(() if no_plot else FIGURES)]
    outputs = OutputSet(path, "run")
    # the set in place (legacy manifests list none: a run wrote RUN_FILES) is put aside until the new one is whole
    outputs.begin(written, old=(outputs.files() or RUN_FILES) if outputs.owner() == "run" else ())
    for name in FIGURES if no_plot else ():
        if (path / name).exists():  # not this command's (the folder was entered with --force): kept, as it promises
            click.echo(f"note: kept {path / name} (not made by workbench run); it does not show this run", err=True)
    result.trajectory.to_csv(path / "trajectory.csv")
    row = metrics_row(cfg, controller, result.metrics, result.trajectory.reason)
    atomic_write_text(path / "metrics.csv", tables.to_csv_text(pd.DataFrame([row])))
    ctrl_manifest = result.controller.manifest()
    warnings = solver_warnings(result.metrics.extra, ctrl_manifest)
    iae_note = O.iae_window_note(cfg)
    notes = warnings + ([iae_note] if iae_note else [])
    if not no_plot:
        p = cfg.problem
        title = f"{controller}, {p.task.kind}, M = {p.robots}, beta = {beta_label(p.attack.probability)}, " \
                f"{p.attack.model} attack"
        plots.trajectory_figure(result.trajectory, path / FIGURES[0], title=title, problem=p)
        plots.signals_figure(result.trajectory, path / FIGURES[1], title=title, robot=cfg.problem.robot,
                             detection=result.trajectory.detection)
    manifest = {"command": "run", "controller": controller, "controller_options": opts,
                "controller_manifest": ctrl_manifest, "config": wb_config.to_dict(cfg),
                "seed": cfg.seed, "status": result.trajectory.status, "reason": result.trajectory.reason,
                "warnings": notes, "started": started,
                "detector": None if result.trajectory.detection is None else result.trajectory.detection.calibration,
                "files": sorted([*written, "manifest.json"]), "finished": provenance.now(), **provenance.provenance()}
    outputs.commit(lambda staged: atomic_write_json(staged, manifest))
    if not quiet:
        m = result.metrics
        status = m.status if not warnings else f"{m.status}, with solver warnings"
        click.echo(f"{controller}: status {status}  IAE {fmt(m.iae)}  ITAE {fmt(m.itae)}  Jc {fmt(m.jc)}  "
                   f"completion {fmt(m.completion_time, '.3g', 's')}  "
                   f"compute median {fmt(m.compute_ms_median, '.3g', 'ms')}  -> {path}")
        if result.trajectory.reason:
            click.echo(f"  stopped: {result.trajectory.reason} at t = {fmt(m.diverged_at, '.3g', 's')}")
        det = result.trajectory.detection
        if det is not None:
            click.echo(f"  detector {det.kind} (threshold {fmt(det.threshold)}, {det.calibration.get('source')}): "
                       f"detection rate {fmt(m.detection_rate, '.3g')}  false alarms {fmt(m.false_alarm_rate, '.3g')}  "
                       f"time to detect {fmt(m.time_to_detect, '.3g', 's')}  undetected robots "
                       f"{fmt(m.undetected_robots, '.0f')}")
        for w in notes:
            click.echo(f"  warning: {w}")
