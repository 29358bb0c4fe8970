r"""LQR baseline on the linearised error dynamics (scipy).

``mode="local"`` (default, any team size; :func:`workbench.riccati.local_lqr`, shared with the
learners' ``nominal`` initialisation): each robot uses its own block of the linearisation, :math:`\dot x_i \approx A_{ii} x_i + B_i u_i` with :math:`A_{ii}` the first four
columns of :math:`A_{N_i}`, treating its neighbours' terms as disturbances, and applies
:math:`u_i = -K_i x_i` with :math:`K_i = R_s^{-1} B_i^\top P_i` from the continuous algebraic
Riccati equation :math:`A_{ii}^\top P_i + P_i A_{ii} + Q - P_i B_i R_s^{-1} B_i^\top P_i = 0`.
Robots with equal model parameters share one solve, so set-up costs one CARE per distinct
role, not per robot.

``mode="central"``: one CARE for the stacked linearisation of the whole team (A is NX M x NX M;
for small teams and as a reference).

Gains are recomputed when the reference's speed or yaw rate, or the task phase, changes.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_are

from workbench.controller import Controller, Observation
from workbench.errors import ConfigError
from workbench.certificates.team import stacked
from workbench.riccati import local_lqr


#: The stacked linearisation [NX M, NX M], [NX M, NU M] (one implementation, in workbench).
stacked_linearisation = stacked

class LQRController(Controller):
    """Linear-quadratic regulator on the linearisation (see the module docstring).

    Parameters
    ----------
    mode : {"local", "central"}
    """

    name = "lqr"

    def __init__(self, *, mode: str = "local"):
        super().__init__()
        if mode not in ("local", "central"):
            raise ConfigError("controller.lqr.mode", f"must be one of local, central; got {mode!r}")
        self.mode = mode
        self._key = None
        self._gain = None

    def reset(self, problem, rng):
        self.problem = problem
        self._key = None

    def _gains(self, obs: Observation):
        key = obs.params.tobytes()
        if key == self._key:
            return self._gain
        p = self.problem
        R = p.costs.R_s
        if self.mode == "central":
            A_n, B = p.model.linearise(obs.params)
            A, Bg = stacked_linearisation(A_n, B, obs.coupling)
            m = p.robots
            P = solve_continuous_are(A, Bg, np.kron(np.eye(m), p.costs.Q_block), np.kron(np.eye(m), R))
            self._gain = np.linalg.solve(np.kron(np.eye(m), R), Bg.T @ P)                 # [NU M, NX M]
        else:
            unique, inverse = np.unique(obs.params, axis=0, return_inverse=True)
            A_n, B = p.model.linearise(unique)
            _, gains = local_lqr(A_n, B, p.costs.Q_block, R)                             # [U, NU, NX]
            self._gain = gains[inverse.ravel()]                                          # [M, NU, NX]
        self._key = key
        return self._gain

    def act(self, obs: Observation) -> np.ndarray:
        K = self._gains(obs)
        if self.mode == "central":
            return -(K @ obs.x.ravel()).reshape(obs.x.shape[0], -1)
        return -np.einsum("mij,mj->mi", K, obs.x)

    def feedback(self, obs: Observation) -> np.ndarray:
        """u_s = -K x (a state-feedback law: the same as :meth:`act`)."""
        return self.act(obs)

    def manifest(self):
        return {"mode": self.mode}
