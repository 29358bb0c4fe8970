r"""The DRMPC controller: settings, the distributed scheme, warm starts, records.

Distributed scheme
------------------
Robots exchange predicted trajectories :math:`\hat x_{i,0..N}` (the expected-input rollouts of
their plans against the best attack found) with their neighbours.  Synchronous Jacobi: in each
of ``rounds`` rounds per control step, every robot solves its local min-max
(:class:`solvers.drmpc.game.LocalGame`) with its neighbours' latest predictions, then all
predictions are updated at once.  Between control steps a neighbour's plan is shifted by
:math:`Z = t_c / T` steps (its tail held) and translated so that it starts at the neighbour's
measured state.  There is no centralised NLP: one local solve per robot (the Python loop over
robots is only around the solver calls).

Warm start and failures
-----------------------
Inputs, NLP multipliers, the carried attack scenarios and their SQP multipliers are
warm-started from the previous step's solution shifted by Z steps.  A solve whose solver does
not succeed is recorded (step, robot, status, iterations, time; :attr:`DRMPCController.failures`),
the robot applies its shifted previous plan, and the run continues; ``summary()["solver_failures"]``
counts such (robot, step) pairs.  A failed attacked solve also counts as unconverged.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from workbench import validation as V
from workbench.controller import Controller, Observation
from workbench.errors import ConfigError, ConfigTypeError
from workbench.settings import KERNELS as SETTINGS_KERNELS, boolean, build, kernel_choice, kernel_manifest, keyword_signature
from workbench.terminal_penalty import terminal_penalty

from .game import LocalGame, Scenarios, WarmStart, shift
from .local import local_problem
from .options import check_ipopt_options, check_sqp_options

MODELS = ("nonlinear", "linear")
METHODS = ("scenario", "exchange")
SOLVERS = ("auto", "nlp", "sqp", "ipopt")
KERNELS = SETTINGS_KERNELS


#: Upper bounds of the integer settings.  Each of these multiplies the work of every control
#: step of every robot: ``scenarios`` copies of the N-step prediction in the epigraph NLP
#: (its variables and memory grow linearly: 10^8 scenarios end in ``std::bad_alloc`` after
#: 30 s), ``rounds`` / ``refinements`` full local solves per step, ``game_iterations``,
#: ``best_responses``, ``ascent_starts`` and ``ascent_steps`` solves of the inner game.  1000
#: is 40 to 1000 times the defaults and already minutes per control step; more is a typo.
#: ``max_iter`` is per solve: IPOPT's own default is 3000, and a solve that has not converged
#: in 10^4 iterations (QPs of the SQP) does not converge.
MAX_LOOP = 1000
MAX_SOLVER_ITER = 10_000


@dataclass(frozen=True)
class DRMPCSettings:
    """The settings of one DRMPC controller, each default once (fields documented in
    :class:`DRMPCController`; its keyword options are these fields)."""

    method: str = "scenario"
    solver: str = "auto"
    kernel: str = "auto"
    rounds: int = 1
    scenarios: int | None = None
    refinements: int = 8
    game_iterations: int = 20
    best_responses: int = 3
    ascent_starts: int = 8
    ascent_steps: int = 12
    gap_tol: float = 1e-6
    gap_rtol: float = 1e-2
    epigraph_fraction: float = 0.0
    max_iter: int = 100
    tol: float = 1e-8
    ipopt_options: dict | None = None
    sqp_options: dict | None = None
    model: str = "nonlinear"
    warm_start: bool = True

    def __post_init__(self):
        V.choice("method", self.method, METHODS)
        V.choice("solver", self.solver, SOLVERS)
        V.choice("model", self.model, MODELS)
        object.__setattr__(self, "kernel", kernel_choice(self.kernel))
        if self.scenarios is None:   # the method's default (class docstring)
            object.__setattr__(self, "scenarios", 6 if self.method == "scenario" else 4)
        for key, low, high in (("rounds", 1, MAX_LOOP), ("scenarios", 1, MAX_LOOP), ("refinements", 0, MAX_LOOP),
                               ("game_iterations", 1, MAX_LOOP), ("best_responses", 0, MAX_LOOP),
                               ("ascent_starts", 0, MAX_LOOP), ("ascent_steps", 0, MAX_LOOP),
                               ("max_iter", 1, MAX_SOLVER_ITER)):
            object.__setattr__(self, key, V.integer(key, getattr(self, key), low=low, high=high))
        object.__setattr__(self, "gap_tol", V.real("gap_tol", self.gap_tol, low=0.0, low_open=True))
        object.__setattr__(self, "gap_rtol", V.real("gap_rtol", self.gap_rtol, low=0.0))
        object.__setattr__(self, "epigraph_fraction", V.real("epigraph_fraction", self.epigraph_fraction, low=0.0,
                                                             high=0.5))
        object.__setattr__(self, "tol", V.real("tol", self.tol, low=0.0, low_open=True))
        boolean("warm_start", self.warm_start)
        for key, what, check in (("ipopt_options", "IPOPT", check_ipopt_options),
                                 ("sqp_options", "sqpmethod", check_sqp_options)):
            value = getattr(self, key)
            if value is not None and not isinstance(value, dict):
                raise ConfigTypeError(key, f"must be a table of {what} options; got {type(value).__name__}")
            if value is not None:   # against the solver's own option list, with a test solve (.options)
                object.__setattr__(self, key, check(key, value))


class DRMPCController(Controller):
    r"""Distributed min-max MPC (package docstring :mod:`solvers.drmpc` for the formulation).

    The defaults are the settings every study uses; they were chosen so that at the paper's
    weights at least 95 % of attacked solves converge (the multi-start ascent finds no attack
    beating the defence's guaranteed value by more than the tolerance) at beta 0.5 and 1 on
    2-6 robots under the linear and the learned attack.  Their cost per step is measured by
    ``workbench bench`` (docs/measurements.md, DRMPC).

    Parameters
    ----------
    method : {"scenario", "exchange"}
        Local min-max: exchange rounds over a scenario set carried from step to step
        (default), or best responses first and exchange rounds from scratch every step (for
        accuracy studies, IPOPT only, ~40x slower).
    solver : {"auto", "nlp", "sqp", "ipopt"}
        "auto": the condensed exact-Hessian SQP for the scenario method (IPOPT as its
        fallback); "nlp": IPOPT epigraph and sqpmethod defence; "sqp" / "ipopt": one NLP
        plugin for all (package docstring, "Solvers").
    kernel : {"auto", "c", "reference"}
        Evaluation of the SQP's scenario derivatives and of the ascent: compiled C
        (CasADi-generated step derivatives and the horizon recursions, built once per
        neighbourhood shape and cached on disk, :mod:`workbench.native`) when a C compiler
        works ("auto"; "c" warns if it does not), or CasADi's virtual machine with numpy
        recursions ("reference", ~10x slower; ``casadi`` is accepted for it).
    rounds : int
        Synchronous Jacobi rounds of neighbour exchange per control step.
    scenarios : int, optional
        Most attack scenarios S carried and hedged by the epigraph problem (default 6 for
        ``"scenario"``, 4 for ``"exchange"``).  At the paper's weights 3-5 scenarios are
        active at the local min-max; with fewer than one more than that, the exchange step
        has to drop an active one and the rounds cycle.
    refinements : int
        Scenario method: extra exchange rounds per step while the gap exceeds its tolerance
        (the first round is the epigraph over the carried set).
    game_iterations : int
        Exchange method: most exchange rounds per solve.  Scenario method: most rounds at the
        first attacked step of a run (empty scenario set).
    best_responses : int
        Exchange method: most Gauss-Seidel best-response rounds before the exchange rounds.
    ascent_starts : int
        K: random corners of the attack box, drawn from the generator given to
        :meth:`reset`, from which the ascent starts besides the S scenarios.  0 leaves only
        the scenarios: a local check whose gap can be tiny while a better attack exists.
    ascent_steps : int
        Most batched evaluations per ascent (each of the starts still moving).
    gap_tol, gap_rtol : float
        A solve is converged when the ascent gap :math:`V - \gamma` is at most
        ``gap_tol + gap_rtol * max(gamma, 0)``.  Why relative: :math:`\gamma \le` the local
        min-max value :math:`J^\star` (a relaxation), so a gap within ``gap_rtol`` of
        :math:`\gamma` means the defence concedes to any attack the ascent finds at most
        ``(1 + gap_rtol)`` times :math:`J^\star`; the costs range over orders of magnitude
        with the state (1e-1 near the formation, 1e3 in a transient), so one absolute
        tolerance is either meaningless in transients or unreachable near the formation.
        ``gap_tol`` (cost units) covers :math:`\gamma \approx 0`.
    epigraph_fraction : float
        Scenario method with the SQP: in a game the epigraph SQP stops once its predicted
        decrease is below this fraction of the gap tolerance (or below ``tol``), and that
        decrease is charged to the gap (the solve's tolerance is reduced by it), so the
        convergence test holds for the exact epigraph value.  0 solves every epigraph to ``tol``.
    max_iter : int
        Iteration limit per solve: QPs of the epigraph SQP, iterations of IPOPT and sqpmethod.
    tol : float
        Epigraph SQP: stop when the QP predicts a decrease below ``tol`` times max(1, |cost|);
        IPOPT ``tol``; sqpmethod ``tol_pr`` and ``tol_du``.
    ipopt_options, sqp_options : dict, optional
        Further IPOPT options / CasADi sqpmethod options (override the defaults, warm-start
        settings included).  Checked when the settings are built against IPOPT's and CasADi's
        own option lists, with one test solve of a one-variable NLP (:mod:`solvers.drmpc.options`):
        a bad name, type or range is a ConfigError naming ``ipopt_options.<name>``.
    model : {"nonlinear", "linear"}
        Prediction model: the CasADi error model, or its linearisation at the origin
        (``A_{N_i}(p_k) x_{N_i} + B_i u``; for tests against LQR and closed-form games).
    warm_start : bool
        Warm-start primal values, NLP duals and SQP multipliers from the shifted previous solution.
    """

    name = "drmpc"

    def __init__(self, **options):
        super().__init__()
        self.settings = cfg = build(DRMPCSettings, options, "controller.drmpc.")
        max_iter, tol, warm_start = cfg.max_iter, cfg.tol, cfg.warm_start
        ipopt_options, sqp_options = cfg.ipopt_options, cfg.sqp_options
        self.sqp = {"max_iter": int(max_iter), "tol_pr": float(tol), "tol_du": float(tol), **(sqp_options or {})}
        ipopt = {"max_iter": int(max_iter), "tol": float(tol)}
        if warm_start:
            ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                          "warm_start_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
                          "mu_init": 1e-4})
        ipopt.update(ipopt_options or {})
        self.ipopt = ipopt
        self.local = None
        self.game = None

    __init__.__signature__ = keyword_signature(DRMPCSettings)

    # ------------------------------------------------------------------ set-up
    def reset(self, problem, rng):
        """Build (or reuse) the local problem of the neighbourhood shape and start a run;
        the ascent's random starts come from ``rng``."""
        cfg = self.settings
        p = self.problem = problem
        t = p.timing
        self.N, self.T, self.Z = t.horizon_steps, t.step, t.control_steps
        # Per thread: the local problem's evaluation buffers are reused by every solve.
        key = (threading.get_ident(), p.slots, p.convention, self.N, self.T, cfg.model, p.costs.Q_block.tobytes(),
               p.costs.R_s.tobytes(), p.costs.R_a.tobytes(), cfg.solver, cfg.kernel,
               repr(sorted((k, repr(v)) for k, v in self.ipopt.items())), repr(sorted((k, repr(v)) for k, v in self.sqp.items())))
        # "auto" and "nlp" build the same NLPs ("auto" solves the scenario epigraph by the SQP).
        nlp_solver = "auto" if cfg.solver == "nlp" else cfg.solver
        self.local = local_problem(key, p.model, self.N, self.T, p.Q, p.costs.R_s, p.costs.R_a,
                                   cfg.model == "linear", self.ipopt, nlp_solver, self.sqp, cfg.kernel)
        m, N = p.robots, self.N
        tp = terminal_penalty(p)
        self.terminal = tp
        self.P = np.asarray(tp.P, float)                                  # [M, NX, NX]
        nx, nu = p.robot.NX, p.robot.NU
        box_s, box_a = p.limits.defence_box, p.limits.attack_box
        free = np.full(nx * N, np.inf)
        self.bounds_s = (np.r_[-np.tile(box_s, N), -free], np.r_[np.tile(box_s, N), free])
        self.bounds_a = (np.r_[-np.tile(box_a, N), -free], np.r_[np.tile(box_a, N), free])
        self.attack_box_zero = not np.any(box_a > 0)
        self.box_a = np.tile(box_a, N)
        self.rng = rng
        self.game = LocalGame(self.local, cfg, self.bounds_s, self.bounds_a, rng)
        # The QP solvers live on the cached local problem, shared by every run of this shape in
        # the thread: count this run's fallbacks from here, not the process's.
        self._fallbacks_at_reset = self._qp_fallbacks()
        self.us = np.zeros((m, N, nu))
        self.ua = np.zeros((m, N, nu))
        # NLP warm start: bound multipliers of the inputs [M, N, NU] and multipliers of the
        # shooting constraints [M, N, NX], of the defence (s) and attack (a) solvers.
        self.duals = {"ls": np.zeros((m, N, nu)), "gs": np.zeros((m, N, nx)),
                      "la": np.zeros((m, N, nu)), "ga": np.zeros((m, N, nx))}
        self.plan_x = None                                                # [M, N+1, NX] predictions
        self.scen = [Scenarios() for _ in range(m)]
        attacked = np.any(p.beta > 0) and not self.attack_box_zero
        # Build now what the run will use, so that solve times exclude set-up (kernel compile,
        # DAQP instances, NLPs).
        if self.game.use_sqp:
            for S in range(1, cfg.scenarios + 1):
                self.local.sqp.qp(S)
        elif attacked:
            for S in range(2, cfg.scenarios + 1):
                self.local.epigraph(S)
        self._param_cache: dict = {}
        self.records = []                                                 # per step: dicts of [M] arrays
        self.failures = []
        self.last_theta = None
        #: Per robot, the last step's :class:`~solvers.drmpc.game.GameRecord` (None if unattacked).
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
        """x_nb [M, N+1, NX K] from every robot's prediction plans [M, N+1, NX]."""
        nb = plans[coupling.neighbours] * coupling.mask[:, :, None, None]     # [M, K, N+1, NX]
        return nb.transpose(0, 2, 1, 3).reshape(plans.shape[0], self.N + 1, -1)

    # ------------------------------------------------------------------ control
    def act(self, obs: Observation) -> np.ndarray:
        N, m, z = self.N, self.problem.robots, self.Z
        if obs.step == 0 or self.plan_x is None:
            us_prev, ua_prev = np.zeros_like(self.us), np.zeros_like(self.ua)
            duals_prev = {k: np.zeros_like(v) for k, v in self.duals.items()}
            pred = np.repeat(obs.x[:, None, :], N + 1, axis=1)                  # [M, N+1, NX]
            scen_prev = [Scenarios() for _ in range(m)]
        else:
            # Warm start and fallback: the previous plan shifted by Z steps.
            us_prev, ua_prev = shift(self.us, z), shift(self.ua, z)
            duals_prev = {k: shift(v, z) for k, v in self.duals.items()}
            pred = shift(self.plan_x, z)
            pred = pred - pred[:, :1] + obs.x[:, None, :]                    # start at the measurement
            scen_prev = [sc.shifted(z, N, *self.us.shape[2:], obs.x.shape[1]) for sc in self.scen]
        params = self._horizon_parameters(obs.t)                              # [M, N, 2K+3]
        beta = np.asarray(obs.beta, float)
        attacked = (beta > 0) & (not self.attack_box_zero)                    # [M]

        times = np.zeros(m)
        rec = {"iterations": np.zeros(m, int), "game_rounds": np.zeros(m, int), "gap": np.full(m, np.nan),
               "gamma": np.full(m, np.nan), "gap_tolerance": np.full(m, np.nan), "failed": np.zeros(m, bool),
               "unconverged": np.zeros(m, bool), "scenarios": np.zeros(m, int), "epigraph_residual": np.zeros(m)}
        us, ua = us_prev.reshape(m, -1).copy(), ua_prev.reshape(m, -1).copy()
        duals = {k: v.reshape(m, -1).copy() for k, v in duals_prev.items()}
        scen = list(scen_prev)
        prev = (us_prev, ua_prev, duals_prev, pred.copy(), scen_prev)   # the fallback plan
        for _ in range(self.settings.rounds):
            x_nb = self._neighbour_predictions(obs.coupling, pred)
            theta = self.local.layout.pack(obs.x, x_nb, params, beta, self.P)  # [M, size]
            results = []
            for i in range(m):  # one local solve per robot: the loop is around solver calls only
                warm = WarmStart(us[i], ua[i], pred[i, 1:].ravel(), {k: v[i] for k, v in duals.items()}, scen[i])
                start = time.perf_counter()
                results.append(self.game.solve(theta[i], bool(attacked[i]), warm))
                times[i] += time.perf_counter() - start
            # Synchronous (Jacobi) update of the exchanged predictions.
            pred = self._take(obs.step, results, times, rec, us, ua, duals, scen, pred, prev)
            self.last_theta = theta
            self.last_games = [r.game for r in results]
        self.us, self.ua = us.reshape(self.us.shape), ua.reshape(self.ua.shape)
        self.duals = {k: v.reshape(self.duals[k].shape) for k, v in duals.items()}
        self.plan_x = pred
        self.scen = scen
        self.records.append({"time": times, "attacked": attacked.copy(), **rec})
        return self.us[:, 0, :].copy()

    def _take(self, step, results, times, rec, us, ua, duals, scen, pred, prev) -> np.ndarray:
        """Record one Jacobi round's solves in ``rec`` and take their plans into us, ua, duals,
        scen (in place); a failed solve keeps the shifted previous plan ``prev`` (inputs, duals,
        prediction and scenarios).  Returns the new predictions [M, N+1, NX]."""
        us_prev, ua_prev, duals_prev, fallback_pred, scen_prev = prev
        N = self.N
        new_pred = pred.copy()
        for i, r in enumerate(results):  # bookkeeping of the round
            rec["iterations"][i] += r.iterations
            rec["game_rounds"][i] += r.rounds
            rec["scenarios"][i] = r.n_scenarios
            rec["epigraph_residual"][i] = r.residual
            rec["unconverged"][i] = not r.converged
            if r.game is not None:
                rec["gap"][i], rec["gamma"][i], rec["gap_tolerance"][i] = r.game.gap, r.game.gamma, r.game.tolerance
            else:
                rec["gap"][i] = rec["gamma"][i] = rec["gap_tolerance"][i] = np.nan
            if not r.ok:
                rec["failed"][i] = True
                self.failures.append({"step": step, "robot": i, "status": r.status,
                                      "iterations": r.iterations, "time_ms": 1e3 * times[i]})
                us[i], ua[i] = us_prev[i].ravel(), ua_prev[i].ravel()
                for k in duals:
                    duals[k][i] = duals_prev[k][i].ravel()
                new_pred[i] = fallback_pred[i]
                scen[i] = scen_prev[i]
            else:
                scen[i] = r.scenarios
                us[i], ua[i] = r.s, r.a
                for k in duals:
                    duals[k][i] = r.duals[k]
                new_pred[i, 1:] = r.X.reshape(N, -1)
        return new_pred

    # ------------------------------------------------------------------ reporting
    def history(self) -> dict[str, np.ndarray]:
        """Per-step, per-robot records [steps, M], one entry per local solve.

        ``time`` [s]; ``iterations`` (QPs of the SQP plus NLP iterations); ``attacked``
        (beta_i > 0 and a nonzero attack box); ``gap`` (ascent gap :math:`V - \\gamma`, a lower
        bound on the distance of the defence from a saddle / min-max; NaN without a game:
        unattacked or failed), ``gamma`` (the defence's guaranteed value over its scenarios),
        ``gap_tolerance``; ``unconverged`` (attacked: failed, or gap above its tolerance;
        unattacked: failed); ``failed``; ``game_rounds``; ``scenarios`` (in the last epigraph);
        ``epigraph_residual`` (the SQP's predicted decrease at exit, 0 for NLP solves).
        """
        if not self.records:
            return {}
        return {k: np.stack([r[k] for r in self.records]) for k in self.records[0]}

    def summary(self) -> dict[str, float]:
        """Per-run statistics.

        ``attacked_solves`` counts the attacked local solves; ``unconverged_fraction`` (0 to 1)
        is the fraction of them that are unconverged; ``ascent_gap_median`` / ``_max`` and
        ``ascent_gap_rel_median`` / ``_max`` (gap over :math:`\\gamma`) summarise their ascent
        gaps.  Each is NaN (undefined, an empty cell in runs.csv) when there was nothing to
        measure: no attacked solve, or no finite gap.  The gap is found
        by a local (multi-start) ascent, so it is a lower bound on the true gap.
        """
        h = self.history()
        if not h:
            return {}
        ms = 1e3 * h["time"].ravel()
        it = h["iterations"].ravel()
        attacked = h["attacked"].ravel()
        gaps = h["gap"].ravel()[attacked]
        gammas = h["gamma"].ravel()[attacked]
        finite = np.isfinite(gaps)
        rel = gaps[finite] / np.maximum(gammas[finite], 1e-12)
        n_att = int(attacked.sum())
        return {
            "solver_failures": float(h["failed"].sum()),
            "attacked_solves": float(n_att),
            "unconverged_fraction": float(h["unconverged"].ravel()[attacked].mean()) if n_att else math.nan,
            "ascent_gap_median": float(np.median(gaps[finite])) if finite.any() else math.nan,
            "ascent_gap_max": float(gaps[finite].max()) if finite.any() else math.nan,
            "ascent_gap_rel_median": float(np.median(rel)) if finite.any() else math.nan,
            "ascent_gap_rel_max": float(rel.max()) if finite.any() else math.nan,
            "solve_ms_median": float(np.median(ms)),
            "solve_ms_p90": float(np.percentile(ms, 90)),
            "ipopt_iter_median": float(np.median(it)),
            "ipopt_iter_p90": float(np.percentile(it, 90)),
            "game_rounds_median": float(np.median(h["game_rounds"])),
            "game_rounds_p90": float(np.percentile(h["game_rounds"], 90)),
            "epigraph_residual_max": float(h["epigraph_residual"].max()),
            "qp_fallbacks": float(self._qp_fallbacks() - self._fallbacks_at_reset),
        }

    def _qp_fallbacks(self) -> int:
        """QRQP re-solves so far by the QP solvers of the (cached, shared) local problem."""
        if self.local is None or not self.local.has_sqp:
            return 0
        return self.local.sqp.qp_fallbacks

    def manifest(self) -> dict:
        cfg = self.settings
        tp = getattr(self, "terminal", None)
        use_sqp = cfg.method == "scenario" and cfg.solver == "auto"
        formulation = ("scenario epigraph by condensed exact-Hessian SQP (DAQP), IPOPT fallback" if use_sqp
                       else "scenario epigraph (one NLP per round)") if cfg.method == "scenario" else \
            "best responses, then epigraph exchange (IPOPT)"
        formulation += (f" + multi-start projected-gradient ascent ({cfg.ascent_starts} random corners + the scenarios)"
                        "; expected dynamics u_s + beta u_a, RK4")
        return {**dataclasses.asdict(cfg),
                "ipopt": dict(self.ipopt), "sqp": dict(self.sqp), "formulation": formulation,
                "converged_means": (f"ascent gap <= {cfg.gap_tol:g} + {cfg.gap_rtol:g} * max(gamma, 0): the multi-start "
                                    "ascent found no attack beating the defence's guaranteed value by more"),
                "kernel": kernel_manifest(cfg.kernel, getattr(self.local, "kernel_used", None),
                                          getattr(self.local, "kernel_note", None)),
                "terminal_penalty_feasible": None if tp is None else bool(tp.feasible),
                "terminal_penalty_note": None if tp is None else tp.note}
