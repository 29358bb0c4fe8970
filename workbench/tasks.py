"""Cooperative tasks: general formation, affine formation and containment.

Each task reduces to one weighted error of the form (docs/model.md, "general weighted form")

    x_i[0:2] = R(theta_i) ( c_i (p_r - p_i) + sum_j w_ij (p_j - p_i) + b_i ),

with constant bias b_i = c_i d_i + sum_j w_ij (d_i - d_j) built from desired offsets d_i:

* formation: w_ij, c_i from the communication graph, d_i the desired offsets (delta);
* affine: zeta_ri = -L*_{i0} and zeta_ji = -L*_{ij} (the negative of the stress/Laplacian
  entries: reading L* directly flips the sign).  With d_i = F_i - F_0 from the nominal
  shape F, b_i vanishes on the follower rows because L* annihilates F there; the leader rows
  keep their explicit targets, which the paper's eq. (error-AF) omits (docs/model.md);
* containment: leader robots track offsets from the reference (c = 1); each follower sums
  p_l - p_i over the leader robots (w = 1), so it is driven to their centroid, inside their
  convex hull.  A leader joining at ``join_time`` occupies its follower slot from the start
  with weight 0 before it joins, so that x_{N_i} keeps its dimension.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import validation as V
from .errors import ConfigError
from .graph import Coupling, Graph

KINDS = ("formation", "affine", "containment")

#: Affine formation of Sec. VI: agent 0 is the virtual robot (the reference), agents 1..4 real.
PAPER_AFFINE_SHAPE = ((0.1, 0.0), (0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2), (0.2, -0.2))
PAPER_AFFINE_STRESS = (
    (0.0, 0.0, 0.0, 0.0, 0.0),
    (-1.0, 1.0, 0.0, 0.0, 0.0),
    (0.0, -1.0, 1.0, 0.0, 0.0),
    (-2.0, 1.5, -0.5, 1.0, 0.0),
    (-4.0, 2.0, 0.0, 1.0, 1.0),
)
#: Containment of Sec. VI, leader offsets before the join.  The paper prints the third point
#: as (+0.195 sqrt 3, +0.195), which puts the three leaders on one line (no interior for the
#: follower to enter); (-0.195 sqrt 3, +0.195) gives the equilateral triangle of side 0.39 m
#: that the figure shows.
PAPER_CONTAINMENT_BEFORE = ((0.0, 0.0), (-0.195 * math.sqrt(3), -0.195), (-0.195 * math.sqrt(3), 0.195))
PAPER_CONTAINMENT_AFTER = ((0.0, 0.0), (-0.3, 0.0), (-0.15, 0.15), (-0.3, 0.3))


@dataclass(frozen=True)
class Task:
    """The cooperative task and its geometry.

    Parameters
    ----------
    kind : {"formation", "affine", "containment"}
    spacing : float
        Formation without ``offsets``: robots on a square grid of this spacing [m] behind
        the reference (robot 0 on the reference itself).
    offsets : M x 2, optional
        Formation: desired offset d_i of each robot from the reference, world frame [m].
    stress : (M+1) x (M+1), optional
        Affine: the Laplacian/stress matrix L*, agent 0 the reference.  Default: the paper's.
    shape : (M+1) x 2, optional
        Affine: the nominal shape F, agent 0 the reference.  Default: the paper's F_1.
    affine_leaders : int
        Affine: robots 0 .. affine_leaders-1 track explicit targets (agents 1..k of L*).
    leader_offsets : L x 2, optional
        Containment: leader offsets from the reference before ``join_time``.
    joined_offsets : (L+1) x 2, optional
        Containment: leader offsets after the extra leader joined.  Default: the paper's F_2.
    join_time : float
        Containment: when the extra leader joins [s]; ``inf`` for never.
    followers : int
        Containment: number of follower robots (the last robots of the team).
    """

    kind: str = "formation"
    spacing: float = 0.5
    offsets: tuple | None = None
    stress: tuple | None = None
    shape: tuple | None = None
    affine_leaders: int = 2
    leader_offsets: tuple | None = None
    joined_offsets: tuple | None = None
    join_time: float = 10.0
    followers: int = 1

    def __post_init__(self):
        V.choice("task.kind", self.kind, KINDS)
        V.real("task.spacing", self.spacing, low=0.0, low_open=True)
        if self.offsets is not None:
            object.__setattr__(self, "offsets", V.freeze(V.matrix("task.offsets", self.offsets, (None, 2))))
        if self.kind == "affine":
            stress = V.matrix("task.stress", PAPER_AFFINE_STRESS if self.stress is None else self.stress, (None, None))
            shape = V.matrix("task.shape", PAPER_AFFINE_SHAPE if self.shape is None else self.shape, (None, 2))
            if stress.shape[0] != stress.shape[1] or stress.shape[0] != shape.shape[0]:
                raise ConfigError("task.stress", f"must be (M+1)x(M+1) matching task.shape ({shape.shape[0]} rows), got {stress.shape}")
            V.integer("task.affine_leaders", self.affine_leaders, low=1, high=stress.shape[0] - 1)
            followers = slice(self.affine_leaders + 1, None)
            residual = np.abs(stress[followers] @ shape).max(initial=0.0)
            if residual > 1e-9:
                raise ConfigError("task.stress", f"follower rows must annihilate task.shape (|L* F| = {residual:.3g} on them)")
        if self.kind == "containment":
            before = V.matrix("task.leader_offsets", PAPER_CONTAINMENT_BEFORE if self.leader_offsets is None else self.leader_offsets, (None, 2))
            after = V.matrix("task.joined_offsets", PAPER_CONTAINMENT_AFTER if self.joined_offsets is None else self.joined_offsets, (None, 2))
            if after.shape[0] != before.shape[0] + 1:
                raise ConfigError("task.joined_offsets", f"must list one more leader than task.leader_offsets ({before.shape[0] + 1} rows), got {after.shape[0]}")
            V.integer("task.followers", self.followers, low=1)
            if not (self.join_time == math.inf or V.real("task.join_time", self.join_time, low=0.0) >= 0):
                raise ConfigError("task.join_time", "must be >= 0 or inf")

    # ------------------------------------------------------------------ sizes
    def team_size(self, requested: int | None) -> int:
        """The number of robots this task needs; ``requested`` must match it where it is fixed."""
        fixed = None
        if self.kind == "affine":
            fixed = len(self.stress or PAPER_AFFINE_STRESS) - 1
        elif self.kind == "containment":
            fixed = len(self.joined_offsets or PAPER_CONTAINMENT_AFTER) + self.followers
        elif self.offsets is not None:
            fixed = len(self.offsets)
        if fixed is None:
            return V.integer("robots", 2 if requested is None else requested, low=1)
        if requested is not None and requested != fixed:
            raise ConfigError("robots", f"task {self.kind!r} with these settings has {fixed} robots, got {requested}")
        return fixed

    # ------------------------------------------------------------------ phases
    def phases(self, graph: Graph, robots: int) -> tuple[tuple[float, Coupling], ...]:
        """Piecewise-constant coupling: ``((start_time, Coupling), ...)`` sorted by time."""
        m = robots
        if self.kind == "formation":
            i, j, w, lead = graph.edges(m)
            offsets = np.array(self.offsets) if self.offsets is not None else grid_offsets(m, self.spacing)
            return ((0.0, Coupling.from_edges(i, j, w, lead, offsets, m)),)
        if self.kind == "affine":
            stress = np.array(self.stress or PAPER_AFFINE_STRESS)
            shape = np.array(self.shape or PAPER_AFFINE_SHAPE)
            lead = -stress[1:, 0]
            adj = -stress[1:, 1:].copy()
            np.fill_diagonal(adj, 0.0)
            from .graph import check_reachable
            check_reachable(*np.nonzero(adj), adj[np.nonzero(adj)], lead)
            return ((0.0, Coupling.build(adj, lead, shape[1:] - shape[0])),)
        # containment
        before = np.array(self.leader_offsets or PAPER_CONTAINMENT_BEFORE)
        after = np.array(self.joined_offsets or PAPER_CONTAINMENT_AFTER)
        n_lead = len(after)
        lead = np.r_[np.ones(n_lead), np.zeros(self.followers)]
        pattern = np.zeros((m, m), bool)
        pattern[n_lead:, :n_lead] = True

        def phase(leader_offsets, active):
            adj = np.zeros((m, m))
            adj[n_lead:, :n_lead] = active[None, :]
            offsets = np.zeros((m, 2))
            offsets[:n_lead] = leader_offsets
            offsets[n_lead:] = (leader_offsets * active[:, None]).sum(0) / active.sum()
            return Coupling.build(adj, lead, offsets, slots_from=pattern)

        # Before the join the extra (last) leader already flies at its post-join offset but the
        # followers ignore it.
        first = phase(np.r_[before, after[-1:]], np.r_[np.ones(n_lead - 1), 0.0])
        second = phase(after, np.ones(n_lead))
        if self.join_time == 0:
            return ((0.0, second),)
        return ((0.0, first), (float(self.join_time), second)) if math.isfinite(self.join_time) else ((0.0, first),)


def grid_offsets(robots: int, spacing: float) -> np.ndarray:
    """Square-grid offsets behind the reference: robot k at (-s * row, s * col)."""
    cols = max(1, math.ceil(math.sqrt(robots)))
    k = np.arange(robots)
    return np.stack([-spacing * (k // cols), spacing * (k % cols)], axis=1).astype(float)
