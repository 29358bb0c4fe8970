"""Each metric against a hand-computed value on a synthetic trajectory."""

import math

import numpy as np

from workbench.metrics import MetricSettings, completion_time, cost_to_go, evaluate, running_cost
from workbench.trajectory import Trajectory
from workbench import Problem


def synthetic(n=40, dt=0.1, m=2):
    """x_i = [a e^{-t}, 0, 0, 0] for both robots; u_s = [1, 0]; u_a = [0, 2] active every other step."""
    t = np.arange(n + 1) * dt
    x = np.zeros((n + 1, m, 4))
    x[:, :, 0] = np.exp(-t)[:, None] * np.array([3.0, 4.0])
    u_s = np.zeros((n, m, 2)); u_s[..., 0] = 1.0
    u_a = np.zeros((n, m, 2)); u_a[..., 1] = 2.0
    beta_t = np.zeros((n, m)); beta_t[::2] = 1.0
    r = np.full((n, m), 0.5)
    x_n = np.concatenate([x, x[:, ::-1]], axis=2)
    return Trajectory(t, np.zeros((n + 1, m, 4)), x, x_n, np.zeros((n + 1, 4)), u_s, u_a, beta_t, r,
                      np.linspace(0.001, 0.002, n))


def trap(y, t):
    return float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(t)))


def test_iae_itae_jc_by_hand():
    traj = synthetic()
    m = evaluate(traj, MetricSettings(iae_start=1.0))
    t = traj.t
    norm = 5.0 * np.exp(-t)                                  # |[3, 4] e^{-t}|
    assert math.isclose(m.iae, trap(norm[t >= 1.0 - 1e-12], t[t >= 1.0 - 1e-12]), rel_tol=1e-12)
    assert math.isclose(m.itae, trap(t * norm, t), rel_tol=1e-12)
    # |u|^2 per step: 2 robots x (1 + beta_t * 4); R = 0.5; held over dt = 0.1.
    u_energy = sum(2 * (1 + 4 * (k % 2 == 0)) * 0.1 for k in range(40))
    assert math.isclose(m.jc, trap(norm**2, t) + 0.5 * u_energy, rel_tol=1e-12)
    # And against the analytic integrals to discretisation accuracy.
    assert abs(m.iae - 5 * (np.exp(-1) - np.exp(-4))) < 1e-2


def test_cost_to_go_running_cost_and_compute():
    traj = synthetic()
    jp = cost_to_go(traj)
    assert jp[0] == 0.0 and math.isclose(jp[-1], 40 * 2 * 0.5 * 0.1)
    problem = Problem(robots=2)
    rbar = running_cost(traj, problem)
    k = 5
    expected = np.sum(traj.x_n[k] ** 2, axis=1) + 0.5 * 1.0
    assert np.allclose(rbar[k], expected)
    m = evaluate(traj)
    assert math.isclose(m.compute_ms_median, np.median(np.linspace(1, 2, 40)))
    assert math.isclose(m.compute_ms_p90, np.percentile(np.linspace(1, 2, 40), 90))


def test_completion_time():
    traj = synthetic()
    # max_i |x_i[0:2]| = 4 e^{-t} < 0.05  <=>  t > ln(80) = 4.382; first sample after: 4.4 s... beyond 4.0 s
    assert math.isnan(completion_time(traj, 0.05))
    assert math.isclose(completion_time(traj, 0.5), 2.1)  # 4 e^{-2.1} = 0.49 < 0.5 <= 4 e^{-2.0}


def test_diverged_runs_get_infinite_costs():
    traj = synthetic()
    traj.status, traj.diverged_at = "diverged", 3.0
    m = evaluate(traj)
    assert m.iae == m.itae == m.jc == math.inf and m.status == "diverged"
