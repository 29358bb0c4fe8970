r"""Local LQR of the linearised error model: one continuous algebraic Riccati equation per
robot role, shared by the LQR baseline and the learners' ``nominal`` initialisation (which
may not import each other's modules).

Each robot keeps only its own block of the linearisation,
:math:`\dot x_i \approx A_{ii} x_i + B_i u_i` with :math:`A_{ii}` the first NX columns of
:math:`A_{N_i}` (the neighbours' terms are treated as disturbances), and solves

.. math::

    A_{ii}^\top P_i + P_i A_{ii} + Q - P_i B_i R^{-1} B_i^\top P_i = 0,\qquad
    K_i = R^{-1} B_i^\top P_i,\qquad u_i = -K_i x_i,

with scipy's ``solve_continuous_are``.  No attack term: this is the :math:`\beta = 0` design.
Robots whose :math:`(A_{ii}, B_i)` are equal share one solve, so a team costs one CARE per
distinct role, not per robot.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_are


def local_lqr(A_n: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot CARE solutions and gains of the own-block linearisation.

    Parameters
    ----------
    A_n : array [M, NX, n]
        A_{N_i} (only the own block ``A_n[:, :, :NX]`` is used).
    B : array [M, NX, NU]
        B_i.
    Q : array [NX, NX]
        State weight of one robot (``costs.Q_block``).
    R : array [NU, NU]
        Input weight (``costs.R_s``).

    Returns
    -------
    P : array [M, NX, NX]
        Stabilising solutions P_i.
    K : array [M, NU, NX]
        Gains K_i = R^-1 B_i' P_i (the control is u_i = -K_i x_i).
    """
    nx = B.shape[1]
    A = np.ascontiguousarray(A_n[:, :, :nx], float)                                # [M, NX, NX]
    B = np.ascontiguousarray(B, float)                                               # [M, NX, NU]
    keys = np.concatenate([A.reshape(len(A), -1), B.reshape(len(B), -1)], axis=1)    # [M, NX (NX + NU)]
    unique, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    P_u = np.array([solve_continuous_are(A[i], B[i], Q, R) for i in first])          # [U, NX, NX] one per role
    P_u = 0.5 * (P_u + P_u.transpose(0, 2, 1))
    K_u = np.linalg.solve(R, np.einsum("mab,mac->mbc", B[first], P_u))              # [U, NU, NX]
    inverse = inverse.ravel()
    return P_u[inverse], K_u[inverse]
