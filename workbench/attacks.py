"""Stealthy actuator attacks: the Bernoulli activation and the attack policies.

The applied input of robot i is ``u_i = u_s,i + beta_t,i u_a,i`` (model.md), where
``beta_t,i ~ Bernoulli(beta_i)`` is drawn afresh each control step.  The whole activation
sequence of a run is drawn up front from the cell's seeded generator (:func:`draw_activation`),
so every controller in one study cell sees the same sequence: common random numbers.

Attack policies are small classes built from :class:`AttackSpec`; the simulator clips their
output to the attack box ``limits.attack_bound``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import validation as V
from .errors import ConfigError, ConfigTypeError
from .policy import load_policy
from .robots import check_policy_robot

MODELS = ("none", "signal", "linear", "learned")
#: The paper's destabilising linear attacker (Appendix, "other destabilizing attack policies").
PAPER_ATTACK_GAIN = ((0.5, 1.0, 0.1, 0.5), (0.2, 0.7, 0.3, 1.0))   # = robots.Unicycle.attack_gain


@dataclass(frozen=True)
class AttackSpec:
    """Attack settings.

    Parameters
    ----------
    model : {"none", "signal", "linear", "learned"}
        ``signal``: bounded smooth u_a = amplitude sin(2 pi frequency t + phase_i), phases drawn
        per robot.  ``linear``: u_a = K x_i.  ``learned``: a saved DSLC attacker (``policy``).
    probability : float or sequence of M floats
        beta_i in [0, 1]: a scalar for all robots or one per robot.
    gain : NU x NX, optional
        K of the linear attacker.  Default: the robot model's ``attack_gain`` (for the
        unicycle the paper's, :data:`PAPER_ATTACK_GAIN`); checked against the robot's
        dimensions by the problem.
    amplitude : NU floats
        Signal amplitudes per input channel (unicycle: [rad/s, m/s^2]).
    frequency : float
        Signal frequency [Hz].
    policy : str, optional
        Path of a policy ``.npz`` whose attacker is replayed (``learned``).
    """

    model: str = "none"
    probability: object = 0.0
    gain: tuple | None = None
    amplitude: tuple[float, ...] = (1.0, 1.0)
    frequency: float = 0.2
    policy: str | None = None

    def __post_init__(self):
        V.choice("attack.model", self.model, MODELS)
        object.__setattr__(self, "probability", V.probability("attack.probability", self.probability))
        if self.gain is not None:
            object.__setattr__(self, "gain", V.freeze(V.matrix("attack.gain", self.gain, (None, None))))
        object.__setattr__(self, "amplitude", V.freeze(V.matrix("attack.amplitude", self.amplitude, (None,))))
        V.real("attack.frequency", self.frequency, low=0.0)
        if self.policy is not None and not isinstance(self.policy, (str, os.PathLike)):
            raise ConfigTypeError("attack.policy", f"must be a path (text), got {type(self.policy).__name__}")
        if self.model == "learned" and self.policy is None:
            raise ConfigError("attack.policy", "model 'learned' needs a policy file (attack.policy or --attack-policy)")

    def check_dimensions(self, robot) -> None:
        """Raise for a gain or amplitude that does not fit the robot model's (NU, NX)."""
        if self.gain is not None and np.shape(self.gain) != (robot.NU, robot.NX):
            raise ConfigError("attack.gain", f"must be {robot.NU} x {robot.NX} for the {robot.kind} (inputs "
                              f"{', '.join(robot.input_names)}; states {', '.join(robot.state_names)}), "
                              f"got {' x '.join(map(str, np.shape(self.gain)))}")
        if len(self.amplitude) != robot.NU:
            raise ConfigError("attack.amplitude", f"needs {robot.NU} entries for the {robot.kind}, got {len(self.amplitude)}")

    def gain_for(self, robot) -> np.ndarray:
        """K [NU, NX] of the linear attacker: the configured one, else the robot's default."""
        return np.array(robot.attack_gain if self.gain is None else self.gain, float)

    def probabilities(self, robots: int) -> np.ndarray:
        """beta_i for a team of ``robots`` [M]."""
        if isinstance(self.probability, float):
            return np.full(robots, self.probability)
        beta = np.array(self.probability)
        if beta.shape != (robots,):
            raise ConfigError("attack.probability", f"a beta vector needs one entry per robot ({robots}), got {beta.size}")
        return beta


