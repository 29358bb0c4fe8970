r"""DRMPC: distributed min-max model predictive control with CasADi, an SQP and IPOPT.

The paper's optimisation-based baseline (it used fmincon), implemented as one parametric
local problem per neighbourhood shape, built once and solved many times.  Modules:
:mod:`~solvers.drmpc.local` (the CasADi functions and NLPs), :mod:`~solvers.drmpc.sqp` (the
condensed epigraph SQP and its compiled kernel), :mod:`~solvers.drmpc.game` (the local
min-max per robot and step), :mod:`~solvers.drmpc.controller` (settings, distributed scheme,
records), :mod:`~solvers.drmpc.options` (checks of the IPOPT / sqpmethod option tables).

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
*predicted* states :math:`\hat x_{j,k}`, which are parameters of robot i's problem (the
neighbours' terms in :math:`\|x_{N_i}\|^2_{Q_i}` are constants of robot i's problem but are
kept so that :math:`J_i` is the paper's cost).  Inside an RK4 step the neighbours' states are
interpolated linearly between grid points (:math:`\hat x_{j,k}` at the first stage, the mean at
the middle stages, :math:`\hat x_{j,k+1}` at the last).

Min-max formulation
-------------------
At the paper's weights (:math:`\beta R_a` small against the state cost) :math:`J_i` is convex
in :math:`u_a`: the inner maximum sits on corners of the attack box and jumps between them,
the local game has no saddle point and best responses cycle.  The defence is therefore the
solution of the *epigraph problem* over S attack scenarios :math:`a_1..a_S`,

.. math::

    \gamma = \min_{u_s \in \mathcal U_s,\, \gamma} \gamma
    \quad\text{s.t.}\quad J_i(u_s, a_j) \le \gamma, \ j = 1..S,

with the scenarios found by an exchange method.  Two values bracket the local min-max value
:math:`J^\star = \min_{u_s} \max_{u_a} J_i`: for every finite scenario set
:math:`\gamma \le J^\star` (a relaxation), and :math:`V(s) = \max_{u_a \in \mathcal U_a}
J_i(s, u_a) \ge J^\star` is what the defence s concedes.  So :math:`V(s) - \gamma` bounds the
suboptimality of s as a min-max defence.  :math:`V(s)` itself is a maximisation of a convex
function over a box (combinatorial: :math:`2^{2N}` corners), so it is estimated by a
**multi-start ascent** (:meth:`solvers.drmpc.game.LocalGame._ascent`): projected gradient
ascent from every scenario and from ``ascent_starts`` random corners of the box, the whole
ascent one compiled call (``drmpc_ascent``; the batched numpy loop is its reference).  Its best value :math:`\hat V \le V` gives the
recorded *ascent gap* :math:`\hat V - \gamma \ge 0`, a **lower bound** on the true gap
:math:`V - \gamma`: a large ascent gap proves the defence is that far from the min-max; a small
one says that the K + S starts found no better attack, which is evidence, not a proof.  A
solve is *converged* when the ascent gap is at most ``gap_tol + gap_rtol * max(gamma, 0)``
(controller docstring for why the tolerance is relative).

**Exchange rounds** (:meth:`~solvers.drmpc.game.LocalGame._rounds`, both methods): solve the
epigraph problem over the current scenarios (defence s, :math:`\gamma`); run the multi-start
ascent (best attack :math:`a^\star`, :math:`\hat V`); stop if converged, else add
:math:`a^\star` to the scenarios (replacing the one of lowest cost when S are carried) and
repeat.  ``method="scenario"`` (default) carries the scenario set (and the SQP's multipliers)
from step to step, shifted by Z, so a step usually needs one or two rounds; at most
``refinements`` + 1 per step (``game_iterations`` at the first attacked step, whose set starts
with the linearised maximiser at the warm start).  ``method="exchange"`` first runs
Gauss-Seidel best responses (:math:`a = \mathrm{BR}_a(s)`, :math:`s^+ = \mathrm{BR}_s(a)` by
IPOPT, at most ``best_responses``); a pair with :math:`J(s, a) - J(s^+, a)` within tolerance is
checked by the multi-start ascent at s against :math:`\gamma = J(s^+, a) = \min_u J(u, a)` (also
a lower bound on :math:`J^\star`); otherwise the exchange rounds follow, with IPOPT's
re-maximisation from the worst scenario competing with the ascent.  The returned attack is
the best one found against the returned defence; its prediction is what the neighbours see.

Solvers
-------
``solver="auto"`` (default) with the scenario method: the epigraph (and, without attack, the
defence) by an SQP on the condensed problem with exact Hessians, :mod:`solvers.drmpc.sqp`
(math there): per iteration one evaluation of every scenario's cost and gradients, the exact
Hessians in :math:`u_s` of the scenarios with a positive multiplier (CasADi AD of one RK4
step, compiled to C with the recursions over the horizon when a C compiler works,
``kernel``), and a dense 41-variable QP solved by DAQP (CasADi ``conic``); multipliers
warm-started from the previous round or step; stopping when the QP predicts a decrease below
``tol`` times the cost scale (recorded per solve as ``epigraph_residual``).  A solve it does
not finish (iteration limit, line search) is retried with IPOPT on the multiple-shooting NLP.

``solver="nlp"``: the defender's best response with CasADi ``sqpmethod`` + ``qrqp`` (exact
Hessian; ~2 iterations warm), the epigraph and the attacker's problem with IPOPT on the
multiple-shooting NLPs (their exact Hessians are indefinite; IPOPT's inertia correction
handles that, sqpmethod with qrqp/OSQP failed or stalled on them, also with
``convexify_strategy``, and a Gauss-Newton Hessian needed 3x the iterations).  ``"sqp"`` /
``"ipopt"`` use one plugin for all NLPs.  The exchange method always uses the NLPs (``"auto"``
= ``"nlp"`` there).  Options: ``ipopt_options``, ``sqp_options`` (checked against IPOPT's and
CasADi's own option lists when the settings are built, :mod:`solvers.drmpc.options`),
``max_iter``, ``tol``.

Convergence, speed and what the measurements say about the game: ``docs/measurements.md``
(section "DRMPC").
"""

from __future__ import annotations

from .controller import DRMPCController, DRMPCSettings
from .game import GameOutcome, GameRecord, LocalGame, LocalSolution, Scenarios
from .local import CACHE, Layout, LocalProblem, rk4

__all__ = ["DRMPCController", "DRMPCSettings", "GameOutcome", "GameRecord", "Layout", "LocalGame", "LocalProblem", "LocalSolution",
           "Scenarios", "rk4", "CACHE"]
