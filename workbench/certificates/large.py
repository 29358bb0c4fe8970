r"""Large teams: the mean-square LMI decomposed into its chordal cliques, and a full-team check.

The LMI (2) of :mod:`workbench.certificates.mean_square` has about 24 M rows but only O(M)
structural nonzeros: robot i's blocks touch its neighbourhood only (X block diagonal, Y and
B_d with the graph's pattern).  As one PSD cone it cannot even be stored at 1000 robots (its
svec has 3 10^8 entries), so it is decomposed here (:func:`chordal_sdp`):

1. **Chordal extension.**  The sparsity graph of L(z) gets a fill-reducing elimination order
   (SuperLU's minimum degree on the pattern, ``MMD_AT_PLUS_A``, factorising a diagonally
   dominant matrix of that pattern without pivoting); the pattern of the factor is a chordal
   extension, whose maximal cliques C_k are read off its columns (column j's structure is a
   clique; it is maximal unless a child's structure is j plus it).  About 14 cliques of at
   most 14 rows per robot on a chain.
2. **Agler's theorem** (Agler, Helton, McCullough and Rodman 1988; Vandenberghe and Andersen
   2015, "Chordal graphs and semidefinite optimization"): a matrix with a chordal pattern is
   PSD iff it is sum_k E_k' S_k E_k with S_k PSD on the maximal cliques.  So L(z) >= 0 becomes
   one small cone per clique, in the compact form: each position (i, j) belongs to an owner
   clique, which carries L(z)[i, j] minus one free variable per other clique containing (i, j).
   Exact, not a relaxation.
3. The conic problem goes to Clarabel directly (``clarabel.DefaultSolver``, faer): cvxpy's
   canonicalisation of 10^4 cones would cost more than the solve.

**Two stages** (:func:`synthesise_large`).  In X = P^-1 coordinates the margin tau T D of
condition (1) becomes about tau T D / lambda_max(P)^2, and the block-diagonal P grows with the
team (hundreds at 100 robots on a chain), so stage 1's P can miss (1) on the full team by more
than the margin although its LMI residual is 10^-7.  Stage 2 keeps stage 1's gains K_s and
solves (1) for P itself (:func:`solve_p_form`): affine in P once K_s is fixed, and there the
margin is not shrunk.  A retry repeats stage 1 with a larger margin and the LMI scaled to the
X found.

**The full-team check** (:func:`joint_form`, :func:`negative_definite`, :func:`largest_margin`) never uses the decomposition: the
joint quadratic form of (1) in (x, b) is built sparse (:func:`joint_form`) and must be negative
definite with the margin tau T D, decided by the signs of the pivots of a symmetric sparse
factorisation (Sylvester's law of inertia; SuperLU, minimum degree, no pivoting); the largest
margin is found by bisection (:func:`largest_margin`).  The mean-square radius of a team too
large for the exact computation is bounded through P: L*(P) <= c P, with L* the adjoint of the
second-moment operator, gives E V(x_k) <= c^k V(x_0) and rho(L) <= c (:func:`radius_bound`).
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from .mean_square import SDPSolution, SampledTeam, TRACE_WEIGHT, build_lmi
from .team import blockdiag

#: L(z) >= STRICT sigma I in the decomposed problem (see ``build_lmi``): room for the solver's
#: inaccuracy, which the congruence magnifies by lambda_max(P)^2 in condition (1).
STRICT = 0.0
#: Clarabel settings of the decomposed problem.
SOLVER_OPTIONS = {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8, "max_iter": 300, "direct_solve_method": "faer",
                  "chordal_decomposition_enable": False, "presolve_enable": False}
#: Stage 1 only has to deliver gains (stage 2 re-solves P and the full-team check decides), so
#: it stops earlier: 24 instead of 28 iterations at 100 robots, lambda_max(P) within 4 %.
STAGE1_OPTIONS = {"tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5, "tol_feas": 1e-6}
#: Stage 2 (P for fixed gains): its margin is checked on the full team afterwards.  Without
#: iterative refinement (a third of its interior-point time at 1000 robots) it reaches the same
#: P, lambda_max(P) equal to 1e-6 at 100-1000 robots, in one or two fewer iterations.  Stage 1
#: keeps it: there the steps without refinement end at other gains (lambda_max of the final P
#: moved by -7 % to +11 % at 100 and 1000 robots), and stage 2 then needed a retry at 300 robots.
#: QDLDL instead of faer: equal objectives to 1e-5, and faer's factorisation of the ring's KKT
#: system is 2.7x slower (300 robots: 10.1 s against 3.8 s; chain 3.1 s against 2.6 s).
STAGE2_OPTIONS = {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-7, "iterative_refinement_enable": False,
                  "direct_solve_method": "qdldl"}
#: Stage 2 again when the solve without refinement fails numerically: attacked teams (100 robots,
#: beta 0.5, consistent weights) need the refined steps.
STAGE2_REFINED = {"iterative_refinement_enable": True}
#: Statuses of a numerical failure (not a proof of infeasibility).
NUMERICAL_FAILURE = ("solver_error", "user_limit")
#: A returned P may exceed p_max by this much (relative): the solvers' feasibility tolerance.
P_MAX_RTOL = 1e-5


# ----------------------------------------------------------------------------- chordal cliques
def elimination_order_and_cliques(i, j, size: int, seed: int = 0):
    """Maximal cliques of a chordal extension of the pattern {(i, j)} (lower triangle).

    Returns a list of int arrays (clique members, original indices).  ``seed`` fixes the
    random values of the pattern matrix whose factor gives the extension (values only, the
    pattern does not depend on it up to numerical cancellation, which random values avoid)."""
    from scipy.sparse.linalg import splu

    rng = np.random.default_rng(seed)
    off = i != j
    deg = np.bincount(np.concatenate([i[off], j[off]]), minlength=size)
    vals = -rng.uniform(0.1, 1.0, off.sum())
    A = sp.coo_matrix((np.concatenate([vals, vals, deg + 1.0]),
                       (np.concatenate([i[off], j[off], np.arange(size)]),
                        np.concatenate([j[off], i[off], np.arange(size)]))), shape=(size, size)).tocsc()
    lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    perm = lu.perm_c                                   # new position of each original index
    L = sp.csc_matrix(lu.L)
    order = np.argsort(perm)                           # original index at each new position
    # structure of column k (new numbering), below the diagonal
    struct_len = np.diff(L.indptr) - 1
    starts = L.indptr[:-1]
    parent = np.full(size, -1)
    has = struct_len > 0
    # rows of L are sorted within columns by splu? sort to be safe, per column
    L.sort_indices()
    parent[has] = L.indices[starts[has] + 1]           # the first sub-diagonal row
    maximal = np.ones(size, bool)
    child = np.flatnonzero(parent >= 0)
    # column p's clique {p} u struct(p) is inside child c's when |struct(c)| = |struct(p)| + 1
    contained = struct_len[child] == struct_len[parent[child]] + 1
    maximal[parent[child[contained]]] = False
    cliques = []
    for k in np.flatnonzero(maximal):  # one clique per maximal column (set-up, linear in the team)
        members = L.indices[L.indptr[k]:L.indptr[k + 1]]
        cliques.append(order[members])
    return cliques


def _robot_graph(coupling) -> sp.csr_matrix:
    """The undirected communication graph [M, M] (an edge where one robot hears the other)."""
    m = coupling.robots
    rows = np.repeat(np.arange(m), coupling.slots)[coupling.mask.ravel()]
    cols = coupling.neighbours[coupling.mask]
    G = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, m)).tocsr()
    return ((G + G.T) > 0).astype(float).tocsr()


def cut_entries(a, b, coupling, hops: int = 8) -> np.ndarray:
    """Which entries (robots a [E], b [E]) couple robots only through a cycle of the graph.

    With T a breadth-first spanning tree of the communication graph G (from robot 0), an entry
    is *cut* when its robots are further apart in T than in G: the coupling runs through an
    edge outside T (a ring's closing edge).  Tree-like graphs (chain, paper graph) have none."""
    from scipy.sparse.csgraph import breadth_first_tree, dijkstra

    off = a != b
    cut = np.zeros(len(a), bool)
    if not off.any():
        return cut
    G = _robot_graph(coupling)
    T = breadth_first_tree(G, 0, directed=False)
    T = ((T + T.T) > 0).astype(float)
    if T.nnz == G.nnz:
        return cut
    src, inv = np.unique(a[off], return_inverse=True)
    dG = dijkstra(G, indices=src, unweighted=True, limit=hops)
    dT = dijkstra(T, indices=src, unweighted=True, limit=hops)
    cut[off] = dT[inv, b[off]] > dG[inv, b[off]]
    return cut


def clique_cover(lmi, row_robot, coupling) -> tuple[list, int]:
    """Cliques for :func:`chordal_sdp`: exact on tree-like graphs, a sufficient cover on others.

    The entries of L that couple robots through a cycle of the graph (:func:`cut_entries`) are
    taken out of the pattern before its chordal extension; each pair of robots they couple gets
    one more clique, the rows of its cut entries.  Without cut entries this is Agler's exact
    decomposition.  With them, L = sum_k E_k' S_k E_k with S_k >= 0 still implies L >= 0, but
    not conversely (the cover is not the clique set of a chordal pattern): a sufficient
    condition, which avoids the fill-in that doubles the cliques of a ring (its chordal
    extension carries the ring's other side in every clique).  Returns (cliques, cut robot
    pairs)."""
    a, b = row_robot[lmi.i], row_robot[lmi.j]
    cut = cut_entries(a, b, coupling)
    cliques = elimination_order_and_cliques(lmi.i[~cut], lmi.j[~cut], lmi.size)
    if not cut.any():
        return cliques, 0
    m = coupling.robots
    key = np.minimum(a[cut], b[cut]).astype(np.int64) * m + np.maximum(a[cut], b[cut])
    order = np.argsort(key, kind="stable")
    ci, cj, key = lmi.i[cut][order], lmi.j[cut][order], key[order]
    bounds = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    for s0, s1 in zip(bounds[:-1], bounds[1:]):  # one clique per cut robot pair (a handful)
        cliques.append(np.unique(np.r_[ci[s0:s1], cj[s0:s1]]))
    return cliques, len(bounds) - 1


# ----------------------------------------------------------------------------- decomposed solve
@lru_cache(maxsize=None)
def _svec_positions(n: int):
    """(row, col) of the svec entries of an n x n matrix, Clarabel's order (upper triangle by
    columns = lower triangle by rows), and the scale of each (sqrt 2 off the diagonal)."""
    c, r = np.triu_indices(n)[::-1]                    # col-major upper: (r <= c) by columns
    order = np.lexsort((np.minimum(r, c), np.maximum(r, c)))
    hi, lo = np.maximum(r, c)[order], np.minimum(r, c)[order]
    return hi, lo, np.where(hi == lo, 1.0, np.sqrt(2.0))


def chordal_sdp(lmi, q, extra_A, extra_b, extra_cones, *, solver_options=None, verbose=False, cliques=None):
    """Solve min q'x s.t. L(x[:lmi.nz]) >= 0 and extra_b - extra_A x in extra_cones, with L
    decomposed into ``cliques`` (default: the maximal cliques of a chordal extension of its
    pattern, module docstring), built for Clarabel directly.

    Compact form, no equality rows: each position (i, j) of the cover belongs to one or more
    cliques; the first (its owner) carries L(x)[i, j] minus one free variable u per other
    clique, each other clique carries its u, so the cliques sum to L(x) exactly.  ``q``,
    ``extra_A`` cover the variables x (the u are appended).  Returns (status, x, info)."""
    import clarabel

    t0 = time.perf_counter()
    n0 = len(q)
    if cliques is None:
        cliques = elimination_order_and_cliques(lmi.i, lmi.j, lmi.size)
    A_psd, b_psd, cone_sizes, n_u = _compact_cones(lmi, cliques, n0)
    nvar = n0 + n_u
    E = sp.csr_matrix(extra_A)
    E = sp.csr_matrix((E.data, E.indices, E.indptr), shape=(E.shape[0], nvar))
    A = sp.vstack([A_psd, E]).tocsc()
    b = np.concatenate([b_psd, extra_b])
    cones = [clarabel.PSDTriangleConeT(n) for n in cone_sizes] + list(extra_cones)
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    for k, v in {**SOLVER_OPTIONS, **(solver_options or {})}.items():
        setattr(settings, k, v)
    t1 = time.perf_counter()
    sol = clarabel.DefaultSolver(sp.csc_matrix((nvar, nvar)), np.r_[q, np.zeros(n_u)], A, b, cones, settings).solve()
    t2 = time.perf_counter()
    info = {"cliques": len(cliques), "largest_clique": int(max(cone_sizes)), "lmi_size": lmi.size,
            "setup_ms": 1e3 * (t1 - t0), "clarabel_ms": 1e3 * (t2 - t1), "iterations": int(sol.iterations)}
    return CLARABEL_STATUS.get(str(sol.status), str(sol.status)), np.asarray(sol.x)[:n0], info


#: Clarabel's statuses in cvxpy's words (the ones the rest of the package reads).
CLARABEL_STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
                   "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
                   "AlmostDualInfeasible": "unbounded_inaccurate", "MaxIterations": "user_limit",
                   "MaxTime": "user_limit", "NumericalError": "solver_error", "InsufficientProgress": "solver_error"}


