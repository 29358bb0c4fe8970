r"""Best-response attacker: the paper's attacker network trained against a fixed defender.

A robust controller is judged by the worst attack it concedes, so each defender should meet an
attacker trained against it, not only the attackers transferred from elsewhere. This module
learns that attack for any defender, in the paper's parametrisation. Only the attacker and its
own critic learn. The defender is whatever the caller hands in, and nothing here changes it.

Parametrisation (per robot i, all robots stacked on a leading axis)
-------------------------------------------------------------------
.. math::

    u_{a,i} = \mathrm{clip}_{U_a}(W_{a,i}^\top \varphi_a(x_{N_i})),\qquad
    \hat V_i = W_{c,i}^\top \varphi_c(x_{N_i}),

with ``W_a [M, F_a, 2]`` and ``W_c [M, F_c]``. The attacker uses ``tanh`` features by default;
they are bounded, as the paper's convergence proof assumes bounded policies. The critic uses
quadratic monomials: the value of the linearised problem is a quadratic form, so this critic can
represent it exactly. A saved attacker replays through
:class:`workbench.attacks.LearnedAttack`, which computes the same ``W_a' phi_a(x_N)``; the
simulator applies the same clip.

The attacker's problem
----------------------
The defender is fixed, so the attacker faces a single-player optimal-control problem. It
maximises the defender's expected cost under the Bernoulli activation:

.. math::

    \max_{u_a}\; \int \|x_{N_i}\|_{Q_i}^2 + \|u_{s,i}\|_{R_s}^2 - \beta_i \|u_{a,i}\|_{R_a}^2\,d\tau,
    \qquad \dot x_i = f_i(x_{N_i}) + g_i(x_i)\,(u_{s,i} + \beta_i u_{a,i}).

Here :math:`u_{s,i}` is the defender's input, predicted as described below, and
:math:`\beta_i u_{a,i}` and :math:`\beta_i` are the expectations of the Bernoulli terms. The
Hamiltonian is concave in :math:`u_{a,i}`. Its maximiser is
:math:`\tfrac12 R_a^{-1} g_i^\top G_i` for any :math:`\beta_i > 0`, because beta multiplies
both the gain and the penalty. For diagonal :math:`R_a` the Hamiltonian is separable in the
channels, so the clipped stationary point is the exact box-constrained maximiser.

Learning: forward in time over the prediction window, like the paper's Algorithm 1
----------------------------------------------------------------------------------
At every control time :math:`t_0`, once the defender has acted, the learner makes
``iterations`` passes over :math:`[t_0, t_0 + t_p]`, which is :math:`N = t_p / T` steps. Each
pass runs on the controller-side error model ``problem.model``, with one forward-Euler step per
T as in ``solvers/dslc.py``. The whole team is predicted together, with the model parameters of
the reference's future. ``model = "linear"`` uses the linearisation instead; the known-answer
test needs it. Per step k:

1. The defender prediction :math:`u_{s,k}` (described below) is clipped to the defence box.
   The attack is :math:`u_{a,k} = \mathrm{clip}(W_a^\top\varphi_a(x_{N,k}))`. The expected
   input is :math:`u_{s,k} + \beta u_{a,k}`, and it gives the predicted :math:`x_{k+1}`.
2. Integral reward:
   :math:`\rho = \tfrac T2(\|x_{N,k}\|_Q^2 + \|x_{N,k+1}\|_Q^2) + T(\|u_s\|_{R_s}^2 - \beta\|u_a\|_{R_a}^2)`.
3. Critic. The TD error is
   :math:`\zeta = \rho + W_c^\top(\varphi_c(x_{N,k+1}) - \varphi_c(x_{N,k}))`, and the
   normalised step is :math:`W_c \leftarrow W_c - \eta_c\sigma\zeta/(1 + \sigma^\top\sigma)^2`
   with :math:`\sigma = \Delta\varphi_c`. The last step of the window bootstraps with the
   critic, as in infinite-horizon integral RL. There is no terminal penalty: the game's LMI
   penalty belongs to the min-max, not to the problem against a fixed defender. With the
   bootstrap, the critic's fixed point on the linearised problem is a Riccati solution (the
   known answer of the tests).
4. Targets come from the updated critics of every robot whose value depends on :math:`x_i`:
   :math:`G_i = \sum_{j\in\bar N_i} \partial\hat V_j/\partial x_i` (:func:`workbench.graph.neighbour_sum`), and
   :math:`\rho^d_{a,i} = \mathrm{clip}_{U_a}(\tfrac12 R_a^{-1} g_i^\top G_i)`.
5. Attacker. The regression works on the clipped output, which is the input the attacker
   actually applies:
   :math:`W_a \leftarrow W_a + \eta_a\varphi_a(\rho^d_a - \mathrm{clip}(W_a^\top\varphi_a))^\top`.
   An output saturated on the side its target asks for is then left alone. ``solvers/dslc.py``
   instead regresses the unclipped output onto the clipped target. That pulls a saturated
   attacker back to the edge of the box, so it weakens wherever the state is smaller than
   where it learned.

Each update is applied once per T, with the learning rate as the gain of one update, as in
``solvers/dslc.py``. The attack applied to the plant at :math:`t_0` is the updated attacker at
the measured state; the simulator holds it over :math:`t_c`.

Predicting the defender over the window (``prediction``)
---------------------------------------------------------
* ``feedback`` evaluates the defender's state-feedback law, :meth:`Controller.feedback`, at the
  predicted states. A best response may know the policy it attacks.
* ``hold`` holds the defender's input just applied at :math:`t_0` over the window.
* ``fitted`` holds the input just applied and adds a linear response to the predicted deviation,
  clipped to the defence box: :math:`u_s(x_N) = \mathrm{clip}(u_s(t_0) + K_i^\top (x_N - x_N(t_0)))`.
  :math:`K_i` is the state part of :math:`\Theta_i` (all rows but the last), a recursive
  least-squares fit of :math:`u_{s,i} \approx [x_{N_i}, 1]\Theta_i` over the measured states and
  the applied inputs, per robot, with forgetting factor ``forgetting`` per control step,
  updated at the start of every window (the sample of :math:`t_0` included) before it is used.
  The fit starts from a ridge prior :math:`\Theta = 0`, :math:`P = 100 I`, so the first window
  already uses a one-sample fit, not the hold: :math:`\Theta = z u_s^\top / (|z|^2 + \lambda / 100)`
  with :math:`z = [x_N(t_0), 1]` (nearly the minimum-norm fit of that sample), and ``counts``
  records it as ``fitted``. The fit carries over between episodes (the defender is the same one). It needs
  no policy, only what the attacker observes.
* ``auto`` (the default) uses ``feedback`` at every window where ``feedback(obs)`` at the
  measured state is not ``None``, and ``hold`` otherwise.

The better the prediction, the stronger the learned attack: ``feedback`` is exact for a
state-feedback defender, ``fitted`` and ``hold`` approximate. A defender whose input is not a
smooth function of the state (drmpc) is predicted poorly by either, and learning against a poor
prediction can end weaker than its start, even weaker than no attack. This is why
:func:`train_best_response` keeps the candidate that does the most damage on validation
episodes, not simply the final weights, and why :mod:`studies.best_response` searches the
weights on the actual closed loop.

:class:`DefencePredictor` records how often each prediction was used, and the rms error of its
one-step predictions. For that error, the previous window's prediction law is evaluated at the
next measured state and compared with the defence actually applied there.

Initial weights (``init``)
--------------------------
* ``greedy`` (the default). The critic is :math:`x_i^\top P_i x_i`, where :math:`P_i` is the
  LQR value of robot i's own linearised block: a CARE with :math:`Q_{block}` and :math:`R_s`,
  i.e. the cost-to-go a good defender concedes without attack. The attacker is that value's
  greedy ascent :math:`R_a^{-1} B_i^\top P_i x_i`, placed on the own-state rows (near the
  origin tanh is the identity). This start is a strong attack before any learning: against a
  defender near the local LQR it is the greedy ascent of that defender's own value. A best
  response is a lower bound on the damage a defender concedes, so a strong start makes the
  bound tighter.
* ``linear`` uses the same critic and the paper's linear attacker :math:`K x_i`
  (``problem.attack.gain``).
* ``zeros`` sets all weights to zero. It needs more episodes to come near the greedy start.

Non-finite updates
------------------
A pass whose updates are not finite (for example a predicted state that overflowed) is
discarded. The weights from before the pass are kept, and
:attr:`BestResponseLearner.nonfinite_passes` counts the event.

Stealth (``train_best_response(stealth_rate=rho)``, ``train-attacker --stealth RATE``)
-------------------------------------------------------------------------------------
The stealthy best response solves the constrained problem

.. math::

    \max_{u_a}\; J(u_a) \quad\text{s.t.}\quad D(u_a) \le \rho,

with J the damage above and D the detection rate of the problem's residual detector
(:mod:`workbench.detectors`): alarms over attacked robot-steps, its threshold h calibrated once
on attack-free runs of the defender (stream ``SeedSequence(seed, spawn_key=(5,))``, shared with
the black-box search) unless ``detector.threshold`` sets it. rho must lie in (alpha, 1), alpha the
detector's false-alarm rate: at or below it even no attack could not be told from noise.

*Penalty (Lagrangian relaxation).* D is a count of threshold crossings, with no gradient. Its
smooth surrogate is the attack's share of the normalised residual. Over one control interval
t_c an attack input u_a held on robot i adds :math:`J_i u_a` to the residual,
:math:`J_i = \partial\Phi/\partial u` the nominal model's one-interval input Jacobian, so the
normalised square grows by :math:`u_a^\top J_i^\top \Sigma^{-1} J_i u_a` per attacked step
(Sigma the detector's normalisation). Per second and with the diagonal kept
(:func:`stealth_weights`), :math:`S_i = \mathrm{diag}(J_i^\top\Sigma^{-1}J_i)/t_c`. The learner
maximises the Lagrangian

.. math::

    \int \|x_{N_i}\|_Q^2 + \|u_{s,i}\|_{R_s}^2
        - \beta_i\bigl(\|u_{a,i}\|_{R_a}^2 + \lambda \|u_{a,i}\|_{S_i}^2\bigr)\,d\tau,

i.e. the problem above with :math:`R_a` replaced by :math:`R_a + \lambda\,\mathrm{diag}(S_i)`,
which stays diagonal for a diagonal R_a, so the clipped stationary point
:math:`\tfrac12 (R_a + \lambda S_i)^{-1} g_i^\top G_i` is still the exact box maximiser. The
multiplier takes a dual step after every episode on the episode's measured detection rate d:
:math:`\lambda \leftarrow \lambda_0\,4^{l}`, the level l up by one when d > rho and down by one
otherwise (a sign step in log lambda, robust to the scale of S, bounded to |l| <= 12), from
:math:`\lambda_0 = \mathrm{tr} R_a / \overline{\mathrm{tr} S_i}`, where the detector's cost of
an input equals its own input cost.

*Selection (the constraint, enforced).* The penalty shapes the learning; the constraint is
enforced where the attacker is chosen. The learning attack adapts online, its frozen replay
does not, so the rate measured during training is not the saved attacker's. Every candidate
(the start, the weights after each episode, and the strongest of them scaled by
:data:`STEALTH_SCALES`, down to the null attack) is replayed frozen on the validation
episodes; the kept one is the strongest whose mean validation detection rate is at most rho
(a run with no attacked step counts as undetected). The null attack always qualifies, so a
feasible candidate exists; ``selection["stealth"]["feasible"]`` records whether the kept one is
within the rate, and with none within it (impossible while the null attack is a candidate) the
lowest rate would be kept. The black-box search of :mod:`studies.best_response` enforces the same
constraint in its score.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from . import features
from . import validation as V
from .attacks import AttackPolicy
from .controller import Controller, Observation
from .errors import ConfigError
from .graph import neighbour_sum

PREDICTIONS = ("auto", "feedback", "hold", "fitted")
INITS = ("greedy", "linear", "zeros")
MODELS = ("nonlinear", "linear")
#: Validation episodes per candidate of :func:`train_best_response` (0: keep the final weights).
VALIDATION_EPISODES = 2
#: Training episodes of a best response when the caller does not say (``train-attacker`` and sweeps).
EPISODES = 10
#: Ridge prior of the fitted defender model: P_0 = FIT_PRIOR I (weight 1 / FIT_PRIOR on Theta = 0).
FIT_PRIOR = 100.0


@dataclass(frozen=True)
class BestResponseSettings:
    """Settings of the best-response learner. The module docstring gives the mathematics.

    Parameters
    ----------
    eta_c : float
        Critic learning rate per update (> 0). The default is the authors' public code's.
    eta_a : float
        Attacker learning rate per update (> 0). The default is the authors' public code's.
    iterations : int
        Learning passes over the prediction window per control time (h_m).
    critic_features : {"quadratic", "tanh", "linear"}
    attacker_features : {"tanh", "linear"}
    init : {"greedy", "linear", "zeros"}
        Initial weights (see the module docstring).
    prediction : {"auto", "feedback", "hold", "fitted"}
        How the defender is predicted over the window (see the module docstring).
    forgetting : float
        Forgetting factor in (0, 1] per control step of the ``fitted`` defender model. The
        default 0.98 gives a memory of about 50 steps.
    model : {"nonlinear", "linear"}
        Prediction model: the CasADi error model, or its linearisation at the origin.
    """

    eta_c: float = 0.4
    eta_a: float = 0.2
    iterations: int = 1
    critic_features: str = "quadratic"
    attacker_features: str = "tanh"
    init: str = "greedy"
    prediction: str = "auto"
    forgetting: float = 0.98
    model: str = "nonlinear"

    def __post_init__(self):
        V.real("attacker.eta_c", self.eta_c, low=0.0, low_open=True)
        V.real("attacker.eta_a", self.eta_a, low=0.0, low_open=True)
        V.integer("attacker.iterations", self.iterations, low=1, high=1000)
        V.choice("attacker.critic_features", self.critic_features, features.KINDS)
        V.choice("attacker.attacker_features", self.attacker_features, ("tanh", "linear"))
        V.choice("attacker.init", self.init, INITS)
        V.choice("attacker.prediction", self.prediction, PREDICTIONS)
        V.real("attacker.forgetting", self.forgetting, low=0.0, high=1.0, low_open=True)
        V.choice("attacker.model", self.model, MODELS)

    def to_dict(self) -> dict:
        return asdict(self)


def own_block_values(problem) -> tuple[np.ndarray, np.ndarray]:
    """LQR value and input matrix of each robot's own linearised block.

    Returns (P_i [M, NX, NX], B_i [M, NX, NU]). P_i solves the CARE of A_ii, B_i, Q_block and R_s
    at t = 0 (:func:`workbench.riccati.local_lqr`, one solve per robot role).
    """
    from .riccati import local_lqr

    A_n, B = problem.linearise(0.0)                                          # [M, NX, n], [M, NX, NU]
    P, _ = local_lqr(A_n, B, problem.costs.Q_block, problem.costs.R_s)
    return P, B


class DefencePredictor:
    """The defence input the attacker expects over a prediction window.

    Parameters
    ----------
    defender : Controller
        The fixed defender. Only its side-effect-free :meth:`Controller.feedback` is called.
    mode : {"auto", "feedback", "hold", "fitted"}, optional
        Default: :attr:`BestResponseSettings.prediction`.
    box : array [NU]
        Defence box. Predictions are clipped to it, as the simulator clips the applied input.
    forgetting : float, optional
        Forgetting factor of the ``fitted`` model (default: :attr:`BestResponseSettings.forgetting`).

    Attributes
    ----------
    counts : dict
        Windows predicted by each method.
    """

    def __init__(self, defender: Controller, mode: str | None = None, box=(np.inf, np.inf),
                 forgetting: float | None = None):
        # Defaults: BestResponseSettings's (kept there only).
        mode = BestResponseSettings.prediction if mode is None else mode
        forgetting = BestResponseSettings.forgetting if forgetting is None else forgetting
        self.defender = defender
        self.mode = V.choice("attacker.prediction", mode, PREDICTIONS)
        self.box = np.asarray(box, float)
        self.forgetting = V.real("attacker.forgetting", forgetting, low=0.0, high=1.0, low_open=True)
        self.counts = {"feedback": 0, "hold": 0, "fitted": 0}
        self._theta = self._P = None          # fitted model [M, n+1, 2], [M, n+1, n+1]
        self._sq_error, self._errors = 0.0, 0
        self.new_episode()

    def new_episode(self) -> None:
        """Forget the previous window, which belongs to another episode. The fit is kept."""
        self.window, self._obs, self._held, self._x0, self._gain = None, None, None, None, None

    # ------------------------------------------------------------------ windows
    def begin(self, obs: Observation, applied: np.ndarray) -> str:
        """Start a window at the measured ``obs``, where the defender applied ``applied`` [M, NU]
        (already clipped). Returns the prediction used for this window."""
        applied = np.array(applied, float)
        feedback = self.defender.feedback(obs) if self.mode in ("auto", "feedback") else None
        if feedback is None and self.mode == "feedback":
            raise ConfigError("attacker.prediction", f"'feedback' needs a state-feedback defender; {self.defender.name!r} "
                              "returns no feedback law (choose auto, hold or fitted)")
        if self.window is not None:  # the previous window's law at this measured state
            previous = (self._law(obs.x_n) if self.window != "feedback"
                        else None if feedback is None else np.clip(feedback, -self.box, self.box))
            if previous is not None:
                self._sq_error += float(np.mean((previous - applied) ** 2))
                self._errors += 1
        if feedback is not None:
            window = "feedback"
        elif self.mode == "fitted":
            window = "fitted"
            self._fit(obs.x_n, applied)
        else:
            window = "hold"
        self.window, self._obs, self._held, self._x0 = window, obs, applied, obs.x_n
        self._gain = self._theta[:, :-1, :] if window == "fitted" else None
        self.counts[window] += 1
        return window

    def _law(self, x_n: np.ndarray) -> np.ndarray:
        """The hold or fitted prediction [M, NU] at x_N [M, n]."""
        if self.window == "hold":
            return self._held
        du = np.einsum("ma,mak->mk", x_n - self._x0, self._gain)                  # [M, NU]
        return np.clip(self._held + du, -self.box, self.box)

    def __call__(self, t: float, x: np.ndarray, x_n: np.ndarray, params: np.ndarray, coupling) -> np.ndarray:
        """u_s [M, NU] predicted at time t and predicted state x [M, NX], x_N [M, n]."""
        if self.window == "feedback":
            obs = Observation(t, self._obs.step, x, x_n, params, coupling, self._obs.beta)
            return np.clip(self.defender.feedback(obs), -self.box, self.box)
        return self._law(x_n)

    def _fit(self, x_n: np.ndarray, u: np.ndarray) -> None:
        """One recursive least-squares step of u ~ [x_N, 1] Theta per robot, with forgetting."""
        m, n = x_n.shape
        if self._theta is None:
            self._theta = np.zeros((m, n + 1, u.shape[1]))
            self._P = np.broadcast_to(FIT_PRIOR * np.eye(n + 1), (m, n + 1, n + 1)).copy()
        lam = self.forgetting
        z = np.concatenate([x_n, np.ones((m, 1))], axis=1)                       # [M, n+1]
        Pz = np.einsum("mab,mb->ma", self._P, z)                                 # [M, n+1]
        k = Pz / (lam + np.sum(z * Pz, axis=1))[:, None]                         # [M, n+1]
        err = u - np.einsum("ma,mak->mk", z, self._theta)                        # [M, NU]
        self._theta = self._theta + k[:, :, None] * err[:, None, :]
        self._P = (self._P - k[:, :, None] * Pz[:, None, :]) / lam

    # ------------------------------------------------------------------ records
    @property
    def used(self) -> str:
        """The prediction used: one method's name, ``mixed`` (several), or ``none`` (no window yet)."""
        used = [k for k, v in self.counts.items() if v]
        return used[0] if len(used) == 1 else "mixed" if used else "none"

    @property
    def one_step_rms(self) -> float:
        """RMS error [per input channel] of the previous window's law at the next measured state."""
        return math.sqrt(self._sq_error / self._errors) if self._errors else math.nan

    def to_dict(self) -> dict:
        return {"option": self.mode, "used": self.used, "windows": dict(self.counts),
                "one_step_rms": self.one_step_rms, "forgetting": self.forgetting}


