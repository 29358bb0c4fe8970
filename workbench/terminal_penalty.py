"""Terminal penalties P_i: one source for every back-end, cached per problem.

PROVISIONAL (to be replaced by the LMI synthesis of issue 3): per distinct robot role, the
stabilising solution of the local game Riccati equation on the robot's own block
A_ii' P + P A_ii + Q - P B (R_s^-1 - beta R_a^-1) B' P = 0, falling back to the defence-only
Riccati equation (beta = 0) when R_s^-1 - beta R_a^-1 is not positive definite.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg import solve_continuous_are


@dataclass(frozen=True, eq=False)
class TerminalPenalty:
    """P_i [M, 4, 4] to use, whether the certificate holds, and why (``note``)."""

    P: np.ndarray
    feasible: bool
    reason: str
    note: str = ""
    details: dict = field(default_factory=dict)


def terminal_penalty(problem) -> TerminalPenalty:
    """Terminal penalties of ``problem`` (cached per problem)."""
    return _cached(problem)


@lru_cache(maxsize=32)
def _cached(problem) -> TerminalPenalty:
    params = problem.model_parameters(0.0)
    unique, inverse = np.unique(params, axis=0, return_inverse=True)
    A_n, B = problem.model.linearise(unique)
    Rs, Ra, Q = problem.costs.R_s, problem.costs.R_a, problem.costs.Q_block
    beta = float(np.max(problem.beta))
    S = np.linalg.inv(Rs) - beta * np.linalg.inv(Ra)
    feasible = bool(np.linalg.eigvalsh(S).min() > 0)
    R_eff = np.linalg.inv(S) if feasible else Rs
    Ps = np.array([solve_continuous_are(a[:, :4], b, Q, R_eff) for a, b in zip(A_n, B)])
    note = "" if feasible else "R_s^-1 - beta R_a^-1 is not positive definite: used the defence-only (beta = 0) Riccati P"
    return TerminalPenalty(Ps[inverse.ravel()], feasible, "" if feasible else note, note)
