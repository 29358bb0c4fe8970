"""Command-line flags: text into typed values, and their translation into the configuration
layout of :mod:`workbench.config` (flags override the file; the file overrides the dataclass
defaults).

Input enters here once, before anything runs or is written:

* **Names** (``--task``, ``--preset``, ``--attack``, lmi's ``--formulation`` ...) are
  :class:`NameChoice` values: a misspelt name is one line with the allowed names and the closest
  one (``workbench.validation.choice_error``).  The CLI gives every ``click.Choice`` of every
  command the same treatment (:func:`upgrade_params`).
* **Lists and ranges** (:func:`parse_values`, :func:`parse_names`) have at most
  :data:`MAX_LIST_VALUES` values; a value given twice is refused (floats equal to within
  :data:`EQUAL_TOL` are the same value, and ``-0`` is ``0``), as ``--controllers lqr,lqr`` is.
* **Input files** (``--config``, ``--policy``, ``--attack-policy``) are :class:`InputFile`
  values: an existing regular file, readable, of bounded size, whose name the file system can
  take (no symlink loop, no over-long name, no file where a folder should be).

Output paths and their ownership are :mod:`studies.outputs`.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import click

from solvers import registry
from workbench import config as wb_config
from workbench import validation as V
from workbench.attacks import MODELS as ATTACK_MODELS, AttackSpec
from workbench.errors import ConfigError
from workbench.metrics import MetricSettings, iae_window_limit
from workbench.policy import MAX_POLICY_BYTES, check_policy_file
from workbench.problem import COST_PRESETS, Costs, Timing
from workbench.reference import KINDS as REFERENCE_KINDS
from workbench.robots import DEFAULT as DEFAULT_ROBOT, KINDS as ROBOT_KINDS
from workbench.tasks import KINDS as TASK_KINDS
from workbench.validation import MAX_CELLS, MAX_SEEDS  # noqa: F401  (MAX_SEEDS: the bound check_seeds names)

from .outputs import command_name, force_option

#: Most values one list or range option (``--beta``, ``--robots``, ``--attack-bound`` ...) takes.
MAX_LIST_VALUES = 1000
#: Most beta (or robots) points one ``workbench lmi`` sweep solves (each is an SDP plus checks).
MAX_LMI_POINTS = 201
# MAX_SEEDS (seeds per cell, ``--seeds``) and MAX_CELLS (cells of one grid) are the shared
# bounds of workbench.validation, which SweepSpec applies; imported above under these names.
#: Values of a float list closer than this are the same value (a duplicate).
EQUAL_TOL = 1e-9
#: Largest TOML configuration file read (bytes).
MAX_CONFIG_BYTES = 16 * 2**20
#: Commands that load a run configuration but compute no metric (no IAE window to check).
NO_METRICS_COMMANDS = ("lmi",)


# ---------------------------------------------------------------------------- parameter types
class NameChoice(click.Choice):
    """``click.Choice`` whose error is one line with a did-you-mean: ``--task: must be one of
    formation, affine, containment; got 'formaton' (did you mean 'formation'?)``."""

    def convert(self, value, param, ctx):
        if isinstance(value, str) and value in self.choices:
            return value
        if not self.case_sensitive and isinstance(value, str):
            for c in self.choices:
                if c.lower() == value.lower():
                    return c
        raise V.choice_error(_flag(param), value, list(self.choices))


def _flag(param, default: str = "value") -> str:
    if param is None:
        return default
    if isinstance(param, click.Argument):
        return param.metavar or (param.name or default).upper()
    longs = [o for o in param.opts if o.startswith("--")]
    return (longs or param.opts or [default])[0]


class SafePath(click.Path):
    """``click.Path`` that first refuses what the file system cannot take (NUL, over-long names,
    symlink loops, a file where a folder should be), one line naming the option."""

    def convert(self, value, param, ctx):
        text = V.path_text(_flag(param), value)
        V.stat_path(_flag(param), text)
        return super().convert(text, param, ctx)


def upgrade_params(command: click.Command) -> click.Command:
    """Give every plain ``click.Choice`` of ``command`` (and its subcommands) the one-line error
    with a did-you-mean of :class:`NameChoice`, every ``click.Path`` named ``--config``,
    ``--policy`` or ``--attack-policy`` the input-file checks of :class:`InputFile` (a FIFO would
    block the reader for ever), and every other ``click.Path`` the checks of :class:`SafePath`,
    so that commands inherit them without importing this module."""
    inputs = {"--config": MAX_CONFIG_BYTES, "--policy": MAX_POLICY_BYTES, "--attack-policy": MAX_POLICY_BYTES}
    for p in command.params:
        flag = _flag(p)
        if type(p.type) is click.Choice:
            p.type = NameChoice(list(p.type.choices), case_sensitive=p.type.case_sensitive)
        elif type(p.type) is click.Path and flag in inputs:
            p.type = InputFile(inputs[flag])
        elif type(p.type) is click.Path:
            t = p.type
            p.type = SafePath(exists=t.exists, file_okay=t.file_okay, dir_okay=t.dir_okay, writable=t.writable,
                              readable=t.readable, resolve_path=t.resolve_path, allow_dash=t.allow_dash,
                              path_type=t.type, executable=getattr(t, "executable", False))
    for sub in getattr(command, "commands", {}).values():
        upgrade_params(sub)
    return command


upgrade_choices = upgrade_params


class InputFile(click.ParamType):
    """An input file option: checked by :func:`workbench.validation.input_file` (exists, a
    regular file, readable, at most ``max_bytes``); the value stays the text given."""

    name = "file"

    def __init__(self, max_bytes: int | None = None):
        self.max_bytes = max_bytes

    def convert(self, value, param, ctx):
        return V.input_file(_flag(param), value, max_bytes=self.max_bytes)


#: The problem's flags, declared once: ``name -> (parameter declarations, click.option keywords)``.
#: :func:`problem_options` adds them all; a command that sweeps some of them (``sweep``) takes
#: the others from here with :func:`problem_option`.
PROBLEM_FLAGS = {
    "config": (("--config", "config_path"), dict(type=InputFile(MAX_CONFIG_BYTES), default=None,
                                                 help="TOML configuration file; the flags below override it.")),
    "robot": (("--robot",), dict(type=NameChoice(list(ROBOT_KINDS)), default=None,
                                 help=f"Robot model (workbench/robots; default: {DEFAULT_ROBOT}, the [robot] kind of "
                                      f"--config).")),
    "task": (("--task",), dict(type=NameChoice(TASK_KINDS), default=None, help="Cooperative task (default: formation).")),
    "robots": (("--robots",), dict(type=int, default=None,
                                   help="Team size M (default 2; fixed by affine and containment).")),
    "beta": (("--beta",), dict(type=float, default=None,
                               help=f"Attack probability beta in [0, 1] for every robot (default "
                                    f"{AttackSpec.probability:g}).")),
    "preset": (("--preset",), dict(type=NameChoice(list(COST_PRESETS)), default=None,
                                   help="Cost weights: the paper's (R_s=0.5I, R_a=0.1I) or consistent (R_s=0.1I, "
                                        f"R_a=0.5I) (default {Costs.preset}).")),
    "reference": (("--reference",), dict(type=NameChoice(REFERENCE_KINDS), default=None,
                                         help="Reference trajectory (default: line).")),
    "duration": (("--duration",), dict(type=float, default=None,
                                       help=f"Simulated time t_sim [s] (default {Timing.duration:g}).")),
    "attack": (("--attack",), dict(type=NameChoice(ATTACK_MODELS), default=None, help="Attack model (default: none).")),
    "attack_policy": (("--attack-policy",), dict(type=InputFile(MAX_POLICY_BYTES), default=None,
                                                 help="Policy .npz whose attacker the 'learned' attack replays.")),
    "seed": (("--seed",), dict(type=int, default=None, help="Seed of the run's numpy Generator (default 0).")),
}

#: The configuration field each problem flag sets.  The settings dataclasses validate the
#: values and name their fields; :func:`flags_named` puts the flag the user typed in front.
FLAG_FIELDS = {"--robots": "robots", "--beta": "attack.probability", "--seed": "seed", "--duration": "timing.duration",
               "--attack-policy": "attack.policy", "--iae-start": "metrics.iae_start"}


def problem_option(name: str, **changes):
    """The click option of the problem flag ``name`` (:data:`PROBLEM_FLAGS`), with ``changes``
    to its keywords (another help text)."""
    decls, kwargs = PROBLEM_FLAGS[name]
    return click.option(*decls, **{**kwargs, **changes})


def problem_options(func):
    """--config, --robot, --task, --robots, --beta, --preset, --reference, --duration, --attack, --attack-policy,
    --seed, --force."""
    for name in reversed(PROBLEM_FLAGS):
        func = problem_option(name)(func)
    return force_option(func)


@contextmanager
def flags_named(given: dict):
    """Let the settings dataclasses' ConfigError name the flag that gave the value: an error on
    the field of :data:`FLAG_FIELDS` of a flag in ``given`` (``{"--beta": value}``; None: not
    given) is raised again under the flag, the field kept in its line
    (``--beta: must be in [0.0, 1.0], got 1.5 (attack.probability)``)."""
    try:
        yield
    except ConfigError as exc:
        for flag, field in FLAG_FIELDS.items():
            if exc.field == field and given.get(flag) is not None:
                raise type(exc)(flag, f"{exc.reason} ({field})") from None
        raise


def iae_option(func):
    """``--iae-start``: the lower limit of the IAE integral (``[metrics] iae_start``) of a
    command that reports the IAE (run, train, train-attacker, sweep)."""
    return click.option("--iae-start", "iae_start", type=float, default=None,
                        help=f"Lower limit of the IAE integral [s] (default: the config's [metrics] iae_start, "
                             f"{MetricSettings.iae_start:g} s as in the paper's formula).")(func)


def overrides(task=None, robots=None, beta=None, preset=None, reference=None, duration=None, attack=None,
              attack_policy=None, seed=None, robot=None, iae_start=None) -> dict:
    """Flags -> a dictionary in the configuration file's layout (only the flags given)."""
    out: dict = {}
    if iae_start is not None:
        out["metrics"] = {"iae_start": iae_start}
    if robot is not None:
        out["robot"] = {"kind": robot}
    if task is not None:
        out.setdefault("task", {})["kind"] = task
        if task in ("affine", "containment") and reference is None:
            out.setdefault("reference", {})["kind"] = "arc-line" if task == "affine" else "line-arc-line"
    if robots is not None:
        out["robots"] = robots
    if beta is not None:
        out.setdefault("attack", {})["probability"] = beta
    if preset is not None:
        out.setdefault("costs", {})["preset"] = preset
    if reference is not None:
        out.setdefault("reference", {})["kind"] = reference
    if duration is not None:
        out.setdefault("timing", {})["duration"] = duration
    if attack is not None:
        out.setdefault("attack", {})["model"] = attack
    if attack_policy is not None:
        out.setdefault("attack", {})["policy"] = attack_policy
    if seed is not None:
        out["seed"] = seed
    return out


