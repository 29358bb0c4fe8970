"""The controller-side error model, derived from a robot model (:mod:`workbench.robots`).

The plants and error maps live in :mod:`workbench.robots`, one module per robot kind; this
module keeps the 4-state unicycle's functions under their old names (``plant_rhs``,
``error_state``, ``desired_poses``) and derives, for any kind, the controller-side model.
For the default unicycle, poses ``q`` are ``[p_x, p_y, theta, v]``, error states ``x`` are 4 per
robot, inputs ``u = [u_1, u_2] = [omega_r - omega_i, a_r - a_i]`` are defined relative to the
reference, so that ``omega_i = omega_r - u_1`` and ``a_i = a_r - u_2``.

The plant (ground truth) is simulated in poses; the error state is a measurement of the poses
(docs/model.md).  The controller-side model

    dx_i/dt = f_i(x_{N_i}) + g_i(x_i) u_i

is *derived* here by CasADi automatic differentiation of the error map along the plant, never
copied from the paper (whose Appendix A is wrong, docs/model.md).  The derivation works in a
canonical configuration: x is invariant under a common rigid motion of the reference and the
team, so the reference is placed at the origin with heading 0, every position at the origin,
and the constant formation bias b_i is chosen so that the error map returns the given x_i.
Then (unicycle) th_i = -x_i3, v_i = v_r - x_i4 (``RobotModel.canonical_pose``) and likewise for the neighbours (broadcast convention), and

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
from .robots import CONVENTIONS, RobotModel, get as robot_model, wrap_angle
from .robots.base import unicycle_reference_rhs
from .replay import BatchProgram  # noqa: F401  (re-exported)

UNICYCLE = robot_model("unicycle")


# ----------------------------------------------------------------------------- plant (unicycle)
def plant_rhs(q: np.ndarray, yaw_rate: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """Unicycle kinematics ``dq/dt`` for all robots: q [M, 4], yaw_rate [M], acceleration [M]
    (the 4-state unicycle's plant with u_ref = 0, i.e. the applied yaw rate and acceleration)."""
    u = -np.stack([np.broadcast_to(yaw_rate, q.shape[:1]), np.broadcast_to(acceleration, q.shape[:1])], axis=1)
    return UNICYCLE.plant_rhs(q, np.zeros(2), u)


# ----------------------------------------------------------------------------- error map
def error_state(q: np.ndarray, q_ref: np.ndarray, coupling: Coupling, convention: str = "broadcast",
                robot: RobotModel = UNICYCLE) -> np.ndarray:
    """Error states of all robots [M, NX] (:meth:`workbench.robots.base.RobotModel.error_state`)."""
    return robot.error_state(q, q_ref, coupling, convention)


def desired_poses(q_ref: np.ndarray, coupling: Coupling, robot: RobotModel = UNICYCLE) -> np.ndarray:
    """Poses at which the error is zero: the reference pose shifted by each robot's offset [M, NQ]."""
    return robot.desired_poses(q_ref, coupling)


# ----------------------------------------------------------------------------- CasADi model
@dataclass(frozen=True, eq=False)
class ErrorModel:
    """Controller-side error model of one robot kind for robots with K neighbour slots.

    Attributes
    ----------
    slots : int
        K.  The neighbourhood state x_{N_i} has dimension ``n = NX (K + 1)``, own state first.
    convention : str
        ``broadcast`` or ``literal``.
    dynamics : casadi.Function
        ``(x_N [n], u [NU], p [2K + 3]) -> dx_i/dt [NX]`` (neighbours at their nominal inputs).
    drift : casadi.Function
        ``(x_N, p) -> f_i [NX]``.
    input_matrix : casadi.Function
        ``(x_N, p) -> g_i [NX, NU]``.
    linearisation : casadi.Function
        ``(p) -> (A_{N_i} [NX, n], B_i [NX, NU])`` at x_N = 0, u = 0.
    robot : RobotModel
        The robot kind (dimensions ``NX``, ``NU``).
    coupled : casadi.Function
        ``(x_N, u_N [NU (K + 1)], p) -> dx_i/dt``: with the neighbours' inputs (own first); equal
        to ``dynamics`` when they are zero, and independent of them for the 4-state unicycle.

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
    robot: RobotModel = UNICYCLE
    coupled: ca.Function | None = None

    @property
    def nx(self) -> int:
        return self.robot.NX

    @property
    def nu(self) -> int:
        return self.robot.NU

    @property
    def n_params(self) -> int:
        return 2 * self.slots + 3

    @property
    def state_dim(self) -> int:
        return self.robot.NX * (self.slots + 1)

    @staticmethod
    @lru_cache(maxsize=None)
    def build(slots: int, convention: str = "broadcast", robot: RobotModel = UNICYCLE) -> "ErrorModel":
        """Derive the model by automatic differentiation (cached per (K, convention, robot))."""
        k, nq, nx, nu = slots, robot.NQ, robot.NX, robot.NU
        qi, qn, qr = ca.SX.sym("q_i", nq), ca.SX.sym("q_n", nq * k), ca.SX.sym("q_r", 4)
        bias = ca.SX.sym("b", 2)
        c, w, cn = ca.SX.sym("c"), ca.SX.sym("w", k), ca.SX.sym("c_n", k)
        vr, wr, ar = ca.SX.sym("v_r"), ca.SX.sym("omega_r"), ca.SX.sym("a_r")
        u, un = ca.SX.sym("u", nu), ca.SX.sym("u_n", nu * k)
        h = robot.error_map(qi, qn, qr, bias, c, w, convention)
        z = ca.vertcat(qi, qn, qr)
        u_ref = ca.vertcat(*robot.reference_inputs(qr[3], wr, ar))

        def flow(neighbour_inputs):
            return ca.vertcat(robot.plant(qi, u_ref, u),
                              *[robot.plant(qn[nq * j:nq * j + nq], u_ref, neighbour_inputs(j)) for j in range(k)],
                              unicycle_reference_rhs(qr, wr, ar))

        # The model: neighbours at their nominal inputs (u_j = 0); coupled: with their inputs.
        hdot = ca.jtimes(h, z, flow(lambda j: ca.DM.zeros(nu)))
        hdot_coupled = ca.jtimes(h, z, flow(lambda j: un[nu * j:nu * j + nu]))

        # Canonical configuration consistent with x_N (see module docstring).
        xn = ca.SX.sym("x_N", nx * (k + 1))
        rest_i = robot.canonical_pose(xn[0:nx], vr, c, convention)
        th_i = rest_i[0]
        nb = [ca.vertcat(0, 0, *robot.canonical_pose(xn[nx * (j + 1):nx * (j + 2)], vr, cn[j], convention))
              for j in range(k)]
        bias_val = ca.vertcat(ca.cos(th_i) * xn[0] - ca.sin(th_i) * xn[1], ca.sin(th_i) * xn[0] + ca.cos(th_i) * xn[1])
        olds = ca.vertcat(qi, qr, qn, bias, ar)
        news = ca.vertcat(ca.vertcat(0, 0, *rest_i), ca.vertcat(0, 0, 0, vr), *(nb or [ca.SX(0, 1)]), bias_val, 0)  # a_r cancels exactly
        xdot = ca.substitute(hdot, olds, news)
        p = ca.vertcat(c, w, cn, vr, wr)
        dyn = ca.Function("error_dynamics", [xn, u, p], [ca.densify(xdot)], ["x_N", "u", "p"], ["xdot"])
        u_all = ca.vertcat(u, un)
        coupled = ca.Function("coupled_error_dynamics", [xn, u_all, p],
                              [ca.densify(ca.substitute(hdot_coupled, olds, news))], ["x_N", "u_N", "p"], ["xdot"])
        f = ca.substitute(xdot, u, ca.DM.zeros(nu))
        g = ca.jacobian(xdot, u)
        drift = ca.Function("drift", [xn, p], [ca.densify(f)], ["x_N", "p"], ["f"])
        inp = ca.Function("input_matrix", [xn, p], [ca.densify(g)], ["x_N", "p"], ["g"])
        zero_x, zero_u = ca.DM.zeros(xn.shape[0]), ca.DM.zeros(nu)
        a_mat = ca.substitute(ca.jacobian(xdot, xn), ca.vertcat(xn, u), ca.vertcat(zero_x, zero_u))
        b_mat = ca.substitute(g, ca.vertcat(xn, u), ca.vertcat(zero_x, zero_u))
        lin = ca.Function("linearisation", [p], [ca.densify(a_mat), ca.densify(b_mat)], ["p"], ["A", "B"])
        return ErrorModel(k, convention, dyn, drift, inp, lin, robot, coupled)

    # ------------------------------------------------------------------ batched numpy
    @staticmethod
    def parameters(coupling: Coupling, speed: float, yaw_rate: float) -> np.ndarray:
        """Model parameters of every robot [M, 2K + 3] at reference speed and yaw rate."""
        m = coupling.robots
        return np.concatenate([coupling.leader_weight[:, None], coupling.weights,
                               coupling.leader_weight[coupling.neighbours] * coupling.mask,
                               np.full((m, 1), speed), np.full((m, 1), yaw_rate)], axis=1)

    def f(self, x_n: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Drift of every robot: x_N [M, n], params [M, 2K + 3] -> f [M, NX]."""
        return _evaluator(self, "drift", x_n.shape[0], threading.get_ident())(x_n, params)

    def g(self, x_n: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Input matrices of every robot: -> g [M, NX, NU]."""
        return _evaluator(self, "input_matrix", x_n.shape[0], threading.get_ident())(x_n, params).transpose(0, 2, 1)

    def xdot(self, x_n: np.ndarray, u: np.ndarray, params: np.ndarray) -> np.ndarray:
        """dx_i/dt of every robot: x_N [M, n], u [M, NU], params -> [M, NX]."""
        return _evaluator(self, "dynamics", x_n.shape[0], threading.get_ident())(x_n, u, params)

    def linearise(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A_{N_i} [M, NX, n] and B_i [M, NX, NU] of every robot at the origin."""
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
