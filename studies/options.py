"""Command-line options shared by the subcommands, and their translation into the
configuration layout of :mod:`workbench.config` (flags override the file; the file overrides
the dataclass defaults)."""

from __future__ import annotations

import math
from pathlib import Path

import click

from workbench import config as wb_config
from workbench.attacks import MODELS as ATTACK_MODELS
from workbench.errors import ConfigError
from workbench.reference import KINDS as REFERENCE_KINDS
from workbench.tasks import KINDS as TASK_KINDS


def problem_options(func):
    """--config, --task, --robots, --beta, --preset, --reference, --duration, --attack, --attack-policy, --seed."""
    opts = [
        click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                     help="TOML configuration file; the flags below override it."),
        click.option("--task", type=click.Choice(TASK_KINDS), default=None, help="Cooperative task (default: formation)."),
        click.option("--robots", type=int, default=None, help="Team size M (default 2; fixed by affine and containment)."),
        click.option("--beta", type=float, default=None, help="Attack probability beta in [0, 1] for every robot."),
        click.option("--preset", type=click.Choice(["paper", "consistent"]), default=None,
                     help="Cost weights: the paper's (R_s=0.5I, R_a=0.1I) or consistent (R_s=0.1I, R_a=0.5I)."),
        click.option("--reference", type=click.Choice(REFERENCE_KINDS), default=None, help="Reference trajectory (default: line)."),
        click.option("--duration", type=float, default=None, help="Simulated time t_sim [s] (default 20)."),
        click.option("--attack", type=click.Choice(ATTACK_MODELS), default=None, help="Attack model (default: none)."),
        click.option("--attack-policy", type=click.Path(dir_okay=False), default=None,
                     help="Policy .npz whose attacker the 'learned' attack replays."),
        click.option("--seed", type=int, default=None, help="Seed of the run's numpy Generator (default 0)."),
    ]
    for opt in reversed(opts):
        func = opt(func)
    return func


def overrides(task=None, robots=None, beta=None, preset=None, reference=None, duration=None, attack=None,
              attack_policy=None, seed=None) -> dict:
    """Flags -> a dictionary in the configuration file's layout (only the flags given)."""
    out: dict = {}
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
        if seed < 0:
            raise ConfigError("--seed", f"must be >= 0, got {seed}")
        out["seed"] = seed
    return out


def load_config(config_path=None, **flags) -> wb_config.RunConfig:
    return wb_config.load(config_path, overrides(**flags))


def prepare_out_dir(out) -> Path:
    """Create ``--out`` (after all validation), or raise a ConfigError naming it."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError("--out", f"{path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError("--out", f"cannot write to {path}: {exc.strerror}") from None
    return path


def check_out_writable(out) -> None:
    """Raise unless ``--out`` could be created, without creating anything."""
    path = Path(out).resolve()
    parent = path
    while not parent.exists():
        parent = parent.parent
    if parent != path and not parent.is_dir():
        raise ConfigError("--out", f"{parent} is not a directory")
    if path.exists() and not path.is_dir():
        raise ConfigError("--out", f"{path} exists and is not a directory")
    import os

    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError("--out", f"cannot write to {parent}")


def check_out_file(out, suffix: str = ".npz", field: str = "--out") -> Path:
    """The output file ``out`` of a command that writes one file (a policy), checked without
    creating anything: not a directory, its folder exists and is writable, and its name ends in
    ``suffix``.  Raises a ConfigError naming ``field``."""
    import os

    path = Path(out)
    if path.exists() and path.is_dir():
        raise ConfigError(field, f"{path} is a directory; give a file name such as policy{suffix}")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise ConfigError(field, f"folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(field, f"cannot write to {parent}")
    if path.suffix != suffix:
        raise ConfigError(field, f"must end in {suffix}, got {path.name!r}")
    return path


def parse_values(text, field: str, *, integer: bool = False) -> tuple:
    """Parse ``start:stop:step`` (stop included) or a comma list into a tuple of numbers.

    The range is computed as ``start + k step`` for ``k = 0 .. floor((stop - start)/step + 1e-9)``
    and rounded to 12 significant digits, so ``0:1:0.1`` gives exactly the eleven values
    0, 0.1, ..., 1 despite binary rounding.  A zero or negative step, a stop below the start and
    malformed numbers raise :class:`ConfigError` naming ``field``.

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
    if not s:
        raise ConfigError(field, f"empty; give a comma list of {kind} or start:stop:step")
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 3:
                raise ConfigError(field, f"a range is start:stop:step, got {s!r}")
            start, stop, step = (conv(p) for p in parts)
            if not step > 0:
                raise ConfigError(field, f"step must be > 0 in {s!r}")
            if stop < start:
                raise ConfigError(field, f"stop must be >= start in {s!r}")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = [start + k * step for k in range(count)]
            if not integer:
                values = [float(f"{v:.12g}") + 0.0 for v in values]
        else:
            values = [conv(p) for p in s.split(",")]
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(field, f"cannot read {s!r}; give a comma list of {kind} or start:stop:step") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(field, f"values must be finite, got {s!r}")
    return tuple(values)
