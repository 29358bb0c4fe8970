r"""Attack sweeps: every controller on a grid of team sizes, attack probabilities, attack
bounds, seeds and attack models, with common random numbers, durable cells and a local or Dask
executor.

Cells and common random numbers
-------------------------------
A *cell* is (controller, M, beta, seed, attack) and, in a sweep with an attack-bound axis, the
attack bound.  The cells that differ only in the controller form a *group*; every controller
of a group gets

* the same initial poses ``problem.initial_state(rng)``,
* the same Bernoulli activation sequence ``draw_activation(rng, beta, n)`` [n, M],
* the same attack policy, and the same child seeds for the attack's and the controller's own
  random draws,

because the group's generator is ``default_rng(SeedSequence(base_seed, spawn_key=h))`` with
``h`` the first 128 bits of ``sha256("attack|M|beta|seed")``: derived from the cell's values,
never from its position in the grid or from which worker runs it.  Adding a beta value to a
sweep therefore leaves the other cells' numbers unchanged.

The attack bound
----------------
``attack_bounds`` (``--attack-bound``) adds the axis ``limits.attack_bound``: each value is a
bound on both channels (or a pair), the defence box stays the configuration's.  The bound is
*not* part of the hashed key: cells that differ only in the bound get the same initial poses,
activations and child seeds, like the controllers of a group, so that a curve against the
bound is a paired comparison; and a sweep without the axis (``attack_bounds = None``: the
configuration's bound) keeps exactly the numbers, cell keys and trained policies it had before
the axis existed.  With the axis, cell keys and training keys carry ``_a<bound>``, and each
training run below is made per bound (with the same generator for every bound, the bound
again being the only difference).

The best-response attack
------------------------
``attack = "best-response"`` gives every controller its own attacker: one
:func:`workbench.adversary.train_best_response` run per (controller label, M, beta, bound),
against that controller built from the cell's back-end and options, for
``response_episodes`` episodes with ``response_validation`` validation episodes per candidate
and the :class:`~workbench.adversary.BestResponseSettings` fields of ``response_options``.  It
is seeded from the base seed and the training key alone (``sha256("best-response|" + key)``),
never from a cell's seed, so all seeds of that (controller, M, beta) face the same frozen
attacker.  The attacker is saved as ``OUT/policies/best-response_<label>_M<M>_b<beta>.npz``
(with ``.json``: training curve, validation scores and the kept candidate; ``.curve.csv``),
reused on ``--resume``, and replayed in the cells like the learned attacker.

The learned attack
------------------
``attack = "learned"`` replays the attacker network of a DSLC training run (the ``trainer``
back-end, default ``dslc``, through the registry and its ``policy_data()``).  One training
run is made per (training team size, training beta) -- by default the cell's own M and beta --
with a generator derived from the base seed alone (not from the cell's seed), so all seeds and
all controllers of that (M, beta) face the same frozen attacker.  The plant is not attacked
during training (``train_attack = "none"``): the attacker is the learner's own maximising
player.  Policies are saved to ``OUT/policies/<key>.npz`` and reused on ``--resume``.  A
controller option whose value is the string ``"@trained"`` is replaced by that policy's path
(deploying a trained defence, e.g. ``{"policy": "@trained", "learn": False}``), and
``"@initial"`` by the path of the weights that training run started from
(``OUT/policies/<key>.initial.npz``: the ``frozen`` row of a deployment study, so that the
table shows what the training added).  With ``attack_policy`` set, that file is the attacker
of every cell and nothing is trained.

Execution
---------
``workers = 1`` runs the cells in this process.  ``workers > 1`` uses a
``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` start method; BLAS and OpenMP are
limited to one thread per worker by setting ``OMP_NUM_THREADS`` and friends in the environment
the workers are started with (they must be set before numpy loads its BLAS, which a worker's
initializer would be too late for).  ``scheduler = "tcp://HOST:PORT"`` submits the same cells
to a ``dask.distributed`` cluster (the ``cluster`` extra); thread limits there are the
cluster's business.  The executor only changes which process computes a cell, never its
numbers: runs.csv is identical with 1 worker, N workers and Dask, except for the two
compute-time columns (:data:`TIMING_COLUMNS`), which are measured wall time.

Durability
----------
The parent process writes every finished cell atomically to ``OUT/cells/<key>.json`` as soon
as it arrives; ``runs.csv`` and the tables are rebuilt from the cell files at the end.
``resume=True`` runs only the cells without a file, so an interrupted sweep (Ctrl-C, kill)
rerun with ``--resume`` ends with the same runs.csv as an uninterrupted one.  A cell that raises
is recorded with ``status = "error"`` and the exception in ``message``, and the sweep goes on.
``OUT/sweep.json`` fingerprints the sweep's settings: without ``--resume`` an ``OUT`` that
already holds cells is an error, and ``--resume`` into an ``OUT`` of a different sweep is an
error too (both name ``--out``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click
import numpy as np

from workbench.adversary import EPISODES as RESPONSE_EPISODES
from workbench.adversary import VALIDATION_EPISODES as RESPONSE_VALIDATION
from workbench.errors import ConfigError
from workbench.io import json_default as _jsonable

#: Columns of runs.csv, in order.
RUN_COLUMNS = ("controller", "robots", "beta", "seed", "attack", "attack_bound", "task", "IAE", "ITAE", "Jc", "completion_time",
               "compute_ms_median", "compute_ms_p90", "status", "diverged_at", "message")
#: Columns of runs.csv taken from the controller's per-run ``summary()`` when it reports them
#: (empty otherwise): the learners' initialisation and weight drift, DRMPC's solve quality.
SUMMARY_COLUMNS = ("init", "drift_actor", "drift_critic", "drift_attacker", "unconverged_fraction",
                   "ascent_gap_median", "ascent_gap_max")
RUN_COLUMNS = RUN_COLUMNS + SUMMARY_COLUMNS
#: Measured wall-time columns: the only ones of runs.csv that differ between repeated sweeps.
TIMING_COLUMNS = ("compute_ms_median", "compute_ms_p90")
#: Environment given to pool workers so that BLAS/OpenMP use one thread each.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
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
#: Trajectory positions are kept in the curve files only up to this team size.
CURVE_MAX_POSES = 20
#: At most this many per-robot rbar_i curves are kept (evenly spaced robots).
CURVE_MAX_ROBOTS = 100


# ---------------------------------------------------------------------------- value parsing
from .options import parse_values  # noqa: E402,F401  (re-exported: part of the sweep API)

def beta_label(beta) -> str:
    """Canonical text of a beta (``%.9g``) or of a per-robot beta vector (joined by ``;``)."""
    if np.ndim(beta) == 0:
        return f"{float(beta):.9g}"
    return ";".join(f"{float(b):.9g}" for b in beta)


def bound_label(bound) -> str:
    """Canonical text of an attack bound: one number when both channels are equal, else ``a;b``."""
    b = np.broadcast_to(np.asarray(bound, float), (2,))
    return f"{b[0]:.9g}" if b[0] == b[1] else ";".join(f"{v:.9g}" for v in b)


def _bound_value(bound) -> list:
    """``limits.attack_bound`` of a bound value (scalar: both channels)."""
    return [float(v) for v in np.broadcast_to(np.asarray(bound, float), (2,))]


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


# ---------------------------------------------------------------------------- the sweep spec
@dataclass(frozen=True)
class SweepSpec:
    """Everything that defines a sweep (its fingerprint); defaults are the ``sweep`` command's.

    Parameters
    ----------
    controllers : tuple of str
        Column labels of the controllers.  A label is a registry name unless ``backends`` maps
        it to one (so one back-end can appear twice with different options).
    robots : tuple of int
        Team sizes M.
    betas : tuple
        Attack probabilities: floats, or per-robot vectors (tuples of M floats).
    seeds : int
        Seeds 0 .. seeds - 1 per (M, beta).
    attacks : tuple of str
        Attack models (``none``, ``signal``, ``linear``, ``learned``).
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
    trajectories: bool = False
    curves: bool = False

    def __post_init__(self):
        if not self.controllers:
            raise ConfigError("--controllers", "give at least one controller")
        if len(set(self.controllers)) != len(self.controllers):
            raise ConfigError("--controllers", f"labels must be unique, got {list(self.controllers)}")
        for a in self.attacks:
            if a not in ATTACKS:
                raise ConfigError("--attack", f"must be one of {', '.join(ATTACKS)}; got {a!r}")
        if not self.attacks:
            raise ConfigError("--attack", "give at least one attack model")
        if self.train_attack not in TRAIN_ATTACKS:
            raise ConfigError("train_attack", f"must be one of {', '.join(TRAIN_ATTACKS)}; got {self.train_attack!r}")
        if not isinstance(self.seeds, int) or self.seeds < 1:
            raise ConfigError("--seeds", f"must be an integer >= 1, got {self.seeds!r}")
        if not isinstance(self.base_seed, int) or self.base_seed < 0:
            raise ConfigError("--seed", f"must be an integer >= 0, got {self.base_seed!r}")
        for m in self.robots:
            if m is not None and (not isinstance(m, int) or m < 1):
                raise ConfigError("--robots", f"team sizes must be integers >= 1, got {m!r}")
        for b in self.betas:
            arr = np.atleast_1d(np.asarray(b, float))
            if arr.size == 0 or not np.all((arr >= 0) & (arr <= 1)):
                raise ConfigError("--beta", f"every beta must be in [0, 1], got {b!r}")
        if self.attack_bounds is not None:
            check_bounds(self.attack_bounds)
        for name, flag, low in (("response_episodes", "--response-episodes", 1),
                                ("response_validation", "response_validation", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(flag, f"must be an integer >= {low}, got {v!r}")

    # ----------------------------------------------------------------- grid
    def group_list(self) -> list[tuple]:
        """(M, beta) pairs in canonical order."""
        if self.groups is not None:
            return [tuple(g) for g in self.groups]
        return [(m, b) for m in self.robots for b in self.betas]

    def backend(self, label: str) -> str:
        return self.backends.get(label, label)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self), default=_jsonable, sort_keys=True))

    def bound_list(self) -> list:
        """The attack bounds of the grid (``[None]``: no axis, the configuration's bound)."""
        return [None] if self.attack_bounds is None else list(self.attack_bounds)

    def fingerprint(self) -> str:
        """sha256 of the settings that determine the cells' numbers (not the output flags).

        Fields added after a sweep folder was written are left out while they hold their
        defaults, so that such a folder can still be resumed."""
        d = self.to_dict()
        d.pop("trajectories")
        d.pop("curves")
        defaults = SweepSpec().to_dict()
        for name in LATER_FIELDS:
            if d[name] == defaults[name]:
                d.pop(name)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