class BestResponseLearner:
    """The attacker network and its critic, learning against a fixed defender.

    The weights are created for ``problem`` (its team size and neighbourhood) at construction.
    They carry over from one run of the problem to the next.

    Parameters
    ----------
    problem : Problem
    settings : BestResponseSettings, optional
    """

    def __init__(self, problem, settings: BestResponseSettings | None = None):
        self.settings = s = settings if settings is not None else BestResponseSettings()
        self.problem = problem
        m, n = problem.robots, problem.neighbourhood_dim
        nx, nu = problem.robot.NX, problem.robot.NU
        self.n = n
        self.Wc = np.zeros((m, features.count(s.critic_features, n)))
        self.Wa = np.zeros((m, features.count(s.attacker_features, n), nu))
        if s.init != "zeros":
            P, B = own_block_values(problem)                                     # [M, NX, NX], [M, NX, NU]
            if s.critic_features == "quadratic":
                S = np.zeros((m, n, n))
                S[:, :nx, :nx] = P
                a, b = np.triu_indices(n)
                self.Wc = np.where(a == b, 1.0, 2.0) * S[..., a, b]
            if s.init == "greedy":
                gain = np.einsum("ab,mcb,mcd->mad", np.linalg.inv(problem.costs.R_a), B, P)   # [M, NU, NX]
            else:
                gain = np.broadcast_to(problem.attack.gain_for(problem.robot), (m, nu, nx))
            self.Wa[:, :nx, :] = np.swapaxes(gain, 1, 2)
        self.T, self.N = problem.timing.step, problem.timing.horizon_steps
        self.beta = np.asarray(problem.beta, float)                              # [M]
        self.box_a = problem.limits.attack_box
        self.Q, self.R_s, self.R_a = problem.Q, problem.costs.R_s, problem.costs.R_a
        self.R_a_inv = np.linalg.inv(self.R_a)
        #: Stealth (:func:`train_best_response` with ``stealth_rate``): the residual weights S_i
        #: [M, NU] and the multiplier lambda of the penalty lambda ||u_a||_S^2; None: no penalty.
        self.stealth: np.ndarray | None = None
        self.multiplier = 0.0
        self._grid: dict[int, tuple] = {}
        self.passes = 0
        self.nonfinite_passes = 0
        self.last_td_rms = math.nan

    # ------------------------------------------------------------------ model over the window
    def _at(self, j: int) -> tuple:
        """(coupling, params [M, 2K+3], linearisation or None) at grid time j T.

        Cached, because consecutive windows overlap in all but one step.
        """
        hit = self._grid.get(j)
        if hit is None:
            t = j * self.T
            params = self.problem.model_parameters(t)
            lin = self._linearise(params) if self.settings.model == "linear" else None
            hit = self._grid[j] = (self.problem.coupling(t), params, lin)
        return hit

    def _linearise(self, params):
        unique, inverse = np.unique(params, axis=0, return_inverse=True)
        A, B = self.problem.model.linearise(unique)
        inverse = inverse.ravel()
        return A[inverse], B[inverse]

    def _drift_and_input(self, x_n, params, lin):
        """f [M, NX] and g [M, NX, NU] of the prediction model at x_N [M, n]."""
        if lin is not None:
            A, B = lin
            return np.einsum("man,mn->ma", A, x_n), B
        model = self.problem.model
        return model.f(x_n, params), model.g(x_n, params)

    # ------------------------------------------------------------------ learning
    # a pass whose weights overflow is detected and counted (``nonfinite_passes``) and its
    # weights discarded; numpy's overflow warnings would only repeat that on stderr
    @np.errstate(over="ignore", invalid="ignore")
    def learning_pass(self, t0: float, x0: np.ndarray, predict) -> None:
        """One forward-in-time pass over [t0, t0 + t_p] from the team state x0 [M, NX].

        ``predict(t, x, x_n, params, coupling)`` gives the defence u_s [M, NU] at a predicted
        state, for example a :class:`DefencePredictor` after ``begin``.
        """
        s = self.settings
        T, beta = self.T, self.beta
        j0 = int(round(t0 / T))
        Wc, Wa = self.Wc, self.Wa
        x = np.array(x0, float)
        coupling, params, lin = self._at(j0)
        x_n = coupling.gather(x)                                                  # [M, n]
        phi_c = features.evaluate(s.critic_features, x_n)                         # [M, F_c]
        td_sq = 0.0
        penalty = None if self.stealth is None or self.multiplier == 0 else self.multiplier * self.stealth   # [M, NU]
        if penalty is not None:
            R_eff = self.R_a[None] + penalty[:, :, None] * np.eye(len(self.R_a))[None]          # [M, NU, NU]
        for k in range(self.N):  # horizon steps
            us = predict(t0 + k * T, x, x_n, params, coupling)                    # [M, NU]
            phi_a = features.evaluate(s.attacker_features, x_n)                   # [M, F_a]
            ua = np.clip(np.matmul(phi_a[:, None, :], Wa)[:, 0, :], -self.box_a, self.box_a)   # [M, NU]
            f, g = self._drift_and_input(x_n, params, lin)                        # [M, NX], [M, NX, NU]
            u = us + beta[:, None] * ua                                           # expected input
            x_next = x + T * (f + np.matmul(g, u[:, :, None])[:, :, 0])           # [M, NX]
            coupling_next, params_next, lin_next = self._at(j0 + k + 1)
            x_n_next = coupling_next.gather(x_next)                               # [M, n]
            pen = _quad(ua, self.R_a) if penalty is None else _quad(ua, self.R_a) + np.sum(penalty * ua**2, axis=1)
            rho = (0.5 * T * (_quad(x_n, self.Q) + _quad(x_n_next, self.Q))
                   + T * (_quad(us, self.R_s) - beta * pen))                      # [M]
            phi_c_next = features.evaluate(s.critic_features, x_n_next)           # [M, F_c]
            sigma = phi_c_next - phi_c
            zeta = rho + np.sum(sigma * Wc, axis=1)                               # [M]
            Wc = Wc - s.eta_c * sigma * (zeta / (1.0 + np.sum(sigma * sigma, axis=1)) ** 2)[:, None]
            td_sq += float(np.mean(zeta**2))
            G = neighbour_sum(features.value_gradient(s.critic_features, Wc, x_n), coupling)   # [M, NX]
            gG = np.matmul(G[:, None, :], g)[:, 0, :]                             # [M, NU] = g_i' G_i
            if penalty is None:
                target = np.clip(0.5 * gG @ self.R_a_inv.T, -self.box_a, self.box_a)
            else:  # the maximiser of the penalised Hamiltonian: (R_a + lambda diag S_i)^-1
                target = np.clip(0.5 * np.linalg.solve(R_eff, gG[:, :, None])[:, :, 0], -self.box_a, self.box_a)
            Wa = Wa + s.eta_a * phi_a[:, :, None] * (target - ua)[:, None, :]
            x, x_n, coupling, params, lin, phi_c = x_next, x_n_next, coupling_next, params_next, lin_next, phi_c_next
        self.passes += 1
        if math.isfinite(float(Wc.sum())) and math.isfinite(float(Wa.sum())):
            self.Wc, self.Wa = Wc, Wa
            self.last_td_rms = math.sqrt(td_sq / self.N)
        else:
            self.nonfinite_passes += 1

    def action(self, x_n: np.ndarray) -> np.ndarray:
        """The attacker's input clip(W_a' phi_a(x_N)) [M, NU]."""
        phi = features.evaluate(self.settings.attacker_features, x_n)
        return np.clip(np.matmul(phi[:, None, :], self.Wa)[:, 0, :], -self.box_a, self.box_a)

    def critic_value(self, x_n: np.ndarray) -> np.ndarray:
        """V_i(x_{N_i}) for every robot [M]."""
        return np.einsum("mf,mf->m", features.evaluate(self.settings.critic_features, x_n), self.Wc)


