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
#: Range [1/MAX_GRAPH_WEIGHT, MAX_GRAPH_WEIGHT] of every nonzero graph weight (w_ij and c_i), and
#: the largest ratio of two of them.  The weights scale robot i's input matrix by
#: d_i = c_i + sum_j w_ij, so in the Riccati equations and the SDP they act as R / d_i^2: a
#: weight ratio s is a cost-weight ratio s^2, and the cost weights' limit
#: ``workbench.problem.MAX_WEIGHT_SPREAD`` (1e8) allows s = 1e4.  Beyond it the solvers fail
#: (the DARE from weights near 1e20, non-finite arrays at 1e300).
MAX_GRAPH_WEIGHT = 1e4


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
            # Negative weights would make the error a repulsion from a neighbour: the coupled
            # linearisation is then not stabilisable by the local designs (LQR, the LMI) and they
            # failed deep inside scipy.  Signed weights belong to the affine task, not the graph.
            if np.any(adj < 0):
                r, c = np.argwhere(adj < 0)[0]
                raise ConfigError("graph.adjacency", f"weights must be >= 0, got {adj[r, c]:g} at [{r}][{c}]")
            if np.any(lead < 0):
                raise ConfigError("graph.leader_access", f"weights must be >= 0, got {float(lead[np.argmax(lead < 0)]):g} "
                                  f"at robot {int(np.argmax(lead < 0))}")
            _check_weight_range(adj, lead)
            object.__setattr__(self, "adjacency", V.freeze(adj))
            object.__setattr__(self, "leader_access", V.freeze(lead))
        else:
            for name in ("adjacency", "leader_access"):
                if getattr(self, name) is not None:
                    raise ConfigError(f"graph.{name}", f"is only used with preset 'custom', not {self.preset!r}")

    def edges(self, robots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Edge lists for a team of ``robots``: (i [E], j [E], w_ij [E], leader access c [M]).

        Edge (i, j) means j is in N_i.  Presets are built as edge lists, so teams of 10^4 robots
        never allocate an M x M matrix.
        """
        m = robots
        lead = np.zeros(m)
        if self.preset == "custom":
            adj = np.array(self.adjacency, dtype=float)
            if adj.shape[0] != m:
                raise ConfigError("graph.adjacency", f"has {adj.shape[0]} rows but the team has {m} robots")
            i, j = np.nonzero(adj)
            w = adj[i, j]
            lead = np.array(self.leader_access, dtype=float)
        elif self.preset == "paper":
            lead[: min(2, m)] = 1.0
            i = np.r_[[0] if m >= 2 else [], np.arange(1, m)].astype(int)
            j = np.r_[[1] if m >= 2 else [], np.arange(0, m - 1)].astype(int)
            w = np.ones(len(i))
        elif self.preset == "chain":
            lead[0] = 1.0
            i, j = np.arange(1, m), np.arange(0, m - 1)
            w = np.ones(len(i))
        else:  # ring
            lead[0] = 1.0
            i = np.arange(m) if m >= 2 else np.zeros(0, int)
            j = (i - 1) % m
            w = np.ones(len(i))
        check_reachable(i, j, w, lead)
        return i, j, w, lead

    def matrices(self, robots: int) -> tuple[np.ndarray, np.ndarray]:
        """Dense adjacency [M, M] and leader access [M] (small teams, e.g. the LMI)."""
        i, j, w, lead = self.edges(robots)
        adj = np.zeros((robots, robots))
        adj[i, j] = w
        return adj, lead


def _check_weight_range(adj: np.ndarray, lead: np.ndarray) -> None:
    """Every nonzero weight in [1/MAX_GRAPH_WEIGHT, MAX_GRAPH_WEIGHT], and the largest nonzero
    weight at most MAX_GRAPH_WEIGHT times the smallest (see ``MAX_GRAPH_WEIGHT``)."""
    lo, hi = 1.0 / MAX_GRAPH_WEIGHT, MAX_GRAPH_WEIGHT
    for name, arr in (("graph.adjacency", adj), ("graph.leader_access", lead)):
        bad = (arr != 0) & ((arr < lo) | (arr > hi))
        if bad.any():
            at = tuple(int(k) for k in np.argwhere(bad)[0])
            where = f"[{at[0]}][{at[1]}]" if len(at) == 2 else f"robot {at[0]}"
            raise ConfigError(name, f"nonzero weights must be in [{lo:g}, {hi:g}] (0 for none), got {float(arr[at]):g} "
                                    f"at {where}")
    weights = {"graph.adjacency": adj[adj > 0], "graph.leader_access": lead[lead > 0]}
    present = {k: v for k, v in weights.items() if v.size}
    if not present:
        return
    small = min(present, key=lambda k: present[k].min())
    large = max(present, key=lambda k: present[k].max())
    ratio = present[large].max() / present[small].min()
    if ratio > MAX_GRAPH_WEIGHT:
        raise ConfigError(large, f"nonzero weights span {present[small].min():g} ({small}) to {present[large].max():g} "
                                 f"({large}), a ratio of {ratio:.3g}; at most {MAX_GRAPH_WEIGHT:g} (MAX_GRAPH_WEIGHT: "
                                 "scale all weights together)")


def check_reachable(i, j, w, leader_access) -> None:
    """Raise unless every robot receives the reference's information through some path.

    ``(i, j, w)`` are edges j -> i (robot i hears robot j); node M stands for the reference.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    m = len(leader_access)
    lead = np.flatnonzero(np.asarray(leader_access) != 0)
    live = np.asarray(w) != 0
    src = np.r_[np.asarray(j)[live], np.full(len(lead), m)]
    dst = np.r_[np.asarray(i)[live], lead]
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(m + 1, m + 1)).tocsr()
    order = breadth_first_order(graph, m, directed=True, return_predecessors=False)
    reached = np.zeros(m + 1, bool)
    reached[order] = True
    if not reached[:m].all():
        lost = np.flatnonzero(~reached[:m])
        shown = lost[:10].tolist()
        more = f" and {len(lost) - 10} more" if len(lost) > 10 else ""
        raise ConfigError("graph", f"robots {shown}{more} cannot be reached from the leader; every robot needs a path from the reference")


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
        """Padded arrays from dense weights (small teams: affine, containment, custom).

        ``slots_from`` (a boolean M x M pattern, default ``adjacency != 0``) fixes which
        robots occupy slots, so that several phases of one task share one slot layout.
        """
        adjacency = np.asarray(adjacency, float)
        pattern = adjacency != 0 if slots_from is None else np.asarray(slots_from, bool)
        i, j = np.nonzero(pattern)
        return cls.from_edges(i, j, adjacency[i, j], leader_access, offsets, adjacency.shape[0])

    @classmethod
    def from_edges(cls, i, j, w, leader_access, offsets, robots: int) -> "Coupling":
        """Padded arrays from edge lists (edge (i, j): j in N_i with weight w), vectorised."""
        m = robots
        i, j, w = np.asarray(i, int), np.asarray(j, int), np.asarray(w, float)
        order = np.lexsort((j, i))
        i, j, w = i[order], j[order], w[order]
        counts = np.bincount(i, minlength=m)
        k = int(counts.max()) if m and len(i) else 0
        first = np.r_[0, np.cumsum(counts)[:-1]]
        slot = np.arange(len(i)) - first[i]
        neighbours = np.tile(np.arange(m)[:, None], (1, k))
        mask = np.zeros((m, k), bool)
        weights = np.zeros((m, k))
        neighbours[i, slot], mask[i, slot], weights[i, slot] = j, True, w
        offsets = np.asarray(offsets, float)
        lead = np.asarray(leader_access, float)
        bias = lead[:, None] * offsets + (weights[..., None] * (offsets[:, None, :] - offsets[neighbours])).sum(axis=1)
        return cls(neighbours, mask, weights, lead, offsets, bias)

    def gather(self, x: np.ndarray) -> np.ndarray:
        """x_{N_i} for every robot: [M, NX] -> [M, NX (K + 1)], own state first, zeros on padding."""
        nb = x[self.neighbours] * self.mask[..., None]          # [M, K, NX]
        return np.concatenate([x[:, None, :], nb], axis=1).reshape(x.shape[0], -1)


