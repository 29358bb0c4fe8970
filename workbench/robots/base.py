r"""The robot-model interface: what a robot kind defines once, and everything derived from it.

A robot kind (one module of :mod:`workbench.robots`) defines, in CasADi, for one robot:

- its **plant** ``dq/dt = plant(q, u_ref, u)``: pose ``q`` [NQ], the reference's nominal inputs
  ``u_ref`` [NU] and the input ``u`` [NU] relative to them (the robot applies ``u_ref - u``);
- its **error map** ``x_i = h(q_i, q_{N_i}, q_r)`` [NX] (the measured error state);
- the **canonical pose** consistent with a given error state (the error is invariant under a
  common rigid motion of reference and team, so the reference sits at the origin with heading 0
  and the formation bias is chosen so that the map returns the given x_i);
- the reference's nominal inputs as functions of the reference's (v_r, omega_r, a_r).

Everything else is derived: the simulator's batched numpy plant (the CasADi plant replayed
instruction by instruction on [M] columns, :mod:`workbench.replay`), the controller-side error
model ``dx_i/dt = f_i(x_{N_i}) + g_i(x_i) u_i`` (automatic differentiation of the error map
along the plant flow, :class:`workbench.model.ErrorModel`), its linearisations and the compiled
kernels (generated C of the same expressions, sized by ``NX`` and ``NU``).

The reference (the paper's robot 0, a virtual leader) is always the 4-state unicycle
trajectory of :mod:`workbench.reference`: ``q_r = [p_x, p_y, theta, v]``.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np

CONVENTIONS = ("broadcast", "literal")


def wrap_angle(a):
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def unicycle_reference_rhs(qr, yaw_rate, acceleration):
    """The reference's own motion (a 4-state unicycle) in CasADi."""
    return ca.vertcat(qr[3] * ca.cos(qr[2]), qr[3] * ca.sin(qr[2]), yaw_rate, acceleration)


