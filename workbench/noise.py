r"""Process and measurement noise on the robots' poses (``[noise]``).

With noise on, a run separates the true poses q, which the plant integrates, from the measured
poses the controllers (and the attacker) see:

.. math::

    q(k+1) = \Phi(q(k), u(k), t_k) + w(k),\qquad w(k) \sim \mathcal N(0, \mathrm{diag}(\sigma_p^2)),

    q_{meas}(k) = q(k) + v(k),\qquad v(k) \sim \mathcal N(0, \mathrm{diag}(\sigma_m^2)),

where \Phi is the plant's RK4 flow over one control interval t_c with the input u held,
\sigma_p = ``process`` and \sigma_m = ``measurement`` (one value per pose channel of the robot
model, NQ of them, in its pose units: unicycle [m, m, rad, m/s], kinematic unicycle [m, m, rad]).
The controller's error state is computed from q_meas; the metrics (IAE ...) from q.

Randomness (CONTRIBUTING, "Randomness"): a run with noise on draws one more child seed from its
generator after the attack's and the controller's, and only then, so a run with noise off draws
exactly what it drew before.  The child seed is split into two streams, one for w and one for v,
each drawn step by step in time order with a fixed shape [M, NQ] (a zero level still draws), so
that every controller of a study cell -- which all start from the same generator -- sees the same
noise sequence (common random numbers), and turning one kind of noise on or off leaves the other's
sequence unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import validation as V
from .errors import ConfigError

#: Largest noise level [pose units]: beyond it a pose loses every digit of the formation.
MAX_NOISE = 1e6


def _levels(field: str, value) -> float | tuple[float, ...]:
    """A non-negative finite scalar or vector of levels, frozen (scalars stay scalars)."""
    if np.ndim(value) == 0 and not isinstance(value, (list, tuple)):
        v = V.real(field, value)
        arr = np.array([v])
    else:
        arr = V.matrix(field, value, (None,))
        if arr.size == 0:
            raise ConfigError(field, "must be one number or one per pose channel, got an empty list")
    if np.any(arr < 0) or np.any(arr > MAX_NOISE):
        raise ConfigError(field, f"standard deviations must be in [0, {MAX_NOISE:g}], got {arr.tolist()}")
    return float(arr[0]) if np.ndim(value) == 0 and not isinstance(value, (list, tuple)) else V.freeze(arr)


@dataclass(frozen=True)
class NoiseSpec:
    """Gaussian noise on the poses (off by default: both levels zero).

    Parameters
    ----------
    process : float or NQ floats
        sigma_p: standard deviation of the Gaussian increment w(k) added to each pose channel
        of the true state once per control step, after the plant's RK4 step (unicycle:
        p_x [m], p_y [m], theta [rad], v [m/s]; kinematic unicycle: p_x, p_y, theta).  A
        scalar applies to every channel.  Default 0 (none).
    measurement : float or NQ floats
        sigma_m: standard deviation of the Gaussian error v(k) added to each pose channel the
        controllers see, q_meas = q + v, drawn afresh at every control step.  Default 0.

    The number of entries is checked against the robot model by :class:`~workbench.Problem`.
    """

    process: float | tuple[float, ...] = 0.0
    measurement: float | tuple[float, ...] = 0.0

    def __post_init__(self):
        object.__setattr__(self, "process", _levels("noise.process", self.process))
        object.__setattr__(self, "measurement", _levels("noise.measurement", self.measurement))

    @property
    def on(self) -> bool:
        """Whether any level is non-zero."""
        return bool(np.any(np.asarray(self.process) > 0) or np.any(np.asarray(self.measurement) > 0))

    def check_dimensions(self, robot) -> None:
        """Raise for a level vector whose length is not the robot model's NQ."""
        for name in ("process", "measurement"):
            value = getattr(self, name)
            if np.ndim(value) and len(value) != robot.NQ:
                raise ConfigError(f"noise.{name}", f"needs one number or {robot.NQ} (one per pose channel of the "
                                  f"{robot.kind}: {', '.join(robot.pose_names)}), got {len(value)}")

    def sigma_process(self, nq: int) -> np.ndarray:
        """sigma_p per pose channel [nq]."""
        return np.broadcast_to(np.asarray(self.process, float), (nq,)).copy()

    def sigma_measurement(self, nq: int) -> np.ndarray:
        """sigma_m per pose channel [nq]."""
        return np.broadcast_to(np.asarray(self.measurement, float), (nq,)).copy()


class NoiseSource:
    """The noise of one run: w(k) and v(k) drawn in time order from two child streams.

    Parameters
    ----------
    spec : NoiseSpec
    shape : (int, int)
        (M, NQ).
    seed : int
        The run's noise child seed; split into the process and the measurement stream.
    """

    def __init__(self, spec: NoiseSpec, shape: tuple[int, int], seed: int):
        m, nq = shape
        self.shape = (m, nq)
        self.sigma_p = spec.sigma_process(nq)                                      # [NQ]
        self.sigma_m = spec.sigma_measurement(nq)                                  # [NQ]
        process, measurement = np.random.SeedSequence(int(seed)).spawn(2)
        self._process = np.random.default_rng(process)
        self._measurement = np.random.default_rng(measurement)

    def measure(self, q: np.ndarray) -> np.ndarray:
        """q_meas = q + v [M, NQ] (one draw of v)."""
        return q + self._measurement.standard_normal(self.shape) * self.sigma_m   # [M, NQ]

    def disturb(self, q: np.ndarray) -> np.ndarray:
        """q + w [M, NQ] (one draw of w)."""
        return q + self._process.standard_normal(self.shape) * self.sigma_p      # [M, NQ]
