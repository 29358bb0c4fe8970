"""Affine matrix expressions as sparse coordinate lists, assembled into one sparse LMI.

An LMI with structured variables (block-diagonal X, graph-structured Y) is written here as
blocks M(z) = M_0 + sum_k z_k M_k kept as coordinate lists (row, column, parameter, value):
products with sparse constant matrices cost O(nnz), never a Kronecker product, so the same
builder serves 2 robots and 1000.  The assembled LMI (:class:`SparseLMI`) lists its structural
nonzeros in the lower triangle; it is handed to cvxpy as one cone (small teams, where Clarabel
decomposes it itself) or decomposed into its chordal cliques (:mod:`workbench.certificates.large`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


def solve_clarabel(prob, options: dict, overrides: dict | None = None) -> str:
    """Solve the cvxpy problem ``prob`` with Clarabel (``options`` updated by ``overrides``) and
    return its status; a solver failure is the status ``"solver_error"``, never an exception."""
    import warnings

    import cvxpy as cp

    opts = {**options, **(overrides or {})}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "inaccurate" is reported through the status
            prob.solve(solver=cp.CLARABEL, **opts)
        return str(prob.status)
    except cp.error.SolverError:
        return "solver_error"


def _expand(indptr, indices, data, keys):
    """For each k in ``keys``, the (index, value) pairs of row/column k of a compressed matrix.
    Returns (owner [n], index [n], value [n]): owner points back into ``keys``."""
    start, stop = indptr[keys], indptr[keys + 1]
    count = stop - start
    owner = np.repeat(np.arange(len(keys)), count)
    offs = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    pos = np.repeat(start, count) + offs
    return owner, indices[pos], data[pos]


@dataclass
class AffineCOO:
    """M(z) = C + sum over (r, c, p, v) of v z_p e_r e_c', shape (rows, cols).

    Attributes
    ----------
    shape : (int, int)
    r, c, p, v : arrays
        The parameter-dependent entries (duplicates are summed).
    cr, cc, cv : arrays
        The constant entries.
    """

    shape: tuple
    r: np.ndarray
    c: np.ndarray
    p: np.ndarray
    v: np.ndarray
    cr: np.ndarray
    cc: np.ndarray
    cv: np.ndarray

    @classmethod
    def variable(cls, shape, r, c, p) -> "AffineCOO":
        e = np.zeros(0, int)
        return cls(tuple(shape), np.asarray(r), np.asarray(c), np.asarray(p), np.ones(len(r)), e, e, np.zeros(0))

    @classmethod
    def constant(cls, value) -> "AffineCOO":
        C = sp.coo_matrix(value)
        e = np.zeros(0, int)
        return cls(C.shape, e, e, e, np.zeros(0), C.row.astype(int), C.col.astype(int), C.data.astype(float))

    def left(self, A) -> "AffineCOO":
        """A M(z), A a constant [k, rows]."""
        A = sp.csc_matrix(A)
        o, i, a = _expand(A.indptr, A.indices, A.data, self.r)
        co, ci, ca = _expand(A.indptr, A.indices, A.data, self.cr)
        return AffineCOO((A.shape[0], self.shape[1]), i, self.c[o], self.p[o], self.v[o] * a,
                         ci, self.cc[co], self.cv[co] * ca)

    def right(self, B) -> "AffineCOO":
        """M(z) B, B a constant [cols, k]."""
        B = sp.csr_matrix(B)
        o, j, b = _expand(B.indptr, B.indices, B.data, self.c)
        co, cj, cb = _expand(B.indptr, B.indices, B.data, self.cc)
        return AffineCOO((self.shape[0], B.shape[1]), self.r[o], j, self.p[o], self.v[o] * b,
                         self.cr[co], cj, self.cv[co] * cb)

    def T(self) -> "AffineCOO":
        return AffineCOO(self.shape[::-1], self.c, self.r, self.p, self.v, self.cc, self.cr, self.cv)

    def scale(self, a: float) -> "AffineCOO":
        return AffineCOO(self.shape, self.r, self.c, self.p, self.v * a, self.cr, self.cc, self.cv * a)

    def __add__(self, other: "AffineCOO") -> "AffineCOO":
        if self.shape != other.shape:
            raise ValueError(f"shapes {self.shape} and {other.shape} differ")
        cat = np.concatenate
        return AffineCOO(self.shape, cat([self.r, other.r]), cat([self.c, other.c]), cat([self.p, other.p]),
                         cat([self.v, other.v]), cat([self.cr, other.cr]), cat([self.cc, other.cc]),
                         cat([self.cv, other.cv]))

    def keep(self, mask_fn) -> "AffineCOO":
        """Only the entries (r, c) where ``mask_fn(r, c)`` is True."""
        k, kc = mask_fn(self.r, self.c), mask_fn(self.cr, self.cc)
        return AffineCOO(self.shape, self.r[k], self.c[k], self.p[k], self.v[k], self.cr[kc], self.cc[kc], self.cv[kc])

    def evaluate(self, z) -> np.ndarray:
        """The dense value at z (tests, small matrices)."""
        out = np.zeros(self.shape)
        np.add.at(out, (self.r, self.c), self.v * np.asarray(z)[self.p])
        np.add.at(out, (self.cr, self.cc), self.cv)
        return out


@dataclass
class SparseLMI:
    """L(z) = sym, listed by its structural nonzeros in the lower triangle.

    Attributes
    ----------
    size : int
        D, the matrix dimension.
    i, j : int arrays [E]
        Positions, i >= j, unique.
    A : csr [E, nz]
        Coefficients of the parameters at each position.
    c : array [E]
        Constant at each position.
    """

    size: int
    i: np.ndarray
    j: np.ndarray
    A: sp.csr_matrix
    c: np.ndarray

    @property
    def nz(self) -> int:
        return self.A.shape[1]

    def dense(self, z) -> np.ndarray:
        """The symmetric matrix at z (small teams and tests)."""
        vals = self.A @ np.asarray(z) + self.c
        L = np.zeros((self.size, self.size))
        L[self.i, self.j] = vals
        L[self.j, self.i] = vals
        return L

    def vec_map(self):
        """(S [D^2, nz], c [D^2]): vec(L(z)) = S z + c, column-major, both triangles (cvxpy)."""
        D = self.size
        off = np.flatnonzero(self.i != self.j)
        sel = np.concatenate([np.arange(len(self.i)), off])
        rows = np.concatenate([self.i + self.j * D, self.j[off] + self.i[off] * D])
        A = sp.coo_matrix(self.A[sel])
        S = sp.csr_matrix((A.data, (rows[A.row], A.col)), shape=(D * D, self.nz))
        c = np.zeros(D * D)
        c[rows] = self.c[sel]
        return S, c


def assemble(sizes, blocks: dict, nz: int) -> SparseLMI:
    """A symmetric block matrix from its lower blocks ``{(R, C): AffineCOO}`` (R >= C).

    Diagonal blocks must be symmetric (their strictly upper entries are ignored)."""
    off = np.r_[0, np.cumsum(sizes)].astype(int)
    D = int(off[-1])
    I, J, P, V = [], [], [], []
    for (R, C), blk in blocks.items():
        if R < C:
            raise ValueError("give lower blocks only")
        if blk.shape != (sizes[R], sizes[C]):
            raise ValueError(f"block {(R, C)} has shape {blk.shape}, expected {(sizes[R], sizes[C])}")
        for r, c, p, v in ((blk.r, blk.c, blk.p, blk.v), (blk.cr, blk.cc, np.full(len(blk.cr), -1), blk.cv)):
            gi, gj = off[R] + r, off[C] + c
            keep = gi >= gj
            I.append(gi[keep]), J.append(gj[keep]), P.append(p[keep]), V.append(v[keep])
    I, J, P, V = (np.concatenate(a) for a in (I, J, P, V))
    keep = V != 0
    I, J, P, V = I[keep], J[keep], P[keep], V[keep]
    key = I.astype(np.int64) * D + J
    uniq, inv = np.unique(key, return_inverse=True)
    var = P >= 0
    A = sp.csr_matrix((V[var], (inv[var], P[var])), shape=(len(uniq), nz))
    A.sum_duplicates()
    c = np.bincount(inv[~var], weights=V[~var], minlength=len(uniq))
    return SparseLMI(D, (uniq // D).astype(int), (uniq % D).astype(int), A, c)


def block_diagonal_variable(m: int, size: int, roles=None, offset: int = 0):
    """blockdiag(X_0..X_{m-1}) [m size, m size] of symmetric X_i from free parameters.

    Robots with equal ``roles`` share one X.  Returns ``(AffineCOO, n_params, diag_index,
    param_index)``: ``diag_index`` [n_roles, size] are the parameters on the diagonals and
    ``param_index`` [n_roles, size, size] the parameter of each entry."""
    _, role = np.unique(np.arange(m) if roles is None else np.asarray(roles), return_inverse=True)
    n_roles = int(role.max()) + 1
    iu = np.triu_indices(size)
    k = len(iu[0])
    pidx = np.zeros((size, size), int)
    pidx[iu] = np.arange(k)
    pidx[iu[1], iu[0]] = np.arange(k)
    i, a, b = np.meshgrid(np.arange(m), np.arange(size), np.arange(size), indexing="ij")
    X = AffineCOO.variable((m * size, m * size), (size * i + a).ravel(), (size * i + b).ravel(),
                           (offset + k * role[i] + pidx[a, b]).ravel())
    param = offset + k * np.arange(n_roles)[:, None, None] + pidx[None]
    return X, k * n_roles, param[:, np.arange(size), np.arange(size)], param


def structured_gain_variable(pattern: np.ndarray, rows_per: int, cols_per: int, offset: int = 0):
    """Y [rows_per m, cols_per m], free on the blocks (i, j) where ``pattern[i, j]`` and zero
    elsewhere.  Returns ``(AffineCOO, n_params)``."""
    m = pattern.shape[0]
    blocks = np.argwhere(pattern)
    nb = len(blocks)
    k, a, b = np.meshgrid(np.arange(nb), np.arange(rows_per), np.arange(cols_per), indexing="ij")
    Y = AffineCOO.variable((rows_per * m, cols_per * m), (rows_per * blocks[k, 0] + a).ravel(),
                           (cols_per * blocks[k, 1] + b).ravel(), (offset + rows_per * cols_per * k + cols_per * a + b).ravel())
    return Y, rows_per * cols_per * nb
