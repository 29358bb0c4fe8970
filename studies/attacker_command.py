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

``--method`` chooses how the attacker is found:

* ``actor-critic`` (the default): the trainer above, alone.
* ``cma`` or ``de``: a black-box search of the same attacker's weights on closed-loop rollouts
  of the actual defender, online learning included (:mod:`studies.best_response`: CMA-ES or
  differential evolution, common random numbers, a bounded damage score for diverged runs).
  It starts from the actor-critic result (trained first, ``--episodes``), from every attacker
  given with ``--start`` (e.g. the attacker trained alongside DSLC, a ``workbench train``
  policy) and from the linear attack K x mapped into the parametrisation, and keeps the
  candidate that does the most damage on held-out validation rollouts, where the actor-critic
  result and the search points must beat the best transferred start (``--start``, linear) by
  a clear margin on every validation rollout (:mod:`studies.best_response`, Selection), so the
  result never does less damage there than any transferred start. Its budget is
  ``--population`` x ``--generations`` x ``--training-seeds`` rollouts plus the starts' and the
  validation's (:meth:`~studies.best_response.SearchSettings.budget`, recorded in the meta);
  ``--workers`` processes run them. The actor-critic stays the default here because it is the
  paper's learner and costs ``--episodes`` runs; the black-box search costs tens of times more
  and is the default of sweeps and of the exploitability study, where the bound matters.

``--stealth RATE`` trains the stealthy attacker (either method): its validation detection rate
under the configured ``[detector]`` stays at most RATE, in (false_alarm, 1); refused without a
detector (:mod:`workbench.adversary` and :mod:`studies.best_response`, Stealth).

``--critic value|costate`` sets the defender's critic (a learner option, passed like ``--init``
of ``workbench run``).

