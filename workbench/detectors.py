r"""Residual detectors (``[detector]``): one per robot, chi-square or CUSUM on the one-step
residual of the defender's nominal model, and the detection metrics of a run.

Residual
--------
Each robot knows its own commanded defence input u_s,i(k) and its measured poses, so it can
predict its next pose under the nominal (attack-free, noise-free) model: the plant's RK4 flow
\Phi over one control interval with the reference's nominal inputs and u_s held (inputs are
relative to the reference, CONTRIBUTING).  Its residual at step k is

.. math::

    r_i(k) = q_{meas,i}(k+1) - \Phi(q_{meas,i}(k), u_{s,i}(k), t_k) \in R^{NQ},

the heading entry wrapped to (-pi, pi].  Without attack and noise r = 0 exactly (the same
integrator as the plant); an attack u_a adds about -t_c B u_a; noise adds
w(k) + v(k+1) - (\partial\Phi/\partial q) v(k).  The residual of step k is known at t_{k+1}:
an alarm of step k is raised at t_{k+1}.

Normalisation
-------------
Each residual is normalised by its attack-free covariance to leading order in t_c, the
*analytic* one from the noise levels: \Sigma = diag(\sigma_p^2 + 2 \sigma_m^2) (the Jacobian
\partial\Phi/\partial q = I + O(t_c)).  The O(t_c) terms it leaves out (and the correlation of
r(k) with r(k+1) through v(k+1)) are absorbed by the threshold, which is calibrated empirically.
Channels with no noise at all (\sigma_p = \sigma_m = 0) carry no attack-free residual and are
left out; d is the number of channels kept (NQ when every channel is noisy).  With
e_i(k) = r_i(k)' \Sigma^{-1} r_i(k) over those channels:

- ``chi2``: g_i(k) = \sum_{j = k - W + 1}^{k} e_i(j), the sliding sum over ``window`` W steps
  (over the steps so far during the first W - 1);
- ``cusum`` (Page's test): g_i(k) = max(0, S_i(k-1) + e_i(k) - d - \delta), drift
  \delta = ``cusum_drift``, with S_i(k) = g_i(k) except after an alarm, when the sum restarts,
  S_i(k) = 0 (S_i(-1) = 0).  Without the restart one attack would keep the sum above h for the
  rest of the run and every later step would count as an alarm; with it, an alarm says that the
  evidence gathered since the last alarm crosses h.

Robot i alarms at step k when g_i(k) > h.

Calibration
-----------
Unless ``threshold`` sets h, it is calibrated to the per-step alarm probability ``false_alarm``
= alpha: ``calibration_runs`` runs of the same problem and the same controller with the attack
input zero (the Bernoulli activations are drawn as usual, the attack policy is
:class:`~workbench.attacks.NoAttack`), the same noise levels and their own seeds (children of a
seed the run draws after its noise seed, so every controller of a study cell is calibrated on the
same runs).  For ``chi2`` h is the empirical (1 - alpha) quantile of g over all their
robot-steps (numpy's ``higher`` method: the fraction of calibration robot-steps above h is at
most alpha).  The CUSUM's statistic depends on h through its restarts, so its h is found by
bisection on the alarm rate of the calibration robot-steps (the smallest h found, to a relative
1e-9, whose rate is at most alpha).  The
threshold, the runs, steps, robot-steps, the target and the achieved rate are recorded
(:attr:`Detection.calibration`, a run's ``manifest.json`` under ``detector``).

``calibration = "model"`` replaces the runs by the residual's attack-free law under the noise
model itself: r(k) = w(k) + v(k+1) - A_k v(k), A_k = \partial\Phi/\partial q at the robots' desired
poses at t_k (finite differences of the plant's RK4 step), the exact linear-Gaussian law of the
attack-free residual up to second order in the noise (the controller drops out: u_s(k) is known
to the detector, so it cancels from r).  h is then the same empirical rule applied to
:data:`MODEL_ROBOT_STEPS` robot-steps of that law, drawn from one fixed stream
(``SeedSequence(MODEL_SEED)``): a deterministic function of the problem (noise levels, timing,
team, reference), so every run of a problem, whatever its controller or seed, and an attacker
trained against it, share one threshold, with a sampling error far below that of a few runs.
The alarms of one robot cluster (a window of W steps shares W - 1 residuals), so the per-run
false-alarm rate scatters several times more than a binomial count of its robot-steps would:
a handful of calibration runs gives a threshold whose alarm rate on fresh runs is off by a
large fraction of alpha.

For code that simulates its own rollouts (an attack trainer scoring candidates):
:func:`calibrate` once, then :func:`score` each rollout (or :func:`detect` and
:func:`detection_metrics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import validation as V
from .errors import ConfigError
from .plant import advance

KINDS = ("none", "chi2", "cusum")
#: How a threshold is calibrated: on attack-free runs, or on the noise model's residual law.
CALIBRATIONS = ("runs", "model")
#: Robot-steps of the noise model's residual that ``calibration = "model"`` draws.
MODEL_ROBOT_STEPS = 1_000_000
#: Entropy of the noise model's fixed stream (``calibration = "model"``).
MODEL_SEED = 20_261_222
#: Most calibration runs a detector may ask for (each costs a whole run).
MAX_CALIBRATION_RUNS = 10_000
#: Names of the detection metrics, in the order of runs.csv.
METRIC_NAMES = ("detection_rate", "false_alarm_rate", "time_to_detect", "undetected_robots")


@dataclass(frozen=True)
class DetectorSpec:
    """A residual detector on every robot (off by default).

    Parameters
    ----------
    kind : {"none", "chi2", "cusum"}
        ``chi2``: sliding-window sum of the normalised squared residuals; ``cusum``: the CUSUM
        g = max(0, g + e - d - cusum_drift) (module docstring).  ``none``: no detector.
    false_alarm : float
        alpha in (0, 1): the per-step alarm probability of one robot without attack that the
        calibration aims at.  Default 0.01.
    window : int
        W >= 1 control steps of the chi-square sum (at most the run's control steps, checked
        by :class:`~workbench.Problem`; not used by ``cusum``).  Default 5.
    cusum_drift : float
        delta >= 0 subtracted from every CUSUM increment beyond its attack-free mean d, so that
        the statistic falls back to 0 without attack.  Default 1.0.
    threshold : float, optional
        h > 0 set directly: skips the calibration.  Default: calibrated.
    calibration_runs : int
        Attack-free runs of the calibration (>= 1).  Default 5.  Every run with a detector and
        no ``threshold`` calibrates anew, so it costs 1 + calibration_runs runs (a sweep cell
        too); a study that wants one threshold per configuration calibrates once
        (:func:`calibrate`) and sets ``threshold``, or calibrates on the model.
    calibration : {"runs", "model"}
        ``runs``: on ``calibration_runs`` attack-free runs of the problem and its controller;
        ``model``: on :data:`MODEL_ROBOT_STEPS` robot-steps of the attack-free residual's law
        under the noise model (module docstring), no run and no controller, the same threshold
        for every run of the problem.  Default ``runs``.
    """

    kind: str = "none"
    false_alarm: float = 0.01
    window: int = 5
    cusum_drift: float = 1.0
    threshold: float | None = None
    calibration_runs: int = 5
    calibration: str = "runs"

    def __post_init__(self):
        V.choice("detector.kind", self.kind, KINDS)
        object.__setattr__(self, "false_alarm", V.real("detector.false_alarm", self.false_alarm, low=0.0, high=1.0,
                                                       low_open=True, high_open=True))
        object.__setattr__(self, "window", V.integer("detector.window", self.window, low=1))
        object.__setattr__(self, "cusum_drift", V.real("detector.cusum_drift", self.cusum_drift, low=0.0))
        if self.threshold is not None:
            object.__setattr__(self, "threshold", V.real("detector.threshold", self.threshold, low=0.0,
                                                         low_open=True))
        object.__setattr__(self, "calibration_runs", V.integer("detector.calibration_runs", self.calibration_runs,
                                                               low=1, high=MAX_CALIBRATION_RUNS))
        V.choice("detector.calibration", self.calibration, CALIBRATIONS)

    @property
    def on(self) -> bool:
        return self.kind != "none"

    def check_problem(self, problem) -> None:
        """Raise for a detector that the problem cannot support: no noise, a window longer than
        the run, or too few calibration robot-steps to resolve ``false_alarm``."""
        if not self.on:
            return
        if not problem.noise.on:
            raise ConfigError("detector.kind", f"{self.kind!r} needs noise ([noise] process or measurement > 0): "
                                               "without noise the residual is zero and any threshold is arbitrary")
        steps = problem.timing.n_control
        if self.window > steps:
            raise ConfigError("detector.window", f"must be in [1, {steps}] (the run's control steps), got {self.window}")
        samples = self.calibration_runs * steps * problem.robots
        if self.threshold is None and self.calibration == "runs" and samples * self.false_alarm < 1:
            raise ConfigError("detector.false_alarm", f"{self.false_alarm:g} cannot be calibrated on "
                              f"{samples} robot-steps (calibration_runs x steps x robots); at least "
                              f"1 / false_alarm = {math.ceil(1 / self.false_alarm)} are needed (raise "
                              "detector.calibration_runs or set detector.threshold)")


@dataclass(eq=False)
class Detection:
    """The detector's record of one run.

    Attributes
    ----------
    kind : str
    statistic : [n, M]   g_i(k) (NaN where the residual is not finite)
    threshold : float    h
    alarm : [n, M]       g_i(k) > h
    calibration : dict   how h was set (``source``: ``calibrated`` or ``given``, and for a
                         calibration its runs, steps, robot_steps, false_alarm and achieved_rate)
    """

    kind: str
    statistic: np.ndarray
    threshold: float
    alarm: np.ndarray
    calibration: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- residuals
def residual_variance(problem) -> np.ndarray:
    """The analytic attack-free residual variance sigma_p^2 + 2 sigma_m^2 per pose channel [NQ]."""
    nq = problem.robot.NQ
    return problem.noise.sigma_process(nq) ** 2 + 2.0 * problem.noise.sigma_measurement(nq) ** 2


def nominal_model(problem):
    """Phi(q, u, t) as a callable: the nominal model's poses [M, NQ] one control interval after
    ``t`` from poses ``q`` [M, NQ] with ``u`` [M, NU] held (the plant's own RK4 step,
    :func:`workbench.plant.advance`; no attack, no noise)."""
    return lambda q, u, t: advance(problem, q, u, t)


def residuals(traj, problem) -> np.ndarray:
    """r(k) = q_meas(k+1) - Phi(q_meas(k), u_s(k), t_k) [n, M, NQ], heading wrapped.

    The measured poses are ``traj.q_meas`` (the true poses ``traj.q`` for a run without
    measurement noise)."""
    from .robots import wrap_angle

    q = traj.q if getattr(traj, "q_meas", None) is None else traj.q_meas          # [n + 1, M, NQ]
    n = traj.u_s.shape[0]
    r = np.empty((n,) + q.shape[1:])                                             # [n, M, NQ]
    predict = nominal_model(problem)
    for k in range(n):  # a loop over time; each step is batched over robots
        r[k] = q[k + 1] - predict(q[k], traj.u_s[k], float(traj.t[k]))
    r[..., 2] = wrap_angle(r[..., 2])
    return r


def model_jacobians(problem) -> np.ndarray:
    """A_k = dPhi/dq at the desired poses at t_k, u = 0 [n, M, NQ, NQ] (central differences of
    the plant's RK4 step, all 2 NQ perturbations of all robots in one batched call per step)."""
    p, timing = problem, problem.timing
    n, m, nq = timing.n_control, p.robots, p.robot.NQ
    eps = 1e-6
    basis = np.concatenate([np.eye(nq), -np.eye(nq)]) * eps                      # [2 NQ, NQ]
    out = np.empty((n, m, nq, nq))
    for k in range(n):  # a loop over time; robots and perturbations are batched
        t = k * timing.control_interval
        q = p.robot.desired_poses(p.reference.sample(t).q, p.coupling(t))        # [M, NQ]
        qs = (q[None, :, :] + basis[:, None, :]).reshape(2 * nq * m, nq)         # [2 NQ M, NQ]
        nxt = advance(p, qs, np.zeros((2 * nq * m, p.robot.NU)), t).reshape(2 * nq, m, nq)
        out[k] = np.transpose((nxt[:nq] - nxt[nq:]) / (2 * eps), (1, 2, 0))       # [M, NQ(out), NQ(in)]
    return out


def model_normalised(problem, robot_steps: int = MODEL_ROBOT_STEPS,
                     seed: int = MODEL_SEED) -> tuple[np.ndarray, int]:
    """Normalised squares e [n, C] of the attack-free residual's law under the noise model,
    r(k) = w(k) + v(k+1) - A_k v(k) (module docstring), for C / M virtual runs of the problem's
    n control steps and M robots (C columns, at least ``robot_steps`` robot-steps), and d."""
    from .robots import wrap_angle

    p = problem
    n, m, nq = p.timing.n_control, p.robots, p.robot.NQ
    A = model_jacobians(p)                                                        # [n, M, NQ, NQ]
    sp, sm = p.noise.sigma_process(nq), p.noise.sigma_measurement(nq)             # [NQ]
    variance = residual_variance(p)
    runs = max(1, math.ceil(robot_steps / (n * m)))
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    chunk = max(1, 50_000 // (n * m))
    blocks, dof = [], 0
    for start in range(0, runs, chunk):
        c = min(chunk, runs - start)
        w = rng.standard_normal((n, c, m, nq)) * sp                               # [n, c, M, NQ]
        v = rng.standard_normal((n + 1, c, m, nq)) * sm                           # [n + 1, c, M, NQ]
        r = w + v[1:] - np.einsum("kmij,kcmj->kcmi", A, v[:-1])
        r[..., 2] = wrap_angle(r[..., 2])
        e, dof = normalised(r, variance)                                          # [n, c, M]
        blocks.append(e.reshape(n, c * m))
    return np.concatenate(blocks, axis=1), dof


def normalised(r: np.ndarray, variance: np.ndarray) -> tuple[np.ndarray, int]:
    """e = r' Sigma^-1 r over the noisy channels [..] and their count d."""
    keep = variance > 0
    e = np.sum(r[..., keep] ** 2 / variance[keep], axis=-1)
    return e, int(keep.sum())


def statistic(e: np.ndarray, spec: DetectorSpec, dof: int, threshold: float = math.inf) -> np.ndarray:
    """g [n, M] from the normalised squares e [n, M] (module docstring); the CUSUM restarts
    after every g > ``threshold`` (none with the default inf)."""
    if spec.kind == "chi2":
        # sliding sums as differences of running sums; a non-finite residual (a diverging
        # sample) makes every window that holds it NaN
        finite = np.isfinite(e)
        zero = np.zeros((1,) + e.shape[1:])
        total = np.concatenate([zero, np.cumsum(np.where(finite, e, 0.0), axis=0)])   # [n + 1, M]
        holes = np.concatenate([zero, np.cumsum(~finite, axis=0)])                    # [n + 1, M]
        end = np.arange(1, len(e) + 1)
        start = np.maximum(end - spec.window, 0)
        g = total[end] - total[start]                                                 # [n, M]
        return np.where(holes[end] - holes[start] > 0, np.nan, g)
    if spec.kind == "cusum":
        g = np.empty_like(e, dtype=float)
        s = np.zeros(e.shape[1:])                                                 # [M]
        step = dof + spec.cusum_drift
        for k in range(len(e)):  # the recursion runs over time; robots are batched
            s = np.maximum(0.0, s + e[k] - step)
            g[k] = s
            s = np.where(s > threshold, 0.0, s)                                   # restart after an alarm
        return g
    raise ConfigError("detector.kind", f"has no statistic: {spec.kind!r}")


def statistic_of(traj, problem, spec: DetectorSpec | None = None, threshold: float = math.inf) -> np.ndarray:
    """The statistic g [n, M] of a trajectory under ``spec`` (default: the problem's detector),
    the CUSUM restarting after every g > ``threshold``."""
    spec = problem.detector if spec is None else spec
    e, d = normalised(residuals(traj, problem), residual_variance(problem))
    return statistic(e, spec, d, threshold)


def detect(traj, problem, threshold: float, calibration: dict | None = None,
           spec: DetectorSpec | None = None) -> Detection:
    """Run the detector of ``problem`` (or ``spec``) over ``traj`` with threshold h = ``threshold``."""
    spec = problem.detector if spec is None else spec
    g = statistic_of(traj, problem, spec, threshold)
    with np.errstate(invalid="ignore"):
        alarm = g > threshold
    return Detection(spec.kind, g, float(threshold), alarm, dict(calibration or {"source": "given",
                                                                                  "threshold": float(threshold)}))


# ---------------------------------------------------------------------------- calibration
# ---------------------------------------------------------------------------- metrics
def attacked_steps(traj) -> np.ndarray:
    """Robot-steps [n, M] under attack: beta_t = 1 and a non-zero attack input."""
    return (traj.beta_t > 0) & np.any(traj.u_a != 0, axis=2)


def detection_metrics(traj, alarm: np.ndarray | None = None) -> dict:
    """The detection metrics of a run, per robot-step (NaN without a detector).

    Parameters
    ----------
    traj : Trajectory
    alarm : [n, M] bool, optional
        Default: ``traj.detection.alarm`` (NaN metrics when the run had no detector).  A
        trainer scoring rollouts passes :func:`detect`'s alarms of its own trajectories.

    Returns
    -------
    dict
        ``detection_rate``: alarms over attacked robot-steps (NaN when none was attacked);
        ``false_alarm_rate``: alarms over unattacked robot-steps (NaN when every step was
        attacked); ``time_to_detect`` [s]: the median over attacked robots of
        t_{a+1} - t_{k_0}, k_0 the robot's first attacked step and a its first alarm at or after
        k_0 (the alarm of step a is raised at t_{a+1}); a robot never detected counts as the
        rest of the run, t_n - t_{k_0}; NaN when no robot was attacked; ``undetected_robots``:
        attacked robots with no alarm at or after their first attacked step.
    """
    if alarm is None:
        det = getattr(traj, "detection", None)
        if det is None:
            return {k: math.nan for k in METRIC_NAMES}
        alarm = det.alarm
    alarm = np.asarray(alarm, bool)
    n = traj.u_s.shape[0]
    attacked = attacked_steps(traj)                                               # [n, M]
    if alarm.shape != attacked.shape:
        raise ValueError(f"alarm: expected shape {attacked.shape}, got {alarm.shape}")
    a, u = attacked.sum(), (~attacked).sum()
    out = {"detection_rate": float((alarm & attacked).sum() / a) if a else math.nan,
           "false_alarm_rate": float((alarm & ~attacked).sum() / u) if u else math.nan}
    hit = np.flatnonzero(attacked.any(axis=0))
    if hit.size == 0:
        out.update(time_to_detect=math.nan, undetected_robots=0)
        return out
    t, end = traj.t, float(traj.t[n]) if n < len(traj.t) else float(traj.t[-1])
    first = np.argmax(attacked[:, hit], axis=0)                                   # [A]
    after = alarm[:, hit] & (np.arange(n)[:, None] >= first[None, :])             # [n, A]
    found = after.any(axis=0)
    k_alarm = np.argmax(after, axis=0)
    delay = np.where(found, t[np.minimum(k_alarm + 1, len(t) - 1)] - t[first], end - t[first])
    out.update(time_to_detect=float(np.median(delay)), undetected_robots=int((~found).sum()))
    return out


def score(traj, problem, threshold: float, spec: DetectorSpec | None = None) -> dict:
    """The detection metrics (:func:`detection_metrics`) of a trajectory ``traj`` of ``problem``
    under its detector (or ``spec``) with threshold h = ``threshold``.

    For a trainer that scores rollouts it simulates itself: calibrate once
    (``calibrate(problem, defender, seed)["threshold"]``), simulate the rollouts with a problem
    whose detector is off or has that ``threshold`` (so that no rollout calibrates again), and
    score each.  The rollouts must carry the measured poses (``Trajectory.q_meas``: a run of a
    problem with measurement noise) for the residual to be the defender's.
    """
    return detection_metrics(traj, detect(traj, problem, threshold, spec=spec).alarm)