#: SweepSpec fields newer than the first sweep folders (left out of the fingerprint at their defaults).
LATER_FIELDS = ("attack_bounds", "response_episodes", "response_validation", "response_options", "response_overrides")


def check_bounds(bounds) -> tuple:
    """Validate an attack-bound list (ConfigError naming ``--attack-bound``): not empty, every
    value a finite number > 0 or a pair of them, no value twice."""
    field_name = "--attack-bound"
    if isinstance(bounds, (str, bytes)) or not hasattr(bounds, "__len__") or len(bounds) == 0:
        raise ConfigError(field_name, f"give at least one attack bound > 0, got {bounds!r}")
    labels = []
    for b in bounds:
        try:
            arr = np.asarray(b, float)
        except (TypeError, ValueError):
            raise ConfigError(field_name, f"bounds are numbers > 0 (or pairs of them), got {b!r}") from None
        if arr.shape not in ((), (2,)) or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
            raise ConfigError(field_name, f"every bound must be a finite number > 0 (or a pair of them), got {b!r}")
        labels.append(bound_label(arr))
    twice = sorted({lab for lab in labels if labels.count(lab) > 1})
    if twice:
        raise ConfigError(field_name, f"each bound may appear once, got {', '.join(twice)} more than once")
    return tuple(bounds)



def _merge(base: dict, over: dict) -> dict:
    from workbench.config import merge

    return merge(base, over)


def group_seed(base_seed: int, attack: str, robots, beta, seed: int) -> np.random.SeedSequence:
    """SeedSequence of a group: entropy ``base_seed``, spawn key from sha256 of its values."""
    key = f"{attack}|{robots}|{beta_label(beta)}|{seed}"
    return _keyed(base_seed, key)


def _keyed(base_seed: int, key: str) -> np.random.SeedSequence:
    words = np.frombuffer(hashlib.sha256(key.encode()).digest()[:16], dtype="<u4")
    return np.random.SeedSequence(int(base_seed), spawn_key=tuple(int(w) for w in words))


def group_draws(problem, seq: np.random.SeedSequence):
    """The group's common random numbers: initial poses [M, 4], activation [n, M], and the
    generator positioned after them (the source of the attack's and controller's child seeds)."""
    from workbench.attacks import draw_activation

    rng = np.random.default_rng(seq)
    q0 = problem.initial_state(rng)
    act = draw_activation(rng, problem.beta, problem.timing.n_control)
    return q0, act, rng


