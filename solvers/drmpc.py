r"""DRMPC: distributed min-max model predictive control with CasADi and IPOPT.

The paper's optimisation-based baseline (it used fmincon), implemented as one parametric
CasADi NLP pair per neighbourhood shape, built once and solved many times.

Local problem of robot i
------------------------
At control time :math:`t_0` robot i plans its defence :math:`u_{s,i}` and the worst attack
:math:`u_{a,i}` on the grid :math:`t_k = t_0 + kT`, :math:`k = 0, \dots, N - 1`,
:math:`N = t_p / T`, both piecewise constant over T:

.. math::

    \min_{u_s \in \mathcal U_s} \max_{u_a \in \mathcal U_a} J_i(u_s, u_a), \qquad
    J_i = \sum_{k=0}^{N-1} T \left( \|x_{N_i,k}\|^2_{Q_i} + \|u_{s,k}\|^2_{R_s}
          - \beta_i \|u_{a,k}\|^2_{R_a} \right) + \|x_{i,N}\|^2_{P_i},

subject to :math:`x_{i,0}` = the measured error state and, for :math:`k = 0, \dots, N-1`,

.. math::

    x_{i,k+1} = \mathrm{RK4}_T\!\left(x_{i,k};\; u_{s,k} + \beta_i u_{a,k};\;
                \hat x_{j,\cdot},\; p_k\right),
    \qquad \dot x_i = f_i(x_{N_i}, p) + g_i(x_i) u

(``problem.model.dynamics``, derived by CasADi AD from the plant), with the boxes
:math:`\mathcal U_s = \{|u_{s,k}| \le \bar u_s\}`, :math:`\mathcal U_a = \{|u_{a,k}| \le \bar
u_a\}` (``problem.limits``: without them the inner maximisation is unbounded, model.md).
:math:`P_i` is the terminal penalty of :func:`workbench.terminal_penalty.terminal_penalty`;
:math:`p_k` = ``problem.model_parameters(t_0 + kT)[i]`` (reference speed, yaw rate and task
weights at step k).  The left-rectangle rule integrates the stage cost.

**The Bernoulli activation.**  The applied input is :math:`u_s + \beta_t u_a` with
:math:`\beta_t \sim \mathrm{Bernoulli}(\beta_i)`.  Because :math:`\dot x` is affine in the input,
:math:`E[\dot x \mid x] = f + g (u_s + \beta_i u_a)`: the prediction uses these *expected
dynamics* (certainty equivalence in the state), and the attack-cost term is replaced by its
exact expectation :math:`E[\beta_t] \|u_a\|^2_{R_a} = \beta_i \|u_a\|^2_{R_a}`.  For
:math:`\beta_i = 0` (or a zero attack box) the attack drops out of :math:`J_i` and the local
problem is the single minimisation over :math:`u_s`.

**Neighbours.**  :math:`x_{N_i,k}` stacks the robot's own predicted state and its neighbours'
*predicted* states :math:`\hat x_{j,k}`, which are parameters of robot i's NLP (the neighbours'
terms in :math:`\|x_{N_i}\|^2_{Q_i}` are constants of robot i's problem but are kept so that
:math:`J_i` is the paper's cost).  Inside an RK4 step the neighbours' states are interpolated
linearly between grid points (:math:`\hat x_{j,k}` at the first stage, the mean at the middle
stages, :math:`\hat x_{j,k+1}` at the last).

Min-max formulation
-------------------
Three kinds of box-constrained NLP per shape share the cost expression (multiple shooting,
SX with ``expand``, exact Hessian): the attacker's best response
:math:`\mathrm{BR}_a(u_s) = \arg\max_{u_a \in \mathcal U_a} J_i(u_s, u_a)`, the defender's
:math:`\mathrm{BR}_s(u_a) = \arg\min_{u_s \in \mathcal U_s} J_i(u_s, u_a)`, and the defender's
epigraph problem over S attack scenarios :math:`a_1..a_S`

.. math::

    \gamma^\star = \min_{u_s \in \mathcal U_s,\, \gamma} \gamma
    \quad\text{s.t.}\quad J_i(u_s, a_j) \le \gamma, \ j = 1..S .

For every finite scenario set :math:`\gamma^\star \le \min_{u_s}\max_{u_a} J_i` (a
relaxation), while :math:`V(s) = \max_{u_a \in \mathcal U_a} J_i(s, u_a)` is the cost a defence
s actually guarantees.  The *gap* :math:`V(s) - \gamma^\star \ge 0` therefore bounds the
suboptimality of s as a min-max defence; it is recorded for every solve.

**Default, ``method="scenario"``: one epigraph solve per robot per step.**  At the paper's
weights (:math:`\beta R_a` small against the state cost) :math:`J_i` is convex in
:math:`u_a`, the inner maximiser sits on box corners and jumps between them, the local game
has no saddle point and best responses cycle; an exchange method then needs tens of NLPs per
step (``method="exchange"``, below).  Instead each robot carries a small scenario set
(``scenarios`` = S, default 2) from step to step, shifted by Z, and per control step

1. solves the epigraph problem over the carried set (S = 1: the defender's best response to
   it; by the SQP of :mod:`solvers.drmpc_sqp` with ``solver="auto"``, else as an NLP),
   giving s and :math:`\gamma = \max_j J_i(s, a_j)`;
2. re-maximises :math:`J_i(s, \cdot)` cheaply from every scenario by projected gradient ascent
   on the attack box (:meth:`DRMPCController._ascent`, at most ``ascent_steps`` batched
   evaluations of :math:`J_i` and :math:`\nabla_{u_a} J_i`): the first trial is the box corner
   :math:`\bar u_a \operatorname{sign}(\nabla_{u_a} J_i)`, the maximiser of the linearisation,
   which raises J whenever J is convex in :math:`u_a`; rejected trials shrink the step (concave
   directions).  The best point :math:`a^\star` gives :math:`V = J_i(s, a^\star)` and the gap
   :math:`V - \gamma \ge 0` (the ascent never lowers J);
3. adds :math:`a^\star` to the set (replacing the scenario with the lowest cost when full), so
   that the next step hedges against it.  With ``refinements`` = r > 0, steps 1-3 repeat up to
   r more times within the step until the gap is below ``gap_tol`` (an exchange method); the
   first step of a run (empty set, seeded with the linearised maximiser at the warm start) uses
   up to ``game_iterations`` rounds.

So a step costs one epigraph solve and a few function evaluations, the returned attack is the
best the ascent found against the returned defence, and the recorded gap says how much that attack
gains over the scenarios the defence hedged: a small gap certifies the defence to within it
(relative to the local maximiser), a large gap says the scenario set missed an attack.  Stated
property (tested): for any fixed attack :math:`a_f` and the best response
:math:`s_f = \mathrm{BR}_s(a_f)`, :math:`V(s) \le \max_{a \in \{a_f, a_1..a_S\}} J_i(s_f, a) +
\text{gap}` because :math:`\gamma` minimises the scenario maximum.  The maximisation is local
(the global one over a box of a convex function is combinatorial, :math:`2^{2N}` corners), so
V is a lower estimate of the true worst case.

**``method="exchange"`` (accuracy studies).**  Warm-started from the shifted previous solution
:math:`(s, a)`:

1. *Gauss-Seidel best responses* (at most ``best_responses`` rounds): :math:`a = \mathrm{BR}_a(s)`,
   :math:`s^+ = \mathrm{BR}_s(a)`, :math:`\gamma = J_i(s, a) - J_i(s^+, a)`; stop with
   :math:`(s, a)` if :math:`\gamma \le` ``gap_tol``, else :math:`s \leftarrow s^+`.  Where the
   local game has a saddle point this finds it, and :math:`\gamma` is its measured gap.
2. Otherwise the min-max by the exchange method: solve the epigraph problem over the scenarios
   collected so far, re-maximise :math:`a = \mathrm{BR}_a(s)` (IPOPT) from the worst scenario,
   stop if the gap is below ``gap_tol``; else add a, at most ``game_iterations`` times.

The gap of every solve is recorded (``saddle_gap_max``, ``saddle_gap_median``); a solve that
ends above ``gap_tol`` is counted in ``saddle_unconverged`` (for the scenario method without
refinements that is most attacked steps: the gap is an a-posteriori certificate there, not a
stopping test) and its last iterate is used.

Solvers
-------
``solver="auto"`` (default) with the scenario method: the epigraph (and, without attack, the
defence) by an SQP on the condensed problem with exact Hessians, :mod:`solvers.drmpc_sqp`
(math there): per iteration one evaluation of every scenario's cost, gradients and exact
Hessian in :math:`u_s` (CasADi AD of one RK4 step, compiled to C with the recursions over the
horizon when a C compiler works, ``kernel``), the Lagrangian-weighted Hessian, and a dense
41-variable QP solved by DAQP (CasADi ``conic``); backtracking on the scenario maximum;
stopping when the QP predicts a decrease below ``tol`` times the cost scale (recorded per
solve as ``epigraph_residual``).  A solve it does not finish (iteration limit, line search)
is retried with IPOPT on the multiple-shooting NLP.  Measured on this project's 2-core machine
(``workbench run --controller drmpc --robots M --beta 0.5 --attack linear --duration 10``,
M = 2, 4, 6): 2.7-3.5 ms median per robot per step (about 6 QPs) against 13-17 ms for
``"nlp"``; without attack 0.7-0.8 ms against 1.6 ms.

``solver="nlp"`` (the previous default): the defender's best response with CasADi
``sqpmethod`` + ``qrqp`` (exact Hessian; ~2 iterations warm), the epigraph and the attacker's
problem with IPOPT on the multiple-shooting NLPs (their exact Hessians are indefinite; IPOPT's
inertia correction handles that, sqpmethod with qrqp/OSQP failed or stalled on them, also with
``convexify_strategy``, and a Gauss-Newton Hessian needed 3x the iterations).  ``"sqp"`` /
``"ipopt"`` use one plugin for all NLPs.  The exchange method always uses the NLPs (``"auto"``
= ``"nlp"`` there).  Options: ``ipopt_options``, ``sqp_options``, ``max_iter``, ``tol``.

Distributed scheme
------------------
Robots exchange predicted trajectories :math:`\hat x_{i,0..N}` (the expected-input rollouts of
their plans) with their neighbours.  Synchronous Jacobi: in each of ``rounds`` rounds per
control step, every robot solves its local min-max with its neighbours' latest predictions,
then all predictions are updated at once.  Between control steps a neighbour's plan is shifted
by :math:`Z = t_c / T` steps (its tail held) and translated so that it starts at the
neighbour's measured state.  There is no centralised NLP: one NLP solve per robot (the Python
loop over robots is only around the solver calls).

Warm start and failures
-----------------------
Primal (inputs) and dual (bound multipliers) values of both solvers are warm-started from the
previous step's solution shifted by Z steps.  A solve whose IPOPT status is not a success is
recorded (step, robot, status, iterations, time; :attr:`DRMPCController.failures`), the robot
applies its shifted previous plan, and the run continues; ``summary()["solver_failures"]``
counts such (robot, step) pairs.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solvers.drmpc_sqp import EpigraphSQP, ScenarioModel
from workbench.controller import Controller, Observation
from workbench.errors import ConfigError
from workbench.terminal_penalty import terminal_penalty

#: IPOPT statuses accepted as converged.
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

MODELS = ("nonlinear", "linear")
METHODS = ("scenario", "exchange")
SOLVERS = ("auto", "nlp", "sqp", "ipopt")
KERNELS = ("auto", "c", "casadi")


def _succeeded(stats: dict) -> bool:
    """Converged by the solver's own test (IPOPT and sqpmethod both report ``success``)."""
    return bool(stats.get("success", stats.get("return_status") in SUCCESS))


