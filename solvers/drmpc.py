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

Min-max formulation: best responses, then an epigraph exchange
--------------------------------------------------------------
Three kinds of box-constrained NLP per shape share the cost expression (multiple shooting,
SX with ``expand``, exact Hessian, IPOPT): the attacker's best response
:math:`\mathrm{BR}_a(u_s) = \arg\max_{u_a \in \mathcal U_a} J_i(u_s, u_a)`, the defender's
:math:`\mathrm{BR}_s(u_a) = \arg\min_{u_s \in \mathcal U_s} J_i(u_s, u_a)`, and the defender's
epigraph problem over S attack scenarios
:math:`\min_{u_s \in \mathcal U_s, \gamma} \gamma` s.t. :math:`J_i(u_s, a_j) \le \gamma`,
:math:`j = 1..S` (S <= ``scenarios``).  Each control step, warm-started from the shifted
previous solution :math:`(s, a)`:

1. *Gauss-Seidel best responses* (at most ``best_responses`` rounds): :math:`a = \mathrm{BR}_a(s)`,
   :math:`s^+ = \mathrm{BR}_s(a)`, :math:`\gamma = J_i(s, a) - J_i(s^+, a)`; stop with
   :math:`(s, a)` if :math:`\gamma \le` ``gap_tol``, else :math:`s \leftarrow s^+`.  Where the
   local game has a saddle point this finds it, and :math:`\gamma` is its measured gap:
   re-maximising over :math:`u_a` given s gains nothing (a is the maximiser, to IPOPT's
   tolerance) and re-minimising over :math:`u_s` given a gains exactly :math:`\gamma`.
2. Otherwise (no saddle point, e.g. a non-concave inner problem whose maximiser jumps between
   box corners, so best responses cycle) the *true min-max* by an exchange method: solve the
   epigraph problem over the scenarios collected so far (:math:`s, \gamma`), re-maximise
   :math:`a = \mathrm{BR}_a(s)` from the worst scenario, and stop if the min-max gap
   :math:`\max_{u_a} J_i(s, u_a) - \gamma \le` ``gap_tol``; else add a (replacing the least
   active scenario when S = ``scenarios``), at most ``game_iterations`` times.  Here
   :math:`\gamma \le \min_{u_s}\max_{u_a} J_i` (a relaxation over finitely many attacks)
   and :math:`\max_{u_a} J_i(s, u_a)` is the cost the returned defence actually guarantees,
   so the recorded gap bounds its suboptimality.