def _compact_cones(lmi, cliques, n0: int):
    """The PSD cone rows of the compact form: (A [rows, n0 + n_u], b [rows], cone sizes, n_u),
    one row per (clique, position), s_r = scale_r S[r] = b_r - (A x)_r."""
    D = lmi.size
    hi_l, lo_l, cl_l, scale_l, cone_sizes = [], [], [], [], []
    for k, C in enumerate(cliques):  # set-up, linear in the number of cliques
        Cs = np.sort(C)
        h, l_, sc = _svec_positions(len(Cs))
        hi_l.append(Cs[h]), lo_l.append(Cs[l_]), scale_l.append(sc), cl_l.append(np.full(len(h), k))
        cone_sizes.append(len(Cs))
    hi, lo, scale, clq = (np.concatenate(a) for a in (hi_l, lo_l, scale_l, cl_l))
    nrow = hi.size
    key = hi.astype(np.int64) * D + lo
    order_k = np.lexsort((clq, key))                    # positions grouped, cliques in order
    sorted_key = key[order_k]
    first = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
    owner_of_grp = order_k[first]
    owner_row = np.empty(nrow, int)                     # the owner's cone row of each row's position
    owner_row[order_k] = owner_of_grp[np.cumsum(first) - 1]
    is_owner = np.zeros(nrow, bool)
    is_owner[owner_of_grp] = True
    others = np.flatnonzero(~is_owner)
    u_var = np.full(nrow, -1)
    u_var[others] = n0 + np.arange(len(others))
    uniq_keys = sorted_key[first]
    lmi_key = lmi.i.astype(np.int64) * D + lmi.j
    gpos = np.searchsorted(uniq_keys, lmi_key)
    if np.any(uniq_keys[np.minimum(gpos, len(uniq_keys) - 1)] != lmi_key):
        raise RuntimeError("an LMI entry is outside the clique cover (pattern factorisation failed)")
    lmi_row = owner_of_grp[gpos]
    Az = sp.coo_matrix(lmi.A)
    rows = np.concatenate([lmi_row[Az.row], others, owner_row[others]])
    cols = np.concatenate([Az.col, u_var[others], u_var[others]])
    vals = np.concatenate([-scale[lmi_row[Az.row]] * Az.data, -scale[others], scale[owner_row[others]]])
    A_psd = sp.coo_matrix((vals, (rows, cols)), shape=(nrow, n0 + len(others)))
    b_psd = np.zeros(nrow)
    np.add.at(b_psd, lmi_row, scale[lmi_row] * lmi.c)
    return A_psd, b_psd, cone_sizes, len(others)


