r"""DSLC (distributed secure learning control, attacker-actor-critic) and DRHRL back-ends.

One learner, two names: ``dslc`` is the paper's Algorithm 1; ``drhrl`` (Zhang et al., 2025,
the paper's learning baseline) is the same class with ``attacker=False``: no attack term in
the prediction and no :math:`R_a` term in the learning cost.

Approximators (per robot i, every robot's weights stacked on a leading robot axis)
--------------------------------------------------------------------------------------
The value critic (``critic="value"``, default; the paper's text); the costate critic of the
authors' public code is described in its own section below.
.. math::

    \hat J_i = W_{c,i}^\top \varphi_c(x_{N_i}),\qquad
    u_{s,i} = \mathrm{clip}_{U_s}(W_{s,i}^\top \varphi_s(x_{N_i})),\qquad
    u_{a,i} = \mathrm{clip}_{U_a}(W_{a,i}^\top \varphi_a(x_{N_i})),

with ``W_c [M, F_c]``, ``W_s [M, F_s, 2]``, ``W_a [M, F_a, 2]``.  Features
(:mod:`workbench.features`): quadratic monomials of :math:`x_{N_i}` for the critic (they
represent the LQR / game value :math:`x^\top P x` of the linearised problem exactly, so a
Riccati solution is a known answer); ``tanh`` (bounded) features for actor and attacker,
and a saturated output (clip to the input boxes): the convergence proof assumes bounded
policies, and with the paper's weights the game is unbounded without input bounds
(model.md).  ``linear`` features are available too (the exact policy class of the
linearised problem).

Forward-in-time learning (Algorithm 1)
--------------------------------------
At every control time :math:`t_0` with measured team state x, ``iterations`` (:math:`h_m`)
passes over the prediction window :math:`[t_0, t_0 + t_p]`, :math:`N = t_p / T` steps of
length T, on the controller-side model.  The whole team is predicted together (this is the
batched equivalent of every robot exchanging its predicted state with its neighbours at each
step).  The activation :math:`\beta_{t,i}` is Bernoulli, so the learner uses the *expected*
dynamics and cost:

.. math::

    \dot x_i = f_i(x_{N_i}) + g_i(x_i)(u_{s,i} + \beta_i u_{a,i}),\qquad
    \hat r_i = \|x_{N_i}\|^2_{Q_i} + \|u_{s,i}\|^2_{R_s} - \beta_i\|u_{a,i}\|^2_{R_a},

(:math:`\beta_i u_{a,i}` and :math:`\beta_i` are the expectations of the Bernoulli terms), with
the model parameters (reference speed and yaw rate, task phase) of the reference's future,
``problem.model_parameters(t0 + k T)``, held over each step.  Inputs are held over each step
(zero-order hold, like the plant).  ``prediction="model"`` uses the CasADi error model
(``integrator="euler"``, default: one forward-Euler step per T, as the authors' public code
discretises its model; ``"rk4"``: one RK4 step per T, 2.5 times the model evaluations);
``prediction="linear"`` uses its linearisation :math:`A_{N_i} x_{N_i} + B_i u_i` (used by the Riccati known-answer test).

Per step k, with :math:`x_{N,k}` the neighbourhood states and :math:`x_{N,k+1}` the predicted
ones one step later:

1. *Integral reward* (trapezoid for the state term, exact for the held inputs)
   :math:`\rho_i = \tfrac T2(\|x_{N,k}\|^2_Q + \|x_{N,k+1}\|^2_Q) + T(\|u_s\|^2_{R_s} - \beta_i\|u_a\|^2_{R_a})`.
2. *Critic* (eq. update-law-critic): TD error
   :math:`\zeta_i = \rho_i + W_c^\top\varphi_c(x_{N,k+1}) - W_c^\top\varphi_c(x_{N,k}) = \rho_i + \sigma_i^\top W_c`,
   :math:`\sigma_i = \Delta\varphi_c`, and the normalised gradient step
   :math:`W_c \leftarrow W_c - \eta_c\,\sigma_i\zeta_i / (1 + \sigma_i^\top\sigma_i)^2`.
   At the last step of the window (``terminal="penalty"``, default) the value at
   :math:`t_0 + t_p` is the terminal penalty :math:`x_i^\top P_i x_i` of
   :func:`workbench.terminal_penalty.terminal_penalty`, which does not depend on
   :math:`W_c`, so there :math:`\zeta_i = \rho_i + x_i^\top P_i x_i - W_c^\top\varphi_c(x_{N,k})`
   and :math:`\sigma_i = -\varphi_c(x_{N,k})`.  ``terminal="critic"`` bootstraps the last
   step with the critic itself (pure infinite-horizon integral RL, whose fixed point on the
   linearised problem is the Riccati value: the known-answer test uses it).
3. *Targets* from the updated critics of every robot j whose value depends on :math:`x_i`
   (the set :math:`\bar N_i` of robots having i as a neighbour, i itself included):
   :math:`G_i = \sum_{j \in \bar N_i} \partial \hat J_j / \partial x_i`, computed batched as
   :math:`\nabla_{x_{N_j}}\hat J_j` [M, n] and scattered back to the robots occupying each
   slot with an unbuffered scatter-add (``np.bincount``, the sum ``np.add.at`` computes; own slot
   included).  Then
   :math:`\rho^d_{s,i} = \mathrm{clip}_{U_s}(-\tfrac12 R_s^{-1} g_i^\top G_i)`,
   :math:`\rho^d_{a,i} = \mathrm{clip}_{U_a}(\tfrac12 R_a^{-1} g_i^\top G_i)`.  For diagonal R
   the Hamiltonian is separable in the input channels, so the clipped stationary point is the
   exact box-constrained minimiser (maximiser); clipping the target also keeps the
   regression, hence the weights, bounded.
4. *Actor, attacker* (eq. update-law-actor):
   :math:`W_s \leftarrow W_s + \eta_s \varphi_s (\rho^d_s - W_s^\top\varphi_s)^\top`, and the same
   for :math:`W_a` with :math:`\eta_a` (DSLC only).

The update laws are written in continuous time (:math:`\dot W`); they are applied once per
interval T with the learning rate as the gain of one update, as the authors' public code
does (``W = W - LR * dW`` per step); a forward-Euler factor T would make the paper's rates
twenty times slower.

The applied input is the actor at the measured state, :math:`u_{s,i} = \mathrm{clip}(W_s^\top
\varphi_s(x_{N_i}(t_0)))`, held over :math:`t_c` by the simulator.  Weights carry over from one
control time to the next (and are re-initialised at every :meth:`reset`).

Initial weights (``init``)
--------------------------
Algorithm 1 leaves the initialisation open; which one is used decides much of the result, so
it is named, recorded (manifest, ``summary()["init"]``) and compared by the
``learning-ablation`` study.

``"certificate"`` (default; an *admissible* start): weights from the terminal penalty of
:func:`workbench.terminal_penalty.terminal_penalty`.  Critic :math:`x_i^\top P_i x_i`; actor
and attacker from the certificate's own gains on :math:`x_{N_i}` (``penalty.K_s``,
``penalty.K_a`` [M, 2, n]), placed on the linear / tanh features of :math:`x_{N_i}` (for tanh
this is the gain near the origin), so the start follows whatever the certificate certifies.
When the penalty is not a certificate (``feasible`` False: its P is a fallback and its gains do
not belong to that P) the gains are the best responses to the P returned,
:math:`-R_s^{-1}B_i^\top P_i` and :math:`R_a^{-1}B_i^\top P_i`.
``"nominal"``: the :math:`\beta = 0` LQR of the linearisation with :math:`R_s`
(:func:`workbench.riccati.local_lqr`, one CARE per robot role on the own block), no attack
knowledge: critic :math:`x_i^\top P^0_i x_i`, actor :math:`-K^0_i x_i`, attacker the best
response :math:`R_a^{-1}B_i^\top P^0_i x_i` to that critic (what the attacker's update law
targets at the first step; it does not use :math:`\beta`).
``"random"``: every weight uniform in [-``init_scale``, ``init_scale``) (default 0.05; the
authors' public code for their sibling method draws its costate learner's from [-0.5, 0.5)),
drawn from the run's rng (critic, actor, then attacker; the costate critic's order is below),
so DSLC, DRHRL and ``frozen`` of one study cell start from the same critic and actor.
``"zeros"``: all zero.  ``policy=path`` starts from saved weights instead (robot i uses
training robot ``PolicyData.robot_map``, so a 2-robot policy deploys on any team with the same
n); ``init`` is then recorded as ``"policy"``.  ``policy`` may also be the checked data itself,
the fields of :class:`~workbench.policy.PolicyData` as a plain mapping (what a sweep's job
carries, so that a worker reads no file; :func:`policy_from_fields` checks it as
:func:`~workbench.policy.load_policy` checks a file's members).

DRHRL knows nothing about the attack: its terminal penalty, and so its ``certificate`` start,
come from the :math:`\beta = 0` problem (``problem`` with ``attack.probability = 0``); its
attacker weights are zero.

Weight drift
------------
``summary()`` reports, over the whole team, :math:`\|W_{end} - W_0\|_F / \max(\|W_0\|_F,
\|W_{end}\|_F)` (0 when both are zero) for the critic, the actor and (DSLC only) the attacker,
between :meth:`reset` and the end of the run: ``drift_critic``, ``drift_actor``,
``drift_attacker``.  Exactly 0 without learning (``learn=False``, the ``frozen`` back-end) and
with zero learning rates.

Re-learned windows (``retries``)
--------------------------------
The authors' public code for their sibling method re-learns the prediction window, up to 30
trials, while the predicted state leaves a bound.  With ``retries = r > 0`` a pass whose
predicted state leaves :math:`|x_{i,c}| \le` ``retry_bound`` (any robot, any component, NaN
included) is repeated, up to r more times per pass; ``summary()["learning_retries"]`` counts the
repeats and ``["retries_exhausted"]`` the passes still outside the bound after r repeats.

The ``frozen`` back-end
-----------------------
:class:`FrozenController`: the learner's initial policy (the same ``init``, ``policy`` and
features), never updated: bit-identical to ``dslc`` with ``learn=False``.  Listed next to
``dslc`` and ``drhrl`` it shows what learning adds.

Practical stability check (the paper's Appendix, :math:`J(t) \le J^b(t)`)
-------------------------------------------------------------------------
:math:`J(t) = \sum_i \hat J_i(x_{N_i}(t))` at the measured state after learning, against the
decreasing bound :math:`J^b(t) = \kappa\,\max(J(t_s), 0)\,e^{-\lambda (t - t_s)} + \epsilon M`
(:math:`t_s` the first control time; ``stability_margin`` :math:`\kappa` = 2,
``stability_rate`` :math:`\lambda` = 0.1 1/s, ``stability_floor`` :math:`\epsilon` = 0.01 per
robot).  Violations are counted in ``summary()["stability_violations"]``.

Non-finite weights
------------------
If an update makes a robot's weights non-finite, the run does not crash: learning stops
for the rest of the run, ``summary()["learner_nonfinite"]`` counts the event, and ``act``
returns NaN for that robot's input, so the simulator marks the run ``diverged`` ("controller
output not finite").

The costate critic (``critic="costate"``)
-----------------------------------------
The authors' public code for their sibling method (DRHRL) learns the *costate*
:math:`\lambda_i \approx \partial V_i / \partial x_{N_i}` instead of the value (a DHP critic);
docs/model.md section 10 derives it and lists how it differs from their exact code (which
``workbench reproduce`` ports index for index).  Per robot, with :math:`z = x_{N_i}`,
features :math:`\phi(z) = \tanh(z / s)` (``feature_scale`` s; ``linear``: z) and, with
``bias``, biases:

.. math::

    \lambda_i(z) = W_{c,i}^\top\phi_c(z) + b_{c,i}\ [n],\qquad
    u_{s,i} = \mathrm{clip}_{U_s}(W_{s,i}^\top\phi_s(z) + b_{s,i}),\qquad
    u_{a,i} = \mathrm{clip}_{U_a}(W_{a,i}^\top\phi_a(z) + b_{a,i}),

``W_c [M, F_c, n]``.  Per prediction step k (Euler step of the error model,
:math:`x_i^+ = F_i(z_i, u_i) = x_i + T\dot x_i`, :math:`u = u_s + \beta u_a`), with
:math:`A_i = \partial F_i/\partial z_i` [NX, n] and :math:`B_i = \partial F_i/\partial u_i`
[NX, NU] from CasADi (the Jacobian of the step expression, never written by hand) and
:math:`z^+ = ` the gathered :math:`x^+`:

1. :math:`\lambda^+_j = \lambda_j(z^+_j)`; at the last step with ``terminal="penalty"``
   :math:`\lambda^+_j = [(P_j + P_j^\top) x^+_j, 0, \dots]` (the terminal penalty's gradient).
2. :math:`G^+_i = \sum_{j:\,i \in N_j} \lambda^+_j[\text{slot of } i]` (own slot included;
   :func:`neighbour_sum` with the coupling at :math:`t + T`).
3. Actor: :math:`\partial H/\partial u_s = 2 R_s u_s + \gamma B_i^\top G^+_i`,
   :math:`W_s \leftarrow W_s - \eta_s \phi_s (\partial H/\partial u_s)^\top`,
   :math:`b_s \leftarrow b_s - \eta_s\,\partial H/\partial u_s` (the clip is passed straight
   through, as the authors' unbounded actor has none).
4. Attacker (DSLC): :math:`\partial H/\partial u_a = \beta(\gamma B_i^\top G^+_i - 2 R_a u_a)`,
   ascent :math:`W_a \leftarrow W_a + \eta_a \phi_a (\partial H/\partial u_a)^\top`, b_a likewise.
5. Critic: target :math:`\lambda^d_i = 2 Q z_i + \gamma (\partial z^+_i/\partial z_i)^\top
   \lambda^+_i`, where block (s, s') of :math:`\partial z^+_i / \partial z_i` is
   :math:`\partial x^+_r / \partial x_q` (r, q the robots in slots s of :math:`z^+_i` and s' of
   :math:`z_i`; the blocks of :math:`A_r` at every slot of :math:`N_r` holding q, zero if q is
   not in :math:`N_r`); the policy's :math:`\partial u / \partial z` is not propagated.
   :math:`e = \lambda_i(z_i) - \lambda^d_i`, :math:`W_c \leftarrow W_c - \eta_c \phi_c e^\top`,
   :math:`b_c \leftarrow b_c - \eta_c e`.

All updates of a step use the weights from before the step.  The per-step cost is
:math:`z^\top Q z + u_s^\top R_s u_s - \beta u_a^\top R_a u_a` summed over the steps (no factor
T), discounted by ``gamma``.  The costate critic needs the Euler step (``integrator="euler"``).
On the linearised problem with ``terminal="critic"`` and no active box its fixed point is the
discounted discrete Riccati solution (the known-answer test).  The practical stability check and
:meth:`critic_value` use :math:`\hat J_i = \tfrac12 z^\top\lambda_i(z)`, the value of a
linear costate :math:`\lambda = 2 S z`.  ``critic_td_rms`` is then the RMS of
:math:`\|e\|`.  Initial weights: ``certificate`` and ``nominal`` give :math:`\lambda = 2 S z`
and :math:`u = K z` near the origin (:math:`W_c = 2 s S`, :math:`W_s = s K^\top` for tanh
features, s = 1 for linear ones; biases 0); ``random`` draws every weight and bias from
U[-``init_scale``, ``init_scale``) in the order W_c, b_c, W_s, b_s, W_a, b_a (biases only with
``bias``, attacker only for DSLC).

Measured behaviour (what learning adds, divergences, compute) is in docs/measurements.md, not here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, fields
from importlib import metadata
from os import PathLike

import numpy as np

from workbench import features
from workbench.controller import Controller, Observation
from workbench import validation as V
from workbench.errors import ConfigError, ConfigTypeError
from workbench.settings import KERNELS as SETTINGS_KERNELS, boolean, build, kernel_choice, kernel_manifest, keyword_signature
from workbench.graph import neighbour_sum  # noqa: F401  (re-exported: used by the learning pass and the tests)
from workbench.policy import MAX_TRAINED_ROBOTS, PolicyData, load_policy
from workbench.robots import check_policy_robot
from workbench.replay import BatchProgram  # noqa: F401  (re-exported: the error model replayed on [M] columns)
from .dslc_symbolic import costate_step_function

INITS = ("certificate", "nominal", "random", "zeros")
#: Critics: the value function of the paper's text, or the costate of the authors' public code.
CRITICS = ("value", "costate")
#: Feature kinds of the costate critic (it needs n outputs from n features).
COSTATE_FEATURES = ("tanh", "linear")
TERMINALS = ("penalty", "critic")
PREDICTIONS = ("model", "linear")
INTEGRATORS = ("euler", "rk4")
KERNELS = SETTINGS_KERNELS


@dataclass(frozen=True)
class DSLCSettings:
    """Settings of the DSLC / DRHRL learner (every default here, once; the constructor's keyword
    options are these fields, :func:`workbench.settings.keyword_signature`).

    Attributes
    ----------
    attacker : bool
        True: DSLC (learns a worst-case attacker).  False: DRHRL (no attack in learning).
    iterations : int
        h_m, learning passes over the prediction window per control time (paper: 1 is enough
        because weights carry over between windows), in [1, 1000].
    eta_c, eta_s, eta_a : float
        Learning rates of critic, actor, attacker (paper: 0.02, 0.01, 0.01), per update, >= 0
        (zero rates are allowed: a learner that never moves, drift exactly 0, is a useful control).
    critic : {"value", "costate"}
        The critic: a value function W_c' phi_c (the paper's text) or a costate
        lambda = W_c' phi_c + b_c (the authors' public code; module docstring).
    gamma : float
        Discount of the costate learner, in (0, 1] (the authors': 0.95).  Ignored (recorded)
        by the value critic, which has none.
    feature_scale : float
        s > 0 of the costate learner's tanh features tanh(x_N / s) (the authors': 2).  Ignored
        (recorded) by the value critic, whose tanh features are tanh(x_N).
    bias : bool
        Biases on the costate critic, actor and attacker.  Ignored (recorded) by the value
        critic, which has none.
    init_scale : float
        Half-width (> 0) of the uniform ``random`` initial weights, both critics (the authors':
        0.5).
    critic_features : {"quadratic", "tanh", "linear"}, optional
        Default: ``quadratic`` for the value critic, ``tanh`` for the costate critic (which
        takes ``tanh`` or ``linear``).
    actor_features, attacker_features : {"quadratic", "tanh", "linear"}
    policy : str or mapping, optional
        Saved policy (.npz) to start from, or its data (the fields of
        :class:`~workbench.policy.PolicyData`, checked by :func:`policy_from_fields`); its
        feature kinds must match.
    learn : bool
        Online learning on (True) or a frozen policy (False).
    init : {"certificate", "nominal", "random", "zeros"}
        Initial weights when no policy is given (module docstring).
    terminal : {"penalty", "critic"}
        Value at t0 + t_p: the terminal penalty x_i' P_i x_i or the critic (bootstrapped).
    prediction : {"model", "linear"}
        Prediction model: the CasADi error model or its linearisation.
    integrator : {"euler", "rk4"}
        Integration of the nonlinear prediction model over each T.
    retries : int
        Re-learned windows per pass while the predicted state leaves ``retry_bound`` (0: off;
        the authors' code: up to 30), in [0, 1000].
    retry_bound : float
        Bound (> 0) on every component of the predicted error state |x_i,c| of the retry rule
        (the authors' code: 5).
    stability_margin, stability_rate, stability_floor : float
        kappa (> 0), lambda [1/s] (>= 0) and epsilon (>= 0) of the practical stability bound J^b(t).
    kernel : {"auto", "c", "reference"}
        Implementation of the learning pass and of the act (:data:`workbench.settings.KERNELS`;
        ``numpy`` is accepted for ``reference``).  ``"reference"``: the batched numpy path.
        ``"c"``: the compiled kernel of :mod:`solvers.dslc_kernel` (the same arithmetic;
        agreement to ~1e-13 relative on the test teams, the last bits of sin/cos/tanh differing
        where glibc's vector maths library is used; CasADi-generated C of the same error
        model); if it cannot be used (no C compiler, or a configuration it does not cover) a
        ``RuntimeWarning`` says why and the reference is used.  ``"auto"`` (default): the
        kernel when available, silently the reference otherwise.  The manifest records what
        was used and why.
    """

    attacker: bool = True
    iterations: int = 1
    eta_c: float = 0.02
    eta_s: float = 0.01
    eta_a: float = 0.01
    critic: str = "value"
    gamma: float = 0.95
    feature_scale: float = 2.0
    bias: bool = True
    init_scale: float = 0.05
    critic_features: str | None = None
    actor_features: str = "tanh"
    attacker_features: str = "tanh"
    policy: str | PolicyData | None = None
    learn: bool = True
    init: str = "certificate"
    terminal: str = "penalty"
    prediction: str = "model"
    integrator: str = "euler"
    retries: int = 0
    retry_bound: float = 5.0
    stability_margin: float = 2.0
    stability_rate: float = 0.1
    stability_floor: float = 0.01
    kernel: str = "auto"

    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        boolean("attacker", self.attacker)
        boolean("learn", self.learn)
        boolean("bias", self.bias)
        V.choice("critic", self.critic, CRITICS)
        put("gamma", V.real("gamma", self.gamma, low=0.0, high=1.0, low_open=True))
        for key in ("feature_scale", "init_scale"):
            put(key, V.real(key, getattr(self, key), low=0.0, low_open=True))
        if self.critic_features is None:
            put("critic_features", "quadratic" if self.critic == "value" else "tanh")
        put("iterations", V.integer("iterations", self.iterations, low=1, high=1000))
        put("retries", V.integer("retries", self.retries, low=0, high=1000))
        for key in ("eta_c", "eta_s", "eta_a", "stability_rate", "stability_floor"):
            put(key, V.real(key, getattr(self, key), low=0.0))
        for key in ("retry_bound", "stability_margin"):
            put(key, V.real(key, getattr(self, key), low=0.0, low_open=True))
        for key in ("critic_features", "actor_features", "attacker_features"):
            V.choice(key, getattr(self, key), features.KINDS)
        if self.critic == "costate":
            if self.critic_features not in COSTATE_FEATURES:
                raise ConfigError("critic_features", f"the costate critic takes {', '.join(COSTATE_FEATURES)}; "
                                                     f"got {self.critic_features!r}")
            if self.integrator != "euler":
                raise ConfigError("integrator", f"the costate critic takes euler (its Jacobians are those of one "
                                                f"Euler step); got {self.integrator!r}")
        for key, allowed in (("init", INITS), ("terminal", TERMINALS), ("prediction", PREDICTIONS),
                             ("integrator", INTEGRATORS)):
            V.choice(key, getattr(self, key), allowed)
        if isinstance(self.policy, Mapping):
            put("policy", policy_from_fields(self.policy))
        elif self.policy is not None and not isinstance(self.policy, PolicyData):
            if not isinstance(self.policy, (str, PathLike)):
                raise ConfigTypeError("policy", f"must be a file path or policy data, got {type(self.policy).__name__}")
            put("policy", str(self.policy))
        put("kernel", kernel_choice(self.kernel))


#: The text fields of a policy's data.
_POLICY_TEXTS = ("controller", "task", "critic_features", "actor_features", "attacker_features", "role", "critic_kind")


def policy_from_fields(value: Mapping, what: str = "policy") -> PolicyData:
    r"""The policy whose :class:`~workbench.policy.PolicyData` fields ``value`` maps, checked as
    :func:`~workbench.policy.load_policy` checks a file's members (a ConfigError naming ``what``).

    Known fields with the required ones present; text fields; finite weights whose shapes the
    feature kinds imply for the neighbourhood dimension n, M robots (1 to ``MAX_TRAINED_ROBOTS``)
    and inputs of dimension :math:`n_u`: critic :math:`[M, F_c]` (costate: :math:`[M, F_c, n]`),
    actor :math:`[M, F_s, n_u]`, attacker :math:`[M, F_a, n_u]`, biases :math:`[M, n]` (costate
    critic; value critic :math:`[M, 0]`) and :math:`[M, n_u]`; a training beta in [0, 1] per
    robot; a mapping as meta; a finite feature scale > 0.  The arrays are copies."""
    names = {f.name: f for f in fields(PolicyData)}
    required = [k for k, f in names.items() if f.default is MISSING and f.default_factory is MISSING]
    unknown, missing = sorted(set(value) - set(names)), [k for k in required if k not in value]
    if unknown or missing:
        raise ConfigError(what, f"is not policy data (unknown fields: {', '.join(map(str, unknown)) or 'none'}; "
                                f"missing: {', '.join(missing) or 'none'})")
    if not all(isinstance(value[k], str) for k in _POLICY_TEXTS if k in value) or isinstance(value["neighbourhood"], bool) \
            or not isinstance(value["neighbourhood"], (int, np.integer)) or not isinstance(value.get("meta", {}), dict):
        raise ConfigTypeError(what, "policy data: texts must be str, neighbourhood an integer, meta a mapping")
    try:
        arrays = {k: np.array(value[k], dtype=float) for k in ("beta", "critic", "actor", "attacker", "critic_bias",
                                                             "actor_bias", "attacker_bias", "feature_scale")
                  if value.get(k) is not None}
        data = PolicyData(**{**value, **arrays, "neighbourhood": int(value["neighbourhood"]),
                             **({"feature_scale": float(arrays["feature_scale"])} if "feature_scale" in arrays else {})})
        n, m, nu = data.neighbourhood, data.actor.shape[0], data.actor.shape[-1]
        count = {k: features.count(getattr(data, f"{k}_features"), n) for k in ("critic", "actor", "attacker")}
    except ConfigError:
        raise
    except (TypeError, ValueError, IndexError) as exc:
        raise ConfigError(what, f"is not valid policy data ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
    costate = data.critic_kind == "costate"
    want = {"critic": (m, count["critic"], n) if costate else (m, count["critic"]), "actor": (m, count["actor"], nu),
            "attacker": (m, count["attacker"], nu), "beta": (m,), "critic_bias": (m, n if costate else 0),
            "actor_bias": (m, nu), "attacker_bias": (m, nu)}
    for k, shape in want.items():
        w = getattr(data, k)
        if w.shape != shape or not 1 <= m <= MAX_TRAINED_ROBOTS:
            raise ConfigError(what, f"policy data: {k} has shape {w.shape}, expected {shape} (1 to "
                                    f"{MAX_TRAINED_ROBOTS} robots)")
        if not np.isfinite(w).all():
            raise ConfigError(what, f"policy data: {k} contains non-finite numbers")
    try:   # the attack's rule (workbench.validation.probability), said of the data
        V.probability(what, data.beta)
    except ConfigError as exc:
        raise ConfigError(what, f"policy data: training beta: {exc.reason}") from None
    if not (math.isfinite(data.feature_scale) and data.feature_scale > 0):
        raise ConfigError(what, f"policy data: feature_scale must be a finite number > 0, got {data.feature_scale}")
    return data


#: The options of the ``frozen`` back-end: the initial policy's, no learning ones.
FROZEN_OPTIONS = ("attacker", "init", "policy", "critic", "feature_scale", "bias", "init_scale", "critic_features",
                  "actor_features", "attacker_features", "stability_margin", "stability_rate", "stability_floor",
                  "kernel")


def nominal_problem(problem):
    """``problem`` without the attack (beta = 0): what DRHRL, which knows nothing about the
    attack, computes its terminal penalty from."""
    import dataclasses

    if not np.any(problem.beta):
        return problem
    return problem.replace(attack=dataclasses.replace(problem.attack, probability=0.0))


def relative_drift(w0: np.ndarray, w1: np.ndarray) -> float:
    """||w1 - w0||_F / max(||w0||_F, ||w1||_F), 0 when both are zero (NaN if either is not finite)."""
    n0, n1 = float(np.linalg.norm(w0)), float(np.linalg.norm(w1))
    if not (math.isfinite(n0) and math.isfinite(n1)):
        return math.nan   # max() would drop a NaN norm (max(0.0, nan) is 0.0)
    scale = max(n0, n1)
    if scale == 0.0:
        return 0.0
    return float(np.linalg.norm(np.asarray(w1) - np.asarray(w0))) / scale


def quadratic_weights(S: np.ndarray) -> np.ndarray:
    """Quadratic-feature weights W [M, F] with W' phi(x) = x' S x, S [M, n, n] symmetric."""
    n = S.shape[-1]
    a, b = np.triu_indices(n)
    return np.where(a == b, 1.0, 2.0) * S[..., a, b]


def _programs(model):
    """(xdot program, xdot-and-g program) of the error model, or None if not replayable."""
    import casadi as ca

    n, nu = model.state_dim, model.nu
    xn, u, p = ca.SX.sym("x_N", n), ca.SX.sym("u", nu), ca.SX.sym("p", model.n_params)
    xdot = model.dynamics(xn, u, p)
    g = ca.reshape(model.input_matrix(xn, p), model.nx * nu, 1)
    try:
        return (BatchProgram(ca.Function("xdot", [xn, u, p], [xdot])),
                BatchProgram(ca.Function("xdot_g", [xn, u, p], [xdot, g])))
    except NotImplementedError:
        return None


_COSTATE_PROGRAMS: dict = {}


def _costate_program(model, prediction: str, T: float):
    """:func:`_costate_program_build`, memoised per (model, prediction, T) (the model is kept
    alive with its key)."""
    key = (id(model), prediction, float(T))
    hit = _COSTATE_PROGRAMS.get(key)
    if hit is None:
        if len(_COSTATE_PROGRAMS) > 32:
            _COSTATE_PROGRAMS.clear()
        hit = _COSTATE_PROGRAMS[key] = (model, _costate_program_build(model, prediction, T))
    return hit[1]


def _costate_program_build(model, prediction: str, T: float):
    """(x_N [M, n], u [M, NU], params [M, 2K+3]) -> (x^+ [M, NX], A [M, NX, n], B [M, NX, NU]) over
    every robot: :func:`costate_step_function` replayed on [M] columns (:class:`BatchProgram`), or
    through ``Function.map`` when it cannot be replayed."""
    fun = costate_step_function(model, prediction)
    nx, nu, n = model.nx, model.nu, model.state_dim
    try:
        prog = BatchProgram(fun)
        run = lambda z, u, par: prog(z, u, par, np.full((z.shape[0], 1), T))  # noqa: E731
    except NotImplementedError:
        def run(z, u, par):
            out = fun.map(z.shape[0])(z.T, u.T, par.T, T)
            return [np.asarray(o).T for o in out]  # [M, NX], [M, NX n] ...

    def step(z, u, par):
        x_next, A, B = run(z, u, par)
        m = z.shape[0]
        # CasADi's dense nonzeros are column-major: A [NX, n] -> [M, n, NX] -> [M, NX, n]
        return x_next, A.reshape(m, n, nx).transpose(0, 2, 1), B.reshape(m, nu, nx).transpose(0, 2, 1)

    return step


def slot_table(c0, c1) -> np.ndarray:
    """Destination slots [M, K+1, K+1] of the local Jacobian transpose (:func:`local_jacobian_t`).

    Entry (i, s, t): for robot r in slot s of z_i^+ (coupling ``c1`` at t + T; s = 0 is i) and
    robot q in slot t of z_r (coupling ``c0`` at t; t = 0 is r), the slot s' of z_i (``c0``)
    holding q, or K + 1 (a discard slot) if q is not in z_i, or either slot is masked out.
    """
    m, k = c0.neighbours.shape
    rows = np.arange(m)
    r_of = np.concatenate([rows[:, None], c1.neighbours], axis=1)                 # [M, K+1]
    r_ok = np.concatenate([np.ones((m, 1), bool), c1.mask], axis=1)
    members = np.concatenate([rows[:, None], c0.neighbours], axis=1)               # [M, K+1] robot in slot of z_i
    member_ok = np.concatenate([np.ones((m, 1), bool), c0.mask], axis=1)
    out = np.full((m, k + 1, k + 1), k + 1, np.int64)
    for s in range(k + 1):  # slot loops, not robot loops
        r = r_of[:, s]
        for t in range(k + 1):
            q, q_ok = members[r, t], member_ok[r, t] & r_ok[:, s]                  # [M]
            for sp in range(k + 1):
                hit = q_ok & member_ok[:, sp] & (members[:, sp] == q) & (out[:, s, t] == k + 1)
                out[hit, s, t] = sp
    return out


def local_jacobian_t(A: np.ndarray, lam: np.ndarray, c0, c1, table: np.ndarray | None = None) -> np.ndarray:
    r"""(dz_i^+/dz_i)' lam_i for every robot: A [M, NX, n] (robot r's dx_r^+/dz_r), lam [M, n]
    (a vector on z_i^+) -> [M, n] (on z_i).

    Block (s, s') of dz_i^+/dz_i is dx_r^+/dx_q, r in slot s of z_i^+ (coupling ``c1``), q in slot
    s' of z_i (``c0``): the sum of A_r's blocks at the slots of z_r holding q (zero if none).
    """
    m, k = c0.neighbours.shape
    nx = A.shape[1]
    if table is None:
        table = slot_table(c0, c1)
    lam_b = lam.reshape(m, k + 1, nx)                                            # [M, K+1, NX]
    out = np.zeros((m, k + 2, nx))                                               # slot K+1 discards
    rows = np.arange(m)
    for s in range(k + 1):
        r = rows if s == 0 else c1.neighbours[:, s - 1]
        v = np.einsum("man,ma->mn", A[r], lam_b[:, s, :]).reshape(m, k + 1, nx)  # [M, K+1, NX]: A_r' lam, by slot of z_r
        for t in range(k + 1):
            out[rows, table[:, s, t]] += v[:, t, :]
    return out[:, :k + 1].reshape(m, -1)


class DSLCController(Controller):
    """Attacker-actor-critic learner (DSLC) or actor-critic learner (DRHRL, ``attacker=False``).

    See the module docstring for the mathematics.  The keyword options are the fields of
    :class:`DSLCSettings` (documented there, with their defaults); the validated settings are
    ``self.settings``.
    """

    name = "dslc"
    learns = True
    #: The ``policy`` option takes checked data as well as a path (:func:`policy_from_fields`): a
    #: sweep's job carries the data its driver read, and the worker reads no file.
    policy_data = True

    def __init__(self, **options):
        variant = self._variant(options.get("attacker", True) if isinstance(options.get("attacker", True), bool) else True)
        self._configure(build(DSLCSettings, options, f"controller.{variant}."))

    __init__.__signature__ = keyword_signature(DSLCSettings)

    def _configure(self, settings: DSLCSettings) -> None:
        super().__init__()
        self.settings = s = settings
        self.attacker = s.attacker
        self.name = self._variant(s.attacker)
        for f in fields(DSLCSettings):   # the settings as attributes (the learning code reads them)
            if f.name not in ("attacker", "learn", "policy"):
                setattr(self, f.name, getattr(s, f.name))
        self.learning = s.learn
        self.kernel_used, self.kernel_note = "reference", ""
        self._kernel = None
        self.policy_path = s.policy if isinstance(s.policy, str) else None   # data: no file
        self._policy = None
        if s.policy is not None:
            what = f"controller.{self.name}.policy"
            self._set_policy(s.policy if isinstance(s.policy, PolicyData) else load_policy(s.policy, what), what)
        self.problem = None

    @staticmethod
    def _variant(attacker: bool) -> str:
        return "dslc" if attacker else "drhrl"

    # ------------------------------------------------------------------ policies
    def _set_policy(self, data: PolicyData, what: str = "policy") -> None:
        if data.role == "attacker":
            # an attacker file's actor is all zero and its critic is the attacker's: no defence
            raise ConfigError(what, "holds an attacker only (role 'attacker', e.g. from train-attacker), not a defence "
                                    "to deploy; replay it with --attack learned --attack-policy")
        if data.critic_kind != self.critic:
            raise ConfigError(what, f"holds a {data.critic_kind} critic, the controller uses critic = {self.critic!r}; "
                                    f"set critic = {data.critic_kind!r} to deploy it")
        for kind in ("critic_features", "actor_features", "attacker_features"):
            if getattr(data, kind) != getattr(self, kind):
                raise ConfigError(what, f"was saved with {kind} = {getattr(data, kind)!r}, the controller uses "
                                        f"{getattr(self, kind)!r}; set the option to match")
        if self.critic == "costate" and data.feature_scale != self.feature_scale:
            raise ConfigError(what, f"was saved with feature_scale = {data.feature_scale!r}, the controller uses "
                                    f"{self.feature_scale!r}; set the option to match")
        self._policy = data

    def set_policy(self, data: PolicyData) -> None:
        """Start every later :meth:`reset` from the weights of ``data`` (a warm start: training
        over episodes carries the weights over this way)."""
        self._set_policy(data)
        self.policy_path = None

    def policy_data(self, **meta) -> PolicyData:
        """The current weights as a :class:`~workbench.policy.PolicyData` (``meta`` is merged in)."""
        return self._policy_data(self._current(), meta)

    def _current(self) -> tuple:
        """(W_c, W_s, W_a, b_c, b_s, b_a), the arrays themselves."""
        return self.Wc, self.Ws, self.Wa, self.bc, self.bs, self.ba

    def weights(self) -> dict[str, np.ndarray]:
        """Copies of the current weights: ``critic`` [M, F_c] (costate: [M, F_c, n]), ``actor``
        [M, F_s, NU], ``attacker`` [M, F_a, NU], and for the costate critic ``critic_bias`` [M, n],
        ``actor_bias``, ``attacker_bias`` [M, NU] (:class:`workbench.controller.Learner`)."""
        out = {"critic": np.array(self.Wc, float), "actor": np.array(self.Ws, float),
               "attacker": np.array(self.Wa, float)}
        if self.critic == "costate":
            out.update(critic_bias=np.array(self.bc, float), actor_bias=np.array(self.bs, float),
                       attacker_bias=np.array(self.ba, float))
        return out

    def weights_finite(self) -> bool:
        """Every weight finite, and no robot's learning stopped on a non-finite update."""
        return not self.learner_nonfinite and all(np.isfinite(w).all() for w in self._current())

    def initial_policy_data(self, **meta) -> PolicyData:
        """The weights the last :meth:`reset` started from (the ``frozen`` policy of this run)."""
        if self.problem is None:
            raise RuntimeError("initial_policy_data() needs a reset() problem")
        return self._policy_data(self._W0, {"initial": True, **meta})

    def _policy_data(self, W, meta) -> PolicyData:
        Wc, Ws, Wa, bc, bs, ba = W
        if self.problem is None:
            raise RuntimeError("policy_data() needs a reset() problem")
        p = self.problem
        versions = {}
        for pkg in ("dslc-workbench", "numpy", "casadi"):
            try:
                versions[pkg] = metadata.version(pkg)
            except metadata.PackageNotFoundError:
                versions[pkg] = "not installed"
        info = {"robot": p.robot_kind, "robots": p.robots, "slots": p.slots, "convention": p.convention,
                "preset": p.costs.preset,
                "reference": p.reference.kind, "step": p.timing.step, "horizon": p.timing.horizon,
                "iterations": self.iterations, "eta": [self.eta_c, self.eta_s, self.eta_a], "init": self.init_label,
                "terminal": self.terminal, "prediction": self.prediction, "critic": self.critic,
                "versions": versions}
        if self.critic == "costate":
            info.update(gamma=self.gamma, bias=self.bias, init_scale=self.init_scale)
            extra = dict(critic_kind="costate", feature_scale=self.feature_scale, critic_bias=np.array(bc, float),
                         actor_bias=np.array(bs, float), attacker_bias=np.array(ba, float))
        else:
            extra = {}
        info.update(meta)
        return PolicyData(self.name, p.task.kind, np.array(p.beta, float), p.neighbourhood_dim, self.critic_features,
                          self.actor_features, self.attacker_features, np.array(Wc, float), np.array(Ws, float),
                          np.array(Wa, float), info, **extra)

    @property
    def init_label(self) -> str:
        """The initialisation of the weights: the ``init`` name, or ``"policy"``."""
        return self.init if self._policy is None else "policy"

    def save(self, path) -> None:
        """Write the current weights to ``path`` (.npz, atomic, no pickle)."""
        self.policy_data().save(path)

    def load(self, path) -> None:
        """Use the weights saved at ``path`` (now if a problem is set, else at the next reset)."""
        self._set_policy(load_policy(path))
        self.policy_path = str(path)
        if self.problem is not None:
            self._weights_from_policy(self.problem.robots)

    def _weights_from_policy(self, m: int) -> None:
        data = self._policy
        check_policy_robot(data, self.problem, f"controller.{self.name}.policy")
        data.check_compatible(self.problem.neighbourhood_dim, f"controller.{self.name}.policy")
        idx = data.robot_map(m)
        self.Wc, self.Ws, self.Wa = data.critic[idx].copy(), data.actor[idx].copy(), data.attacker[idx].copy()
        self.bc, self.bs, self.ba = data.critic_bias[idx].copy(), data.actor_bias[idx].copy(), data.attacker_bias[idx].copy()
        if not self.attacker:
            self.Wa[:] = 0.0
            self.ba[:] = 0.0

    # ------------------------------------------------------------------ set-up
    def reset(self, problem, rng: np.random.Generator) -> None:
        from workbench.terminal_penalty import terminal_penalty

        self.problem = p = problem
        m, n = p.robots, p.neighbourhood_dim
        self.n, self.nx, self.nu = n, p.robot.NX, p.robot.NU
        nu = self.nu
        self.T, self.N = p.timing.step, p.timing.horizon_steps
        self.beta = np.asarray(p.beta, float)                                    # [M]
        self.box_s, self.box_a = p.limits.defence_box, p.limits.attack_box
        self.Q, self.R_s, self.R_a = p.Q, p.costs.R_s, p.costs.R_a
        self.R_s_inv, self.R_a_inv = np.linalg.inv(self.R_s), np.linalg.inv(self.R_a)
        # DRHRL knows nothing about the attack: its penalty (and certificate start) is beta = 0's.
        self.penalty = terminal_penalty(p if self.attacker else nominal_problem(p))
        self.P = self.penalty.P                                                  # [M, NX, NX]
        fc, fs, fa = (features.count(k, n) for k in (self.critic_features, self.actor_features, self.attacker_features))
        costate = self.critic == "costate"
        wc_shape = (m, fc, n) if costate else (m, fc)
        # biases: only the costate learner has them (zero-width critic bias for the value critic)
        self.bc, self.bs, self.ba = np.zeros((m, n if costate else 0)), np.zeros((m, nu)), np.zeros((m, nu))
        if self._policy is not None:
            self._weights_from_policy(m)
        elif self.init == "zeros":
            self.Wc, self.Ws, self.Wa = np.zeros(wc_shape), np.zeros((m, fs, nu)), np.zeros((m, fa, nu))
        elif self.init == "random":
            h = self.init_scale
            draw_bias = costate and self.bias
            self.Wc = rng.uniform(-h, h, wc_shape)
            if draw_bias:
                self.bc = rng.uniform(-h, h, (m, n))
            self.Ws = rng.uniform(-h, h, (m, fs, nu))
            if draw_bias:
                self.bs = rng.uniform(-h, h, (m, nu))
            self.Wa = rng.uniform(-h, h, (m, fa, nu)) if self.attacker else np.zeros((m, fa, nu))
            if draw_bias and self.attacker:
                self.ba = rng.uniform(-h, h, (m, nu))
        elif self.init == "nominal":
            self._init_nominal(m, n, fc, fs, fa)
        else:
            self._init_certificate(m, n, fc, fs, fa)
        if costate:
            self._P2 = self.P + np.swapaxes(self.P, 1, 2)                       # [M, NX, NX]: d(x'Px)/dx = (P + P')x
            self._costate_program = _costate_program(p.model, self.prediction, self.T)
            self._jac_tables: dict = {}
        self._W0 = tuple(w.copy() for w in self._current())
        self._param_cache: dict = {}
        self._lin_cache: dict = {}
        self._index_model()
        a, b = np.triu_indices(n)
        self._triu = (a, b, np.eye(n)[a], np.eye(n)[b])
        self._programs = _programs(p.model) if self.prediction == "model" else None
        self.stability_checks = 0
        self.stability_violations = 0
        self.learner_nonfinite = 0
        self.updates = 0
        self.retried = 0
        self.retries_exhausted = 0
        self.last_pass_xmax = math.nan
        self._j_start = None
        self._t_start = None
        self._frozen = np.zeros(m, bool)                                         # robots with non-finite weights
        self._select_kernel()
        self.last_td_rms = math.nan
        self.J_history: list[tuple[float, float, float]] = []

    def _select_kernel(self) -> None:
        """Use the compiled kernel if asked for and possible (see the ``kernel`` option)."""
        self._kernel, self.kernel_used, self.kernel_note = None, "reference", ""
        if self.kernel == "reference":
            return
        from solvers import dslc_kernel

        why = []
        if self.critic != "costate" and self.critic_features != "quadratic":
            why.append(f"critic_features={self.critic_features!r} (kernel: quadratic)")
        for kind in ("actor_features", "attacker_features"):
            if getattr(self, kind) not in dslc_kernel.FEATURE_CODES:
                why.append(f"{kind}={getattr(self, kind)!r} (kernel: tanh, linear)")
        if self.prediction != "model" or self.integrator != "euler":
            why.append(f"prediction={self.prediction!r}, integrator={self.integrator!r} (kernel: model, euler)")
        if not why:
            try:
                self._kernel = dslc_kernel.kernel_for(self.problem.model)
            except dslc_kernel.KernelUnavailable as exc:
                why.append(str(exc))
        if self._kernel is not None and self.critic == "costate":
            try:
                dslc_kernel.costate_function(self._kernel)
                dslc_kernel.costate_act_function(self._kernel)
            except (dslc_kernel.KernelUnavailable, AttributeError, OSError) as exc:
                why.append(str(exc))
                self._kernel = None
        if self._kernel is not None:
            self.kernel_used = "c"
            self.kernel_note = f"{self._kernel.variant}: {self._kernel.path}"
            m = self.problem.robots
            box_s, box_a = np.broadcast_to(self.box_s, self.nu), np.broadcast_to(self.box_a, self.nu)
            if self.critic == "costate":
                consts = (np.ascontiguousarray(self._P2, float), self.Q,
                          np.concatenate([np.ravel(self.R_s), np.ravel(self.R_a)]),
                          np.ascontiguousarray(np.broadcast_to(self.beta, m), float),
                          np.array([self.T, self.eta_c, self.eta_s, self.eta_a, self.gamma, self.feature_scale,
                                    *box_s, *box_a], float), self.attacker)
                linear = tuple(getattr(self, k) == "linear" for k in ("actor_features", "attacker_features",
                                                                      "critic_features"))
                self._kws = dslc_kernel.CostateWorkspace(m, self.problem.slots, self.N, consts, linear,
                                                         self.terminal == "penalty", self.bias,
                                                         track_bound=self.retries > 0, nx=self.nx, nu=self.nu)
                self._kcoupling, self._kparams = {}, {}
                self._kbox_s = np.ascontiguousarray(box_s, float)
                dslc_kernel.costate_act_function(self._kernel)
                return
            consts = (np.ascontiguousarray(self.P, float), np.ascontiguousarray(self.Q, float),
                      np.ascontiguousarray(np.concatenate([np.ravel(a) for a in (self.R_s, self.R_a, self.R_s_inv,
                                                                                 self.R_a_inv)]), float),
                      np.ascontiguousarray(np.broadcast_to(self.beta, m), float),
                      np.array([self.T, self.eta_c, self.eta_s, self.eta_a, *box_s, *box_a], float),
                      self.attacker)
            self._kws = dslc_kernel.Workspace(m, self.problem.slots, self.N, consts, self.actor_features,
                                              self.attacker_features, self.terminal == "penalty",
                                              track_bound=self.retries > 0, nx=self.nx, nu=self.nu)
            self._kphi = np.zeros((m, self.n))
            self._kphi_addr = self._kphi.ctypes.data
            self._kact = dslc_kernel.ActArgs(m, self.n, np.array(box_s, float), self.actor_features == "tanh")
            self._kaddress = dslc_kernel.address
            self._kcoupling: dict = {}
            self._kparams: dict = {}
            return
        self.kernel_note = "numpy reference (fallback): " + "; ".join(why)
        if self.kernel == "c":
            import warnings

            warnings.warn(f"controller.{self.name}.kernel = 'c' unavailable, using the numpy reference: {'; '.join(why)}",
                          RuntimeWarning, stacklevel=3)

    def _init_certificate(self, m, n, fc, fs, fa):
        pen = self.penalty
        nx, nu = self.nx, self.nu
        S = np.zeros((m, n, n))
        S[:, :nx, :nx] = self.P
        self.Wc = self._critic_weights_from_matrix(S, fc)
        K_s, K_a = pen.K_s, pen.K_a
        usable = (pen.feasible and K_s is not None and K_a is not None and K_s.shape == (m, nu, n)
                  and np.isfinite(K_s).all() and np.isfinite(K_a).all())
        if not usable:  # not a certificate: the best responses to the P that is returned
            _, B = self.problem.linearise(0.0)                                    # [M, NX, NU]
            BtP = np.einsum("mab,mac->mbc", B, self.P)                            # [M, NU, NX]
            K_s, K_a = np.zeros((m, nu, n)), np.zeros((m, nu, n))
            K_s[:, :, :nx] = -np.einsum("ab,mbc->mac", self.R_s_inv, BtP)
            K_a[:, :, :nx] = np.einsum("ab,mbc->mac", self.R_a_inv, BtP)
        self.Ws = self._policy_weights_from_gain(K_s, self.actor_features, fs)
        self.Wa = (self._policy_weights_from_gain(K_a, self.attacker_features, fa)
                   if self.attacker else np.zeros((m, fa, nu)))

    def _init_nominal(self, m, n, fc, fs, fa):
        from workbench.riccati import local_lqr

        nx, nu = self.nx, self.nu
        A_n, B = self.problem.linearise(0.0)                                      # [M, NX, n], [M, NX, NU]
        P0, K0 = local_lqr(A_n, B, self.problem.costs.Q_block, self.R_s)          # [M, NX, NX], [M, NU, NX]
        S = np.zeros((m, n, n))
        S[:, :nx, :nx] = P0
        self.Wc = self._critic_weights_from_matrix(S, fc)
        K_s, K_a = np.zeros((m, nu, n)), np.zeros((m, nu, n))
        K_s[:, :, :nx] = -K0
        K_a[:, :, :nx] = np.einsum("ab,mcb,mcd->mad", self.R_a_inv, B, P0)        # R_a^-1 B' P0
        self.Ws = self._policy_weights_from_gain(K_s, self.actor_features, fs)
        self.Wa = (self._policy_weights_from_gain(K_a, self.attacker_features, fa)
                   if self.attacker else np.zeros((m, fa, nu)))

    def _critic_weights_from_matrix(self, S, fc):
        if self.critic == "costate":  # lambda = 2 S z near the origin: W_c = 2 s S' (tanh(z/s) ~ z/s)
            s = self.feature_scale if self.critic_features == "tanh" else 1.0
            return 2.0 * s * np.swapaxes(S, 1, 2)                                 # [M, n, n]
        if self.critic_features == "quadratic":
            return quadratic_weights(S)
        return np.zeros((S.shape[0], fc))  # no exact representation: start from zero

    def _policy_weights_from_gain(self, K, kind, count):
        """Weights [M, F, NU] with W' phi(x_N) ~ K x_N near the origin (K [M, NU, n]; quadratic
        features cannot represent a linear law: zeros).  The costate learner's tanh features are
        tanh(x_N / s): W = s K'."""
        W = np.zeros((K.shape[0], count, K.shape[1]))
        if kind in ("tanh", "linear"):
            s = self.feature_scale if (kind == "tanh" and self.critic == "costate") else 1.0
            W[:, :K.shape[2], :] = s * np.swapaxes(K, 1, 2)
        return W

    # ------------------------------------------------------------------ model over the window
    def _index_model(self) -> None:
        """Keys (phase, v_r, omega_r) of every step of the run's time grid, sampled once."""
        p = self.problem
        steps = p.timing.n_control * p.timing.control_steps + self.N + 1
        times = np.arange(steps + 1) * self.T
        ref = p.reference.sample(times)
        phases = [c for _, c in p.phases]
        self._grid_keys = [(id(p.coupling(t)), float(v), float(w))
                           for t, v, w in zip(times, ref.q[:, 3], ref.yaw_rate)]
        self._phase_by_id = {id(c): c for c in phases}

    def _at(self, t: float):
        """(coupling, params [M, 2K+3]) at time t; one params array per distinct key."""
        idx = int(round(t / self.T))
        if abs(idx * self.T - t) < 1e-9 and 0 <= idx < len(self._grid_keys):
            key = self._grid_keys[idx]
        else:
            ref = self.problem.reference.sample(t)
            key = (id(self.problem.coupling(t)), float(ref.q[3]), float(ref.yaw_rate))
        hit = self._param_cache.get(key)
        if hit is None:
            if len(self._param_cache) > 64:
                self._param_cache.clear()
            hit = (self.problem.coupling(t), self.problem.model_parameters(t))
            self._param_cache[key] = hit
        return hit

    def _linear(self, params):
        key = params.tobytes()
        hit = self._lin_cache.get(key)
        if hit is None:
            unique, inverse = np.unique(params, axis=0, return_inverse=True)
            A, B = self.problem.model.linearise(unique)
            inverse = inverse.ravel()
            if len(self._lin_cache) > 16:
                self._lin_cache.clear()
            hit = (A[inverse], B[inverse])
            self._lin_cache[key] = hit
        return hit

    def _xdot_g(self, x_n, u, params, need_g):
        """dx/dt [M, NX] (and g [M, NX, NU] if ``need_g``) under the prediction model."""
        if self.prediction == "linear":
            A, B = self._linear(params)
            return np.einsum("man,mn->ma", A, x_n) + np.einsum("mab,mb->ma", B, u), B
        if self._programs is None:
            model = self.problem.model
            return model.xdot(x_n, u, params), (model.g(x_n, params) if need_g else None)
        if need_g:
            xdot, g = self._programs[1](x_n, u, params)
            return xdot, g.reshape(-1, self.nu, self.nx).transpose(0, 2, 1)
        return self._programs[0](x_n, u, params)[0], None

    def _step(self, x, x_n, u, coupling, params):
        """x(t + T) [M, NX] from x(t) with u held, and g(x_N(t)) [M, NX, NU]."""
        T = self.T
        k1, g = self._xdot_g(x_n, u, params, True)
        if self.integrator == "euler":
            return x + T * k1, g
        k2 = self._xdot_g(coupling.gather(x + 0.5 * T * k1), u, params, False)[0]
        k3 = self._xdot_g(coupling.gather(x + 0.5 * T * k2), u, params, False)[0]
        k4 = self._xdot_g(coupling.gather(x + T * k3), u, params, False)[0]
        return x + (T / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), g

    # ------------------------------------------------------------------ policies (batched)
    @staticmethod
    def _outputs(kind, W, x_n):
        phi = features.evaluate(kind, x_n)                                        # [M, F]
        return phi, np.matmul(phi[:, None, :], W)[:, 0, :]                        # [M, NU]

    @staticmethod
    def _quad(x, S):
        """x' S x for every row: x [M, a], S [a, a] -> [M]."""
        return np.sum((x @ S) * x, axis=1)

    def _critic_gradient(self, x_n):
        """grad of W_c' phi_c(x_N) wrt x_N [M, n] (quadratic: two one-hot products, no [M, n, n])."""
        if self.critic_features != "quadratic":
            return features.value_gradient(self.critic_features, self.Wc, x_n)
        a, b, Ea, Eb = self._triu
        return (self.Wc * x_n[:, b]) @ Ea + (self.Wc * x_n[:, a]) @ Eb

    # ------------------------------------------------------------------ learning
    def _kernel_step(self, t: float):
        """((neighbours int64, mask float, params float) addresses, C-contiguous, at time t;
        the objects that own them, to be held while the addresses are used).

        Cached by array identity (the arrays are kept alive with their address): ``ndarray.ctypes``
        costs ~1-2 us, three per step.
        """
        coupling, params = self._at(t)
        hit = self._kcoupling.get(id(coupling))
        if hit is None:
            nb, mask = np.ascontiguousarray(coupling.neighbours, np.int64), np.ascontiguousarray(coupling.mask, float)
            hit = (coupling, nb, mask, nb.ctypes.data, mask.ctypes.data)
            self._kcoupling[id(coupling)] = hit
        par = self._kparams.get(id(params))
        if par is None:
            held = np.ascontiguousarray(params, float)   # params itself when already so
            if held.shape != (self.problem.robots, 2 * self.problem.slots + 3):
                raise ValueError(f"model parameters of shape {held.shape}, the kernel reads [M, 2K + 3]")
            if len(self._kparams) > 64:
                self._kparams.clear()
            par = self._kparams[id(params)] = (params, held, held.ctypes.data)
        return (hit[3], hit[4], par[2]), (hit, par)

    def _learning_pass_kernel(self, t0: float, x0: np.ndarray) -> None:
        # The arrays behind the addresses are held for the whole pass: the caches may be
        # cleared (more than 64 keys) while the steps are being collected.
        held = [self._kernel_step(t0 + k * self.T) for k in range(self.N + 1)]
        steps = [h[0] for h in held]
        # Updated in place when already C-contiguous float64 (no copy; the numpy path rebinds).
        Wc, Ws, Wa = (np.ascontiguousarray(w, float) for w in (self.Wc, self.Ws, self.Wa))
        from solvers.dslc_kernel import learning_pass

        td_sq = learning_pass(self._kernel, self._kws, np.ascontiguousarray(x0, float), steps, Wc, Ws, Wa)
        self.Wc, self.Ws, self.Wa = Wc, Ws, Wa
        self.updates += self.N
        self.last_td_rms = math.sqrt(td_sq / self.N)
        self.last_pass_xmax = float(self._kws.xmax[0]) if self.retries > 0 else math.nan

    def _costate_pass_kernel(self, t0: float, x0: np.ndarray) -> None:
        held = [self._kernel_step(t0 + k * self.T) for k in range(self.N + 1)]
        couplings = [self._at(t0 + k * self.T)[0] for k in range(self.N + 1)]
        tables = [self._jacobian_weights(couplings[k], couplings[min(k + 1, self.N)]) for k in range(self.N + 1)]
        steps = [(*h[0], tab.ctypes.data) for h, tab in zip(held, tables)]
        weights = [np.ascontiguousarray(w, float) for w in self._current()]
        from solvers.dslc_kernel import costate_pass

        td_sq = costate_pass(self._kernel, self._kws, np.ascontiguousarray(x0, float), steps, weights)
        self.Wc, self.Ws, self.Wa, self.bc, self.bs, self.ba = weights
        self.updates += self.N
        self.last_td_rms = math.sqrt(td_sq / self.N)
        self.last_pass_xmax = float(self._kws.xmax[0]) if self.retries > 0 else math.nan

    def learning_pass(self, t0: float, x0: np.ndarray) -> None:
        """One forward-in-time pass over [t0, t0 + t_p] from the team state x0 [M, NX]."""
        if self.critic == "costate":
            return self._costate_pass_kernel(t0, x0) if self._kernel is not None else self._costate_pass(t0, x0)
        if self._kernel is not None:
            return self._learning_pass_kernel(t0, x0)
        T, N, beta = self.T, self.N, self.beta
        x = np.array(x0, float)
        coupling, params = self._at(t0)
        x_n = coupling.gather(x)                                                  # [M, n]
        td_sq = 0.0
        phi_c = None
        track = self.retries > 0
        xmax = 0.0
        for k in range(N):  # horizon steps
            t = t0 + k * T
            phi_s, us_raw = self._outputs(self.actor_features, self.Ws, x_n)
            us = np.clip(us_raw, -self.box_s, self.box_s)                          # [M, NU]
            if self.attacker:
                phi_a, ua_raw = self._outputs(self.attacker_features, self.Wa, x_n)
                ua = np.clip(ua_raw, -self.box_a, self.box_a)                      # [M, NU]
                u = us + beta[:, None] * ua                                        # expected input
            else:
                u = us
            x_next, g = self._step(x, x_n, u, coupling, params)                    # [M, NX], [M, NX, NU]
            if track:
                v = float(np.abs(x_next).max())
                if not v <= xmax:
                    xmax = v if v == v else math.inf  # NaN leaves every bound
            coupling_next, params_next = self._at(t + T)
            x_n_next = coupling_next.gather(x_next)                                # [M, n]
            # 1. integral reward over [t, t + T]
            rho = 0.5 * T * (self._quad(x_n, self.Q) + self._quad(x_n_next, self.Q)) + T * self._quad(us, self.R_s)
            if self.attacker:
                rho -= T * beta * self._quad(ua, self.R_a)
            # 2. critic
            if phi_c is None:
                phi_c = features.evaluate(self.critic_features, x_n)               # [M, F_c]
            if k == N - 1 and self.terminal == "penalty":
                sigma, phi_c_next = -phi_c, None
                rho = rho + np.sum(np.matmul(self.P, x_next[:, :, None])[:, :, 0] * x_next, axis=1)
            else:
                phi_c_next = features.evaluate(self.critic_features, x_n_next)     # reused at step k + 1
                sigma = phi_c_next - phi_c
            zeta = rho + np.sum(sigma * self.Wc, axis=1)                            # [M]
            norm = (1.0 + np.sum(sigma * sigma, axis=1)) ** 2
            self.Wc = self.Wc - self.eta_c * sigma * (zeta / norm)[:, None]
            td_sq += float(np.mean(zeta**2))
            # 3. targets from the critics of every robot that has i in its neighbourhood
            grad = self._critic_gradient(x_n)                                      # [M, n]
            G = neighbour_sum(grad, coupling)                                      # [M, NX]
            gG = np.matmul(G[:, None, :], g)[:, 0, :]                              # [M, NU] = g_i' G_i
            target_s = np.clip(-0.5 * gG @ self.R_s_inv.T, -self.box_s, self.box_s)
            # 4. actor and attacker
            self.Ws = self.Ws + self.eta_s * phi_s[:, :, None] * (target_s - us_raw)[:, None, :]
            if self.attacker:
                target_a = np.clip(0.5 * gG @ self.R_a_inv.T, -self.box_a, self.box_a)
                self.Wa = self.Wa + self.eta_a * phi_a[:, :, None] * (target_a - ua_raw)[:, None, :]
            x, x_n, coupling, params, phi_c = x_next, x_n_next, coupling_next, params_next, phi_c_next
        self.updates += N
        self.last_td_rms = math.sqrt(td_sq / N)
        self.last_pass_xmax = xmax if track else math.nan

    # ------------------------------------------------------------------ the costate learner
    def _features(self, kind, z):
        """phi(z) [M, F] with the costate learner's feature scale."""
        return features.evaluate(kind, z, self.feature_scale)

    def _costate(self, z: np.ndarray) -> np.ndarray:
        """lambda(z) = W_c' phi_c(z) + b_c for every robot [M, n]."""
        phi = self._features(self.critic_features, z)                             # [M, F_c]
        return np.matmul(phi[:, None, :], self.Wc)[:, 0, :] + self.bc             # [M, n]

    def _jacobian_table(self, c0, c1):
        key = (id(c0), id(c1))
        hit = self._jac_tables.get(key)
        if hit is None:
            if len(self._jac_tables) > 64:
                self._jac_tables.clear()
            hit = self._jac_tables[key] = (c0, c1, slot_table(c0, c1))  # couplings held: ids stay theirs
        return hit[2]

    def _jacobian_weights(self, c0, c1) -> np.ndarray:
        """The kernel's form of :func:`slot_table`: blocked one-hot weights [nblk, (K+1)^3, BLOCK]
        (entry (s, t, d) = 1 where the table sends slot (s, t) to slot d of z_i)."""
        key = ("w", id(c0), id(c1))
        hit = self._jac_tables.get(key)
        if hit is None:
            from solvers.dslc_kernel import BLOCK, blocked

            table = self._jacobian_table(c0, c1)                                     # [M, K+1, K+1]
            m, k1 = table.shape[0], table.shape[1]
            onehot = (table[:, :, :, None] == np.arange(k1)).astype(float)          # [M, K+1, K+1, K+1]
            nblk = -(-m // BLOCK)
            hit = self._jac_tables[key] = (c0, c1, blocked(onehot.reshape(m, -1), nblk))
        return hit[2]

    def costate_terms(self, x: np.ndarray, coupling, params, coupling_next, params_next, last: bool) -> dict:
        """Every quantity of one costate prediction step from the team state x [M, NX] with the
        current weights (no update): inputs, prediction, Jacobians, lambda^+, G^+, the input
        gradients of the Hamiltonian and the critic's target (module docstring, steps 1-5)."""
        beta = self.beta
        z = coupling.gather(x)                                                   # [M, n]
        phi_s = self._features(self.actor_features, z)                           # [M, F_s]
        us_raw = np.matmul(phi_s[:, None, :], self.Ws)[:, 0, :] + self.bs        # [M, NU]
        us = np.clip(us_raw, -self.box_s, self.box_s)
        out = {"z": z, "phi_s": phi_s, "us": us}
        u = us
        if self.attacker:
            phi_a = self._features(self.attacker_features, z)                    # [M, F_a]
            ua = np.clip(np.matmul(phi_a[:, None, :], self.Wa)[:, 0, :] + self.ba, -self.box_a, self.box_a)
            u = us + beta[:, None] * ua                                          # expected input
            out.update(phi_a=phi_a, ua=ua)
        x_next, A, B = self._costate_program(z, u, params)                       # [M, NX], [M, NX, n], [M, NX, NU]
        z_next = coupling_next.gather(x_next)                                    # [M, n]
        if last and self.terminal == "penalty":
            lam_next = np.zeros_like(z_next)
            lam_next[:, :self.nx] = np.einsum("mab,mb->ma", self._P2, x_next)    # grad of x' P x, own block
        else:
            lam_next = self._costate(z_next)                                     # [M, n]
        G = neighbour_sum(lam_next, coupling_next)                               # [M, NX]
        BG = np.einsum("man,ma->mn", B, G)                                       # [M, NU] = B_i' G_i
        g = self.gamma
        dH_s = 2.0 * us @ self.R_s.T + g * BG
        if self.attacker:
            out["dH_a"] = beta[:, None] * (g * BG - 2.0 * out["ua"] @ self.R_a.T)
        table = self._jacobian_table(coupling, coupling_next)
        target = 2.0 * z @ self.Q.T + g * local_jacobian_t(A, lam_next, coupling, coupling_next, table)
        out.update(u=u, x_next=x_next, A=A, B=B, z_next=z_next, lam_next=lam_next, G=G, dH_s=dH_s, target=target)
        return out

    def _costate_pass(self, t0: float, x0: np.ndarray) -> None:
        T, N = self.T, self.N
        x = np.array(x0, float)
        coupling, params = self._at(t0)
        td_sq = 0.0
        track = self.retries > 0
        xmax = 0.0
        for k in range(N):  # horizon steps
            coupling_next, params_next = self._at(t0 + (k + 1) * T)
            o = self.costate_terms(x, coupling, params, coupling_next, params_next, k == N - 1)
            if track:
                v = float(np.abs(o["x_next"]).max())
                if not v <= xmax:
                    xmax = v if v == v else math.inf  # NaN leaves every bound
            phi_c = self._features(self.critic_features, o["z"])                 # [M, F_c]
            e = np.matmul(phi_c[:, None, :], self.Wc)[:, 0, :] + self.bc - o["target"]   # [M, n]
            # every update with the weights from before the step
            dH_s = o["dH_s"]
            self.Ws = self.Ws - self.eta_s * o["phi_s"][:, :, None] * dH_s[:, None, :]
            if self.attacker:
                dH_a = o["dH_a"]
                self.Wa = self.Wa + self.eta_a * o["phi_a"][:, :, None] * dH_a[:, None, :]
            self.Wc = self.Wc - self.eta_c * phi_c[:, :, None] * e[:, None, :]
            if self.bias:
                self.bs = self.bs - self.eta_s * dH_s
                if self.attacker:
                    self.ba = self.ba + self.eta_a * dH_a
                self.bc = self.bc - self.eta_c * e
            td_sq += float(np.mean(np.sum(e * e, axis=1)))
            x, coupling, params = o["x_next"], coupling_next, params_next
        self.updates += N
        self.last_td_rms = math.sqrt(td_sq / N)
        self.last_pass_xmax = xmax if track else math.nan

    def _policy_out(self, kind, W, b, box, x_n):
        """clip(W' phi(x_N) + b) [M, NU] of either learner (the value learner: b = 0, s = 1, no bias added)."""
        if self.critic == "costate":
            phi = self._features(kind, x_n)
            return np.clip(np.matmul(phi[:, None, :], W)[:, 0, :] + b, -box, box)
        _, u = self._outputs(kind, W, x_n)
        return np.clip(u, -box, box)

    def _check_finite(self) -> None:
        # Fast path: one sum per array (NaN and inf propagate); the per-robot test below costs
        # ~0.2 ms at M = 1000 and runs only if a sum is not finite (a NaN or inf, or overflow).
        arrays = self._current()
        if all(math.isfinite(float(w.sum())) for w in arrays):
            return
        ok = np.ones(self.problem.robots, bool)                                    # [M]
        for w in arrays:
            ok &= np.isfinite(w.reshape(w.shape[0], -1)).all(axis=1)
        bad = ~ok & ~self._frozen
        if bad.any():
            self.learner_nonfinite += int(bad.sum())
            self._frozen |= bad

    # ------------------------------------------------------------------ control
    def act(self, obs: Observation) -> np.ndarray:
        if self.learning and not self._frozen.any():
            for _ in range(self.iterations):
                self.learning_pass(obs.t, obs.x)
                for _ in range(self.retries):  # the authors' retry rule (0 by default: no check)
                    if self.last_pass_xmax <= self.retry_bound:
                        break
                    self.retried += 1
                    self.learning_pass(obs.t, obs.x)
                else:
                    if self.retries and not self.last_pass_xmax <= self.retry_bound:
                        self.retries_exhausted += 1
            self._check_finite()
        J = None
        if self.critic == "costate":
            x_n = obs.x_n
            if self._kernel is not None and x_n.shape == (self.problem.robots, self.n):
                from solvers.dslc_kernel import costate_act

                x_n = x_n if x_n.flags.c_contiguous and x_n.dtype == np.float64 else np.ascontiguousarray(x_n, float)
                self.Wc, self.Ws, self.bc, self.bs = (w if w.flags.c_contiguous else np.ascontiguousarray(w, float)
                                                      for w in (self.Wc, self.Ws, self.bc, self.bs))
                us, J = costate_act(self._kernel, x_n, (self.Wc, self.Ws, self.bc, self.bs), self._kbox_s,
                                    self.feature_scale, (self.actor_features == "linear",
                                                         self.critic_features == "linear"))
            else:
                us = self._policy_out(self.actor_features, self.Ws, self.bs, self.box_s, x_n)   # [M, NU]
        elif self._kernel is not None:
            x_n = obs.x_n if obs.x_n.flags.c_contiguous and obs.x_n.dtype == np.float64 else np.ascontiguousarray(obs.x_n, float)
            if x_n.shape == self._kphi.shape:
                us, J = self._act_kernel(x_n)
            else:  # an observation of another shape: the reference path raises the usual error
                _, us = self._outputs(self.actor_features, self.Ws, obs.x_n)
                us = np.clip(us, -self.box_s, self.box_s)
        else:
            _, us = self._outputs(self.actor_features, self.Ws, obs.x_n)
            us = np.clip(us, -self.box_s, self.box_s)                              # [M, NU]
        if self._frozen.any():
            us[self._frozen] = np.nan  # the simulator marks the run diverged
        self._stability(obs, J)
        return us

    def _act_kernel(self, x_n: np.ndarray) -> tuple[np.ndarray, float]:
        """(u_s [M, NU], J) of the compiled kernel at x_n (C-contiguous float64 [M, n]).

        Addresses of the persistent arrays are cached, ``ndarray.ctypes.data`` costs ~2 us each
        (~20% of the call at M = 1000): the weights' until they are rebound (reset, load).
        """
        act, address = self._kact, self._kaddress
        bound_s, bound_c = act.bound
        if self.Ws is not bound_s or self.Wc is not bound_c:
            self.Ws, self.Wc = np.ascontiguousarray(self.Ws, float), np.ascontiguousarray(self.Wc, float)
            act.bind(self.Ws, self.Wc)
        us = np.empty((x_n.shape[0], self.nu))
        x_addr = phi_addr = address(x_n)
        if self.actor_features == "tanh" and not self._kernel.tanh_in_c:  # else the kernel computes them itself
            phi_addr = self._kphi_addr
            np.tanh(x_n, out=self._kphi)
        return us, act(self._kernel, x_addr, phi_addr, address(us))

    def _stability(self, obs: Observation, J: float | None = None) -> None:
        if J is None:
            J = float(np.sum(self.critic_value(obs.x_n)))
        if self._j_start is None:
            self._j_start, self._t_start = J, obs.t
        bound = (self.stability_margin * max(self._j_start, 0.0) * math.exp(-self.stability_rate * (obs.t - self._t_start))
                 + self.stability_floor * self.problem.robots)
        self.stability_checks += 1
        if not J <= bound:  # NaN counts as a violation
            self.stability_violations += 1
        self.J_history.append((obs.t, J, bound))

    def feedback(self, obs: Observation) -> np.ndarray | None:
        """clip(W_s' phi_s(x_N)) at ``obs`` with the current weights (no learning, no counters);
        ``None`` while the controller learns online (its policy then depends on its history)."""
        if self.learning:
            return None
        return self._policy_out(self.actor_features, self.Ws, self.bs, self.box_s, obs.x_n)

    def attack_action(self, x_n: np.ndarray) -> np.ndarray:
        """The learned attacker's input clip(W_a' phi_a(x_N) + b_a) [M, NU] (zeros for DRHRL)."""
        return self._policy_out(self.attacker_features, self.Wa, self.ba, self.box_a, x_n)

    def critic_value(self, x_n: np.ndarray) -> np.ndarray:
        """J_i(x_{N_i}) for every robot [M]; the costate critic: 1/2 x_N' lambda_i(x_N) (the value
        of a linear costate 2 S x_N)."""
        if self.critic == "costate":
            return 0.5 * np.einsum("mn,mn->m", x_n, self._costate(x_n))
        return np.einsum("mf,mf->m", features.evaluate(self.critic_features, x_n), self.Wc)

    # ------------------------------------------------------------------ records
    def drift(self) -> dict[str, float]:
        """Relative weight drift since :meth:`reset` (module docstring): critic, actor and, for
        DSLC, attacker."""
        W0c, W0s, W0a, b0c, b0s, b0a = self._W0
        costate = self.critic == "costate"
        # biases included (the value learner has none: its weights alone, as before)
        both = lambda w, b: np.concatenate([np.ravel(w), np.ravel(b)]) if costate else w  # noqa: E731
        out = {"drift_actor": relative_drift(both(W0s, b0s), both(self.Ws, self.bs)),
               "drift_critic": relative_drift(both(W0c, b0c), both(self.Wc, self.bc))}
        if self.attacker:
            out["drift_attacker"] = relative_drift(both(W0a, b0a), both(self.Wa, self.ba))
        return out

    def summary(self) -> dict[str, float]:
        out = {"init": self.init_label, "critic": self.critic, "stability_violations": self.stability_violations,
               "stability_checks": self.stability_checks, "learner_nonfinite": self.learner_nonfinite,
               "learning_updates": self.updates, "critic_td_rms": self.last_td_rms}
        if self.problem is not None:
            out.update(self.drift())
        if self.retries:
            out.update(learning_retries=self.retried, retries_exhausted=self.retries_exhausted)
        return out

    def manifest(self) -> dict:
        out = {"variant": self.name, "attacker": self.attacker, "iterations": self.iterations,
               "eta_c": self.eta_c, "eta_s": self.eta_s, "eta_a": self.eta_a,
               "critic": self.critic, "gamma": self.gamma, "feature_scale": self.feature_scale, "bias": self.bias,
               "init_scale": self.init_scale,
               "ignored": ([] if self.critic == "costate" else ["gamma", "feature_scale", "bias"]),
               "features": {"critic": self.critic_features, "actor": self.actor_features,
                            "attacker": self.attacker_features},
               "learn": self.learning, "init": self.init_label,
               "policy": self.policy_path, "terminal": self.terminal, "prediction": self.prediction,
               "integrator": self.integrator, "retries": self.retries, "retry_bound": self.retry_bound,
               "kernel": kernel_manifest(self.kernel, self.kernel_used, self.kernel_note),
               "update_discretisation": "one update per T, gain = learning rate",
               "expected_dynamics": "f + g (u_s + beta u_a), cost - beta |u_a|^2_Ra",
               "cost": ("per-step sum z'Qz + u_s'R_s u_s - beta u_a'R_a u_a, discount gamma"
                        if self.critic == "costate" else "integral (trapezoid), no discount"),
               "stability_bound": {"kappa": self.stability_margin, "lambda": self.stability_rate,
                                   "floor_per_robot": self.stability_floor}}
        if self.problem is not None:
            pen = self.penalty
            out["terminal_penalty"] = {"source": "workbench.terminal_penalty.terminal_penalty",
                                       "problem": "the run's" if self.attacker else "beta = 0 (DRHRL knows no attack)",
                                       "used": self.terminal == "penalty", "feasible": bool(pen.feasible),
                                       "reason": pen.reason, "note": pen.note}
        return out


class FrozenController(DSLCController):
    """The learner's initial policy, never updated (registry name ``frozen``).

    The same initialisations (``init``, ``policy``) and features as :class:`DSLCController`;
    ``attacker`` chooses whose initial policy: DSLC's (True, default, so that ``frozen`` is
    bit-identical to ``dslc`` with ``learn=False``) or DRHRL's (False: the beta = 0 certificate).
    Learning options do not exist here; :meth:`learn` cannot switch learning on.
    """

    name = "frozen"
    learns = False

    def __init__(self, **options):
        self._configure(build(DSLCSettings, options, "controller.frozen.", allowed=FROZEN_OPTIONS, learn=False))

    __init__.__signature__ = keyword_signature(DSLCSettings, FROZEN_OPTIONS)

    @staticmethod
    def _variant(attacker: bool) -> str:
        return "frozen"