All extrema are local (warm-started IPOPT).  The gap of every solve is recorded
(``saddle_gap_max``, ``saddle_gap_median``); a solve that ends above ``gap_tol`` is counted
in ``saddle_unconverged`` and its last iterate is used.  Scenarios (and the epigraph's duals)
are carried over to the next step, shifted.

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
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from workbench.controller import Controller, Observation
from workbench.errors import ConfigError
from workbench.terminal_penalty import terminal_penalty

#: IPOPT statuses accepted as converged.
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

MODELS = ("nonlinear", "linear")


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
    X [4, N+1]`` (the expected-input prediction) are CasADi Functions; ``defence`` and
    ``attack`` are the IPOPT best-response solvers (``p = [theta, other player's inputs]``;
    the attack solver minimises :math:`-J`).
    """

    def __init__(self, model, steps: int, dt: float, Q: np.ndarray, R_s: np.ndarray, R_a: np.ndarray,
                 *, linear: bool = False, ipopt: dict | None = None):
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

        self._opts = {"expand": True, "print_time": False, "error_on_fail": False,
                      "ipopt": {"print_level": 0, "sb": "yes", **(ipopt or {})}}
        X = ca.SX.sym("X", 4 * steps)
        J, g = shooting(us, ua, X)
        self.defence = ca.nlpsol("drmpc_defence", "ipopt",
                                 {"x": ca.vertcat(us, X), "p": ca.vertcat(theta, ua), "f": J, "g": g}, self._opts)
        self.attack = ca.nlpsol("drmpc_attack", "ipopt",
                                {"x": ca.vertcat(ua, X), "p": ca.vertcat(theta, us), "f": -J, "g": g}, self._opts)
        self._shooting, self._theta, self._us = shooting, theta, us
        self._epigraph = {}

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
            self._epigraph[scenarios] = ca.nlpsol(f"drmpc_epigraph_{scenarios}", "ipopt", nlp, self._opts)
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
    rounds : int
        Synchronous Jacobi rounds of neighbour exchange per control step (default 1).
    game_iterations : int
        Maximum epigraph-exchange rounds of the local min-max per solve (phase 2).
    best_responses : int
        Maximum Gauss-Seidel best-response rounds before the exchange method (phase 1).
    scenarios : int
        Maximum number S of attack scenarios in the epigraph problem.
    gap_tol : float
        Saddle-point / min-max gap (cost units) at which a local solve stops.
    max_iter : int
        IPOPT iteration limit per NLP solve.
    tol : float
        IPOPT ``tol``.
    ipopt_options : dict, optional
        Further IPOPT options (override the defaults, including warm-start settings).
    model : {"nonlinear", "linear"}
        Prediction model: the CasADi error model, or its linearisation at the origin
        (``A_{N_i}(p_k) x_{N_i} + B_i u``; for tests against LQR).
    warm_start : bool
        Warm-start primal and dual values from the shifted previous solution.
    """

    name = "drmpc"

    def __init__(self, *, rounds: int = 1, game_iterations: int = 20, gap_tol: float = 1e-6,
                 max_iter: int = 100, tol: float = 1e-8, ipopt_options: dict | None = None,
                 model: str = "nonlinear", warm_start: bool = True, scenarios: int = 4,
                 best_responses: int = 3):
        super().__init__()
        for key, value, low in (("rounds", rounds, 1), ("game_iterations", game_iterations, 1), ("max_iter", max_iter, 1),
                                ("scenarios", scenarios, 1), ("best_responses", best_responses, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ConfigError(f"controller.drmpc.{key}", f"must be an integer >= {low}; got {value!r}")
        for key, value in (("gap_tol", gap_tol), ("tol", tol)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"controller.drmpc.{key}", f"must be a finite number > 0; got {value!r}")
        if model not in MODELS:
            raise ConfigError("controller.drmpc.model", f"must be one of {', '.join(MODELS)}; got {model!r}")
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise ConfigError("controller.drmpc.ipopt_options", f"must be a table of IPOPT options; got {type(ipopt_options).__name__}")
        if not isinstance(warm_start, bool):
            raise ConfigError("controller.drmpc.warm_start", f"must be true or false; got {warm_start!r}")
        self.rounds, self.game_iterations, self.gap_tol = int(rounds), int(game_iterations), float(gap_tol)
        self.model_kind, self.warm_start, self.scenarios = model, warm_start, int(scenarios)
        self.best_responses = int(best_responses)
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
        key = (p.slots, p.convention, self.N, self.T, self.model_kind, p.costs.Q_block.tobytes(),
               p.costs.R_s.tobytes(), p.costs.R_a.tobytes(), tuple(sorted((k, repr(v)) for k, v in self.ipopt.items())))
        self.local = _local_problem(key, p.model, self.N, self.T, p.Q, p.costs.R_s, p.costs.R_a,
                                    self.model_kind == "linear", self.ipopt)
        m, N = p.robots, self.N
        tp = terminal_penalty(p)
        self.terminal = tp
        self.P = np.asarray(tp.P, float)                                  # [M, 4, 4]
        box_s, box_a = p.limits.defence_box, p.limits.attack_box
        free = np.full(4 * N, np.inf)
        self.bounds_s = (np.r_[-np.tile(box_s, N), -free], np.r_[np.tile(box_s, N), free])
        self.bounds_a = (np.r_[-np.tile(box_a, N), -free], np.r_[np.tile(box_a, N), free])
        self.attack_box_zero = not np.any(box_a > 0)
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
        if np.any(p.beta > 0) and not self.attack_box_zero:
            for S in range(1, self.scenarios + 1):  # build now, so that solve times exclude set-up
                self.local.epigraph(S)
        self.records = []                                                 # per step: dicts of [M] arrays
        self.failures = []
        self.last_theta = None

    # ------------------------------------------------------------------ helpers
    def _horizon_parameters(self, t0: float) -> np.ndarray:
        """Model parameters along the horizon [M, N, 2K+3]."""
        rows = [self.problem.model_parameters(t0 + j * self.T) for j in range(self.N)]  # loop over horizon steps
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
        zeros_x = np.zeros(4 * N)
        iters, status, ok = 0, "Solve_Succeeded", True
        attack_on = beta_i > 0 and not self.attack_box_zero
        d = dict(duals)

        def run(solver, u0, X0, p, bounds, lam_u, lam_g):
            nonlocal iters, status, ok
            kw = {"x0": np.r_[u0, X0], "p": p, "lbx": bounds[0], "ubx": bounds[1], "lbg": 0.0, "ubg": 0.0}
            if self.warm_start:
                kw["lam_x0"] = np.r_[lam_u, zeros_x]
                kw["lam_g0"] = lam_g
            sol = solver(**kw)
            st = solver.stats()
            iters += int(st.get("iter_count", 0))
            if st["return_status"] not in SUCCESS:
                ok, status = False, st["return_status"]
            z = np.asarray(sol["x"]).ravel()
            return (z[:2 * N], z[2 * N:], np.asarray(sol["lam_x"]).ravel()[:2 * N], np.asarray(sol["lam_g"]).ravel(),
                    float(sol["f"]))

        gap, rounds, S = 0.0, 0, 0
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
                solver = loc.epigraph(S)
                kw = {"x0": np.r_[s, np.concatenate(XA), max(float(loc.cost(s, A[0], theta)), 0.0)],
                      "p": np.r_[theta, np.concatenate(A)], "lbx": self._epi_bounds(S)[0], "ubx": self._epi_bounds(S)[1],
                      "lbg": np.r_[np.zeros(4 * N * S), np.full(S, -np.inf)], "ubg": 0.0}
                if self.warm_start and epi is not None and epi[0] == S:
                    kw["lam_x0"], kw["lam_g0"] = epi[1], epi[2]
                sol = solver(**kw)
                st = solver.stats()
                iters += int(st.get("iter_count", 0))
                if st["return_status"] not in SUCCESS:
                    ok, status = False, st["return_status"]
                    break
                z = np.asarray(sol["x"]).ravel()
                s, gamma = z[:2 * N], z[-1]
                XA = list(z[2 * N:-1].reshape(S, 4 * N))
                Js = np.asarray(sol["g"]).ravel()[4 * N * S:] + gamma                     # J(s, a_j)
                epi = (S, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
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
        self.us, self.ua = us.reshape(m, N, 2), ua.reshape(m, N, 2)
        self.duals = {k: v.reshape(self.duals[k].shape) for k, v in duals.items()}
        self.plan_x = pred
        self.scen = scen
        self.records.append({"time": times, "iterations": iters, "gap": gaps, "game_rounds": game,
                             "failed": failed, "unconverged": unconverged, "scenarios": n_scen})
        return self.us[:, 0, :].copy()

    # ------------------------------------------------------------------ reporting
    def history(self) -> dict[str, np.ndarray]:
        """Per-step, per-robot records [steps, M]: solve time [s], IPOPT iterations, saddle gap,
        best-response rounds, failed, unconverged."""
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
        }

    def manifest(self) -> dict:
        tp = getattr(self, "terminal", None)
        return {"rounds": self.rounds, "game_iterations": self.game_iterations, "gap_tol": self.gap_tol,
                "model": self.model_kind, "warm_start": self.warm_start,
                "ipopt": {k: v for k, v in self.ipopt.items()},
                "formulation": "Gauss-Seidel best responses (IPOPT), expected dynamics u_s + beta u_a, RK4 single shooting",
                "terminal_penalty_feasible": None if tp is None else bool(tp.feasible),
                "terminal_penalty_note": None if tp is None else tp.note}


_CACHE: dict = {}


def _local_problem(key, model, steps, dt, Q, R_s, R_a, linear, ipopt) -> LocalProblem:
    """Build (or reuse) the local problem of one neighbourhood shape."""
    if key not in _CACHE:
        if len(_CACHE) > 16:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = LocalProblem(model, steps, dt, Q, R_s, R_a, linear=linear, ipopt=ipopt)
    return _CACHE[key]