def _svec_block_rows(params, n_roles, nvar, t_index, sign_x: float, sign_t: float):
    """Rows of A for the cones s = svec(sign_x M_r + sign_t t I) per role (NX x NX), s = -A x."""
    n = params.shape[1]
    hi, lo, sc = _svec_positions(n)
    k = len(hi)
    par = params[:, hi, lo]                                                            # [roles, k]
    rr = np.arange(n_roles)[:, None] * k + np.arange(k)[None]
    diag = (hi == lo).astype(float)
    data = np.concatenate([(-sign_x * sc[None] * np.ones((n_roles, 1))).ravel(), np.tile(-sign_t * diag, n_roles)])
    return sp.coo_matrix((data, (np.concatenate([rr.ravel(), rr.ravel()]),
                                 np.concatenate([par.ravel(), np.full(rr.size, t_index)]))), shape=(k * n_roles, nvar))


def _bounded_blocks(params, counts, nvar, t_index, *, lower: bool, bound: float, q_sign: float, nx: int, m: int):
    """The constraints and objective shared by both stages: every block (X_i or P_i) on the
    right side of t I, t against ``bound``, and q = q_sign (t + w mean tr / NX) (minimised)."""
    import clarabel

    n_roles = len(counts)
    sign = 1.0 if lower else -1.0
    A_b = _svec_block_rows(params, n_roles, nvar, t_index, sign_x=sign, sign_t=-sign)  # +-(M_r - t I) >= 0
    A_t = sp.coo_matrix(([-sign], ([0], [t_index])), shape=(1, nvar))                  # +-(t - bound) >= 0
    q = np.zeros(nvar)
    q[t_index] = q_sign
    diag = params[:, np.arange(nx), np.arange(nx)]
    np.add.at(q, diag.ravel(), q_sign * (TRACE_WEIGHT / (nx * m)) * np.repeat(counts, nx))
    k = nx * (nx + 1) // 2
    cones = [clarabel.PSDTriangleConeT(nx)] * n_roles + [clarabel.NonnegativeConeT(1)]
    return sp.vstack([A_b, A_t]), np.r_[np.zeros(k * n_roles), -sign * bound], cones, q