# ---------------------------------------------------------------------------- planning
def _bound_suffix(bound) -> str:
    return "" if bound is None else f"_a{bound_label(bound).replace(';', '-')}"


@dataclass(frozen=True)
class Cell:
    index: int
    label: str
    backend: str
    robots: object
    beta: object
    seed: int
    attack: str
    train_key: str | None
    #: Attack bound of the cell (None: the configuration's).
    bound: object = None
    #: Key of the cell's best-response attacker (``attack = "best-response"``).
    response_key: str | None = None

    @property
    def key(self) -> str:
        m = "task" if self.robots is None else self.robots
        return _safe(f"{self.attack}_M{m}_b{beta_label(self.beta).replace(';', '-')}{_bound_suffix(self.bound)}"
                     f"_s{self.seed}_{self.label}")


def _train_base(spec: SweepSpec, robots, beta) -> str:
    m = spec.train_robots if spec.train_robots is not None else robots
    b = spec.train_beta if spec.train_beta is not None else beta
    return _safe(f"{spec.trainer}_M{m}_b{beta_label(b).replace(';', '-')}_{spec.train_attack}")


def _train_key(spec: SweepSpec, robots, beta, bound=None) -> str:
    return _train_base(spec, robots, beta) + _safe(_bound_suffix(bound))


def _response_base(label: str, robots, beta) -> str:
    m = "task" if robots is None else robots
    return _safe(f"{RESPONSE}_{label}_M{m}_b{beta_label(beta).replace(';', '-')}")


def _needs_training(spec: SweepSpec, attack: str) -> bool:
    trained_opts = any(v in PLACEHOLDERS for opts in spec.options.values() for v in opts.values())
    return trained_opts or (attack == "learned" and spec.attack_policy is None)


def plan(spec: SweepSpec) -> list[Cell]:
    """All cells in canonical order: attack, then (M, beta) group, then attack bound, then
    seed, then controller."""
    cells = []
    for attack in spec.attacks:
        train = _needs_training(spec, attack)
        for m, beta in spec.group_list():
            for bound in spec.bound_list():
                for seed in range(spec.seeds):
                    for label in spec.controllers:
                        limit = spec.max_robots.get(label)
                        if limit is not None and m is not None and m > limit:
                            continue
                        response = (_response_base(label, m, beta) + _safe(_bound_suffix(bound))
                                    if attack == RESPONSE else None)
                        cells.append(Cell(len(cells), label, spec.backend(label), m, beta, seed, attack,
                                          _train_key(spec, m, beta, bound) if train else None, bound, response))
    return cells


def cell_config(spec: SweepSpec, cell: Cell, policy_path: str | None) -> dict:
    """Configuration dictionary (file layout) of a cell (a best-response cell replays its
    attacker as ``learned``)."""
    attack = {"model": "learned" if cell.attack in REPLAYED else cell.attack, "probability": _beta_value(cell.beta)}
    if cell.attack in REPLAYED:
        attack["policy"] = policy_path or "(not trained yet)"
    over = {"attack": attack}
    if cell.robots is not None:
        over["robots"] = cell.robots
    if cell.bound is not None:
        over["limits"] = {"attack_bound": _bound_value(cell.bound)}
    return _merge(spec.config, over)


def attack_bound_of(spec: SweepSpec, bound) -> list:
    """The attack box [2] a cell with ``bound`` uses (None: the configuration's, or the default)."""
    if bound is not None:
        return _bound_value(bound)
    from workbench.problem import Limits

    return _bound_value(spec.config.get("limits", {}).get("attack_bound", Limits().attack_bound))


def response_config(spec: SweepSpec, cell: Cell) -> dict:
    """Configuration of the best-response training of ``cell``'s (label, M, beta, bound): the
    cell's problem with the plant not attacked by anything else, then ``response_overrides``."""
    over = {"attack": {"model": "none", "probability": _beta_value(cell.beta)}}
    if cell.robots is not None:
        over["robots"] = cell.robots
    if cell.bound is not None:
        over["limits"] = {"attack_bound": _bound_value(cell.bound)}
    return _merge(_merge(spec.config, over), spec.response_overrides)


def _beta_value(beta):
    return float(beta) if np.ndim(beta) == 0 else tuple(float(b) for b in beta)


def train_config(spec: SweepSpec, robots, beta, bound=None) -> dict:
    m = spec.train_robots if spec.train_robots is not None else robots
    b = spec.train_beta if spec.train_beta is not None else beta
    over = {"attack": {"model": spec.train_attack, "probability": _beta_value(b)}}
    if m is not None:
        over["robots"] = m
    if bound is not None:
        over["limits"] = {"attack_bound": _bound_value(bound)}
    return _merge(_merge(spec.config, over), spec.train_overrides)


def _check_keys(backend: str, options: dict, field: str) -> None:
    import inspect

    from solvers.registry import controller_class

    try:
        cls = controller_class(backend)
    except ModuleNotFoundError as exc:
        raise ConfigError(field, f"back-end {backend!r} is not available ({exc.name} is not installed yet)") from None
    allowed = [p.name for p in inspect.signature(cls.__init__).parameters.values() if p.kind is p.KEYWORD_ONLY]
    for key in options:
        if key not in allowed:
            raise ConfigError(f"controller.{backend}.{key}", f"unknown option; allowed: {', '.join(allowed) or 'none'}")
    return cls


def validate(spec: SweepSpec, cells: list[Cell]) -> None:
    """Build every cell's configuration and check every controller's options, before any
    output is written (raises ConfigError)."""
    from workbench import config as wb_config

    base_opts = spec.config.get("controller", {})
    for label in spec.controllers:
        backend = spec.backend(label)
        opts = {**base_opts.get(backend, {}), **spec.options.get(label, {})}
        _check_keys(backend, opts, "--controllers")
        if not any(v in PLACEHOLDERS for v in opts.values()):
            from solvers.registry import make_controller

            make_controller(backend, **opts)  # option values are checked by the constructor
    if any(c.train_key for c in cells):
        cls = _check_keys(spec.trainer, {**base_opts.get(spec.trainer, {}), **spec.train_options}, "--attack")
        if not hasattr(cls, "policy_data"):
            raise ConfigError("--attack", f"trainer {spec.trainer!r} has no policy_data(); it cannot provide a learned attacker")
        if any(v == INITIAL for o in spec.options.values() for v in o.values()) and not hasattr(cls, "initial_policy_data"):
            raise ConfigError("--controllers", f"'{INITIAL}' needs a trainer with initial_policy_data(); "
                                               f"{spec.trainer!r} has none")
    seen = set()
    for c in cells:
        what = (c.attack, c.robots, beta_label(c.beta), None if c.bound is None else bound_label(c.bound))
        if what in seen:
            continue
        seen.add(what)
        wb_config.from_dict(cell_config(spec, c, spec.attack_policy))
        if c.train_key:
            wb_config.from_dict(train_config(spec, c.robots, c.beta, c.bound))
        if c.response_key:
            if not np.any(np.asarray(c.beta, float) > 0):
                raise ConfigError("--beta", f"the {RESPONSE} attack needs beta > 0 (for at least one robot): an attack "
                                            f"that is never active learns nothing; got beta {beta_label(c.beta)}")
            wb_config.from_dict(response_config(spec, c))
    if any(c.response_key for c in cells):
        response_settings(spec)
    if spec.attack_policy is not None:
        from workbench.policy import load_policy

        load_policy(spec.attack_policy, "--attack-policy")


