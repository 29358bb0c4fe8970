r"""DRMPC's local problem: one robot's parametric CasADi functions and NLPs (built once per shape).

The cost, prediction and constraints are those of the formulation in :mod:`solvers.drmpc`
(package docstring); here they become CasADi expressions (SX, ``expand``), multiple-shooting
NLPs for IPOPT / ``sqpmethod``, and the per-step functions that :mod:`solvers.drmpc.sqp`
compiles.
"""

from __future__ import annotations


from dataclasses import dataclass

import casadi as ca
import numpy as np

from .sqp import EpigraphSQP, ScenarioModel

#: IPOPT statuses accepted as converged.
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def succeeded(stats: dict) -> bool:
    """Converged by the solver's own test (IPOPT and sqpmethod both report ``success``)."""
    return bool(stats.get("success", stats.get("return_status") in SUCCESS))


def rk4(dyn, x_i, u, nb0, nb1, p, dt):
    r"""One RK4 step of robot i's error state with neighbours interpolated linearly.

    Parameters
    ----------
    dyn : casadi.Function
        ``(x_N [n], u [NU], p) -> dx_i/dt [NX]``.
    x_i : SX [NX]
    u : SX [NU]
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

    ``theta = [x_0 (NX), x_nb (N+1) x NX K, p (N x (2K+3)), beta (1), P (NX^2)]``, each block
    row-major (time first).  NX, NU are the robot model's dimensions (unicycle: 4, 2).
    """

    slots: int
    steps: int
    nx: int = 4
    nu: int = 2

    @property
    def n_params(self) -> int:
        return 2 * self.slots + 3

    @property
    def n_nb(self) -> int:
        return (self.steps + 1) * self.nx * self.slots

    @property
    def n_p(self) -> int:
        return self.steps * self.n_params

    @property
    def size(self) -> int:
        return self.nx + self.n_nb + self.n_p + 1 + self.nx * self.nx

    def pack(self, x0, x_nb, params, beta, P) -> np.ndarray:
        """theta for every robot: x0 [M, NX], x_nb [M, N+1, NX K], params [M, N, 2K+3], beta [M], P [M, NX, NX] -> [M, size]."""
        m = x0.shape[0]
        return np.concatenate([x0, x_nb.reshape(m, -1), params.reshape(m, -1), beta[:, None], P.reshape(m, -1)], axis=1)