def load_config(config_path=None, *, evaluates: bool | None = None, **flags) -> wb_config.RunConfig:
    """The run configuration of ``--config`` and the flags, with every policy file it names
    checked against its use (:func:`check_policies`) and, when the command computes the metrics
    (``evaluates``; default: every command but those in :data:`NO_METRICS_COMMANDS`), its IAE
    window checked (:func:`check_iae_window`) whatever set ``timing.duration`` (the file, the
    ``--duration`` flag or the default): an ``iae_start`` the file sets is refused when the
    window is empty.  Under the default ``iae_start`` a short run is a look at a trajectory,
    not a measurement: the command goes on and records the warning of :func:`iae_window_note`
    (run: manifest ``warnings`` and summary; train, train-attacker: summary and the policy's
    meta ``warnings``)."""
    given = {flag: flags.get(flag[2:].replace("-", "_")) for flag in FLAG_FIELDS}
    with flags_named(given):
        cfg = wb_config.load(config_path, overrides(**flags))
    check_controller_tables(cfg)
    if evaluates is None:
        evaluates = command_name(None) not in NO_METRICS_COMMANDS
    if evaluates:
        written = wb_config.read_toml(config_path) if config_path is not None else {}
        if flags.get("iae_start") is not None or (isinstance(written.get("metrics"), dict)
                                                  and "iae_start" in written["metrics"]):
            with flags_named(given):
                cfg.metrics.check_window(cfg.problem.timing)
    if flags.get("attack_policy") is not None and cfg.problem.attack.model != "learned":
        # a flag that would silently change nothing
        raise ConfigError("--attack-policy", f"is only used by the learned attack (--attack learned); the attack "
                                             f"model is {cfg.problem.attack.model!r}")
    check_policies(cfg, attack_field="--attack-policy" if flags.get("attack_policy") is not None else "attack.policy")
    return cfg