def response_settings(spec: SweepSpec):
    """The :class:`~workbench.adversary.BestResponseSettings` of ``spec.response_options``
    (unknown keys are a ConfigError naming them)."""
    from dataclasses import fields

    from workbench.adversary import BestResponseSettings

    allowed = [f.name for f in fields(BestResponseSettings)]
    for key in spec.response_options:
        if key not in allowed:
            raise ConfigError(f"response_options.{key}", f"unknown option; allowed: {', '.join(allowed)}")
    return BestResponseSettings(**spec.response_options)


# ---------------------------------------------------------------------------- work units
def _init_worker() -> None:
    """Pool initializer: one BLAS thread (threadpoolctl if present; the env is already set)."""
    os.environ.update(WORKER_ENV)
    _watch_parent()
    try:  # optional: limits a BLAS that was loaded despite the environment
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def _watch_parent() -> None:
    """Exit when the sweep process dies (a SIGKILL'd parent would otherwise leave idle
    pool workers behind, blocked on their call queue)."""
    import threading

    parent = os.getppid()

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def execute(job: dict) -> dict:
    """Run one job (a cell or a training run) from plain data; never raises."""
    started = time.perf_counter()
    try:
        run = {"train": _run_train, "respond": _run_response, "cell": _run_cell}[job["kind"]]
        out = run(job)
        out.setdefault("status", "ok")
    except Exception as exc:  # a failing cell is recorded, the sweep goes on
        out = {"status": "error", "message": f"{type(exc).__name__}: {exc}".replace("\n", " "),
               "traceback": traceback.format_exc()}
    out["key"] = job["key"]
    out["kind"] = job["kind"]
    out["wall_s"] = time.perf_counter() - started
    return out


def initial_path(policy_path: str) -> str:
    """Where the initial weights of the trained policy ``policy_path`` are saved."""
    return str(Path(policy_path).with_suffix("")) + ".initial.npz"


def _resolve(opts: dict, policy_path: str | None) -> dict:
    if any(v in PLACEHOLDERS for v in opts.values()) and policy_path is None:
        raise RuntimeError("option '@trained' or '@initial' used but no trained policy is available")
    paths = {TRAINED: policy_path, INITIAL: initial_path(policy_path) if policy_path else None}
    return {k: (paths[v] if isinstance(v, str) and v in paths else v) for k, v in opts.items()}


def _registry_entry(name: str) -> list:
    """(module, class, defaults) of a registry name, shipped with each job so that back-ends
    registered at run time (``registry.register``) exist in spawned and Dask workers too."""
    from solvers import registry

    module, cls, defaults = registry.entry(name)
    return [module, cls, defaults]


def _make(job: dict):
    from solvers import registry

    entry = job.get("registry")
    known = job["backend"] in registry.available()
    if entry is not None and (not known or list(registry.entry(job["backend"])[0:2]) != entry[0:2]):
        registry.register(job["backend"], entry[0], entry[1], **entry[2])
    return registry.make_controller


def _run_cell(job: dict) -> dict:
    from workbench import config as wb_config
    from workbench.attacks import make_attack
    from workbench.metrics import evaluate
    from workbench.simulator import Simulator

    if job.get("train_error"):
        raise RuntimeError(f"training failed: {job['train_error']}")
    make_controller = _make(job)
    cfg = wb_config.from_dict(job["config"])
    problem = cfg.problem
    opts = _resolve({**cfg.controller_options.get(job["backend"], {}), **job["options"]}, job.get("policy"))
    ctrl = make_controller(job["backend"], **opts)
    attack = make_attack(problem.attack)
    seq = np.random.SeedSequence(job["entropy"], spawn_key=tuple(job["spawn_key"]))
    q0, act, rng = group_draws(problem, seq)
    traj = Simulator(problem, ctrl, attack).run(rng, initial_state=q0, activation=act)
    m = evaluate(traj, cfg.metrics)
    out = {"robots": problem.robots, "task": problem.task.kind, "IAE": m.iae, "ITAE": m.itae, "Jc": m.jc,
           "completion_time": m.completion_time, "compute_ms_median": m.compute_ms_median,
           "compute_ms_p90": m.compute_ms_p90, "status": m.status, "diverged_at": m.diverged_at,
           "message": traj.reason, "extra": {k: v for k, v in m.extra.items()}}
    if job.get("trajectories"):
        out["trajectory_csv"] = traj.to_pandas().to_csv(index=False, float_format="%.9g")
    if job.get("curves"):
        out["curves"] = _curves(traj, problem)
    return out


def _curves(traj, problem) -> dict:
    """J_p(t), rbar_i(t) (a subset of robots plus mean and max over all) and, for small teams,
    the poses: what the figures need, without the full trajectory."""
    from workbench.metrics import cost_to_go, running_cost

    rbar = running_cost(traj, problem)                                              # [n, M]
    m = traj.robots
    sel = np.unique(np.linspace(0, m - 1, min(m, CURVE_MAX_ROBOTS)).astype(int))
    out = {"t": traj.t, "Jp": cost_to_go(traj), "rbar": rbar[:, sel].astype(np.float32), "rbar_robots": sel,
           "rbar_mean": rbar.mean(axis=1) if m else rbar[:, :0], "rbar_max": rbar.max(axis=1) if rbar.size else rbar[:, 0],
           "q_ref": traj.q_ref, "status": np.array(traj.status)}
    if m <= CURVE_MAX_POSES:
        out["q"] = traj.q
    return out


