"""``workbench train-attacker``: learn the best-response attacker against a fixed defender.

The defender can be any registered back-end (``workbench controllers``), configured as in
``workbench run``: ``--policy`` and ``--no-learn`` and the ``[controller.NAME]`` table of
``--config``. The attacker is the paper's attacker network with its own critic. Over
``--episodes`` closed-loop runs it learns to maximise the defender's expected cost; the
mathematics is in :mod:`workbench.adversary`. Against a state-feedback defender the learner
predicts the defence with the defender's own law. Against any other defender it holds the
defender's last applied input over the window, or, with ``--prediction fitted``, uses a linear
model fitted to what it observes. The file's meta records which prediction was used. A learner
defender (dslc, drhrl) learns online by default, so it has no fixed law and is predicted by
``hold`` (or ``fitted``); ``--no-learn`` attacks its frozen policy through its feedback law. The
meta's ``defender.learns_online`` and ``defender.note`` say which.

``--validation V`` (default 2) replays each candidate frozen on V validation episodes and keeps
the one doing the most damage. The candidates are the initial weights and the weights after
each episode.

Writes ``OUT`` (a policy file with ``role = "attacker"``) and ``OUT`` with the suffix
``.curve.csv`` (columns ``episode, IAE, Jc, status``). Replay the attacker with
``workbench run --attack learned --attack-policy OUT`` or ``workbench sweep --attack learned
--attack-policy OUT``. Every input is validated before the first episode. Bad input prints one
line naming the field, exits with code 2 and writes nothing.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import fields
from pathlib import Path

import click

from workbench.adversary import EPISODES, INITS, PREDICTIONS, VALIDATION_EPISODES, BestResponseSettings, EpisodeRecord
from workbench.errors import ConfigError

from . import options as O


#: The training curve written next to the attack policy ``A.npz``.
CURVE_SUFFIX = ".curve.csv"
#: Its columns (:meth:`workbench.adversary.BestResponse.to_pandas`: the fields of an episode record).
CURVE_COLUMNS = tuple(f.name for f in fields(EpisodeRecord))


def curve_path(out) -> Path:
    """``A.npz`` -> ``A.curve.csv``."""
    return O.companion_path(out, CURVE_SUFFIX)


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


_DEFAULTS = BestResponseSettings()
#: Most episodes one command trains (as ``workbench train``): a bound a run can reach.
MAX_EPISODES = 100_000


@click.command("train-attacker")
@O.problem_options
@click.option("--against", required=True, help="Defender to attack: a registry name (see `workbench controllers`).")
@click.option("--policy", type=click.Path(dir_okay=False), default=None,
              help="Saved policy .npz the defender deploys (learners).")
@click.option("--no-learn", is_flag=True, help="The defender does not learn online (learners: a frozen policy).")
@click.option("--episodes", type=int, default=EPISODES, show_default=True, help="Training episodes K (closed-loop runs).")
@click.option("--init", type=click.Choice(INITS), default=None, help=f"Initial attacker weights (default {_DEFAULTS.init}).")
@click.option("--prediction", type=click.Choice(PREDICTIONS), default=None,
              help=f"Defence prediction over the window (default {_DEFAULTS.prediction}: the feedback law if any, else hold).")
@click.option("--eta-c", type=float, default=None, help=f"Critic learning rate (default {_DEFAULTS.eta_c:g}).")
@click.option("--eta-a", type=float, default=None, help=f"Attacker learning rate (default {_DEFAULTS.eta_a:g}).")
@click.option("--iterations", type=int, default=None, help=f"Learning passes per control time (default {_DEFAULTS.iterations}).")
@click.option("--validation", type=int, default=None,
              help=f"Validation episodes per candidate; the candidate doing most damage is kept "
                   f"(default {VALIDATION_EPISODES}; 0: keep the final weights).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Attack policy file to write (.npz).")
@click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
def train_attacker(against, policy, no_learn, episodes, init, prediction, eta_c, eta_a, iterations, validation, out, quiet,
                   config_path, **flags):
    """Learn the best-response attacker against the defender AGAINST and save it to OUT."""
    from workbench.adversary import attacker_policy

    from . import provenance, runner

    O.check_flags_accepted(against, "--against", **{"--policy": ("policy", policy), "--no-learn": ("learn", no_learn)})
    cfg, settings, path = _check_request(against, episodes, validation, out, config_path, flags, policy,
                                         {"init": init, "prediction": prediction, "eta_c": eta_c, "eta_a": eta_a,
                                          "iterations": iterations})
    opts = _defender_options(policy, no_learn, cfg.problem)
    defender, _ = runner.build(cfg, against, opts)
    result = _train(cfg, defender, against, episodes, settings, validation, quiet)
    record = _defender_record(against, {**cfg.controller_options.get(against, {}), **opts}, defender, policy, result)
    data = attacker_policy(result, defender=record, seed=cfg.seed, git_commit=provenance.git_commit(),
                           command="train-attacker")
    iae_note = O.iae_window_note(cfg)
    if iae_note:  # the selection by validation IAE had nothing to compare
        data = type(data)(**{**data.__dict__, "meta": {**data.meta, "warnings": [iae_note]}})
    data.save(path)
    from workbench.io import atomic_write_text

    atomic_write_text(curve_path(path), result.to_pandas().to_csv(index=False, float_format="%.9g"))
    if not quiet:
        click.echo(_summary(against, episodes, result, path))
        if iae_note:
            click.echo(f"  warning: {iae_note}")


def _check_request(against, episodes, validation, out, config_path, flags, policy, given) -> tuple:
    """(configuration, BestResponseSettings, output path): every input checked before the first
    episode (ConfigError naming the field)."""
    import numpy as np

    for flag, name in (("attack", "--attack"), ("attack_policy", "--attack-policy")):
        if flags.get(flag) is not None:
            raise ConfigError(name, "train-attacker learns its own attack; leave it out (replay the result with "
                                    "--attack learned --attack-policy OUT)")
    cfg = O.load_config(config_path, **flags)
    problem = cfg.problem
    if problem.attack.model != "none":
        raise ConfigError("attack.model", f"train-attacker learns its own attack; the configuration asks for "
                                          f"{problem.attack.model!r} (leave attack.model at 'none')")
    if not np.any(problem.beta > 0):
        raise ConfigError("--beta", "must be > 0 (for at least one robot): an attack that is never active learns nothing")
    if isinstance(episodes, bool) or not 1 <= episodes <= MAX_EPISODES:
        raise ConfigError("--episodes", f"must be an integer in [1, {MAX_EPISODES}], got {episodes}")
    if validation is not None and (isinstance(validation, bool) or not 0 <= validation <= MAX_EPISODES):
        raise ConfigError("--validation", f"must be an integer in [0, {MAX_EPISODES}], got {validation}")
    settings = BestResponseSettings(**{k: v for k, v in given.items() if v is not None})
    inputs = O.input_files(cfg, config_path, **{"--policy": policy})
    path = O.check_out_file(out, ours=O.policy_written_by("train-attacker"), inputs=inputs)
    O.check_companion_files(path, (CURVE_SUFFIX,), "train-attacker", inputs=inputs,
                            headers={CURVE_SUFFIX: ",".join(CURVE_COLUMNS)})
    return cfg, settings, path


def _defender_options(policy, no_learn: bool, problem) -> dict:
    """The defender's options from ``--policy`` (checked against the team) and ``--no-learn``."""
    from workbench.policy import load_policy

    opts = {}
    if policy is not None:
        data = load_policy(policy, "--policy")
        data.check_compatible(problem.neighbourhood_dim, "--policy")
        if data.role == "attacker":
            raise ConfigError("--policy", f"{policy} holds an attacker only (role 'attacker'), not a defence to deploy")
        opts["policy"] = str(Path(policy).resolve())
    if no_learn:
        opts["learn"] = False
    return opts


