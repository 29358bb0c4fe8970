"""The sweep's definition: :class:`SweepSpec` (axes, options, training knobs), its canonical
labels and its bounds.

A spec is validated and normalised when it is made: duplicate axis values are merged (two
betas with the same ``%.9g`` label, ``0`` and ``-0``, a team size, bound or attack given twice;
a controller label given twice is an error, as its options are keyed by label),
so that no two cells share (attack, robots, beta, bound, seed, controller), and the grid is
bounded by :data:`MAX_CELLS` before anything is planned.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field

import numpy as np

from workbench import validation as V
from workbench.adversary import EPISODES as RESPONSE_EPISODES, METHODS as RESPONSE_METHODS
from workbench.adversary import VALIDATION_EPISODES as RESPONSE_VALIDATION
from workbench.config import merge
from workbench.errors import ConfigError
from workbench.io import json_default
from workbench.metrics import MetricSettings
from workbench.problem import Timing
from workbench.validation import MAX_CELLS, MAX_SEED

ATTACKS = ("none", "signal", "linear", "learned", "best-response")
#: The attacks the plant can be trained under (no training attacker needs training itself).
TRAIN_ATTACKS = ("none", "signal", "linear")
#: Attacks replayed from a policy file (``attack.model = "learned"`` in the cell's configuration).
REPLAYED = ("learned", "best-response")
#: The attack name of the best response, and the prefix of its policy files.
RESPONSE = "best-response"
TRAINED = "@trained"
#: Option value replaced by the path of the trained policy's *initial* weights (what the training
#: run started from): the ``frozen`` row of a deployment study.
INITIAL = "@initial"
PLACEHOLDERS = (TRAINED, INITIAL)
#: At most ``workbench.validation.MAX_CELLS`` cells per sweep (attacks x (M, beta) groups x
#: bounds x seeds x controllers), at most ``MAX_SEEDS`` seeds, and a ``base_seed`` of at most
#: ``MAX_SEED`` (what a TOML file and every other command take).
MAX_BASE_SEED = MAX_SEED
#: At most this many best-response training (and validation) episodes, the cap of
#: ``train-attacker --episodes``: beyond it a typo would run for days.
MAX_RESPONSE_EPISODES = 100_000
#: SweepSpec fields newer than the first sweep folders (left out of the fingerprint at their defaults).
LATER_FIELDS = ("attack_bounds", "response_episodes", "response_validation", "response_options", "response_overrides",
                "response_method", "response_search", "paired_attacks")


# ---------------------------------------------------------------------------- labels
def beta_label(beta) -> str:
    """Canonical text of a beta (``%.9g``) or of a per-robot beta vector (joined by ``;``)."""
    if np.ndim(beta) == 0:
        return f"{float(beta) + 0.0:.9g}"
    return ";".join(f"{float(b) + 0.0:.9g}" for b in beta)


def bound_label(bound) -> str:
    """Canonical text of an attack bound: one number when both channels are equal, else ``a;b``."""
    b = np.broadcast_to(np.asarray(bound, float), (2,))
    return f"{b[0]:.9g}" if b[0] == b[1] else ";".join(f"{v:.9g}" for v in b)


def bound_value(bound) -> list:
    """``limits.attack_bound`` of a bound value (scalar: both channels)."""
    return [float(v) for v in np.broadcast_to(np.asarray(bound, float), (2,))]


def beta_value(beta):
    """A beta as the configuration takes it: a float, or a tuple of per-robot floats."""
    return float(beta) if np.ndim(beta) == 0 else tuple(float(b) for b in beta)


def safe(text: str) -> str:
    """``text`` with every character that is not safe in a file name replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


def _no_negative_zero(beta):
    """``beta`` with ``-0.0`` replaced by ``0.0`` (equal values, one label, one cell)."""
    if np.ndim(beta) == 0:
        return 0.0 if isinstance(beta, float) and beta == 0 else beta
    return type(beta)(0.0 if isinstance(b, float) and b == 0 else b for b in beta) \
        if isinstance(beta, (tuple, list)) else beta