def _run_train(job: dict) -> dict:
    from workbench import config as wb_config
    from workbench.metrics import evaluate
    from workbench.simulator import Simulator

    make_controller = _make(job)
    cfg = wb_config.from_dict(job["config"])
    opts = {**cfg.controller_options.get(job["backend"], {}), **job["options"]}
    ctrl = make_controller(job["backend"], **opts)
    seq = np.random.SeedSequence(job["entropy"], spawn_key=tuple(job["spawn_key"]))
    traj = Simulator(cfg.problem, ctrl).run(np.random.default_rng(seq))
    m = evaluate(traj, cfg.metrics)
    out = {"policy": ctrl.policy_data(), "metrics": {k: v for k, v in m.to_dict().items() if not isinstance(v, dict)}}
    if hasattr(ctrl, "initial_policy_data"):
        out["initial_policy"] = ctrl.initial_policy_data()
    return out


def _run_response(job: dict) -> dict:
    """Train one best-response attacker against the job's defender (see the module docstring)."""
    from workbench import config as wb_config
    from workbench.adversary import BestResponseSettings, attacker_policy, train_best_response

    if job.get("train_error"):
        raise RuntimeError(f"training of the defender's policy failed: {job['train_error']}")
    make_controller = _make(job)
    cfg = wb_config.from_dict(job["config"])
    opts = _resolve({**cfg.controller_options.get(job["backend"], {}), **job["options"]}, job.get("policy"))
    defender = make_controller(job["backend"], **opts)
    result = train_best_response(cfg.problem, defender, episodes=job["episodes"], seed=job["seed"],
                                 settings=BestResponseSettings(**job["settings"]), validation=job["validation"],
                                 metrics=cfg.metrics)
    record = {"label": job["label"], "backend": job["backend"], "options": opts}
    data = attacker_policy(result, defender=record, seed=job["seed"], command="sweep")
    return {"policy": data, "curve": result.to_pandas().to_dict("records"), "selection": result.selection,
            "prediction": result.prediction}


# ---------------------------------------------------------------------------- executors
class _EnvPatch:
    """Temporarily set environment variables (restored on exit)."""

    def __init__(self, env: dict):
        self.env, self.saved = env, {}

    def __enter__(self):
        self.saved = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: Default time [s] allowed for connecting to a Dask scheduler before ``--scheduler`` is an error.
SCHEDULER_TIMEOUT = 5.0


def connect(scheduler: str, timeout: float = SCHEDULER_TIMEOUT):
    """A ``dask.distributed.Client`` of ``scheduler``, or a ConfigError naming ``--scheduler``
    (missing dask, malformed address, or no answer within ``timeout`` seconds)."""
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not (0 < timeout < math.inf):
        raise ConfigError("--scheduler-timeout", f"must be a finite number of seconds > 0, got {timeout!r}")
    try:
        from dask.distributed import Client
    except ImportError:
        raise ConfigError("--scheduler", "needs dask.distributed (pip install 'dslc-workbench[cluster]')") from None
    try:
        return Client(scheduler, timeout=f"{float(timeout)}s")
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = str(exc).replace("\n", " ") or type(exc).__name__
        raise ConfigError("--scheduler", f"cannot connect to {scheduler} within {timeout:g} s: {reason}") from None


def _results(jobs: list[dict], workers: int, scheduler: str | None, client=None):
    """Yield ``execute(job)`` for every job, in completion order (on ``client`` if given)."""
    if not jobs:
        return
    if scheduler is not None or client is not None:
        from dask.distributed import as_completed

        own = client is None
        if own:
            client = connect(scheduler)
        try:
            futures = client.map(execute, jobs, key=[f"{j['kind']}-{j['key']}" for j in jobs], pure=False)
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            if own:
                client.close()
        return
    if workers <= 1:
        for job in jobs:
            yield execute(job)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed as cf_completed

    with _EnvPatch(WORKER_ENV):
        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker)
        try:
            futures = [pool.submit(execute, job) for job in jobs]
            for fut in cf_completed(futures):
                yield fut.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


# ---------------------------------------------------------------------------- the sweep
@dataclass
class SweepResult:
    """What :func:`run_sweep` returns: the output folder, the rows of runs.csv (canonical
    order) and how many cells ran in this invocation."""

    out: Path
    rows: list
    ran: int
    counts: dict


def _prepare(spec: SweepSpec, out: Path, resume: bool) -> None:
    meta = out / "sweep.json"
    cells_dir = out / "cells"
    has_cells = cells_dir.is_dir() and any(cells_dir.glob("*.json"))
    if meta.exists():
        try:
            old = json.loads(meta.read_text())["fingerprint"]
        except (OSError, ValueError, KeyError):
            raise ConfigError("--out", f"{meta} is unreadable; choose another folder") from None
        if old != spec.fingerprint():
            raise ConfigError("--out", f"{out} holds a different sweep (other settings); choose another folder")
        if has_cells and not resume:
            raise ConfigError("--out", f"{out} already holds cells of this sweep; pass --resume to finish it or choose another folder")
    elif has_cells:
        raise ConfigError("--out", f"{out} holds cells but no sweep.json; choose another folder")
    elif out.exists() and any(out.iterdir()) and not resume:
        raise ConfigError("--out", f"{out} is not empty; choose a new or empty folder")


def _load_cell(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(), object_hook=_from_strict)
    except (OSError, ValueError):
        return None  # torn or foreign file: the cell is run again


#: Tag of a non-finite float in the sweep's JSON files (strict JSON has no inf or NaN).
_FLOAT_TAG = "$float"


