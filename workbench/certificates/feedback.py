"""Linear state feedback on x_{N_i}, as a controller and as an attack (for the closed-loop checks).

The workbench's ground floor cannot import the back-ends, so the closed-loop check of a
certificate runs the simulator with these two small classes: u_s,i = K_s,i x_{N_i} and
u_a,i = K_a,i x_{N_i}, K [M, 2, n] (the layout of ``TerminalPenalty.K_s`` / ``K_a``).
"""

from __future__ import annotations

import numpy as np

from ..attacks import AttackPolicy
from ..controller import Controller, Observation
from ..errors import ConfigError


def _gain(K, name) -> np.ndarray:
    K = np.asarray(K, float)
    if K.ndim != 3 or K.shape[1] != 2 or not np.isfinite(K).all():
        raise ConfigError(name, f"must be a finite [M, 2, n] gain, got shape {K.shape}")
    return K


class LinearFeedback(Controller):
    """u_s,i = K_i x_{N_i} (clipped to the defence box by the simulator).

    Parameters
    ----------
    gain : array [M, 2, n]
    """

    name = "linear-feedback"

    def __init__(self, gain):
        super().__init__()
        self.gain = _gain(gain, "gain")

    def reset(self, problem, rng: np.random.Generator) -> None:
        if self.gain.shape != (problem.robots, 2, problem.neighbourhood_dim):
            raise ConfigError("gain", f"expected shape {(problem.robots, 2, problem.neighbourhood_dim)}, "
                              f"got {self.gain.shape}")

    def act(self, obs: Observation) -> np.ndarray:
        return np.einsum("mij,mj->mi", self.gain, obs.x_n)                              # [M, 2]

    def feedback(self, obs: Observation) -> np.ndarray:
        return self.act(obs)


class LinearNeighbourhoodAttack(AttackPolicy):
    """u_a,i = K_a,i x_{N_i} (the certificate's worst-case attack gain)."""

    name = "linear-neighbourhood"

    def __init__(self, gain):
        self.gain = _gain(gain, "gain")

    def __call__(self, t, x, x_n):
        return np.einsum("mij,mj->mi", self.gain, x_n)                                 # [M, 2]