def solve_decomposed(team: SampledTeam, *, margin: float, p_max: float, roles=None, attack_gain=None,
                     solver_options: dict | None = None, verbose: bool = False,
                     sigma: float | None = None) -> tuple[SDPSolution, dict]:
    """LMI (2) (block structure, in X = P^-1 and Y = K_s X) through :func:`chordal_sdp`.

    Same objective as the direct route: max t + w mean tr X_i / NX with X_i >= t I >= I / p_max.
    Returns the solution (X, K_s = Y X^-1) and a dict of sizes and times."""
    t0 = time.perf_counter()
    prob = build_lmi(team, structure="block", margin=margin, roles=roles, attack_gain=attack_gain, sigma=sigma,
                     strict=STRICT)
    nz = prob.nz
    A, b, cones, q = _bounded_blocks(prob.X_params, np.bincount(prob.roles), nz + 1, nz, lower=True,
                                     bound=1.0 / p_max, q_sign=-1.0, nx=team.nx, m=team.robots)
    cliques, cut = clique_cover(prob.lmi, prob.row_robot, team.coupling)
    status, x, info = chordal_sdp(prob.lmi, q, A, b, cones, solver_options={**STAGE1_OPTIONS, **(solver_options or {})},
                                  verbose=verbose, cliques=cliques)
    info["cut_pairs"] = cut
    return _stage_one_solution(prob, status, x, 1e3 * (time.perf_counter() - t0)), info


def _stage_one_solution(prob, status, x, solve_ms) -> SDPSolution:
    """X and K_s = Y X^-1 from stage 1's last iterate, or no solution when it is unusable.

    The solver's word is not needed: a finite last iterate (NumericalError or
    InsufficientProgress near the optimum happen from a few hundred robots on) is returned and
    decided by the full-team check."""
    D = prob.lmi.size
    if not (status in ("optimal", "optimal_inaccurate", "solver_error", "user_limit") and np.isfinite(x).all()):
        return SDPSolution(status, None, None, solve_ms, D)
    try:
        X, Ks = prob.unpack(x[:prob.nz])
    except np.linalg.LinAlgError:
        return SDPSolution(status, None, None, solve_ms, D)
    if not np.all(np.linalg.eigvalsh(X) > 0):
        return SDPSolution(status, None, None, solve_ms, D)
    return SDPSolution(status, X, Ks, solve_ms, D)


def _attack_columns(team: SampledTeam, robots=None) -> np.ndarray:
    """Columns of B_d (inputs) of ``robots`` (default: the attacked ones), NU per robot."""
    r = team.active if robots is None else np.asarray(robots, int)
    return (team.nu * r[:, None] + np.arange(team.nu)[None]).ravel()


def _mean_terms(team: SampledTeam, K_s):
    """F = A_d + B_d K_s [N, N] and G = B_d bar-Delta^1/2 on the attacked inputs [N, NU M_a]."""
    Ad, Bd = sp.csr_matrix(team.Ad), sp.csr_matrix(team.Bd)
    F = (Ad + Bd @ sp.csr_matrix(K_s)).tocsr()
    cols = _attack_columns(team)
    G = (Bd[:, cols] @ sp.diags(np.repeat(np.sqrt(team.beta[team.active]), team.nu))).tocsr()
    return F, G


def _variance_pairs(team: SampledTeam, Bd):
    """The pairs (l, i) of the variance term in P coordinates: robot l moved by robot i's
    attacked input, 0 < beta_i < 1; with ``pos`` [M], robot i's index among the attacked."""
    from .team import input_blocks

    act = team.active
    pos = -np.ones(team.robots, int)
    pos[act] = np.arange(len(act))
    rows_l, cols_i = input_blocks(Bd, team.robots)
    keep = (pos[cols_i] >= 0) & (team.beta[cols_i] < 1)
    return rows_l[keep], cols_i[keep], pos