def strict_json(obj):
    """``obj`` with every non-finite float replaced by ``{"$float": "inf" | "-inf" | "nan"}``, so
    that the cell and policy records are strict JSON and a diverged run's ``inf`` survives a
    reload (:func:`_load_cell`)."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return {_FLOAT_TAG: "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")}
    return obj


def _from_strict(obj: dict):
    if len(obj) == 1 and _FLOAT_TAG in obj:
        return float(obj[_FLOAT_TAG])
    return obj


def response_seed(base_seed: int, key: str) -> int:
    """The integer seed of the best response of training key ``key`` (without the bound)."""
    return int(_keyed(base_seed, f"{RESPONSE}|{key}").generate_state(1, np.uint64)[0])


def _save_response(pol_dir: Path, res: dict) -> None:
    """A trained best response: its record and curve first, the policy last (its presence
    means all three are there)."""
    import pandas as pd

    from workbench.io import atomic_write_json, atomic_write_text

    from . import tables

    key = res["key"]
    atomic_write_json(pol_dir / f"{key}.json", strict_json({"selection": res["selection"], "prediction": res["prediction"],
                                                            "curve": res["curve"], "wall_s": res["wall_s"]}))
    curve = pd.DataFrame(res["curve"], columns=["episode", "IAE", "Jc", "status"])
    atomic_write_text(pol_dir / f"{key}.curve.csv", tables.to_csv_text(curve))
    res["policy"].save(pol_dir / f"{key}.npz")


def response_record(out, key: str) -> dict | None:
    """The ``.json`` record of the best response ``key`` in sweep folder ``out`` (None if absent)."""
    path = Path(out) / "policies" / f"{key}.json"
    return _load_cell(path) if path.exists() else None


def run_sweep(spec: SweepSpec, out, *, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, quiet: bool = False, progress: bool = True, command: str = "sweep",
              scheduler_timeout: float = SCHEDULER_TIMEOUT, _interrupt_after: int | None = None) -> SweepResult:
    """Run (or finish, with ``resume``) the sweep ``spec`` into the folder ``out``.

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder (created).  See the module docstring for what it holds.
    workers : int, optional
        Local worker processes (default ``os.cpu_count()``; 1 = in this process).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler; overrides ``workers``.
    scheduler_timeout : float
        Seconds allowed for connecting to ``scheduler`` (default :data:`SCHEDULER_TIMEOUT`);
        the connection is made before anything is written to ``out``.
    resume : bool
        Run only the cells without a cell file.
    quiet : bool
        Plain log lines instead of a progress bar; ``progress=False`` silences both.
    _interrupt_after : int, optional
        Test hook: raise KeyboardInterrupt after that many cells were persisted (a simulated
        Ctrl-C or kill).

    Returns
    -------
    SweepResult
    """
    from . import options as O

    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {workers}")
    cells = plan(spec)
    validate(spec, cells)
    out = Path(out)
    O.check_out_writable(out)
    _prepare(spec, out, resume)
    # Connect before anything is created under out: an unreachable scheduler leaves no trace.
    client = connect(scheduler, scheduler_timeout) if scheduler is not None else None
    try:
        return _run_sweep(spec, out, cells, workers, scheduler, client, resume, quiet, progress, command,
                          _interrupt_after)
    finally:
        if client is not None:
            client.close()


def _run_sweep(spec, out, cells, workers, scheduler, client, resume, quiet, progress, command, _interrupt_after):
    """The body of :func:`run_sweep` once everything is validated (and the client connected)."""
    from workbench.io import atomic_write_json, atomic_write_text

    from . import options as O
    from . import provenance

    started = provenance.now()
    out = O.prepare_out_dir(out)
    cells_dir = out / "cells"
    cells_dir.mkdir(exist_ok=True)
    atomic_write_json(out / "sweep.json", {"fingerprint": spec.fingerprint(), "spec": spec.to_dict()})
    log = _Reporter(len(cells), quiet, progress)

    # 1. learned attackers / trained policies (once per training key, reused on resume), then
    #    best responses (once per response key); a best response whose defender deploys a
    #    trained policy ('@trained', '@initial') waits for that training.
    policies: dict[str, str] = {}
    responses: dict[str, str] = {}
    train_errors: dict[str, str] = {}
    if spec.attack_policy is not None:
        policy_for = {c.key: str(Path(spec.attack_policy).resolve()) for c in cells if c.attack == "learned"}
    else:
        policy_for = {}
    train_jobs, response_jobs = [], []
    pol_dir = out / "policies"
    need_initial = any(v == INITIAL for opts in spec.options.values() for v in opts.values())
    for c in cells:
        if c.train_key and c.train_key not in policies:
            path = (pol_dir / f"{c.train_key}.npz").resolve()
            policies[c.train_key] = str(path)
            if not path.exists() or (need_initial and not Path(initial_path(str(path))).exists()):
                # the bound is not in the seed's key: every bound trains from the same draws
                seq = _keyed(spec.base_seed, f"train|{_train_base(spec, c.robots, c.beta)}")
                train_jobs.append({"kind": "train", "key": c.train_key, "backend": spec.trainer,
                                   "registry": _registry_entry(spec.trainer),
                                   "options": spec.train_options, "config": train_config(spec, c.robots, c.beta, c.bound),
                                   "entropy": seq.entropy, "spawn_key": list(seq.spawn_key)})
    if any(c.response_key for c in cells):
        settings = response_settings(spec).to_dict()
    for c in cells:
        if c.response_key and c.response_key not in responses:
            path = (pol_dir / f"{c.response_key}.npz").resolve()
            responses[c.response_key] = str(path)
            if not path.exists():
                response_jobs.append({"kind": "respond", "key": c.response_key, "label": c.label, "backend": c.backend,
                                      "registry": _registry_entry(c.backend), "options": spec.options.get(c.label, {}),
                                      "train_key": c.train_key, "config": response_config(spec, c),
                                      "settings": settings, "episodes": spec.response_episodes,
                                      "validation": spec.response_validation,
                                      "seed": response_seed(spec.base_seed, _response_base(c.label, c.robots, c.beta))})
    waiting = [j for j in response_jobs if j["train_key"]]
    first = train_jobs + [j for j in response_jobs if not j["train_key"]]
    if first or waiting:
        pol_dir.mkdir(exist_ok=True)
    for batch in (first, waiting):
        if not batch:
            continue
        for job in batch:
            if job["kind"] == "respond" and job["train_key"]:
                job["policy"] = policies[job["train_key"]]
                job["train_error"] = train_errors.get(job["train_key"])
        kinds = sum(j["kind"] == "train" for j in batch), sum(j["kind"] == "respond" for j in batch)
        log.line(", ".join(text for n, text in ((kinds[0], f"training {kinds[0]} policies with {spec.trainer} "
                                                           "(learned attacker)"),
                                                (kinds[1], f"training {kinds[1]} best-response attackers")) if n))
        for res in _results(batch, workers, scheduler, client):
            if res.get("status") == "error":
                train_errors[res["key"]] = res["message"]
                log.line(f"training {res['key']} failed: {res['message']}")
                continue
            if res["kind"] == "respond":
                _save_response(pol_dir, res)
            else:
                if "initial_policy" in res:  # first: the trained file's presence means both are done
                    res["initial_policy"].save(initial_path(str(pol_dir / f"{res['key']}.npz")))
                res["policy"].save(pol_dir / f"{res['key']}.npz")
                atomic_write_json(pol_dir / f"{res['key']}.json",
                                  strict_json({"metrics": res["metrics"], "wall_s": res["wall_s"]}))
            log.line(f"trained {res['key']} in {res['wall_s']:.1f} s")

    # 2. cells
    done = {}
    for c in cells:
        path = cells_dir / f"{c.key}.json"
        rec = _load_cell(path) if path.exists() else None
        if rec is not None and resume:
            done[c.key] = rec
    jobs = []
    by_key = {c.key: c for c in cells}
    for c in cells:
        if c.key in done:
            continue
        policy = policy_for.get(c.key) or (policies.get(c.train_key) if c.train_key else None)
        attacker = responses[c.response_key] if c.response_key else policy
        seq = group_seed(spec.base_seed, c.attack, c.robots, c.beta, c.seed)
        failed = [f"{what} {key}: {train_errors[key]}" for what, key in
                  (("policy", c.train_key), ("best response", c.response_key)) if key in train_errors]
        jobs.append({"kind": "cell", "key": c.key, "backend": c.backend, "registry": _registry_entry(c.backend),
                     "options": spec.options.get(c.label, {}),
                     "config": cell_config(spec, c, attacker), "policy": policy,
                     "train_error": "; ".join(failed) or None,
                     "entropy": seq.entropy, "spawn_key": list(seq.spawn_key),
                     "trajectories": spec.trajectories, "curves": spec.curves})
    log.start(len(done))
    ran = 0
    try:
        for res in _results(jobs, workers, scheduler, client):
            c = by_key[res["key"]]
            rec = _record(c, res, spec)
            if "trajectory_csv" in res:
                (out / "trajectories").mkdir(exist_ok=True)
                atomic_write_text(out / "trajectories" / f"{c.key}.csv", res["trajectory_csv"])
            if "curves" in res:
                from workbench.io import atomic_savez

                (out / "curves").mkdir(exist_ok=True)
                atomic_savez(out / "curves" / f"{c.key}.npz", **res["curves"])
            # The cell file is written last: its presence means the cell and its extras are done.
            atomic_write_json(cells_dir / f"{c.key}.json", strict_json(rec))
            done[c.key] = rec
            ran += 1
            log.step(c, rec)
            if _interrupt_after is not None and ran >= _interrupt_after:
                raise KeyboardInterrupt
    finally:
        log.close()

    # 3. runs.csv, tables, manifest
    rows = [_row(done[c.key]) for c in cells]
    write_outputs(rows, out)
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "diverged", "error")}
    manifest = {"command": command, "spec": spec.to_dict(), "fingerprint": spec.fingerprint(), "cells": len(cells),
                "iae_start": iae_start(spec),
                "ran_this_invocation": ran, "resumed": bool(resume), "counts": counts,
                "seeds": {"base_seed": spec.base_seed, "seeds": list(range(spec.seeds)),
                          "derivation": "SeedSequence(base_seed, spawn_key=sha256('attack|M|beta|seed')[:16 bytes] as 4 uint32)",
                          "attack_bound": "not in the key: cells that differ only in the bound share their draws",
                          "training": "SeedSequence(base_seed, spawn_key=sha256('train|' + key without the bound))",
                          "best_response": "seed = first uint64 of SeedSequence(base_seed, spawn_key="
                                           "sha256('best-response|' + key without the bound))"},
                "policies": {k: str(Path(v).relative_to(out.resolve())) if Path(v).is_relative_to(out.resolve()) else v
                             for k, v in {**policies, **responses}.items()},
                "executor": {"workers": workers, "scheduler": scheduler, "worker_env": WORKER_ENV},
                "non_deterministic_columns": list(TIMING_COLUMNS),
                "started": started, "finished": provenance.now(), **provenance.provenance()}
    atomic_write_json(out / "manifest.json", manifest)
    return SweepResult(out, rows, ran, counts)


def iae_start(spec: SweepSpec) -> float:
    """The lower limit of the IAE integral [s] the sweep's cells use (config or default)."""
    from workbench.metrics import MetricSettings

    return float(spec.config.get("metrics", {}).get("iae_start", MetricSettings().iae_start))