def neighbour_sum(grad: np.ndarray, coupling: Coupling) -> np.ndarray:
    r"""G_i = sum over the robots j whose x_{N_j} contains x_i of the x_i block of grad_j.

    The adjoint of :meth:`Coupling.gather`: for every x [M, NX] and grad [M, n],
    ``sum(gather(x) * grad) == sum(x * neighbour_sum(grad, coupling))``.  The learners use it
    to collect :math:`G_i = \sum_{j \in \bar N_i} \partial \hat V_j / \partial x_i` from the
    critics' gradients :math:`\nabla_{x_{N_j}} \hat V_j` (``grad`` row j; slot 0 is robot j
    itself, slot s its neighbour ``coupling.neighbours[j, s-1]``; masked padding adds zero).
    Returns [M, NX].
    """
    m, k = coupling.neighbours.shape
    nx = grad.shape[1] // (k + 1)
    blocks = grad.reshape(m, k + 1, nx)                                      # [M, K+1, NX]
    out = blocks[:, 0, :].copy()                                             # own slot
    for s in range(k):  # loop over neighbour slots, not robots
        contrib = blocks[:, s + 1, :] * coupling.mask[:, s, None]            # [M, NX]
        # Unbuffered scatter-add (np.add.at semantics: repeated targets accumulate); bincount
        # is the same sum without np.add.at's per-element dispatch.
        for c in range(nx):
            out[:, c] += np.bincount(coupling.neighbours[:, s], weights=contrib[:, c], minlength=m)
    return out
