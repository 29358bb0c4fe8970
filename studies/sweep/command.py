"""The ``workbench sweep`` command: flags to a :class:`~studies.sweep.spec.SweepSpec`, then
:func:`~studies.sweep.driver.run_sweep`."""

from __future__ import annotations

import inspect
import math
import re

import click

from solvers.registry import controller_class
from workbench import config as wb_config
from workbench import validation as V
from workbench.adversary import EPISODES as RESPONSE_EPISODES, METHODS as RESPONSE_METHODS
from workbench.config import merge
from workbench.errors import ConfigError
from workbench.metrics import MetricSettings

from .. import flags as O
from ..flags import MAX_LIST_VALUES, parse_values, problem_option
from ..outputs import check_out_dir
from .driver import run_sweep
from .executors import SCHEDULER_TIMEOUT
from .spec import ATTACKS, SweepSpec, check_bounds


def learner_options(labels, backends: dict, init: str | None, critic: str | None = None) -> dict:
    """``{label: {"init": init, "critic": critic}}`` (the given ones) for every label whose
    back-end takes the option (the learners and ``frozen``); a ConfigError naming ``--init`` or
    ``--critic`` if none does."""
    out: dict = {}
    for key, value, what in (("init", init, "an initialisation"), ("critic", critic, "a critic")):
        if value is None:
            continue
        found = False
        for label in labels:
            try:
                cls = controller_class(backends.get(label, label))
            except ConfigError:
                continue  # an unknown name is reported by validate(), naming --controllers
            if key in inspect.signature(cls.__init__).parameters:
                out.setdefault(label, {})[key] = value
                found = True
        if not found:
            raise ConfigError(f"--{key}", f"none of the controllers {', '.join(labels)} takes {what} "
                                          f"(dslc, drhrl and frozen do)")
    return out


def _vector(text: str) -> tuple:
    """The numbers of a per-robot vector (entries may repeat: two robots may share a beta).
    Their rule (each in [0, 1], at most MAX_ROBOTS of them) is the attack's, applied by
    :class:`SweepSpec`; the command line's own length bounds the text."""
    items = text.split(",")
    try:
        values = tuple(float(v) + 0.0 for v in items)
    except ValueError:
        raise ConfigError("--beta", f"cannot read [{text}]; a per-robot vector lists numbers such as [0.1,0.9]") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError("--beta", f"values must be finite, got [{text}]")
    return values


def parse_betas(text) -> tuple:
    """``--beta``: numbers (comma list or start:stop:step), or per-robot vectors in brackets
    (``[0.1,0.9]`` or ``[0.1,0.9],[0.5,0.5],0.3``)."""
    s = str(text).strip()
    if "[" not in s and "]" not in s:
        return parse_values(s, "--beta")
    tokens = re.findall(r"\[[^\[\]]*\]|[^,\[\]]+", s)
    squeeze = lambda text: re.sub(r"\s+", "", text)  # noqa: E731
    if squeeze(",".join(tokens)) != squeeze(s) or not tokens:
        raise ConfigError("--beta", f"cannot read {s!r}; give numbers, or per-robot vectors such as [0.1,0.9]")
    if len(tokens) > MAX_LIST_VALUES:
        raise ConfigError("--beta", f"has {len(tokens)} values; at most {MAX_LIST_VALUES} are allowed")
    values = []
    for t in (t.strip() for t in tokens):
        if t.startswith("["):
            inner = t[1:-1].strip()
            if not inner or ":" in inner:
                raise ConfigError("--beta", f"a per-robot vector lists one number per robot, got {t!r}")
            values.append(_vector(inner))
        else:
            values.extend(parse_values(t, "--beta"))
    return tuple(values)


def _file_values(base: dict) -> tuple:
    """The file's ``[attack]`` table and ``robots``, removed from ``base`` and checked under
    their own names (``attack.model``, ``attack.probability``, ``robots``), by the rules of the
    problem and the attack settings."""
    file_attack = base.pop("attack", {})
    if not isinstance(file_attack, dict):
        raise ConfigError("attack", f"must be a table, got {file_attack!r}")
    file_robots = base.pop("robots", None)
    if file_robots is not None:
        file_robots = V.team_size("robots", file_robots)
    if "model" in file_attack:
        V.choice("attack.model", file_attack["model"], ATTACKS)
    if "probability" in file_attack:
        V.probability("attack.probability", file_attack["probability"])
    return dict(file_attack), file_robots


