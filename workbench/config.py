"""Configuration as data: TOML files (parsed with :mod:`tomllib`, never executed) and plain
dictionaries, turned into the frozen settings dataclasses.

A file mirrors :class:`~workbench.problem.Problem` (this block is valid TOML; the test suite
parses it and builds it)::

    robots = 4
    convention = "broadcast"
    seed = 1

    [robot]
    kind = "unicycle"          # or "kinematic-unicycle" (workbench/robots/)

    [task]
    kind = "formation"

    [graph]
    preset = "paper"

    [reference]
    kind = "circle"
    radius = 2.0

    [timing]
    step = 0.05
    horizon = 1.0

    [costs]
    preset = "consistent"

    [limits]
    attack_bound = [1.0, 1.0]

    [attack]
    model = "linear"
    probability = 0.5

    [initial]
    spread = [0.5, 0.5, 0.5, 0.5]

    [noise]                    # off by default (all zero)
    process = [0.0, 0.0, 0.0, 0.0]       # sigma of w(k) per pose channel, per control step
    measurement = [0.0, 0.0, 0.0, 0.0]   # sigma of v(k) on the poses the controllers see

    [detector]                 # off by default; needs noise
    kind = "none"              # "chi2" or "cusum": one residual detector per robot
    false_alarm = 0.01         # per-step alarm probability the threshold is calibrated to
    window = 5                 # chi2's sliding window [control steps]
    cusum_drift = 1.0
    calibration_runs = 5       # attack-free runs; or threshold = h (no calibration)
    calibration = "runs"       # or "model": the noise model's residual law, no runs

    [metrics]
    iae_start = 0.0

    [controller.dslc]          # options of one back-end
    iterations = 1

Every section and key is optional; ``examples/`` holds complete files for common studies.
Unknown keys anywhere are errors that name the key and list the allowed ones.  Defaults live
in the dataclasses only; a file or a command-line flag overrides them.

``[noise]`` (:class:`~workbench.noise.NoiseSpec`) takes one standard deviation per pose
channel of the robot model (4 for the unicycle, 3 for the kinematic one) or one number for
all; ``[detector]`` (:class:`~workbench.detectors.DetectorSpec`) sets a chi-square or CUSUM
residual detector on every robot, its threshold calibrated on attack-free runs unless
``threshold`` is given.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from . import validation as V
from .attacks import AttackSpec
from .detectors import DetectorSpec
from .errors import ConfigError, ConfigTypeError
from .metrics import MetricSettings
from .noise import NoiseSpec
from .problem import Costs, InitialCondition, Limits, Problem, Timing
from .graph import Graph
from .robots import DEFAULT as DEFAULT_ROBOT, KINDS as ROBOT_KINDS
from .reference import Reference
from .tasks import Task

SECTIONS = {"task": Task, "graph": Graph, "reference": Reference, "timing": Timing, "costs": Costs,
            "limits": Limits, "attack": AttackSpec, "initial": InitialCondition, "noise": NoiseSpec,
            "detector": DetectorSpec}
TOP_LEVEL = ("robots", "convention", "robot", "seed", "metrics", "controller", *SECTIONS)
#: Fields of the settings dataclasses that a file does not set (derived by the problem).
DERIVED = {"costs": ("dims",)}


@dataclass(frozen=True)
class RunConfig:
    """A resolved configuration: the problem plus what is not part of it."""

    problem: Problem
    metrics: MetricSettings = field(default_factory=MetricSettings)
    controller_options: dict = field(default_factory=dict)
    seed: int = 0


def _tuples(value: Any) -> Any:
    """TOML arrays -> tuples (hashable, frozen-dataclass friendly)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _section(cls, data: Any, name: str):
    if not isinstance(data, dict):
        raise ConfigTypeError(name, f"must be a table of settings, got {type(data).__name__}")
    V.reject_unknown(cls, data, f"{name}.")
    for key in DERIVED.get(name, ()):
        if key in data:
            raise ConfigError(f"{name}.{key}", "is derived from the robot model ([robot] kind), not a setting")
    try:
        return cls(**{k: _tuples(v) for k, v in data.items()})
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(name, str(exc)) from None


def read_toml(path) -> dict:
    """Parse a TOML file; missing, unreadable or malformed files raise :class:`ConfigError`."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError("config", f"file not found: {p}") from None
    except OSError as exc:
        raise ConfigError("config", f"cannot read {p}: {exc.strerror}") from None
    try:
        # utf-8-sig: a byte-order mark, which some editors write, is not TOML but not an error either
        return tomllib.loads(text.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ConfigError("config", f"{p} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("config", f"{p} is not valid TOML ({exc})") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays and inline tables
        raise ConfigError("config", f"{p} nests arrays or tables too deeply to be a configuration") from None


def merge(base: dict, override: dict) -> dict:
    """Recursive dictionary merge: ``override`` wins, tables merge key by key."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def from_dict(data: dict) -> RunConfig:
    """Build a :class:`RunConfig` from a configuration dictionary (as parsed from TOML)."""
    if not isinstance(data, dict):
        raise ConfigTypeError("config", "must be a table")
    for key in data:
        if key not in TOP_LEVEL:
            raise ConfigError(key, f"unknown key; allowed keys: {', '.join(TOP_LEVEL)}")
    sections = {name: _section(cls, data.get(name, {}), name) for name, cls in SECTIONS.items()}
    robots = data.get("robots")
    if robots is not None:  # before the task is built: a team size must be an integer, whatever the task
        robots = V.team_size("robots", robots)
    convention = data.get("convention", "broadcast")
    robot = data.get("robot", {})
    if not isinstance(robot, dict):
        raise ConfigTypeError("robot", f"must be a table with the key kind, got {type(robot).__name__}")
    for key in robot:
        if key != "kind":
            raise ConfigError(f"robot.{key}", "unknown key; allowed keys: kind")
    kind = V.choice("robot.kind", robot.get("kind", DEFAULT_ROBOT), tuple(ROBOT_KINDS))
    problem = Problem(robots=robots, convention=convention, robot_kind=kind, **sections)
    metrics = _section(MetricSettings, data.get("metrics", {}), "metrics")
    options = data.get("controller", {})
    if not isinstance(options, dict) or not all(isinstance(v, dict) for v in options.values()):
        raise ConfigTypeError("controller", "must hold one table of options per back-end, e.g. [controller.dslc]")
    seed = V.seed("seed", data.get("seed", 0))
    return RunConfig(problem, metrics, {k: {kk: _tuples(vv) for kk, vv in v.items()} for k, v in options.items()}, seed)


def load(path=None, overrides: dict | None = None) -> RunConfig:
    """Read ``path`` (optional), apply ``overrides`` (a dictionary in the file's layout), build."""
    data = read_toml(path) if path is not None else {}
    return from_dict(merge(data, overrides or {}))


def to_dict(cfg: RunConfig) -> dict:
    """The fully resolved configuration, every default filled in (for manifests)."""
    p = cfg.problem
    out = {"robots": p.robots, "convention": p.convention, "robot": {"kind": p.robot_kind}, "seed": cfg.seed,
           "metrics": asdict(cfg.metrics), "controller": cfg.controller_options}
    for name in SECTIONS:
        sec = getattr(p, name)
        out[name] = {f.name: getattr(sec, f.name) for f in fields(sec) if f.init and f.name not in DERIVED.get(name, ())}
    return out
