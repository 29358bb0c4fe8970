r"""Checks of a certificate that do not trust the solver, on the sampled plant.

Every check starts from the returned matrices (P, K_s, K_a) and the problem, never from the
SDP's variables:

``mean_square_radius``
    The spectral radius of the second-moment operator of the linearised sampled loop
    x_{k+1} = (A_d + B_d (K_s + delta K_a)) x_k, delta_i ~ Bernoulli(beta_i) independent:

    .. math::

        \mathcal L(\Sigma) = E[F_\delta \Sigma F_\delta^\top]
          = \bar F \Sigma \bar F^\top + \textstyle\sum_i \beta_i (1 - \beta_i) G_i \Sigma G_i^\top,
        \quad \bar F = A_d + B_d (K_s + \bar\Delta K_a), \; G_i = B_{d,i} K_{a,i},

    so E[x_k x_k'] = L^k(E[x_0 x_0']) and the loop is mean-square stable iff rho(L) < 1.
    Computed directly: the Kronecker matrix E[F kron F] for small teams, Arnoldi (ARPACK) on
    the matrix-free operator otherwise.  L maps the PSD cone into itself, so rho(L) is an
    eigenvalue with a PSD eigenvector Sigma* (Krein-Rutman).
``mc_decay_rate``
    Monte Carlo of the same loop: ``paths`` (10^4) independent paths with activations drawn
    from a seeded Generator, started from N(0, Sigma*), for which E|x_k|^2 = rho^k tr Sigma*
    exactly; the estimate is (mean |x_K|^2 / mean |x_0|^2)^{1/K} with a delta-method 95 %
    interval.  The paths apply the sampled F_delta explicitly, so an operator built wrongly
    (a missed variance term, a wrong B_d) shows as a disagreement with ``mean_square_radius``.
``closed_loop_*``
    A short run of the workbench's own simulator (the nonlinear unicycle plant, RK4, input
    boxes) with u_s = K_s x_{N_i}, from initial errors of ``spread`` (1 mm, 1 mrad, 1 mm/s).
    Without attack the certificate promises V(x_{k+1}) <= (1 - c_0) V(x_k) on the
    linearisation, c_0 = T min_j lambda_min(d_j (Q + tau I), P_j); the check passes when the
    run does not diverge and V(x_K) <= (1 - c_0 / 2)^K V(x_0) (half the certified rate,
    leaving room for the nonlinearity at these errors).  It catches gains that the sampled
    plant rejects even when nothing is linear-unstable on paper (high gains that saturate the
    box, for example).  A second run with the worst-case attack u_a = K_a x_{N_i} and the
    Bernoulli activation (seeded) records ``closed_loop_attacked_rate`` (one realisation:
    information, not a pass/fail criterion; the mean-square radius is the attacked check).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import scipy.sparse as sp

#: Largest team state dimension N = 4M for which the Kronecker matrix [N^2, N^2] is formed.
DENSE_RADIUS_MAX = 24
#: Largest N for which the radius is computed exactly (Arnoldi on [N^2] vectors); above it the
#: large-team route bounds it through the certificate (``large.radius_bound``).
EXACT_RADIUS_MAX = 160
MC_PATHS = 10_000
MC_STEPS = 5
#: Largest paths x N of one Monte-Carlo batch (memory: 8 bytes each, twice).
MC_BUDGET = 2e7


def _dense(M) -> np.ndarray:
    return M.toarray() if sp.issparse(M) else np.asarray(M, float)


def _mean_and_noise(Ad, Bd, K_s, K_a, beta):
    """F-bar [N, N] and the noise factors (B_d S_i [N, 2], K_a,i [2, N], sigma_i^2) of robots with
    0 < beta_i < 1."""
    m = len(beta)
    Ad, Bd, Ks, Ka = (sp.csr_matrix(_dense(M)) if not sp.issparse(M) else M.tocsr() for M in (Ad, Bd, K_s, K_a))
    bet = sp.diags(np.repeat(beta, Bd.shape[1] // m))
    Fbar = (Ad + Bd @ (Ks + bet @ Ka)).tocsr()
    var = beta * (1 - beta)
    noisy = np.flatnonzero(var > 0)
    return Fbar, Bd, Ka, var, noisy, m


def second_moment_operator(Ad, Bd, K_s, K_a, beta):
    """The map Sigma -> L(Sigma) (module docstring) on dense symmetric [N, N] arrays."""
    Fbar, Bd, Ka, var, noisy, m = _mean_and_noise(Ad, Bd, K_s, K_a, beta)
    nu = Bd.shape[1] // m
    cols = (nu * noisy[:, None] + np.arange(nu)[None]).ravel()
    Bn = Bd[:, cols].tocsc()                                                           # [N, NU n_noisy]
    Kn = Ka[cols].tocsr()                                                              # [NU n_noisy, N]
    w = np.repeat(var[noisy], nu)
    blk = np.kron(np.eye(len(noisy)), np.ones((nu, nu))).astype(bool)

    def apply(S):
        out = Fbar @ (Fbar @ S).T
        if len(noisy):
            KSK = Kn @ (Kn @ S).T                                                      # [2n, 2n]
            inner = np.where(blk, KSK, 0.0) * np.sqrt(w[:, None] * w[None, :])
            out = out + Bn @ (Bn @ inner).T
        return np.asarray(out)

    return apply, Fbar.shape[0]


def mean_square_radius(Ad, Bd, K_s, K_a, beta, *, return_vector: bool = False):
    """rho(L), and optionally the PSD eigenvector Sigma* [N, N] (trace 1)."""
    apply, N = second_moment_operator(Ad, Bd, K_s, K_a, beta)
    if N <= DENSE_RADIUS_MAX:
        Fbar, Bd_, Ka_, var, noisy, m = _mean_and_noise(Ad, Bd, K_s, K_a, beta)
        Fd = Fbar.toarray()
        L = np.kron(Fd, Fd)
        nu = Bd_.shape[1] // m
        for i in noisy:  # noise terms of the small dense operator (N <= 24: at most 6 robots)
            G = Bd_[:, nu * i:nu * i + nu].toarray() @ Ka_[nu * i:nu * i + nu].toarray()
            L += var[i] * np.kron(G, G)
        ev, vec = np.linalg.eig(L)
    else:
        from scipy.sparse.linalg import LinearOperator, eigs

        op = LinearOperator((N * N, N * N), matvec=lambda v: apply(v.reshape(N, N)).ravel(), dtype=float)
        rng = np.random.default_rng(0)  # the Arnoldi start vector only: the radius does not depend on it
        v0 = np.eye(N).ravel() + 1e-3 * rng.standard_normal(N * N)
        ev, vec = eigs(op, k=min(6, N * N - 2), which="LM", v0=v0, tol=1e-10, maxiter=5000)
    rho = float(np.abs(ev).max())
    # rho itself is an eigenvalue (Krein-Rutman); complex pairs of the same modulus (lambda^2 of a
    # complex mode of F) have eigenvectors that are not PSD, so take the real positive one
    near = np.flatnonzero(np.abs(ev) >= rho * (1 - 1e-8))
    k = int(near[np.argmax(ev[near].real - 10 * np.abs(ev[near].imag))])
    vk = vec[:, k]
    v = np.real(vk / vk[np.argmax(np.abs(vk))]).reshape(N, N)                        # remove the phase
    if not return_vector:
        return rho
    v = (v + v.T) / 2
    v = v * np.sign(np.trace(v) or 1.0)
    w, V = np.linalg.eigh(v)
    S = (V * np.clip(w, 0, None)) @ V.T                                                  # PSD part
    return rho, S / max(np.trace(S), 1e-300)


def mc_decay_rate(Ad, Bd, K_s, K_a, beta, rng: np.random.Generator, *, paths: int = MC_PATHS,
                  steps: int = MC_STEPS, start=None, weight=None) -> dict:
    """Monte-Carlo per-step decay of E|x_k|^2 on the linearised sampled loop (module docstring).

    Parameters
    ----------
    rng : numpy.random.Generator
        Initial states, then activations, in that order.
    start : array [N, N], optional
        Covariance of x_0 (default: Sigma* of :func:`mean_square_radius`).
    weight : array [M, 4, 4], optional
        Measure E V(x_k) = E x_k' blockdiag(weight) x_k instead of E |x_k|^2 (large teams: from
        any start E V(x_{k+1}) <= c E V(x_k) when L*(P) <= c P, so the estimate must not exceed
        the bound c).

    Returns
    -------
    dict
        ``mc_decay_rate``, ``mc_decay_low``, ``mc_decay_high`` (95 %), ``mc_paths``,
        ``mc_steps``.
    """
    Fbar, Bd_, Ka_, var, noisy, m = _mean_and_noise(Ad, Bd, K_s, K_a, beta)
    N = Fbar.shape[0]
    beta = np.asarray(beta, float)
    if start is None:
        _, start = mean_square_radius(Ad, Bd, K_s, K_a, beta, return_vector=True)
    paths = int(min(paths, max(1000, MC_BUDGET // N)))
    nx, nu = N // m, Bd_.shape[1] // m
    # states are columns [N, paths]: CSR products then run row by row over contiguous memory,
    # with no transposed copy of the 10^7-entry state per product
    if np.ndim(start) == 3:   # a block-diagonal covariance [M, NX, NX] (large teams)
        w, V = np.linalg.eigh((start + np.swapaxes(start, 1, 2)) / 2)
        root = V * np.sqrt(np.clip(w, 0, None))[:, None, :]                              # [M, NX, NX]
        draw = rng.standard_normal((paths, m, nx))
        x = np.ascontiguousarray(np.einsum("mab,pmb->map", root, draw).reshape(N, paths))  # [N, paths]
    else:
        w, V = np.linalg.eigh((start + start.T) / 2)
        root = V * np.sqrt(np.clip(w, 0, None))                                         # [N, N]
        x = root @ rng.standard_normal((paths, N)).T                                     # [N, paths]
    # F_delta = Fbar + sum_i eps_i B_d,i K_a,i with eps_i = delta_i - beta_i
    Fbar, Ka_, Bd_ = Fbar.tocsr(), Ka_.tocsr(), Bd_.tocsr()

    def size(x):
        if weight is None:
            return np.einsum("ip,ip->p", x, x)
        xr = x.reshape(m, nx, len(x[0]))
        return np.einsum("mbp,mbp->p", np.einsum("mab,map->mbp", weight, xr), xr)

    n0 = size(x)
    for _ in range(steps):
        eps = (rng.random((paths, m)) < beta[None, :]) - beta[None, :]                  # [paths, M]
        x_next = Fbar @ x
        if len(noisy):   # eps is exactly 0 for every robot with beta_i in {0, 1}
            x_next += Bd_ @ ((Ka_ @ x) * np.repeat(eps.T, nu, axis=0))                  # [NU M, paths]
        x = x_next
    nK = size(x)
    ma, mc = nK.mean(), n0.mean()
    if not (np.isfinite(ma) and ma > 0 and mc > 0):
        return {"mc_decay_rate": math.inf if not np.isfinite(ma) else 0.0, "mc_decay_low": math.nan,
                "mc_decay_high": math.nan, "mc_paths": paths, "mc_steps": steps}
    C = np.cov(np.stack([nK, n0]), ddof=1)
    var_log = (C[0, 0] / ma**2 + C[1, 1] / mc**2 - 2 * C[0, 1] / (ma * mc)) / paths
    log_rate = math.log(ma / mc) / steps
    half = 1.96 * math.sqrt(max(var_log, 0.0)) / steps
    return {"mc_decay_rate": math.exp(log_rate), "mc_decay_low": math.exp(log_rate - half),
            "mc_decay_high": math.exp(log_rate + half), "mc_paths": paths, "mc_steps": steps}


def closed_loop(problem, P, K_s, K_a, *, margin: float = 0.0, duration: float = 2.0,
                spread=1e-3, seed: int = 0) -> dict:
    """The nonlinear closed-loop check (module docstring).

    Parameters
    ----------
    problem : Problem
    P : array [M, 4, 4]
    K_s, K_a : array [M, 2, n]
    margin : float
        The certified tau_P (enters the certified rate c_0).
    duration : float
        Length of each run [s].
    spread : float or NQ floats
        Half-widths of the initial offsets (problem.initial.spread units).
    seed : int
        Seed of the Generator of both runs (initial state, then activations).

    Returns
    -------
    dict
        ``closed_loop_ok`` (bool), ``closed_loop_rate`` ((V_K / V_0)^{1/K}, attack off),
        ``closed_loop_bound`` (1 - c_0 / 2, the rate it must not exceed),
        ``closed_loop_attacked_rate`` (the same with the worst-case attack and the activation),
        ``closed_loop_status`` (simulator status of the attack-free run), ``closed_loop_steps``.
    """
    from ..attacks import AttackSpec
    from ..problem import InitialCondition
    from ..simulator import simulate
    from .feedback import LinearFeedback, LinearNeighbourhoodAttack

    timing = replace(problem.timing, duration=max(duration, problem.timing.control_interval))
    base = problem.replace(timing=timing, initial=InitialCondition(spread=spread if np.isscalar(spread) else tuple(spread)))
    T = timing.control_interval
    d = 1.0 + np.bincount(base.coupling(0.0).neighbours[base.coupling(0.0).mask], minlength=problem.robots)
    W = d[:, None, None] * (problem.costs.Q_block[None] + margin * np.eye(problem.robot.NX)[None])
    Li = np.linalg.inv(np.linalg.cholesky(P))
    c0 = T * float(np.linalg.eigvalsh(Li @ W @ np.swapaxes(Li, 1, 2)).min())
    bound = 1.0 - 0.5 * min(c0, 1.0)

    def run(prob, attack):
        rng = np.random.default_rng(seed)
        traj = simulate(prob, LinearFeedback(K_s), rng, attack=attack)
        V = np.einsum("kma,mab,kmb->k", traj.x, P, traj.x)                              # [steps + 1]
        k = len(V) - 1
        rate = (V[-1] / V[0]) ** (1.0 / k) if traj.status == "ok" and k > 0 and V[0] > 0 else math.inf
        return traj, rate

    quiet = base.replace(attack=AttackSpec(model="none", probability=0.0))
    traj, rate = run(quiet, None)
    out = {"closed_loop_rate": float(rate), "closed_loop_bound": bound, "closed_loop_status": traj.status,
           "closed_loop_steps": int(len(traj.t) - 1)}
    out["closed_loop_ok"] = bool(traj.status == "ok" and rate <= bound)
    if np.any(problem.beta > 0):
        attacked = base.replace(attack=replace(problem.attack, model="none"))
        _, arate = run(attacked, LinearNeighbourhoodAttack(K_a))
        out["closed_loop_attacked_rate"] = float(arate)
    else:
        out["closed_loop_attacked_rate"] = float(rate)
    return out