Writes ``OUT`` (a policy file with ``role = "attacker"``) and ``OUT`` with the suffix
``.curve.csv`` (actor-critic: columns ``episode, IAE, Jc, status``; black-box: one row per
generation, ``generation, rollouts, best, mean, best_so_far, diverged`` of the damage score,
generation 0 the starts). Replay the attacker with
``workbench run --attack learned --attack-policy OUT`` or ``workbench sweep --attack learned
--attack-policy OUT``. Every input is validated before the first episode. Bad input prints one
line naming the field, exits with code 2 and writes nothing.
"""

from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import asdict, fields
from pathlib import Path

import click
import numpy as np

from workbench import config as wb_config
from workbench.adversary import (BLACK_BOX_METHODS, EPISODES, INITS, METHODS, PREDICTIONS, VALIDATION_EPISODES,
                                 BestResponseSettings, EpisodeRecord, attacker_policy, attacker_weights,
                                 linear_attacker_weights, train_best_response)
from workbench.errors import ConfigError
from workbench.features import count
from workbench.io import OutputSet, atomic_write_text
from workbench.policy import load_policy

from . import flags as O, outputs as Out, provenance, runner
from .best_response import SearchSettings, Start, search, search_policy
from .sweep.executors import Evaluator
from .sweep.jobs import attach, registry_entry


#: The training curve written next to the attack policy ``A.npz``.
CURVE_SUFFIX = ".curve.csv"
#: Its columns (:meth:`workbench.adversary.BestResponse.to_pandas`: the fields of an episode record).
CURVE_COLUMNS = tuple(f.name for f in fields(EpisodeRecord))


def curve_path(out) -> Path:
    """``A.npz`` -> ``A.curve.csv``."""
    return Out.companion_path(out, CURVE_SUFFIX)


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


_DEFAULTS = BestResponseSettings()
_SEARCH = SearchSettings()
#: Flags of the black-box search and the SearchSettings field each sets.
SEARCH_FLAGS = {"--population": "population", "--generations": "generations", "--training-seeds": "training_seeds",
                "--validation-seeds": "validation_seeds", "--sigma0": "sigma0"}
#: Defender critics (the learners' ``critic`` option).
CRITICS = ("value", "costate")
#: Most episodes one command trains (as ``workbench train``): a bound a run can reach.
MAX_EPISODES = 100_000


@click.command("train-attacker")
@O.problem_options
@O.iae_option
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
@click.option("--method", type=click.Choice(METHODS), default="actor-critic", show_default=True,
              help="How the attacker is found: actor-critic (the trainer), cma (CMA-ES) or de (differential "
                   "evolution), a black-box search on closed-loop rollouts started from the actor-critic result, "
                   "--start and the linear attack.")
@click.option("--critic", type=click.Choice(CRITICS), default=None,
              help="The defender's critic (learners' critic option): value or costate.")
@click.option("--start", "starts", multiple=True, type=click.Path(dir_okay=False),
              help="Attacker policy .npz to start the black-box search from (repeatable), e.g. a DSLC-trained policy.")
@click.option("--population", type=int, default=None,
              help=f"Black-box: candidates per generation, 5..1000 (default {_SEARCH.population}).")
@click.option("--generations", type=int, default=None,
              help=f"Black-box: generations, 1..10000 (default {_SEARCH.generations}).")
@click.option("--training-seeds", type=int, default=None,
              help=f"Black-box: rollouts per candidate, the same seeds for all, 1..1000 (default {_SEARCH.training_seeds}).")
@click.option("--validation-seeds", type=int, default=None,
              help=f"Black-box: held-out rollouts per finalist and start, 1..1000 (default {_SEARCH.validation_seeds}).")
@click.option("--sigma0", type=float, default=None,
              help=f"Black-box: initial step size in weight units, in (0, {_SEARCH.weight_bound:g}] "
                   f"(default {_SEARCH.sigma0:g}).")
@click.option("--workers", type=int, default=None,
              help="Black-box: processes running the rollouts (default: the CPU count; 1 = in this process).")
@click.option("--stealth", type=float, default=None,
              help="Stealthy attacker: its validation detection rate under the configured [detector] stays at most "
                   "RATE, in (false_alarm, 1) (workbench.adversary, Stealth).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Attack policy file to write (.npz).")
@click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
def train_attacker(against, policy, no_learn, episodes, init, prediction, eta_c, eta_a, iterations, validation, method,
                   critic, starts, population, generations, training_seeds, validation_seeds, sigma0, workers, stealth,
                   out, quiet, config_path, **flags):
    """Learn the best-response attacker against the defender AGAINST and save it to OUT."""
    O.check_flags_accepted(against, "--against", **{"--policy": ("policy", policy), "--no-learn": ("learn", no_learn),
                                                    "--critic": ("critic", critic)})
    search = {"population": population, "generations": generations, "training_seeds": training_seeds,
              "validation_seeds": validation_seeds, "sigma0": sigma0}
    search_settings, workers = _check_search(method, search, starts, workers)
    cfg, settings, path = _check_request(against, episodes, validation, out, config_path, flags, policy,
                                         {"init": init, "prediction": prediction, "eta_c": eta_c, "eta_a": eta_a,
                                          "iterations": iterations}, method, starts)
    if stealth is not None:  # a rate needs the detector it is measured by
        from dataclasses import replace

        from workbench.adversary import check_stealth

        stealth = check_stealth(cfg.problem, stealth, "--stealth")
        if validation == 0:
            raise ConfigError("--validation", "a stealthy attacker is kept by its validation detection rate: needs >= 1")
        search_settings = None if search_settings is None else replace(search_settings, stealth_rate=stealth)
    start_policies = _start_policies(starts, cfg.problem)
    opts = _defender_options(policy, no_learn, cfg.problem)
    if critic is not None:
        opts["critic"] = critic
    defender, _ = runner.build(cfg, against, opts)
    result = _train(cfg, defender, against, episodes, settings, validation, quiet, stealth)
    record = _defender_record(against, {**cfg.controller_options.get(against, {}), **opts}, defender, policy, result)
    meta = dict(defender=record, seed=cfg.seed, git_commit=provenance.git_commit(), command="train-attacker")
    if method in BLACK_BOX_METHODS:
        found = _search(cfg, against, opts, config_path, flags, result, start_policies, search_settings, workers, quiet)
        data = _search_policy(found, cfg, result, meta)
        curve = found.to_pandas()
    else:
        data = attacker_policy(result, **meta)
        curve = result.to_pandas()
    iae_note = O.iae_window_note(cfg)
    if iae_note:  # the selection by validation IAE had nothing to compare
        data = type(data)(**{**data.__dict__, "meta": {**data.meta, "warnings": [iae_note]}})
    outputs = OutputSet(path.parent, "train-attacker", path.name)   # the policy is the set's manifest, written last
    outputs.begin([curve_path(path).name, path.name])
    atomic_write_text(curve_path(path), curve.to_csv(index=False, float_format="%.9g"))
    outputs.commit(data.save)
    if not quiet:
        click.echo(_summary(against, episodes, result, path) if method not in BLACK_BOX_METHODS
                   else _search_summary(against, found, path))
        if iae_note:
            click.echo(f"  warning: {iae_note}")


def _check_search(method: str, search: dict, starts, workers) -> tuple:
    """(SearchSettings or None, workers) of the black-box flags (ConfigError naming the flag)."""
    given = {flag: search[name] for flag, name in SEARCH_FLAGS.items() if search[name] is not None}
    if method not in BLACK_BOX_METHODS:
        extra = list(given) + (["--start"] if starts else []) + (["--workers"] if workers is not None else [])
        if extra:
            raise ConfigError(extra[0], f"applies to the black-box search only (--method {' or '.join(BLACK_BOX_METHODS)}); "
                                        f"the method is {method!r}")
        return None, 1
    if workers is not None and (isinstance(workers, bool) or not 1 <= workers <= 1024):
        raise ConfigError("--workers", f"must be an integer in [1, 1024], got {workers}")
    flag_of = {name: flag for flag, name in SEARCH_FLAGS.items()}
    try:
        settings = SearchSettings(method=method, **{k: v for k, v in search.items() if v is not None})
    except ConfigError as exc:  # name the flag that set the field
        name = exc.field.removeprefix("search.")
        raise ConfigError(flag_of.get(name, exc.field), exc.reason) from None
    return settings, (os.cpu_count() or 1) if workers is None else workers


def _start_policies(starts, problem) -> list:
    """The ``--start`` attackers as (label, PolicyData), each checked against the team."""
    out = []
    for i, path in enumerate(starts):
        data = load_policy(path, "--start")
        data.check_compatible(problem.neighbourhood_dim, "--start")
        out.append((f"{i + 1}-{Path(path).name}", data))
    return out


def _search(cfg, against: str, opts: dict, config_path, flags, result, start_policies, settings, workers: int, quiet: bool):
    """The black-box search from the actor-critic result, the ``--start`` attackers and the
    linear attack, its rollouts in ``workers`` processes."""
    from tqdm import tqdm

    problem = cfg.problem
    raw = wb_config.merge(wb_config.read_toml(config_path) if config_path is not None else {}, O.overrides(**flags))
    raw = wb_config.merge(raw, {"seed": cfg.seed})
    defender = attach({"backend": against, "registry": registry_entry(against), "config": raw, "options": opts})
    defender = {k: defender[k] for k in ("backend", "registry", "config", "options", "files")}
    learner = result.learner
    starts = [Start("actor-critic", learner.settings.attacker_features, learner.Wa.copy())]
    starts += [Start(label, data.attacker_features, attacker_weights(data, problem.robots), transferred=True)
               for label, data in start_policies]
    starts.append(Start("linear", settings.features, linear_attacker_weights(problem, settings.features),
                        transferred=True))
    shape = (problem.robots, count(settings.features, problem.neighbourhood_dim), problem.robot.NU)
    bar = tqdm(total=settings.budget(len(starts)), unit="rollout", desc=f"{settings.method} search against {against}",
               disable=True if quiet else None, dynamic_ncols=True, file=sys.stderr)
    with Evaluator(workers) as evaluator:
        def evaluate(jobs):
            out = evaluator.map(jobs)
            bar.update(len(jobs))
            return out

        try:
            return search(defender, shape, starts, settings, cfg.seed, evaluate, label=f"search-{against}")
        finally:
            bar.close()


def _search_policy(found, cfg, result, meta: dict):
    """The searched attacker's policy file contents: the search's record, and the actor-critic
    start's selection and prediction."""
    ac = {"settings": result.learner.settings.to_dict(), "selection": result.selection, "prediction": result.prediction,
          "episodes": [asdict(r) for r in result.curve]}
    return search_policy(found, cfg.problem, actor_critic=ac, **meta)


