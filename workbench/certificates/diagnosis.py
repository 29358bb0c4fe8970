"""Why a certificate cannot exist, in words (structural reasons first, then solver statuses)."""

from __future__ import annotations

import numpy as np

from ..problem import Costs

#: The default bound P_i <= p_max I, named in the words below.
_P_MAX = Costs.__dataclass_fields__["terminal_bound"].default


def structural_reason(R_s, R_a, beta, A=None, B=None) -> str:
    """Why no certificate can exist, in words, or "" when no structural obstruction was found.

    (1) :func:`attack_dominance_reason`; (2) :func:`stabilisability_reason` (when A, B given).
    """
    return attack_dominance_reason(R_s, R_a, beta, A) or (stabilisability_reason(A, B) if B is not None else "")


def attack_dominance_reason(R_s, R_a, beta, A=None) -> str:
    r"""The worst-case attack cancels the defence: N_i = R_s^-1 - beta_i R_a^-1 <= 0 for every robot.

    Continuous time: -P B N B' P >= 0 in the Riccati inequality, so A'P + PA <= -Q < 0 would be
    needed, impossible for any P > 0 when A has an eigenvalue with Re >= 0 (e* (A'P + PA) e =
    2 Re(lambda) e* P e >= 0 for its eigenvector e).

    Sampled (mean-square) time: the attacker may play a = -u_s / beta_i.  Then the mean of
    x_{k+1} is A_d x_k, E V(x_{k+1}) >= V(A_d x_k) (the activation's variance only adds), and
    the stage cost is T (|x|_Q^2 + u_s' (R_s - R_a / beta) u_s) >= T |x|_Q^2 because
    R_s >= R_a / beta is the same statement as N <= 0.  So V(A_d x) - V(x) <= -T |x|_Q^2 < 0
    would be needed, impossible because A_d = e^{AT} has the eigenvalue e^{0 T} = 1 of every
    integrator.  One reason covers both formulations.
    """
    beta = np.atleast_1d(np.asarray(beta, float))
    Rs_i, Ra_i = np.linalg.inv(R_s), np.linalg.inv(R_a)
    b = np.unique(beta)
    lam = np.array([np.linalg.eigvalsh(Rs_i - bi * Ra_i).max() for bi in b])
    if not np.all(lam <= 1e-12):
        return ""
    if A is not None and np.linalg.eigvals(A).real.max() < -1e-12:
        return ""
    btxt = f"beta = {b[0]:.3g}" if b.size == 1 else f"beta in [{b.min():.3g}, {b.max():.3g}]"
    return (f"R_s^-1 - beta R_a^-1 is not positive definite at {btxt} with R_s = {fmt(R_s)} and "
            f"R_a = {fmt(R_a)}: the attacker's input is cheaper than the defender's, so the worst-case "
            f"attack cancels all defence authority and no terminal penalty exists against it "
            f"(the linearisation has integrators, which no P can make decrease without the defence)")


def stabilisability_reason(A, B) -> str:
    """A mode of A with Re >= 0 that no input reaches (PBH rank test), in words, or ""."""
    n = A.shape[0]
    ev = np.linalg.eigvals(A)
    ev = ev[ev.real >= -1e-9]
    for lam in np.unique(np.round(ev, 8)):  # repeated integrator modes: one test each
        rank = np.linalg.matrix_rank(np.hstack([A - lam * np.eye(n), B]), tol=1e-8)
        if rank < n:
            return (f"the linearised team is not stabilisable: its mode at {lam.real:.3g}{lam.imag:+.3g}j is not "
                    f"reachable from any input (PBH rank {rank} < {n}); check the graph and the error convention")
    return ""


def fmt(R) -> str:
    """A weight matrix in a few characters ("0.5 I" when it is a multiple of I)."""
    R = np.asarray(R)
    if np.allclose(R, R[0, 0] * np.eye(R.shape[0])):
        return f"{R[0, 0]:.3g} I"
    return np.array2string(R, precision=3, separator=", ").replace("\n", "")


STATUS_WORDS = {
    "infeasible": f"the solver proved the LMI infeasible: no block-diagonal P <= p_max I (default P_MAX = {_P_MAX:g}) "
                  "with graph-structured K_s satisfies the inequality against the attacker at this margin (the couplings along the graph are too "
                  "strong for a distributed certificate; try the consistent preset, a smaller beta or a smaller team)",
    "infeasible_inaccurate": "the solver found the LMI infeasible to reduced accuracy: numerically no certificate exists "
                             "at this margin (the problem is at or near the feasibility boundary)",
    "unbounded": "the SDP objective is unbounded: P^-1 can grow without limit, which means the linearisation is "
                 "not what the formulation assumes (check the model)",
    "unbounded_inaccurate": "the SDP objective appears unbounded (reduced accuracy)",
    "solver_error": "the solver failed numerically (ill-conditioned data)",
}


def status_words(status: str) -> str:
    """The solver status in words."""
    return STATUS_WORDS.get(status, f"solver status {status!r}")
