"""``workbench train``: learn a DSLC or DRHRL policy in one closed-loop run and save it.

The policy (.npz, no pickle; :mod:`workbench.policy`) holds the weights, the feature kinds,
the training beta, the task and the versions; deploy it with
``workbench run --controller dslc --policy FILE --no-learn`` on any team whose neighbourhood
dimension matches, or replay its attacker with ``--attack learned --attack-policy FILE``.
"""

from __future__ import annotations

from pathlib import Path

import click

from workbench.errors import ConfigError

from . import options as O

LEARNERS = ("dslc", "drhrl")


def _check_out_file(out: str) -> Path:
    path = Path(out)
    if path.exists() and path.is_dir():
        raise ConfigError("--out", f"{path} is a directory; give a file name such as policy.npz")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise ConfigError("--out", f"folder {parent} does not exist")
    import os

    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError("--out", f"cannot write to {parent}")
    if path.suffix != ".npz":
        raise ConfigError("--out", f"must end in .npz, got {path.name!r}")
    return path


@click.command()
@O.problem_options
@click.option("--controller", default="dslc", show_default=True, help="Learner to train: dslc or drhrl.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Policy file to write (.npz).")
@click.option("--quiet", is_flag=True, help="No summary on stdout.")
def train(controller, out, quiet, config_path, **flags):
    """Train a learner (online learning over one run of the configured problem) and save its
    policy to OUT."""
    import numpy as np

    from . import provenance, runner

    if controller not in LEARNERS:
        raise ConfigError("--controller", f"must be one of {', '.join(LEARNERS)}; got {controller!r}")
    cfg = O.load_config(config_path, **flags)
    path = _check_out_file(out)
    opts = {"learn": True}
    built = runner.build(cfg, controller, opts)
    result = runner.run(cfg, controller, opts, built=built)
    ctrl = result.controller
    if ctrl.summary()["learner_nonfinite"] or not all(np.isfinite(w).all() for w in (ctrl.Wc, ctrl.Ws, ctrl.Wa)):
        raise click.ClickException("training produced non-finite weights; nothing written "
                                   "(lower the learning rates or the horizon)")
    p = cfg.problem
    data = ctrl.policy_data(seed=cfg.seed, status=result.trajectory.status, reason=result.trajectory.reason,
                            duration=p.timing.duration, attack=p.attack.model, iae=result.metrics.iae,
                            git_commit=provenance.git_commit())
    data.save(path)
    if not quiet:
        m = result.metrics
        click.echo(f"{controller}: trained on {p.task.kind}, M={p.robots}, beta={p.attack.probability}, "
                   f"{p.timing.duration:g} s; status {m.status}, IAE {m.iae:.4g}, "
                   f"stability violations {ctrl.summary()['stability_violations']} -> {path}")
