"""``workbench train``: learn a DSLC or DRHRL policy over one or more closed-loop episodes and
save it.

The policy (.npz, no pickle; :mod:`workbench.policy`) holds the weights, the feature kinds,
the training beta, the task and the versions; deploy it with
``workbench run --controller dslc --policy FILE --no-learn`` on any team whose neighbourhood
dimension matches, or replay its attacker with ``--attack learned --attack-policy FILE``.

Episodes
--------
``--episodes K`` runs K episodes of the configured problem, each from fresh initial poses and
activations, the weights carried over from one episode to the next (the controller is reset
with the previous episode's final weights as its policy).  Episodes are numbered e = 1..K (the
curve's ``episode`` column, as for ``workbench train-attacker``); episode 1 draws from
``default_rng(seed)`` (so one episode is the single training run) and episode e > 1 from
``default_rng(SeedSequence(seed, spawn_key=(e - 1,)))``: the same seed gives the same episodes
and the same policy.  The policy's meta records ``init``, the initialisation of episode 1 (later
episodes start from the previous one's weights).  Next to the policy, ``<stem>.curve.csv`` has one row per
episode run, with the columns :data:`CURVE_COLUMNS` (IAE and J_c of the episode, with the
configured ``metrics.iae_start``; the drifts of that episode, from its start to its end; status
``ok`` or ``diverged``), and ``<stem>.curve.png`` draws them.  A diverged episode (the plant left
its bound or a weight became non-finite) stops training: its row says ``diverged`` and the
policy written is the last finite one, the weights the diverged episode started from.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import click

import numpy as np
import pandas as pd

from workbench.controller import Learner
from workbench.errors import ConfigError
from workbench.io import OutputSet, atomic_savefig, atomic_write_text
from workbench.metrics import evaluate
from workbench.simulator import Simulator

from . import flags as O, outputs as Out, provenance, runner, tables

LEARNERS = ("dslc", "drhrl")
CURVE_COLUMNS = ("episode", "IAE", "Jc", "drift_actor", "drift_critic", "drift_attacker", "status")
#: The files written next to the policy ``<stem>.npz``: its learning curve and the curve's figure.
CURVE_SUFFIXES = (".curve.csv", ".curve.png")


def episode_rng(seed: int, episode: int):
    """Generator of training episode ``episode`` = 1, 2, ... (see the module docstring)."""
    if episode == 1:
        return np.random.default_rng(seed)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(episode - 1,)))


def train_episodes(cfg, controller: str, options: dict, episodes: int, progress: bool = False):
    """Train ``controller`` for ``episodes`` episodes of ``cfg.problem``.

    Returns
    -------
    TrainResult
    """
    ctrl, attack = runner.build(cfg, controller, {**options, "learn": True})
    if not isinstance(ctrl, Learner):
        raise ConfigError("--controller", f"{controller!r} is not a learner (it has no policy to train)")
    rows, policy, last, init = [], None, None, None
    bar = None
    if progress:
        from tqdm import tqdm

        # disable=None: no bar when stderr is not a terminal (pipes, logs, CI)
        bar = tqdm(total=episodes, unit="episode", desc=f"train {controller}", dynamic_ncols=True, disable=None,
                   file=sys.stderr)
    try:
        for e in range(1, episodes + 1):
            traj = Simulator(cfg.problem, ctrl, attack).run(episode_rng(cfg.seed, e))
            metrics = evaluate(traj, cfg.metrics)
            last = runner.RunResult(traj, metrics, ctrl, attack)
            init = init or ctrl.summary().get("init")  # the Controller interface, not an attribute of one class
            finite = ctrl.weights_finite()
            status = "ok" if traj.status == "ok" and finite else "diverged"
            drift = ctrl.drift()
            rows.append({"episode": e, "IAE": metrics.iae, "Jc": metrics.jc,
                         "drift_actor": drift["drift_actor"], "drift_critic": drift["drift_critic"],
                         "drift_attacker": drift.get("drift_attacker", math.nan), "status": status})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(IAE=f"{metrics.iae:.4g}", drift=f"{drift['drift_actor']:.2g}")
            if status != "ok":
                policy = ctrl.initial_policy_data()   # the weights this episode started from
                break
            policy = ctrl.policy_data()
            if e < episodes:
                ctrl.set_policy(policy)
    finally:
        if bar is not None:
            bar.close()
    return TrainResult(ctrl, rows, policy, last, init)


@dataclass
class TrainResult:
    """What :func:`train_episodes` returns."""

    #: The trained controller (its weights are the last episode's).
    controller: object
    #: One curve row per episode run (dicts with :data:`CURVE_COLUMNS`).
    rows: list
    #: The PolicyData to save: the last finite weights.
    policy: object
    #: The last episode's RunResult.
    last: object
    #: The initialisation of the first episode (``init`` name or ``"policy"``).
    init: str

    @property
    def stopped(self) -> bool:
        """True when an episode diverged and training stopped there."""
        return self.rows[-1]["status"] != "ok"


def curve_figure(rows: list[dict], path, title: str = "") -> None:
    """IAE and J_c per episode (log scale) above the drifts per episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ep = np.array([r["episode"] for r in rows])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    for key, style in (("IAE", "o-"), ("Jc", "s--")):
        y = np.array([r[key] for r in rows], float)
        ax1.plot(ep, np.where(np.isfinite(y), y, np.nan), style, ms=3, label=key)
    bad = [r["episode"] for r in rows if r["status"] != "ok"]
    for b in bad:
        ax1.axvline(b, color="r", lw=1, ls=":", label="diverged")
    if any(np.isfinite(r[k]) and r[k] > 0 for r in rows for k in ("IAE", "Jc")):
        ax1.set_yscale("log")
    ax1.set_ylabel("per episode")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    for key in ("drift_actor", "drift_critic", "drift_attacker"):
        y = np.array([r[key] for r in rows], float)
        if np.isfinite(y).any():
            ax2.plot(ep, y, "o-", ms=3, label=key.replace("drift_", ""))
    if ax2.get_legend_handles_labels()[1]:
        ax2.legend(fontsize=8)
    ax2.set_yscale("symlog", linthresh=1e-4)
    ax2.set_yticks([0, 1e-4, 1e-3, 1e-2, 1e-1, 1])
    ax2.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax2.set_xlabel("episode")
    ax2.set_ylabel("weight drift in the episode")
    ax2.grid(alpha=0.3)
    ax1.set_title(title)
    atomic_savefig(path, fig)
    plt.close(fig)