def _unique(values, key=lambda v: v) -> tuple:
    """``values`` without repeats (by ``key``), first occurrence kept, order kept."""
    seen, out = set(), []
    for v in values:
        k = key(v)
        if k not in seen:
            seen.add(k)
            out.append(v)
    return tuple(out)


# ---------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class SweepSpec:
    """Everything that defines a sweep (its fingerprint); defaults are the ``sweep`` command's.

    Parameters
    ----------
    controllers : tuple of str
        Column labels of the controllers.  A label is a registry name (or ``module:Class``)
        unless ``backends`` maps it to one (so one back-end can appear twice with different
        options).
    robots : tuple of int
        Team sizes M.
    betas : tuple
        Attack probabilities: floats, or per-robot vectors (tuples of M floats).
    seeds : int
        Seeds 0 .. seeds - 1 per (M, beta).
    attacks : tuple of str
        Attack models (``none``, ``signal``, ``linear``, ``learned``, ``best-response``).
    config : dict
        Base configuration in the TOML file's layout (task, reference, timing, costs, ...);
        each cell overrides ``robots`` and ``attack``.
    base_seed : int
        Entropy of every cell's SeedSequence.
    groups : tuple of (M, beta), optional
        Explicit (M, beta) pairs instead of the product ``robots x betas``.
    backends : dict
        label -> registry name.
    options : dict
        label -> keyword options of that controller (``"@trained"`` -> trained policy path).
    max_robots : dict
        label -> the largest M that controller is run at (larger cells are not run).
    trainer : str
        Registry name of the learner whose ``policy_data()`` gives the learned attacker.
    train_options : dict
        Options of the trainer (merged over ``config["controller"][trainer]``).
    train_robots : int, optional
        Team size of the training run (default: the cell's M).
    train_beta : float or tuple, optional
        beta of the training run (default: the cell's beta).
    train_attack : str
        Attack applied to the plant while training (``none``, ``signal``, ``linear``).
    train_overrides : dict
        Configuration overrides of the training run (for example a longer timing.duration).
    attack_policy : str, optional
        Policy file replayed as the learned attacker of every cell (no training).
    attack_bounds : tuple, optional
        Attack bounds ``limits.attack_bound`` of the grid: numbers > 0 (both channels) or
        pairs; ``None``: the configuration's bound (no axis).
    response_episodes : int
        Training episodes of each best-response attacker.
    response_validation : int
        Validation episodes per candidate of each best response (0: keep the final weights).
    response_options : dict
        :class:`~workbench.adversary.BestResponseSettings` fields of the best responses.
    response_overrides : dict
        Configuration overrides of the best-response training runs (e.g. timing.duration).
    response_method : {"cma", "de", "actor-critic"}
        How a best response is found: a black-box search on closed-loop rollouts started from
        the actor-critic result and the transferred attackers (:mod:`studies.best_response`),
        or the actor-critic trainer alone.
    response_search : dict
        :class:`~studies.best_response.SearchSettings` fields of the black-box search.
    paired_attacks : bool
        Cells that differ only in the attack share their draws (common random numbers across
        attacks, so attacks compare seed by seed).
    trajectories : bool
        Write ``OUT/trajectories/<key>.csv`` for every cell.
    curves : bool
        Write ``OUT/curves/<key>.npz`` (J_p, rbar_i, and poses for teams up to 20 robots),
        used by the named studies' figures.
    """

    controllers: tuple = ("lqr",)
    robots: tuple = (2,)
    betas: tuple = (0.0,)
    seeds: int = 1
    attacks: tuple = ("none",)
    config: dict = field(default_factory=dict)
    base_seed: int = 0
    groups: tuple | None = None
    backends: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    max_robots: dict = field(default_factory=dict)
    trainer: str = "dslc"
    train_options: dict = field(default_factory=dict)
    train_robots: int | None = None
    train_beta: object = None
    train_attack: str = "none"
    train_overrides: dict = field(default_factory=dict)
    attack_policy: str | None = None
    attack_bounds: tuple | None = None
    response_episodes: int = RESPONSE_EPISODES
    response_validation: int = RESPONSE_VALIDATION
    response_options: dict = field(default_factory=dict)
    response_overrides: dict = field(default_factory=dict)
    response_method: str = "cma"
    response_search: dict = field(default_factory=dict)
    paired_attacks: bool = False
    trajectories: bool = False
    curves: bool = False

    def __post_init__(self):
        self._check_names()
        self._check_counts()
        self._normalise_axes()
        self._check_size()
        self._check_iae_window()

    def _check_names(self) -> None:
        if not self.controllers or isinstance(self.controllers, str):
            raise ConfigError("--controllers", "give at least one controller")
        if not self.attacks or isinstance(self.attacks, str):
            raise ConfigError("--attack", "give at least one attack model")
        if len(set(self.controllers)) != len(self.controllers):
            raise ConfigError("--controllers", f"labels must be unique, got {list(self.controllers)}")
        for a in self.attacks:
            V.choice("--attack", a, ATTACKS)
        V.choice("train_attack", self.train_attack, TRAIN_ATTACKS)
        V.choice("--response-method", self.response_method, RESPONSE_METHODS)

    def _check_counts(self) -> None:
        for name, flag, low in (("seeds", "--seeds", 1), ("base_seed", "--seed", 0),
                                ("response_episodes", "--response-episodes", 1),
                                ("response_validation", "response_validation", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):  # a float would reach range() and the keys
                raise ConfigError(flag, f"must be an integer >= {low}, got {v!r}")
        V.seed_count("--seeds", self.seeds)
        V.seed("--seed", self.base_seed)
        V.integer("--response-episodes", self.response_episodes, low=1, high=MAX_RESPONSE_EPISODES)
        V.integer("response_validation", self.response_validation, low=0, high=MAX_RESPONSE_EPISODES)

    def _normalise_axes(self) -> None:
        """Merge repeated axis values (first kept) and replace -0 by 0, checking each value."""
        for b in self.betas:  # first: a team size may be a vector's length
            _check_beta(b)
        for m in self.robots:
            _check_team(m)
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731  (frozen)
        set_("attacks", _unique(self.attacks))
        set_("robots", _unique(self.robots))
        set_("betas", _unique((_no_negative_zero(b) for b in self.betas), beta_label))
        if self.groups is not None:
            for m, b in self.groups:
                _check_team(m)
                _check_beta(b)
            set_("groups", _unique(((m, _no_negative_zero(b)) for m, b in self.groups),
                                   lambda g: (g[0], beta_label(g[1]))))
        if self.attack_bounds is not None:
            set_("attack_bounds", check_bounds(self.attack_bounds))

    def _check_size(self) -> None:
        n = len(self.attacks) * len(self.group_list()) * len(self.bound_list()) * self.seeds * len(self.controllers)
        if n > MAX_CELLS:
            raise ConfigError("--seeds", f"the grid has {n} cells ({len(self.attacks)} attacks x {len(self.group_list())} "
                                         f"(robots, beta) x {len(self.bound_list())} bounds x {self.seeds} seeds x "
                                         f"{len(self.controllers)} controllers); at most {MAX_CELLS} (MAX_CELLS)")

    def _check_iae_window(self) -> None:
        """The IAE integrates from ``metrics.iae_start`` to the end of the run: a start at or
        after ``timing.duration`` leaves no window and every cell's IAE would be 0.  Checked
        for the cells' configuration and, with a best-response attack (whose candidates are
        scored by IAE), for its training runs'.  Values that are not numbers are left to the
        dataclasses, which name them when a cell's problem is built."""
        configs = [("runs", self.config)]
        if RESPONSE in self.attacks and self.response_overrides:
            configs.append(("best-response training runs", merge(self.config, self.response_overrides)))
        for runs, config in configs:
            start, timing = _number(config, "metrics", "iae_start"), _timing(config)
            if start is None or timing is None:
                continue
            MetricSettings(iae_start=start).check_window(timing, runs=runs, sources="--iae-start or [metrics] iae_start; "
                                                                                   "--duration or [timing] duration")

    # ----------------------------------------------------------------- grid
    def group_list(self) -> list[tuple]:
        """(M, beta) pairs in canonical order."""
        if self.groups is not None:
            return [tuple(g) for g in self.groups]
        return [(m, b) for m in self.robots for b in self.betas]

    def backend(self, label: str) -> str:
        return self.backends.get(label, label)

    def bound_list(self) -> list:
        """The attack bounds of the grid (``[None]``: no axis, the configuration's bound)."""
        return [None] if self.attack_bounds is None else list(self.attack_bounds)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self), default=json_default, sort_keys=True))

    def fingerprint(self) -> str:
        """sha256 of the settings that determine the cells' numbers (not the output flags).

        Fields added after a sweep folder was written are left out while they hold their
        defaults, so that such a folder can still be resumed.  A configuration that leaves
        ``metrics.iae_start`` to its default carries the default's value, so that a folder
        written under another default window is not resumed as this sweep."""
        d = self.to_dict()
        d.pop("trajectories")
        d.pop("curves")
        defaults = SweepSpec().to_dict()
        for name in LATER_FIELDS:
            if d[name] == defaults[name]:
                d.pop(name)
        if "iae_start" not in self.config.get("metrics", {}):
            d["iae_start_default"] = MetricSettings().iae_start
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _check_team(m) -> None:
    """A team size of the grid (None: the task's own); the rule is the problem's."""
    if m is None:
        return
    if isinstance(m, bool) or not isinstance(m, int):  # 2.0 would reach the keys as "M2.0"
        raise ConfigError("--robots", f"team sizes must be integers, got {m!r}")
    V.team_size("--robots", m)