class LocalProblem:
    r"""One robot's parametric min-max problem for K neighbour slots (built once).

    Decision vectors are the input sequences flattened row-major, ``u[NU k:NU k + NU]`` = input
    of step k.  Attributes ``cost(u_s, u_a, theta) -> J`` and ``rollout(u_s, u_a, theta) ->
    X [NX, N+1]`` (the expected-input prediction) and ``value_grad(u_s, u_a, theta) -> (J,
    dJ/du_a)`` are CasADi Functions; ``defence`` and ``attack`` are the best-response solvers
    (``p = [theta, other player's inputs]``; the attack solver minimises :math:`-J`), with the
    plugins of ``solver`` (package docstring, "Solvers").
    """

    def __init__(self, model, steps: int, dt: float, Q: np.ndarray, R_s: np.ndarray, R_a: np.ndarray,
                 *, linear: bool = False, ipopt: dict | None = None, solver: str = "sqp", sqp: dict | None = None,
                 kernel: str = "auto"):
        k, nx, nu = model.slots, model.nx, model.nu
        self.layout = lay = Layout(k, steps, nx, nu)
        self.steps, self.dt = steps, dt
        self._theta = theta = ca.SX.sym("theta", lay.size)
        self._us = us = ca.SX.sym("u_s", nu * steps)
        ua = ca.SX.sym("u_a", nu * steps)
        self._x0, self._nb, self._par, self._beta, P = self._unpack(theta)
        self._P = P
        self._dyn = dyn = self._dynamics(model, linear)
        self._Qs, self._Rs, self._Ra = ca.DM(Q), ca.DM(R_s), ca.DM(R_a)
        J_ss, states = self._single_shooting(us, ua)
        self.cost = ca.Function("cost", [us, ua, theta], [J_ss], ["u_s", "u_a", "theta"], ["J"])
        self.rollout = ca.Function("rollout", [us, ua, theta], [ca.horzcat(*states)], ["u_s", "u_a", "theta"], ["X"])
        self._set_plugins(solver, ipopt, sqp)
        self._build_best_responses(us, ua)
        self._epigraph = {}
        # Value and attack gradient of J (single shooting) for the cheap re-maximisation,
        # mapped over scenario columns so that one call serves all scenarios of a robot.
        self.value_grad = ca.Function("value_grad", [us, ua, theta], [J_ss, ca.gradient(J_ss, ua)],
                                      ["u_s", "u_a", "theta"], ["J", "dJ_da"]).expand()
        self._mapped = {}
        self._sqp_parts = (dyn, k, lay.n_params, lay, dt, Q, R_s, R_a, kernel)
        self._sqp = None
        self.kernel_used, self.kernel_note = None, "not built (the SQP is used by solver='auto', method='scenario')"

    def _unpack(self, theta):
        """Symbolic blocks of theta (:class:`Layout`): x0 [NX], neighbours [NX K, N+1] (column k =
        step k; None without neighbours), parameters [2K+3, N], beta, P [NX, NX]."""
        lay, nx, k, steps = self.layout, self.layout.nx, self.layout.slots, self.steps
        off = nx
        nb = ca.reshape(theta[off:off + lay.n_nb], nx * k, steps + 1) if k else None
        off += lay.n_nb
        par = ca.reshape(theta[off:off + lay.n_p], lay.n_params, steps)
        off += lay.n_p
        return theta[0:nx], nb, par, theta[off], ca.reshape(theta[off + 1:off + 1 + nx * nx], nx, nx)

    def _dynamics(self, model, linear: bool):
        """``(x_N, u, p) -> dx_i/dt``: the error model, or its linearisation at the origin."""
        if not linear:
            return model.dynamics
        pw = self.layout.n_params
        xs, us_, ps_ = ca.SX.sym("x_N", model.state_dim), ca.SX.sym("u", model.nu), ca.SX.sym("p", pw)
        A, B = model.linearisation(ps_)
        return ca.Function("linear_dynamics", [xs, us_, ps_], [ca.mtimes(A, xs) + ca.mtimes(B, us_)])

    def _step(self, j: int, x, u_s, u_a):
        """Stage j: its cost :math:`T(\\|x_{N_i}\\|^2_Q + \\|s\\|^2_{R_s} - \\beta\\|a\\|^2_{R_a})`
        and the RK4 prediction of x_{j+1} under the expected input s + beta a."""
        nu, nb = self.layout.nu, self._nb
        usj, uaj = u_s[nu * j:nu * j + nu], u_a[nu * j:nu * j + nu]
        nb0 = nb[:, j] if nb is not None else ca.SX(0, 1)
        nb1 = nb[:, j + 1] if nb is not None else ca.SX(0, 1)
        xn = ca.vertcat(x, nb0)
        beta = self._beta
        ell = self.dt * (ca.bilin(self._Qs, xn, xn) + ca.bilin(self._Rs, usj, usj) - beta * ca.bilin(self._Ra, uaj, uaj))
        return ell, rk4(self._dyn, x, usj + beta * uaj, nb0, nb1, self._par[:, j], self.dt)

    def _single_shooting(self, u_s, u_a):
        """The single-shooting cost J(u_s, u_a, theta) and the prediction [x_0..x_N]."""
        x, J, states = self._x0, 0, [self._x0]
        for j in range(self.steps):  # symbolic unrolling over the horizon
            ell, x = self._step(j, x, u_s, u_a)
            J += ell
            states.append(x)
        return J + ca.bilin(self._P, x, x), states

    def _shooting(self, u_s, u_a, X):
        """Cost and shooting residuals of one attack scenario (multiple shooting: the states
        x_1..x_N are decision variables, so the Hessian of the Lagrangian is block-sparse;
        single shooting gives a dense Hessian of ~5e5 SX instructions at N = 20, ~10x slower
        per IPOPT iteration)."""
        nx = self.layout.nx
        x, J, res = self._x0, 0, []
        for j in range(self.steps):  # symbolic unrolling over the horizon
            ell, x_next = self._step(j, x, u_s, u_a)
            J += ell
            res.append(X[nx * j:nx * j + nx] - x_next)
            x = X[nx * j:nx * j + nx]
        return J + ca.bilin(self._P, x, x), ca.vertcat(*res)

    def _set_plugins(self, solver: str, ipopt: dict | None, sqp: dict | None) -> None:
        """NLP plugins and options: IPOPT's, the best responses' (``solver``), and the robust ones
        of the attacker's problem and the epigraph (``_robust``)."""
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
        # "auto": the attacker's problem (a maximisation: indefinite Hessian) and the epigraph
        # go to IPOPT, whose inertia correction handles non-convexity; sqpmethod with qrqp and
        # the exact Hessian failed or stalled on them (package docstring, "Solvers").
        self._robust = ("ipopt", self._ipopt_opts) if solver == "auto" else (self._plugin, self._opts)

    def _build_best_responses(self, us, ua) -> None:
        """The defence and attack NLPs (multiple shooting, ``p = [theta, other player's inputs]``)."""
        X = ca.SX.sym("X", self.layout.nx * self.steps)
        J, g = self._shooting(us, ua, X)
        theta = self._theta
        self.defence = ca.nlpsol("drmpc_defence", self._plugin,
                                 {"x": ca.vertcat(us, X), "p": ca.vertcat(theta, ua), "f": J, "g": g}, self._opts)
        # "auto": a defence solve that sqpmethod does not converge (rare: ~1 in 500 at beta = 0,
        # an indefinite QP far from the solution) is retried once with IPOPT.
        self.defence_retry = (ca.nlpsol("drmpc_defence_ipopt", "ipopt",
                                        {"x": ca.vertcat(us, X), "p": ca.vertcat(theta, ua), "f": J, "g": g},
                                        self._ipopt_opts) if self._solver == "auto" else None)
        self.attack = ca.nlpsol("drmpc_attack", self._robust[0],
                                {"x": ca.vertcat(ua, X), "p": ca.vertcat(theta, us), "f": -J, "g": g}, self._robust[1])

    @property
    def has_sqp(self) -> bool:
        return self._sqp is not None

    @property
    def sqp(self) -> EpigraphSQP:
        """The epigraph SQP (built on first use: only ``solver="auto"`` with the scenario method
        needs it, and its kernel costs a compile the first time on a machine)."""
        if self._sqp is None:
            dyn, k, pw, lay, dt, Q, R_s, R_a, kernel = self._sqp_parts
            # One RK4 step and its first and second derivatives (solvers/drmpc/sqp.py compiles
            # them to C with its recursions when it can).
            nx, nu = lay.nx, lay.nu
            xs, v1 = ca.SX.sym("x", nx), ca.SX.sym("v", nu)
            nb0s, nb1s, ps = ca.SX.sym("nb0", nx * k), ca.SX.sym("nb1", nx * k), ca.SX.sym("p", pw)
            x_next = rk4(dyn, xs, v1, nb0s, nb1s, ps, dt)
            zv = ca.vertcat(xs, v1)
            jac = [ca.densify(ca.jacobian(x_next, xs)), ca.densify(ca.jacobian(x_next, v1))]
            hess = ca.horzcat(*[ca.vec(ca.densify(ca.hessian(x_next[c], zv)[0]))
                                for c in range(nx)])                                # [(NX + NU)^2, NX]
            step_in = [xs, v1, nb0s, nb1s, ps]
            step_functions = (ca.Function("drmpc_step0", step_in, [x_next]),
                              ca.Function("drmpc_step1", step_in, [x_next, *jac]),
                              ca.Function("drmpc_step2", step_in, [x_next, *jac, hess]))
            model = ScenarioModel(self.rollout, step_functions, lay, dt, Q, R_s, R_a,
                                  kernel="reference" if kernel == "reference" else "auto")
            if kernel == "c" and model.kernel != "c":
                import warnings

                warnings.warn(f"DRMPC kernel = 'c' unavailable: {model.kernel_note}", RuntimeWarning, stacklevel=3)
            self.kernel_used, self.kernel_note = model.kernel, model.kernel_note
            self.scenario_model = model
            self._sqp = EpigraphSQP(model)
        return self._sqp

    def value_grad_map(self, scenarios: int) -> ca.Function:
        """``value_grad`` over ``scenarios`` attack columns: (u_s [NU N], U_a [NU N, S], theta) -> (J [1, S], dJ/da [NU N, S])."""
        if scenarios not in self._mapped:
            self._mapped[scenarios] = self.value_grad.map(scenarios, [True, False, True], [False, False])
        return self._mapped[scenarios]

    def epigraph(self, scenarios: int):
        r"""Defender's epigraph NLP over ``scenarios`` = S attack sequences (built on first use).

        :math:`\min_{u_s \in \mathcal U_s, \gamma} \gamma` s.t. :math:`J_i(u_s, a_j) \le \gamma`,
        j = 1..S.  Variables ``[u_s (NU N), X_1..X_S (NX N each), gamma]``; parameters
        ``[theta, a_1..a_S]``; constraints ``[shooting_1..S (NX N each) = 0, J_j - gamma <= 0]``.
        """
        if scenarios not in self._epigraph:
            n, nx, nu = self.steps, self.layout.nx, self.layout.nu
            a = ca.SX.sym("a", nu * n * scenarios)
            Xs = ca.SX.sym("Xs", nx * n * scenarios)
            gamma = ca.SX.sym("gamma")
            costs, res = [], []
            for j in range(scenarios):  # symbolic construction over scenarios
                J, g = self._shooting(self._us, a[nu * n * j:nu * n * (j + 1)], Xs[nx * n * j:nx * n * (j + 1)])
                costs.append(J - gamma)
                res.append(g)
            nlp = {"x": ca.vertcat(self._us, Xs, gamma), "p": ca.vertcat(self._theta, a), "f": gamma,
                   "g": ca.vertcat(*res, *costs)}
            plugin, opts = self._robust
            self._epigraph[scenarios] = ca.nlpsol(f"drmpc_epigraph_{scenarios}", plugin, nlp, opts)
        return self._epigraph[scenarios]


#: Local problems by shape and settings (thread id included: their buffers belong to one thread).
CACHE: dict = {}


def local_problem(key, model, steps, dt, Q, R_s, R_a, linear, ipopt, solver="sqp", sqp=None,
                  kernel="auto") -> LocalProblem:
    """Build (or reuse) the local problem of one neighbourhood shape."""
    if key not in CACHE:
        if len(CACHE) > 16:
            CACHE.pop(next(iter(CACHE)))
        CACHE[key] = LocalProblem(model, steps, dt, Q, R_s, R_a, linear=linear, ipopt=ipopt, solver=solver, sqp=sqp,
                                   kernel=kernel)
    return CACHE[key]
