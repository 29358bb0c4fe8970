"""Affine matrix expressions as sparse maps, assembled into one LMI for cvxpy + Clarabel.

An LMI with structured variables (block-diagonal X, graph-structured Y) written with cvxpy
atoms costs most of its time in canonicalisation.  Here every block is an affine map
z -> vec(M(z)) (column-major), stored as a sparse matrix ``S`` [r c, nz] and a constant; the
LMI is assembled from its lower blocks by index arithmetic, and cvxpy sees one affine
expression ``reshape(S z + c)`` per cone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class Affine:
    """M(z) = reshape(S z + c, (rows, cols), column-major).

    Attributes
    ----------
    S : sparse [rows cols, nz]
    c : array [rows, cols]
    """

    S: sp.csr_matrix
    c: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.c.shape

    @classmethod
    def constant(cls, value, nz: int) -> "Affine":
        value = value.toarray() if sp.issparse(value) else np.asarray(value, float)
        return cls(sp.csr_matrix((value.size, nz)), value)

    def left(self, A) -> "Affine":
        """A M(z): vec(A M) = (I kron A) vec(M)."""
        A = sp.csr_matrix(A)
        K = sp.kron(sp.identity(self.shape[1], format="csr"), A, format="csr")
        return Affine((K @ self.S).tocsr(), np.asarray(A @ self.c))

    def right(self, B) -> "Affine":
        """M(z) B: vec(M B) = (B' kron I) vec(M)."""
        B = sp.csr_matrix(B)
        K = sp.kron(B.T, sp.identity(self.shape[0], format="csr"), format="csr")
        return Affine((K @ self.S).tocsr(), np.asarray((sp.csr_matrix(self.c) @ B).toarray()))

    def T(self) -> "Affine":
        r, c = self.shape
        perm = (np.arange(r * c).reshape(c, r).T).ravel()       # vec(M') = perm vec(M)
        return Affine(self.S[perm].tocsr(), self.c.T.copy())

    def __add__(self, other: "Affine") -> "Affine":
        return Affine((self.S + other.S).tocsr(), self.c + other.c)

    def scale(self, a: float) -> "Affine":
        return Affine((self.S * a).tocsr(), self.c * a)


def symmetric_block(sizes, blocks: dict, nz: int) -> Affine:
    """Assemble a symmetric block matrix from its lower blocks ``{(r, c): Affine}`` (r >= c).

    Diagonal blocks must be symmetric; block (c, r) is the transpose of block (r, c).
    """
    off = np.r_[0, np.cumsum(sizes)]
    D = int(off[-1])
    rows, cols, vals = [], [], []
    const = np.zeros((D, D))
    for (R, C), blk in blocks.items():
        if R < C:
            raise ValueError("give lower blocks only")
        nr, nc = blk.shape
        if (nr, nc) != (sizes[R], sizes[C]):
            raise ValueError(f"block {(R, C)} has shape {(nr, nc)}, expected {(sizes[R], sizes[C])}")
        S = sp.coo_matrix(blk.S)
        i, j = S.row % nr, S.row // nr
        mirrors = [(off[R] + i, off[C] + j)] if R == C else [(off[R] + i, off[C] + j), (off[C] + j, off[R] + i)]
        for gi, gj in mirrors:
            rows.append(gi + gj * D)
            cols.append(S.col)
            vals.append(S.data)
        const[off[R]:off[R] + nr, off[C]:off[C] + nc] += blk.c
        if R != C:
            const[off[C]:off[C] + nc, off[R]:off[R] + nr] += blk.c.T
    S = sp.csr_matrix((np.concatenate(vals) if vals else np.zeros(0),
                       (np.concatenate(rows) if rows else np.zeros(0, int),
                        np.concatenate(cols) if cols else np.zeros(0, int))), shape=(D * D, nz))
    return Affine(S, const)


def to_cvxpy(expr: Affine, z):
    """The cvxpy expression of ``expr`` at the variable vector ``z``."""
    import cvxpy as cp

    r, c = expr.shape
    return cp.reshape(expr.S @ z + expr.c.ravel(order="F"), (r, c), order="F")


def block_diagonal_variable(m: int, size: int, roles=None, offset: int = 0):
    """Map from free parameters to vec(blockdiag(X_0..X_{m-1})), X_i symmetric [size, size].

    Robots with equal ``roles`` share one X.  Returns ``(S [(m size)^2, n_params], n_params,
    diag_index)`` where ``diag_index`` [n_roles, size] are the parameters on the diagonals.
    ``offset`` shifts the parameter columns (when z stacks several variables)."""
    _, role = np.unique(np.arange(m) if roles is None else np.asarray(roles), return_inverse=True)
    n_roles = int(role.max()) + 1
    iu = np.triu_indices(size)
    k = len(iu[0])
    pidx = np.zeros((size, size), int)
    pidx[iu] = np.arange(k)
    pidx[iu[1], iu[0]] = np.arange(k)
    N = m * size
    i, a, b = np.meshgrid(np.arange(m), np.arange(size), np.arange(size), indexing="ij")
    rows = (size * i + a) + (size * i + b) * N
    cols = offset + k * role[i] + pidx[a, b]
    S = sp.csr_matrix((np.ones(rows.size), (rows.ravel(), cols.ravel())), shape=(N * N, offset + k * n_roles))
    diag = k * np.arange(n_roles)[:, None] + pidx[np.arange(size), np.arange(size)][None, :]
    return S, k * n_roles, diag + offset


def structured_gain_variable(pattern: np.ndarray, rows_per: int, cols_per: int, offset: int = 0):
    """Map from free parameters to vec(Y), Y [rows_per m, cols_per m] free on the blocks (i, j)
    where ``pattern[i, j]`` is True and zero elsewhere.  Returns ``(S, n_params)``."""
    m = pattern.shape[0]
    blocks = np.argwhere(pattern)
    nb = len(blocks)
    R, C = rows_per * m, cols_per * m
    k, a, b = np.meshgrid(np.arange(nb), np.arange(rows_per), np.arange(cols_per), indexing="ij")
    rows = (rows_per * blocks[k, 0] + a) + (cols_per * blocks[k, 1] + b) * R
    cols = offset + rows_per * cols_per * k + cols_per * a + b
    S = sp.csr_matrix((np.ones(rows.size), (rows.ravel(), cols.ravel())), shape=(R * C, offset + rows_per * cols_per * nb))
    return S, rows_per * cols_per * nb


def pad_columns(S, nz: int) -> sp.csr_matrix:
    """``S`` with zero columns appended up to ``nz``."""
    S = sp.csr_matrix(S)
    return sp.csr_matrix((S.data, S.indices, S.indptr), shape=(S.shape[0], nz))
