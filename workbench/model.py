"""The unicycle plant, the error maps, and the controller-side error model.

Conventions (CONTRIBUTING.md): poses ``q`` are ``[p_x, p_y, theta, v]`` per robot, error states
``x`` are 4 per robot, inputs ``u = [u_1, u_2] = [omega_r - omega_i, a_r - a_i]`` are defined
relative to the reference, so that ``omega_i = omega_r - u_1`` and ``a_i = a_r - u_2``.

The plant (ground truth) is simulated in poses; the error state is a measurement of the poses
(docs/model.md).  The controller-side model

    dx_i/dt = f_i(x_{N_i}) + g_i(x_i) u_i

is *derived* here by CasADi automatic differentiation of the error map along the plant, never
copied from the paper (whose Appendix A is wrong, docs/model.md).  The derivation works in a
canonical configuration: x is invariant under a common rigid motion of the reference and the
team, so the reference is placed at the origin with heading 0, every position at the origin,
and the constant formation bias b_i is chosen so that the error map returns the given x_i.
Then th_i = -x_i3, v_i = v_r - x_i4 and likewise for the neighbours (broadcast convention), and

    dx_i/dt = (d h_i / d z) dz/dt,   z = (q_i, q_{N_i}, q_r),

with dz/dt from the plant, evaluated at that configuration.  With the broadcast convention
the result closes in x_{N_i} given (v_r, omega_r); with the literal one a robot without leader
access cannot recover its heading from x_i, and the model assumes its nominal heading and
speed (it is partially observed).
"""

from __future__ import annotations

from dataclasses import dataclass
import threading
from functools import lru_cache

import casadi as ca
import numpy as np

from .graph import Coupling

CONVENTIONS = ("broadcast", "literal")