def rk4(dyn, x_i, u, nb0, nb1, p, dt):
    r"""One RK4 step of robot i's error state with neighbours interpolated linearly.

    Parameters
    ----------
    dyn : casadi.Function
        ``(x_N [n], u [2], p) -> dx_i/dt [4]``.
    x_i : SX [4]
    u : SX [2]
        Input held over the step.
    nb0, nb1 : SX [4K]
        Neighbour states at the start and end of the step.
    p : SX [2K + 3]
    dt : float

    Returns
    -------
    SX [4]
        :math:`x_i + \tfrac{dt}{6}(k_1 + 2k_2 + 2k_3 + k_4)`.
    """
    mid = 0.5 * (nb0 + nb1)
    k1 = dyn(ca.vertcat(x_i, nb0), u, p)
    k2 = dyn(ca.vertcat(x_i + dt / 2 * k1, mid), u, p)
    k3 = dyn(ca.vertcat(x_i + dt / 2 * k2, mid), u, p)
    k4 = dyn(ca.vertcat(x_i + dt * k3, nb1), u, p)
    return x_i + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True, eq=False)
class Layout:
    """Index layout of the parameter vector theta of one local problem.

    ``theta = [x_0 (4), x_nb (N+1) x 4K, p (N x (2K+3)), beta (1), P (16)]``, each block
    row-major (time first).
    """

    slots: int
    steps: int

    @property
    def n_nb(self) -> int:
        return (self.steps + 1) * 4 * self.slots

    @property
    def n_p(self) -> int:
        return self.steps * (2 * self.slots + 3)

    @property
    def size(self) -> int:
        return 4 + self.n_nb + self.n_p + 1 + 16

    def pack(self, x0, x_nb, params, beta, P) -> np.ndarray:
        """theta for every robot: x0 [M, 4], x_nb [M, N+1, 4K], params [M, N, 2K+3], beta [M], P [M, 4, 4] -> [M, size]."""
        m = x0.shape[0]
        return np.concatenate([x0, x_nb.reshape(m, -1), params.reshape(m, -1), beta[:, None], P.reshape(m, 16)], axis=1)