def _variance_form(team: SampledTeam, Pv, Bd, nzd: int):
    """sum_p M_p' P_l(p) M_p (module docstring of ``mean_square``) as an AffineCOO in P."""
    from .mean_square import bd_blocks

    nx, nu, N = team.nx, team.nu, team.nx * team.robots
    rows_l, cols_i, pos = _variance_pairs(team, Bd)
    if not len(rows_l):
        return None
    npair = len(rows_l)
    bl = bd_blocks(Bd, rows_l, cols_i, nx, nu) * np.sqrt(1 - team.beta[cols_i])[:, None, None]   # [pairs, NX, NU]
    r = (nx * np.arange(npair)[:, None, None] + np.arange(nx)[None, :, None]) * np.ones((1, 1, nu), int)
    c = N + (nu * pos[cols_i][:, None, None] + np.arange(nu)[None, None, :]) * np.ones((1, nx, 1), int)
    W = sp.csr_matrix((bl.ravel(), (r.ravel(), c.ravel())), shape=(nx * npair, nzd))
    sel = sp.csr_matrix((np.ones(nx * npair), (np.arange(nx * npair), (nx * rows_l[:, None] + np.arange(nx)).ravel())),
                        shape=(nx * npair, N))
    Pp = Pv.left(sel).right(sel.T).keep(lambda r_, c_: r_ // nx == c_ // nx)
    return Pp.right(W).left(W.T)


def p_form_lmi(team: SampledTeam, K_s, *, margin: float, roles=None):
    """-(J(P) + tau T D_x) >= 0 as a SparseLMI in the parameters of P = blockdiag(P_i), for a
    fixed defence gain K_s [NU M, NX M]: condition (1) is affine in P once K_s is fixed, and in
    these coordinates the margin tau T D is not shrunk by the congruence (``build_lmi``)."""
    from . import sdp

    m, nx = team.robots, team.nx
    N, T = nx * m, team.step
    nb = team.nu * len(team.active)
    nzd = N + nb
    Pv, npar, pdiag, pparam = sdp.block_diagonal_variable(m, nx, roles)
    F, G = _mean_terms(team, K_s)
    M0 = sp.hstack([F, G]).tocsr()                                                     # [N, nzd]
    Ex = sp.hstack([sp.identity(N), sp.csr_matrix((N, nb))]).tocsr()
    total = Pv.right(M0).left(M0.T) + Pv.right(Ex).left(Ex.T).scale(-1.0)
    var = _variance_form(team, Pv, sp.csr_matrix(team.Bd), nzd)
    if var is not None:
        total = total + var
    K = sp.csr_matrix(K_s)
    Qbar = sp.csr_matrix(blockdiag(team.Q_blocks + margin * team.d[:, None, None] * np.eye(nx)[None]))
    Rs = sp.kron(sp.identity(m), team.R_s, format="csr")
    C = sp.block_diag([T * (Qbar + K.T @ Rs @ K), -T * sp.kron(sp.identity(len(team.active)), team.R_a)]).tocsr()
    total = total + sdp.AffineCOO.constant(C)
    lmi = sdp.assemble([nzd], {(0, 0): total.scale(-1.0)}, npar)
    return lmi, npar, pdiag, pparam


def solve_p_form(team: SampledTeam, K_s, *, margin: float, p_max: float, roles=None,
                 solver_options: dict | None = None, verbose: bool = False):
    """P for a fixed K_s: min t + w mean tr P_i / NX s.t. (1) with margin and P_i <= t I <= p_max I.
    Returns (status, P [M, NX, NX] or None, info)."""
    lmi, npar, pdiag, pparam = p_form_lmi(team, K_s, margin=margin, roles=roles)
    _, role = np.unique(np.arange(team.robots) if roles is None else np.asarray(roles), return_inverse=True)
    A, b, cones, q = _bounded_blocks(pparam, np.bincount(role), npar + 1, npar, lower=False, bound=p_max,
                                     q_sign=1.0, nx=team.nx, m=team.robots)
    row_robot = np.r_[np.arange(team.nx * team.robots) // team.nx, np.repeat(team.active, team.nu)]
    cliques, cut = clique_cover(lmi, row_robot, team.coupling)
    status, x, info = chordal_sdp(lmi, q, A, b, cones, solver_options={**STAGE2_OPTIONS, **(solver_options or {})},
                                  verbose=verbose, cliques=cliques)
    info["cut_pairs"] = cut
    if not np.isfinite(x).all() or status in ("infeasible", "infeasible_inaccurate", "unbounded",
                                                "unbounded_inaccurate"):
        return status, None, info
    P = x[pparam][role]
    return status, (P + np.swapaxes(P, 1, 2)) / 2, info


# ----------------------------------------------------------------------------- full-team check
def joint_form(team: SampledTeam, P, K_s, K_a=None) -> tuple[sp.csr_matrix, int]:
    """The left-hand side of (1) as one sparse symmetric matrix in z = (x, b) (tau = 0).

    With ``K_a`` [NU M, NX M] given, the attack is that gain (no b; condition for that
    attacker); otherwise b is free (the worst case).  Returns (J, N = NX M)."""
    m, nu = team.robots, team.nu
    N, T = team.nx * m, team.step
    Pg = sp.csr_matrix(blockdiag(P)) if np.ndim(P) == 3 else sp.csr_matrix(P)
    Bd = sp.csr_matrix(team.Bd)
    K = sp.csr_matrix(K_s)
    F, G = _mean_terms(team, K)
    Qbar = sp.csr_matrix(blockdiag(team.Q_blocks))
    Rs = sp.kron(sp.identity(m), team.R_s, format="csr")
    if K_a is not None:
        Ka = sp.csr_matrix(K_a)
        Fm = (F + Bd @ sp.diags(np.repeat(team.beta, nu)) @ Ka).tocsr()
        J = Fm.T @ Pg @ Fm - Pg + T * (Qbar + K.T @ Rs @ K - Ka.T @ sp.kron(sp.diags(team.beta), team.R_a) @ Ka)
        J = J + _noise_term(team, Pg, Ka)
        return ((J + J.T) / 2).tocsr(), N
    act = team.active
    cols = _attack_columns(team)
    H_xx = F.T @ Pg @ F - Pg + T * (Qbar + K.T @ Rs @ K)
    H_xb = F.T @ Pg @ G
    BPB = (Bd[:, cols].T @ Pg @ Bd[:, cols]).tocsr()
    blk = sp.kron(sp.identity(len(act)), np.ones((nu, nu)), format="csr")
    w = np.sqrt(np.repeat(1 - team.beta[act], nu))
    H_bb = G.T @ Pg @ G + sp.diags(w) @ BPB.multiply(blk) @ sp.diags(w) - T * sp.kron(sp.identity(len(act)), team.R_a)
    J = sp.bmat([[H_xx, H_xb], [H_xb.T, H_bb]], format="csr")
    return ((J + J.T) / 2).tocsr(), N


def _noise_term(team: SampledTeam, Pg, Ka) -> sp.csr_matrix:
    """sum_i beta_i (1 - beta_i) (B_d,i K_a,i)' P (B_d,i K_a,i) = K_n' W K_n, with
    W = blockdiag_i(beta_i (1 - beta_i) B_d,i' P B_d,i) over the robots with 0 < beta_i < 1."""
    nu = team.nu
    var = team.beta * (1 - team.beta)
    noisy = np.flatnonzero(var > 0)
    N = Ka.shape[1]
    if not len(noisy):
        return sp.csr_matrix((N, N))
    Bd = sp.csr_matrix(team.Bd)
    cols = _attack_columns(team, noisy)
    BPB = (Bd[:, cols].T @ Pg @ Bd[:, cols]).tocsr()
    blk = sp.kron(sp.identity(len(noisy)), np.ones((nu, nu)), format="csr")
    w = sp.diags(np.sqrt(np.repeat(var[noisy], nu)))
    Kn = sp.csr_matrix(Ka)[cols]
    return (Kn.T @ (w @ BPB.multiply(blk) @ w) @ Kn).tocsr()


def negative_definite(J) -> bool:
    """J < 0, decided by the pivots of a symmetric sparse factorisation of -J (no pivoting:
    Sylvester's law of inertia).  A breakdown (zero pivot) counts as not definite."""
    from scipy.sparse.linalg import splu

    try:
        lu = splu(sp.csc_matrix(-J), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    except RuntimeError:
        return False
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return False
    piv = lu.U.diagonal()
    return bool(np.all(np.isfinite(piv)) and np.all(piv > 0))


def _margin_shift(team: SampledTeam, J, nx: int) -> sp.dia_matrix:
    """T D_x on the x part of z = (x, b): the margin's direction in condition (1)."""
    Dx = np.zeros(J.shape[0])
    Dx[:nx] = np.repeat(team.d, team.nx) * team.step
    return sp.diags(Dx)


def holds_with_margin(team: SampledTeam, P, K_s, margin: float) -> bool:
    """One pivot test: J + margin T D_x < 0 on the full team (cheaper than :func:`largest_margin`)."""
    J, nx = joint_form(team, P, K_s)
    return negative_definite(J + margin * _margin_shift(team, J, nx))


def largest_margin(team: SampledTeam, P, K_s, *, rel: float = 1e-3, hi: float = 10.0, J=None) -> float:
    """The largest tau with J + tau T D_x < 0 (bisection with :func:`negative_definite`), or a
    value <= 0 when J itself is not negative semidefinite: -lmi_max_eig of the direct route."""
    if J is None:
        J, nx = joint_form(team, P, K_s)
    else:
        nx = team.nx * team.robots
    shift = _margin_shift(team, J, nx)
    if not negative_definite(J):
        return -_bisect(lambda t: negative_definite(J - t * shift), rel, iters=30)
    lo, up = 0.0, hi
    while negative_definite(J + up * shift) and up < 1e6:
        lo, up = up, 2 * up
    for _ in range(40):
        mid = 0.5 * (lo + up)
        lo, up = (mid, up) if negative_definite(J + mid * shift) else (lo, mid)
        if up - lo <= rel * max(lo, 1e-12):
            break
    return lo


def _bisect(ok, rel: float, iters: int) -> float:
    """The smallest t > 0 with ok(t) (doubling, then bisection to ``rel``)."""
    lo, up = 0.0, 1.0
    while not ok(up) and up < 1e6:
        lo, up = up, 2 * up
    for _ in range(iters):
        mid = 0.5 * (lo + up)
        lo, up = (mid, up) if not ok(mid) else (lo, mid)
        if up - lo <= rel * up:
            break
    return up


def worst_attack_gain(team: SampledTeam, P, K_s, J=None) -> np.ndarray:
    """The full-information worst-case attack gain [NU M, NX M] (dense) for P and K_s, sparse solve."""
    from scipy.sparse.linalg import splu

    m, nu = team.robots, team.nu
    act = team.active
    Ka = np.zeros((nu * m, team.nx * m))
    if not len(act):
        return Ka
    if J is None:
        J, _ = joint_form(team, P, K_s)
    nx = team.nx * m
    H_bb = sp.csc_matrix(J[nx:, nx:])
    H_bx = J[nx:, :nx].toarray()
    Kb = -splu(H_bb).solve(H_bx)
    Ka[_attack_columns(team)] = Kb / np.repeat(np.sqrt(team.beta[act]), nu)[:, None]
    return Ka


def radius_bound(team: SampledTeam, P, K_s, K_a, *, rel: float = 1e-4) -> float:
    """c with L*(P) <= c P for the loop with gains K_s, K_a (all global): rho(L) <= c.

    L*(P) = Fbar' P Fbar + sum_i beta_i (1 - beta_i) (B_d,i K_a,i)' P (B_d,i K_a,i) is the
    adjoint of the second-moment operator; L*(P) <= c P gives L*^k(P) <= c^k P, so E V(x_k)
    <= c^k V(x_0) and rho(L) <= c.  When L*(P) - P < 0 (pivot test), c < 1 is the generalised
    eigenvalue nearest 1 (shift-invert Lanczos); otherwise bisection on the pivot test."""
    Pg = sp.csr_matrix(blockdiag(P)) if np.ndim(P) == 3 else sp.csr_matrix(P)
    Ad, Bd = sp.csr_matrix(team.Ad), sp.csr_matrix(team.Bd)
    Ks, Ka = sp.csr_matrix(K_s), sp.csr_matrix(K_a)
    Fbar = (Ad + Bd @ (Ks + sp.diags(np.repeat(team.beta, team.nu)) @ Ka)).tocsr()
    Ls = Fbar.T @ Pg @ Fbar + _noise_term(team, Pg, Ka)
    Ls = ((Ls + Ls.T) / 2).tocsr()
    if negative_definite(Ls - Pg):
        c = _nearest_one(Ls, Pg)
        return c if c is not None else _contraction_bisection(Ls, Pg)
    lo, up = 1.0, 2.0
    while not negative_definite(Ls - up * Pg) and up < 1e6:
        lo, up = up, 2 * up
    for _ in range(60):
        mid = 0.5 * (lo + up)
        lo, up = (lo, mid) if negative_definite(Ls - mid * Pg) else (mid, up)
        if up - lo <= rel * up:
            break
    return up


def _nearest_one(Ls, Pg):
    """The generalised eigenvalue of (L*(P), P) nearest 1, when every one is below 1: then it is
    the largest, and shift-invert at 1 resolves it even when 1 - c is 1e-5 (long chains)."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigsh

    try:
        ev = eigsh(sp.csc_matrix(Ls), k=1, M=sp.csc_matrix(Pg), sigma=1.0, which="LM", return_eigenvectors=False,
                   tol=1e-12)
    except (ArpackError, ArpackNoConvergence, RuntimeError):
        return None
    c = float(ev.max())
    return c if c < 1.0 else None


def _contraction_bisection(Ls, Pg) -> float:
    """c < 1 with L*(P) <= c P by bisection on log(1 - c) (resolves 1 - c to about 1 %)."""
    lo, up = 0.0, 1.0
    for _ in range(200):
        mid = 1.0 - np.sqrt((1.0 - lo) * max(1.0 - up, 1e-16))
        lo, up = (lo, mid) if negative_definite(Ls - mid * Pg) else (mid, up)
        if (1.0 - lo) <= 1.01 * (1.0 - up) or 1.0 - up <= 1e-15:
            break
    return up


# ----------------------------------------------------------------------------- the large-team route
#: Margin of the retry of stage 1 relative to ``margin`` (see :func:`synthesise_large`).
RETRY_MARGIN = 30.0


def synthesise_large(team: SampledTeam, n: int, *, margin: float, p_max: float,
                     solver_options: dict | None = None):
    """The mean-square certificate of a large team, verified on the full team (a Synthesis).

    Stage 1 solves LMI (2) through its decomposition (:func:`solve_decomposed`) for the gains
    K_s and P = X^-1.  In X coordinates the margin tau T D of (1) shrinks to about
    tau T D / lambda_max(P)^2, below the solver's accuracy once P is in the hundreds, so the P
    of stage 1 can miss (1) on the full team by more than tau.  Stage 2 then fixes K_s and
    solves (1) for P directly (:func:`solve_p_form`, affine in P, the margin unshrunk).  If that
    fails too, stage 1 is repeated with ``RETRY_MARGIN`` times the margin (gains with room to
    spare) before stage 2.  Whatever P is returned, ``feasible`` is decided by
    :func:`largest_margin` on the full team (sparse pivots), never by a solver status.
    """
    t0 = time.perf_counter()
    info: dict = {"route": "decomposed"}
    P, Ks, status = _two_stages(team, margin=margin, p_max=p_max, solver_options=solver_options, info=info)
    info["decomposition"] = _decomposition_words(info)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    if P is None:
        return _no_certificate(team, n, status, info, solve_ms, p_max)
    return _full_team_result(team, P, Ks, status, info, solve_ms)


def _two_stages(team: SampledTeam, *, margin: float, p_max: float, solver_options, info: dict):
    """(P, K_s, status) of the first attempt whose P passes the full-team test with the margin
    (stage 1's P, else stage 2's) within the bound p_max, or (None, K_s, status).

    A solver that stops early (numerical error) can leave a P that passes the test but exceeds
    p_max; it is refused, as the bound is part of what the caller asked for."""
    Ks = None
    status, sigma = "not_run", None

    def usable(P, K_s, tau) -> bool:
        if P is None:
            return False
        eig = np.linalg.eigvalsh(P)
        return bool(np.all(eig > 0) and eig.max() <= p_max * (1 + P_MAX_RTOL) and holds_with_margin(team, P, K_s, tau))

    for k, m1 in enumerate((margin, RETRY_MARGIN * margin)):
        sol, i1 = solve_decomposed(team, margin=m1, p_max=p_max, solver_options=solver_options, sigma=sigma)
        info.update({f"stage1_{k}_{key}": v for key, v in i1.items()})
        status = sol.status
        # the retry scales the LMI to the size of X that the first attempt found (or expects)
        sigma = (float(np.median(np.linalg.eigvalsh(sol.X))) if sol.X is not None
                 else team.step / max(1.0, team.robots / 20))
        if sol.X is None:
            continue
        Ks = sol.K_s
        P1 = np.linalg.inv(sol.X)
        P1 = (P1 + np.swapaxes(P1, 1, 2)) / 2
        if usable(P1, Ks, 0.5 * margin):
            info["stage"] = f"1 (attempt {k})"
            return P1, Ks, status
        st2, P2, i2 = solve_p_form(team, Ks, margin=margin, p_max=p_max, solver_options=solver_options)
        if st2 in NUMERICAL_FAILURE and not usable(P2, Ks, 0.0):
            info.update({f"stage2_{k}_unrefined_{key}": i2[key] for key in ("iterations", "clarabel_ms")})
            info[f"stage2_{k}_unrefined_status"] = st2
            st2, P2, i2 = solve_p_form(team, Ks, margin=margin, p_max=p_max,
                                       solver_options={**(solver_options or {}), **STAGE2_REFINED})
        info.update({f"stage2_{k}_{key}": v for key, v in i2.items()})
        status = st2
        if usable(P2, Ks, 0.0):
            info["stage"] = f"2 (attempt {k})"
            return P2, Ks, status
    return None, Ks, status


def _decomposition_words(info: dict) -> str:
    """What the decomposition was: exact (Agler) or a sufficient cover (cut robot pairs)."""
    cut = max((v for k, v in info.items() if k.endswith("_cut_pairs")), default=0)
    if not cut:
        return "chordal (exact, Agler)"
    return (f"chordal cover with {cut} robot pairs of a cycle of the graph cut out (sufficient, not necessary: "
            "the full-team check decides)")


def _no_certificate(team: SampledTeam, n: int, status: str, info: dict, solve_ms: float, p_max: float):
    """The failed Synthesis.  Its reason names the bound p_max: the block-diagonal P grows with
    the team, and a large team fails on the bound before anything else (docs/measurements.md
    section 4)."""
    from .diagnosis import status_words
    from .result import Synthesis

    m, nx, nu = team.robots, team.nx, team.nu
    reason = (status_words(status) if status not in ("optimal", "optimal_inaccurate") else
              "the decomposed SDP returned matrices that fail the full-team check, also after re-solving for P with "
              "the gains fixed and after a retry with a larger margin")
    reason += (f" (large-team route; lambda_max(P) of a block-diagonal certificate grows with the team and may need "
               f"more than p_max = {p_max:g}, which [costs] terminal_bound or lmi --p-max raises)")
    return Synthesis(False, reason, status, np.full((m, nx, nx), np.nan), np.zeros((m, nu, n)),
                     np.zeros((m, nu, n)), None, 0.0, {**info}, solve_ms, "block", "worst-case attacker",
                     formulation="mean-square")


def _full_team_result(team: SampledTeam, P, Ks, status: str, info: dict, solve_ms: float):
    """The Synthesis of a P that passed: the largest margin, the attacker's concavity and the
    worst-case attack gain, all on the full team (one joint form, sparse pivots)."""
    from .result import Synthesis
    from .team import globalise_gain, localise_gain, truncation

    J, nx = joint_form(team, P, Ks)
    tau_max = largest_margin(team, P, Ks, J=J)
    concave = negative_definite(J[nx:, nx:]) if J.shape[0] > nx else True
    Ka_star = worst_attack_gain(team, P, Ks, J=J)
    coupling = team.coupling
    K_s = localise_gain(Ks.toarray() if sp.issparse(Ks) else Ks, coupling)
    K_a = localise_gain(Ka_star, coupling)
    eig = np.linalg.eigvalsh(P)
    res = {"lmi_max_eig": -tau_max, "min_eig_P": float(eig.min()), "attack_concave": bool(concave),
           "defence_gain_truncation": truncation(Ks, coupling), "attack_gain_truncation": truncation(Ka_star, coupling),
           "max_eig_P": float(eig.max()), "full_team_check": "sparse pivots of condition (1) on all robots", **info}
    holds = bool(tau_max > 0 and concave and res["min_eig_P"] > 0)
    tau = 0.5 * tau_max if holds else 0.0
    return Synthesis(holds, "" if holds else "the full-team check fails (large-team route)", status, P, K_s, K_a, None,
                     tau, res, solve_ms, "block", "worst-case attacker", X=None, P_global=None,
                     K_s_global=globalise_gain(K_s, coupling, sparse=True),
                     K_a_global=globalise_gain(K_a, coupling, sparse=True), formulation="mean-square",
                     inequality_holds=holds, extra={"K_a_full_information": Ka_star})