def _search_summary(against: str, found, path) -> str:
    chosen = next(c for c in found.selection["candidates"] if c["candidate"] == found.chosen)
    return (f"best response to {against}: {found.budget['method']} search, {found.budget['rollouts_used']} rollouts "
            f"(at most {found.budget['rollouts_max']}), kept {found.chosen} (validation damage "
            f"{chosen['validation_score']:.4g}) -> {path}")


def _check_request(against, episodes, validation, out, config_path, flags, policy, given, method="actor-critic",
                   starts=()) -> tuple:
    """(configuration, BestResponseSettings, output path): every input checked before the first
    episode (ConfigError naming the field)."""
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
    inputs.update({f"--start {i + 1}": p for i, p in enumerate(starts)})
    path = Out.check_out_file(out, ours=Out.policy_written_by("train-attacker"), inputs=inputs)
    Out.check_companion_files(path, (CURVE_SUFFIX,), "train-attacker", inputs=inputs)
    return cfg, settings, path


def _defender_options(policy, no_learn: bool, problem) -> dict:
    """The defender's options from ``--policy`` (checked against the team) and ``--no-learn``."""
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


def _train(cfg, defender, against: str, episodes: int, settings, validation, quiet: bool, stealth=None):
    """:func:`workbench.adversary.train_best_response` with a progress bar (none when quiet or
    when stderr is not a terminal)."""
    from tqdm import tqdm

    bar = tqdm(total=episodes, unit="episode", desc=f"best response to {against}", disable=True if quiet else None,
               dynamic_ncols=True, file=sys.stderr)

    def progress(record):
        bar.set_postfix(IAE=f"{record.IAE:.4g}", status=record.status, refresh=False)
        bar.update(1)

    try:
        extra = {} if validation is None else {"validation": validation}
        if stealth is not None:
            extra["stealth_rate"] = stealth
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
    kept = "final weights" if chosen == "final" else f"kept {chosen if isinstance(chosen, str) else f'episode {chosen}'}"
    return (f"best response to {against}: {episodes} episodes ({diverged} diverged), last IAE {last.IAE:.4g}, "
            f"prediction {result.prediction['used']}, {kept} -> {path}")


# The problem flags are shared with `run`; these two make no sense here (the attack is what is
# learned), so they are hidden from --help and rejected with a clear message if given.
for _param in train_attacker.params:
    if _param.name in ("attack", "attack_policy"):
        _param.hidden = True
