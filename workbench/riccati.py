r"""Local LQR of the linearised error model: one continuous algebraic Riccati equation per
robot role, shared by the LQR baseline and the learners' ``nominal`` initialisation (which
may not import each other's modules).

Each robot keeps only its own block of the linearisation,
:math:`\dot x_i \approx A_{ii} x_i + B_i u_i` with :math:`A_{ii}` the first four columns of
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
    A_n : array [M, 4, n]
        A_{N_i} (only the own block ``A_n[:, :, :4]`` is used).
    B : array [M, 4, 2]
        B_i.
    Q : array [4, 4]
        State weight of one robot (``costs.Q_block``).
    R : array [2, 2]
        Input weight (``costs.R_s``).

    Returns
    -------
    P : array [M, 4, 4]
        Stabilising solutions P_i.
    K : array [M, 2, 4]
        Gains K_i = R^-1 B_i' P_i (the control is u_i = -K_i x_i).
    """
    A = np.ascontiguousarray(A_n[:, :, :4], float)                                 # [M, 4, 4]
    B = np.ascontiguousarray(B, float)                                               # [M, 4, 2]
    keys = np.concatenate([A.reshape(len(A), -1), B.reshape(len(B), -1)], axis=1)    # [M, 24]
    unique, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    P_u = np.array([solve_continuous_are(A[i], B[i], Q, R) for i in first])          # [U, 4, 4] one per role
    P_u = 0.5 * (P_u + P_u.transpose(0, 2, 1))
    K_u = np.linalg.solve(R, np.einsum("mab,mac->mbc", B[first], P_u))              # [U, 2, 4]
    inverse = inverse.ravel()
    return P_u[inverse], K_u[inverse]
