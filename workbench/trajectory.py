"""Closed-loop trajectories: the record a simulation run returns.

Samples are taken at control times t_k = k t_c.  States have one more sample than inputs: the
state at the end of the run, t_n, has no input applied after it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATE_COLUMNS = ("px", "py", "theta", "v", "x1", "x2", "x3", "x4")
INPUT_COLUMNS = ("us1", "us2", "ua1", "ua2", "beta_t", "r")


@dataclass(eq=False)
class Trajectory:
    """One run.

    Attributes
    ----------
    t : [n + 1]            control times [s]
    q : [n + 1, M, 4]      poses
    x : [n + 1, M, 4]      error states
    x_n : [n + 1, M, n_N]  neighbourhood states
    q_ref : [n + 1, 4]     reference poses
    u_s, u_a : [n, M, 2]   defence and (clipped) attack inputs
    beta_t : [n, M]        attack activations (0/1)
    r : [n, M]             stage cost r_i
    compute_s : [n]        wall time of each controller call [s]
    status : str           ``ok`` or ``diverged``
    diverged_at : float    time of divergence [s] (NaN if none)
    reason : str           why the run stopped early ('' if it did not)
    controller : dict      the controller's per-run summary
    """

    t: np.ndarray
    q: np.ndarray
    x: np.ndarray
    x_n: np.ndarray
    q_ref: np.ndarray
    u_s: np.ndarray
    u_a: np.ndarray
    beta_t: np.ndarray
    r: np.ndarray
    compute_s: np.ndarray
    status: str = "ok"
    diverged_at: float = float("nan")
    reason: str = ""
    controller: dict = field(default_factory=dict)

    @property
    def robots(self) -> int:
        return self.q.shape[1]

    @property
    def applied_input(self) -> np.ndarray:
        """u = u_s + beta_t u_a [n, M, 2]."""
        return self.u_s + self.beta_t[..., None] * self.u_a

    def to_pandas(self):
        """Long format, one row per (t, robot): t, robot, px .. v, x1 .. x4, us1 .. ua2, beta_t, r."""
        import pandas as pd

        k, m = self.q.shape[:2]
        n_in = self.u_s.shape[0]
        inputs = np.full((k, m, 6), np.nan)
        inputs[:n_in, :, 0:2] = self.u_s
        inputs[:n_in, :, 2:4] = self.u_a
        inputs[:n_in, :, 4] = self.beta_t
        inputs[:n_in, :, 5] = self.r
        data = np.concatenate([self.q, self.x, inputs], axis=2).reshape(k * m, -1)
        frame = pd.DataFrame(data, columns=STATE_COLUMNS + INPUT_COLUMNS)
        frame.insert(0, "robot", np.tile(np.arange(m), k))
        frame.insert(0, "t", np.repeat(self.t, m))
        return frame

    def to_csv(self, path) -> None:
        from .io import atomic_write_text

        atomic_write_text(path, self.to_pandas().to_csv(index=False, float_format="%.9g"))