def iae_window_note(cfg: wb_config.RunConfig) -> str | None:
    """The warning a command records when its IAE window is empty under the default
    ``metrics.iae_start`` (:func:`load_config`), None when the window is not empty."""
    timing = cfg.problem.timing
    limit = iae_window_limit(timing)
    if cfg.metrics.iae_start <= limit + 1e-12:
        return None
    return (f"IAE is 0 by construction: its window [metrics.iae_start = {cfg.metrics.iae_start:g} s (default), "
            f"t_sim = {timing.duration:g} s] holds no control interval; give --duration >= "
            f"{cfg.metrics.iae_start + timing.control_interval:g} or set [metrics] iae_start <= {max(limit, 0):g} in --config")


def check_iae_window(iae_start: float, timing, *, iae_field: str = "metrics.iae_start") -> None:
    """:meth:`workbench.metrics.MetricSettings.check_window` of ``iae_start`` on ``timing``,
    naming ``iae_field`` (the rule and its limit, :func:`~workbench.metrics.iae_window_limit`,
    live there)."""
    MetricSettings(iae_start=iae_start).check_window(timing, field=iae_field)


def check_controller_tables(cfg: wb_config.RunConfig) -> None:
    """Every ``[controller.NAME]`` table names a back-end and its options construct it, whether or
    not this command uses it: a misspelt table (``[controller.dslcc]``) or option is refused in
    one line instead of silently leaving the defaults in force."""
    for name, opts in cfg.controller_options.items():
        registry.check_options(name, opts, f"controller.{name}")  # the name, then the keys
        registry.make_controller(name, **opts)                    # the values