@click.command()
@O.problem_options
@O.iae_option
@click.option("--controller", default="dslc", show_default=True, help="Learner to train: dslc or drhrl.")
@click.option("--init", "init", default=None,
              help="Initial weights: certificate (default), nominal, random, zeros.")
@click.option("--critic", "critic", default=None,
              help="Critic: value (default; the paper's text) or costate (the authors' public code).")
@click.option("--episodes", type=int, default=1, show_default=True,
              help="Training episodes (fresh seeded initial conditions, weights carried over).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Policy file to write (.npz).")
@click.option("--quiet", is_flag=True, help="No progress bar, no summary on stdout.")
def train(controller, init, critic, episodes, out, quiet, config_path, **flags):
    """Train a learner (online learning over one or more episodes of the configured problem) and
    save its policy to OUT, its learning curve to <stem>.curve.csv and <stem>.curve.png."""
    if controller not in LEARNERS:
        raise ConfigError("--controller", f"must be one of {', '.join(LEARNERS)}; got {controller!r}")
    if isinstance(episodes, bool) or episodes < 1 or episodes > 100_000:
        raise ConfigError("--episodes", f"must be an integer in [1, 100000], got {episodes}")
    cfg = O.load_config(config_path, **flags)
    inputs = O.input_files(cfg, config_path)
    path = Out.check_out_file(out, ours=Out.policy_written_by("train"), inputs=inputs)
    curve_csv, curve_png = Out.check_companion_files(path, CURVE_SUFFIXES, "train", inputs=inputs)
    opts = {} if init is None else {"init": init}
    if critic is not None:
        opts["critic"] = critic
    runner.build(cfg, controller, {**opts, "learn": True})   # validates the options before anything runs
    res = train_episodes(cfg, controller, opts, episodes, progress=not quiet)
    rows, policy, last, stopped = res.rows, res.policy, res.last, res.stopped
    iae_note = O.iae_window_note(cfg)
    p = cfg.problem
    policy = type(policy)(**{**policy.__dict__, "meta": {
        **policy.meta, "command": "train", "init": res.init, "seed": cfg.seed, "episodes": len(rows), "episodes_asked": episodes,
        "status": "diverged" if stopped else "ok", "reason": last.trajectory.reason, "duration": p.timing.duration,
        "attack": p.attack.model, "iae": last.metrics.iae, "git_commit": provenance.git_commit(),
        **({"warnings": [iae_note]} if iae_note else {})}})
    outputs = OutputSet(path.parent, "train", path.name)   # the policy is the set's manifest, written last
    outputs.begin([curve_csv.name, curve_png.name, path.name])
    atomic_write_text(curve_csv, tables.to_csv_text(pd.DataFrame(rows, columns=list(CURVE_COLUMNS))))
    curve_figure(rows, curve_png, title=f"{controller} from {res.init}, M={p.robots}, beta={p.attack.probability}, "
                                        f"{p.attack.model} attack")
    outputs.commit(policy.save)
    if not quiet:
        m = last.metrics
        what = (f"stopped: episode {len(rows)} diverged ({last.trajectory.reason or 'weights not finite'}); "
                f"the policy is the weights it started from" if stopped else f"status ok, last IAE {m.iae:.4g}")
        click.echo(f"{controller}: trained on {p.task.kind}, M={p.robots}, beta={p.attack.probability}, "
                   f"{len(rows)} x {p.timing.duration:g} s; {what}, "
                   f"last drift actor {rows[-1]['drift_actor']:.3g} -> {path}, {curve_csv.name}, {curve_png.name}")
        if iae_note:
            click.echo(f"  warning: {iae_note}")
