r"""Linear algebra of the team: selections, stacked (global) matrices, lifted sums, sampling.

Notation (used by every module of :mod:`workbench.certificates`; NX, NU are the robot
model's dimensions, 4 and 2 for the unicycle): the team state x = col(x_0, ..., x_{M-1})
[NX M]; robot i's padded neighbourhood state x_{N_i} = E_i x [n], n = NX (K + 1), own state
first (padding slots are zero rows of E_i); A_{N_i} [NX, n] and B_i [NX, NU] the linearisation
at the reference (``problem.linearise``); the stacked A [NX M, NX M] (block row i = A_{N_i} E_i)
and B = blockdiag(B_i) [NX M, NU M]; d_j = 1 + the number of robots listening to robot j, so
that sum_i E_i^T (I_{K+1} kron Q) E_i = blockdiag(d_j Q).  The dimensions are read from the
shapes of the arrays passed in.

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
    """Global A [NX M, NX M] and B [NX M, NU M] from A_{N_i} [M, NX, n], B_i [M, NX, NU] (padding dropped)."""
    A, Bg = stacked_sparse(A_n, B, coupling)
    return A.toarray(), Bg.toarray()


def stacked_sparse(A_n: np.ndarray, B: np.ndarray, coupling) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """:func:`stacked` as CSR matrices (duplicate slots are summed, as in the dense version)."""
    m, nx, n = A_n.shape
    nu = B.shape[2]
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    # entry (robot i, row a, slot s, column b) -> (NX i + a, NX idx[i, s] + b)
    ii, aa, ss, bb = np.meshgrid(np.arange(m), np.arange(nx), np.arange(k1), np.arange(nx), indexing="ij")
    vals = A_n.reshape(m, nx, k1, nx) * real[:, None, :, None]
    rows = nx * ii + aa
    cols = nx * idx[ii, ss] + bb
    keep = vals != 0
    A = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(nx * m, nx * m))
    bi, ba, bc = np.meshgrid(np.arange(m), np.arange(nx), np.arange(nu), indexing="ij")
    Bg = sp.csr_matrix((B.ravel(), ((nx * bi + ba).ravel(), (nu * bi + bc).ravel())), shape=(nx * m, nu * m))
    Bg.eliminate_zeros()
    return A, Bg


def lift(L: np.ndarray, coupling) -> np.ndarray:
    """sum_i E_i^T L_i E_i [NX M, NX M] from local n x n matrices L [M, n, n] (padding dropped)."""
    m = L.shape[0]
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    nx = L.shape[1] // k1
    G = np.zeros((m, nx, m, nx))
    for a in range(k1):
        for b in range(k1):  # slot pairs, not robots
            w = (real[:, a] & real[:, b])[:, None, None]
            np.add.at(G, (idx[:, a], slice(None), idx[:, b], slice(None)),
                      L[:, nx * a:nx * a + nx, nx * b:nx * b + nx] * w)
    return G.reshape(nx * m, nx * m)


def localise_gain(K: np.ndarray, coupling) -> np.ndarray:
    """Global gain [NU M, NX M] -> local K_i [M, NU, n] on x_{N_i} (zero on padding slots).

    Entries of K outside robot i's neighbourhood are dropped (see :func:`truncation`)."""
    m = coupling.robots
    idx, real = selection(coupling)
    K = K.toarray() if sp.issparse(K) else np.asarray(K)
    nu, nx = K.shape[0] // m, K.shape[1] // m
    K4 = K.reshape(m, nu, m, nx)
    rows = np.arange(m)
    blocks = K4[rows[:, None], :, idx, :] * real[..., None, None]          # [M, K+1, NU, NX]
    return blocks.transpose(0, 2, 1, 3).reshape(m, nu, -1)


def globalise_gain(K: np.ndarray, coupling, sparse: bool = False):
    """Local K_i [M, NU, n] -> global [NU M, NX M] (the inverse of :func:`localise_gain`)."""
    m, nu, n = K.shape
    idx, real = selection(coupling)
    k1 = idx.shape[1]
    nx = n // k1
    ii, aa, ss, bb = np.meshgrid(np.arange(m), np.arange(nu), np.arange(k1), np.arange(nx), indexing="ij")
    vals = K.reshape(m, nu, k1, nx) * real[:, None, :, None]
    keep = vals != 0
    out = sp.csr_matrix((vals[keep], ((nu * ii + aa)[keep], (nx * idx[ii, ss] + bb)[keep])), shape=(nu * m, nx * m))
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
    """Per-robot blocks of sum_i E_i^T Q_i E_i + margin D: d_j (Q + margin I) [M, NX, NX]."""
    d = listeners(coupling)
    Q_block = np.asarray(Q_block)
    return d[:, None, None] * (Q_block[None] + margin * np.eye(Q_block.shape[0])[None])


