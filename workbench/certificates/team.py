r"""Linear algebra of the team: selections, stacked (global) matrices, lifted sums, sampling.

Notation (used by every module of :mod:`workbench.certificates`): the team state
x = col(x_0, ..., x_{M-1}) [4M]; robot i's padded neighbourhood state x_{N_i} = E_i x [n],
n = 4 (K + 1), own state first (padding slots are zero rows of E_i); A_{N_i} [4, n] and
B_i [4, 2] the linearisation at the reference (``problem.linearise``); the stacked A [4M, 4M]
(block row i = A_{N_i} E_i) and B = blockdiag(B_i) [4M, 2M]; d_j = 1 + the number of robots
listening to robot j, so that sum_i E_i^T (I_{K+1} kron Q) E_i = blockdiag(d_j Q).

Dense helpers (``stacked``, ``lift``) are for teams of up to a few hundred robots; the
``*_sparse`` variants build the same matrices as ``scipy.sparse`` arrays from the edge lists
without any [4M, 4M] dense intermediate.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def selection(coupling) -> tuple[np.ndarray, np.ndarray]:
    """Slot -> robot map of x_{N_i}: ``idx`` [M, K+1] (own index first) and ``real`` [M, K+1]."""
    m = coupling.robots
    idx = np.concatenate([np.arange(m)[:, None], coupling.neighbours], axis=1)
    real = np.concatenate([np.ones((m, 1), bool), coupling.mask], axis=1)
    return idx, real


def stacked(A_n: np.ndarray, B: np.ndarray, coupling) -> tuple[np.ndarray, np.ndarray]:
    """Global A [4M, 4M] and B [4M, 2M] from A_{N_i} [M, 4, n], B_i [M, 4, 2] (padding dropped)."""
    A, Bg = stacked_sparse(A_n, B, coupling)
    return A.toarray(), Bg.toarray()


def stacked_sparse(A_n: np.ndarray, B: np.ndarray, coupling) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """:func:`stacked` as CSR matrices (duplicate slots are summed, as in the dense version)."""
    m, _, n = A_n.shape
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    # entry (robot i, row a, slot s, column b) -> (4 i + a, 4 idx[i, s] + b)
    ii, aa, ss, bb = np.meshgrid(np.arange(m), np.arange(4), np.arange(k1), np.arange(4), indexing="ij")
    vals = A_n.reshape(m, 4, k1, 4) * real[:, None, :, None]
    rows = 4 * ii + aa
    cols = 4 * idx[ii, ss] + bb
    keep = vals != 0
    A = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(4 * m, 4 * m))
    bi, ba, bc = np.meshgrid(np.arange(m), np.arange(4), np.arange(2), indexing="ij")
    Bg = sp.csr_matrix((B.ravel(), ((4 * bi + ba).ravel(), (2 * bi + bc).ravel())), shape=(4 * m, 2 * m))
    Bg.eliminate_zeros()
    return A, Bg


def lift(L: np.ndarray, coupling) -> np.ndarray:
    """sum_i E_i^T L_i E_i [4M, 4M] from local n x n matrices L [M, n, n] (padding dropped)."""
    m = L.shape[0]
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    G = np.zeros((m, 4, m, 4))
    for a in range(k1):
        for b in range(k1):  # slot pairs, not robots
            w = (real[:, a] & real[:, b])[:, None, None]
            np.add.at(G, (idx[:, a], slice(None), idx[:, b], slice(None)), L[:, 4 * a:4 * a + 4, 4 * b:4 * b + 4] * w)
    return G.reshape(4 * m, 4 * m)


def localise_gain(K: np.ndarray, coupling) -> np.ndarray:
    """Global gain [2M, 4M] -> local K_i [M, 2, n] on x_{N_i} (zero on padding slots).

    Entries of K outside robot i's neighbourhood are dropped (see :func:`truncation`)."""
    m = coupling.robots
    idx, real = selection(coupling)
    K = K.toarray() if sp.issparse(K) else np.asarray(K)
    K4 = K.reshape(m, 2, m, 4)
    rows = np.arange(m)
    blocks = K4[rows[:, None], :, idx, :] * real[..., None, None]          # [M, K+1, 2, 4]
    return blocks.transpose(0, 2, 1, 3).reshape(m, 2, -1)


