"""Closed-loop simulation on the true plant of the problem's robot model, batched over robots.

Per control step t_k = k t_c (do-mpc style: configure, then ``run``):

1. measure x = h(q, q_r) and gather x_{N_i} (one fancy-indexing op for the whole team);
2. ``u_s = clip(controller.act(obs), defence box)``, timed;
3. ``attack.observe(obs, u_s)`` (a learning attacker learns against the defence just applied),
   then ``u_a = clip(attack(t, x, x_N), attack box)``; ``beta_t`` from the pre-drawn activations;
4. apply ``u = u_s + beta_t u_a`` relative to the reference's nominal inputs (unicycle:
   ``omega_i = omega_r - u_1``, ``a_i = a_r - u_2``), held over t_c, and integrate the plant
   (the robot model's CasADi plant replayed on [M] columns) with RK4 (Z x substeps steps; the
   reference's nominal inputs are evaluated at every RK stage, so a reference segment switch
   inside a step is honoured).

With ``[noise]`` on (:mod:`workbench.noise`), step 1 measures the poses q_meas = q + v that the
controller and the attack see, and step 4 adds the process noise w to the true poses after the
RK4 step.  With ``[detector]`` on (:mod:`workbench.detectors`), the run's residual detector is
calibrated before the run and applied to its measured poses after it.

The error ODE is never integrated as the plant (docs/model.md).  A run whose state becomes
non-finite or leaves ``limits.divergence_bound`` stops and is marked ``diverged``.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from .attacks import AttackPolicy, AttackSpec, NoAttack, draw_activation, make_attack
from .controller import ActError, Controller, Observation, claimed
from .detectors import (MODEL_SEED, DetectorSpec, detect, model_normalised, normalised, residual_variance,
                        residuals, statistic)
from .errors import ConfigError
from .model import ErrorModel
from .noise import NoiseSource
from .plant import advance, rk4_step  # noqa: F401  (rk4_step re-exported: the plant's step)
from .trajectory import Trajectory


class Simulator:
    """Closed loop of one problem, one controller and one attack.

    Parameters
    ----------
    problem : Problem
    controller : Controller
    attack : AttackPolicy, optional
        Default: built from ``problem.attack``.
    """

    def __init__(self, problem, controller: Controller | None, attack: AttackPolicy | None = None):
        self.problem = problem
        self.controller = controller
        self.attack = attack if attack is not None else make_attack(problem.attack)

    # ------------------------------------------------------------------ one step, for callers that drive the loop
    def observe(self, q: np.ndarray, t: float, step: int = 0) -> Observation:
        """The observation at time ``t`` of the poses ``q`` [M, NQ]: x = h(q, q_r) [M, NX] and
        x_N [M, n] (what :meth:`run` hands the controller at control step ``step``)."""
        return self._observe(q, t, step)[0]

    def advance(self, q: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        """The poses one control interval after ``t`` with the input ``u`` [M, NU] held (RK4)."""
        return advance(self.problem, q, u, t)

    def run(self, rng: np.random.Generator, *, initial_state: np.ndarray | None = None,
            activation: np.ndarray | None = None) -> Trajectory:
        """Simulate one run.

        Random numbers are drawn from ``rng`` in a fixed order: initial state, activation
        sequence, the attack's child seed, the controller's child seed, then -- only when the
        problem has noise -- the noise's child seed (:mod:`workbench.noise`) and -- only when
        its detector calibrates -- the calibration's child seed
        (:func:`calibrate`, run before the attack and the controller are
        reset for this run).  Passing ``initial_state`` and ``activation`` explicitly (as a
        study cell does, to give every controller the same ones) skips their draws.  A
        controller whose ``act`` raises stops the run with
        :class:`~workbench.controller.ActError` (the original exception as its cause).

        With noise on, the controller and the attack observe the measured poses
        q_meas = q + v; the plant, the divergence check, the logged ``q``, ``x``, ``x_n`` and the
        stage cost use the true poses; the measured ones are ``Trajectory.q_meas``.  With a
        detector on, ``Trajectory.detection`` holds its statistic, threshold and alarms.
        """
        _check_generator(rng)
        with claimed(self.controller):  # one run at a time per controller object
            return self._simulate(rng, initial_state, activation, detector=self.problem.detector.on)

    def _simulate(self, rng, initial_state=None, activation=None, *, detector: bool = False) -> Trajectory:
        """:meth:`run`; ``detector`` False skips the detector (the calibration's own runs)."""

        p = self.problem
        n = p.timing.n_control
        q, act, attack_seed, controller_seed, noise = self._streams(rng, initial_state, activation)
        calibration = None
        if detector:
            spec = p.detector
            calibration = (calibrate(p, self.controller, rng.integers(2**63)) if spec.threshold is None else
                           {"source": "given", "kind": spec.kind, "threshold": spec.threshold})
        self.attack.reset(p, np.random.default_rng(attack_seed))
        self.controller.reset(p, np.random.default_rng(controller_seed))
        log = _Log(p, noise is not None)
        end = (n, "ok", float("nan"), "")      # (last sample, status, diverged_at, reason)
        for k in range(n + 1):
            t = log.t[k]
            obs, q_ref = self._observe(q, t, k)
            if noise is not None:  # the controller and the attack see q_meas; the log keeps the truth
                log.measured(k, noise.measure(q))
                seen = self._observe(log.q_meas[k], t, k, obs, q_ref)[0]
            else:
                seen = obs
            log.state(k, q, obs, q_ref)
            reason = self._state_fault(q, obs.x)
            if reason:
                end = (k, "diverged", t, reason)
                break
            if k == n:
                break
            us = self._defence(seen, log, k)
            if us is None:
                end = (k, "diverged", t, "controller output not finite")
                break
            self.attack.observe(seen, us)
            ua = np.clip(self.attack(t, seen.x, seen.x_n), -p.limits.attack_box, p.limits.attack_box)   # [M, NU]
            log.inputs(k, obs.x_n, us, ua, act[k])
            q = self.advance(q, us + act[k][:, None] * ua, t)
            if noise is not None:
                q = noise.disturb(q)
        traj = log.trajectory(*end, act, self.controller.summary())
        if detector:
            traj.detection = detect(traj, p, calibration["threshold"], calibration)
        return traj

    def _streams(self, rng, initial_state=None, activation=None):
        """The run's draws in their order (:meth:`run`): initial poses [M, NQ], activations
        [N, M], the attack's and the controller's child seeds, and the noise source (None
        without noise)."""
        p = self.problem
        q, act = self._start(rng, initial_state, activation)
        attack_seed, controller_seed = rng.integers(2**63), rng.integers(2**63)
        noise = NoiseSource(p.noise, (p.robots, p.robot.NQ), rng.integers(2**63)) if p.noise.on else None
        return q, act, attack_seed, controller_seed, noise

    def _start(self, rng, initial_state, activation) -> tuple[np.ndarray, np.ndarray]:
        """Initial poses [M, NQ] and activations [N, M], drawn from ``rng`` unless given."""
        p = self.problem
        n, m = p.timing.n_control, p.robots
        q = p.initial_state(rng) if initial_state is None else np.array(initial_state, float)
        act = draw_activation(rng, p.beta, n) if activation is None else np.asarray(activation, bool)
        if act.shape != (n, m):
            raise ValueError(f"activation: expected shape ({n}, {m}), got {act.shape}")
        return q, act

    def _observe(self, q: np.ndarray, t: float, step: int, like: Observation | None = None,
                 q_ref: np.ndarray | None = None) -> tuple[Observation, np.ndarray]:
        """:meth:`observe` and the reference pose [4] it measured against; ``like`` (an
        observation of the same step) and its ``q_ref`` reuse its coupling and reference sample."""
        p = self.problem
        if like is not None:
            x = p.robot.error_state(q, q_ref, like.coupling, p.convention)                   # [M, NX]
            return Observation(t, step, x, like.coupling.gather(x), like.params, like.coupling, like.beta), q_ref
        coupling = p.coupling(t)
        ref = p.reference.sample(t)
        x = p.robot.error_state(q, ref.q, coupling, p.convention)                        # [M, NX]
        # = p.model_parameters(t) (tied by tests/test_simulator.py) from the reference sampled once:
        # a sample costs ~30 us, a fifth of the bare simulator step at M = 100
        params = ErrorModel.parameters(coupling, float(ref.q[3]), float(ref.yaw_rate))  # [M, 2K + 3]
        return Observation(t, step, x, coupling.gather(x), params, coupling, p.beta), ref.q

    def _state_fault(self, q: np.ndarray, x: np.ndarray) -> str:
        """Why the state ends the run ('' while it is finite and inside the divergence bound)."""
        if not (np.isfinite(q).all() and np.isfinite(x).all()):
            return "state not finite"
        bound = self.problem.limits.divergence_bound
        return f"|x| > {bound}" if np.abs(x).max() > bound else ""

    def _defence(self, obs: Observation, log: "_Log", k: int) -> np.ndarray | None:
        """The controller's u_s [M, NU] clipped to the defence box (its act timed into ``log``);
        ``None`` if it is not finite."""
        p = self.problem
        start = time.perf_counter()
        try:
            us = self.controller.act(obs)
        except Exception as exc:
            raise ActError(type(self.controller).__name__, k, obs.t, exc) from exc
        log.compute[k] = time.perf_counter() - start
        m, nu = p.robots, p.robot.NU
        if np.shape(us) != (m, nu):  # a plug-in's wrong shape would otherwise broadcast silently or fail deep
            raise ConfigError("controller", f"{type(self.controller).__name__}.act returned shape "
                                            f"{np.shape(us)}; expected ({m}, {nu}) = (robots, inputs)")
        if not np.isfinite(us).all():
            return None
        return np.clip(us, -p.limits.defence_box, p.limits.defence_box)                   # [M, NU]


class _Log:
    """The buffers of one run, cut to the samples reached by :meth:`trajectory`."""

    def __init__(self, problem, measured: bool = False):
        p, timing = problem, problem.timing
        n, m, robot = timing.n_control, p.robots, p.robot
        nq, nx, nu = robot.NQ, robot.NX, robot.NU
        self.problem = p
        self.t = np.arange(n + 1) * timing.control_interval
        self.q, self.x = np.zeros((n + 1, m, nq)), np.zeros((n + 1, m, nx))
        self.x_n = np.zeros((n + 1, m, p.neighbourhood_dim))
        self.q_ref = np.zeros((n + 1, 4))
        self.u_s, self.u_a, self.r = np.zeros((n, m, nu)), np.zeros((n, m, nu)), np.zeros((n, m))
        self.compute = np.zeros(n)
        self.q_meas = np.zeros((n + 1, m, nq)) if measured else None

    def measured(self, k: int, q_meas) -> None:
        self.q_meas[k] = q_meas

    def state(self, k: int, q, obs: Observation, q_ref) -> None:
        self.q[k], self.x[k], self.x_n[k], self.q_ref[k] = q, obs.x, obs.x_n, q_ref

    def inputs(self, k: int, x_n, us, ua, active) -> None:
        """The inputs of step k and its reward r = x_N' Q x_N + u_s' R_s u_s - beta_t u_a' R_a u_a."""
        p = self.problem
        Q, R_s, R_a = p.Q, p.costs.R_s, p.costs.R_a
        self.u_s[k], self.u_a[k] = us, ua
        self.r[k] = (np.einsum("ma,ab,mb->m", x_n, Q, x_n) + np.einsum("ma,ab,mb->m", us, R_s, us)
                     - active * np.einsum("ma,ab,mb->m", ua, R_a, ua))

    def trajectory(self, last: int, status: str, diverged_at: float, reason: str, act, summary) -> Trajectory:
        """States for samples 0 .. last (the diverging one included), inputs for 0 .. last - 1."""
        k = last
        return Trajectory(self.t[:k + 1], self.q[:k + 1], self.x[:k + 1], self.x_n[:k + 1], self.q_ref[:k + 1],
                          self.u_s[:k], self.u_a[:k], act[:k].astype(float), self.r[:k], self.compute[:k],
                          status, diverged_at, reason, summary, self.problem.robot.pose_names,
                          None if self.q_meas is None else self.q_meas[:k + 1])


def _check_generator(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: must be a numpy.random.Generator (numpy.random.default_rng(seed)), got "
                        f"{type(rng).__name__} {rng!r}"[:200])


def simulate(problem, controller: Controller, rng: np.random.Generator, attack: AttackPolicy | None = None,
             **kwargs) -> Trajectory:
    """Shorthand for ``Simulator(problem, controller, attack).run(rng, **kwargs)``.

    Raises
    ------
    TypeError
        Naming the argument, for a ``problem`` that is not a :class:`~workbench.Problem`, a
        ``controller`` without the controller protocol's ``reset`` and ``act``
        (:class:`~workbench.controller.Controller`; a back-end name such as ``"lqr"`` is built
        by ``solvers.registry.make_controller``), an
        ``attack`` without the attack protocol (:class:`~workbench.attacks.AttackPolicy`) or
        ``rng`` that is not a ``numpy.random.Generator``.
    """
    from .problem import Problem

    if not isinstance(problem, Problem):
        raise TypeError(f"problem: must be a workbench.Problem, got {type(problem).__name__}")
    # the controller protocol, not the base class: plug-ins need not subclass Controller
    if not all(callable(getattr(controller, name, None)) for name in ("reset", "act")):
        hint = (f" (build a back-end by name with solvers.registry.make_controller({controller!r}))"
                if isinstance(controller, str) else "")
        raise TypeError(f"controller: must be a controller object with reset(problem, rng) and act(obs) (a "
                        f"workbench.Controller), got {type(controller).__name__}{hint}"[:300])
    if attack is not None and not (callable(attack) and all(callable(getattr(attack, k, None)) for k in ("reset", "observe"))):
        raise TypeError(f"attack: must be None or an attack policy with reset, observe and __call__ (a "
                        f"workbench.attacks.AttackPolicy), got {type(attack).__name__}")
    _check_generator(rng)
    return Simulator(problem, controller, attack).run(rng, **kwargs)


def measured_poses(problem, q: np.ndarray, seed) -> np.ndarray:
    """The measured poses q_meas = q + v [k, M, NQ] of the run of ``problem`` from
    ``numpy.random.default_rng(seed)`` (initial poses and activations drawn, as ``workbench run``
    does) whose true poses are ``q`` [k, M, NQ], e.g. read back from its trajectory.csv: the
    measurement noise v(0 .. k-1) drawn again in the run's order, nothing simulated.  Equal to the
    run's ``Trajectory.q_meas`` up to the precision ``q`` was saved with."""
    q = np.asarray(q, float)
    noise = Simulator(problem, None, NoAttack())._streams(np.random.default_rng(seed))[4]
    if noise is None:
        return q.copy()
    return np.stack([noise.measure(qk) for qk in q])  # one draw of v per sample, in time order


# ---------------------------------------------------------------------------- detector calibration
# Here rather than in workbench.detectors: both run the plant, and the simulator calls them.
def calibrate(problem, controller, seed, spec: DetectorSpec | None = None) -> dict:
    """The threshold of ``problem``'s detector (or ``spec``) calibrated on attack-free runs, or
    (``calibration = "model"``) on the noise model's attack-free residual law.

    Parameters
    ----------
    problem : Problem
        Its noise and timing; the runs use it unchanged, with the attack input zero.
    controller : Controller
        The defender (reset at the start of every calibration run; unused by ``model``).
    seed : int or numpy.random.SeedSequence
        The calibration's own stream: run j draws from its j-th spawned child (unused by
        ``model``, which draws from its fixed stream ``SeedSequence(MODEL_SEED)``).
    spec : DetectorSpec, optional
        Default: ``problem.detector``.

    Returns
    -------
    dict
        ``source`` (``calibrated``; ``model`` with ``model_seed`` and no runs), ``threshold`` h, ``false_alarm`` (the target alpha),
        ``achieved_rate`` (the fraction of calibration robot-steps with g > h), ``runs``,
        ``steps`` (control steps of all runs), ``robot_steps`` (finite statistics pooled),
        ``diverged`` (calibration runs that stopped early).
    """
    spec = problem.detector if spec is None else spec
    if spec.calibration == "model":
        # the attack does not enter the model's law: runs of one problem under any attack share it
        return dict(_model_calibration(problem.replace(attack=AttackSpec()), spec))
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    sim = Simulator(problem, controller, NoAttack())
    variance = residual_variance(problem)
    blocks, steps, diverged = [], 0, 0
    for child in seq.spawn(spec.calibration_runs):
        traj = sim._simulate(np.random.default_rng(child))
        e, dof = normalised(residuals(traj, problem), variance)                   # [n_j, M]
        blocks.append(e)
        steps += e.shape[0]
        diverged += traj.status != "ok"
    # one column per (run, robot), runs cut short by a divergence padded with NaN (no statistic)
    n = max(b.shape[0] for b in blocks)
    e = np.concatenate([np.vstack([b, np.full((n - b.shape[0], b.shape[1]), np.nan)]) for b in blocks], axis=1)
    h, achieved, pooled = _threshold(e, spec, dof)
    return {"source": "calibrated", "kind": spec.kind, "threshold": h, "false_alarm": spec.false_alarm,
            "achieved_rate": achieved, "runs": spec.calibration_runs, "steps": int(steps),
            "robot_steps": pooled, "diverged": int(diverged)}


@functools.lru_cache(maxsize=64)
def _model_calibration(problem, spec: DetectorSpec) -> dict:
    """:func:`calibrate` with ``calibration = "model"`` (deterministic: cached per process)."""
    e, dof = model_normalised(problem)                                            # [n, C]
    h, achieved, pooled = _threshold(e, spec, dof)
    return {"source": "model", "kind": spec.kind, "threshold": h, "false_alarm": spec.false_alarm,
            "achieved_rate": achieved, "robot_steps": pooled, "model_seed": MODEL_SEED}


def _threshold(e: np.ndarray, spec: DetectorSpec, dof: int) -> tuple[float, float, int]:
    """h from the attack-free normalised squares e [n, C] (NaN: no sample), the fraction of
    their finite robot-steps with g > h, and that count (module docstring of
    :mod:`workbench.detectors`, Calibration)."""

    def rate(h: float) -> tuple[float, int]:
        g = statistic(e, spec, dof, h)
        finite = np.isfinite(g)
        return float(np.sum(g[finite] > h) / max(finite.sum(), 1)), int(finite.sum())

    g = statistic(e, spec, dof)
    g = g[np.isfinite(g)]
    if g.size == 0:
        raise ConfigError("detector.calibration_runs", "the calibration runs gave no finite statistic "
                                                       "(every run diverged at once)")
    alpha = spec.false_alarm
    if spec.kind == "chi2":
        h = float(np.quantile(g, 1.0 - alpha, method="higher"))
    else:
        lo, hi = 0.0, float(g.max())          # without restarts nothing exceeds max(g): rate(hi) = 0
        while hi - lo > 1e-9 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if rate(mid)[0] <= alpha else (mid, hi)
        h = hi
    if h <= 0:  # the CUSUM sits at 0 most of the time: an alarm must need g above 0
        h = float(np.min(g[g > 0])) if np.any(g > 0) else math.ulp(0.0)
    achieved, pooled = rate(h)
    return h, achieved, pooled