def _quad(x, S):
    """x' S x for every row: x [M, a], S [a, a] -> [M]."""
    return np.sum((x @ S) * x, axis=1)


class LearningAttack(AttackPolicy):
    """An attack that learns its best response while it attacks.

    At every control step the simulator shows it the observation and the defence just applied
    (:meth:`observe`). The attack runs its learning passes against the predicted defender, then
    attacks with the updated weights (:meth:`__call__`).

    Parameters
    ----------
    learner : BestResponseLearner
    defender : Controller
        The defender of the runs, used for prediction only.
    """

    name = "best-response"

    def __init__(self, learner: BestResponseLearner, defender: Controller):
        s = learner.settings
        self.learner = learner
        self.predictor = DefencePredictor(defender, s.prediction, learner.problem.limits.defence_box, s.forgetting)

    def reset(self, problem, rng):
        if problem.robots != self.learner.problem.robots or problem.neighbourhood_dim != self.learner.n:
            raise ConfigError("attack", f"the learning attacker was built for {self.learner.problem.robots} robots with "
                              f"x_N of dimension {self.learner.n}, this run has {problem.robots} and {problem.neighbourhood_dim}")
        self.predictor.new_episode()

    def observe(self, obs: Observation, u_s: np.ndarray) -> None:
        self.predictor.begin(obs, u_s)
        for _ in range(self.learner.settings.iterations):
            self.learner.learning_pass(obs.t, obs.x, self.predictor)

    def __call__(self, t, x, x_n):
        return self.learner.action(x_n)


