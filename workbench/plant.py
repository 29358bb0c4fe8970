"""The plant: the robots' poses propagated by RK4 under held inputs.

Shared by the simulator, which steps the team with it, and the residual detector
(:mod:`workbench.detectors`), whose nominal model is the same step without attack or noise.
"""

from __future__ import annotations

import numpy as np

from .robots import RobotModel, get as robot_model


def rk4_step(q: np.ndarray, u: np.ndarray, t: float, dt: float, reference,
             robot: RobotModel | None = None) -> np.ndarray:
    """One RK4 step of the plant for all robots: q [M, NQ], u [M, NU] (held), reference at t."""
    robot = robot_model() if robot is None else robot
    q_rows = rk4_rows(np.ascontiguousarray(q.T, float), np.ascontiguousarray(u.T, float), t, dt, reference, robot)
    return np.ascontiguousarray(q_rows.T)


def rk4_rows(q: np.ndarray, u: np.ndarray, t: float, dt: float, reference, robot: RobotModel) -> np.ndarray:
    """:func:`rk4_step` entry-major: q [NQ, M], u [NU, M] C-contiguous (one row per coordinate, the
    replayed plant's layout) -> [NQ, M].

    The stages' nominal inputs are the reference's at t, t + dt/2 (stages 2 and 3) and t + dt.
    The update q + dt/6 (k1 + 2 k2 + 2 k3 + k4) is accumulated in place in k2, operation by
    operation the same IEEE arithmetic as the written expression (only the operands of
    commutative operations are swapped), without its temporaries."""
    plant, nominal = robot.plant_rows, robot.reference_inputs
    u0, uh, u1 = (nominal(*reference.inputs(tau)) for tau in (t, t + dt / 2, t + dt))
    k1 = plant(q, u0, u)
    k2 = plant(q + dt / 2 * k1, uh, u)
    k3 = plant(q + dt / 2 * k2, uh, u)
    k4 = plant(q + dt * k3, u1, u)
    acc = k2                                   # a fresh array of the plant: free to overwrite
    acc *= 2
    acc += k1
    k3 *= 2
    acc += k3
    acc += k4
    acc *= dt / 6
    acc += q
    return acc


def advance(problem, q: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
    """The poses [M, NQ] one control interval after ``t`` from ``q`` [M, NQ] with the input ``u``
    [M, NU] held: ``control_steps * substeps`` RK4 steps of the problem's robot model."""
    timing = problem.timing
    h = timing.step / timing.substeps
    tau = t
    q_rows, u_rows = np.ascontiguousarray(q.T, float), np.ascontiguousarray(u.T, float)   # [NQ, M], [NU, M]
    for _ in range(timing.control_steps * timing.substeps):
        q_rows = rk4_rows(q_rows, u_rows, tau, h, problem.reference, problem.robot)
        tau += h
    return np.ascontiguousarray(q_rows.T)