class RobotModel:
    """One robot kind.  Subclasses set the class attributes and the CasADi methods.

    Attributes
    ----------
    kind : str
        The name used by ``[robot] kind`` and ``--robot``.
    pose_names : tuple of str
        Names of the pose coordinates q (NQ of them), world frame; ``p_x, p_y, theta`` first.
    state_names : tuple of str
        Names of the error-state components x_i (NX of them); the first two are the rotated
        position error, the third the heading error.
    input_names : tuple of str
        Names of the input channels (NU of them), relative to the reference.
    input_units : tuple of str
        Units of the input channels.
    """

    kind: str = ""
    pose_names: tuple[str, ...] = ()
    pose_units: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    #: Default gain K [NU, NX] of the linear attacker u_a = K x_i (``attack.gain``).
    attack_gain: tuple = ()

    # ------------------------------------------------------------------ dimensions
    @property
    def NQ(self) -> int:
        """Pose dimension."""
        return len(self.pose_names)

    @property
    def NX(self) -> int:
        """Error-state dimension per robot."""
        return len(self.state_names)

    @property
    def NU(self) -> int:
        """Input dimension per robot."""
        return len(self.input_names)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(kind={self.kind!r}, NX={self.NX}, NU={self.NU})"

    def __reduce__(self):  # one instance per kind: unpickle (Dask, process pools) to the registered one
        from . import get

        return get, (self.kind,)

    # ------------------------------------------------------------------ defined by each kind (CasADi)
    def plant(self, q, u_ref, u):
        """``dq/dt`` [NQ] of one robot: the robot applies ``u_ref - u``."""
        raise NotImplementedError

    def reference_inputs(self, v_r, omega_r, a_r):
        """The reference's nominal inputs ``u_ref`` [NU] (CasADi or numpy scalars)."""
        raise NotImplementedError

    def error_rows(self, qi, qr, c, convention):
        """Error rows beyond the rotated position error (heading, speed, ...), as a list."""
        raise NotImplementedError

    def canonical_pose(self, x, v_r, weight, convention):
        """Heading and remaining pose coordinates ``q[2:]`` consistent with the error ``x`` [NX]
        in the canonical configuration (reference at the origin, heading 0, speed v_r); with
        the literal convention and ``weight`` (the robot's leader access) 0, the nominal ones."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the error map (shared form)
    def error_map(self, qi, qn, qr, bias, c, w, convention):
        """Symbolic error map of one robot with K neighbour slots (``qn`` [NQ K] stacked):

        ``x_i = [R(theta_i) s_i, rows]``, ``s_i = c_i (p_r - p_i) + sum_j w_ij (p_j - p_i) + b_i``.
        """
        nq = self.NQ
        s = c * (qr[0:2] - qi[0:2]) + bias
        for j in range(w.shape[0]):  # symbolic construction over slots, not robots
            s += w[j] * (qn[nq * j:nq * j + 2] - qi[0:2])
        cth, sth = ca.cos(qi[2]), ca.sin(qi[2])
        return ca.vertcat(cth * s[0] + sth * s[1], -sth * s[0] + cth * s[1], *self.error_rows(qi, qr, c, convention))

    # ------------------------------------------------------------------ derived (numpy)
    @cached_property
    def plant_function(self) -> ca.Function:
        q, u_ref, u = ca.SX.sym("q", self.NQ), ca.SX.sym("u_ref", self.NU), ca.SX.sym("u", self.NU)
        return ca.Function(self.kind.replace("-", "_") + "_plant", [q, u_ref, u], [self.plant(q, u_ref, u)], ["q", "u_ref", "u"], ["qdot"])

    @cached_property
    def _plant_program(self):
        from ..replay import BatchProgram

        return BatchProgram(self.plant_function)

    def plant_rhs(self, q: np.ndarray, u_ref, u: np.ndarray) -> np.ndarray:
        """Batched plant ``dq/dt`` [M, NQ] from q [M, NQ], u_ref [NU] (shared), u [M, NU]: the
        CasADi plant replayed on [M] columns (:class:`workbench.replay.BatchProgram`)."""
        m = q.shape[0]
        return self._plant_program(q, np.broadcast_to(np.asarray(u_ref, float), (m, self.NU)), u)[0]

    def plant_rows(self, q_rows: np.ndarray, u_ref, u_rows: np.ndarray) -> np.ndarray:
        """:meth:`plant_rhs` entry-major: q [NQ, M], u_ref [NU] (scalars), u [NU, M] -> [NQ, M]."""
        return self._plant_program.rows(q_rows, u_ref, u_rows, m=q_rows.shape[1])[0]

    def reference_pose(self, q_ref: np.ndarray) -> np.ndarray:
        """The robot pose [NQ] that coincides with the reference pose [4]."""
        return np.asarray(q_ref, float)[:self.NQ]

    def error_state(self, q: np.ndarray, q_ref: np.ndarray, coupling, convention: str = "broadcast") -> np.ndarray:
        """Error states of all robots [M, NX] (the measurement; numpy twin of :meth:`error_map`,
        tied by ``tests/test_robot_models.py``).

        Parameters
        ----------
        q : array [M, NQ]
            Robot poses.
        q_ref : array [4]
            Reference pose.
        coupling : Coupling
            Weights, neighbour slots and formation bias of the current task phase.
        convention : {"broadcast", "literal"}
            ``literal`` scales the rows beyond the position error by the leader access c_i.
        """
        p = q[:, :2]                                                                  # [M, 2]
        s = (coupling.leader_weight[:, None] * (q_ref[None, :2] - p)
             + (coupling.weights[..., None] * (p[coupling.neighbours] - p[:, None, :])).sum(axis=1)
             + coupling.bias)                                                         # [M, 2]
        cos, sin = np.cos(q[:, 2]), np.sin(q[:, 2])
        x = np.empty((q.shape[0], self.NX))
        x[:, 0] = cos * s[:, 0] + sin * s[:, 1]
        x[:, 1] = -sin * s[:, 0] + cos * s[:, 1]
        x[:, 2] = wrap_angle(q_ref[2] - q[:, 2])
        self._numpy_rows(x, q, q_ref)
        if convention == "literal":
            x[:, 2:] *= coupling.leader_weight[:, None]
        return x

    def _numpy_rows(self, x: np.ndarray, q: np.ndarray, q_ref: np.ndarray) -> None:
        """Fill the error rows beyond the heading (x[:, 3:]) in place."""

    def desired_poses(self, q_ref: np.ndarray, coupling) -> np.ndarray:
        """Poses at which the error is zero: the reference pose shifted by each robot's offset [M, NQ]."""
        q = np.tile(self.reference_pose(q_ref), (coupling.robots, 1))
        q[:, :2] += coupling.offsets
        return q
