"""Closed-loop trajectories: the record a simulation run returns.

Samples are taken at control times t_k = k t_c.  States have one more sample than inputs: the
state at the end of the run, t_n, has no input applied after it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: The columns of the 4-state unicycle (the default robot); other models name theirs
#: (:meth:`Trajectory.columns`).
STATE_COLUMNS = ("px", "py", "theta", "v", "x1", "x2", "x3", "x4")
INPUT_COLUMNS = ("us1", "us2", "ua1", "ua2", "beta_t", "r")


@dataclass(eq=False)
class Trajectory:
    """One run.

    Attributes
    ----------
    t : [n + 1]            control times [s]
    q : [n + 1, M, NQ]     poses
    x : [n + 1, M, NX]     error states
    x_n : [n + 1, M, n_N]  neighbourhood states
    q_ref : [n + 1, 4]     reference poses
    u_s, u_a : [n, M, NU]  defence and (clipped) attack inputs
    beta_t : [n, M]        attack activations (0/1)
    r : [n, M]             stage cost r_i
    compute_s : [n]        wall time of each controller call [s]
    status : str           ``ok`` or ``diverged``
    diverged_at : float    time of divergence [s] (NaN if none)
    reason : str           why the run stopped early ('' if it did not)
    controller : dict      the controller's per-run summary
    pose_names : tuple     names of the pose columns (the robot model's; unicycle by default)
    q_meas : [n + 1, M, NQ] or None   measured poses the controllers saw (None: no noise, q)
    detection : Detection or None     the residual detector's record (workbench.detectors)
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
    pose_names: tuple = ()
    q_meas: np.ndarray | None = None
    detection: object = None

    @property
    def robots(self) -> int:
        return self.q.shape[1]

    @property
    def applied_input(self) -> np.ndarray:
        """u = u_s + beta_t u_a [n, M, 2]."""
        return self.u_s + self.beta_t[..., None] * self.u_a

    def columns(self) -> tuple[str, ...]:
        """Columns of :meth:`to_pandas` after ``t, robot``: the pose names, ``x1 .. x{NX}``,
        ``us1 .. us{NU}``, ``ua1 .. ua{NU}``, ``beta_t``, ``r``."""
        nq, nx, nu = self.q.shape[2], self.x.shape[2], self.u_s.shape[2]
        poses = tuple(self.pose_names) or (STATE_COLUMNS[:4] if nq == 4 else tuple(f"q{i + 1}" for i in range(nq)))
        return (poses + tuple(f"x{i + 1}" for i in range(nx)) + tuple(f"us{i + 1}" for i in range(nu))
                + tuple(f"ua{i + 1}" for i in range(nu)) + ("beta_t", "r"))

    def to_pandas(self):
        """Long format, one row per (t, robot): t, robot, the pose, x1 .. x{NX}, us1 .. ua{NU},
        beta_t, r (:meth:`columns`)."""
        import pandas as pd

        k, m = self.q.shape[:2]
        n_in, nu = self.u_s.shape[0], self.u_s.shape[2]
        inputs = np.full((k, m, 2 * nu + 2), np.nan)
        inputs[:n_in, :, 0:nu] = self.u_s
        inputs[:n_in, :, nu:2 * nu] = self.u_a
        inputs[:n_in, :, 2 * nu] = self.beta_t
        inputs[:n_in, :, 2 * nu + 1] = self.r
        data = np.concatenate([self.q, self.x, inputs], axis=2).reshape(k * m, -1)
        frame = pd.DataFrame(data, columns=list(self.columns()))
        frame.insert(0, "robot", np.tile(np.arange(m), k))
        frame.insert(0, "t", np.repeat(self.t, m))
        return frame

    def to_csv(self, path) -> None:
        from .io import atomic_write_text

        atomic_write_text(path, self.to_pandas().to_csv(index=False, float_format="%.9g"))