def _from_file(base: dict, robots, beta, attack, attack_policy, fixed: bool) -> tuple:
    """The team sizes, betas, attacks and attack policy of the flags, each taken from the
    configuration file's ``robots`` and ``[attack]`` where its flag is not given; the file's
    ``[attack]`` keeps only the model's own parameters (the sweep sets the rest per cell)."""
    file_attack, file_robots = _file_values(base)
    betas = parse_betas(beta) if beta is not None else (file_attack.get("probability", 0.0),)
    betas = tuple(tuple(b) if isinstance(b, list) else b for b in betas)
    attacks = attack if attack is not None else file_attack.get("model", "none")
    if attack_policy is None and attack is None and file_attack.get("model") == "learned":
        attack_policy = file_attack.get("policy")
    if robots is not None:
        team = parse_values(robots, "--robots", integer=True)
    elif fixed:
        team = (None,)
    elif file_robots is not None:
        team = (file_robots,)
    else:  # no team size anywhere: the length of the per-robot vectors, else 2
        lengths = {len(b) for b in betas if isinstance(b, tuple)}
        team = (lengths.pop(),) if len(lengths) == 1 and all(isinstance(b, tuple) for b in betas) else (2,)
    vectors = [b for b in betas if isinstance(b, tuple)]
    if vectors and beta is not None and not fixed:  # the flag's vectors are checked under the flag's name
        sizes = [m for m in team if m is not None]    # (a task's own size is checked by the problem)
        if len({len(b) for b in vectors}) > 1 or any(len(b) != m for b in vectors for m in sizes):
            raise ConfigError("--beta", f"each per-robot vector needs one entry per robot (team sizes "
                                        f"{', '.join(map(str, sizes))}), got lengths "
                                        f"{', '.join(str(len(b)) for b in vectors)}; give scalar betas to sweep "
                                        f"several team sizes")
    own = {k: v for k, v in file_attack.items() if k not in ("model", "probability", "policy")}
    if own:
        base["attack"] = own
    return team, betas, attacks, attack_policy


def spec_from_flags(*, controllers: str, robots: str | None = None, beta: str | None = None, seeds: int = 1,
                    attack: str | None = None, config_path=None, robot=None, task=None, preset=None, reference=None,
                    duration=None, seed=None, attack_policy=None, trajectories: bool = False, train_duration=None,
                    init: str | None = None, iae_start: float | None = None, attack_bound: str | None = None,
                    response_episodes: int | None = None, critic: str | None = None,
                    response_method: str | None = None) -> SweepSpec:
    """The sweep of the ``sweep`` command's flags (validated).  A flag not given takes the
    configuration file's value (``robots``, ``[attack] model, probability, policy``), then the
    default (2 robots, beta 0, no attack)."""
    base = wb_config.read_toml(config_path) if config_path is not None else {}
    base = merge(base, O.overrides(robot=robot, task=task, preset=preset, reference=reference, duration=duration))
    if iae_start is not None:
        base = merge(base, {"metrics": {"iae_start": iae_start}})
    fixed = base.get("task", {}).get("kind") in ("affine", "containment")
    team, betas, attacks, attack_policy = _from_file(base, robots, beta, attack, attack_policy, fixed)
    base_seed = V.seed("seed", base.pop("seed", 0)) if seed is None else int(seed)
    labels = O.parse_names(controllers, "--controllers")
    attacks = O.parse_names(attacks, "--attack", ATTACKS) if isinstance(attacks, str) else (attacks,)
    if train_duration is not None:
        V.real("--train-duration", train_duration, low=0.0, low_open=True)
    train = {"timing": {"duration": train_duration}} if train_duration is not None else {}
    bounds = None if attack_bound is None else check_bounds(parse_values(attack_bound, "--attack-bound"))
    if "limits" in base and bounds is not None:  # the axis sets the attack box; the file keeps the rest
        base["limits"] = {k: v for k, v in base["limits"].items() if k != "attack_bound"}
    extra = {} if response_episodes is None else {"response_episodes": response_episodes}
    if response_method is not None:   # checked by SweepSpec, under the flag's name
        extra["response_method"] = response_method
    return SweepSpec(controllers=labels, robots=team, betas=betas, seeds=seeds, attacks=attacks, config=base,
                     base_seed=base_seed, attack_policy=attack_policy, trajectories=trajectories,
                     train_overrides=train, response_overrides=train, options=learner_options(labels, {}, init, critic),
                     attack_bounds=bounds, **extra)


@click.command("sweep")
@click.option("--controllers", default="lqr", show_default=True, help="Comma list of back-ends (registry names).")
@click.option("--robots", default=None,
              help="Team sizes: comma list or start:stop:step (default: the config's robots, else the length of "
                   "per-robot beta vectors, else 2; fixed by affine/containment).")
@click.option("--beta", default=None,
              help="Attack probabilities: comma list or start:stop:step (stop included), or per-robot vectors "
                   "[b1,...,bM] (comma list of them) (default: the config's attack.probability, else 0).")
