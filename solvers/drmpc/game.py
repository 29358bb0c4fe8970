r"""One robot's local min-max game per control step (package docstring, "Min-max formulation").

:class:`LocalGame` turns the local problem (:mod:`solvers.drmpc.local`) and the controller's
settings into one solve per robot and step:

- the *exchange rounds* (:meth:`LocalGame._rounds`), shared by both methods: the defender's
  epigraph problem over the attack scenarios, the multi-start ascent that looks for an attack
  beating the defence's guaranteed value :math:`\gamma`, and the exchange step that adds the
  attack it found to the scenarios;
- ``method="scenario"``: the rounds alone, over a scenario set carried from step to step;
- ``method="exchange"``: Gauss-Seidel best responses first, the rounds if they do not close
  the gap.

Epigraph solves go to the condensed SQP (:mod:`solvers.drmpc.sqp`, ``solver="auto"`` with the
scenario method) or to the multiple-shooting NLPs (IPOPT / sqpmethod).  Results are
dataclasses: :class:`GameOutcome` (where a game ended), :class:`GameRecord` (its last round),
:class:`LocalSolution` (what the controller receives), :class:`NLPSolve` (one NLP call); the
per-solve bookkeeping lives in a :class:`Tally`.  The scenario and exchange methods share the
exchange rounds, the exchange step (:meth:`Scenarios.add`) and the start
(:meth:`LocalGame._starting_scenarios`: the carried set, or the cold start at the first
attacked solve; the exchange method starts from the carried set too, its best responses in
the cold start's place).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .local import succeeded

#: Initial step of the projected-gradient ascent: long enough that the first trial from any
#: point reaches the box corner sign(dJ/da), the maximiser of the linearisation.
FIRST_STEP = 1e3
#: Ascent step control: growth after an accepted trial; after a rejected one, the range of
#: the quadratic-fit step fraction and the fraction used when the fit is not concave.
GROW, TAU_MIN, TAU_MAX, SHRINK = 2.0, 0.01, 0.5, 0.1
#: An ascent start stops when a step gains less than this fraction of the gap tolerance.
MIN_GAIN = 1e-3


@dataclass
class Scenarios:
    """The attack scenarios one robot carries from step to step.

    Attributes
    ----------
    attacks : list of ndarray [2N]
    states : list of ndarray [4N]
        Their predicted states x_1..x_N (warm start of the multiple-shooting NLPs; empty on
        the SQP path, which eliminates the states).
    duals : tuple or None
        The epigraph NLP's duals ``(S, lam_x, lam_g)`` (NLP path).
    mu : ndarray [S] or None
        The epigraph SQP's scenario multipliers (SQP path).
    """

    attacks: list = field(default_factory=list)
    states: list = field(default_factory=list)
    duals: tuple | None = None
    mu: np.ndarray | None = None

    def copy(self) -> Scenarios:
        return Scenarios([a.copy() for a in self.attacks], [x.copy() for x in self.states], self.duals,
                         None if self.mu is None else self.mu.copy())

    def add(self, attack: np.ndarray, states, capacity: int, drop: int | None = None) -> None:
        """The exchange step, in place: ``attack`` [2N] (and its predicted states [4N], None on
        the SQP path) joins the scenarios; when ``capacity`` are carried it replaces the one at
        index ``drop`` (the scenario method: the one of lowest cost) or, without ``drop``, the
        oldest (the exchange method's best responses: the list stays ordered by age).  A new
        scenario's SQP multiplier starts at 0."""
        attack = attack.copy()
        if len(self.attacks) < capacity:
            self.attacks.append(attack)
            if states is not None:
                self.states.append(states)
            if self.mu is not None:
                self.mu = np.r_[self.mu, 0.0]
        elif drop is None:
            self.attacks = self.attacks[1:] + [attack]
            if states is not None:
                self.states = self.states[1:] + [states]
            if self.mu is not None:
                self.mu = np.r_[self.mu[1:], 0.0]
        else:
            self.attacks[drop] = attack
            if states is not None:
                self.states[drop] = states
            if self.mu is not None:
                self.mu[drop] = 0.0

    def shifted(self, z: int, N: int, nu: int = 2, nx: int = 4) -> Scenarios:
        """The scenarios (and NLP duals) shifted forward by z steps, tails held.

        Attacks that differed only in their first z steps become equal: the copies are dropped
        (a duplicate constraint only makes the epigraph QPs degenerate and takes a slot)."""
        attacks = [shift(a.reshape(1, N, nu), z).ravel() for a in self.attacks]
        keep = [j for j, a in enumerate(attacks) if not any(np.array_equal(a, attacks[i]) for i in range(j))]
        states = [shift(x.reshape(1, N, nx), z).ravel() for x in self.states]
        mu = None if self.mu is None else self.mu.copy()
        duals = self.duals
        if len(keep) < len(attacks):
            attacks = [attacks[j] for j in keep]
            states = [states[j] for j in keep] if states else states
            mu = None if mu is None else mu[keep]
            duals = None
        if duals is not None:
            S, lx, lg = duals
            lx = np.r_[shift(lx[:nu * N].reshape(1, N, nu), z).ravel(),
                       shift(lx[nu * N:-1].reshape(S, N, nx), z).ravel(), lx[-1:]]
            lg = np.r_[shift(lg[:nx * N * S].reshape(S, N, nx), z).ravel(), lg[nx * N * S:]]
            duals = (S, lx, lg)
        return Scenarios(attacks, states, duals, mu)


@dataclass(frozen=True, eq=False)
class GameRecord:
    r"""The last round of one attacked solve.

    Attributes
    ----------
    scenarios : list of ndarray [2N]
        The attacks the defence hedged in that round.
    gamma : float
        The defence's guaranteed value over them, :math:`\max_j J_i(s, a_j)` (scenario rounds),
        or the best-response value :math:`\min_{u} J_i(u, a)` (a closed best-response phase):
        a lower bound on the local min-max value.
    value : float
        :math:`J_i(s, a^\star)` of the best attack the multi-start ascent found, :math:`\ge \gamma`.
    attack : ndarray [2N]
        :math:`a^\star`.
    tolerance : float
        The gap accepted as converged: ``gap_tol + gap_rtol * max(gamma, 0)``, less the epigraph
        SQP's residual in scenario rounds (its predicted decrease at exit, at most
        ``epigraph_fraction`` of the former), so that the gap would be within
        ``gap_tol + gap_rtol * max(gamma, 0)`` for the exact epigraph solution too.
    """

    scenarios: list
    gamma: float
    value: float
    attack: np.ndarray
    tolerance: float

    @property
    def gap(self) -> float:
        """``value - gamma`` >= 0: a lower bound on how far the defence is from the min-max."""
        return self.value - self.gamma


@dataclass
class Tally:
    """Running bookkeeping of one solve: solver iterations, success, the SQP's residual."""

    iterations: int = 0
    ok: bool = True
    status: str = "Solve_Succeeded"
    residual: float = 0.0

    def fail(self, status: str) -> None:
        self.ok, self.status = False, status


@dataclass(frozen=True, eq=False)
class WarmStart:
    """What one robot's solve starts from (the previous step's solution shifted by Z steps).

    ``s``, ``a`` [2N] inputs; ``X`` [4N] predicted states x_1..x_N; ``duals`` the NLPs' bound
    and shooting multipliers (``ls``, ``gs`` of the defence, ``la``, ``ga`` of the attack);
    ``scenarios`` the carried attack scenarios.
    """

    s: np.ndarray
    a: np.ndarray
    X: np.ndarray
    duals: dict
    scenarios: Scenarios


@dataclass(frozen=True, eq=False)
class LocalSolution:
    """One robot's solve at one control step.

    Attributes
    ----------
    s, a : ndarray [2N]
        Defence and the best attack found against it.
    X : ndarray [4N]
        Expected-input prediction x_1..x_N of (s, a) (exchanged with the neighbours).
    duals : dict
        NLP multipliers for the next warm start (same keys as :attr:`WarmStart.duals`).
    scenarios : Scenarios
        The scenario set to carry to the next step.
    attacked : bool
        Whether the robot faces an attack (beta_i > 0 and a nonzero attack box).
    ok : bool
        Every solver call succeeded (else the controller falls back to the shifted plan).
    status : str
    iterations : int
        QPs of the SQP plus NLP iterations.
    rounds : int
        Best-response and exchange rounds.
    n_scenarios : int
        Scenarios in the last epigraph problem.
    residual : float
        Largest predicted decrease at the SQP's exits (0 on the NLP path).
    game : GameRecord or None
        The last round (attacked, successful solves).
    """

    s: np.ndarray
    a: np.ndarray
    X: np.ndarray
    duals: dict
    scenarios: Scenarios
    attacked: bool
    ok: bool
    status: str
    iterations: int
    rounds: int
    n_scenarios: int
    residual: float
    game: GameRecord | None

    @property
    def gap(self) -> float:
        """The ascent gap of the last round (0 without a game)."""
        return self.game.gap if self.game is not None else 0.0

    @property
    def converged(self) -> bool:
        """Unattacked: the solver succeeded.  Attacked: it did, and the multi-start ascent
        found no attack beating the guaranteed value by more than the tolerance."""
        if not self.attacked:
            return self.ok
        return self.ok and self.game is not None and self.game.gap <= self.game.tolerance


@dataclass(frozen=True, eq=False)
class _Epigraph:
    """One epigraph solve: defence s and, at s, the scenarios' costs J [S] and attack gradients [S, 2N]."""

    s: np.ndarray
    J: np.ndarray
    dJ_da: np.ndarray
    residual: float = 0.0     # the SQP's predicted decrease at exit (0 for IPOPT / sqpmethod solves)


@dataclass(frozen=True, eq=False)
class GameOutcome:
    r"""Where one attacked solve's game ended (the exchange rounds or the best responses).

    Attributes
    ----------
    s : ndarray [2N]
        The defence.
    a : ndarray [2N] or None
        The best attack found against it (None if the first epigraph solve failed).
    X : ndarray [4N] or None
        Its predicted states x_1..x_N; None when they are still to be rolled out (SQP path).
    scenarios : Scenarios
        The scenario set after the last exchange step (carried to the next step).
    rounds : int
        Best-response and exchange rounds run.
    game : GameRecord or None
        The last round's record (None if no round finished, or if the best responses ran out
        without a pair to check).
    """

    s: np.ndarray
    a: np.ndarray | None
    X: np.ndarray | None
    scenarios: Scenarios
    rounds: int = 0
    game: GameRecord | None = None


@dataclass(frozen=True, eq=False)
class NLPSolve:
    """One multiple-shooting NLP solve (:meth:`LocalGame._nlp`).

    Attributes
    ----------
    u : ndarray [2N]
        The player's inputs.
    X : ndarray [4N]
        The predicted states x_1..x_N.
    lam_u : ndarray [2N]
        Multipliers of the input bounds.
    lam_g : ndarray [4N]
        Multipliers of the shooting constraints.
    f : float
        The objective (:math:`J_i` for the defence, :math:`-J_i` for the attack).
    """

    u: np.ndarray
    X: np.ndarray
    lam_u: np.ndarray
    lam_g: np.ndarray
    f: float


#: Costs within this fraction of max(1, |max|) of the largest count as tied (the SQP's accuracy
#: is 1e-8 of that scale).
TIE = 1e-7


def shift(plan: np.ndarray, z: int) -> np.ndarray:
    """Shift sequences [M, N, d] forward by z steps, holding the last entry."""
    if z <= 0:
        return plan.copy()
    n = plan.shape[1]
    z = min(z, n)
    return np.concatenate([plan[:, z:], np.repeat(plan[:, -1:], z, axis=1)], axis=1)


class AttackCosts:
    r"""The attacker's first-order oracle at one theta: ``(s, U [2N, K]) -> (J [K], dJ/da [2N, K])``.

    The compiled scenario kernel (SQP path, :class:`solvers.drmpc.sqp.ScenarioModel`) or
    CasADi's mapped ``value_grad`` (NLP path); :math:`J_i(s, a)` and
    :math:`\nabla_{u_a} J_i(s, a)` for every column a of U.
    """

    def __init__(self, local, theta, compiled: bool):
        self.local, self.theta, self.compiled = local, theta, compiled
        self.ctx = local.scenario_model.context(theta) if compiled else None

    def __call__(self, s, U):
        if self.compiled:
            d = self.local.scenario_model.derivatives(s, np.ascontiguousarray(U.T), self.ctx, second=False)
            return d["J"], d["dJ_da"].T
        J, G = self.local.value_grad_map(U.shape[1])(s, U, self.theta)
        return np.asarray(J).ravel(), np.asarray(G)

    @property
    def kernel(self) -> bool:
        """Whether the whole ascent can run in the compiled kernel (:meth:`ascend`)."""
        return self.compiled and self.local.scenario_model.kernel == "c"

    def ascend(self, s, U, J, G, box, steps: int, min_gain: float):
        """The compiled multi-start ascent from the starts U [2N, K] (costs J, gradients G):
        (end points [2N, K], costs [K]); :meth:`LocalGame._ascent` is its reference."""
        return self.local.scenario_model.ascend(s, U, J, G, self.ctx, box, steps=steps, min_gain=min_gain,
                                                first_step=FIRST_STEP, grow=GROW, tau_min=TAU_MIN, tau_max=TAU_MAX,
                                                shrink=SHRINK)


class LocalGame:
    """The local min-max solver of one run (built by :meth:`DRMPCController.reset`).

    Parameters
    ----------
    local : solvers.drmpc.local.LocalProblem
    settings : solvers.drmpc.controller.DRMPCSettings
    bounds_s, bounds_a : (ndarray, ndarray)
        Lower and upper bounds of the NLP variables ``[inputs (2N), states (4N)]`` of the
        defence and attack problems.
    rng : numpy.random.Generator
        Source of the ascent's random starts (the controller's, from ``reset``).
    """

    def __init__(self, local, settings, bounds_s, bounds_a, rng: np.random.Generator):
        self.local, self.cfg, self.rng = local, settings, rng
        self.N = local.steps
        self.nx, self.nu = local.layout.nx, local.layout.nu
        self.bounds_s, self.bounds_a = bounds_s, bounds_a
        self.box_a = bounds_a[1][:self.nu * self.N].copy()
        self.use_sqp = settings.method == "scenario" and settings.solver == "auto"
        self._epi_box: dict = {}
        self._costs: AttackCosts | None = None

    # ------------------------------------------------------------------ entry point
    def solve(self, theta: np.ndarray, attacked: bool, warm: WarmStart) -> LocalSolution:
        """Robot i's local min-max from ``warm`` (package docstring, "Min-max formulation")."""
        self._costs = None   # a new theta: the oracle's context is rebuilt once for this solve
        tally = Tally()
        duals = dict(warm.duals)
        if not attacked:
            s, X = self._defence(theta, tally, warm.s, np.zeros(self.nu * self.N), warm.X, duals)
            return LocalSolution(s, np.zeros(self.nu * self.N), X, duals, warm.scenarios, False, tally.ok, tally.status,
                                 tally.iterations, 0, 0, tally.residual, None)
        if self.cfg.method == "exchange":
            out = self._exchange_method(theta, tally, warm, duals)
        else:
            scen, budget = self._starting_scenarios(theta, warm)
            out = self._rounds(theta, tally, GameOutcome(warm.s, None, None, scen), budget, duals)
        return self._finish(theta, tally, out, duals, warm)

    def attack_costs(self, theta) -> AttackCosts:
        """The first-order oracle of the attacker at theta (:class:`AttackCosts`), reused within a
        solve (the same theta object): its context is built once per solve."""
        last = self._costs
        if last is None or last.theta is not theta:
            last = self._costs = AttackCosts(self.local, theta, self.use_sqp)
        return last

    def tolerance(self, gamma: float) -> float:
        """Converged gap: ``gap_tol + gap_rtol * max(gamma, 0)`` (controller docstring)."""
        return self.cfg.gap_tol + self.cfg.gap_rtol * max(gamma, 0.0)

    # ------------------------------------------------------------------ the exchange rounds
    def _starting_scenarios(self, theta, warm: WarmStart) -> tuple[Scenarios, int]:
        """The scenarios a solve starts from and its refinement budget: the carried set, or, at
        the first attacked solve of a run (nothing carried), the cold start: one scenario, the
        linearised maximiser at the warm start (a box corner; the rounds' multi-start ascent
        then adds what it finds), with ``max(refinements, game_iterations)`` rounds."""
        if warm.scenarios.attacks:
            return warm.scenarios.copy(), self.cfg.refinements
        J, G = self.attack_costs(theta)(warm.s, warm.a[:, None])
        a0 = np.where(G[:, 0] >= 0, 1.0, -1.0) * self.box_a
        states = [] if self.use_sqp else [warm.X.copy()]
        return Scenarios([a0], states), max(self.cfg.refinements, self.cfg.game_iterations)

    def _rounds(self, theta, tally: Tally, start: GameOutcome, refinements: int, duals: dict) -> GameOutcome:
        r"""Up to ``refinements + 1`` exchange rounds from ``start`` (its defence and scenarios;
        the scenarios are updated in place): the epigraph problem over the scenarios (defence
        s, :math:`\gamma = \max_j J_i(s, a_j)`), the multi-start ascent (:meth:`_ascent`),
        with IPOPT's re-maximisation competing on the exchange method (:meth:`_nlp_maximiser`),
        and the exchange step (:meth:`Scenarios.add`); stop when :math:`V - \gamma \le` the
        tolerance.  The outcome's rounds count these rounds only; its X is None on the SQP path
        (:meth:`_finish` rolls out)."""
        f = self.attack_costs(theta)
        s, scen = start.s, start.scenarios
        game, a_best, X_best, rounds = None, None, None, 0
        for rounds in range(1, refinements + 2):
            e = self._epigraph(theta, tally, s, scen, duals)
            if not tally.ok:
                break
            s = e.s
            game, X_best = self._round(theta, tally, f, e, scen, duals)
            a_best = game.attack
            if game.gap <= game.tolerance:
                break
        if game is not None and X_best is None and not self.use_sqp:
            X_best = np.asarray(self.local.rollout(s, a_best, theta))[:, 1:].T.ravel()
        return GameOutcome(s, a_best, X_best, scen, rounds, game)

    def _round(self, theta, tally: Tally, f: AttackCosts, e: _Epigraph, scen: Scenarios, duals: dict):
        """The ascent and exchange step of one round after its epigraph solve e: (GameRecord,
        the best attack's states or None)."""
        A = scen.attacks
        U, Jv, J0 = self._ascent(f, e.s, np.stack(A, axis=1), e.J, e.dJ_da.T)
        gamma = float(J0.max())
        w = int(np.argmax(Jv))
        a_top, value, X_best = U[:, w].copy(), float(Jv[w]), None
        if self.cfg.method == "exchange":
            a_m, J_m, X_m = self._nlp_maximiser(theta, tally, e.s, scen, J0, duals)
            if J_m > value:
                a_top, value, X_best = a_m, J_m, X_m
        a_best, tie = a_top, TIE * max(1.0, abs(value))
        if value - gamma <= tie:
            # Nothing beats the scenarios: the active ones tie (exactly, at the epigraph's
            # optimum), so the worst attack, whose prediction the neighbours see, is the
            # first of them in scenario order rather than whichever rounding favours.
            a_best, X_best = A[int(np.flatnonzero(J0 >= value - tie)[0])].copy(), None
        # The epigraph's residual is charged to the gap: gamma is within it of the exact epigraph
        # value, so a gap within the tolerance less it holds for the exact value too.
        game = GameRecord([a.copy() for a in A], gamma, value, a_best, max(self.tolerance(gamma) - e.residual, 0.0))
        if value > gamma and not any(np.array_equal(a_top, a) for a in A):
            X_new = None if self.use_sqp else np.asarray(self.local.rollout(e.s, a_top, theta))[:, 1:].T.ravel()
            scen.add(a_top, X_new, self.cfg.scenarios, drop=int(np.argmin(J0)))
        return game, X_best

    def _nlp_maximiser(self, theta, tally: Tally, s, scen: Scenarios, J, duals: dict):
        """IPOPT's local maximiser at s from the worst scenario (exchange method: it competes with
        the ascent): (attack, cost, states), or (that scenario, -inf, None) if IPOPT fails."""
        w = int(np.argmax(J))
        sub = Tally()
        r = self._nlp(self.local.attack, sub, scen.attacks[w], scen.states[w], np.r_[theta, s], self.bounds_a,
                      duals["la"], duals["ga"])
        duals["la"], duals["ga"] = r.lam_u, r.lam_g
        tally.iterations += sub.iterations
        return (r.u, -r.f, r.X) if sub.ok else (scen.attacks[w], -np.inf, None)

    # ------------------------------------------------------------------ the ascent
    def _ascent(self, f, s, U, J=None, G=None, gamma=None):
        r"""Multi-start local maximisation of :math:`J_i(s, \cdot)` over the attack box.

        Starts: the columns of U [2N, S] (with their costs J [S] and gradients G [2N, S] if
        known) and ``ascent_starts`` corners drawn from the controller's generator.  Projected
        gradient ascent, batched over the starts (one evaluation per iteration of the starts
        still moving):

        - the trial from a point a is :math:`\mathrm{clip}(a + t \nabla_a J)`; the first step
          :math:`t = 10^3` reaches the box corner :math:`\bar u_a \operatorname{sign}(\nabla_a
          J)` in the free coordinates, the maximiser of the linearisation and an ascent step
          wherever J is convex in :math:`u_a` (mostly, at the paper's weights);
        - an accepted trial doubles t (at most :math:`10^3`);
        - a rejected one (a concave direction: the maximiser has interior coordinates) is
          replaced by the maximiser of the quadratic fit along its displacement
          (:meth:`_retreat`).

        A start stops when its trial does not move it (a KKT point of the box-constrained
        maximisation), when a step gains less than ``MIN_GAIN`` times the gap tolerance at
        ``gamma`` (default: the largest starting cost of the given columns), or after
        ``ascent_steps`` evaluations.  J never decreases.

        With the compiled kernel the iterations run in C, start by start (each start's
        iterations are independent of the others', so this is the same iteration;
        :meth:`AttackCosts.ascend`); the loop below is its reference.

        Returns the end points U [2N, S + K], their costs [S + K] and the starting costs of
        the S given columns [S].
        """
        box = self.box_a[:, None]
        U, J, G, J0 = self._ascent_starts(f, s, U, J, G)
        min_gain = MIN_GAIN * self.tolerance(float(J0.max()) if gamma is None else gamma)
        if f.kernel:
            return (*f.ascend(s, U, J, G, self.box_a, self.cfg.ascent_steps, min_gain), J0)
        step = np.full(U.shape[1], FIRST_STEP)
        trial = np.clip(U + step * G, -box, box)
        live = np.ones(U.shape[1], bool)
        for _ in range(self.cfg.ascent_steps):  # ascent iterations, vectorised over the starts
            live &= np.any(trial != U, axis=0)
            idx = np.flatnonzero(live)
            if idx.size == 0:
                break
            Jt, Gt = f(s, trial[:, idx])
            better = Jt > J[idx]
            up, down = idx[better], idx[~better]
            live[up[Jt[better] - J[up] < min_gain]] = False
            U[:, up], J[up], G[:, up] = trial[:, up], Jt[better], Gt[:, better]
            step[up] = np.minimum(GROW * step[up], FIRST_STEP)
            trial[:, up] = np.clip(U[:, up] + step[up] * G[:, up], -box, box)
            self._retreat(U, J, G, trial, step, down, Jt[~better])
        return U, J, J0

    def _ascent_starts(self, f, s, U, J, G):
        """The ascent's starts: the given columns U (J, G evaluated if None) and ``ascent_starts``
        random corners of the box.  Returns (U, J, G) of all starts (fresh arrays) and J0, the
        costs of the given columns."""
        if J is None:
            J, G = f(s, U)
        J0 = np.array(J, float)
        K = self.cfg.ascent_starts
        if not K:
            return U.copy(), J0.copy(), np.array(G, float), J0
        box = self.box_a[:, None]
        R = box * (2.0 * self.rng.integers(0, 2, size=(U.shape[0], K)) - 1.0)
        Jr, Gr = f(s, R)
        return np.hstack([U, R]), np.r_[J0, Jr], np.hstack([G, Gr]), J0

    @staticmethod
    def _retreat(U, J, G, trial, step, down, J_down):
        r"""Rejected trials of the starts ``down`` (costs ``J_down``): back, in place, to the
        maximiser :math:`a + \tau d` of the quadratic through :math:`J(a)`,
        :math:`\nabla_a J(a)^\top d` and :math:`J(a + d)` along the displacement d,
        :math:`\tau \in [0.01, 0.5]` (0.1 if the fit is not concave); the step is scaled by
        :math:`\tau`, which needs fewer evaluations than shrinking the step tenfold per rejection."""
        d = trial[:, down] - U[:, down]
        slope = np.einsum("ij,ij->j", G[:, down], d)                    # dJ/dtau at tau = 0
        curv = 2.0 * (J_down - J[down] - slope)                          # d2J/dtau2
        fit = (curv < 0) & (slope > 0)
        tau = np.where(fit, np.clip(slope / np.where(fit, -curv, 1.0), TAU_MIN, TAU_MAX), SHRINK)
        trial[:, down] = U[:, down] + tau * d
        step[down] *= tau

    # ------------------------------------------------------------------ the epigraph problem
    def _epigraph(self, theta, tally: Tally, s, scen: Scenarios, duals: dict) -> _Epigraph:
        r""":math:`\min_{s \in \mathcal U_s} \max_j J_i(s, a_j)` over ``scen.attacks`` from s;
        updates the warm-start fields of ``scen`` (multipliers, states, NLP duals) and the
        defence duals in ``duals`` in place."""
        if self.use_sqp:
            return self._epigraph_sqp(theta, tally, s, scen)
        return self._epigraph_nlp(theta, tally, s, scen, duals)

    def _epigraph_sqp(self, theta, tally: Tally, s, scen: Scenarios, game: bool = True) -> _Epigraph:
        """The condensed SQP; an unfinished solve is retried with IPOPT (:meth:`_epigraph_retry`).

        In a game (``game``) it stops once its predicted decrease is below ``epigraph_fraction``
        of the gap tolerance at the current value (or below ``tol``): :meth:`_round` charges that
        decrease to the gap, so a solve loses no accuracy it is judged by."""
        loc, cfg, N = self.local, self.cfg, self.N
        A = np.stack(scen.attacks)
        lb, ub = self.bounds_s[0][:self.nu * N], self.bounds_s[1][:self.nu * N]
        f = cfg.epigraph_fraction if game else 0.0
        r = loc.sqp.solve(s, A, self.attack_costs(theta).ctx, lb, ub, max_iter=cfg.max_iter, tol=cfg.tol,
                          mu0=scen.mu if cfg.warm_start else None, gap_tol=(f * cfg.gap_tol, f * cfg.gap_rtol))
        tally.iterations += r.iterations
        if r.ok:
            tally.residual = max(tally.residual, r.decrease)
            scen.mu = r.mu
            return _Epigraph(r.s, r.J, r.dJ_da, r.decrease)
        scen.mu = None
        return self._epigraph_retry(theta, tally, A, r)

    def _epigraph_retry(self, theta, tally: Tally, A, r) -> _Epigraph:
        """IPOPT on the multiple-shooting NLP (the defence for one scenario, the epigraph for
        several) from the unfinished SQP solve r, its states from r's rollouts."""
        loc, N = self.local, self.N
        S = A.shape[0]
        XA = [np.asarray(loc.rollout(r.s, a, theta))[:, 1:].T.ravel() for a in A]
        if S == 1:
            solver = loc.defence_retry
            kw = {"x0": np.r_[r.s, XA[0]], "p": np.r_[theta, A[0]], "lbx": self.bounds_s[0],
                  "ubx": self.bounds_s[1], "lbg": 0.0, "ubg": 0.0}
        else:
            solver = loc.epigraph(S)
            kw = self._epigraph_args(theta, r.s, list(A), XA, float(r.J.max()))
        sol = solver(**kw)
        st = solver.stats()
        tally.iterations += max(int(st.get("iter_count", 0)), 0)
        if not succeeded(st):
            tally.fail(st["return_status"])
            return _Epigraph(r.s, r.J, r.dJ_da)
        s1 = np.asarray(sol["x"]).ravel()[:self.nu * N]
        d = loc.scenario_model.derivatives(s1, A, theta, second=False)
        return _Epigraph(s1, d["J"], d["dJ_da"])

    def _epigraph_nlp(self, theta, tally: Tally, s, scen: Scenarios, duals: dict) -> _Epigraph:
        """The multiple-shooting NLPs: the defence best response for one scenario, the epigraph
        NLP for several."""
        loc, N = self.local, self.N
        A, XA = scen.attacks, scen.states
        if len(A) == 1:
            r = self._nlp(loc.defence, tally, s, XA[0], np.r_[theta, A[0]], self.bounds_s, duals["ls"], duals["gs"])
            s = r.u
            if tally.ok:
                scen.states = [r.X]
                duals["ls"], duals["gs"] = r.lam_u, r.lam_g
        else:
            solver = loc.epigraph(len(A))
            sol = solver(**self._epigraph_args(theta, s, A, XA, max(float(loc.cost(s, A[0], theta)), 0.0),
                                               scen.duals))
            st = solver.stats()
            tally.iterations += max(int(st.get("iter_count", 0)), 0)
            if not succeeded(st):
                tally.fail(st["return_status"])
            else:
                z = np.asarray(sol["x"]).ravel()
                S = len(A)
                s = z[:self.nu * N]
                scen.states = list(z[self.nu * N:-1].reshape(S, self.nx * N))
                scen.duals = (S, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
        if not tally.ok:
            return _Epigraph(s, np.zeros(len(A)), np.zeros((len(A), self.nu * N)))
        J, G = self.attack_costs(theta)(s, np.stack(A, axis=1))
        return _Epigraph(s, J, G.T)

    def _epigraph_args(self, theta, s, A, XA, gamma0: float, duals=None) -> dict:
        """Call arguments of the S-scenario epigraph NLP from defence s, scenario attacks A and
        their states XA, epigraph variable gamma0, and its duals (S, lam_x, lam_g) if warm."""
        N, S = self.N, len(A)
        lbx, ubx = self._epi_bounds(S)
        kw = {"x0": np.r_[s, np.concatenate(XA), gamma0], "p": np.r_[theta, np.concatenate(A)],
              "lbx": lbx, "ubx": ubx, "lbg": np.r_[np.zeros(self.nx * N * S), np.full(S, -np.inf)], "ubg": 0.0}
        if self.cfg.warm_start and duals is not None and duals[0] == S:
            kw["lam_x0"], kw["lam_g0"] = duals[1], duals[2]
        return kw

    def _epi_bounds(self, S: int):
        if S not in self._epi_box:
            N = self.N
            free = np.full(self.nx * N * S + 1, np.inf)
            self._epi_box[S] = (np.r_[self.bounds_s[0][:self.nu * N], -free], np.r_[self.bounds_s[1][:self.nu * N], free])
        return self._epi_box[S]

    # ------------------------------------------------------------------ NLP calls
    def _nlp(self, solver, tally: Tally, u0, X0, p, bounds, lam_u, lam_g) -> NLPSolve:
        """One warm-started multiple-shooting NLP solve (:class:`NLPSolve`).  An unconverged
        sqpmethod defence solve is retried once with IPOPT."""
        loc, N = self.local, self.N
        kw = {"x0": np.r_[u0, X0], "p": p, "lbx": bounds[0], "ubx": bounds[1], "lbg": 0.0, "ubg": 0.0}
        if self.cfg.warm_start and lam_u is not None:
            kw["lam_x0"] = np.r_[lam_u, np.zeros(self.nx * N)]
            kw["lam_g0"] = lam_g
        sol = solver(**kw)
        st = solver.stats()
        tally.iterations += max(int(st.get("iter_count", 0)), 0)
        if not succeeded(st) and solver is loc.defence and loc.defence_retry is not None:
            sol = loc.defence_retry(**kw)
            st = loc.defence_retry.stats()
            tally.iterations += max(int(st.get("iter_count", 0)), 0)
        if not succeeded(st):
            tally.fail(st["return_status"])
        z = np.asarray(sol["x"]).ravel()
        n = self.nu * N
        return NLPSolve(z[:n], z[n:], np.asarray(sol["lam_x"]).ravel()[:n], np.asarray(sol["lam_g"]).ravel(),
                        float(sol["f"]))

    def _defence(self, theta, tally: Tally, s, a, X, duals):
        """The defender's best response to the fixed attack a: (s, predicted states [4N])."""
        if self.use_sqp:
            e = self._epigraph_sqp(theta, tally, s, Scenarios([a]), game=False)
            X = self.local.scenario_model.costs(e.s, a[None, :], self.attack_costs(theta).ctx)[1][0, 1:].ravel()
            return e.s, X
        r = self._nlp(self.local.defence, tally, s, X, np.r_[theta, a], self.bounds_s, duals["ls"], duals["gs"])
        duals["ls"], duals["gs"] = r.lam_u, r.lam_g
        return r.u, r.X

    def _attack(self, theta, tally: Tally, a, X, s, duals) -> NLPSolve:
        """The attacker's best response to the fixed defence s (IPOPT, from a and states X)."""
        r = self._nlp(self.local.attack, tally, a, X, np.r_[theta, s], self.bounds_a, duals["la"], duals["ga"])
        duals["la"], duals["ga"] = r.lam_u, r.lam_g
        return r

    # ------------------------------------------------------------------ method="exchange"
    def _exchange_method(self, theta, tally: Tally, warm: WarmStart, duals) -> GameOutcome:
        r"""Gauss-Seidel best responses (:meth:`_best_responses`), then, unless they closed the
        gap, the exchange rounds (:meth:`_rounds`) from the attacks seen (package docstring)."""
        out = self._best_responses(theta, tally, warm, duals)
        if not tally.ok or (out.game is not None and out.game.gap <= out.game.tolerance):
            return out
        more = self._rounds(theta, tally, out, self.cfg.game_iterations - 1, duals)
        a, X = (more.a, more.X) if more.a is not None else (out.a, out.X)
        return GameOutcome(more.s, a, X, more.scenarios, out.rounds + more.rounds, more.game)

    def _best_responses(self, theta, tally: Tally, warm: WarmStart, duals) -> GameOutcome:
        r"""At most ``best_responses`` rounds of :math:`a = \mathrm{BR}_a(s)`,
        :math:`s^+ = \mathrm{BR}_s(a)`, from the warm start; each attack joins the scenarios
        (the carried ones first; :meth:`Scenarios.add`, the oldest dropped when full).  They
        stop when :math:`J_i(s, a) - J_i(s^+, a) \le` the tolerance; then the multi-start ascent
        at s checks a (:meth:`_check_pair`).  The outcome holds (s, a) and, if the check ran,
        its GameRecord (converged if its gap is within the tolerance)."""
        cap = self.cfg.scenarios
        pool = warm.scenarios.copy()
        s = warm.s
        br = self._attack(theta, tally, warm.a, warm.X, s, duals)
        a, X = br.u, br.X
        rounds = 0
        for rounds in range(1, self.cfg.best_responses + 1):
            d = self._nlp(self.local.defence, tally, s, X, np.r_[theta, a], self.bounds_s, duals["ls"], duals["gs"])
            duals["ls"], duals["gs"] = d.lam_u, d.lam_g
            if not tally.ok:
                break
            if -br.f - d.f <= self.tolerance(d.f):
                return self._check_pair(theta, s, a, X, -br.f, d.f, pool, rounds)
            pool.add(a, X, cap)
            s = d.u
            br = self._attack(theta, tally, a, d.X, s, duals)
            a, X = br.u, br.X
        else:
            pool.add(a, X, cap)
        return GameOutcome(s, a, X, pool, rounds, None)

    def _check_pair(self, theta, s, a, X, value_a, gamma, pool: Scenarios, rounds: int) -> GameOutcome:
        r"""The multi-start ascent at s from the best response a (cost ``value_a``) against
        :math:`\gamma = \min_u J_i(u, a)`, a lower bound on the min-max value.  Converged: (s,
        the best attack found) with its GameRecord.  Else a (and the better attack, if any)
        join the pool and the record shows the gap."""
        U, Jv, _ = self._ascent(self.attack_costs(theta), s, a[:, None], gamma=gamma)
        w = int(np.argmax(Jv))
        value = max(float(Jv[w]), value_a)
        a_best = U[:, w].copy() if Jv[w] > value_a else a
        game = GameRecord([a.copy()], gamma, value, a_best, self.tolerance(gamma))
        if game.gap <= game.tolerance:
            if a_best is not a:
                X = np.asarray(self.local.rollout(s, a_best, theta))[:, 1:].T.ravel()
            return GameOutcome(s, a_best, X, pool, rounds, game)
        pool.add(a, X, self.cfg.scenarios)
        if not np.array_equal(a_best, a):
            pool.add(a_best, np.asarray(self.local.rollout(s, a_best, theta))[:, 1:].T.ravel(), self.cfg.scenarios)
        return GameOutcome(s, a, X, pool, rounds, game)

    # ------------------------------------------------------------------ result
    def _finish(self, theta, tally: Tally, out: GameOutcome, duals, warm: WarmStart) -> LocalSolution:
        """The solve's :class:`LocalSolution` from its outcome (the warm start if a solver failed)."""
        if not tally.ok:   # the controller applies the shifted previous plan instead
            return LocalSolution(warm.s, warm.a, warm.X, dict(warm.duals), warm.scenarios, True, False, tally.status,
                                 tally.iterations, out.rounds, len(out.scenarios.attacks), tally.residual, None)
        X = out.X
        if X is None:
            X = self.local.scenario_model.costs(out.s, out.a[None, :], self.attack_costs(theta).ctx)[1][0, 1:].ravel()
        n_scen = len(out.game.scenarios) if out.game is not None else len(out.scenarios.attacks)
        return LocalSolution(out.s, out.a, X, duals, out.scenarios, True, True, tally.status, tally.iterations,
                             out.rounds, n_scen, tally.residual, out.game)


__all__ = ["AttackCosts", "GameOutcome", "GameRecord", "LocalGame", "LocalSolution", "NLPSolve", "Scenarios", "Tally",
           "WarmStart", "shift"]
