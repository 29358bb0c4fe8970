r"""The mean-square certificate: the terminal-penalty condition for the *sampled* plant.

The plant holds the input and the activation over one control interval T
(``timing.control_interval``, which equals ``timing.step`` by default): beta_{t,i} is drawn once
per step, independently across robots and steps, and the attacker plays u_{a,i} whatever the
draw.  The continuous-time inequality replaces the attack by its mean beta K_a; the sampled
plant can contradict such a certificate (docs/model.md, section 7).  This module states the
condition for the sampled plant and derives a convex LMI for it, step by step.

Sampled system
--------------
Over one step the linearisation dx/dt = A x + B u (``team.stacked``, at the reference of
t = 0) with u = u_s + delta u_a held, delta = diag(delta_i I_2), delta_i ~ Bernoulli(beta_i),
is exactly (zero-order hold, :func:`workbench.certificates.team.discretise`)

.. math::

    x_{k+1} = A_d x_k + B_d (u_s + \delta u_a), \qquad
    A_d = e^{AT}, \quad B_d = \int_0^T e^{As} ds\, B .

B_d has the pattern of the graph, not of blockdiag(B_i): within one step robot i's input turns
its heading, which moves the position errors of the robots that listen to it.

Stage cost over a step, in the units of the back-ends' J_i
-----------------------------------------------------------
.. math::

    \ell_k = T \big( |x_k|^2_{\bar Q} + |u_s|^2_{\bar R_s} - \textstyle\sum_i \delta_i |u_{a,i}|^2_{R_a} \big),
    \qquad \bar Q = \textstyle\sum_i E_i^\top Q_i E_i = \mathrm{blockdiag}(d_j Q),

the left-rectangle rule of the integral of the stage cost over [t_k, t_k + T], exactly as
DRMPC's horizon cost J_i (``solvers/drmpc.py``) sums it.  x'Px is therefore a cost-to-go in the
units of J_i (the stage cost integrated over time), as the continuous certificate's is, and as
T -> 0 the condition below tends to the continuous one.  (The exact integral under the hold
differs from the rectangle rule by O(T^2) relative.)

The condition
-------------
V(x) = x'Px with P = blockdiag(P_i) (robot i's terminal penalty is x_i'P_i x_i), u_s = K_s x
with K_s graph-structured (robot i's defence acts on x_{N_i}), and for **every** x and every
attack a = u_a chosen before delta is drawn (the attacker does not know whether it will be
activated):

.. math::

    E_\delta[V(x_{k+1})] - V(x_k) + E_\delta[\ell_k] \le -T\tau\, |x_k|^2_D .  \tag{1}

Why every a: (1) is then a statement about the game, and its maximiser over a is the
worst-case attacker for this P (below).  With a = 0 (allowed) it gives the deterministic
decrease V(F x) <= V(x) - T |x|^2_{Q + tau D} of the attack-free loop, F = A_d + B_d K_s; with
any attack it is the dissipation inequality E V(x_{k+1}) <= V(x_k) - T(|x|^2_Q + |u_s|^2_{R_s})
+ T sum_i beta_i |a_i|^2_{R_a}: only the attack's energy can make V grow.

**Expectation (exact).**  Write delta = bar-Delta + sum_i eps_i S_i S_i' with bar-Delta =
diag(beta_i I_2), eps_i = delta_i - beta_i, E eps_i = 0, E eps_i eps_j = beta_i (1 - beta_i)
[i = j], and S_i the selection of robot i's inputs.  x_{k+1} is affine in delta, so

.. math::

    E\,V(x_{k+1}) = |F x + B_d \bar\Delta a|^2_P + \textstyle\sum_i \beta_i (1 - \beta_i) |B_{d,i} a_i|^2_P,

with B_{d,i} = B_d S_i.  For a = K_a x this is the mean closed loop plus the activation's
variance term sum_i beta_i (1 - beta_i) (B_{d,i} K_{a,i})' P (B_{d,i} K_{a,i}).  E ell =
T (|x|^2_Q + |K_s x|^2_{R_s} - sum_i beta_i |a_i|^2_{R_a}).

**Attack coordinates.**  b_i = sqrt(beta_i) a_i for the robots with beta_i > 0 (the others have
no attack term): the attack weight becomes T R_a, the mean input B_d bar-Delta^{1/2} b and the
variance term (1 - beta_i) |B_{d,i} b_i|^2_P.  Exact, and well conditioned for small beta.

Since P is block diagonal the variance splits into one square per pair p = (l, i) with
B_{d,li} != 0 (robot l's state moved by robot i's input): |B_{d,i} b_i|^2_P =
sum_l |B_{d,li} b_i|^2_{P_l}.  (1) reads, for all z = (x, b),

.. math::

    z^\top \Big( W - M_0^\top P M_0 - \textstyle\sum_p M_p^\top P_{l(p)} M_p \Big) z \ge 0, \qquad
    W = \mathrm{blockdiag}(P - T\tilde Q - T K_s^\top \bar R_s K_s,\; T \bar R_a),

with Q~ = Q + tau D, M_0 = [F, B_d bar-Delta^{1/2}] (the mean) and M_p = [0, sqrt(1 - beta_i)
B_{d,li} S_i'] (the variance).

**Step 1, Schur complement** (P > 0): the terms quadratic in P become linear at the price of
one block per square,

.. math::

    \begin{bmatrix} W & M_0^\top P & M_p^\top P_l \\ P M_0 & P & 0 \\ P_l M_p & 0 & P_l \end{bmatrix} \succeq 0 .

**Step 2, congruence** with diag(X, I, X, X_l), X = P^{-1} = blockdiag(X_i), Y = K_s X (it
preserves definiteness since X is invertible): X(P - T Q~ - T K_s' R_s K_s) X =
X - T X Q~ X - T Y' R_s Y, P M_0 -> [A_d X + B_d Y, B_d bar-Delta^{1/2}], P_l M_p ->
sqrt(1 - beta_i) B_{d,li} S_i', P -> X, P_l -> X_l.

**Step 3, Schur complement** on T X Q~ X and T Y' R_s Y (two blocks with identities).  The
result is affine in (X, Y):

.. math::

    \begin{bmatrix}
      X & 0 & (A_d X + B_d Y)^\top & 0 & \sqrt T X \tilde Q^{1/2} & \sqrt T Y^\top \bar R_s^{1/2} \\
      0 & T \bar R_a & \bar\Delta^{1/2} B_d^\top & V^\top & 0 & 0 \\
      A_d X + B_d Y & B_d \bar\Delta^{1/2} & X & 0 & 0 & 0 \\
      0 & V & 0 & \mathrm{blockdiag}_p X_{l(p)} & 0 & 0 \\
      \sqrt T \tilde Q^{1/2} X & 0 & 0 & 0 & I & 0 \\
      \sqrt T \bar R_s^{1/2} Y & 0 & 0 & 0 & 0 & I
    \end{bmatrix} \succeq 0, \tag{2}

V = the stacked sqrt(1 - beta_i) B_{d,li} in the columns of b_i.  Because X is block diagonal
K_s = Y X^{-1} keeps the sparsity of Y (Conte, Jones, Morari and Zeilinger 2016): robot i's
defence acts on x_{N_i}.  The LMI has 4M + 2M_a + 4M + 4 |pairs| + 4M + 2M rows, |pairs| =
M + number of edges: linear in M for a bounded degree (Clarabel decomposes it into its chordal
cliques).  **Objective**, block structure: maximise t + w mean_i tr(X_i)/4 subject to (2) and
X_i >= t I >= I / p_max, i.e. first the largest eigenvalue of any P_i as small as possible (w =
``TRACE_WEIGHT`` = 0.1 is a tie-break on the average size).  DRMPC adds x_i'P_i x_i to each
robot's cost, so a terminal penalty should be small for every robot; maximising tr X alone, the
objective of the continuous formulation, is dominated by the robots with the smallest P and
drives others up (12 robots of the paper graph at beta = 0: max eigenvalue 800 against 30
with the min-max objective); minimising sum_i tr P_i through Z_i >= X_i^{-1} is the natural
alternative but stalls Clarabel (numerical error from 8 robots on).  With ``structure="full"``
(dense X, Y: the centralised linearisation; the variance then needs one full X block per
attacked robot) the objective is min tr P (through Z >= X^{-1}): every feasible P is >= the least
solution P_+ of the sampled game's Riccati equation (:func:`game_riccati_discrete`), so the
optimum is P_+, which the tests check.

**Sampled attack dominance.**  In b coordinates the attacker's curvature is
H_bb = bar-Delta^{1/2} B_d' P B_d bar-Delta^{1/2} + sum_i (1 - beta_i) S_i B_{d,i}' P B_{d,i} S_i'
- T R_a, whose diagonal blocks B_{d,i}' P B_{d,i} - T R_a do not depend on beta: an attack held
over T moves the state by about T a, worth about T^2 |a|^2 in V and costing T |a|^2_{R_a}, and
its activation's variance scales with beta as its mean does.  So for every beta > 0 a
certificate needs T-weighted curvature of P in the input directions below R_a.  In continuous
time this term is O(T^2) and vanishes, which is why the paper's inequality does not see it.
Every certificate satisfies P >= P_k, the k-step value of the sampled game (value iteration
from 0: V >= T(V) >= ... >= T^k(0) by monotonicity of the game's Bellman operator T), and H_bb
increases with P; so when an iterate P_k already makes H_bb indefinite, no certificate exists
for any structure (:func:`sampled_attack_reason`).

The worst case over the attacker, in discrete time
---------------------------------------------------
In continuous time the attack enters the generator linearly, and its maximiser R_a^{-1} B' P
is block diagonal.  Here it enters E V(x_{k+1}) quadratically, through B_d' P B_d and the
variance.  The attacker's problem max_b is concave exactly when

.. math::

    H_{bb} = \bar\Delta^{1/2} B_d^\top P B_d \bar\Delta^{1/2}
             + \textstyle\sum_i (1 - \beta_i) S_i B_{d,i}^\top P B_{d,i} S_i^\top - T \bar R_a \prec 0,

which (2) implies (its (b, b) Schur complement), and its maximiser b* = -H_bb^{-1} H_bx x is
coupled across robots that share a listener.  Requiring (1) for every b is therefore exact for
a full-information attacker and conservative for the paper's decentralised one (robot i's
attacker sees x_{N_i}).  The reported K_a [M, 2, n] is that maximiser K_a* = bar-Delta^{-1/2}
b*-gain restricted to x_{N_i}; the part dropped (``attack_gain_truncation``) is O(T) relative.
The sampled checks (:mod:`workbench.certificates.checks`) are run with the reported K_a and,
separately, with the full K_a*.

What is conservative
--------------------
(a) the full-information attacker (above); (b) the block-diagonal P, a distributed value
function, and the structured K_s; (c) the margin tau; (d) the bound P_i <= p_max I; (e) the
linearisation at the reference of t = 0 (the nonlinear closed-loop check measures its effect
at small errors).  And one caveat: K_a* is the best response to the certified P, not to the
game's value; when P is larger than the value (block structure), K_a* is stronger than the
saddle-point attacker, so the mean-square radius with it is checked rather than assumed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import sdp
from .team import blockdiag, discretise, input_blocks, listeners, selection, stacked_sparse


@dataclass(frozen=True, eq=False)
class SampledTeam:
    """The sampled linearisation of a team and its weights (all global, see the module docstring).

    Attributes
    ----------
    Ad : sparse [4M, 4M]
    Bd : sparse [4M, 2M]
    A, B : sparse [4M, 4M], [4M, 2M]
        The continuous linearisation (kept for the continuous checks).
    Q_blocks : array [M, 4, 4]
        d_j Q (the lifted state weight, no margin).
    d : array [M]
        Listener counts d_j.
    R_s, R_a : array [2, 2]
    beta : array [M]
    step : float
        T [s].
    coupling : Coupling
    """

    Ad: sp.csr_matrix
    Bd: sp.csr_matrix
    A: sp.csr_matrix
    B: sp.csr_matrix
    Q_blocks: np.ndarray
    d: np.ndarray
    R_s: np.ndarray
    R_a: np.ndarray
    beta: np.ndarray
    step: float
    coupling: object

    @property
    def robots(self) -> int:
        return len(self.beta)

    @property
    def nx(self) -> int:
        """State dimension per robot (the robot model's NX)."""
        return self.Q_blocks.shape[1]

    @property
    def nu(self) -> int:
        """Input dimension per robot (NU)."""
        return self.R_s.shape[0]

    @property
    def active(self) -> np.ndarray:
        """Robots with beta_i > 0 (the only ones with an attack term)."""
        return np.flatnonzero(self.beta > 0)

    @classmethod
    def build(cls, A_n, B, coupling, Q_block, R_s, R_a, beta, step: float) -> "SampledTeam":
        A, Bg = stacked_sparse(A_n, B, coupling)
        Ad, Bd = discretise(A, Bg, step)
        d = listeners(coupling)
        return cls(Ad, Bd, A, Bg, d[:, None, None] * np.asarray(Q_block)[None], d, np.asarray(R_s, float),
                   np.asarray(R_a, float), np.asarray(beta, float), float(step), coupling)


def _sqrtm_psd(M) -> np.ndarray:
    w, V = np.linalg.eigh((M + np.swapaxes(M, -1, -2)) / 2)
    return (V * np.sqrt(np.clip(w, 0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)


#: Weight of the average tr(X_i) / 4 against the smallest eigenvalue t of the X_i in the objective
#: of the block structure (a tie-break: the largest P is minimised first).
TRACE_WEIGHT = 0.1
#: Clarabel settings.  Clarabel decomposes the sparse LMI into its chordal cliques by itself;
#: its default clique-graph merge stalls in the set-up on some of these patterns (4 robots on
#: the paper graph: minutes before the first iteration), the parent-child merge does not.
SOLVER_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 400,
                  "chordal_decomposition_merge_method": "parent_child"}


@dataclass(frozen=True, eq=False)
class SDPSolution:
    """What the SDP returned: status, X (block: [M, 4, 4]; full: [4M, 4M]), the structured gain."""

    status: str
    X: np.ndarray | None
    K_s: sp.csr_matrix | np.ndarray | None      # [2M, 4M] = Y X^-1
    solve_ms: float
    size: int


@dataclass(frozen=True, eq=False)
class LMIProblem:
    """LMI (2) assembled for one team: the sparse matrix and where its variables live.

    Attributes
    ----------
    lmi : SparseLMI
        The left-hand side of (2) (>= 0 required), in the parameters z = (x-params, y-params).
    nx, ny : int
        Numbers of parameters of X and of Y.
    X_params : int array [n_roles, 4, 4] (block) or [1, 4M, 4M] (full)
        The parameter of each entry of each X_i (or of the dense X).
    X_diag : int array [n_roles, 4] or [1, 4M]
    Y : AffineCOO
        Y(z) [2M, 4M].
    roles : int array [M]
        Role of each robot (robots of one role share X_i).
    structure : str
    row_robot : int array [D]
        The robot each row of the LMI belongs to (for the clique cover of the large route).
    """

    lmi: sdp.SparseLMI
    nx: int
    ny: int
    X_params: np.ndarray
    X_diag: np.ndarray
    Y: sdp.AffineCOO
    roles: np.ndarray
    structure: str
    row_robot: np.ndarray | None = None

    @property
    def nz(self) -> int:
        return self.nx + self.ny

    def unpack(self, z):
        """(X [M, 4, 4] or [4M, 4M], K_s = Y X^-1 [2M, 4M] sparse or dense) from the parameters."""
        z = np.asarray(z)
        Yv = sp.csr_matrix((self.Y.v * z[self.Y.p], (self.Y.r, self.Y.c)), shape=self.Y.shape)
        if self.structure == "block":
            Xr = z[self.X_params]                                                          # [roles, 4, 4]
            Xb = Xr[self.roles]
            Xb = (Xb + np.swapaxes(Xb, 1, 2)) / 2
            Ks = (Yv @ sp.csr_matrix(blockdiag(np.linalg.inv(Xb)))).tocsr()
            return Xb, Ks
        Xv = z[self.X_params[0]]
        Xv = (Xv + Xv.T) / 2
        return Xv, np.linalg.solve(Xv, Yv.toarray().T).T


def build_lmi(team: SampledTeam, *, structure: str = "block", margin: float, roles=None,
              attack_gain=None, sigma: float | None = None, strict: float = 0.0) -> LMIProblem:
    """LMI (2) of the module docstring as a :class:`~workbench.certificates.sdp.SparseLMI`.

    ``attack_gain`` [NU M, NX M] (optional) fixes the attacker instead of taking the worst
    case: the attack term then enters the mean and the variance blocks through K_a X (linear in
    X), and the concave term T X K_a' bar-Delta R_a K_a X that the fixed attack's cost adds is
    dropped where it would help (the PSD part of Q~ - K_a' bar-Delta R_a K_a is kept:
    conservative).  Every block is scaled by a congruence (rows and columns of b by
    (sigma / T)^1/2, of q and r by sigma^1/2) so that all are of the size sigma of X (default
    T): the same LMI, better conditioned for the solver.  ``strict`` > 0 asks for
    L(z) >= strict sigma I.
    """
    m, ds, du = team.robots, team.nx, team.nu
    N = ds * m
    sigma = team.step if sigma is None else float(sigma)
    fixed = attack_gain is not None
    act = team.active if not fixed else np.zeros(0, int)
    Xa, nx, xdiag, xparam, Ya, ny, role = _variables(team, structure, roles)
    Bd = sp.csr_matrix(team.Bd)
    Amean = sp.csr_matrix(team.Ad)
    if fixed:
        Amean = (Amean + Bd @ sp.diags(np.repeat(team.beta, du)) @ sp.csr_matrix(attack_gain)).tocsr()
    sizes = [N, du * len(act), N, 0, N, du * m]
    blocks = _mean_blocks(team, Xa, Ya, Amean, act, sigma)
    rows_l = _add_variance_blocks(team, blocks, sizes, Xa, act, sigma, structure, attack_gain)
    _add_cost_blocks(team, blocks, Xa, Ya, margin, sigma, attack_gain)
    lmi = sdp.assemble(sizes, blocks, nx + ny)
    if strict:
        # L(z) >= strict sigma I: a solver inaccuracy eps in L becomes about eps lambda_max(P)^2
        # in condition (1) (the congruence with X = P^-1), so large teams, whose P grows with M,
        # need (2) to hold with room to spare; in (1) this room is strict sigma P^2 >= 0.
        lmi.c[lmi.i == lmi.j] -= strict * sigma
    owner = [np.arange(N) // ds, np.repeat(act, du), np.arange(N) // ds,
             np.repeat(rows_l, ds) if structure == "block" else np.zeros(sizes[3], int),
             np.arange(N) // ds, np.arange(du * m) // du]
    return LMIProblem(lmi, nx, ny, xparam, xdiag, Ya, role, structure, np.concatenate(owner).astype(int))


def _variables(team: SampledTeam, structure: str, roles):
    """X (block diagonal, or dense) and the structured Y = K_s X as affine maps of the parameters."""
    m, ds, du = team.robots, team.nx, team.nu
    idx, real = selection(team.coupling)
    _, role = np.unique(np.arange(m) if roles is None else np.asarray(roles), return_inverse=True)
    if structure == "block":
        Xa, nx, xdiag, xparam = sdp.block_diagonal_variable(m, ds, role)
        pattern = np.zeros((m, m), bool)
        pattern[np.repeat(np.arange(m), idx.shape[1])[real.ravel()], idx[real]] = True
    else:
        Xa, nx, xdiag, xparam = sdp.block_diagonal_variable(1, ds * m)
        pattern = np.ones((m, m), bool)
    Ya, ny = sdp.structured_gain_variable(pattern, du, ds, offset=nx)
    return Xa, nx, xdiag, xparam, Ya, ny, role


def _mean_blocks(team: SampledTeam, Xa, Ya, Amean, act, sigma: float) -> dict:
    """The blocks of (2) without the variance and the cost: X, A_d X + B_d Y, T R_a and
    B_d bar-Delta^1/2 (rows 0-2 of the module docstring's matrix)."""
    du, T = team.nu, team.step
    Bd = sp.csr_matrix(team.Bd)
    act_cols = (du * act[:, None] + np.arange(du)[None]).ravel()
    G = (Bd[:, act_cols] @ sp.diags(np.repeat(np.sqrt(team.beta[act]), du))).tocsr()     # B_d Delta^1/2 [N, na]
    return {(0, 0): Xa, (2, 0): Xa.left(Amean) + Ya.left(Bd), (2, 2): Xa,
            (1, 1): sdp.AffineCOO.constant(sigma * sp.kron(sp.identity(len(act)), team.R_a)),
            (2, 1): sdp.AffineCOO.constant(G * np.sqrt(sigma / T))}


def _add_variance_blocks(team: SampledTeam, blocks: dict, sizes: list, Xa, act, sigma: float, structure: str,
                         attack_gain) -> np.ndarray:
    """Row block 3, the activation's variance: one X_l per pair (block structure) or one full X
    per attacked robot (full structure).  Returns the robot l of each pair (block)."""
    m, ds, du = team.robots, team.nx, team.nu
    N, T = ds * m, team.step
    fixed = attack_gain is not None
    Bd = sp.csr_matrix(team.Bd)
    rows_l, cols_i = input_blocks(Bd, m)
    pos = -np.ones(m, int)
    pos[act] = np.arange(len(act))
    keep = ((pos[cols_i] >= 0) | fixed) & (team.beta[cols_i] > 0) & (team.beta[cols_i] < 1)
    rows_l, cols_i = rows_l[keep], cols_i[keep]
    if structure == "full":
        _add_full_variance(team, blocks, sizes, Xa, act, pos, sigma, fixed)
        return rows_l[:0]
    if not len(rows_l):
        return rows_l
    npair = len(rows_l)
    bl = bd_blocks(Bd, rows_l, cols_i, ds, du)                                            # [P, NX, NU]
    sel = sp.csr_matrix((np.ones(ds * npair), (np.arange(ds * npair), (ds * rows_l[:, None] + np.arange(ds)).ravel())),
                        shape=(ds * npair, N))
    sizes[3] = ds * npair
    if fixed:
        # variance of the fixed attack: sqrt(beta (1 - beta)) B_d[l, i] K_a,i X
        sig = np.sqrt(team.beta[cols_i] * (1 - team.beta[cols_i]))
        Kr = sp.csr_matrix(attack_gain)
        Vf = sp.vstack([sp.csr_matrix(sig[k] * bl[k]) @ Kr[du * cols_i[k]:du * cols_i[k] + du] for k in range(npair)])
        blocks[(3, 0)] = Xa.left(Vf)
    else:
        V = np.zeros((npair, ds, len(act), du))
        V[np.arange(npair), :, pos[cols_i], :] = np.sqrt(1 - team.beta[cols_i])[:, None, None] * bl
        blocks[(3, 1)] = sdp.AffineCOO.constant(V.reshape(ds * npair, du * len(act)) * np.sqrt(sigma / T))
    # blockdiag_p X_{l(p)}: the diagonal NX x NX blocks of sel X sel'
    blocks[(3, 3)] = Xa.left(sel).right(sel.T).keep(lambda r, c: r // ds == c // ds)
    return rows_l


def _add_full_variance(team: SampledTeam, blocks: dict, sizes: list, Xa, act, pos, sigma: float, fixed: bool):
    """The full structure's variance: one dense X block per attacked robot with beta_i < 1."""
    if fixed:
        raise ValueError("a fixed attacker is supported with the block structure only")
    N, du, T = team.nx * team.robots, team.nu, team.step
    Bd = sp.csr_matrix(team.Bd)
    vs = [i for i in act if team.beta[i] < 1]
    if not vs:
        return
    rep = sp.csr_matrix(np.kron(np.ones((len(vs), 1)), np.eye(N)))
    V = np.zeros((len(vs) * N, du * len(act)))
    for k, i in enumerate(vs):  # set-up of the full (small-team) formulation only
        V[k * N:(k + 1) * N, du * pos[i]:du * pos[i] + du] = np.sqrt(1 - team.beta[i]) * Bd[:, du * i:du * i + du].toarray()
    sizes[3] = len(vs) * N
    blocks[(3, 1)] = sdp.AffineCOO.constant(V * np.sqrt(sigma / T))
    blocks[(3, 3)] = Xa.left(rep).right(rep.T).keep(lambda r, c: r // N == c // N)


def _add_cost_blocks(team: SampledTeam, blocks: dict, Xa, Ya, margin: float, sigma: float, attack_gain):
    """Row blocks 4 and 5, the stage cost: sqrt(T) Q~^1/2 X and sqrt(T) R_s^1/2 Y against sigma I."""
    m, ds, du = team.robots, team.nx, team.nu
    N, T = ds * m, team.step
    qtil = team.Q_blocks + margin * team.d[:, None, None] * np.eye(ds)[None]
    if attack_gain is not None:
        Kf_d = sp.csr_matrix(attack_gain).toarray()
        W = blockdiag(qtil) - Kf_d.T @ np.kron(np.diag(team.beta), team.R_a) @ Kf_d
        Qh = sp.csr_matrix(_sqrtm_psd(W))
    else:
        Qh = sp.csr_matrix(blockdiag(_sqrtm_psd(qtil)))
    Rh = sp.kron(sp.identity(m), _sqrtm_psd(team.R_s), format="csr")
    blocks[(4, 0)] = Xa.left(Qh).scale(np.sqrt(sigma * T))
    blocks[(4, 4)] = sdp.AffineCOO.constant(sigma * sp.identity(N))
    blocks[(5, 0)] = Ya.left(Rh).scale(np.sqrt(sigma * T))
    blocks[(5, 5)] = sdp.AffineCOO.constant(sigma * sp.identity(du * m))


def solve(team: SampledTeam, *, structure: str = "block", margin: float, p_max: float, roles=None,
          attack_gain=None, solver_options: dict | None = None) -> SDPSolution:
    """Solve LMI (2) with cvxpy + Clarabel as one PSD cone (Clarabel decomposes it into its
    chordal cliques itself).  Objective: module docstring."""
    import cvxpy as cp

    t0 = time.perf_counter()
    prob_data = build_lmi(team, structure=structure, margin=margin, roles=roles, attack_gain=attack_gain)
    lmi = prob_data.lmi
    D = lmi.size
    S, c = lmi.vec_map()
    z = cp.Variable(prob_data.nz)
    L = cp.reshape(S @ z + c, (D, D), order="F")
    cons = [(L + L.T) / 2 >> 0]
    ds = team.nx
    eye = np.eye(ds)
    if structure == "block":
        role = prob_data.roles
        counts = np.bincount(role)
        t = cp.Variable()
        for r in range(len(counts)):  # one NX x NX role at a time (set-up, not a hot path)
            Xi = cp.reshape(z[prob_data.X_params[r].ravel()], (ds, ds), order="C")
            cons.append((Xi + Xi.T) / 2 >> t * eye)
        cons.append(t >= 1 / p_max)
        trace = counts @ cp.sum(cp.reshape(z[prob_data.X_diag.ravel()], prob_data.X_diag.shape, order="C"), axis=1)
        objective = cp.Maximize(t + TRACE_WEIGHT * trace / (ds * team.robots))
    else:
        N = ds * team.robots
        Xf = cp.reshape(z[prob_data.X_params[0].ravel()], (N, N), order="C")
        Xf = (Xf + Xf.T) / 2
        Zf = cp.Variable((N, N), symmetric=True)  # Z >= X^-1 = P by a Schur complement
        cons += [Xf >> np.eye(N) / p_max, cp.bmat([[Zf, np.eye(N)], [np.eye(N), Xf]]) >> 0]
        objective = cp.Minimize(cp.trace(Zf))
    prob = cp.Problem(objective, cons)
    status = sdp.solve_clarabel(prob, SOLVER_OPTIONS, solver_options)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    if status not in ("optimal", "optimal_inaccurate") or z.value is None:
        return SDPSolution(status, None, None, solve_ms, D)
    X, Ks = prob_data.unpack(z.value)
    return SDPSolution(status, X, Ks, solve_ms, D)


def bd_blocks(Bd, rows_l, cols_i, nx: int = 4, nu: int = 2) -> np.ndarray:
    """The NX x NU blocks B_d[l, i] for the given pairs [P, NX, NU]."""
    Bc = sp.csr_matrix(Bd)
    r = (nx * rows_l[:, None, None] + np.arange(nx)[None, :, None]) * np.ones((1, 1, nu), int)
    c = (nu * cols_i[:, None, None] + np.arange(nu)[None, None, :]) * np.ones((1, nx, 1), int)
    return np.asarray(Bc[r.ravel(), c.ravel()]).reshape(len(rows_l), nx, nu)


# ----------------------------------------------------------------------------- verification
@dataclass(frozen=True, eq=False)
class QuadraticForm:
    """The left-hand side of (1) for given P and K_s, recomputed without the solver.

    ``H_xx`` [4M, 4M], ``H_xb`` [4M, 2M_a], ``H_bb`` [2M_a, 2M_a] (tau = 0), dense."""

    H_xx: np.ndarray
    H_xb: np.ndarray
    H_bb: np.ndarray


def quadratic_form(team: SampledTeam, P, K_s, attack_gain=None) -> QuadraticForm:
    """E V(x+) - V(x) + E ell as a quadratic form in (x, b) (module docstring, eq. (1), tau = 0).

    ``P`` is [M, 4, 4] (block diagonal) or [4M, 4M]; ``K_s`` the global gain [2M, 4M];
    ``attack_gain`` [2M, 4M] a fixed attacker (then there is no b and H_xb, H_bb are empty)."""
    m, _nx, _nu = team.robots, team.nx, team.nu
    N, T = _nx * m, team.step
    Pg = blockdiag(P) if np.ndim(P) == 3 else np.asarray(P)
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    K = K_s.toarray() if sp.issparse(K_s) else np.asarray(K_s)
    F = Ad + Bd @ K
    Qbar = blockdiag(team.Q_blocks)
    Rs = np.kron(np.eye(m), team.R_s)
    if attack_gain is not None:
        Kf = attack_gain.toarray() if sp.issparse(attack_gain) else np.asarray(attack_gain)
        bet = np.repeat(team.beta, _nu)
        Fm = F + Bd @ (bet[:, None] * Kf)
        H_xx = Fm.T @ Pg @ Fm - Pg + T * (Qbar + K.T @ Rs @ K - Kf.T @ np.kron(np.diag(team.beta), team.R_a) @ Kf)
        for i in np.flatnonzero((team.beta > 0) & (team.beta < 1)):  # set-up-sized loop (fixed attacker only)
            G = Bd[:, _nu * i:_nu * i + _nu] @ Kf[_nu * i:_nu * i + _nu]
            H_xx = H_xx + team.beta[i] * (1 - team.beta[i]) * G.T @ Pg @ G
        return QuadraticForm((H_xx + H_xx.T) / 2, np.zeros((N, 0)), np.zeros((0, 0)))
    H_xx = F.T @ Pg @ F - Pg + T * (Qbar + K.T @ Rs @ K)
    act = team.active
    sb = np.sqrt(team.beta[act])
    cols = (_nu * act[:, None] + np.arange(_nu)[None]).ravel()
    G = Bd[:, cols] * np.repeat(sb, _nu)[None, :]
    H_xb = F.T @ Pg @ G
    BPB = Bd[:, cols].T @ Pg @ Bd[:, cols]                                               # [na, na]
    H_bb = G.T @ Pg @ G - T * np.kron(np.eye(len(act)), team.R_a)
    w = np.repeat(1 - team.beta[act], _nu)
    blk = np.kron(np.eye(len(act)), np.ones((_nu, _nu))).astype(bool)
    H_bb = H_bb + np.where(blk, BPB, 0.0) * np.sqrt(w[:, None] * w[None, :])
    return QuadraticForm((H_xx + H_xx.T) / 2, H_xb, (H_bb + H_bb.T) / 2)


def verify(team: SampledTeam, P, K_s, attack_gain=None) -> tuple[dict, np.ndarray]:
    """Recompute condition (1) from P and K_s.

    Returns
    -------
    residuals : dict
        ``lmi_max_eig``: lambda_max(D^-1/2 H_x D^-1/2) / T, H_x the left-hand side of (1) after
        the maximisation over the attack (tau = 0; < 0 certifies, and -lmi_max_eig is the
        largest margin tau the matrices admit); ``attack_concavity``: lambda_max(H_bb) (< 0:
        the attacker's problem is concave, so the worst case exists); ``min_eig_P``.
    K_a : array [2M, 4M]
        The worst-case (full-information) attack gain a* = K_a x for this P and K_s (zero rows
        for robots with beta_i = 0); ``attack_gain`` itself when it is given.
    """
    m, _nx, _nu = team.robots, team.nx, team.nu
    N, T = _nx * m, team.step
    H = quadratic_form(team, P, K_s, attack_gain)
    act = team.active if attack_gain is None else np.zeros(0, int)
    out = {"min_eig_P": float(np.min(np.linalg.eigvalsh(P if np.ndim(P) == 3 else np.asarray(P))))}
    Ka = np.zeros((_nu * m, N))
    if attack_gain is not None:
        Ka = attack_gain.toarray() if sp.issparse(attack_gain) else np.asarray(attack_gain, float)
    if len(act):
        conc = float(np.linalg.eigvalsh(H.H_bb).max())
        out["attack_concavity"] = conc
        if conc >= 0:
            out["lmi_max_eig"] = float("inf")
            return out, Ka
        Kb = -np.linalg.solve(H.H_bb, H.H_xb.T)                                          # b* = Kb x
        Hx = H.H_xx + H.H_xb @ Kb
        cols = (_nu * act[:, None] + np.arange(_nu)[None]).ravel()
        Ka[cols] = Kb / np.repeat(np.sqrt(team.beta[act]), _nu)[:, None]
    else:
        Hx = H.H_xx
    dh = 1 / np.sqrt(np.repeat(team.d, _nx))
    out["lmi_max_eig"] = float(np.linalg.eigvalsh(dh[:, None] * ((Hx + Hx.T) / 2) * dh[None, :]).max() / T)
    return out, Ka


# ----------------------------------------------------------------------------- Riccati
def game_riccati_discrete(Ad, Bd, Q, R_s, R_a, beta, *, tol: float = 1e-12, max_iter: int = 100000):
    r"""Value iteration of the sampled game's Riccati recursion (the known answer of the tests).

    .. math::

        P \leftarrow T Q + A_d^\top P A_d - L^\top H^{-1} L, \quad
        H = \begin{bmatrix} T R_s + B_d^\top P B_d & B_d^\top P G \\ G^\top P B_d &
            G^\top P G + \mathrm{diag}_i((1-\beta_i) B_{d,i}^\top P B_{d,i}) - T R_a \end{bmatrix},
        \quad L = \begin{bmatrix} B_d^\top P A_d \\ G^\top P A_d \end{bmatrix},

    G = B_d bar-Delta^{1/2}, in the attack coordinates b = bar-Delta^{1/2} a of the module
    docstring.  Pass T Q as ``Q`` and the global (block-diagonal) weights already multiplied by
    T as ``R_s``, ``R_a``; ``beta`` [M] per robot (inputs in pairs).  The saddle point of the
    convex-concave one-step game; started from P = 0 the iterates are the k-step game values
    and increase to the least solution.  Returns P, or None when the attacker's block stops
    being negative definite (no saddle point: the sampled game is unbounded) or it does not
    converge.
    """
    P, _, _ = game_value_iteration(Ad, Bd, Q, R_s, R_a, beta, tol=tol, max_iter=max_iter)
    return P


def game_value_iteration(Ad, Bd, Q, R_s, R_a, beta, *, tol: float = 1e-12, max_iter: int = 100000):
    """:func:`game_riccati_discrete` with its diagnosis: ``(P or None, iterations, last P_k)``."""
    n = Ad.shape[0]
    beta = np.asarray(beta, float)
    act = np.flatnonzero(beta > 0)
    _nu = Bd.shape[1] // len(beta)   # inputs per robot
    cols = (_nu * act[:, None] + np.arange(_nu)[None]).ravel()
    G = Bd[:, cols] * np.repeat(np.sqrt(beta[act]), _nu)[None, :]
    Ra = R_a[np.ix_(cols, cols)]
    w = np.repeat(1 - beta[act], _nu)
    blk = np.kron(np.eye(len(act)), np.ones((_nu, _nu))).astype(bool)
    nu = Bd.shape[1]
    P = np.zeros((n, n))
    for k in range(max_iter):
        BPB = Bd.T @ P @ Bd
        H = np.block([[R_s + BPB, Bd.T @ P @ G],
                      [G.T @ P @ Bd, G.T @ P @ G + np.where(blk, (Bd[:, cols].T @ P @ Bd[:, cols]), 0) * np.sqrt(
                          w[:, None] * w[None, :]) - Ra]])
        if len(act) and np.linalg.eigvalsh(H[nu:, nu:]).max() >= 0:
            return None, k, P
        L = np.vstack([Bd.T @ P @ Ad, G.T @ P @ Ad])
        Pn = Q + Ad.T @ P @ Ad - L.T @ np.linalg.solve(H, L)
        Pn = (Pn + Pn.T) / 2
        if np.abs(Pn - P).max() <= tol * max(1.0, np.abs(Pn).max()):
            return Pn, k, Pn
        P = Pn
    return None, max_iter, P


#: Largest team on which :func:`sampled_attack_reason` runs the centralised value iteration.
VALUE_ITERATION_MAX = 40


def sampled_attack_reason(team: SampledTeam) -> str:
    """Why no mean-square certificate can exist against the worst-case attack, or "".

    Runs the centralised game's value iteration (module docstring, "Sampled attack
    dominance"): if a k-step value P_k makes the attacker's problem convex, every certificate
    (P >= P_k, any structure) does too.  Teams above ``VALUE_ITERATION_MAX`` robots are not
    tested (the iteration is dense)."""
    m, _nu = team.robots, team.nu
    if m > VALUE_ITERATION_MAX or not len(team.active):
        return ""
    T = team.step
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    P, k, Pk = game_value_iteration(Ad, Bd, T * blockdiag(team.Q_blocks), T * np.kron(np.eye(m), team.R_s),
                                    T * np.kron(np.eye(m), team.R_a), team.beta, tol=1e-10, max_iter=20000)
    if P is not None or k >= 20000:
        return ""
    act = team.active
    curv = max(float(np.linalg.eigvalsh(np.linalg.solve(team.R_a, Bd[:, _nu * i:_nu * i + _nu].T @ Pk @ Bd[:, _nu * i:_nu * i + _nu])
                                        ).max()) for i in act) / T  # one 2 x 2 per attacked robot
    return (f"in the sampled plant the worst-case attack is unbounded at beta = {_betas(team.beta)}: after {k} steps "
            f"the game's value P_k (value iteration on the centralised sampled linearisation, T = {T:g} s) already makes "
            f"the attacker's one-step problem convex, and every certificate has P >= P_k (an attack held over T moves "
            f"the state by about T a, worth about T^2 |a|^2_P, and costs only T |a|^2_R_a, whatever beta; "
            f"lambda_max(R_a^-1 B_d,i' P_k B_d,i) / T = {curv:.3g} per robot with R_a = {_fmt_w(team.R_a)})")


def _betas(beta) -> str:
    b = np.unique(beta)
    return f"{b[0]:.3g}" if b.size == 1 else f"[{b.min():.3g}, {b.max():.3g}]"


def _fmt_w(R) -> str:
    from .diagnosis import fmt

    return fmt(R)


# ----------------------------------------------------------------------------- synthesis
def synthesise_mean_square(team: SampledTeam, n: int, *, structure: str = "block", attacker: str = "worst",
                           attack_gain=None, margin: float, p_max: float, roles=None,
                           solver_options: dict | None = None):
    """Solve LMI (2), then recompute (1) from the returned P and K_s (a :class:`Synthesis`).

    ``n`` is the padded neighbourhood dimension of the per-robot gains.  ``attack_gain`` is the
    global fixed attacker [2M, 4M] when ``attacker="fixed"``.
    """
    from .diagnosis import status_words
    from .result import Synthesis
    from .team import globalise_gain, localise_gain, truncation

    m, _nx, _nu = team.robots, team.nx, team.nu
    label = "worst-case attacker" if attacker == "worst" else "FIXED attacker (user-given K_a, not the worst case)"
    fixed = attack_gain if attacker == "fixed" else None
    sol = solve(team, structure=structure, margin=margin, p_max=p_max, roles=roles, attack_gain=fixed,
                solver_options=solver_options)
    empty = dict(P=np.full((m, _nx, _nx), np.nan), K_s=np.zeros((m, _nu, n)), K_a=np.zeros((m, _nu, n)), Gamma=None,
                 tau=0.0, residuals={"lmi_size": sol.size}, solve_ms=sol.solve_ms, structure=structure, attacker=label)
    if sol.X is None:
        return Synthesis(False, status_words(sol.status), sol.status, **empty, formulation="mean-square")
    coupling = team.coupling
    if structure == "block":
        P = np.linalg.inv(sol.X)
        P = (P + np.swapaxes(P, 1, 2)) / 2                                                 # [M, 4, 4]
        Pg = None
        Pcheck = P
    else:
        Pg = np.linalg.inv(sol.X)
        Pg = (Pg + Pg.T) / 2
        P = Pg.reshape(m, _nx, m, _nx)[np.arange(m), :, np.arange(m), :]
        Pcheck = Pg
    Ks_g = sol.K_s.toarray() if sp.issparse(sol.K_s) else np.asarray(sol.K_s)
    res, Ka_star = verify(team, Pcheck, Ks_g, fixed)
    res["lmi_size"] = sol.size
    K_s = localise_gain(Ks_g, coupling)
    K_a = localise_gain(Ka_star, coupling)
    res["defence_gain_truncation"] = truncation(Ks_g, coupling)      # 0 for the block structure
    res["attack_gain_truncation"] = truncation(Ka_star, coupling)
    lam = res["lmi_max_eig"]
    tau = 0.5 * -lam if np.isfinite(lam) and lam < 0 else 0.0
    holds = bool(np.isfinite(lam) and lam < 0 and res["min_eig_P"] > 0 and res.get("attack_concavity", -1.0) < 0)
    reason = ""
    if not holds:
        if res.get("attack_concavity", -1.0) >= 0:
            reason = (f"the solver returned {sol.status} but the attacker's problem is not concave for the returned P "
                      f"(lambda_max(H_bb) = {res['attack_concavity']:.3g} >= 0): no worst case exists")
        else:
            reason = (f"the solver returned {sol.status} but the independent recomputation of the sampled inequality "
                      f"fails (lambda_max {lam:.3g}, min eig P {res['min_eig_P']:.3g})")
    K_s_global = Ks_g if structure == "full" else globalise_gain(K_s, coupling)
    K_a_global = Ka_star if structure == "full" else globalise_gain(K_a, coupling)
    return Synthesis(holds, reason, sol.status, P, K_s, K_a, None, tau, res, sol.solve_ms, structure, label,
                     X=sol.X, P_global=Pg, K_s_global=K_s_global, K_a_global=K_a_global, formulation="mean-square",
                     inequality_holds=holds, extra={"K_a_full_information": Ka_star})