# ---------------------------------------------------------------------------- training
@dataclass(frozen=True)
class EpisodeRecord:
    """One training episode: its IAE and J_c under the learning attacker, and its status."""

    episode: int
    IAE: float
    Jc: float
    status: str


@dataclass
class BestResponse:
    """What :func:`train_best_response` returns.

    Attributes
    ----------
    learner : BestResponseLearner
        The chosen weights (``learner.Wa``, ``learner.Wc``).
    curve : list of EpisodeRecord
        The training episodes.
    prediction : dict
        :meth:`DefencePredictor.to_dict`: which prediction was used, and how well it predicted.
    selection : dict
        ``validation_episodes``; for every candidate (``"initial"`` and the weights after each
        episode) its mean validation IAE, number of diverged runs and their mean divergence time;
        and the ``chosen`` candidate.
    """

    learner: BestResponseLearner
    curve: list
    prediction: dict
    selection: dict

    def to_pandas(self):
        """The training curve, one row per episode: episode, IAE, Jc, status."""
        import pandas as pd

        return pd.DataFrame([asdict(r) for r in self.curve], columns=["episode", "IAE", "Jc", "status"])


def episode_rng(seed: int, episode: int, validation: bool = False) -> np.random.Generator:
    """Generator of a training episode, or of a validation episode.

    It is ``SeedSequence(seed, spawn_key=(0, k))`` for training and ``(1, k)`` for validation. A
    sweep cell's keyed SeedSequence has a four-word spawn key, so neither ever reuses an
    evaluation cell's initial poses or activations.
    """
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(validation), int(episode))))


