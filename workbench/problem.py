"""The common problem definition shared by every back-end and every study.

A :class:`Problem` is a frozen composition of settings dataclasses, each validated at
construction and each owning its defaults:

============  =================================================================
``robot_kind`` the robot model (:mod:`workbench.robots`): ``unicycle``, ``kinematic-unicycle``
``task``      :class:`~workbench.tasks.Task`: formation, affine, containment
``graph``     :class:`~workbench.graph.Graph`: neighbour sets and leader access
``reference`` :class:`~workbench.reference.Reference`: the virtual leader
``timing``    :class:`Timing`: T, t_p, t_c, t_sim
``costs``     :class:`Costs`: Q_i, R_s, R_a (``paper`` or ``consistent`` preset)
``limits``    :class:`Limits`: boxes of the defence and attack inputs
``attack``    :class:`~workbench.attacks.AttackSpec`: beta and the attack policy
``initial``   :class:`InitialCondition`: spread of the random initial offsets
``noise``     :class:`~workbench.noise.NoiseSpec`: process and measurement noise on the poses
``detector``  :class:`~workbench.detectors.DetectorSpec`: the residual detector of every robot
============  =================================================================

Derived quantities (the coupling phases, the error model, the linearisation) are computed
once and cached on the instance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import cached_property

import numpy as np

from . import validation as V
from .attacks import AttackSpec
from .detectors import DetectorSpec
from .errors import ConfigError
from .graph import Coupling, Graph
from .model import CONVENTIONS, ErrorModel
from .noise import NoiseSpec
from .reference import Reference
from .robots import DEFAULT as DEFAULT_ROBOT, KINDS as ROBOT_KINDS, RobotModel, get as robot_model
from .tasks import Task


#: Largest simulated grid: plant steps t_sim / T per run and prediction steps N = t_p / T.
#: Beyond these a run cannot allocate its arrays; failing at construction with the field's
#: name beats a MemoryError deep inside the simulator.
MAX_STEPS = 10_000_000
MAX_HORIZON_STEPS = 100_000
#: Largest team any command accepts (defined with the other shared bounds in
#: :mod:`workbench.validation`; named here too, where the team is built).
MAX_ROBOTS = V.MAX_ROBOTS
#: Largest trajectory a run may record: the simulator preallocates its arrays, so a run that
#: would need more fails at construction, naming the settings to change, instead of
#: allocating gigabytes first.
MAX_RUN_BYTES = 4 * 2**30
#: Largest initial offset half-width [m, rad, m/s]: beyond it poses lose every digit of the
#: formation and products in the error map overflow.
MAX_SPREAD = 1e6


@dataclass(frozen=True)
class Timing:
    """Time grid.

    Parameters
    ----------
    step : float
        T [s]: the learning interval of the integral-RL update and the plant's RK4 step.
    horizon : float
        t_p [s]: the prediction horizon, a whole multiple of ``step`` (paper: 20 T).
    control_interval : float
        t_c [s]: how long each control action is held, a whole multiple of ``step``.
    duration : float
        t_sim [s]: simulated time.
    substeps : int
        RK4 sub-steps of the plant per ``step`` (1 = one RK4 step per T).
    """

    step: float = 0.05
    horizon: float = 1.0
    control_interval: float = 0.05
    duration: float = 20.0
    substeps: int = 1

    def __post_init__(self):
        V.real("timing.step", self.step, low=0.0, low_open=True)
        V.real("timing.horizon", self.horizon, low=0.0, low_open=True)
        V.real("timing.control_interval", self.control_interval, low=0.0, low_open=True)
        V.real("timing.duration", self.duration, low=0.0, low_open=True)
        V.integer("timing.substeps", self.substeps, low=1, high=1000)
        if self.duration < self.control_interval * (1 - 1e-9):
            raise ConfigError("timing.duration", f"must be at least one control interval (timing.control_interval = "
                              f"{self.control_interval:g} s), got {self.duration:g} s")
        if self.duration / self.step > MAX_STEPS:
            raise ConfigError("timing.duration", f"gives {self.duration / self.step:.3g} steps of timing.step = "
                              f"{self.step:g} s; at most {MAX_STEPS} are allowed")
        if self.horizon / self.step > MAX_HORIZON_STEPS:
            raise ConfigError("timing.step", f"timing.horizon / timing.step = {self.horizon / self.step:.3g}; "
                              f"at most {MAX_HORIZON_STEPS} prediction steps are allowed")
        for name in ("horizon", "control_interval"):
            ratio = getattr(self, name) / self.step
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                raise ConfigError(f"timing.{name}", f"must be a whole multiple (>= 1) of timing.step = {self.step}, got {getattr(self, name)}")

    @property
    def horizon_steps(self) -> int:
        """N = t_p / T."""
        return int(round(self.horizon / self.step))

    @property
    def control_steps(self) -> int:
        """Z = t_c / T."""
        return int(round(self.control_interval / self.step))

    @property
    def n_control(self) -> int:
        """Number of control calls in a run."""
        return int(math.floor(self.duration / self.control_interval + 1e-9))


#: Largest ratio of the cost weights' eigenvalues (Q_block, R_s and R_a together), and the
#: range [1/MAX_WEIGHT_SPREAD, MAX_WEIGHT_SPREAD] of each.  The LQR's DARE and the
#: certificate's game Riccati and SDP lose about log10(spread) of the 16 digits of a double: at
#: 1e8 (the square root of 1/eps) half remain, which is the SDP solver's own accuracy (Clarabel,
#: 1e-8).  Where the solvers actually fail is recorded in docs/measurements.md.
MAX_WEIGHT_SPREAD = 1e8

COST_PRESETS = {
    # The paper's eq. (control_parameter_1).  With these the game is ill-posed for beta >= 0.2
    # (docs/model.md): R_s^-1 - beta R_a^-1 = (2 - 10 beta) I.
    "paper": {"state_weight": 1.0, "defence_weight": 0.5, "attack_weight": 0.1},
    # R_s smaller than R_a, as the paper's own Remark asks: certificates exist for all beta.
    "consistent": {"state_weight": 1.0, "defence_weight": 0.1, "attack_weight": 0.5},
}


@dataclass(frozen=True)
class Costs:
    """Weights of the stage cost r_i = |x_{N_i}|^2_{Q_i} + |u_s,i|^2_{R_s} - beta_t |u_a,i|^2_{R_a}.

    Parameters
    ----------
    preset : {"paper", "consistent"}
        Fills the weights not given explicitly.
    state_weight : NX x NX or scalar, optional
        Per-robot block of Q_i; Q_i = blockdiag(state_weight, ..., state_weight) over N_i
        (paper: Q_i = I_8 with one neighbour).  A scalar s means s I.
    defence_weight : NU x NU or scalar, optional
        R_s.
    attack_weight : NU x NU or scalar, optional
        R_a.
    terminal_bound : float
        The bound P_i <= terminal_bound I of the terminal penalty x_i'P_i x_i that the
        certificate synthesises (``workbench.terminal_penalty``; ``lmi --p-max`` overrides it).
        A P at the bound usually means the inequality is only approached as P grows without
        bound.  The default leaves room for long teams, whose block-diagonal P grows with the
        team (how fast, per graph, and where small teams stop depending on the bound:
        docs/measurements.md section 4).
    dims : (int, int)
        (NX, NU) of the robot model, set by :class:`Problem` from its robot (not a
        configuration key); the unicycle's by default.
    """

    preset: str = "paper"
    state_weight: object = None
    defence_weight: object = None
    attack_weight: object = None
    terminal_bound: float = 1e5
    dims: tuple[int, int] = (4, 2)

    def __post_init__(self):
        V.choice("costs.preset", self.preset, tuple(COST_PRESETS))
        object.__setattr__(self, "terminal_bound", V.real("costs.terminal_bound", self.terminal_bound, low=0.0,
                                                          low_open=True))
        base = COST_PRESETS[self.preset]
        nx, nu = self.dims
        for name, n in (("state_weight", nx), ("defence_weight", nu), ("attack_weight", nu)):
            value = getattr(self, name)
            value = base[name] if value is None else value
            if np.isscalar(value):   # kept as given: s I of whatever the robot's dimension
                object.__setattr__(self, name, V.real(f"costs.{name}", value, low=0.0, low_open=True))
            else:
                object.__setattr__(self, name, V.freeze(V.spd(f"costs.{name}", value, n)))

        self._check_conditioning()

    def _check_conditioning(self) -> None:
        """Every eigenvalue of Q_block, R_s, R_a in [1/MAX_WEIGHT_SPREAD, MAX_WEIGHT_SPREAD], and
        the largest over the smallest of all three at most MAX_WEIGHT_SPREAD (the controllers
        depend on the weights' ratios only; the spread is what the solvers must resolve)."""
        nx, nu = self.dims
        eig = {name: np.linalg.eigvalsh(self._matrix(getattr(self, name), n))
               for name, n in (("state_weight", nx), ("defence_weight", nu), ("attack_weight", nu))}
        lo, hi = 1.0 / MAX_WEIGHT_SPREAD, MAX_WEIGHT_SPREAD
        for name, e in eig.items():
            if e.min() < lo or e.max() > hi:
                raise ConfigError(f"costs.{name}", f"eigenvalues must be in [{lo:g}, {hi:g}], got {e.min():.3g} .. "
                                                   f"{e.max():.3g} (scale all weights together: only their ratios "
                                                   f"change the controllers)")
        small = min(eig, key=lambda k: eig[k].min())
        large = max(eig, key=lambda k: eig[k].max())
        spread = eig[large].max() / eig[small].min()
        if spread > MAX_WEIGHT_SPREAD:
            worst = small if abs(math.log(eig[small].min())) >= abs(math.log(eig[large].max())) else large
            raise ConfigError(f"costs.{worst}", f"the weights' eigenvalues span {eig[small].min():.3g} ({small}) to "
                                                f"{eig[large].max():.3g} ({large}), a ratio of {spread:.3g}; at most "
                                                f"{MAX_WEIGHT_SPREAD:g} (MAX_WEIGHT_SPREAD)")

    def _matrix(self, value, n: int) -> np.ndarray:
        return value * np.eye(n) if np.isscalar(value) else np.array(value)

    @property
    def Q_block(self) -> np.ndarray:
        """Per-robot block of Q_i [NX, NX]."""
        return self._matrix(self.state_weight, self.dims[0])

    @property
    def R_s(self) -> np.ndarray:
        """[NU, NU]."""
        return self._matrix(self.defence_weight, self.dims[1])

    @property
    def R_a(self) -> np.ndarray:
        """[NU, NU]."""
        return self._matrix(self.attack_weight, self.dims[1])

    def Q(self, slots: int) -> np.ndarray:
        """Q_i for a neighbourhood of ``slots`` neighbours: [NX (K+1), NX (K+1)]."""
        return np.kron(np.eye(slots + 1), self.Q_block)


@dataclass(frozen=True)
class Limits:
    """Input boxes and the divergence bound.

    Bounded inputs are the actuator limits the paper's convergence proof assumes
    (|u| <= rho); they also make the min-max game well-posed (docs/model.md).

    Parameters
    ----------
    defence_bound : NU floats
        |u_s,c| <= bound_c per input channel (unicycle: [rad/s], [m/s^2]).
    attack_bound : NU floats
        |u_a,c| <= bound_c.
    divergence_bound : float
        A run stops as ``diverged`` when any |x_i| entry exceeds this.
    """

    defence_bound: tuple[float, float] = (2.0, 2.0)
    attack_bound: tuple[float, float] = (1.0, 1.0)
    divergence_bound: float = 100.0

    def __post_init__(self):
        for name in ("defence_bound", "attack_bound"):
            arr = V.matrix(f"limits.{name}", getattr(self, name), (None,))
            if np.any(arr < 0):
                raise ConfigError(f"limits.{name}", f"must be >= 0, got {arr.tolist()}")
            object.__setattr__(self, name, V.freeze(arr))
        V.real("limits.divergence_bound", self.divergence_bound, low=0.0, low_open=True)

    @property
    def defence_box(self) -> np.ndarray:
        return np.array(self.defence_bound)

    @property
    def attack_box(self) -> np.ndarray:
        return np.array(self.attack_bound)


@dataclass(frozen=True)
class InitialCondition:
    """Random initial offsets from the desired formation.

    Parameters
    ----------
    spread : float or NQ floats
        Half-widths of the uniform offsets of the pose coordinates (unicycle: p_x [m], p_y [m],
        theta [rad], v [m/s]) from the desired pose at t = 0; a scalar applies to every
        coordinate (paper: 0.5 each).  At most :data:`MAX_SPREAD`.
    """

    spread: float | tuple[float, ...] = 0.5

    def __post_init__(self):
        if np.isscalar(self.spread):
            arr = np.array(V.real("initial.spread", self.spread))
        else:
            arr = V.matrix("initial.spread", self.spread, (None,))
        if np.any(arr < 0) or np.any(arr > MAX_SPREAD):
            raise ConfigError("initial.spread", f"must be in [0, {MAX_SPREAD:g}], got {arr.tolist()}")
        object.__setattr__(self, "spread", V.freeze(arr))

    def half_widths(self, nq: int) -> np.ndarray:
        """The spread of each of the ``nq`` pose coordinates [nq]."""
        arr = np.asarray(self.spread, float)
        return np.full(nq, float(arr)) if arr.ndim == 0 else arr


@dataclass(frozen=True)
class Problem:
    """A multi-robot secure-control problem: everything a back-end or the simulator needs.

    Parameters
    ----------
    robots : int, optional
        M.  Fixed by the task for affine and containment (and by explicit offsets).
    convention : {"broadcast", "literal"}
        Error-state convention (docs/model.md).  ``broadcast``: x_i3, x_i4 relative to the
        reference for every robot (closes the dynamics in x_{N_i}).
    robot_kind : {"unicycle", "kinematic-unicycle"}
        The robot model (:mod:`workbench.robots`; ``[robot] kind`` in a configuration file).
    task, graph, reference, timing, costs, limits, attack, initial, noise, detector
        The settings dataclasses (see the module docstring).  ``noise`` and ``detector`` are
        off by default; a detector needs noise and a window of at most the run's control steps.

    Examples
    --------
    >>> from workbench import Problem, AttackSpec
    >>> problem = Problem(robots=4, attack=AttackSpec(model="linear", probability=0.5))
    >>> problem.robots, problem.neighbourhood_dim
    (4, 8)
    """

    robots: int | None = None
    convention: str = "broadcast"
    robot_kind: str = DEFAULT_ROBOT
    task: Task = field(default_factory=Task)
    graph: Graph = field(default_factory=Graph)
    reference: Reference = field(default_factory=Reference)
    timing: Timing = field(default_factory=Timing)
    costs: Costs = field(default_factory=Costs)
    limits: Limits = field(default_factory=Limits)
    attack: AttackSpec = field(default_factory=AttackSpec)
    initial: InitialCondition = field(default_factory=InitialCondition)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    detector: DetectorSpec = field(default_factory=DetectorSpec)

    def __post_init__(self):
        for f, cls in (("task", Task), ("graph", Graph), ("reference", Reference), ("timing", Timing),
                       ("costs", Costs), ("limits", Limits), ("attack", AttackSpec), ("initial", InitialCondition),
                       ("noise", NoiseSpec), ("detector", DetectorSpec)):
            if not isinstance(getattr(self, f), cls):
                raise ConfigError(f, f"must be a {cls.__name__}, got {type(getattr(self, f)).__name__}")
        V.choice("convention", self.convention, CONVENTIONS)
        V.choice("robot.kind", self.robot_kind, tuple(ROBOT_KINDS))
        robot = self.robot
        if self.costs.dims != (robot.NX, robot.NU):
            object.__setattr__(self, "costs", replace(self.costs, dims=(robot.NX, robot.NU)))
        for name in ("defence_bound", "attack_bound"):
            if len(getattr(self.limits, name)) != robot.NU:
                raise ConfigError(f"limits.{name}", f"needs {robot.NU} entries (one per input of the {robot.kind}: "
                                  f"{', '.join(robot.input_names)}), got {len(getattr(self.limits, name))}")
        self.attack.check_dimensions(robot)
        spread = np.asarray(self.initial.spread)
        if spread.ndim and spread.shape != (robot.NQ,):
            raise ConfigError("initial.spread", f"needs one number or {robot.NQ} (one per pose coordinate of the "
                              f"{robot.kind}: {', '.join(robot.pose_names)}), got {spread.size}")
        self.noise.check_dimensions(robot)
        requested = None if self.robots is None else V.team_size("robots", self.robots)
        object.__setattr__(self, "robots", V.team_size("robots", self.task.team_size(requested)))
        need = self.run_bytes
        if need > MAX_RUN_BYTES:
            raise ConfigError("timing.duration", f"a run of {self.robots} robots over {self.timing.n_control} control "
                              f"steps records about {need / 2**30:.3g} GiB; at most {MAX_RUN_BYTES / 2**30:g} GiB "
                              "are allowed (shorten timing.duration, lengthen timing.control_interval or use fewer robots)")
        self.attack.probabilities(self.robots)  # validates the length of a beta vector
        self.reference.check_timing(self.timing.step, self.timing.duration)
        _ = self.phases  # validates graph and task geometry now, not at first use
        self.detector.check_problem(self)

    # ------------------------------------------------------------------ derived
    @cached_property
    def phases(self) -> tuple[tuple[float, Coupling], ...]:
        """``((start_time, Coupling), ...)``: the task's piecewise-constant coupling."""
        return self.task.phases(self.graph, self.robots)

    def coupling(self, t: float) -> Coupling:
        """The coupling in force at time ``t`` [s]."""
        current = self.phases[0][1]
        for start, c in self.phases:
            if t + 1e-12 >= start:
                current = c
        return current

    @property
    def slots(self) -> int:
        """K: neighbour slots per robot (fixed for the whole run)."""
        return self.phases[0][1].slots

    @cached_property
    def robot(self) -> RobotModel:
        """The robot model (dimensions ``NX``, ``NU``, the CasADi plant and error map)."""
        return robot_model(self.robot_kind)

    @property
    def neighbourhood_dim(self) -> int:
        """n = NX (K + 1), the dimension of x_{N_i}."""
        return self.robot.NX * (self.slots + 1)

    @cached_property
    def model(self) -> ErrorModel:
        """The controller-side error model (CasADi, derived by AD)."""
        return ErrorModel.build(self.slots, self.convention, self.robot)

    @property
    def run_bytes(self) -> int:
        """Bytes of the arrays a run records (poses, errors, neighbourhood states, inputs, costs),
        from the grid alone, before anything is allocated."""
        samples = self.timing.n_control + 1
        r = self.robot
        per_robot = r.NQ + r.NX + self.neighbourhood_dim + 2 * r.NU + 1 + 1   # q, x, x_N, u_s, u_a, beta_t, r
        per_robot += r.NQ * self.noise.on + 2 * self.detector.on               # q_meas; statistic, alarm
        return 8 * samples * self.robots * per_robot

    @property
    def beta(self) -> np.ndarray:
        """Attack probabilities beta_i [M]."""
        return self.attack.probabilities(self.robots)

    @property
    def Q(self) -> np.ndarray:
        """Q_i [n, n] (the same for every robot: padding slots carry zero states)."""
        return self.costs.Q(self.slots)

    def model_parameters(self, t: float) -> np.ndarray:
        """Error-model parameters of every robot at time ``t``: [M, 2K + 3]."""
        ref = self.reference.sample(t)
        return ErrorModel.parameters(self.coupling(t), float(ref.q[3]), float(ref.yaw_rate))

    def linearise(self, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """A_{N_i} [M, NX, n] and B_i [M, NX, NU] at the origin, at the reference of time ``t``."""
        return self.model.linearise(self.model_parameters(t))

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Initial poses [M, NQ]: desired poses at t = 0 plus uniform offsets in [-spread, spread]."""
        q0 = self.robot.desired_poses(self.reference.sample(0.0).q, self.coupling(0.0))
        spread = self.initial.half_widths(self.robot.NQ)
        return q0 + rng.uniform(-1.0, 1.0, size=q0.shape) * spread

    def replace(self, **changes) -> "Problem":
        """A copy with some top-level fields replaced (validated again)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"Problem.replace() got unknown fields: {sorted(unknown)}")
        return replace(self, **changes)
