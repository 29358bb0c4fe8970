"""The cells of a sweep: their keys, their common random numbers and their configurations.

A cell's generator is ``default_rng(SeedSequence(base_seed, spawn_key=h))`` with ``h`` the
first 128 bits of ``sha256("attack|M|beta|seed")``: derived from the cell's values, never from
its position in the grid or from the worker that runs it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.attacks import draw_activation
from workbench.config import merge
from workbench.problem import Limits

from .spec import (INITIAL, PLACEHOLDERS, RESPONSE, REPLAYED, SweepSpec, beta_label, beta_value, bound_label,
                   bound_value, safe)


# ---------------------------------------------------------------------------- seeds
def keyed(base_seed: int, key: str) -> np.random.SeedSequence:
    """SeedSequence of entropy ``base_seed`` and spawn key the first 16 bytes of sha256(key)."""
    words = np.frombuffer(hashlib.sha256(key.encode()).digest()[:16], dtype="<u4")
    return np.random.SeedSequence(int(base_seed), spawn_key=tuple(int(w) for w in words))


def group_seed(base_seed: int, attack: str, robots, beta, seed: int) -> np.random.SeedSequence:
    """SeedSequence of a group: entropy ``base_seed``, spawn key from sha256 of its values."""
    return keyed(base_seed, f"{attack}|{robots}|{beta_label(beta)}|{seed}")


#: The attack part of a group's key when the sweep pairs its attacks (``paired_attacks``).
PAIRED = "paired"


def cell_seed(spec: SweepSpec, cell) -> np.random.SeedSequence:
    """The SeedSequence of ``cell``'s group: :func:`group_seed` of its attack, or, when the
    sweep pairs its attacks, of :data:`PAIRED`, so that every attack of a (robots, beta, seed)
    meets the same initial poses and activations (common random numbers across attacks)."""
    return group_seed(spec.base_seed, PAIRED if spec.paired_attacks else cell.attack, cell.robots, cell.beta, cell.seed)


def response_seed(base_seed: int, key: str) -> int:
    """The integer seed of the best response of training key ``key`` (without the bound)."""
    return int(keyed(base_seed, f"{RESPONSE}|{key}").generate_state(1, np.uint64)[0])


def group_draws(problem, seq: np.random.SeedSequence):
    """The group's common random numbers: initial poses [M, 4], activation [n, M], and the
    generator positioned after them (the source of the attack's and controller's child seeds)."""
    rng = np.random.default_rng(seq)
    q0 = problem.initial_state(rng)
    act = draw_activation(rng, problem.beta, problem.timing.n_control)
    return q0, act, rng


# ---------------------------------------------------------------------------- keys
def bound_suffix(bound) -> str:
    return "" if bound is None else f"_a{bound_label(bound).replace(';', '-')}"


@dataclass(frozen=True)
class Cell:
    """One run of a sweep: controller ``label`` (back-end ``backend``) on (robots, beta, seed,
    attack, bound), with the keys of the trained policy and best response it needs."""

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
        return safe(f"{self.attack}_M{m}_b{key_beta(self.beta)}{bound_suffix(self.bound)}"
                    f"_s{self.seed}_{self.label}")


#: Longest beta label written into a cell key as it is; longer ones (per-robot vectors of
#: large teams) are replaced by a hash, so that file names stay within the file system's limit.
KEY_BETA_CHARS = 48


def key_beta(beta) -> str:
    """The beta part of a cell key: the label (``;`` -> ``-``), or ``v`` + 16 hex digits of its
    sha256 when it is longer than :data:`KEY_BETA_CHARS` (the record keeps the full beta)."""
    label = beta_label(beta).replace(";", "-")
    if len(label) <= KEY_BETA_CHARS:
        return label
    return "v" + hashlib.sha256(label.encode()).hexdigest()[:16]


def train_base(spec: SweepSpec, robots, beta) -> str:
    """Key of a training run without its bound (the bound is not in the training's seed)."""
    m = spec.train_robots if spec.train_robots is not None else robots
    b = spec.train_beta if spec.train_beta is not None else beta
    return safe(f"{spec.trainer}_M{m}_b{key_beta(b)}_{spec.train_attack}")


def train_key(spec: SweepSpec, robots, beta, bound=None) -> str:
    return train_base(spec, robots, beta) + safe(bound_suffix(bound))


def response_base(label: str, robots, beta) -> str:
    m = "task" if robots is None else robots
    return safe(f"{RESPONSE}_{label}_M{m}_b{key_beta(beta)}")


def needs_training(spec: SweepSpec, attack: str) -> bool:
    trained_opts = any(v in PLACEHOLDERS for opts in spec.options.values() for v in opts.values())
    return trained_opts or (attack == "learned" and spec.attack_policy is None)


def plan(spec: SweepSpec) -> list[Cell]:
    """All cells in canonical order: attack, then (M, beta) group, then attack bound, then
    seed, then controller."""
    cells = []
    for attack in spec.attacks:
        train = needs_training(spec, attack)
        for m, beta in spec.group_list():
            for bound in spec.bound_list():
                for seed in range(spec.seeds):
                    for label in spec.controllers:
                        limit = spec.max_robots.get(label)
                        if limit is not None and m is not None and m > limit:
                            continue
                        response = (response_base(label, m, beta) + safe(bound_suffix(bound))
                                    if attack == RESPONSE else None)
                        cells.append(Cell(len(cells), label, spec.backend(label), m, beta, seed, attack,
                                          train_key(spec, m, beta, bound) if train else None, bound, response))
    return cells


# ---------------------------------------------------------------------------- configurations
def _team_and_bound(robots, bound) -> dict:
    over = {}
    if robots is not None:
        over["robots"] = robots
    if bound is not None:
        over["limits"] = {"attack_bound": bound_value(bound)}
    return over


def cell_config(spec: SweepSpec, cell: Cell, policy_path: str | None) -> dict:
    """Configuration dictionary (file layout) of a cell (a best-response cell replays its
    attacker as ``learned``)."""
    attack = {"model": "learned" if cell.attack in REPLAYED else cell.attack, "probability": beta_value(cell.beta)}
    if cell.attack in REPLAYED:
        attack["policy"] = policy_path or "(not trained yet)"
    return merge(spec.config, {"attack": attack, **_team_and_bound(cell.robots, cell.bound)})


def response_config(spec: SweepSpec, cell: Cell) -> dict:
    """Configuration of the best-response training of ``cell``'s (label, M, beta, bound): the
    cell's problem with the plant not attacked by anything else, then ``response_overrides``."""
    over = {"attack": {"model": "none", "probability": beta_value(cell.beta)}, **_team_and_bound(cell.robots, cell.bound)}
    return merge(merge(spec.config, over), spec.response_overrides)


def train_config(spec: SweepSpec, robots, beta, bound=None) -> dict:
    """Configuration of the training run of (robots, beta, bound) (``train_*`` fields applied)."""
    m = spec.train_robots if spec.train_robots is not None else robots
    b = spec.train_beta if spec.train_beta is not None else beta
    over = {"attack": {"model": spec.train_attack, "probability": beta_value(b)}, **_team_and_bound(m, bound)}
    return merge(merge(spec.config, over), spec.train_overrides)


def attack_bound_of(spec: SweepSpec, bound) -> list:
    """The attack box [2] a cell with ``bound`` uses (None: the configuration's, or the default)."""
    if bound is not None:
        return bound_value(bound)
    return bound_value(spec.config.get("limits", {}).get("attack_bound", Limits().attack_bound))


def initial_path(policy_path: str) -> str:
    """Where the initial weights of the trained policy ``policy_path`` are saved."""
    return str(Path(policy_path).with_suffix("")) + ".initial.npz"


def uses_initial(spec: SweepSpec) -> bool:
    """Whether a controller option asks for the trained policy's initial weights."""
    return any(v == INITIAL for opts in spec.options.values() for v in opts.values())