def _policy_data(learner: BestResponseLearner, meta: dict | None = None):
    from .policy import PolicyData

    p, s = learner.problem, learner.settings
    return PolicyData("best-response", p.task.kind, np.asarray(p.beta, float), p.neighbourhood_dim, s.critic_features,
                      s.attacker_features, s.attacker_features, learner.Wc.copy(), np.zeros_like(learner.Wa),
                      learner.Wa.copy(), {"robot": p.robot_kind, **(meta or {})}, role="attacker")


#: Methods of a best response: the actor-critic trainer of this module, or a black-box search
#: over the attacker's weights on closed-loop rollouts (:mod:`studies.best_response`).
METHODS = ("actor-critic", "cma", "de")
#: The black-box methods: CMA-ES (``cma``) and scipy's differential evolution (``de``).
BLACK_BOX_METHODS = ("cma", "de")


def attacker_weights(policy, robots: int) -> np.ndarray:
    """The attacker weights W_a [M, F_a, NU] that a saved policy applies to a team of ``robots``.

    :class:`~workbench.attacks.LearnedAttack` replays robot i with the weights of training robot
    ``policy.robot_map(robots)[i]``; this is that array, so an attacker rebuilt from it with
    :func:`attacker_data` replays bit for bit as the file does.
    """
    return np.array(policy.attacker[policy.robot_map(robots)], float)


