"""Reference (virtual leader) trajectories.

A reference is a unicycle driven by a piecewise-constant yaw rate and acceleration:
``q_r(t) = [p_x, p_y, theta, v]``, ``dq_r/dt = [v cos(theta), v sin(theta), omega_r, a_r]``.
Each segment ``(duration, yaw_rate, acceleration)`` is integrated in closed form, so the
reference is exactly consistent with the plant model (a segment may turn or accelerate,
not both).  Presets cover the paper's straight line, circle and the piecewise arc-and-line
references of Section VI.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import validation as V
from .errors import ConfigError, ConfigTypeError

KINDS = ("line", "circle", "arc-line", "line-arc-line", "segments")
#: Largest reference speed |v_r| [m/s], at the start and anywhere in a run (accelerating
#: segments included).  Three orders of magnitude above any wheeled robot (the paper drives at
#: 0.2-0.5 m/s); the error model's entries grow with v_r, and far beyond this the LQR's DARE
#: and the learners' terminal penalty fail, so the bound refuses nothing a robot can do and
#: everything the solvers cannot represent.
MAX_SPEED = 1e3
#: Largest heading change of the reference per plant step, |omega_r| T [rad]: half a turn.
#: The error state wraps headings to (-pi, pi] at every step, so a reference turning faster is
#: sampled ambiguously (aliased): its error cannot be measured, let alone controlled.
MAX_TURN_PER_STEP = math.pi


class ReferenceSample(NamedTuple):
    """The reference at one or more times: ``q`` [..., 4], ``yaw_rate`` [...], ``acceleration`` [...]."""

    q: np.ndarray
    yaw_rate: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True)
class Reference:
    """Reference trajectory of the virtual leader.

    Parameters
    ----------
    kind : {"line", "circle", "arc-line", "line-arc-line", "segments"}
        ``line``: straight at ``speed`` from ``start``.  ``circle``: counter-clockwise circle of
        ``radius``.  ``arc-line`` / ``line-arc-line``: the affine-formation and containment
        references of the paper's Section VI (their own start, speed and segments; other fields
        are ignored).  ``segments``: the user's ``segments`` from ``start`` at ``speed``.
    start : (x, y, theta)
        Initial pose [m, m, rad].
    speed : float
        Initial speed v_r(0) [m/s].
    radius : float
        Circle radius [m] (``circle`` only); the yaw rate is ``speed / radius``.
    segments : tuple of (duration [s], yaw_rate [rad/s], acceleration [m/s^2])
        ``segments`` only; the last segment is extended for ever.
    """

    kind: str = "line"
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    speed: float = 0.5
    radius: float = 2.0
    segments: tuple[tuple[float, float, float], ...] = ((math.inf, 0.0, 0.0),)
    _plan: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        V.choice("reference.kind", self.kind, KINDS)
        start = V.matrix("reference.start", self.start, (3,))
        speed = V.real("reference.speed", self.speed, low=-MAX_SPEED, high=MAX_SPEED)
        V.real("reference.radius", self.radius, low=0.0, low_open=True)
        if self.kind == "line":
            segs = [(math.inf, 0.0, 0.0)]
        elif self.kind == "circle":
            segs = [(math.inf, speed / self.radius, 0.0)]
        elif self.kind == "arc-line":
            # Affine formation (Sec. VI): arc of radius v/omega about C = (1.2, 1.15) for
            # T1 = 6.2 s, then straight.  The printed closed form leaves its phase "atan2"
            # unspecified; the start pose below makes the arc end at the printed line start
            # L = (0.7, 1.4) at T1, and the line continue along the arc's tangent.
            v, w, t1 = 0.2, 0.36, 6.2
            r = v / w
            phase_end = math.atan2(1.4 - 1.15, 0.7 - 1.2)
            phase0 = phase_end - w * t1
            start = np.array([1.2 + r * math.cos(phase0), 1.15 + r * math.sin(phase0), phase0 + math.pi / 2])
            speed = v
            segs = [(t1, w, 0.0), (math.inf, 0.0, 0.0)]
        elif self.kind == "line-arc-line":
            # Containment (Sec. VI): from (1.8, 1.6) heading -x at 0.2 m/s until 5.5 s (the
            # paper's "T_2" in the first case and "T_1 = 5.5" are the same instant), a
            # counter-clockwise arc at 0.29 rad/s until 16.5 s, then straight.
            start = np.array([1.8, 1.6, math.pi])
            speed = 0.2
            segs = [(5.5, 0.0, 0.0), (11.0, 0.29, 0.0), (math.inf, 0.0, 0.0)]
        else:
            if isinstance(self.segments, (str, bytes)) or not len(self.segments):
                raise ConfigError("reference.segments", "must list at least one (duration, yaw_rate, acceleration)")
            segs = [self._segment(k, s, last=k == len(self.segments) - 1) for k, s in enumerate(self.segments)]
            for k, (d, w, a) in enumerate(segs):
                if w != 0 and a != 0:
                    raise ConfigError(f"reference.segments[{k}]", "a segment may turn or accelerate, not both")
        # Precompute the state at each segment boundary (closed form).
        starts, states = [0.0], [np.array([*start, speed], dtype=float)]
        for d, w, a in segs[:-1]:
            states.append(_advance(states[-1], d, w, a))
            starts.append(starts[-1] + d)
        object.__setattr__(self, "_plan", (np.array(starts), np.array(states), np.array([s[1:] for s in segs], dtype=float)))

    @staticmethod
    def _segment(k: int, seg, last: bool) -> tuple[float, float, float]:
        """Segment ``k`` as (duration, yaw_rate, acceleration): rates finite, duration > 0 and
        finite, except the last one's, which may be ``inf`` (it is extended for ever anyway)."""
        field = f"reference.segments[{k}]"
        try:
            arr = np.array(seg, dtype=float)
        except (TypeError, ValueError):
            raise ConfigTypeError(field, f"must be (duration, yaw_rate, acceleration), got {seg!r}") from None
        if arr.shape != (3,):
            raise ConfigError(field, f"must be (duration, yaw_rate, acceleration), got shape "
                                     f"{'x'.join(map(str, arr.shape)) or 'scalar'}")
        d, w, a = (float(x) for x in arr)
        if not (math.isfinite(w) and math.isfinite(a)):
            raise ConfigError(field, "yaw_rate and acceleration must be finite")
        if not (d > 0 and (math.isfinite(d) or (last and d == math.inf))):
            allowed = "> 0 (inf allowed for the last segment)" if last else "> 0 and finite"
            raise ConfigError(field, f"duration must be {allowed}, got {d}")
        return d, w, a

    def check_timing(self, step: float, duration: float) -> None:
        """Refuse (one line naming the field) a reference that turns more than
        :data:`MAX_TURN_PER_STEP` per plant step ``step`` [s], or whose speed leaves
        [-MAX_SPEED, MAX_SPEED] within ``duration`` [s] (an accelerating segment)."""
        starts, states, rates = self._plan
        limit = MAX_TURN_PER_STEP / step
        for k in range(len(starts)):
            if starts[k] >= duration and k > 0:
                break
            w, a = rates[k]
            end = min(starts[k + 1] if k + 1 < len(starts) else math.inf, duration)
            v_end = states[k, 3] + a * (end - starts[k])
            # the user's own segments, the circle's radius; a preset path only through the step
            field = {"segments": f"reference.segments[{k}]", "circle": "reference.radius"}.get(self.kind, "timing.step")
            if not abs(w) <= limit:
                if self.kind == "circle":
                    raise ConfigError("reference.radius", f"turns the reference by |speed| T / radius = {abs(w) * step:.3g} "
                                                          f"rad per step of timing.step = {step:g} s; at most pi "
                                                          f"(radius >= {abs(states[0, 3]) * step / math.pi:.3g} m)")
                raise ConfigError(field, f"yaw_rate {w:.3g} rad/s turns the reference by {abs(w) * step:.3g} rad per "
                                         f"step of timing.step = {step:g} s; at most pi (|yaw_rate| <= {limit:.4g} rad/s)")
            if not abs(v_end) <= MAX_SPEED:
                raise ConfigError(field, f"accelerates the reference to {v_end:.3g} m/s by t = {end:g} s; |speed| must "
                                         f"stay <= {MAX_SPEED:g} m/s (MAX_SPEED)")

    def rates(self, t: float) -> tuple[float, float]:
        """Yaw rate and acceleration at a scalar time ``t`` (the plant's RK stages need only these)."""
        starts, _, rates = self._plan
        k = max(bisect.bisect_right(starts, t) - 1, 0)
        return rates[k, 0], rates[k, 1]

    def inputs(self, t: float) -> tuple[float, float, float]:
        """Speed, yaw rate and acceleration at a scalar time ``t`` (the plant's RK stages: a robot
        model's nominal inputs are functions of these)."""
        starts, states, rates = self._plan
        k = max(bisect.bisect_right(starts, t) - 1, 0)
        return float(states[k, 3] + rates[k, 1] * (t - starts[k])), rates[k, 0], rates[k, 1]

    def sample(self, t) -> ReferenceSample:
        """Reference state, yaw rate and acceleration at time(s) ``t`` [s] (scalar or array)."""
        starts, states, rates = self._plan
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        q = _advance_batch(states[k], t - starts[k], rates[k, 0], rates[k, 1])
        return ReferenceSample(q, rates[k, 0], rates[k, 1])


def _advance(q0: np.ndarray, dt: float, w: float, a: float) -> np.ndarray:
    return _advance_batch(q0[None], np.array([dt]), np.array([w]), np.array([a]))[0]


def _advance_batch(q0, dt, w, a):
    """Closed-form unicycle motion under constant yaw rate ``w`` or constant acceleration ``a``."""
    q0 = np.asarray(q0, dtype=float)
    dt, w, a = np.broadcast_arrays(np.asarray(dt, float), np.asarray(w, float), np.asarray(a, float))
    x, y, th, v = np.moveaxis(q0, -1, 0)
    turning = np.abs(w) > 1e-12
    w_safe = np.where(turning, w, 1.0)
    th1 = th + w * dt
    # Turning (a = 0): arc.  Straight (w = 0): distance v dt + a dt^2 / 2.
    dist = v * dt + 0.5 * a * dt**2
    dx = np.where(turning, v / w_safe * (np.sin(th1) - np.sin(th)), dist * np.cos(th))
    dy = np.where(turning, -v / w_safe * (np.cos(th1) - np.cos(th)), dist * np.sin(th))
    return np.stack([x + dx, y + dy, th1, v + a * dt], axis=-1)