def check_policies(cfg: wb_config.RunConfig, *, attack_field: str = "attack.policy", echo: bool = True) -> list[str]:
    """Check every policy file ``cfg`` names (the learned attack's, and each
    ``[controller.NAME] policy``) with :func:`workbench.policy.check_policy_file`; print its
    notes to stderr (``echo``) and return them."""
    notes = []
    p = cfg.problem
    if p.attack.model == "learned" and p.attack.policy is not None:
        notes += check_policy_file(p.attack.policy, p, "attacker", attack_field)[1]
    for name, opts in cfg.controller_options.items():
        path = opts.get("policy")
        if isinstance(path, str) and not path.startswith("@"):
            notes += check_policy_file(path, p, "learner", f"controller.{name}.policy", controller=name)[1]
    if echo:
        for note in notes:
            click.echo(f"note: {note}", err=True)
    return notes


def input_files(cfg: wb_config.RunConfig, config_path=None, **named) -> dict:
    """The files a command reads, ``{field: path}``: ``--config``, the learned attack's policy,
    each ``[controller.NAME] policy`` and the ``named`` ones (``{"--policy": path}``), for
    :func:`check_out_file`'s ``inputs``."""
    files = {"--config": config_path, **named}
    if cfg.problem.attack.policy is not None:
        files.setdefault("attack.policy", cfg.problem.attack.policy)
    for name, opts in cfg.controller_options.items():
        path = opts.get("policy")
        if isinstance(path, str) and not path.startswith("@"):
            files[f"controller.{name}.policy"] = path
    return {k: v for k, v in files.items() if v is not None}