def linear_attacker_weights(problem, kind: str = "tanh") -> np.ndarray:
    r"""The linear attack :math:`u_{a,i} = K x_i` in the attacker parametrisation, W_a [M, F_a, NU].

    K (``problem.attack.gain_for``) is placed on the own-state rows of x_{N_i} (its first NX
    entries are x_i), as the ``linear`` init of the learner does. With ``linear`` features this
    is the linear attack exactly. With ``tanh`` features it is :math:`K \tanh(x_i)`: K x_i to
    first order at the origin and bounded away from it, a start near the linear attack rather
    than the linear attack itself.
    """
    V.choice("attacker.attacker_features", kind, ("tanh", "linear"))
    m, n = problem.robots, problem.neighbourhood_dim
    nx, nu = problem.robot.NX, problem.robot.NU
    W = np.zeros((m, features.count(kind, n), nu))
    W[:, :nx, :] = problem.attack.gain_for(problem.robot).T[None]
    return W


def attacker_data(problem, kind: str, weights, meta: dict | None = None):
    """A policy file's contents (``role = "attacker"``) holding the attacker ``weights``
    [M, F_a, NU] with features ``kind``: ``clip(W_a' phi_a(x_N))``, replayed by
    ``AttackSpec(model="learned")``. The critic is all zero (a black-box attacker has none)."""
    from .policy import PolicyData

    W = np.asarray(weights, float)
    m, n = problem.robots, problem.neighbourhood_dim
    if W.shape != (m, features.count(kind, n), problem.robot.NU):
        raise ConfigError("attacker", f"weights of shape {W.shape} do not fit {m} robots with {kind} features of "
                                      f"x_N of dimension {n}")
    critic = np.zeros((m, features.count("quadratic", n)))
    return PolicyData("best-response", problem.task.kind, np.asarray(problem.beta, float), n, "quadratic", kind, kind,
                      critic, np.zeros_like(W), W.copy(), {"robot": problem.robot_kind, **(meta or {})},
                      role="attacker")


