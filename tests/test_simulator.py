"""Plant integration, common random numbers, and the LQR baseline closing the loop."""

import numpy as np
import pytest

from solvers import make_controller
from workbench import AttackSpec, Graph, Limits, Problem, Reference, Task, Timing, simulate
from workbench.attacks import draw_activation
from workbench.simulator import rk4_step


def test_rk4_is_fourth_order_on_the_circle():
    """A robot on the reference circle with u = 0 stays on it; the RK4 error falls as h^4."""
    ref = Reference(kind="circle", speed=1.0, radius=0.5)
    q0 = ref.sample(0.0).q[None]
    errors = []
    for h in (0.1, 0.05, 0.025):
        q, t = q0.copy(), 0.0
        for _ in range(int(round(2.0 / h))):
            q = rk4_step(q, np.zeros((1, 2)), t, h, ref)
            t += h
        errors.append(np.abs(q[0, :2] - ref.sample(2.0).q[:2]).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(np.abs(np.log2(ratios) - 4.0) < 0.25), ratios


def test_reference_is_consistent_with_the_unicycle():
    """Closed-form reference: finite-difference velocity equals the unicycle rates; segments join."""
    for kind in ("line", "circle", "arc-line", "line-arc-line"):
        ref = Reference(kind=kind)
        t = np.linspace(0.013, 24.0, 500)
        h = 1e-6
        s = ref.sample(t)
        d = (ref.sample(t + h).q - ref.sample(t - h).q) / (2 * h)
        v, th = s.q[:, 3], s.q[:, 2]
        ok = np.abs(d[:, 0] - v * np.cos(th)) < 1e-6
        ok &= np.abs(d[:, 1] - v * np.sin(th)) < 1e-6
        assert ok.mean() > 0.99  # only samples straddling a segment switch may differ
        assert np.abs(np.diff(s.q[:, :2], axis=0)).max() < 0.1  # continuous
    arc = Reference(kind="arc-line")
    # The printed line start L = (0.7, 1.4) lies 0.559 m from C, the arc radius v / omega is 0.556 m.
    assert np.allclose(arc.sample(6.2).q[:2], [0.7, 1.4], atol=5e-3)


def test_two_controllers_in_one_cell_see_the_same_activation():
    problem = Problem(robots=3, timing=Timing(duration=2.0), attack=AttackSpec(model="signal", probability=0.4))
    a = simulate(problem, make_controller("lqr", mode="local"), np.random.default_rng(7))
    b = simulate(problem, make_controller("lqr", mode="central"), np.random.default_rng(7))
    assert np.array_equal(a.beta_t, b.beta_t)
    assert np.array_equal(a.q[0], b.q[0])
    assert np.array_equal(a.u_a[0], b.u_a[0])  # same attack parameters and the same initial state


def test_activation_frequency_matches_beta():
    beta = np.array([0.0, 0.3, 1.0])
    act = draw_activation(np.random.default_rng(0), beta, 20000)
    assert act[:, 0].sum() == 0 and act[:, 2].all()
    assert abs(act[:, 1].mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 20000)


@pytest.mark.parametrize("robots", [2, 6])
def test_lqr_brings_formation_to_reference(robots, rng):
    problem = Problem(robots=robots, timing=Timing(duration=20.0))
    traj = simulate(problem, make_controller("lqr"), rng)
    assert traj.status == "ok"
    assert np.abs(traj.x[0]).max() > 0.1
    assert np.abs(traj.x[-1]).max() < 1e-2


@pytest.mark.parametrize("task,reference", [("formation", "circle"), ("affine", "arc-line"), ("containment", "line-arc-line")])
def test_every_task_preset_runs(task, reference, rng):
    """Every task and reference preset closes the loop (VMAS-style 'every scenario runs')."""
    problem = Problem(task=Task(kind=task), reference=Reference(kind=reference), timing=Timing(duration=12.0))
    traj = simulate(problem, make_controller("lqr"), rng)
    assert traj.status == "ok"
    assert np.isfinite(traj.x).all()
    assert np.abs(traj.x[-1]).max() < np.abs(traj.x[0]).max()


def test_attack_inputs_stay_in_their_box(rng):
    problem = Problem(robots=4, timing=Timing(duration=3.0), limits=Limits(attack_bound=(0.3, 0.2)),
                      attack=AttackSpec(model="linear", probability=1.0, gain=((50, 50, 50, 50), (50, 50, 50, 50))))
    traj = simulate(problem, make_controller("lqr"), rng)
    assert np.abs(traj.u_a[..., 0]).max() <= 0.3 + 1e-15 and np.abs(traj.u_a[..., 1]).max() <= 0.2 + 1e-15
    assert np.abs(traj.u_s).max() <= 2.0 + 1e-15


def test_divergence_is_detected(rng):
    problem = Problem(robots=2, timing=Timing(duration=5.0), limits=Limits(divergence_bound=0.05))
    traj = simulate(problem, make_controller("lqr"), rng)
    assert traj.status == "diverged" and traj.diverged_at == 0.0
    assert traj.u_s.shape[0] == traj.t.shape[0] - 1


@pytest.mark.parametrize("robot", ["unicycle", "kinematic-unicycle"])
def test_rk4_step_is_the_written_formula_bit_for_bit(robot):
    """The in-place, entry-major RK4 update is q + h/6 (k1 + 2 k2 + 2 k3 + k4) to the last bit,
    on a reference segment switch inside the step too (stages at t, t + h/2, t + h)."""
    from workbench.robots import get

    model, ref = get(robot), Reference(kind="arc-line")
    rng = np.random.default_rng(5)
    q, u = rng.normal(size=(7, model.NQ)), rng.normal(size=(7, model.NU))
    switch = ref._plan[0][1]
    for t, h in ((0.3, 0.05), (switch - 0.02, 0.05)):
        f = lambda tau, s: model.plant_rhs(s, model.reference_inputs(*ref.inputs(tau)), u)  # noqa: E731
        k1 = f(t, q)
        k2 = f(t + h / 2, q + h / 2 * k1)
        k3 = f(t + h / 2, q + h / 2 * k2)
        k4 = f(t + h, q + h * k3)
        np.testing.assert_array_equal(rk4_step(q, u, t, h, ref, model), q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))


@pytest.mark.parametrize("task,reference", [("formation", "circle"), ("containment", "line-arc-line")])
def test_observation_parameters_are_the_problems(task, reference):
    """The simulator's observation carries exactly Problem.model_parameters(t) (it samples the
    reference once for both the measurement and the parameters)."""
    from workbench.simulator import Simulator

    p = Problem(robots=5, task=Task(kind=task), reference=Reference(kind=reference), timing=Timing(duration=12.0))
    sim, q = Simulator(p, None), p.initial_state(np.random.default_rng(1))
    for t in np.linspace(0.0, 12.0, 41):
        obs = sim.observe(q, float(t))
        np.testing.assert_array_equal(obs.params, p.model_parameters(float(t)))
        np.testing.assert_array_equal(obs.x, p.robot.error_state(q, p.reference.sample(float(t)).q, p.coupling(float(t)),
                                                                 p.convention))