# ----------------------------------------------------------------------------- plant
def plant_rhs(q: np.ndarray, yaw_rate: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """Unicycle kinematics ``dq/dt`` for all robots: q [M, 4], yaw_rate [M], acceleration [M]."""
    th, v = q[:, 2], q[:, 3]
    return np.stack([v * np.cos(th), v * np.sin(th), yaw_rate, acceleration], axis=1)


def wrap_angle(a):
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


# ----------------------------------------------------------------------------- error map
def error_state(q: np.ndarray, q_ref: np.ndarray, coupling: Coupling, convention: str = "broadcast") -> np.ndarray:
    """Error states of all robots.

    Parameters
    ----------
    q : array [M, 4]
        Robot poses.
    q_ref : array [4]
        Reference pose.
    coupling : Coupling
        Weights, neighbour slots and formation bias of the current task phase.
    convention : {"broadcast", "literal"}
        ``broadcast`` (default): x_i3 = theta_r - theta_i, x_i4 = v_r - v_i for every robot.
        ``literal``: the paper's eq. (error) read literally, x_i3, x_i4 scaled by c_i.

    Returns
    -------
    x : array [M, 4]
        ``x_i = [R(theta_i) s_i, wrap(theta_r - theta_i), v_r - v_i]`` with
        ``s_i = c_i (p_r - p_i) + sum_j w_ij (p_j - p_i) + b_i``.
    """
    p = q[:, :2]                                                                  # [M, 2]
    s = (coupling.leader_weight[:, None] * (q_ref[None, :2] - p)
         + (coupling.weights[..., None] * (p[coupling.neighbours] - p[:, None, :])).sum(axis=1)
         + coupling.bias)                                                         # [M, 2]
    cos, sin = np.cos(q[:, 2]), np.sin(q[:, 2])
    x = np.empty((q.shape[0], 4))
    x[:, 0] = cos * s[:, 0] + sin * s[:, 1]
    x[:, 1] = -sin * s[:, 0] + cos * s[:, 1]
    x[:, 2] = wrap_angle(q_ref[2] - q[:, 2])
    x[:, 3] = q_ref[3] - q[:, 3]
    if convention == "literal":
        x[:, 2:] *= coupling.leader_weight[:, None]
    return x


def desired_poses(q_ref: np.ndarray, coupling: Coupling) -> np.ndarray:
    """Poses at which the error is zero: the reference pose shifted by each robot's offset [M, 4]."""
    q = np.tile(q_ref, (coupling.robots, 1))
    q[:, :2] += coupling.offsets
    return q


# ----------------------------------------------------------------------------- CasADi model
def _casadi_error_map(qi, qn, qr, bias, c, w, cn, convention):
    """Symbolic error map of one robot with K neighbour slots (qn is 4K, stacked)."""
    k = w.shape[0]
    s = c * (qr[0:2] - qi[0:2]) + bias
    for j in range(k):  # symbolic construction over slots, not robots
        s += w[j] * (qn[4 * j:4 * j + 2] - qi[0:2])
    cth, sth = ca.cos(qi[2]), ca.sin(qi[2])
    dth = ca.atan2(ca.sin(qr[2] - qi[2]), ca.cos(qr[2] - qi[2]))
    dv = qr[3] - qi[3]
    scale = c if convention == "literal" else 1.0
    return ca.vertcat(cth * s[0] + sth * s[1], -sth * s[0] + cth * s[1], scale * dth, scale * dv)


def _casadi_plant(q, yaw_rate, acceleration):
    return ca.vertcat(q[3] * ca.cos(q[2]), q[3] * ca.sin(q[2]), yaw_rate, acceleration)


@dataclass(frozen=True, eq=False)
class ErrorModel:
    """Controller-side error model for robots with K neighbour slots.

    Attributes
    ----------
    slots : int
        K.  The neighbourhood state x_{N_i} has dimension ``n = 4 (K + 1)``, own state first.
    convention : str
        ``broadcast`` or ``literal``.
    dynamics : casadi.Function
        ``(x_N [n], u [2], p [2K + 3]) -> dx_i/dt [4]``.
    drift : casadi.Function
        ``(x_N, p) -> f_i [4]``.
    input_matrix : casadi.Function
        ``(x_N, p) -> g_i [4, 2]``.
    linearisation : casadi.Function
        ``(p) -> (A_{N_i} [4, n], B_i [4, 2])`` at x_N = 0, u = 0.

    The parameter vector is ``p = [c_i, w_i1 .. w_iK, c_j1 .. c_jK, v_r, omega_r]`` (the
    neighbours' leader access c_j is used by the literal convention only); build it with
    :meth:`parameters`.
    """

    slots: int
    convention: str
    dynamics: ca.Function
    drift: ca.Function
    input_matrix: ca.Function
    linearisation: ca.Function

    @property
    def state_dim(self) -> int:
        return 4 * (self.slots + 1)

    @staticmethod
    @lru_cache(maxsize=None)
    def build(slots: int, convention: str = "broadcast") -> "ErrorModel":
        """Derive the model by automatic differentiation (cached per (K, convention))."""
        k = slots
        qi, qn, qr = ca.SX.sym("q_i", 4), ca.SX.sym("q_n", 4 * k), ca.SX.sym("q_r", 4)
        bias = ca.SX.sym("b", 2)
        c, w, cn = ca.SX.sym("c"), ca.SX.sym("w", k), ca.SX.sym("c_n", k)
        vr, wr, ar = ca.SX.sym("v_r"), ca.SX.sym("omega_r"), ca.SX.sym("a_r")
        u = ca.SX.sym("u", 2)
        h = _casadi_error_map(qi, qn, qr, bias, c, w, cn, convention)
        z = ca.vertcat(qi, qn, qr)
        # Neighbours' yaw rates and accelerations do not enter: Lambda_1 keeps only their
        # positions.  Zeros stand in for them.
        zdot = ca.vertcat(_casadi_plant(qi, wr - u[0], ar - u[1]),
                          *[_casadi_plant(qn[4 * j:4 * j + 4], 0, 0) for j in range(k)],
                          _casadi_plant(qr, wr, ar))
        hdot = ca.jtimes(h, z, zdot)

        # Canonical configuration consistent with x_N (see module docstring).
        xn = ca.SX.sym("x_N", 4 * (k + 1))

        def recover(x3, x4, weight):
            if convention == "broadcast":
                return -x3, vr - x4
            known = ca.fabs(weight) > 0
            safe = ca.if_else(known, weight, 1.0)
            return ca.if_else(known, -x3 / safe, 0.0), ca.if_else(known, vr - x4 / safe, vr)

        th_i, v_i = recover(xn[2], xn[3], c)
        nb = []
        for j in range(k):
            th_j, v_j = recover(xn[4 * (j + 1) + 2], xn[4 * (j + 1) + 3], cn[j])
            nb.append(ca.vertcat(0, 0, th_j, v_j))
        bias_val = ca.vertcat(ca.cos(th_i) * xn[0] - ca.sin(th_i) * xn[1], ca.sin(th_i) * xn[0] + ca.cos(th_i) * xn[1])
        olds = ca.vertcat(qi, qr, qn, bias, ar)
        news = ca.vertcat(ca.vertcat(0, 0, th_i, v_i), ca.vertcat(0, 0, 0, vr), *(nb or [ca.SX(0, 1)]), bias_val, 0)  # a_r cancels exactly
        xdot = ca.substitute(hdot, olds, news)
        p = ca.vertcat(c, w, cn, vr, wr)
        dyn = ca.Function("error_dynamics", [xn, u, p], [ca.densify(xdot)], ["x_N", "u", "p"], ["xdot"])
        f = ca.substitute(xdot, u, ca.DM.zeros(2))
        g = ca.jacobian(xdot, u)
        drift = ca.Function("drift", [xn, p], [ca.densify(f)], ["x_N", "p"], ["f"])
        inp = ca.Function("input_matrix", [xn, p], [ca.densify(g)], ["x_N", "p"], ["g"])
        zero_x, zero_u = ca.DM.zeros(xn.shape[0]), ca.DM.zeros(2)
        a_mat = ca.substitute(ca.jacobian(xdot, xn), ca.vertcat(xn, u), ca.vertcat(zero_x, zero_u))
        b_mat = ca.substitute(g, ca.vertcat(xn, u), ca.vertcat(zero_x, zero_u))
        lin = ca.Function("linearisation", [p], [ca.densify(a_mat), ca.densify(b_mat)], ["p"], ["A", "B"])
        return ErrorModel(k, convention, dyn, drift, inp, lin)

    # ------------------------------------------------------------------ batched numpy
    @staticmethod
    def parameters(coupling: Coupling, speed: float, yaw_rate: float) -> np.ndarray:
        """Model parameters of every robot [M, 2K + 3] at reference speed and yaw rate."""
        m = coupling.robots
        return np.concatenate([coupling.leader_weight[:, None], coupling.weights,
                               coupling.leader_weight[coupling.neighbours] * coupling.mask,
                               np.full((m, 1), speed), np.full((m, 1), yaw_rate)], axis=1)

    def f(self, x_n: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Drift of every robot: x_N [M, n], params [M, 2K + 3] -> f [M, 4]."""
        return _evaluator(self, "drift", x_n.shape[0], threading.get_ident())(x_n, params)

    def g(self, x_n: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Input matrices of every robot: -> g [M, 4, 2]."""
        return _evaluator(self, "input_matrix", x_n.shape[0], threading.get_ident())(x_n, params).transpose(0, 2, 1)

    def xdot(self, x_n: np.ndarray, u: np.ndarray, params: np.ndarray) -> np.ndarray:
        """dx_i/dt of every robot: x_N [M, n], u [M, 2], params -> [M, 4]."""
        return _evaluator(self, "dynamics", x_n.shape[0], threading.get_ident())(x_n, u, params)

    def linearise(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A_{N_i} [M, 4, n] and B_i [M, 4, 2] of every robot at the origin."""
        out = [self.linearisation(p) for p in np.atleast_2d(params)]  # setup only: one call per robot
        return np.array([np.asarray(a) for a, _ in out]), np.array([np.asarray(b) for _, b in out])


class BufferedFunction:
    """A CasADi Function evaluated in place on flat numpy buffers (column-major, nonzeros).

    ``Function.buffer()`` evaluates without the per-call numpy -> DM conversion (which costs
    several times a small evaluation).  The outputs are the same arrays at every call: copy
    what must outlive the next one.  One instance belongs to one thread.
    """

    def __init__(self, function: ca.Function):
        self.function = function
        self.inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._buffer, self._eval = function.buffer()
        for i, arr in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(arr))

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, src in zip(self.inputs, args):
            dst[...] = np.ravel(src)
        self._eval()
        return self.outputs


class _BatchEvaluator:
    """A CasADi Function mapped over M robots, evaluated on numpy buffers.

    A C-contiguous [M, n] array has the memory of a column-major n x M matrix, which is what
    ``Function.map(M)`` takes, so inputs are copied flat and outputs read back as [M, cols, rows].
    """

    def __init__(self, function: ca.Function, m: int):
        self._function = BufferedFunction(function.map(m))
        size = function.size_out(0)
        self._shape = (m, size[1], size[0])  # column-major blocks: [M, cols, rows]

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        out = self._function(*args)[0].reshape(self._shape).copy()
        return out[:, 0, :] if out.shape[1] == 1 else out


@lru_cache(maxsize=64)
def _evaluator(model: ErrorModel, name: str, m: int, thread: int) -> _BatchEvaluator:
    # One per thread: the evaluator's buffers are reused by every call (threads of one Dask
    # worker would otherwise overwrite each other's inputs).
    return _BatchEvaluator(getattr(model, name), m)