class LocalProblem:
    r"""One robot's parametric min-max problem for K neighbour slots (built once).

    Decision vectors are the input sequences flattened row-major, ``u[2k:2k+2]`` = input of
    step k.  Attributes ``cost(u_s, u_a, theta) -> J`` and ``rollout(u_s, u_a, theta) ->
    X [4, N+1]`` (the expected-input prediction) and ``value_grad(u_s, u_a, theta) -> (J,
    dJ/du_a)`` are CasADi Functions; ``defence`` and ``attack`` are the best-response solvers
    (``p = [theta, other player's inputs]``; the attack solver minimises :math:`-J`), with the
    plugins of ``solver`` (module docstring, "Solvers").
    """

    def __init__(self, model, steps: int, dt: float, Q: np.ndarray, R_s: np.ndarray, R_a: np.ndarray,
                 *, linear: bool = False, ipopt: dict | None = None, solver: str = "sqp", sqp: dict | None = None,
                 kernel: str = "auto"):
        k, n = model.slots, model.state_dim
        self.layout = lay = Layout(k, steps)
        self.steps = steps
        theta = ca.SX.sym("theta", lay.size)
        us, ua = ca.SX.sym("u_s", 2 * steps), ca.SX.sym("u_a", 2 * steps)
        x0 = theta[0:4]
        off = 4
        nb = ca.reshape(theta[off:off + lay.n_nb], 4 * k, steps + 1) if k else None  # column k = step k
        off += lay.n_nb
        pw = 2 * k + 3
        par = ca.reshape(theta[off:off + lay.n_p], pw, steps)
        off += lay.n_p
        beta = theta[off]
        P = ca.reshape(theta[off + 1:off + 17], 4, 4)

        if linear:
            xs, us_, ps_ = ca.SX.sym("x_N", n), ca.SX.sym("u", 2), ca.SX.sym("p", pw)
            A, B = model.linearisation(ps_)
            dyn = ca.Function("linear_dynamics", [xs, us_, ps_], [ca.mtimes(A, xs) + ca.mtimes(B, us_)])
        else:
            dyn = model.dynamics
        empty = ca.SX(0, 1)
        Qs, Rs, Ra = ca.DM(Q), ca.DM(R_s), ca.DM(R_a)

        def shooting(u_s, u_a, X):
            """Cost and shooting residuals of one attack scenario (multiple shooting: the
            states x_1..x_N are decision variables, so the Hessian of the Lagrangian is
            block-sparse; single shooting gives a dense Hessian of ~5e5 SX instructions at
            N = 20, ~10x slower per IPOPT iteration)."""
            x, J, res = x0, 0, []
            for j in range(steps):  # symbolic unrolling over the horizon
                usj, uaj = u_s[2 * j:2 * j + 2], u_a[2 * j:2 * j + 2]
                nb0 = nb[:, j] if k else empty
                nb1 = nb[:, j + 1] if k else empty
                xn = ca.vertcat(x, nb0)
                J += dt * (ca.bilin(Qs, xn, xn) + ca.bilin(Rs, usj, usj) - beta * ca.bilin(Ra, uaj, uaj))
                res.append(X[4 * j:4 * j + 4] - rk4(dyn, x, usj + beta * uaj, nb0, nb1, par[:, j], dt))
                x = X[4 * j:4 * j + 4]
            return J + ca.bilin(P, x, x), ca.vertcat(*res)

        # Single-shooting cost J(u_s, u_a, theta) and the expected-input prediction X [4, N+1].
        x, J_ss, states = x0, 0, [x0]
        for j in range(steps):
            usj, uaj = us[2 * j:2 * j + 2], ua[2 * j:2 * j + 2]
            nb0 = nb[:, j] if k else empty
            nb1 = nb[:, j + 1] if k else empty
            xn = ca.vertcat(x, nb0)
            J_ss += dt * (ca.bilin(Qs, xn, xn) + ca.bilin(Rs, usj, usj) - beta * ca.bilin(Ra, uaj, uaj))
            x = rk4(dyn, x, usj + beta * uaj, nb0, nb1, par[:, j], dt)
            states.append(x)
        J_ss += ca.bilin(P, x, x)
        self.cost = ca.Function("cost", [us, ua, theta], [J_ss], ["u_s", "u_a", "theta"], ["J"])
        self.rollout = ca.Function("rollout", [us, ua, theta], [ca.horzcat(*states)], ["u_s", "u_a", "theta"], ["X"])

        self._ipopt_opts = {"expand": True, "print_time": False, "error_on_fail": False,
                            "ipopt": {"print_level": 0, "sb": "yes", **(ipopt or {})}}
        if solver == "ipopt":
            self._plugin, self._opts = "ipopt", self._ipopt_opts
        else:
            # SQP (exact Hessian) with CasADi's active-set QP solver: at the 2-3 iterations a
            # warm-started defence solve needs, IPOPT's per-call overhead dominates (module
            # docstring, "Solvers").
            self._plugin = "sqpmethod"
            self._opts = {"expand": True, "print_time": False, "error_on_fail": False, "qpsol": "qrqp",
                          "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                            "error_on_fail": False},
                          "print_header": False, "print_iteration": False, "print_status": False,
                          **(sqp or {})}
        self._solver = solver
        X = ca.SX.sym("X", 4 * steps)
        J, g = shooting(us, ua, X)
        self.defence = ca.nlpsol("drmpc_defence", self._plugin,
                                 {"x": ca.vertcat(us, X), "p": ca.vertcat(theta, ua), "f": J, "g": g}, self._opts)
        # "auto": a defence solve that sqpmethod does not converge (rare: ~1 in 500 at beta = 0,
        # an indefinite QP far from the solution) is retried once with IPOPT.
        self.defence_retry = (ca.nlpsol("drmpc_defence_ipopt", "ipopt",
                                        {"x": ca.vertcat(us, X), "p": ca.vertcat(theta, ua), "f": J, "g": g},
                                        self._ipopt_opts) if solver == "auto" else None)
        # "auto": the attacker's problem (a maximisation: indefinite Hessian) and the epigraph
        # go to IPOPT, whose inertia correction handles non-convexity; sqpmethod with qrqp and
        # the exact Hessian failed or stalled on them (module docstring, "Solvers").
        self._robust = ("ipopt", self._ipopt_opts) if solver == "auto" else (self._plugin, self._opts)
        self.attack = ca.nlpsol("drmpc_attack", self._robust[0],
                                {"x": ca.vertcat(ua, X), "p": ca.vertcat(theta, us), "f": -J, "g": g}, self._robust[1])
        self._shooting, self._theta, self._us = shooting, theta, us
        self._epigraph = {}
        # Value and attack gradient of J (single shooting) for the cheap re-maximisation,
        # mapped over scenario columns so that one call serves all scenarios of a robot.
        self.value_grad = ca.Function("value_grad", [us, ua, theta], [J_ss, ca.gradient(J_ss, ua)],
                                      ["u_s", "u_a", "theta"], ["J", "dJ_da"]).expand()
        self._mapped = {}
        self._sqp_parts = (dyn, k, pw, lay, dt, Q, R_s, R_a, kernel)
        self._sqp = None
        self.kernel_used, self.kernel_note = None, "not built (the SQP is used by solver='auto', method='scenario')"

    @property
    def has_sqp(self) -> bool:
        return self._sqp is not None

    @property
    def sqp(self) -> EpigraphSQP:
        """The epigraph SQP (built on first use: only ``solver="auto"`` with the scenario method
        needs it, and its kernel costs a compile the first time on a machine)."""
        if self._sqp is None:
            dyn, k, pw, lay, dt, Q, R_s, R_a, kernel = self._sqp_parts
            # One RK4 step and its first and second derivatives (solvers/drmpc_sqp.py compiles
            # them to C with its recursions when it can).
            xs, v1 = ca.SX.sym("x", 4), ca.SX.sym("v", 2)
            nb0s, nb1s, ps = ca.SX.sym("nb0", 4 * k), ca.SX.sym("nb1", 4 * k), ca.SX.sym("p", pw)
            x_next = rk4(dyn, xs, v1, nb0s, nb1s, ps, dt)
            zv = ca.vertcat(xs, v1)
            jac = [ca.densify(ca.jacobian(x_next, xs)), ca.densify(ca.jacobian(x_next, v1))]
            hess = ca.horzcat(*[ca.vec(ca.densify(ca.hessian(x_next[c], zv)[0])) for c in range(4)])  # [36, 4]
            step_in = [xs, v1, nb0s, nb1s, ps]
            step_functions = (ca.Function("drmpc_step0", step_in, [x_next]),
                              ca.Function("drmpc_step1", step_in, [x_next, *jac]),
                              ca.Function("drmpc_step2", step_in, [x_next, *jac, hess]))
            model = ScenarioModel(self.rollout, step_functions, lay, dt, Q, R_s, R_a,
                                  kernel="numpy" if kernel == "casadi" else "auto")
            if kernel == "c" and model.kernel != "c":
                import warnings

                warnings.warn(f"DRMPC kernel = 'c' unavailable: {model.kernel_note}", RuntimeWarning, stacklevel=3)
            self.kernel_used, self.kernel_note = model.kernel, model.kernel_note
            self.scenario_model = model
            self._sqp = EpigraphSQP(model)
        return self._sqp

    def value_grad_map(self, scenarios: int) -> ca.Function:
        """``value_grad`` over ``scenarios`` attack columns: (u_s [2N], U_a [2N, S], theta) -> (J [1, S], dJ/da [2N, S])."""
        if scenarios not in self._mapped:
            self._mapped[scenarios] = self.value_grad.map(scenarios, [True, False, True], [False, False])
        return self._mapped[scenarios]

    def epigraph(self, scenarios: int):
        r"""Defender's epigraph NLP over ``scenarios`` = S attack sequences (built on first use).

        :math:`\min_{u_s \in \mathcal U_s, \gamma} \gamma` s.t. :math:`J_i(u_s, a_j) \le \gamma`,
        j = 1..S.  Variables ``[u_s (2N), X_1..X_S (4N each), gamma]``; parameters
        ``[theta, a_1..a_S]``; constraints ``[shooting_1..S (4N each) = 0, J_j - gamma <= 0]``.
        """
        if scenarios not in self._epigraph:
            n = self.steps
            a = ca.SX.sym("a", 2 * n * scenarios)
            Xs = ca.SX.sym("Xs", 4 * n * scenarios)
            gamma = ca.SX.sym("gamma")
            costs, res = [], []
            for j in range(scenarios):  # symbolic construction over scenarios
                J, g = self._shooting(self._us, a[2 * n * j:2 * n * (j + 1)], Xs[4 * n * j:4 * n * (j + 1)])
                costs.append(J - gamma)
                res.append(g)
            nlp = {"x": ca.vertcat(self._us, Xs, gamma), "p": ca.vertcat(self._theta, a), "f": gamma,
                   "g": ca.vertcat(*res, *costs)}
            plugin, opts = self._robust
            self._epigraph[scenarios] = ca.nlpsol(f"drmpc_epigraph_{scenarios}", plugin, nlp, opts)
        return self._epigraph[scenarios]