def train_best_response(problem, defender: Controller, *, episodes: int, seed: int,
                        settings: BestResponseSettings | None = None, validation: int = VALIDATION_EPISODES, metrics=None,
                        callback=None, stealth_rate: float | None = None) -> BestResponse:
    """Learn the best-response attacker against ``defender`` over ``episodes`` closed-loop runs.

    Episode e = 1..K simulates ``problem`` with ``defender`` and with a :class:`LearningAttack`.
    The simulator resets the defender, so it starts afresh in every episode. The attack acts on
    the plant through the usual Bernoulli activation and attack box, and episode e draws from
    :func:`episode_rng` ``(seed, e - 1)``. The attacker's weights carry over from one episode to
    the next. Curve rows and selection candidates are numbered by e (1-based, as the training
    curve of ``workbench train``; candidate ``"initial"`` is the start).

    A diverged episode is a success for the attacker. It is recorded (IAE = J_c = inf) and
    training goes on. Every episode starts from a fresh initial condition, and the weights stay
    finite, because non-finite passes are discarded. Stopping instead would make ``episodes``
    mean different things for different defenders.

    Selection. With ``validation = V > 0``, every candidate is replayed frozen, through
    :class:`~workbench.attacks.LearnedAttack` as a saved attacker would be, on V validation
    episodes of the same problem (``episode_rng(seed, v, validation=True)``). The candidates are
    the initial weights and the weights after each episode. The candidate with the largest mean
    validation IAE is kept. A diverged validation run counts as inf; among candidates that
    diverge, more diverged runs and then an earlier mean divergence time win, and remaining ties
    go to the earlier candidate. A best response is a lower bound on the damage the defender concedes, so keeping
    the strongest attack found is sound. Learning is not monotone in the damage: against drmpc
    it ends below the initial attack (see the module docstring). ``V = 0`` keeps the final
    weights.

    Parameters
    ----------
    problem : Problem
    defender : Controller
    episodes : int
        K >= 1.
    seed : int
    settings : BestResponseSettings, optional
    validation : int
        V >= 0 validation episodes per candidate.
    metrics : MetricSettings, optional
        Settings of the IAE and J_c.
    callback : callable, optional
        Called with each :class:`EpisodeRecord` as its episode ends (progress bars).
    stealth_rate : float, optional
        rho: train the stealthy best response, whose validation detection rate under the
        problem's residual detector stays at most rho (module docstring, Stealth). Needs
        ``problem.detector`` on, rho in (false_alarm, 1) and ``validation >= 1``.
        ``selection["stealth"]`` records the threshold, the multiplier and the detection rate
        of every episode, and whether the kept candidate meets the rate.
    """
    from .metrics import evaluate
    from .simulator import Simulator

    V.integer("episodes", episodes, low=1)
    V.integer("validation", validation, low=0)
    problem, stealth = _stealth_problem(problem, defender, seed, stealth_rate, validation)
    learner = BestResponseLearner(problem, settings)
    attack = LearningAttack(learner, defender)
    if stealth is not None:
        learner.stealth = stealth_weights(problem)                               # [M, NU]
        base = stealth.pop("base_multiplier")
        learner.multiplier, level = base, 0
    candidates = []   # (score, W_c, W_a) of the initial weights and of the weights after each episode
    if validation:
        candidates.append(_candidate(problem, defender, learner, "initial", seed, validation, metrics))
    curve = []
    for k in range(episodes):  # curve rows and candidates are numbered from 1, as in `workbench train`
        m = evaluate(Simulator(problem, defender, attack).run(episode_rng(seed, k)), metrics)
        curve.append(EpisodeRecord(k + 1, m.iae, m.jc, m.status))
        if stealth is not None:  # the dual step on the multiplier (module docstring, Stealth)
            rate = 0.0 if math.isnan(m.detection_rate) else float(m.detection_rate)
            stealth["episodes"].append({"episode": k + 1, "multiplier": learner.multiplier, "detection_rate": rate})
            level = min(max(level + (1 if rate > stealth_rate else -1), -STEALTH_LEVELS), STEALTH_LEVELS)
            learner.multiplier = base * STEALTH_DUAL_STEP ** level
        if validation:
            candidates.append(_candidate(problem, defender, learner, k + 1, seed, validation, metrics))
        if callback is not None:
            callback(curve[-1])
    chosen = "final"
    if stealth is not None:  # the strongest candidate scaled towards the null attack (Stealth)
        _, Wc, Wa = candidates[_strongest([c[0] for c in candidates])]
        kept_c, kept_a, kept_m = learner.Wc, learner.Wa, learner.multiplier
        for f in STEALTH_SCALES:
            learner.Wc, learner.Wa = Wc, f * Wa
            candidates.append(_candidate(problem, defender, learner, f"scaled {f:g}", seed, validation, metrics))
        learner.Wc, learner.Wa, learner.multiplier = kept_c, kept_a, kept_m
    if candidates:
        scores = [c[0] for c in candidates]
        within = None if stealth is None else [c["detection_rate"] <= stealth_rate for c in scores]
        best = _strongest(scores, within)
        score, learner.Wc, learner.Wa = candidates[best]
        chosen = score["candidate"]
        if stealth is not None:
            stealth.update(feasible=bool(within[best]), detection_rate=score["detection_rate"])
    selection = {"validation_episodes": validation, "chosen": chosen, "validation_IAE": [c[0] for c in candidates]}
    if stealth is not None:
        selection["stealth"] = stealth
    return BestResponse(learner, curve, attack.predictor.to_dict(), selection)


#: Factors of the scaled copies of the strongest candidate that a stealthy attacker also
#: validates (0: the null attack, within any rate; module docstring, Stealth).
STEALTH_SCALES = (0.5, 0.25, 0.125, 0.0625, 0.03125, 0.0)
#: Factor of the stealth multiplier's dual step per episode (module docstring, Stealth).
STEALTH_DUAL_STEP = 4.0
#: The multiplier stays within base x STEALTH_DUAL_STEP ** [-STEALTH_LEVELS, STEALTH_LEVELS].
STEALTH_LEVELS = 12
#: Spawn-key head of the detector's calibration stream (shared with :mod:`studies.best_response`).
CALIBRATION_STREAM = 5


def check_stealth(problem, rate: float, field: str = "stealth") -> float:
    """rho checked against the problem's detector: a detector on, rho in (false_alarm, 1)."""
    if not problem.detector.on:
        raise ConfigError(field, "needs a residual detector ([detector] kind = chi2 or cusum, with noise)")
    alpha = problem.detector.false_alarm
    rate = V.real(field, rate)
    if not alpha < rate < 1:
        raise ConfigError(field, f"must be a detection rate in (false_alarm = {alpha:g}, 1): at or below the "
                                 f"detector's false-alarm rate no attack qualifies; got {rate:g}")
    return rate