@click.option("--seeds", type=int, default=1, show_default=True, help="Seeds 0..N-1 per (robots, beta).")
@click.option("--attack", default=None,
              help="Attack model(s): none, signal, linear, learned (the DSLC-trained attacker), best-response "
                   "(an attacker trained against each controller) (comma list; default: the config's "
                   "attack.model, else none).")
@click.option("--attack-bound", default=None,
              help="Attack bounds |u_a| <= b on both channels: comma list or start:stop:step, each > 0 "
                   "(default: the config's limits.attack_bound; the defence box stays the config's).")
@click.option("--response-episodes", type=int, default=None,
              help=f"Training episodes of each best-response attacker (default {RESPONSE_EPISODES}).")
@click.option("--response-method", default=None,
              help=f"How each best response is found: {', '.join(RESPONSE_METHODS)} (default "
                   f"{SweepSpec.response_method}): cma / de search the attacker on closed-loop rollouts of the "
                   f"defender, starting from the actor-critic result and the transferred attacks; actor-critic "
                   f"keeps the trainer's result.")
@problem_option("attack_policy", help="Policy .npz replayed as the learned attacker (instead of training one per "
                                      "robots x beta).")
@click.option("--train-duration", type=float, default=None,
              help="Simulated time of each training run [s] (learned attack) and best-response episode.")
@problem_option("config", help="TOML configuration file; its robots and [attack] apply where --robots, --beta, "
                                "--attack, --attack-policy are not given.")
@problem_option("robot")
@problem_option("task")
@problem_option("preset")
@problem_option("reference")
@problem_option("duration")
@click.option("--init", "init", default=None,
              help="Initial weights of the learners and frozen: certificate (default), nominal, random, zeros.")
@click.option("--critic", "critic", default=None,
              help="Critic of the learners and frozen: value (default; the paper's text) or costate (the authors' "
                   "public code).")
@click.option("--iae-start", type=float, default=None,
              help=f"Lower limit of the IAE integral [s] (default: the config's metrics.iae_start, "
                   f"{MetricSettings.iae_start:g} s).")
@problem_option("seed", help="Base seed of every cell's SeedSequence (default: the config's, 0).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder, e.g. results/NAME.")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: number of cores; 1 = in-process).")
@click.option("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT (instead of local workers).")
@click.option("--scheduler-timeout", type=float, default=SCHEDULER_TIMEOUT, show_default=True,
              help="Seconds allowed for connecting to --scheduler (checked before anything is written).")
@click.option("--resume", is_flag=True, help="Run only the cells missing from --out.")
@click.option("--force", is_flag=True,
              help="Start over in a non-empty --out: discard the files the sweep named by its sweep.json wrote "
                   "(its cells, policies, tables, figures, manifest; said on stderr and in the manifest), keep "
                   "every other file. Excludes --resume.")
@click.option("--trajectories", is_flag=True, help="Also write trajectories/<cell>.csv.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of a progress bar.")
def sweep(controllers, robots, beta, seeds, attack, attack_bound, response_episodes, response_method, attack_policy,
          train_duration, config_path, robot, task, preset, reference, duration, init, critic, iae_start, seed, out,
          workers, scheduler, scheduler_timeout, resume, force, trajectories, quiet):
    """Run every controller on every (robots, beta, attack bound, seed, attack) cell with common
    random numbers and write runs.csv, table_performance.csv, compute_time.csv and manifest.json
    to OUT."""
    spec = spec_from_flags(controllers=controllers, robots=robots, beta=beta, seeds=seeds, attack=attack,
                           config_path=config_path, robot=robot, task=task, preset=preset, reference=reference,
                           duration=duration, seed=seed, attack_policy=attack_policy, trajectories=trajectories,
                           train_duration=train_duration, init=init, iae_start=iae_start, attack_bound=attack_bound,
                           response_episodes=response_episodes, critic=critic, response_method=response_method)
    check_out_dir(out)   # the CLI's folder rules (system folders); the engine's are in run_sweep
    result = run_sweep(spec, out, workers=workers, scheduler=scheduler, resume=resume, force=force, quiet=quiet,
                       scheduler_timeout=scheduler_timeout)
    c = result.counts
    click.echo(f"{len(result.rows)} runs ({c['ok']} ok, {c['diverged']} diverged, {c['error']} error; "
               f"{result.ran} run now) -> {result.out}")
    if result.all_failed:
        first = next((r["message"] for r in result.rows if r["message"]), "")
        click.echo(f"error: all {len(result.rows)} cells failed (first: {first}); see {result.out}/runs.csv", err=True)
        # SystemExit, not click's Exit: studies.cli.main drops the return code of a command
        raise SystemExit(1)