def _check_beta(b) -> None:
    """A beta of the grid: a number in [0, 1] or a per-robot vector of them (the rule is the
    attack's, :func:`workbench.validation.probability`)."""
    V.probability("--beta", b)


def check_bounds(bounds) -> tuple:
    """Validate an attack-bound list (ConfigError naming ``--attack-bound``): not empty, every
    value a finite number > 0 or a pair of them.  Repeats (by label) are merged, first kept."""
    field_name = "--attack-bound"
    if isinstance(bounds, (str, bytes)) or not hasattr(bounds, "__len__") or len(bounds) == 0:
        raise ConfigError(field_name, f"give at least one attack bound > 0, got {bounds!r}")
    for b in bounds:
        try:
            arr = np.asarray(b, float)
        except (TypeError, ValueError):
            raise ConfigError(field_name, f"bounds are numbers > 0 (or pairs of them), got {b!r}") from None
        if arr.shape not in ((), (2,)) or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
            raise ConfigError(field_name, f"every bound must be a finite number > 0 (or a pair of them), got {b!r}")
    return _unique(bounds, bound_label)


def iae_start(spec: SweepSpec) -> float:
    """The lower limit of the IAE integral [s] the sweep's cells use (config or default)."""
    return float(spec.config.get("metrics", {}).get("iae_start", MetricSettings().iae_start))


def _timing(config: dict):
    """The Timing of a configuration dictionary, or None when its [timing] table does not build
    one (the cells' dataclasses then name the bad value)."""
    section = config.get("timing", {})
    try:
        return Timing(**section) if isinstance(section, dict) else None
    except (ConfigError, TypeError, ValueError):
        return None


def _number(config: dict, table: str, key: str):
    """``config[table][key]`` as a float, its dataclass default when absent, None when it is not
    a number (the dataclass refuses it when a cell's problem is built)."""
    default = {("metrics", "iae_start"): MetricSettings().iae_start, ("timing", "duration"): Timing().duration}
    section = config.get(table, {})
    value = section.get(key, default[table, key]) if isinstance(section, dict) else default[table, key]
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None