def _shift(plan: np.ndarray, z: int) -> np.ndarray:
    """Shift sequences [M, N, d] forward by z steps, holding the last entry."""
    if z <= 0:
        return plan.copy()
    n = plan.shape[1]
    z = min(z, n)
    return np.concatenate([plan[:, z:], np.repeat(plan[:, -1:], z, axis=1)], axis=1)


class DRMPCController(Controller):
    r"""Distributed min-max MPC (see the module docstring for the formulation).

    Parameters
    ----------
    method : {"scenario", "exchange"}
        Local min-max: one epigraph solve over the carried scenario set plus a cheap
        re-maximisation (default, fast), or best responses then an epigraph exchange until the
        gap closes (accurate, ~40x slower at the paper's weights).  Module docstring.
    solver : {"auto", "nlp", "sqp", "ipopt"}
        "auto": the condensed exact-Hessian SQP for the scenario method (IPOPT as its
        fallback); "nlp": IPOPT epigraph and sqpmethod defence; "sqp" / "ipopt": one NLP
        plugin for all (module docstring, "Solvers").
    kernel : {"auto", "c", "casadi"}
        Evaluation of the SQP's scenario derivatives: compiled C (CasADi-generated step
        derivatives and the horizon recursions, built once per neighbourhood shape and cached
        on disk, :mod:`workbench.native`) when a C compiler works ("auto"; "c" warns if it
        does not), or CasADi's virtual machine with numpy recursions ("casadi", ~10x slower).
    rounds : int
        Synchronous Jacobi rounds of neighbour exchange per control step (default 1).
    game_iterations : int
        Exchange method: maximum epigraph-exchange rounds per solve (phase 2).  Scenario
        method: maximum rounds at the first step of a run (empty scenario set).
    best_responses : int
        Exchange method: maximum Gauss-Seidel best-response rounds before phase 2.
    scenarios : int, optional
        Maximum number S of attack scenarios in the epigraph problem (default 2 for
        ``"scenario"``, 4 for ``"exchange"``).
    refinements : int
        Scenario method: extra exchange rounds per step while the gap exceeds ``gap_tol``
        (default 0: one NLP per step).
    ascent_steps : int
        Scenario method: evaluations of the projected-gradient re-maximisation per solve.
    gap_tol : float
        Saddle-point / min-max gap (cost units) at which a local solve stops.
    max_iter : int
        Iteration limit per solve: QPs of the epigraph SQP (``solver="auto"``), iterations of
        IPOPT and sqpmethod.
    tol : float
        Epigraph SQP: stop when the QP predicts a decrease below ``tol`` times max(1, |cost|);
        IPOPT ``tol``; sqpmethod ``tol_pr`` and ``tol_du``.
    ipopt_options : dict, optional
        Further IPOPT options (override the defaults, including warm-start settings).
    sqp_options : dict, optional
        Further sqpmethod options (e.g. ``qpsol``, ``qpsol_options``).
    model : {"nonlinear", "linear"}
        Prediction model: the CasADi error model, or its linearisation at the origin
        (``A_{N_i}(p_k) x_{N_i} + B_i u``; for tests against LQR).
    warm_start : bool
        Warm-start primal and dual values from the shifted previous solution.
    """

    name = "drmpc"

    def __init__(self, *, method: str = "scenario", solver: str = "auto", rounds: int = 1, game_iterations: int = 20,
                 gap_tol: float = 1e-6, max_iter: int = 100, tol: float = 1e-8, ipopt_options: dict | None = None,
                 sqp_options: dict | None = None, model: str = "nonlinear", warm_start: bool = True,
                 scenarios: int | None = None, best_responses: int = 3, refinements: int = 0, ascent_steps: int = 6,
                 kernel: str = "auto"):
        super().__init__()
        if method not in METHODS:
            raise ConfigError("controller.drmpc.method", f"must be one of {', '.join(METHODS)}; got {method!r}")
        if solver not in SOLVERS:
            raise ConfigError("controller.drmpc.solver", f"must be one of {', '.join(SOLVERS)}; got {solver!r}")
        if scenarios is None:
            scenarios = 2 if method == "scenario" else 4
        for key, value, low in (("rounds", rounds, 1), ("game_iterations", game_iterations, 1), ("max_iter", max_iter, 1),
                                ("scenarios", scenarios, 1), ("best_responses", best_responses, 0),
                                ("refinements", refinements, 0), ("ascent_steps", ascent_steps, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ConfigError(f"controller.drmpc.{key}", f"must be an integer >= {low}; got {value!r}")
        for key, value in (("gap_tol", gap_tol), ("tol", tol)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"controller.drmpc.{key}", f"must be a finite number > 0; got {value!r}")
        if kernel not in KERNELS:
            raise ConfigError("controller.drmpc.kernel", f"must be one of {', '.join(KERNELS)}; got {kernel!r}")
        self.kernel = kernel
        if model not in MODELS:
            raise ConfigError("controller.drmpc.model", f"must be one of {', '.join(MODELS)}; got {model!r}")
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise ConfigError("controller.drmpc.ipopt_options", f"must be a table of IPOPT options; got {type(ipopt_options).__name__}")
        if sqp_options is not None and not isinstance(sqp_options, dict):
            raise ConfigError("controller.drmpc.sqp_options", f"must be a table of sqpmethod options; got {type(sqp_options).__name__}")
        if not isinstance(warm_start, bool):
            raise ConfigError("controller.drmpc.warm_start", f"must be true or false; got {warm_start!r}")
        self.rounds, self.game_iterations, self.gap_tol = int(rounds), int(game_iterations), float(gap_tol)
        self.model_kind, self.warm_start, self.scenarios = model, warm_start, int(scenarios)
        self.best_responses = int(best_responses)
        self.method, self.solver = method, solver
        self.refinements, self.ascent_steps = int(refinements), int(ascent_steps)
        self.sqp = {"max_iter": int(max_iter), "tol_pr": float(tol), "tol_du": float(tol), **(sqp_options or {})}
        ipopt = {"max_iter": int(max_iter), "tol": float(tol)}
        if warm_start:
            ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                          "warm_start_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
                          "mu_init": 1e-4})
        ipopt.update(ipopt_options or {})
        self.ipopt = ipopt
        self.local = None

    # ------------------------------------------------------------------ set-up
    def reset(self, problem, rng):
        p = self.problem = problem
        t = p.timing
        self.N, self.T, self.Z = t.horizon_steps, t.step, t.control_steps
        # Per thread: the local problem's evaluation buffers are reused by every solve.
        key = (threading.get_ident(), p.slots, p.convention, self.N, self.T, self.model_kind, p.costs.Q_block.tobytes(),
               p.costs.R_s.tobytes(), p.costs.R_a.tobytes(), self.solver, self.kernel,
               repr(sorted((k, repr(v)) for k, v in self.ipopt.items())), repr(sorted((k, repr(v)) for k, v in self.sqp.items())))
        # "auto" and "nlp" build the same NLPs ("auto" solves the scenario epigraph by the SQP).
        nlp_solver = "auto" if self.solver == "nlp" else self.solver
        self.local = _local_problem(key, p.model, self.N, self.T, p.Q, p.costs.R_s, p.costs.R_a,
                                    self.model_kind == "linear", self.ipopt, nlp_solver, self.sqp, self.kernel)
        m, N = p.robots, self.N
        tp = terminal_penalty(p)
        self.terminal = tp
        self.P = np.asarray(tp.P, float)                                  # [M, 4, 4]
        box_s, box_a = p.limits.defence_box, p.limits.attack_box
        free = np.full(4 * N, np.inf)
        self.bounds_s = (np.r_[-np.tile(box_s, N), -free], np.r_[np.tile(box_s, N), free])
        self.bounds_a = (np.r_[-np.tile(box_a, N), -free], np.r_[np.tile(box_a, N), free])
        self.attack_box_zero = not np.any(box_a > 0)
        self.box_a = np.tile(box_a, N)
        self.us = np.zeros((m, N, 2))
        self.ua = np.zeros((m, N, 2))
        # Dual warm start: bound multipliers of the inputs [M, N, 2] and multipliers of the
        # shooting constraints [M, N, 4], of the defence (s) and attack (a) solvers.
        self.duals = {"ls": np.zeros((m, N, 2)), "gs": np.zeros((m, N, 4)),
                      "la": np.zeros((m, N, 2)), "ga": np.zeros((m, N, 4))}
        self.plan_x = None                                                # [M, N+1, 4] predictions
        # Attack scenarios of the epigraph, per robot: (attacks [2N], their states [4N],
        # epigraph duals (S, lam_x, lam_g) or None).
        self.scen = [([], [], None) for _ in range(m)]
        self._epi_box = {}
        if self.method == "scenario" and self.solver == "auto":
            # Build now, so that solve times exclude set-up (kernel compile, DAQP instances).
            for S in range(1, self.scenarios + 1):
                self.local.sqp.qp(S)
        if np.any(p.beta > 0) and not self.attack_box_zero:
            # Build now, so that solve times exclude set-up (the scenario method solves S = 1 as
            # the defence best response).
            for S in range(1 if self.method == "exchange" else 2, self.scenarios + 1):
                self.local.epigraph(S)
        self._param_cache: dict = {}
        self.records = []                                                 # per step: dicts of [M] arrays
        self.failures = []
        self.last_theta = None
        # Per robot, the last scenario-method game: scenarios used, gamma, value, worst attack.
        self.last_games = [None] * m

    # ------------------------------------------------------------------ helpers
    def _horizon_parameters(self, t0: float) -> np.ndarray:
        """Model parameters along the horizon [M, N, 2K+3]."""
        # Consecutive control steps share N - Z of their grid times: cache by grid index.
        base = int(round(t0 / self.T))
        if abs(t0 - base * self.T) > 1e-9 * self.T:
            return np.stack([self.problem.model_parameters(t0 + j * self.T) for j in range(self.N)], axis=1)
        cache = self._param_cache
        rows = []
        for j in range(self.N):  # loop over horizon steps
            hit = cache.get(base + j)
            if hit is None:
                hit = cache[base + j] = self.problem.model_parameters((base + j) * self.T)
            rows.append(hit)
        for key in [k for k in cache if k < base]:
            del cache[key]
        return np.stack(rows, axis=1)

    def _neighbour_predictions(self, coupling, plans: np.ndarray) -> np.ndarray:
        """x_nb [M, N+1, 4K] from every robot's prediction plans [M, N+1, 4]."""
        nb = plans[coupling.neighbours] * coupling.mask[:, :, None, None]     # [M, K, N+1, 4]
        return nb.transpose(0, 2, 1, 3).reshape(plans.shape[0], self.N + 1, -1)

    def _solve(self, theta: np.ndarray, beta_i: float, s: np.ndarray, a: np.ndarray, X: np.ndarray, duals: dict,
               scenarios: tuple):
        """Local min-max of one robot (module docstring).

        ``X`` [4N] warm-starts the shooting states x_1..x_N.  Returns u_s [2N], u_a [2N], the
        predicted states x_1..x_N [4N] of (u_s, u_a), the new duals (same keys) and an info
        dict (IPOPT iterations, status, saddle gap, best-response rounds, converged).
        """
        loc, N = self.local, self.N
        attack_on = beta_i > 0 and not self.attack_box_zero
        d = dict(duals)
        if self.method == "scenario" and self.solver == "auto":
            return self._solve_sqp(theta, attack_on, s, a, d, scenarios)
        zeros_x = np.zeros(4 * N)
        iters, status, ok = 0, "Solve_Succeeded", True

        def run(solver, u0, X0, p, bounds, lam_u, lam_g):
            nonlocal iters, status, ok
            kw = {"x0": np.r_[u0, X0], "p": p, "lbx": bounds[0], "ubx": bounds[1], "lbg": 0.0, "ubg": 0.0}
            if self.warm_start:
                kw["lam_x0"] = np.r_[lam_u, zeros_x]
                kw["lam_g0"] = lam_g
            sol = solver(**kw)
            st = solver.stats()
            iters += max(int(st.get("iter_count", 0)), 0)
            if not _succeeded(st) and solver is loc.defence and loc.defence_retry is not None:
                sol = loc.defence_retry(**kw)
                st = loc.defence_retry.stats()
                iters += max(int(st.get("iter_count", 0)), 0)
            if not _succeeded(st):
                ok, status = False, st["return_status"]
            z = np.asarray(sol["x"]).ravel()
            return (z[:2 * N], z[2 * N:], np.asarray(sol["lam_x"]).ravel()[:2 * N], np.asarray(sol["lam_g"]).ravel(),
                    float(sol["f"]))

        gap, rounds, S = 0.0, 0, 0
        if attack_on and self.method == "scenario":
            s, a, X, d, scenarios, info = self._solve_scenario(theta, s, a, X, d, scenarios, run, lambda: (ok, status))
            info["iterations"] += iters   # those of the defence solves made through run()
            return s, a, X, d, scenarios, info
        if not attack_on:
            a = np.zeros(2 * N)
            s, X, d["ls"], d["gs"], _ = run(loc.defence, s, X, np.r_[theta, a], self.bounds_s, d["ls"], d["gs"])
        else:
            A, XA, epi = list(scenarios[0]), list(scenarios[1]), scenarios[2]
            # Phase 1: Gauss-Seidel best responses (fast where a saddle point exists).
            a, X, d["la"], d["ga"], f_a = run(loc.attack, a, X, np.r_[theta, s], self.bounds_a, d["la"], d["ga"])
            done = False
            for rounds in range(1, self.best_responses + 1):  # noqa: B007 (rounds is reported)
                s_new, X_new, ls, gs, f_s = run(loc.defence, s, X, np.r_[theta, a], self.bounds_s, d["ls"], d["gs"])
                gap = -f_a - f_s                  # J(s, BR_a(s)) - min_us J(us, BR_a(s))
                d["ls"], d["gs"] = ls, gs
                if not ok or gap <= self.gap_tol:
                    done = True
                    break
                A, XA = (A + [a])[-self.scenarios:], (XA + [X])[-self.scenarios:]
                s, X = s_new, X_new
                a, X, d["la"], d["ga"], f_a = run(loc.attack, a, X, np.r_[theta, s], self.bounds_a, d["la"], d["ga"])
            if not done:
                A, XA = (A + [a])[-self.scenarios:], (XA + [X])[-self.scenarios:]
            # Phase 2: epigraph exchange over attack scenarios (no saddle point: true min-max).
            for rounds in range(rounds + 1, rounds + 1 + (0 if done or not ok else self.game_iterations)):
                S = len(A)
                e = self._epigraph_nlp(theta, s, A, XA, epi)
                iters += e["iterations"]
                if e["status"] is not None:
                    ok, status = False, e["status"]
                    break
                s, gamma, XA, Js, epi = e["s"], e["gamma"], e["XA"], e["J"], e["duals"]
                # Re-maximise over the attack given s, from the worst scenario.
                w = int(np.argmax(Js))
                a, X, d["la"], d["ga"], f_a = run(loc.attack, A[w], XA[w], np.r_[theta, s], self.bounds_a, d["la"], d["ga"])
                if not ok:
                    break
                value = max(-f_a, float(Js.max()))
                if -f_a < Js.max():  # the ascent found a lower local max: report the worst scenario
                    a, X = A[w], XA[w]
                gap = value - gamma
                if gap <= self.gap_tol:
                    break
                # Exchange step: add the new worst-case attack (replacing the least active scenario).
                if S < self.scenarios:
                    A.append(a)
                    XA.append(X)
                else:
                    drop = int(np.argmin(Js))
                    A[drop], XA[drop] = a, X
            scenarios = (A, XA, epi)
        info = {"iterations": iters, "status": status, "ok": ok, "gap": gap, "game_rounds": rounds,
                "converged": (not attack_on) or (ok and gap <= self.gap_tol), "scenarios": S}
        return s, a, X, d, scenarios, info

    def _solve_sqp(self, theta, attack_on, s, a, d, scenarios):
        """Scenario method with the exact-Hessian SQP (``solver="auto"``; solvers/drmpc_sqp.py).

        Same game as :meth:`_solve_scenario` (carried scenarios, epigraph, re-maximisation,
        exchange), with the epigraph (and, without attack, the defence) solved by the dense
        SQP.  A solve the SQP does not finish is retried with IPOPT on the multiple-shooting
        NLP (the defence, or the epigraph over the same scenarios)."""
        loc, N = self.local, self.N
        lb, ub = self.bounds_s[0][:2 * N], self.bounds_s[1][:2 * N]
        budget = int(self.sqp["max_iter"])
        tol = float(self.sqp["tol_pr"])
        iters, ok, status = 0, True, "Solve_Succeeded"
        residual = [0.0]      # largest SQP stationarity certificate of this solve

        contexts = {}

        def first_order(s, U, theta):
            S = U.shape[1]
            if S not in contexts:
                contexts[S] = loc.scenario_model.context(theta, S)
            d1 = loc.scenario_model.derivatives(s, np.ascontiguousarray(U.T), contexts[S], second=False)
            return d1["J"], d1["dJ_da"].T

        def epigraph(s, A):
            nonlocal iters, ok, status
            r = loc.sqp.solve(s, np.stack(A), theta, lb, ub, max_iter=budget, tol=tol)
            iters += r["iterations"]
            residual[0] = max(residual[0], r["decrease"] if r["ok"] else 0.0)
            if r["ok"]:
                return r["s"], r["J"], r["dJ_da"]
            # Retry with IPOPT (multiple shooting) from the SQP's last iterate, states warm-started
            # from its rollouts.
            S = len(A)
            s = r["s"]
            XA = [np.asarray(loc.rollout(s, v, theta))[:, 1:].T.ravel() for v in A]
            if S == 1:
                solver = loc.defence_retry
                kw = {"x0": np.r_[s, XA[0]], "p": np.r_[theta, A[0]], "lbx": self.bounds_s[0],
                      "ubx": self.bounds_s[1], "lbg": 0.0, "ubg": 0.0}
            else:
                solver = loc.epigraph(S)
                kw = self._epigraph_args(theta, s, A, XA, float(r["J"].max()))
            sol = solver(**kw)
            st = solver.stats()
            iters += max(int(st.get("iter_count", 0)), 0)
            if not _succeeded(st):
                ok, status = False, st["return_status"]
                return s, None, None
            s1 = np.asarray(sol["x"]).ravel()[:2 * N]
            d1 = loc.scenario_model.derivatives(s1, np.stack(A), theta, second=False)
            return s1, d1["J"], d1["dJ_da"]

        if not attack_on:
            zero = np.zeros(2 * N)
            s, _, _ = epigraph(s, [zero])
            X = loc.scenario_model.costs(s, zero[None, :], theta)[1][0, 1:].ravel()
            info = {"iterations": iters, "status": status, "ok": ok, "gap": 0.0, "game_rounds": 0,
                    "converged": ok, "scenarios": 0, "residual": residual[0]}
            return s, zero, X, d, scenarios, info

        A = [v.copy() for v in scenarios[0]]
        refinements = self.refinements
        if not A:
            # Cold start: the linearised maximiser at the warm start (a box corner), then
            # exchange rounds until the gap closes (once per run: later steps carry the set).
            ga = loc.scenario_model.derivatives(s, a[None, :], theta, second=False)["dJ_da"]
            A = [np.where(ga[0] >= 0, 1.0, -1.0) * self.box_a]
            refinements = max(refinements, self.game_iterations)
        gap, rounds, S, game, a_best = 0.0, 0, len(A), None, a
        for rounds in range(1, refinements + 2):
            S = len(A)
            s, J, Ga = epigraph(s, A)
            if not ok:
                break
            U, Jv, J0 = self._ascent(theta, s, np.stack(A, axis=1), start=(J, Ga.T), evaluate=first_order)
            gamma, w = float(J0.max()), int(np.argmax(Jv))
            gap = float(Jv[w]) - gamma      # >= 0: the ascent never lowers J
            game = {"scenarios": [v.copy() for v in A], "gamma": gamma, "value": float(Jv[w]), "attack": U[:, w].copy()}
            a_best = U[:, w].copy()
            if not np.array_equal(a_best, A[w]) or Jv[w] > J0[w]:
                # Exchange step (used now if refining, else carried to the next control step).
                if S < self.scenarios:
                    A.append(a_best)
                else:
                    A[int(np.argmin(J0))] = a_best
            if gap <= self.gap_tol:
                break
        X = loc.scenario_model.costs(s, a_best[None, :], theta)[1][0, 1:].ravel()
        info = {"iterations": iters, "status": status, "ok": ok, "gap": gap, "game_rounds": rounds,
                "converged": ok and gap <= self.gap_tol, "scenarios": S, "game": game if ok else None,
                "residual": residual[0]}
        return s, a_best, X, d, (A, [], None), info

    def _ascent(self, theta: np.ndarray, s: np.ndarray, U: np.ndarray, start=None, evaluate=None):
        r"""Cheap local re-maximisation of :math:`J_i(s, \cdot)` from every scenario column.

        Projected gradient ascent on the attack box, batched over the S columns of U [2N, S]
        (one mapped CasADi call per iteration): the first trial step is long enough to reach
        the box corner :math:`\bar u_a \operatorname{sign}(\nabla_a J)`, the linearised
        maximiser (exactly the maximiser of the linearisation, and an ascent step whenever J is
        convex in :math:`u_a`, as at the paper's weights); a trial that does not raise J is
        rejected and that column's step shrunk tenfold (concave directions).  J never
        decreases, so the result is >= the starting values.

        Returns
        -------
        U [2N, S], J [S] (after), J0 [S] (before).
        """
        S = U.shape[1]
        f = evaluate or self.local.value_grad_map(S)
        if start is None:
            J, G = f(s, U, theta)
            J, G = np.asarray(J).ravel(), np.asarray(G)
        else:  # J [S] and dJ/da [2N, S] at (s, U), already known
            J, G = np.array(start[0], float), np.array(start[1], float)
        J0, U = J.copy(), U.copy()
        box = self.box_a[:, None]
        step = np.full(S, 1e3)
        for _ in range(self.ascent_steps):  # iterations of the ascent (vectorised over scenarios)
            trial = np.clip(U + step * G, -box, box)
            moved = np.any(trial != U, axis=0)
            if not moved.any():
                break  # a KKT point of the box-constrained maximisation in every column
            Jt, Gt = f(s, trial, theta)
            Jt, Gt = np.asarray(Jt).ravel(), np.asarray(Gt)
            better = moved & (Jt > J)
            U[:, better], J[better], G[:, better] = trial[:, better], Jt[better], Gt[:, better]
            step = np.where(better | ~moved, step, 0.1 * step)
        return U, J, J0

    def _solve_scenario(self, theta, s, a, X, d, scenarios, run, run_state):
        """The scenario min-max with the NLPs (``solver`` "nlp", "sqp", "ipopt"): one epigraph
        NLP over the carried scenario set, then the cheap
        re-maximisation that measures the gap (module docstring, "Default formulation")."""
        loc, N = self.local, self.N
        A, XA, epi = [v.copy() for v in scenarios[0]], [v.copy() for v in scenarios[1]], scenarios[2]
        iters, status, ok = 0, "Solve_Succeeded", True
        refinements = self.refinements
        if not A:
            # Cold start: the linearised maximiser at the warm-start point (a box corner), then
            # exchange rounds until the gap closes (once per run: later steps carry the set).
            g = np.asarray(loc.value_grad(s, a, theta)[1]).ravel()
            A, XA, epi = [np.where(g >= 0, 1.0, -1.0) * self.box_a], [X.copy()], None
            refinements = max(refinements, self.game_iterations)
        gap, rounds, S, game = 0.0, 0, len(A), None
        a_best, X_best = a, X
        for rounds in range(1, refinements + 2):
            S = len(A)
            if S == 1:
                # One scenario: the epigraph problem is the defender's best response to it.
                s, X1, d["ls"], d["gs"], _ = run(loc.defence, s, XA[0], np.r_[theta, A[0]], self.bounds_s,
                                                 d["ls"], d["gs"])
                ok, status = run_state()
                if not ok:
                    break
                XA = [X1]
                U, Jv, J0 = self._ascent(theta, s, A[0][:, None])
            else:
                e = self._epigraph_nlp(theta, s, A, XA, epi)
                iters += e["iterations"]
                if e["status"] is not None:
                    ok, status = False, e["status"]
                    break
                s, XA, epi = e["s"], e["XA"], e["duals"]
                U, Jv, J0 = self._ascent(theta, s, np.stack(A, axis=1))
            gamma, w = float(J0.max()), int(np.argmax(Jv))
            gap = float(Jv[w]) - gamma      # >= 0: the ascent never lowers J
            game = {"scenarios": [v.copy() for v in A], "gamma": gamma, "value": float(Jv[w]), "attack": U[:, w].copy()}
            a_best = U[:, w].copy()
            improved = not np.array_equal(a_best, A[w]) or Jv[w] > J0[w]
            X_best = XA[w]
            if improved:
                X_best = np.asarray(loc.rollout(s, a_best, theta))[:, 1:].T.ravel()
                # Exchange step (used now if refining, else carried to the next control step):
                # add the new worst attack, replacing the least active scenario when full.
                if S < self.scenarios:
                    A.append(a_best)
                    XA.append(X_best)
                else:
                    drop = int(np.argmin(J0))
                    A[drop], XA[drop] = a_best, X_best
            if gap <= self.gap_tol:
                break
        info = {"iterations": iters, "status": status, "ok": ok, "gap": gap, "game_rounds": rounds,
                "converged": ok and gap <= self.gap_tol, "scenarios": S, "game": game if ok else None}
        return s, a_best, X_best, d, (A, XA, epi), info

    def _shift_scenarios(self, sc, z: int):
        """Shift one robot's attack scenarios (and epigraph duals) by z steps."""
        N = self.N
        A = [_shift(a.reshape(1, N, 2), z).ravel() for a in sc[0]]
        XA = [_shift(x.reshape(1, N, 4), z).ravel() for x in sc[1]]
        epi = sc[2]
        if epi is not None:
            S, lx, lg = epi
            lx = np.r_[_shift(lx[:2 * N].reshape(1, N, 2), z).ravel(),
                       _shift(lx[2 * N:-1].reshape(S, N, 4), z).ravel(), lx[-1:]]
            lg = np.r_[_shift(lg[:4 * N * S].reshape(S, N, 4), z).ravel(), lg[4 * N * S:]]
            epi = (S, lx, lg)
        return A, XA, epi

    def _epigraph_nlp(self, theta, s, A, XA, epi) -> dict:
        """Solve the multiple-shooting epigraph NLP over the scenarios A (states XA) from s.

        Returns ``iterations`` and ``status`` (None if it succeeded, else the solver's), and on
        success ``s``, ``gamma``, ``XA``, ``J`` (= J(s, a_j)) and ``duals`` (S, lam_x, lam_g)."""
        N, S = self.N, len(A)
        solver = self.local.epigraph(S)
        sol = solver(**self._epigraph_args(theta, s, A, XA, max(float(self.local.cost(s, A[0], theta)), 0.0), epi))
        st = solver.stats()
        out = {"iterations": max(int(st.get("iter_count", 0)), 0), "status": None}
        if not _succeeded(st):
            out["status"] = st["return_status"]
            return out
        z = np.asarray(sol["x"]).ravel()
        gamma = z[-1]
        out.update(s=z[:2 * N], gamma=gamma, XA=list(z[2 * N:-1].reshape(S, 4 * N)),
                   J=np.asarray(sol["g"]).ravel()[4 * N * S:] + gamma,
                   duals=(S, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()))
        return out

    def _epigraph_args(self, theta, s, A, XA, gamma0: float, epi=None) -> dict:
        """Call arguments of the S-scenario epigraph NLP from defence s, scenario attacks A and
        their states XA, epigraph variable gamma0; its duals ``epi`` = (S, lam_x, lam_g) if
        warm-starting them."""
        N, S = self.N, len(A)
        kw = {"x0": np.r_[s, np.concatenate(XA), gamma0], "p": np.r_[theta, np.concatenate(A)],
              "lbx": self._epi_bounds(S)[0], "ubx": self._epi_bounds(S)[1],
              "lbg": np.r_[np.zeros(4 * N * S), np.full(S, -np.inf)], "ubg": 0.0}
        if self.warm_start and epi is not None and epi[0] == S:
            kw["lam_x0"], kw["lam_g0"] = epi[1], epi[2]
        return kw

    def _epi_bounds(self, S: int):
        if S not in self._epi_box:
            N = self.N
            free = np.full(4 * N * S + 1, np.inf)
            self._epi_box[S] = (np.r_[self.bounds_s[0][:2 * N], -free], np.r_[self.bounds_s[1][:2 * N], free])
        return self._epi_box[S]

    # ------------------------------------------------------------------ control
    def act(self, obs: Observation) -> np.ndarray:
        N, m, z = self.N, self.problem.robots, self.Z
        if obs.step == 0 or self.plan_x is None:
            us_prev, ua_prev = np.zeros((m, N, 2)), np.zeros((m, N, 2))
            duals_prev = {k: np.zeros_like(v) for k, v in self.duals.items()}
            pred = np.repeat(obs.x[:, None, :], N + 1, axis=1)                  # [M, N+1, 4]
            scen_prev = [([], [], None) for _ in range(m)]
        else:
            # Warm start and fallback: the previous plan shifted by Z steps.
            us_prev, ua_prev = _shift(self.us, z), _shift(self.ua, z)
            duals_prev = {k: _shift(v, z) for k, v in self.duals.items()}
            pred = _shift(self.plan_x, z)
            pred = pred - pred[:, :1] + obs.x[:, None, :]                    # start at the measurement
            scen_prev = [self._shift_scenarios(sc, z) for sc in self.scen]
        params = self._horizon_parameters(obs.t)                              # [M, N, 2K+3]
        beta = np.asarray(obs.beta, float)
        fallback_pred = pred.copy()

        times = np.zeros(m)
        iters = np.zeros(m, int)
        gaps = np.zeros(m)
        game = np.zeros(m, int)
        failed = np.zeros(m, bool)
        unconverged = np.zeros(m, bool)
        us, ua = us_prev.reshape(m, -1).copy(), ua_prev.reshape(m, -1).copy()
        duals = {k: v.reshape(m, -1).copy() for k, v in duals_prev.items()}
        scen = list(scen_prev)
        n_scen = np.zeros(m, int)
        residual = np.zeros(m)
        for _ in range(self.rounds):
            x_nb = self._neighbour_predictions(obs.coupling, pred)
            theta = self.local.layout.pack(obs.x, x_nb, params, beta, self.P)  # [M, size]
            results = []
            for i in range(m):  # one NLP per robot: the loop is around solver calls only
                start = time.perf_counter()
                results.append(self._solve(theta[i], beta[i], us[i], ua[i], pred[i, 1:].ravel(),
                                           {k: v[i] for k, v in duals.items()}, scen[i]))
                times[i] += time.perf_counter() - start
            new_pred = pred.copy()
            for i, (s, a, X, d, sc, info) in enumerate(results):  # bookkeeping of the round
                iters[i] += info["iterations"]
                game[i] += info["game_rounds"]
                gaps[i] = info["gap"]
                unconverged[i] = not info["converged"]
                n_scen[i] = info["scenarios"]
                residual[i] = info.get("residual", 0.0)
                if not info["ok"]:
                    # Keep the shifted previous plan (inputs, duals and prediction).
                    failed[i] = True
                    self.failures.append({"step": obs.step, "robot": i, "status": info["status"],
                                          "iterations": info["iterations"], "time_ms": 1e3 * times[i]})
                    us[i], ua[i] = us_prev[i].ravel(), ua_prev[i].ravel()
                    for k in duals:
                        duals[k][i] = duals_prev[k][i].ravel()
                    new_pred[i] = fallback_pred[i]
                    scen[i] = scen_prev[i]
                else:
                    scen[i] = sc
                    us[i], ua[i] = s, a
                    for k in duals:
                        duals[k][i] = d[k]
                    new_pred[i, 1:] = X.reshape(N, 4)
            pred = new_pred  # synchronous (Jacobi) update of the exchanged predictions
            self.last_theta = theta
            self.last_games = [r[5].get("game") for r in results]
        self.us, self.ua = us.reshape(m, N, 2), ua.reshape(m, N, 2)
        self.duals = {k: v.reshape(self.duals[k].shape) for k, v in duals.items()}
        self.plan_x = pred
        self.scen = scen
        self.records.append({"time": times, "iterations": iters, "gap": gaps, "game_rounds": game,
                             "failed": failed, "unconverged": unconverged, "scenarios": n_scen,
                             "epigraph_residual": residual})
        return self.us[:, 0, :].copy()

    # ------------------------------------------------------------------ reporting
    def history(self) -> dict[str, np.ndarray]:
        """Per-step, per-robot records [steps, M]: solve time [s], solver iterations (QPs of the
        SQP plus any NLP iterations), saddle gap, game rounds, failed, unconverged, scenarios
        used, epigraph residual (the SQP's predicted decrease at exit, 0 for NLP solves)."""
        if not self.records:
            return {}
        return {k: np.stack([r[k] for r in self.records]) for k in self.records[0]}

    def summary(self) -> dict[str, float]:
        h = self.history()
        if not h:
            return {}
        ms = 1e3 * h["time"].ravel()
        it = h["iterations"].ravel()
        gaps = np.maximum(h["gap"].ravel(), 0.0)
        return {
            "solver_failures": float(h["failed"].sum()),
            "saddle_unconverged": float(h["unconverged"].sum()),
            "saddle_gap_max": float(gaps.max()),
            "saddle_gap_median": float(np.median(gaps)),
            "solve_ms_median": float(np.median(ms)),
            "solve_ms_p90": float(np.percentile(ms, 90)),
            "ipopt_iter_median": float(np.median(it)),
            "ipopt_iter_p90": float(np.percentile(it, 90)),
            "game_rounds_median": float(np.median(h["game_rounds"])),
            "epigraph_residual_max": float(h["epigraph_residual"].max()),
            "qp_fallbacks": float(sum(q.fallbacks for q in self.local.sqp._qp.values()))
            if self.local is not None and self.local.has_sqp else 0.0,
        }

    def manifest(self) -> dict:
        tp = getattr(self, "terminal", None)
        return {"rounds": self.rounds, "game_iterations": self.game_iterations, "gap_tol": self.gap_tol,
                "model": self.model_kind, "warm_start": self.warm_start,
                "ipopt": {k: v for k, v in self.ipopt.items()},
                "method": self.method, "solver": self.solver, "scenarios": self.scenarios,
                "refinements": self.refinements, "ascent_steps": self.ascent_steps,
                "sqp": {k: v for k, v in self.sqp.items()},
                "formulation": (("scenario epigraph by condensed exact-Hessian SQP (DAQP), IPOPT fallback"
                                 if self.solver == "auto" else "scenario epigraph (one NLP per step)")
                                + " + projected-gradient re-maximisation"
                                if self.method == "scenario" else "best responses, then epigraph exchange (IPOPT)")
                               + "; expected dynamics u_s + beta u_a, RK4",
                "kernel": {"requested": self.kernel, "used": getattr(self.local, "kernel_used", None),
                           "note": getattr(self.local, "kernel_note", None)},
                "terminal_penalty_feasible": None if tp is None else bool(tp.feasible),
                "terminal_penalty_note": None if tp is None else tp.note}


_CACHE: dict = {}


def _local_problem(key, model, steps, dt, Q, R_s, R_a, linear, ipopt, solver="sqp", sqp=None,
                   kernel="auto") -> LocalProblem:
    """Build (or reuse) the local problem of one neighbourhood shape."""
    if key not in _CACHE:
        if len(_CACHE) > 16:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = LocalProblem(model, steps, dt, Q, R_s, R_a, linear=linear, ipopt=ipopt, solver=solver, sqp=sqp,
                                   kernel=kernel)
    return _CACHE[key]