def _record(c: Cell, res: dict, spec: SweepSpec) -> dict:
    rec = {"index": c.index, "key": c.key, "controller": c.label, "backend": c.backend, "robots": c.robots,
           "beta": beta_label(c.beta), "seed": c.seed, "attack": c.attack,
           "attack_bound": bound_label(attack_bound_of(spec, c.bound)),
           "task": spec.config.get("task", {}).get("kind", "formation")}
    nan = math.nan
    base = {"IAE": nan, "ITAE": nan, "Jc": nan, "completion_time": nan, "compute_ms_median": nan,
            "compute_ms_p90": nan, "diverged_at": nan, "message": ""}
    rec.update(base)
    rec.update({k: v for k, v in res.items() if k not in ("trajectory_csv", "curves", "kind", "key")})
    return rec


def _row(rec: dict) -> dict:
    extra = rec.get("extra") or {}
    # summary columns a controller does not report are empty: "" (text) or NaN (numbers, so
    # that the column stays numeric and is written %.9g like the others)
    missing = {k: ("" if k == "init" else math.nan) for k in SUMMARY_COLUMNS}
    return {k: rec.get(k, extra.get(k, missing.get(k))) for k in RUN_COLUMNS}


def write_outputs(rows: list[dict], out: Path) -> None:
    """runs.csv, table_performance.csv and compute_time.csv from the rows (canonical order)."""
    import pandas as pd

    from workbench.io import atomic_write_text

    from . import tables

    frame = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    atomic_write_text(out / "runs.csv", tables.to_csv_text(frame))
    atomic_write_text(out / "table_performance.csv", tables.to_csv_text(tables.performance_table(rows)))
    atomic_write_text(out / "compute_time.csv", tables.to_csv_text(tables.compute_time_table(rows)))