def globalise_gain(K: np.ndarray, coupling, sparse: bool = False):
    """Local K_i [M, 2, n] -> global [2M, 4M] (the inverse of :func:`localise_gain`)."""
    m, _, n = K.shape
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    ii, aa, ss, bb = np.meshgrid(np.arange(m), np.arange(2), np.arange(k1), np.arange(4), indexing="ij")
    vals = K.reshape(m, 2, k1, 4) * real[:, None, :, None]
    keep = vals != 0
    out = sp.csr_matrix((vals[keep], ((2 * ii + aa)[keep], (4 * idx[ii, ss] + bb)[keep])), shape=(2 * m, 4 * m))
    return out if sparse else out.toarray()


def truncation(K_global, coupling) -> float:
    """Relative Frobenius norm of the part of a global gain outside the neighbourhoods."""
    K = K_global.toarray() if sp.issparse(K_global) else np.asarray(K_global)
    kept = globalise_gain(localise_gain(K, coupling), coupling)
    total = np.linalg.norm(K)
    return float(np.linalg.norm(K - kept) / total) if total > 0 else 0.0


def listeners(coupling) -> np.ndarray:
    """d_j = 1 + number of robots with robot j in a real neighbour slot [M]."""
    m = coupling.robots
    return 1.0 + np.bincount(coupling.neighbours[coupling.mask], minlength=m)


def blockdiag(blocks) -> np.ndarray:
    """Dense blockdiag of ``blocks`` [M, r, c] -> [M r, M c]."""
    blocks = np.asarray(blocks)
    m, r, c = blocks.shape
    out = np.zeros((m, r, m, c))
    out[np.arange(m), :, np.arange(m), :] = blocks
    return out.reshape(m * r, m * c)


def team_weights(Q_block, coupling, margin: float = 0.0) -> np.ndarray:
    """Per-robot blocks of sum_i E_i^T Q_i E_i + margin D: d_j (Q + margin I) [M, 4, 4]."""
    d = listeners(coupling)
    return d[:, None, None] * (np.asarray(Q_block)[None] + margin * np.eye(4)[None])


# ----------------------------------------------------------------------------- sampling
def discretise(A, B, step: float):
    r"""Zero-order-hold discretisation over ``step``: (A_d, B_d) = (e^{AT}, \int_0^T e^{As} ds B).

    Computed as the exponential of the augmented matrix [[A, B], [0, 0]] T (Van Loan), dense
    (``scipy.linalg.expm``) for dense input and sparse (``scipy.sparse.linalg.expm``) for
    sparse input.  For the unicycle error model the exponential keeps the sparsity of the graph
    exactly: with the states ordered (positions; headings and speeds), A = [[W, C], [0, 0]] with
    W block diagonal (the reference's rotation), so every power of A, and of the augmented
    matrix, is [[W^k, W^{k-1} C], [0, 0]] with the pattern of [W, C].  The sparse path therefore
    costs O(nnz), about 1 s at 1000 robots.
    """
    n, k = B.shape
    if sp.issparse(A) or sp.issparse(B):
        from scipy.sparse.linalg import expm as sparse_expm

        aug = sp.bmat([[sp.csr_matrix(A), sp.csr_matrix(B)], [None, sp.csr_matrix((k, k))]]).tocsc() * step
        E = sparse_expm(aug).tocsr()
        E.data[np.abs(E.data) < 1e-300] = 0.0
        E.eliminate_zeros()
        return E[:n, :n].tocsr(), E[:n, n:].tocsr()
    from scipy.linalg import expm

    aug = np.zeros((n + k, n + k))
    aug[:n, :n], aug[:n, n:] = A, B
    E = expm(aug * step)
    return E[:n, :n], E[:n, n:]


def input_blocks(Bd, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero 4 x 2 blocks of a sampled B_d [4M, 2M]: pairs (l, i) with B_d[l, i] != 0.

    Robot i's input moves its own state and, within one step, the positions of the robots that
    listen to it, so B_d has the graph's pattern (not blockdiag(B_i) as in continuous time).
    Returns ``(rows, cols)`` [P] (robot l, robot i), sorted by i then l.
    """
    if sp.issparse(Bd):
        Bc = sp.coo_matrix(Bd)
        keep = Bc.data != 0
        pairs = np.unique(np.stack([Bc.row[keep] // 4, Bc.col[keep] // 2], axis=1), axis=0)
    else:
        nz = np.abs(np.asarray(Bd)).reshape(m, 4, m, 2).max(axis=(1, 3)) > 0
        pairs = np.argwhere(nz)
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    return pairs[order, 0], pairs[order, 1]
