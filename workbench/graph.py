"""Communication graphs and the coupling arrays derived from them.

A graph gives, for every robot i, its neighbour set N_i with weights w_ij (robot i receives
the pose of robot j) and its leader access c_i (robot i receives the reference).  The
controller-side model and the learners use the padded index arrays of :class:`Coupling`, so
that neighbour gathers are one fancy-indexing operation over the whole team.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import validation as V
from .errors import ConfigError

PRESETS = ("paper", "chain", "ring", "custom")


@dataclass(frozen=True)
class Graph:
    """Communication graph settings.

    Parameters
    ----------
    preset : {"paper", "chain", "ring", "custom"}
        ``paper``: the paper's scenarios: robots 0 and 1 hear the reference and each other, robot
        k >= 2 hears robot k - 1, so every robot has exactly one neighbour and x_{N_i} is
        8-dimensional for every team size (a 2-robot policy transfers to any M).
        ``chain``: the reference -> robot 0 -> robot 1 -> ...  ``ring``: robot i hears robot
        i - 1 (mod M), robot 0 also hears the reference.  ``custom``: ``adjacency`` and
        ``leader_access`` as given.
    adjacency : M x M nested sequence, optional
        ``adjacency[i][j]`` is the weight w_ij of robot j in N_i (0: no edge).  ``custom`` only.
    leader_access : length-M sequence, optional
        c_i, the weight of the reference in robot i's error.  ``custom`` only.
    """

    preset: str = "paper"
    adjacency: tuple | None = None
    leader_access: tuple | None = None

    def __post_init__(self):
        V.choice("graph.preset", self.preset, PRESETS)
        if self.preset == "custom":
            if self.adjacency is None or self.leader_access is None:
                raise ConfigError("graph.adjacency", "preset 'custom' needs both adjacency and leader_access")
            adj = V.matrix("graph.adjacency", self.adjacency, (None, None))
            if adj.shape[0] != adj.shape[1]:
                raise ConfigError("graph.adjacency", f"must be square, got shape {adj.shape[0]}x{adj.shape[1]}")
            lead = V.matrix("graph.leader_access", self.leader_access, (adj.shape[0],))
            if np.any(np.diag(adj) != 0):
                raise ConfigError("graph.adjacency", "diagonal must be zero (a robot is not its own neighbour)")
            object.__setattr__(self, "adjacency", V.freeze(adj))
            object.__setattr__(self, "leader_access", V.freeze(lead))
        elif self.adjacency is not None or self.leader_access is not None:
            raise ConfigError("graph.adjacency", f"is only used with preset 'custom', not {self.preset!r}")

    def matrices(self, robots: int) -> tuple[np.ndarray, np.ndarray]:
        """Adjacency weights [M, M] and leader access [M] for a team of ``robots``."""
        m = robots
        adj = np.zeros((m, m))
        lead = np.zeros(m)
        if self.preset == "custom":
            adj = np.array(self.adjacency, dtype=float)
            lead = np.array(self.leader_access, dtype=float)
            if adj.shape[0] != m:
                raise ConfigError("graph.adjacency", f"has {adj.shape[0]} rows but the team has {m} robots")
        elif self.preset == "paper":
            lead[: min(2, m)] = 1.0
            if m >= 2:
                adj[0, 1] = 1.0
                adj[np.arange(1, m), np.arange(0, m - 1)] = 1.0
        elif self.preset == "chain":
            lead[0] = 1.0
            adj[np.arange(1, m), np.arange(0, m - 1)] = 1.0
        elif self.preset == "ring":
            lead[0] = 1.0
            if m >= 2:
                adj[np.arange(m), (np.arange(m) - 1) % m] = 1.0
        check_reachable(adj, lead)
        return adj, lead


def check_reachable(adjacency: np.ndarray, leader_access: np.ndarray) -> None:
    """Raise unless every robot receives the reference's information through some path."""
    m = len(leader_access)
    reached = leader_access != 0
    for _ in range(m):
        new = reached | ((adjacency != 0) & reached[None, :]).any(axis=1)
        if (new == reached).all():
            break
        reached = new
    if not reached.all():
        lost = np.flatnonzero(~reached).tolist()
        raise ConfigError("graph", f"robots {lost} cannot be reached from the leader; every robot needs a path from the reference")


@dataclass(frozen=True, eq=False)
class Coupling:
    """Padded neighbour arrays of one phase of a task.

    Attributes
    ----------
    neighbours : int array [M, K]
        Index of robot i's k-th neighbour; padding slots point at i itself.
    mask : bool array [M, K]
        True where the slot is a real neighbour.  The slot layout is fixed for a whole run,
        so x_{N_i} keeps its dimension 4 (K + 1) when weights switch.
    weights : float array [M, K]
        w_ij for each slot (0 on padding and for inactive neighbours).
    leader_weight : float array [M]
        c_i (or zeta_ri).
    offsets : float array [M, 2]
        Desired offset d_i of robot i from the reference, world frame [m].
    bias : float array [M, 2]
        c_i d_i + sum_j w_ij (d_i - d_j): the constant that makes the error zero in formation.
    """

    neighbours: np.ndarray
    mask: np.ndarray
    weights: np.ndarray
    leader_weight: np.ndarray
    offsets: np.ndarray
    bias: np.ndarray

    @property
    def robots(self) -> int:
        return self.neighbours.shape[0]

    @property
    def slots(self) -> int:
        """K, the number of neighbour slots per robot."""
        return self.neighbours.shape[1]

    @property
    def neighbourhood_dim(self) -> int:
        """n = 4 (K + 1), the dimension of the padded x_{N_i}."""
        return 4 * (self.slots + 1)

    @classmethod
    def build(cls, adjacency: np.ndarray, leader_access: np.ndarray, offsets: np.ndarray,
              slots_from: np.ndarray | None = None) -> "Coupling":
        """Padded arrays from dense weights.

        ``slots_from`` (a boolean M x M pattern, default ``adjacency != 0``) fixes which
        robots occupy slots, so that several phases of one task share one slot layout.
        """
        adjacency = np.asarray(adjacency, float)
        pattern = adjacency != 0 if slots_from is None else np.asarray(slots_from, bool)
        m = adjacency.shape[0]
        k = int(pattern.sum(axis=1).max()) if m else 0
        neighbours = np.tile(np.arange(m)[:, None], (1, k))
        mask = np.zeros((m, k), bool)
        for i in range(m):  # setup only, once per task phase
            js = np.flatnonzero(pattern[i])
            neighbours[i, : len(js)] = js
            mask[i, : len(js)] = True
        weights = np.where(mask, adjacency[np.arange(m)[:, None], neighbours], 0.0)
        offsets = np.asarray(offsets, float)
        lead = np.asarray(leader_access, float)
        bias = lead[:, None] * offsets + (weights[..., None] * (offsets[:, None, :] - offsets[neighbours])).sum(axis=1)
        return cls(neighbours, mask, weights, lead, offsets, bias)

    def gather(self, x: np.ndarray) -> np.ndarray:
        """x_{N_i} for every robot: [M, 4] -> [M, 4 (K + 1)], own state first, zeros on padding."""
        nb = x[self.neighbours] * self.mask[..., None]          # [M, K, 4]
        return np.concatenate([x[:, None, :], nb], axis=1).reshape(x.shape[0], -1)