def _train(cfg, defender, against: str, episodes: int, settings, validation, quiet: bool):
    """:func:`workbench.adversary.train_best_response` with a progress bar (none when quiet or
    when stderr is not a terminal)."""
    from tqdm import tqdm

    from workbench.adversary import train_best_response

    bar = tqdm(total=episodes, unit="episode", desc=f"best response to {against}", disable=True if quiet else None,
               dynamic_ncols=True, file=sys.stderr)

    def progress(record):
        bar.set_postfix(IAE=f"{record.IAE:.4g}", status=record.status, refresh=False)
        bar.update(1)

    try:
        extra = {} if validation is None else {"validation": validation}
        return train_best_response(cfg.problem, defender, episodes=episodes, seed=cfg.seed, settings=settings,
                                   metrics=cfg.metrics, callback=progress, **extra)
    finally:
        bar.close()


def _defender_record(against: str, options: dict, defender, policy, result) -> dict:
    """The defender as the attack file's meta records it (name, options, manifest, policy hash,
    whether it learned online and what that means for the prediction)."""
    # Controller.learning (on for a learner that learns online); a plug-in need not subclass Controller
    learning = bool(getattr(defender, "learning", False))
    record = {"name": against, "options": options, "manifest": defender.manifest(),
              "policy_sha256": _sha256(policy) if policy is not None else None, "learns_online": learning}
    if learning:
        # A learner that learns online has no fixed feedback law (Controller.feedback is None),
        # so the attacker cannot evaluate it over its window: it predicts it by `hold` or `fitted`.
        record["note"] = (f"{against} learned online during training (learn = true): the attacker "
                          f"predicted it by {result.prediction['used']!r}, not by its policy; pass --no-learn "
                          "to attack its frozen policy through its feedback law")
    return record


def _summary(against: str, episodes: int, result, path) -> str:
    """The one-line summary printed after training."""
    last = result.curve[-1]
    diverged = sum(r.status != "ok" for r in result.curve)
    chosen = result.selection["chosen"]
    kept = "final weights" if chosen == "final" else f"kept {chosen if chosen == 'initial' else f'episode {chosen}'}"
    return (f"best response to {against}: {episodes} episodes ({diverged} diverged), last IAE {last.IAE:.4g}, "
            f"prediction {result.prediction['used']}, {kept} -> {path}")


# The problem flags are shared with `run`; these two make no sense here (the attack is what is
# learned), so they are hidden from --help and rejected with a clear message if given.
for _param in train_attacker.params:
    if _param.name in ("attack", "attack_policy"):
        _param.hidden = True