def check_flags_accepted(controller: str, field: str = "--controller", **given) -> None:
    """Refuse, naming the flag, a command-line flag that ``controller`` has no option for
    (``given``: ``{"--policy": ("policy", value)}``; a value of None or False is not given), before
    anything is loaded or printed; ``--no-learn`` with ``frozen``, which never learns, too.
    ``field`` names the flag that chose the controller (``--against`` for train-attacker)."""
    no_learn = given.get("--no-learn", (None, None))[1]
    if no_learn and controller == "frozen":
        raise ConfigError("--no-learn", "frozen never learns (it is the learner's initial policy); "
                                        "drop --no-learn, or deploy with dslc or drhrl")
    accepted = registry.option_names(registry.controller_class(controller, field))
    for flag, (key, value) in given.items():
        if value is not None and value is not False and key not in accepted:
            raise ConfigError(flag, f"controller {controller!r} has no {key!r} option (it is not a learner); "
                                    f"drop {flag} or choose a controller that takes it")


def check_policy_option(policy, cfg: wb_config.RunConfig, controller: str, field: str = "--policy",
                        *, echo: bool = True) -> list[str]:
    """Check a ``--policy`` file deployed by ``controller`` on ``cfg.problem``
    (:func:`workbench.policy.check_policy_file`, role ``learner``) before anything runs; print
    its notes to stderr (``echo``) and return them.  ``None`` checks nothing."""
    if policy is None:
        return []
    notes = check_policy_file(policy, cfg.problem, "learner", field, controller=controller)[1]
    if echo:
        for note in notes:
            click.echo(f"note: {note}", err=True)
    return notes