# ----------------------------------------------------------------------------- sampling
def discretise(A, B, step: float):
    r"""Zero-order-hold discretisation over ``step``: (A_d, B_d) = (e^{AT}, \int_0^T e^{As} ds B).

    Computed as the exponential of the augmented matrix [[A, B], [0, 0]] T (Van Loan), dense
    (``scipy.linalg.expm``) for dense input and sparse (``scipy.sparse.linalg.expm``) for
    sparse input.  For the unicycle error model the exponential keeps the sparsity of the graph
    exactly: with the states ordered (positions; headings and speeds), A = [[W, C], [0, 0]] with
    W block diagonal (the reference's rotation), so every power of A, and of the augmented
    matrix, is [[W^k, W^{k-1} C], [0, 0]] with the pattern of [W, C].  The sparse path therefore
    costs O(nnz) (:func:`sparse_expm`), a fraction of a second at 1000 robots.
    """
    n, k = B.shape
    if sp.issparse(A) or sp.issparse(B):
        aug = sp.bmat([[sp.csr_matrix(A), sp.csr_matrix(B)], [None, sp.csr_matrix((k, k))]]).tocsr() * step
        E = sparse_expm(aug)
        E.data[np.abs(E.data) < 1e-300] = 0.0
        E.eliminate_zeros()
        return E[:n, :n].tocsr(), E[:n, n:].tocsr()
    from scipy.linalg import expm

    aug = np.zeros((n + k, n + k))
    aug[:n, :n], aug[:n, n:] = A, B
    E = expm(aug * step)
    return E[:n, :n], E[:n, n:]


def sparse_expm(M, *, tol: float = 1e-17) -> sp.csr_matrix:
    """e^M of a sparse M by its Taylor series after scaling by 2^-s (||M / 2^s||_1 <= 1/2),
    then squaring s times.

    The series converges to ``tol`` relative in about 15 sparse products, each O(nnz) when the
    powers of M keep its pattern (the unicycle's sampling matrices, see :func:`discretise`);
    scipy's Pade approximant instead solves with one right-hand side per column, dense in M.  A series whose terms fill in (more than 50 times the entries of M) falls back
    to scipy's ``expm``."""
    M = sp.csr_matrix(M)
    norm = float(abs(M).sum(axis=0).max()) if M.nnz else 0.0
    s = int(np.ceil(np.log2(norm / 0.5))) if norm > 0.5 else 0
    Ms = M / 2.0**s
    E = sp.identity(M.shape[0], format="csr")
    term = E
    for k in range(1, 60):
        term = (term @ Ms) / k
        E = E + term
        if term.nnz > 50 * max(M.nnz, M.shape[0]):
            from scipy.sparse.linalg import expm

            return sp.csr_matrix(expm(M.tocsc()))
        if not term.nnz or abs(term).max() <= tol * abs(E).max():
            break
    for _ in range(s):
        E = E @ E
    return E.tocsr()


def input_blocks(Bd, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero 4 x 2 blocks of a sampled B_d [4M, 2M]: pairs (l, i) with B_d[l, i] != 0.

    Robot i's input moves its own state and, within one step, the positions of the robots that
    listen to it, so B_d has the graph's pattern (not blockdiag(B_i) as in continuous time).
    Returns ``(rows, cols)`` [P] (robot l, robot i), sorted by i then l.
    """
    nx, nu = Bd.shape[0] // m, Bd.shape[1] // m
    if sp.issparse(Bd):
        Bc = sp.coo_matrix(Bd)
        keep = Bc.data != 0
        pairs = np.unique(np.stack([Bc.row[keep] // nx, Bc.col[keep] // nu], axis=1), axis=0)
    else:
        nz = np.abs(np.asarray(Bd)).reshape(m, nx, m, nu).max(axis=(1, 3)) > 0
        pairs = np.argwhere(nz)
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    return pairs[order, 0], pairs[order, 1]
