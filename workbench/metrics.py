r"""Performance metrics of a run (the paper's eq. assess_control_performance).

With the stacked error x = col(x_i) in R^{NX M}, the applied input u = u_s + beta_t u_a in
R^{NU M}, Q = I and R = 0.5 I (the paper's unicycle: NX = 4, NU = 2):

.. math::

    \mathrm{IAE} = \int_{t_0}^{t_{sim}} \|x\| d\tau,\quad
    \mathrm{ITAE} = \int_0^{t_{sim}} \tau \|x\| d\tau,\quad
    J_c = \int_0^{t_{sim}} \|x\|_Q^2 + \|u\|_R^2 d\tau,

with t_0 = ``iae_start``.  The paper's eq. assess_control_performance and its simulation table
(Sec. "Comparative Results") integrate the IAE from t = 0; its real-robot experiments
(Sec. "Real-World Experiments", table d_Index_Experiment) record it from t = 1 s "to eliminate
statistical errors caused by different initial conditions".  The default here, 0, follows
the formula and the simulation table, for every command (``run``, ``train``,
``train-attacker``, ``sweep``, ``study``; each takes ``--iae-start``, and a configuration file
``[metrics] iae_start``); the named studies state it as well (``studies.named.PAPER_METRICS``).
``iae_start = 1`` gives the experiments' window.  State terms use the trapezoidal rule over the samples; input terms
the left rectangle rule, because inputs are held over each control interval.  A diverged run
has IAE = ITAE = J_c = inf: a truncated integral would flatter it.

Also: the cost-to-go J_p(t) = \int_0^t r(\tau) d\tau with r = sum_i r_i; the per-robot
rbar_i(t) = |x_{N_i}|^2_{Q_i} + |u_s,i|^2_{R_s}; the completion time, the first sample time
after which max_i |x_i[0:2]| stays below ``completion_tolerance``; and the median and 90th
percentile of the controller's compute time per call.

With a residual detector on (``[detector]``, :mod:`workbench.detectors`), the detection
metrics per robot-step: ``detection_rate`` (alarms over attacked robot-steps, beta_t = 1 and
u_a != 0), ``false_alarm_rate`` (alarms over the other robot-steps), ``time_to_detect`` [s]
(median over attacked robots of the delay from a robot's first attacked step to its first alarm,
the rest of the run for a robot never detected) and ``undetected_robots``
(:func:`workbench.detectors.detection_metrics`); NaN without a detector.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from . import validation as V
from .detectors import detection_metrics
from .errors import ConfigError
from .trajectory import Trajectory


@dataclass(frozen=True)
class MetricSettings:
    """Settings of :func:`evaluate`.

    Parameters
    ----------
    iae_start : float
        Lower limit t_0 of the IAE integral [s] (0 as in the paper's eq.
        assess_control_performance and simulation table; 1 s as in its experiments).
    state_weight : float
        Q = state_weight I_{NX M} in J_c.
    input_weight : float
        R = input_weight I_{NU M} in J_c.
    completion_tolerance : float
        Position-error threshold of the completion time [m].
    """

    iae_start: float = 0.0
    state_weight: float = 1.0
    input_weight: float = 0.5
    completion_tolerance: float = 0.05

    def __post_init__(self):
        V.real("metrics.iae_start", self.iae_start, low=0.0)
        V.real("metrics.state_weight", self.state_weight, low=0.0)
        V.real("metrics.input_weight", self.input_weight, low=0.0)
        V.real("metrics.completion_tolerance", self.completion_tolerance, low=0.0, low_open=True)


    def check_window(self, timing, *, field: str = "metrics.iae_start", runs: str = "runs", sources: str = "") -> None:
        """Raise a ConfigError naming ``field`` unless the IAE window [iae_start, t_sim] of a run
        on ``timing`` (a :class:`~workbench.problem.Timing`) holds at least one control interval
        (:func:`iae_window_limit`): otherwise every IAE is 0 and every comparison built on it
        meaningless.  ``runs`` says whose runs (``"best-response training runs"``), ``sources``
        where the two values come from."""
        limit = iae_window_limit(timing)
        if self.iae_start > limit + 1e-12:
            top = max(limit, 0)
            raise ConfigError(field, f"must be <= {top:g} s, the start of the last control interval of the {runs} "
                                     f"(allowed: [0, {top:g}] s for timing.duration = {timing.duration:g} s; the IAE "
                                     f"integrates from iae_start to the end: an empty window makes every IAE 0); got "
                                     f"{self.iae_start:g} s{f' ({sources})' if sources else ''}")


def iae_window_limit(timing) -> float:
    """The largest ``iae_start`` [s] that leaves the IAE integral at least one sample interval
    on the run's grid ``t_k = k t_c``, k = 0 .. n_control: the start of the last control
    interval, (n_control - 1) t_c."""
    return (timing.n_control - 1) * timing.control_interval


@dataclass(frozen=True)
class Metrics:
    """Scalar metrics of one run; ``extra`` holds the controller's own counters; the detection
    metrics (module docstring) are NaN without a detector."""

    iae: float
    itae: float
    jc: float
    completion_time: float
    compute_ms_median: float
    compute_ms_p90: float
    status: str
    diverged_at: float
    extra: dict = field(default_factory=dict)
    detection_rate: float = math.nan
    false_alarm_rate: float = math.nan
    time_to_detect: float = math.nan
    undetected_robots: float = math.nan

    def to_dict(self) -> dict:
        d = asdict(self)
        extra = d.pop("extra")
        d.update({k: v for k, v in extra.items() if k not in d})
        return d

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame([self.to_dict()])


def _trapezoid(values: np.ndarray, t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(t)))


def _held(values: np.ndarray, t: np.ndarray) -> float:
    n = len(values)
    return float(np.sum(values * np.diff(t)[:n])) if n else 0.0


def error_norm(traj: Trajectory) -> np.ndarray:
    """|x(t)| of the stacked error [n + 1]."""
    return np.sqrt(np.sum(traj.x**2, axis=(1, 2)))


def cost_to_go(traj: Trajectory) -> np.ndarray:
    """J_p(t_k) = int_0^{t_k} r dtau at every sample [n + 1] (starts at 0)."""
    r = traj.r.sum(axis=1)
    dt = np.diff(traj.t)[: len(r)]
    return np.concatenate([[0.0], np.cumsum(r * dt)])


def running_cost(traj: Trajectory, problem) -> np.ndarray:
    """rbar_i(t_k) = |x_{N_i}|^2_{Q_i} + |u_s,i|^2_{R_s} [n, M]."""
    n = traj.u_s.shape[0]
    xn = traj.x_n[:n]
    return (np.einsum("kma,ab,kmb->km", xn, problem.Q, xn)
            + np.einsum("kma,ab,kmb->km", traj.u_s, problem.costs.R_s, traj.u_s))


def completion_time(traj: Trajectory, tolerance: float) -> float:
    """First sample time after which the largest position error stays below ``tolerance``."""
    if traj.status != "ok":
        return math.nan
    err = np.sqrt((traj.x[:, :, :2] ** 2).sum(axis=2)).max(axis=1)
    above = np.flatnonzero(err >= tolerance)
    if len(above) == 0:
        return float(traj.t[0])
    k = above[-1] + 1
    return float(traj.t[k]) if k < len(traj.t) else math.nan


def evaluate(traj: Trajectory, settings: MetricSettings | None = None) -> Metrics:
    """All scalar metrics of ``traj``.

    Raises
    ------
    TypeError
        Naming the argument, for a ``traj`` that is not a :class:`~workbench.Trajectory` (what
        :func:`~workbench.simulate` returns) or ``settings`` that are not :class:`MetricSettings`.
    """
    if not isinstance(traj, Trajectory):
        raise TypeError(f"traj: must be a workbench.Trajectory (what workbench.simulate returns), got "
                        f"{type(traj).__name__}")
    if settings is not None and not isinstance(settings, MetricSettings):
        raise TypeError(f"settings: must be a workbench.MetricSettings or None, got {type(settings).__name__}")
    s = settings or MetricSettings()
    t = traj.t
    norm = error_norm(traj)
    if traj.status == "ok":
        mask = t >= s.iae_start - 1e-12
        iae = _trapezoid(norm[mask], t[mask])
        itae = _trapezoid(t * norm, t)
        u = traj.applied_input
        jc = s.state_weight * _trapezoid(norm**2, t) + s.input_weight * _held(np.sum(u**2, axis=(1, 2)), t)
    else:
        iae = itae = jc = math.inf
    ms = traj.compute_s * 1e3
    med = float(np.median(ms)) if len(ms) else math.nan
    p90 = float(np.percentile(ms, 90)) if len(ms) else math.nan
    return Metrics(iae, itae, jc, completion_time(traj, s.completion_tolerance), med, p90,
                   traj.status, traj.diverged_at, dict(traj.controller), **detection_metrics(traj))
