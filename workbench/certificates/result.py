"""Result objects of the certificate synthesis (python-control style: attributes and ``to_pandas``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class TerminalPenalty:
    """The terminal penalties P_i [M, 4, 4] to use, whether the certificate holds, and why.

    Attributes
    ----------
    P : array [M, 4, 4]
        P_i: a cost-to-go in the units of the back-ends' horizon cost J_i (the stage cost
        integrated over time).  The certified one, or, if there is none, the fallback that
        ``note`` describes.
    feasible : bool
        True when the certificate holds and every check that does not trust the solver passed
        (the recomputed inequality, the mean-square radius of the sampled loop, the nonlinear
        closed-loop run).
    reason : str
        Empty when feasible; otherwise why not, in words.
    note : str
        How P was obtained (formulation, route, fallbacks).
    details : dict
        Scalars: the residuals and checks, tau_P, solve time, status, route.
    K_s, K_a : array [M, 2, n] or None
        The defence gain the certificate holds for, and the worst-case attack gain against it,
        on the padded x_{N_i} (u_s,i = K_s,i x_{N_i}, u_a,i = K_a,i x_{N_i}).
    Gamma : array [M, n, n] or None
        Gamma_{N_i} of the continuous formulation's local split (None for mean-square).
    tau : float
        tau_P, the certified margin (units of Q).
    """

    P: np.ndarray
    feasible: bool
    reason: str
    note: str = ""
    details: dict = field(default_factory=dict)
    K_s: np.ndarray | None = None
    K_a: np.ndarray | None = None
    Gamma: np.ndarray | None = None
    tau: float = 0.0

    def to_pandas(self):
        """One row: feasible, reason, note and the scalar details."""
        import pandas as pd

        row = {"feasible": self.feasible, "reason": self.reason, "note": self.note, "tau": self.tau}
        row.update({k: v for k, v in self.details.items() if np.ndim(v) == 0})
        return pd.DataFrame([row])


@dataclass(frozen=True, eq=False)
class Synthesis:
    """Result of :func:`workbench.terminal_penalty.synthesise` (per-robot arrays and global gains).

    Attributes
    ----------
    feasible, reason, status
        Whether the certificate holds and every check passed; why not; the solver status.
    P : array [M, 4, 4]
        (full structure: the diagonal blocks of ``P_global``, for display).
    K_s, K_a : array [M, 2, n]
        The gains on x_{N_i} (see :class:`TerminalPenalty`).
    Gamma : array [M, n, n] or None
    tau : float
    residuals : dict
        The inequality recomputed from the returned matrices (formulation-specific keys).
    checks : dict
        The sampled-plant checks (``mean_square_radius``, ``mc_decay_rate`` ..., ``closed_loop_*``).
    inequality_holds : bool
        The formulation's own inequality holds (recomputed); ``feasible`` also needs the checks.
    X, P_global, K_s_global, K_a_global
        Global matrices [4M, 4M], [2M, 4M] (K_s_global: the gain the checks use).
    """

    feasible: bool
    reason: str
    status: str
    P: np.ndarray
    K_s: np.ndarray
    K_a: np.ndarray
    Gamma: np.ndarray | None
    tau: float
    residuals: dict
    solve_ms: float
    structure: str
    attacker: str
    X: np.ndarray | None = None
    P_global: np.ndarray | None = None
    K_s_global: np.ndarray | None = None
    K_a_global: np.ndarray | None = None
    formulation: str = "mean-square"
    inequality_holds: bool = False
    checks: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def to_pandas(self):
        """One row: feasible, reason, status, formulation, structure and every scalar residual and check."""
        import pandas as pd

        row = {"feasible": self.feasible, "reason": self.reason, "status": self.status,
               "formulation": self.formulation, "structure": self.structure, "attacker": self.attacker,
               "inequality_holds": self.inequality_holds, "tau": self.tau, "solve_ms": self.solve_ms}
        row.update({k: v for k, v in {**self.residuals, **self.checks}.items() if np.ndim(v) == 0})
        return pd.DataFrame([row])
