r"""The continuous-time certificate: the paper's inequality (eq. ``Lyapunov-equation``), as an LMI.

This is the paper's formulation, kept for comparison (``workbench lmi --formulation continuous``).
It certifies the *expected continuous-time* loop; the sampled plant (beta_t held over each
step) can contradict it, which :mod:`workbench.certificates.checks` measures, and
:mod:`workbench.certificates.mean_square` states the condition for the sampled plant.

The paper's terminal-penalty condition (eq. ``Lyapunov-equation``) asks, for every robot i,
for P_i > 0, gains K_{N_s,i}, K_{N_a,i} acting on the padded neighbourhood state x_{N_i},
matrices Gamma_{N_i} with sum_i Gamma_{N_i} <= 0, and tau_P > 0 with

.. math::

    L_i := \operatorname{sym}\big(T_i^\top P_i (A_{N_i} + B_i K_{s,i} + \beta_i B_i K_{a,i})\big)
           + Q_i^* \;\le\; -\tau_P I + \Gamma_{N_i},
    \qquad Q_i^* = Q_i + K_{s,i}^\top R_s K_{s,i} - \beta_i K_{a,i}^\top R_a K_{a,i},

where sym(M) = M + M^T (the paper's ``2 T' P B K`` read as a quadratic form), T_i = [I_4, 0] the
selection x_i = T_i x_{N_i}, A_{N_i} [4, n] and B_i [4, 2] the linearisation at the origin
(``problem.linearise(0)``).  **Expectation over the Bernoulli activation**: the paper's
inequality weights the attack by beta_i; this is the expected generator of x'Px under
u = u_s + beta_t u_a with E[beta_t] = beta_i (exact, since the derivative is linear in
beta_t), and E[beta_t |u_a|^2_{R_a}] = beta_i |u_a|^2_{R_a}.  We use exactly that.

Global form
-----------
Let E_i be the selection x_{N_i} = E_i x of the stacked team state x [4M] (zero rows on
padding slots), S_i = T_i E_i, A the stacked linearisation (block row i = A_{N_i} E_i),
B = blockdiag(B_i), P = blockdiag(P_i), K_s, K_a the stacked gains (block row i =
K_{s,i} E_i).  Since sum_i S_i^T P_i S_i = P,

.. math::

    G := \sum_i E_i^\top L_i E_i = \operatorname{sym}\big(P(A + B K_s + B \beta K_a)\big)
         + \bar Q + K_s^\top \bar R_s K_s - K_a^\top \beta \bar R_a K_a,

with \bar Q = sum_i E_i^T Q_i E_i = blockdiag(d_j Q_block) (d_j = 1 + number of robots that
listen to robot j), \bar R = blockdiag(R), beta = blockdiag(beta_i I_2), and the lifted
margin sum_i E_i^T (tau I) E_i = tau D, D = blockdiag(d_j I_4).  The team condition is
G + tau D <= 0.  The split is then **by construction**: Gamma_{N_i} := L_i + tau_P I, so the
local inequality holds with equality and sum_i E_i^T Gamma_{N_i} E_i = G + tau_P D <= 0.

The worst-case attacker
-----------------------
The attack enters G through beta (sym(P B K_a) - K_a' R_a K_a), a concave quadratic in K_a
maximised by K_a = \bar R_a^{-1} B^T P (the game's best response, block diagonal, so robot i's
attacker acts on x_i only: K_{a,i} = [R_a^{-1} B_i^T P_i, 0]).  Substituting the maximiser,

.. math::

    \operatorname{sym}(P(A + B K_s)) + \bar Q + \tau D + K_s^\top \bar R_s K_s
    + P B \beta \bar R_a^{-1} B^\top P \le 0 .

This is the certificate against the attacker the game implies, not against a weak one
(K_a -> 0 would make Q^* trivially positive and certify nothing).  With unstructured K_s the
minimising defence is K_s = -\bar R_s^{-1} B^T P and the condition becomes the game Riccati
inequality A'P + PA + Q - P B (R_s^{-1} - beta R_a^{-1}) B' P <= -tau D (model.md).

Convex formulation (Conte et al. 2016 change of variables)
----------------------------------------------------------
Following Conte, Jones, Morari and Zeilinger (2016), "Distributed synthesis and stability of
cooperative distributed model predictive control for linear systems", take
X = P^{-1} = blockdiag(X_i) and Y_s = K_s X with the sparsity of the graph (block (i, j)
free only for j in {i} U N_i).  Because X is block diagonal, K_s = Y_s X^{-1} has the same
sparsity: robot i's defence acts only on x_{N_i}.  Congruence with X turns the condition into

.. math::

    \begin{bmatrix}
      AX + XA^\top + BY_s + Y_s^\top B^\top + B \beta \bar R_a^{-1} B^\top & X \bar Q_\tau^{1/2} & Y_s^\top \\
      \bar Q_\tau^{1/2} X & -I & 0 \\
      Y_s & 0 & -\bar R_s^{-1}
    \end{bmatrix} \preceq 0,
    \qquad \bar Q_\tau = \bar Q + \tau D,

(Schur complement), an LMI in (X, Y_s): the worst-case attack term P B beta R_a^{-1} B' P
becomes the constant B beta R_a^{-1} B' after congruence.  We maximise trace(X), i.e. seek the
smallest certified P.  The reported gains are the saddle point of the left-hand side for the
certified P: K_s = -\bar R_s^{-1} B^T P (the defender's best response; it minimises the
left-hand side over *all* K_s, so the inequality holds for it whenever it holds for the SDP's
Y_s X^{-1}, and because P and B are block diagonal it acts on x_i only, inside the graph
structure) and K_a = \bar R_a^{-1} B^T P.  With them Q_i^* = Q_i + P_i B_i N_i B_i^T P_i
(own block), N_i = R_s^{-1} - beta_i R_a^{-1}, positive definite exactly when N_i is.  The
SDP's own structured gain Y_s X^{-1} is kept (``Synthesis.K_s_global``) and checked as well.
tau = ``margin`` is fixed in the SDP; the reported tau_P is half the
largest margin the returned matrices admit a posteriori, so the certificate has slack.

Why the Riccati solution is comparable: the feasible set {P : Riccati inequality <= 0} has the
stabilising solution P_+ of the game Riccati equation (with Q_tau) as its least element, so
{X} has X_+ = P_+^{-1} as its greatest element.  With ``structure="full"`` (dense X and Y: the
centralised linearisation) max trace(X) therefore returns X = P_+^{-1}: **the comparable
quantity is X = P^{-1}**, compared to scipy's ``solve_continuous_are`` (tests, to 1e-6).  With
the block-diagonal structure X <= P_+^{-1} (the distributed certificate is more conservative).

A fixed attacker (``attacker="fixed"``, gain K on x_i, e.g. the paper's linear attack) gives
sym(AX + BY + B beta K_a X) + X (Q_tau - K_a' beta R_a K_a) X + Y' R_s Y <= 0; when
Q_tau - K_a' beta R_a K_a is indefinite its negative part is dropped (conservative).  Such a
certificate holds only against that attacker and is labelled so.

Infeasibility is explained structurally first: if N_i = R_s^{-1} - beta_i R_a^{-1} is negative
semidefinite for every robot, the worst-case term is -P B N B' P >= 0, so A'P + PA <= -Q < 0
would be needed, impossible because A has eigenvalues on the imaginary axis (integrators);
if a mode of A is not stabilisable through B (PBH test), no certificate exists either.
Otherwise the solver status is translated into words.

Checks that are true by construction are not reported: the split residual
max_i lambda_max(L_i + tau I - Gamma_i) is 0 and lambda_max(sum_i E_i^T Gamma_i E_i) equals
lambda_max(team LHS + tau D) by the definition of Gamma above; ``lmi_max_eig`` (the team
inequality, recomputed from P, K_s, K_a) is the one that carries information.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solve_continuous_are

from .diagnosis import status_words
from .result import Synthesis
from .sdp import solve_clarabel
from .team import blockdiag as _blockdiag
from .team import globalise_gain, lift, listeners, localise_gain, selection, stacked

STRUCTURES = ("block", "full")
ATTACKERS = ("worst", "fixed")

def game_riccati(A, B, Q, R_s, R_a, beta) -> np.ndarray | None:
    """Stabilising solution of A'P + PA + Q - P B (R_s^-1 - beta R_a^-1) B' P = 0, or None.

    ``R_s``, ``R_a`` are the global (block-diagonal) weights, ``beta`` the per-input weights
    [2M] (or a scalar).  None when R_s^-1 - beta R_a^-1 is not positive definite or scipy
    finds no stabilising solution.
    """
    beta = np.broadcast_to(np.asarray(beta, float), (R_s.shape[0],))
    N = np.linalg.inv(R_s) - np.diag(np.sqrt(beta)) @ np.linalg.inv(R_a) @ np.diag(np.sqrt(beta))
    if np.linalg.eigvalsh((N + N.T) / 2).min() <= 0:
        return None
    try:
        return solve_continuous_are(A, B, Q, np.linalg.inv(N))
    except (np.linalg.LinAlgError, ValueError):
        return None


# ----------------------------------------------------------------------------- verification
def verify(A_n, B, coupling, Q, R_s, R_a, beta, P, K_s, K_a, tau, Gamma, closed_loop: bool = True) -> dict:
    """Recompute the inequality from the returned matrices, without the solver.

    Returns
    -------
    dict
        ``lmi_max_eig``: lambda_max(sum_i E_i^T (L_i + tau I) E_i), the team inequality
        (< 0 certifies); ``min_eig_P``;
        ``min_eig_Qstar`` (over robots, real slots); ``spectral_abscissa`` of the expected
        closed loop A + B K_s + B beta K_a, and ``spectral_abscissa_defence`` (A + B K_s) and
        ``spectral_abscissa_attacked`` (A + B (K_s + K_a), attack always on);
        ``attack_best_response_residual``: max |K_a,i - [R_a^-1 B_i' P_i, 0]|.
    """
    m, nx, n = A_n.shape
    nu = B.shape[2]
    beta = np.asarray(beta, float)
    T = np.eye(nx, n)                                                                    # x_i = T x_{N_i}
    Acl = A_n + np.einsum("mij,mjk->mik", B, K_s + beta[:, None, None] * K_a)          # [M, NX, n]
    PA = np.einsum("ji,mjk,mkl->mil", T, P, Acl)                                         # [M, n, n]
    Qstar = (Q[None] + np.einsum("mji,jk,mkl->mil", K_s, R_s, K_s)
             - beta[:, None, None] * np.einsum("mji,jk,mkl->mil", K_a, R_a, K_a))        # [M, n, n]
    L = PA + PA.transpose(0, 2, 1) + Qstar
    eye = np.eye(n)
    G = lift(L + tau * eye, coupling)
    _, real = selection(coupling)
    realn = np.repeat(real, nx, axis=1)                                                   # [M, n]
    both = realn[:, :, None] & realn[:, None, :]
    big = 1e6 * np.abs(Qstar).max(initial=1.0)
    Qreal = np.where(both, Qstar, 0.0) + np.where(~realn, big, 0.0)[:, None, :] * np.eye(n)   # padding out of the min
    qmin = np.linalg.eigvalsh(Qreal).min()
    br = K_a[:, :, :nx] - np.einsum("ij,mkj,mkl->mil", np.linalg.inv(R_a), B, P)
    out = {
        "lmi_max_eig": float(np.linalg.eigvalsh((G + G.T) / 2).max()),
        "min_eig_P": float(np.linalg.eigvalsh(P).min()),
        "min_eig_Qstar": float(qmin),
        "attack_best_response_residual": float(np.abs(br).max() + np.abs(K_a[:, :, nx:]).max(initial=0.0)),
    }
    if closed_loop:
        Ag, Bg = stacked(A_n, B, coupling)
        Ks, Ka = globalise_gain(K_s, coupling), globalise_gain(K_a, coupling)
        bet = np.repeat(beta, nu)[:, None]
        out["spectral_abscissa"] = float(np.linalg.eigvals(Ag + Bg @ (Ks + bet * Ka)).real.max())
        out["spectral_abscissa_defence"] = float(np.linalg.eigvals(Ag + Bg @ Ks).real.max())
        out["spectral_abscissa_attacked"] = float(np.linalg.eigvals(Ag + Bg @ (Ks + Ka)).real.max())
    return out


def certify_margin(A_n, B, coupling, Q, R_s, R_a, beta, P, K_s, K_a) -> tuple[float, np.ndarray]:
    """tau_P and Gamma from the returned matrices: tau_P = half the largest margin tau with
    sum_i E_i^T (L_i + tau I) E_i <= 0 (<= 0 when there is none), Gamma_i = L_i + tau_P I."""
    m, nx, n = A_n.shape
    beta = np.asarray(beta, float)
    T = np.eye(nx, n)
    Acl = A_n + np.einsum("mij,mjk->mik", B, K_s + beta[:, None, None] * K_a)
    PA = np.einsum("ji,mjk,mkl->mil", T, P, Acl)
    L = (PA + PA.transpose(0, 2, 1) + Q[None] + np.einsum("mji,jk,mkl->mil", K_s, R_s, K_s)
         - beta[:, None, None] * np.einsum("mji,jk,mkl->mil", K_a, R_a, K_a))
    G = lift(L, coupling)
    dh = 1.0 / np.sqrt(np.repeat(listeners(coupling), nx))
    tau_max = -np.linalg.eigvalsh(dh[:, None] * ((G + G.T) / 2) * dh[None, :]).max()
    tau = 0.5 * tau_max if tau_max > 0 else 0.0
    return float(tau), L + tau * np.eye(n)


# ----------------------------------------------------------------------------- synthesis
def synthesise_continuous(A_n, B, coupling, Q_block, R_s, R_a, beta, *, structure: str = "block",
                          attacker: str = "worst", attack_gain=None, margin: float, p_max: float, roles=None,
                          solver_options: dict | None = None) -> Synthesis:
    """Solve the terminal-penalty LMI (module docstring) with cvxpy + CLARABEL.

    Parameters
    ----------
    A_n : array [M, NX, n]
        A_{N_i}.
    B : array [M, NX, NU]
        B_i.
    coupling : Coupling
        Neighbour structure of the linearisation.
    Q_block : array [NX, NX]
        Per-robot block of Q_i (Q_i = I_{K+1} kron Q_block).
    R_s, R_a : array [NU, NU]
    beta : array [M]
        beta_i.
    structure : {"block", "full"}
        ``block``: X = blockdiag(X_i), Y_s graph-structured (the distributed certificate).
        ``full``: dense X and Y_s (centralised; comparable with the game Riccati equation).
    attacker : {"worst", "fixed"}
        ``worst``: the game's maximising K_a = R_a^{-1} B' P.  ``fixed``: K_a = ``attack_gain``
        [NU, NX] on x_i (a certificate against that attacker only).
    margin : float
        tau used inside the SDP.
    p_max : float
        Bound P_i <= p_max I (X_i >= I / p_max), so that "feasible" means a usable P.
    roles : int array [M], optional
        Robots with equal role share one X_i (block structure only).
    """
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    if attacker not in ATTACKERS:
        raise ValueError(f"attacker must be one of {ATTACKERS}, got {attacker!r}")
    t0 = time.perf_counter()
    m, nx, n = A_n.shape
    nu = B.shape[2]
    beta = np.asarray(beta, float)
    Ag, Bg = stacked(A_n, B, coupling)
    w = _weights(Ag, Bg, coupling, Q_block, R_a, beta, margin=margin, attacker=attacker, attack_gain=attack_gain)
    X, Y, prob = _continuous_sdp(Bg, w, coupling, R_s, m, nx, nu, structure=structure, roles=roles, p_max=p_max)
    status = solve_clarabel(prob, {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 400},
                            solver_options)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    label = "worst-case attacker" if attacker == "worst" else "FIXED attacker (user-given K_a, not the worst case)"
    if status not in ("optimal", "optimal_inaccurate") or X.value is None:
        empty = dict(P=np.full((m, nx, nx), np.nan), K_s=np.zeros((m, nu, n)), K_a=np.zeros((m, nu, n)),
                     Gamma=np.zeros((m, n, n)), tau=0.0, residuals={}, solve_ms=solve_ms, structure=structure,
                     attacker=label)
        return Synthesis(False, status_words(status), status, **empty, formulation="continuous")
    Xv = np.asarray(X.value)
    Xv = (Xv + Xv.T) / 2
    Pg = np.linalg.inv(Xv)
    Pg = (Pg + Pg.T) / 2
    Kg = np.asarray(Y.value) @ Pg
    head = (status, solve_ms, label, Xv, Pg, Kg)
    if structure == "block":
        return _block_result(A_n, B, coupling, Q_block, R_s, R_a, beta, attacker, w, head)
    return _full_result(Ag, Bg, coupling, Q_block, R_s, R_a, beta, attacker, w, head)


@dataclass(frozen=True)
class _Weights:
    """The constant parts of the continuous LMI: Q_tau^1/2 (after the fixed attack's cost), the
    drift (with the fixed attack's mean), the worst attack's B beta R_a^-1 B', K_a (fixed)."""

    Qh: np.ndarray
    Aeff: np.ndarray
    Cconst: np.ndarray
    Ka_g: np.ndarray | None
    Kfix: np.ndarray | None
    dropped: bool
    d: np.ndarray


def _weights(Ag, Bg, coupling, Q_block, R_a, beta, *, margin, attacker, attack_gain) -> _Weights:
    m = len(beta)
    nx, nu = Q_block.shape[0], R_a.shape[0]
    N = nx * m
    d = listeners(coupling)
    Qtau = _blockdiag([d_j * (Q_block + margin * np.eye(nx)) for d_j in d])              # [N, N]
    if attacker == "fixed":
        Kfix = np.asarray(attack_gain, float).reshape(nu, nx)
        Ka_g = np.kron(np.eye(m), Kfix)
        W = Qtau - Ka_g.T @ np.kron(np.diag(beta), R_a) @ Ka_g
        ev, V = np.linalg.eigh((W + W.T) / 2)
        Qh = (V * np.sqrt(np.clip(ev, 0, None))) @ V.T
        Aeff = Ag + Bg @ np.kron(np.diag(beta), np.eye(nu)) @ Ka_g
        return _Weights(Qh, Aeff, np.zeros((N, N)), Ka_g, Kfix, bool(ev.min() < 0), d)
    ev, V = np.linalg.eigh(Qtau)
    Cconst = Bg @ np.kron(np.diag(beta), np.linalg.inv(R_a)) @ Bg.T                       # B beta R_a^-1 B'
    return _Weights((V * np.sqrt(ev)) @ V.T, Ag, Cconst, None, None, False, d)


def _structured_variables(coupling, m: int, nx: int, nu: int, roles):
    """X = blockdiag(X_i) [N, N] and Y_s [NU M, N] (graph-structured) as affine maps of free
    vectors (keeps cvxpy's canonicalisation fast)."""
    import cvxpy as cp

    N = nx * m
    _, role = np.unique(np.arange(m) if roles is None else np.asarray(roles), return_inverse=True)
    iu = np.triu_indices(nx)
    k = len(iu[0])
    pidx = np.zeros((nx, nx), int)
    pidx[iu], pidx[iu[::-1]] = np.arange(k), np.arange(k)
    i, r, c = np.meshgrid(np.arange(m), np.arange(nx), np.arange(nx), indexing="ij")
    rows = ((nx * i + c) * N + nx * i + r).ravel()                                       # column-major vec index
    Sx = sp.csr_matrix((np.ones(rows.size), (rows, (k * role[i] + pidx[r, c]).ravel())), shape=(N * N, k * (role.max() + 1)))
    xv = cp.Variable(Sx.shape[1])
    X = cp.reshape(Sx @ xv, (N, N), order="F")
    idx, real = selection(coupling)
    pattern = np.zeros((m, m), bool)
    pattern[np.repeat(np.arange(m), idx.shape[1])[real.ravel()], idx[real]] = True
    blocks = np.argwhere(pattern)
    kb, a, b = np.meshgrid(np.arange(len(blocks)), np.arange(nu), np.arange(nx), indexing="ij")
    rows = ((nx * blocks[kb, 1] + b) * (nu * m) + nu * blocks[kb, 0] + a).ravel()
    Sy = sp.csr_matrix((np.ones(rows.size), (rows, (nu * nx * kb + nx * a + b).ravel())),
                       shape=(nu * m * N, nu * nx * len(blocks)))
    yv = cp.Variable(Sy.shape[1])
    return X, cp.reshape(Sy @ yv, (nu * m, N), order="F")


def _continuous_sdp(Bg, w: _Weights, coupling, R_s, m: int, nx: int, nu: int, *, structure, roles, p_max):
    """(X, Y_s, cvxpy problem) of the continuous LMI (module docstring), objective max tr X."""
    import cvxpy as cp

    N = nx * m
    if structure == "block":
        X, Y = _structured_variables(coupling, m, nx, nu, roles)
    else:
        X, Y = cp.Variable((N, N), symmetric=True), cp.Variable((nu * m, N))
    AXBY = sp.csr_matrix(w.Aeff) @ X + sp.csr_matrix(Bg) @ Y
    Rs_inv = np.kron(np.eye(m), np.linalg.inv(R_s))
    lmi = cp.bmat([[AXBY + AXBY.T + w.Cconst, X @ w.Qh, Y.T],
                   [w.Qh @ X, -np.eye(N), np.zeros((N, nu * m))],
                   [Y, np.zeros((nu * m, N)), -Rs_inv]])
    cons = [(lmi + lmi.T) / 2 << 0, X >> np.eye(N) / p_max]
    return X, Y, cp.Problem(cp.Maximize(cp.trace(X)), cons)


def _diagonal_blocks(Pg, m: int, nx: int) -> np.ndarray:
    P = Pg.reshape(m, nx, m, nx)[np.arange(m), :, np.arange(m), :]                       # [M, NX, NX]
    return (P + P.transpose(0, 2, 1)) / 2


def _block_result(A_n, B, coupling, Q_block, R_s, R_a, beta, attacker, w: _Weights, head) -> Synthesis:
    """The block certificate: the players' best responses to P = blockdiag(P_i), rechecked."""
    status, solve_ms, label, Xv, Pg, Kg = head
    m, nx, n = A_n.shape
    nu = B.shape[2]
    P = _diagonal_blocks(Pg, m, nx)
    # The defender's best response to x'Px is -R_s^-1 B'P: it minimises the left-hand side
    # for the certified P, and it is block diagonal, hence inside the graph structure.
    K_s, K_a = np.zeros((m, nu, n)), np.zeros((m, nu, n))
    K_s[:, :, :nx] = -np.einsum("ij,mkj,mkl->mil", np.linalg.inv(R_s), B, P)
    K_a[:, :, :nx] = np.einsum("ij,mkj,mkl->mil", np.linalg.inv(R_a), B, P) if attacker == "worst" else w.Kfix
    Q = np.kron(np.eye(n // nx), Q_block)
    tau, Gamma = certify_margin(A_n, B, coupling, Q, R_s, R_a, beta, P, K_s, K_a)
    res = verify(A_n, B, coupling, Q, R_s, R_a, beta, P, K_s, K_a, tau, Gamma)
    # the SDP's own structured gain Y_s X^-1 certifies too (it is a feasible point)
    res["lmi_max_eig_sdp_gain"] = verify(A_n, B, coupling, Q, R_s, R_a, beta, P, localise_gain(Kg, coupling),
                                         K_a, tau, Gamma)["lmi_max_eig"]
    if attacker == "fixed":
        res.pop("attack_best_response_residual")
    ok, reason = _block_verdict(res, status, tau)
    if w.dropped:
        res["note_fixed"] = "the negative part of Q - K_a' beta R_a K_a was dropped (conservative)"
    return Synthesis(ok, reason, status, P, K_s, K_a, Gamma, tau, res, solve_ms, "block", label,
                     X=Xv, P_global=Pg, K_s_global=globalise_gain(K_s, coupling),
                     K_a_global=globalise_gain(K_a, coupling), formulation="continuous",
                     inequality_holds=bool(res["lmi_max_eig"] < 0 and tau > 0), extra={"K_s_sdp": Kg})


def _block_verdict(res: dict, status: str, tau: float) -> tuple[bool, str]:
    ok = res["lmi_max_eig"] < 0 and res["min_eig_P"] > 0 and tau > 0
    if not ok:
        return False, (f"the solver returned {status} but the independent check fails (lambda_max of the team "
                       f"inequality {res['lmi_max_eig']:.3g}, min eig P {res['min_eig_P']:.3g})")
    if res["min_eig_Qstar"] <= 0:
        return False, (f"the inequality holds but Q_i* = Q_i + K_s' R_s K_s - beta K_a' R_a K_a is not positive "
                       f"definite (min eig {res['min_eig_Qstar']:.3g}): the worst-case attack energy exceeds the "
                       "state weight")
    return True, ""


def _full_result(Ag, Bg, coupling, Q_block, R_s, R_a, beta, attacker, w: _Weights, head) -> Synthesis:
    """The centralised certificate; its per-robot P_i are the diagonal blocks (for display)."""
    status, solve_ms, label, Xv, Pg, _ = head
    m = len(beta)
    nx, nu = Q_block.shape[0], R_s.shape[0]
    n = nx * (coupling.slots + 1)
    P = Pg.reshape(m, nx, m, nx)[np.arange(m), :, np.arange(m), :]
    Rs_g = np.kron(np.eye(m), R_s)
    Ka_full = np.linalg.solve(np.kron(np.eye(m), R_a), Bg.T @ Pg) if attacker == "worst" else w.Ka_g
    Kg = -np.linalg.solve(Rs_g, Bg.T @ Pg)      # the defender's best response (dense here)
    betg = np.kron(np.diag(beta), np.eye(nu))
    Acl = Ag + Bg @ (Kg + betg @ Ka_full)
    Qg = _blockdiag([d_j * Q_block for d_j in w.d])
    G = Acl.T @ Pg + Pg @ Acl + Qg + Kg.T @ Rs_g @ Kg - Ka_full.T @ betg @ np.kron(np.eye(m), R_a) @ Ka_full
    Dm = np.repeat(w.d, nx)
    dh = 1 / np.sqrt(Dm)
    tau_max = -np.linalg.eigvalsh(dh[:, None] * (G + G.T) / 2 * dh[None, :]).max()
    tau = 0.5 * tau_max if tau_max > 0 else 0.0
    res = {"lmi_max_eig": float(np.linalg.eigvalsh((G + G.T) / 2 + tau * np.diag(Dm)).max()),
           "min_eig_P": float(np.linalg.eigvalsh(Pg).min()),
           "spectral_abscissa": float(np.linalg.eigvals(Acl).real.max())}
    ok = res["lmi_max_eig"] < 0 and res["min_eig_P"] > 0 and tau > 0
    return Synthesis(ok, "" if ok else f"independent check fails after solver status {status}", status, P,
                     localise_gain(Kg, coupling), localise_gain(Ka_full, coupling), np.zeros((m, n, n)), tau, res,
                     solve_ms, "full", label, X=Xv, P_global=Pg, K_s_global=Kg, K_a_global=Ka_full,
                     formulation="continuous", inequality_holds=bool(ok))