def parse_values(text, field: str, *, integer: bool = False, max_values: int = MAX_LIST_VALUES,
                 unique: bool = True) -> tuple:
    """Parse ``start:stop:step`` (stop included) or a comma list into a tuple of numbers.

    The range is computed as ``start + k step`` for ``k = 0 .. floor((stop - start)/step + 1e-9)``
    and rounded to 12 significant digits, so ``0:1:0.1`` gives exactly the eleven values
    0, 0.1, ..., 1 despite binary rounding.  ``-0`` is 0.  A zero or negative step, a stop below
    the start, malformed or non-finite numbers, more than ``max_values`` values (counted before
    any is made; :data:`MAX_LIST_VALUES` by default) and, with ``unique``, a value given twice
    (floats within :data:`EQUAL_TOL`) raise :class:`ConfigError` naming ``field``.

    Examples
    --------
    >>> parse_values("0:1:0.25", "--beta")
    (0.0, 0.25, 0.5, 0.75, 1.0)
    >>> parse_values("2,4,6", "--robots", integer=True)
    (2, 4, 6)
    """
    conv = int if integer else float
    kind = "integers" if integer else "numbers"
    s = str(text).strip()
    shown = clip(s)
    if not s:
        raise ConfigError(field, f"empty; give a comma list of {kind} or start:stop:step")
    if len(s) > 100_000:
        raise ConfigError(field, f"is {len(s)} characters long; give at most {max_values} values")
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 3:
                raise ConfigError(field, f"a range is start:stop:step, got {shown}")
            start, stop, step = (conv(p) for p in parts)
            if not all(math.isfinite(v) for v in (start, stop, step)):
                raise ConfigError(field, f"values must be finite, got {shown}")
            if not step > 0:
                raise ConfigError(field, f"step must be > 0 in {shown}")
            if stop < start:
                raise ConfigError(field, f"stop must be >= start in {shown}")
            span = (stop - start) / step
            if not math.isfinite(span) or span + 1 > max_values:
                raise ConfigError(field, f"{shown} has {'too many' if not math.isfinite(span) else int(span + 1 + 1e-9)} "
                                         f"values; at most {max_values} are allowed")
            count = int(math.floor(span + 1e-9)) + 1
            values = [start + k * step for k in range(count)]
            if not integer:
                values = [float(f"{v:.12g}") for v in values]
        else:
            items = s.split(",")
            if len(items) > max_values:
                raise ConfigError(field, f"has {len(items)} values; at most {max_values} are allowed")
            values = [conv(p) for p in items]
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(field, f"cannot read {shown}; give a comma list of {kind} or start:stop:step") from None
    except OverflowError:
        raise ConfigError(field, f"values must be finite, got {shown}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(field, f"values must be finite, got {shown}")
    if not integer:
        values = [v + 0.0 for v in values]  # -0.0 + 0.0 is 0.0
    if unique:
        check_unique(values, field)
    return tuple(values)


def clip(text: str, n: int = 60) -> str:
    """``repr`` of ``text``, shortened to about ``n`` characters for a one-line message."""
    r = repr(text)
    return r if len(r) <= n else r[: n - 5] + "...'"


def check_unique(values, field: str, tol: float = EQUAL_TOL) -> None:
    """Raise a ConfigError naming ``field`` if two of ``values`` are equal (numbers: to within
    ``tol``); a value given twice would run the same cell twice."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    for a, b in zip(order, order[1:]):
        x, y = values[a], values[b]
        same = x == y if isinstance(x, str) else abs(float(x) - float(y)) <= tol
        if same and isinstance(x, str):
            raise ConfigError(field, f"{clip(x)} given twice; give each name once")
        if same:
            shown = f"{x:.12g}" + ("" if x == y else f" and {y:.12g}")
            raise ConfigError(field, f"{shown} given twice (values equal to within {tol:g} are the same); "
                                     f"give each value once")


def parse_names(text, field: str, allowed=None, *, max_values: int = MAX_LIST_VALUES) -> tuple:
    """A comma list of names: each in ``allowed`` (if given; a misspelt name gets a
    did-you-mean), none empty, none given twice."""
    s = str(text).strip()
    if not s:
        raise ConfigError(field, "empty; give a comma list of names")
    items = [p.strip() for p in s.split(",")]
    if len(items) > max_values:
        raise ConfigError(field, f"has {len(items)} names; at most {max_values} are allowed")
    if any(not p for p in items):
        raise ConfigError(field, f"has an empty name in {clip(s)}")
    if allowed is not None:
        for p in items:
            if p not in allowed:
                raise V.choice_error(field, p, list(allowed))
    check_unique(items, field)
    return tuple(items)


def check_seeds(seeds, field: str = "--seeds") -> int:
    """An integer number of seeds in [1, :data:`MAX_SEEDS`] (:func:`workbench.validation.seed_count`)."""
    return V.seed_count(field, seeds)


def check_cell_count(axes: dict, field: str | None = None) -> int:
    """The product of the axis lengths ``{option: count}``; a ConfigError naming ``field``
    (default: the longest axis) when it exceeds :data:`MAX_CELLS`."""
    total = 1
    for n in axes.values():
        total *= max(int(n), 0)
    if total > MAX_CELLS:
        name = field or max(axes, key=lambda k: axes[k])
        shape = " x ".join(f"{n} ({k})" for k, n in axes.items())
        raise ConfigError(name, f"the grid has {total} cells ({shape}); at most MAX_CELLS = {MAX_CELLS} are allowed")
    return total