class _Reporter:
    """tqdm bar (cells done / total, ETA) or plain log lines (``quiet``)."""

    def __init__(self, total: int, quiet: bool, enabled: bool):
        self.total, self.quiet, self.enabled = total, quiet, enabled
        self.bar, self.count = None, 0

    def line(self, text: str) -> None:
        if self.enabled:
            if self.bar is not None:
                self.bar.write(text)
            else:
                click.echo(text, err=True)

    def start(self, already: int) -> None:
        self.count = already
        if not self.enabled:
            return
        if self.quiet:
            click.echo(f"{already}/{self.total} cells already done", err=True)
        else:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=already, unit="cell", desc="sweep", dynamic_ncols=True)

    def step(self, cell: Cell, rec: dict) -> None:
        self.count += 1
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(1)
            if rec["status"] == "error":
                self.bar.write(f"cell {cell.key}: error: {rec['message']}")
        else:
            click.echo(f"[{self.count}/{self.total}] {cell.key}: {rec['status']}"
                       + (f" ({rec['message']})" if rec["status"] == "error" else ""), err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------------- CLI
def learner_options(labels, backends: dict, init: str | None) -> dict:
    """``{label: {"init": init}}`` for every label whose back-end takes an ``init`` option
    (the learners and ``frozen``); a ConfigError naming ``--init`` if none does."""
    if init is None:
        return {}
    import inspect

    from solvers.registry import controller_class

    out = {}
    for label in labels:
        try:
            cls = controller_class(backends.get(label, label))
        except ConfigError:
            continue  # an unknown name is reported by validate(), naming --controllers
        if "init" in inspect.signature(cls.__init__).parameters:
            out[label] = {"init": init}
    if not out:
        raise ConfigError("--init", f"none of the controllers {', '.join(labels)} takes an initialisation "
                                    f"(dslc, drhrl and frozen do)")
    return out


def spec_from_flags(*, controllers: str, robots: str, beta: str, seeds: int, attack: str, config_path=None,
                    task=None, preset=None, reference=None, duration=None, seed=None, attack_policy=None,
                    trajectories: bool = False, train_duration=None, init: str | None = None,
                    iae_start: float | None = None, attack_bound: str | None = None,
                    response_episodes: int | None = None) -> SweepSpec:
    """The sweep of the ``sweep`` command's flags (validated)."""
    from workbench import config as wb_config

    from . import options as O

    base = wb_config.read_toml(config_path) if config_path is not None else {}
    base = _merge(base, O.overrides(task=task, preset=preset, reference=reference, duration=duration))
    if iae_start is not None:
        base = _merge(base, {"metrics": {"iae_start": iae_start}})
    base.pop("robots", None)  # the sweep sets robots and the attack per cell
    if "attack" in base:
        base["attack"] = {k: v for k, v in base["attack"].items() if k not in ("model", "probability", "policy")}
        if not base["attack"]:
            base.pop("attack")
    base_seed = int(base.pop("seed", 0)) if seed is None else int(seed)
    labels = tuple(s.strip() for s in controllers.split(",") if s.strip())
    fixed = base.get("task", {}).get("kind") in ("affine", "containment")
    team = (None,) if fixed and robots is None else parse_values(robots or "2", "--robots", integer=True)
    betas = parse_values(beta, "--beta")
    attacks = tuple(s.strip() for s in attack.split(",") if s.strip())
    train = {"timing": {"duration": train_duration}} if train_duration is not None else {}
    bounds = None if attack_bound is None else check_bounds(parse_values(attack_bound, "--attack-bound"))
    if "limits" in base and bounds is not None:  # the axis sets the attack box; the file keeps the rest
        base["limits"] = {k: v for k, v in base["limits"].items() if k != "attack_bound"}
    extra = {} if response_episodes is None else {"response_episodes": response_episodes}
    return SweepSpec(controllers=labels, robots=team, betas=betas, seeds=seeds, attacks=attacks, config=base,
                     base_seed=base_seed, attack_policy=attack_policy, trajectories=trajectories,
                     train_overrides=train, response_overrides=train, options=learner_options(labels, {}, init),
                     attack_bounds=bounds, **extra)


@click.command("sweep")
@click.option("--controllers", default="lqr", show_default=True, help="Comma list of back-ends (registry names).")
@click.option("--robots", default=None, help="Team sizes: comma list or start:stop:step (default 2; fixed by affine/containment).")
@click.option("--beta", default="0", show_default=True, help="Attack probabilities: comma list or start:stop:step (stop included).")
@click.option("--seeds", type=int, default=1, show_default=True, help="Seeds 0..N-1 per (robots, beta).")
@click.option("--attack", default="none", show_default=True,
              help="Attack model(s): none, signal, linear, learned (the DSLC-trained attacker), best-response "
                   "(an attacker trained against each controller) (comma list).")
@click.option("--attack-bound", default=None,
              help="Attack bounds |u_a| <= b on both channels: comma list or start:stop:step, each > 0 "
                   "(default: the config's limits.attack_bound; the defence box stays the config's).")
@click.option("--response-episodes", type=int, default=None,
              help=f"Training episodes of each best-response attacker (default {RESPONSE_EPISODES}).")
@click.option("--attack-policy", type=click.Path(dir_okay=False), default=None,
              help="Policy .npz replayed as the learned attacker (instead of training one per robots x beta).")
@click.option("--train-duration", type=float, default=None,
              help="Simulated time of each training run [s] (learned attack) and best-response episode.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML configuration file (robots and attack are set per cell).")
@click.option("--task", type=click.Choice(["formation", "affine", "containment"]), default=None, help="Cooperative task.")
@click.option("--preset", type=click.Choice(["paper", "consistent"]), default=None, help="Cost weights.")
@click.option("--reference", default=None, help="Reference trajectory kind.")
@click.option("--duration", type=float, default=None, help="Simulated time t_sim [s].")
@click.option("--init", "init", default=None,
              help="Initial weights of the learners and frozen: certificate (default), nominal, random, zeros.")
@click.option("--iae-start", type=float, default=None,
              help="Lower limit of the IAE integral [s] (default: the config's metrics.iae_start, 1 s).")
@click.option("--seed", type=int, default=None, help="Base seed of every cell's SeedSequence (default: the config's, 0).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder, e.g. results/NAME.")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: number of cores; 1 = in-process).")
@click.option("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT (instead of local workers).")
@click.option("--scheduler-timeout", type=float, default=SCHEDULER_TIMEOUT, show_default=True,
              help="Seconds allowed for connecting to --scheduler (checked before anything is written).")
@click.option("--resume", is_flag=True, help="Run only the cells missing from --out.")
@click.option("--trajectories", is_flag=True, help="Also write trajectories/<cell>.csv.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of a progress bar.")
def sweep(controllers, robots, beta, seeds, attack, attack_bound, response_episodes, attack_policy, train_duration,
          config_path, task, preset, reference, duration, init, iae_start, seed, out, workers, scheduler,
          scheduler_timeout, resume, trajectories, quiet):
    """Run every controller on every (robots, beta, attack bound, seed, attack) cell with common
    random numbers and write runs.csv, table_performance.csv, compute_time.csv and manifest.json
    to OUT."""
    spec = spec_from_flags(controllers=controllers, robots=robots, beta=beta, seeds=seeds, attack=attack,
                           config_path=config_path, task=task, preset=preset, reference=reference, duration=duration,
                           seed=seed, attack_policy=attack_policy, trajectories=trajectories,
                           train_duration=train_duration, init=init, iae_start=iae_start, attack_bound=attack_bound,
                           response_episodes=response_episodes)
    result = run_sweep(spec, out, workers=workers, scheduler=scheduler, resume=resume, quiet=quiet,
                       scheduler_timeout=scheduler_timeout)
    c = result.counts
    click.echo(f"{len(result.rows)} runs ({c['ok']} ok, {c['diverged']} diverged, {c['error']} error; "
               f"{result.ran} run now) -> {result.out}")