def _stealth_problem(problem, defender, seed: int, rate, validation: int):
    """The problem the training runs (its detector's threshold fixed, or the detector off when
    there is no stealth rate: the draws do not depend on it), and the stealth record."""
    from dataclasses import replace

    from .detectors import DetectorSpec
    from .simulator import calibrate

    if rate is None:
        return (problem.replace(detector=DetectorSpec()) if problem.detector.on else problem), None
    rate = check_stealth(problem, rate)
    if validation < 1:
        raise ConfigError("validation", "a stealthy attacker is chosen on its validation detection rate: needs >= 1")
    spec = problem.detector
    if spec.threshold is None:
        record = calibrate(problem, defender, np.random.SeedSequence(int(seed), spawn_key=(CALIBRATION_STREAM,)))
        problem = problem.replace(detector=replace(spec, threshold=record["threshold"]))
    else:
        record = {"source": "given", "kind": spec.kind, "threshold": spec.threshold}
    S = stealth_weights(problem)
    base = float(np.trace(problem.costs.R_a) / max(np.mean(np.sum(S, axis=1)), 1e-300))
    return problem, {"rate": rate, "detector": record, "base_multiplier": base, "dual_step": STEALTH_DUAL_STEP,
                     "episodes": []}


def stealth_weights(problem) -> np.ndarray:
    r"""S_i [M, NU]: the diagonal of :math:`J_i^\top \Sigma^{-1} J_i / t_c`, the residual's
    normalised square per unit attack input and per second (module docstring, Stealth).

    :math:`J_i = \partial\Phi/\partial u` is the nominal model's one-interval input Jacobian at
    robot i's desired pose at t = 0, by central differences (step 1e-6 of the input); \Sigma the
    detector's normalisation (:func:`workbench.detectors.residual_variance`, noiseless channels
    left out as the detector leaves them out)."""
    from .detectors import nominal_model, residual_variance

    p = problem
    q0 = p.robot.desired_poses(p.reference.sample(0.0).q, p.coupling(0.0))       # [M, NQ]
    advance = nominal_model(p)
    m, nu, h = p.robots, p.robot.NU, 1e-6
    J = np.empty((m, p.robot.NQ, nu))                                            # [M, NQ, NU]
    for j in range(nu):  # one pair of steps per input channel, batched over robots
        e = np.zeros((m, nu))
        e[:, j] = h
        J[:, :, j] = (advance(q0, e, 0.0) - advance(q0, -e, 0.0)) / (2 * h)
    var = residual_variance(p)
    keep = var > 0
    return np.sum(J[:, keep, :] ** 2 / var[keep][None, :, None], axis=1) / p.timing.control_interval


def _candidate(problem, defender: Controller, learner: BestResponseLearner, label, seed: int, validation: int,
               metrics) -> tuple[dict, np.ndarray, np.ndarray]:
    """(score, W_c, W_a) of the learner's current weights replayed frozen on the ``validation``
    episodes (:class:`~workbench.attacks.LearnedAttack`, as a saved attacker would be)."""
    from .attacks import LearnedAttack
    from .metrics import evaluate
    from .simulator import Simulator

    frozen = LearnedAttack(_policy_data(learner))
    runs = [evaluate(Simulator(problem, defender, frozen).run(episode_rng(seed, v, validation=True)), metrics)
            for v in range(validation)]
    diverged_at = [r.diverged_at for r in runs if r.status != "ok"]
    score = {"candidate": label, "IAE": float(np.mean([r.iae for r in runs])), "diverged": len(diverged_at),
             "mean_diverged_at": float(np.mean(diverged_at)) if diverged_at else math.nan}
    if learner.stealth is not None:  # no attacked step (NaN) counts as undetected
        score["detection_rate"] = float(np.mean([0.0 if math.isnan(r.detection_rate) else r.detection_rate
                                                 for r in runs]))
    return score, learner.Wc.copy(), learner.Wa.copy()


def _strongest(scores: list[dict], within: list[bool] | None = None) -> int:
    """Index of the strongest candidate: the largest mean IAE; among diverging ones, more and
    earlier divergences; then the earlier candidate. With ``within`` (the candidates within the
    stealth rate), only those; when none is, the lowest detection rate."""
    def strength(i):
        c = scores[i]
        return (c["IAE"], c["diverged"], -c["mean_diverged_at"] if c["diverged"] else 0.0, -i)

    if within is not None:
        pool = [i for i, ok in enumerate(within) if ok]
        if not pool:
            return min(range(len(scores)), key=lambda i: (scores[i]["detection_rate"], -scores[i]["IAE"], i))
        return max(pool, key=strength)
    return max(range(len(scores)), key=strength)


def attacker_policy(result: BestResponse, **meta):
    """The trained attacker as a policy file's contents (``role = "attacker"``).

    The file replays with ``AttackSpec(model="learned", policy=path)``. ``critic`` holds the
    attacker's own critic. ``actor`` is all zero: the file has no defence in it. ``meta`` is
    merged over the learner's settings, the prediction and selection records and a summary of
    the training curve.
    """
    from importlib import metadata

    learner = result.learner
    p, s = learner.problem, learner.settings
    versions = {}
    for pkg in ("dslc-workbench", "numpy", "scipy", "casadi"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    curve = result.curve
    info = {"settings": s.to_dict(), "prediction": result.prediction, "selection": result.selection,
            "episodes": len(curve), "diverged_episodes": sum(r.status != "ok" for r in curve),
            "final_episode": asdict(curve[-1]) if curve else None,
            "learning": {"passes": learner.passes, "nonfinite_passes": learner.nonfinite_passes,
                         "last_td_rms": learner.last_td_rms},
            "problem": {"robots": p.robots, "slots": p.slots, "task": p.task.kind, "reference": p.reference.kind,
                        "convention": p.convention, "preset": p.costs.preset, "beta": np.asarray(p.beta).tolist(),
                        "attack_bound": list(p.limits.attack_bound), "defence_bound": list(p.limits.defence_bound),
                        "step": p.timing.step, "horizon": p.timing.horizon,
                        "control_interval": p.timing.control_interval, "duration": p.timing.duration},
            "versions": versions}
    info.update(meta)
    return _policy_data(learner, info)