def draw_activation(rng: np.random.Generator, beta: np.ndarray, steps: int) -> np.ndarray:
    """Bernoulli activations beta_t [steps, M] (bool) for a whole run, from ``rng``."""
    return rng.random((steps, len(beta))) < np.asarray(beta)[None, :]


class AttackPolicy:
    """Base class: ``reset`` once per run, then ``__call__`` every control step."""

    name = "attack"

    def reset(self, problem, rng: np.random.Generator) -> None:
        """Prepare for a run of ``problem``; draw any random parameters from ``rng``."""

    def observe(self, obs, u_s: np.ndarray) -> None:
        """See the observation and the defence u_s [M, NU] (clipped) just applied, before
        ``__call__`` at the same step (a learning attacker learns here; default: nothing)."""

    def __call__(self, t: float, x: np.ndarray, x_n: np.ndarray) -> np.ndarray:
        """Unclipped attack input u_a [M, NU] from time t, x [M, NX], x_N [M, n]."""
        raise NotImplementedError


class NoAttack(AttackPolicy):
    name = "none"

    def __init__(self):
        self.nu = 2

    def reset(self, problem, rng):
        self.nu = problem.robot.NU

    def __call__(self, t, x, x_n):
        return np.zeros((x.shape[0], self.nu))


class SignalAttack(AttackPolicy):
    """Bounded smooth signal with a random phase per robot and channel."""

    name = "signal"

    def __init__(self, amplitude, frequency):
        self.amplitude = np.asarray(amplitude, float)
        self.frequency = float(frequency)
        self.phase = None

    def reset(self, problem, rng):
        self.phase = rng.uniform(0.0, 2 * np.pi, size=(problem.robots, problem.robot.NU))

    def __call__(self, t, x, x_n):
        return self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase)


class LinearAttack(AttackPolicy):
    """u_a,i = K x_i (the paper's destabilising attacker)."""

    name = "linear"

    def __init__(self, gain=None):
        self.configured = None if gain is None else np.asarray(gain, float)
        self.gain = self.configured

    def reset(self, problem, rng):
        self.gain = problem.attack.gain_for(problem.robot) if self.configured is None else self.configured

    def __call__(self, t, x, x_n):
        return x @ self.gain.T


class LearnedAttack(AttackPolicy):
    """Replays a frozen DSLC attacker u_a,i = W_a,i' phi_a(x_{N_i})."""

    name = "learned"

    def __init__(self, policy):
        self.policy = policy
        self.weights = None

    def reset(self, problem, rng):
        check_policy_robot(self.policy, problem, "attack.policy")
        self.policy.check_compatible(problem.neighbourhood_dim, "attack.policy")
        self.index = self.policy.robot_map(problem.robots)                             # [M]
        self.weights = self.policy.attacker[self.index]                                # [M, F, 2]

    def __call__(self, t, x, x_n):
        # W_a' phi_a(x_N) + b_a, with the file's feature scale and biases (zero for value files)
        return self.policy.attacker_output(x_n, self.index)                            # [M, 2]


def make_attack(spec: AttackSpec, policy=None) -> AttackPolicy:
    """The attack policy of ``spec``; ``policy`` (a PolicyData) overrides ``spec.policy``."""
    if spec.model == "none":
        return NoAttack()
    if spec.model == "signal":
        return SignalAttack(spec.amplitude, spec.frequency)
    if spec.model == "linear":
        return LinearAttack(spec.gain)
    return LearnedAttack(policy if policy is not None else load_policy(spec.policy, "attack.policy"))
