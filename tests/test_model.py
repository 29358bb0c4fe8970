"""The controller-side error model against finite differences, the closed form of model.md,
and the error map's invariances."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from workbench import Graph, Problem, Reference, Task
from workbench.model import ErrorModel, error_state, plant_rhs, desired_poses, wrap_angle


def fd_error_rate(problem, q, t, u, h=1e-6):
    """d/dt x(q(t), q_r(t)) by central differences of the error map along the plant flow."""
    coupling = problem.coupling(t)
    ref = problem.reference.sample(t)
    qdot = plant_rhs(q, ref.yaw_rate - u[:, 0], ref.acceleration - u[:, 1])
    qrdot = plant_rhs(ref.q[None], np.array([ref.yaw_rate]), np.array([ref.acceleration]))[0]
    plus = error_state(q + h * qdot, ref.q + h * qrdot, coupling, problem.convention)
    minus = error_state(q - h * qdot, ref.q - h * qrdot, coupling, problem.convention)
    return (plus - minus) / (2 * h)


def random_poses(problem, rng, t=0.0, spread=0.8):
    q = desired_poses(problem.reference.sample(t).q, problem.coupling(t))
    return q + rng.uniform(-spread, spread, size=q.shape)


PROBLEMS = {
    "formation-2": lambda: Problem(robots=2, reference=Reference(kind="circle", radius=1.5)),
    "formation-6-ring": lambda: Problem(robots=6, graph=Graph(preset="ring")),
    "formation-5-custom": lambda: Problem(robots=3, graph=Graph(preset="custom", adjacency=((0, 1, 0.5), (1, 0, 0), (0, 2, 0)),
                                                                 leader_access=(1, 0.5, 0))),
    "affine": lambda: Problem(task=Task(kind="affine"), reference=Reference(kind="arc-line")),
    "containment": lambda: Problem(task=Task(kind="containment"), reference=Reference(kind="line-arc-line")),
}


@pytest.mark.parametrize("name", sorted(PROBLEMS))
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), t=st.floats(0.0, 14.0))
def test_ad_model_matches_finite_differences(name, seed, t):
    """f_i + g_i u from the CasADi model equals d/dt of the error map along the plant (<= 1e-7)."""
    problem = PROBLEMS[name]()
    rng = np.random.default_rng(seed)
    q = random_poses(problem, rng, t)
    u = rng.uniform(-1.5, 1.5, size=(problem.robots, 2))
    coupling = problem.coupling(t)
    x = error_state(q, problem.reference.sample(t).q, coupling)
    model_rate = problem.model.xdot(coupling.gather(x), u, problem.model_parameters(t))
    assert np.abs(model_rate - fd_error_rate(problem, q, t, u)).max() <= 1e-7


def test_ad_model_along_simulated_trajectory(rng):
    """The same check at states visited by a closed loop (LQR, circle, attacked)."""
    from solvers import make_controller
    from workbench import AttackSpec, Timing, simulate

    problem = Problem(robots=4, reference=Reference(kind="circle"), timing=Timing(duration=3.0),
                      attack=AttackSpec(model="linear", probability=0.5))
    traj = simulate(problem, make_controller("lqr"), rng)
    for k in range(0, len(traj.u_s), 7):
        t = traj.t[k]
        u = traj.applied_input[k]
        rate = problem.model.xdot(traj.x_n[k], u, problem.model_parameters(t))
        assert np.abs(rate - fd_error_rate(problem, traj.q[k], t, u)).max() <= 1e-7


def test_literal_convention_matches_finite_differences_with_leader_access(rng):
    """Literal convention: exact for robots with leader access (their heading is observable)."""
    problem = Problem(robots=2, convention="literal", graph=Graph(preset="custom", adjacency=((0, 1), (1, 0)), leader_access=(1, 0.5)))
    q = random_poses(problem, rng)
    u = rng.uniform(-1, 1, size=(2, 2))
    c = problem.coupling(0.0)
    x = error_state(q, problem.reference.sample(0.0).q, c, "literal")
    rate = problem.model.xdot(c.gather(x), u, problem.model_parameters(0.0))
    assert np.abs(rate - fd_error_rate(problem, q, 0.0, u)).max() <= 1e-7
    assert np.allclose(x[1, 2:], 0.5 * np.array([wrap_angle(problem.reference.sample(0).q[2] - q[1, 2]), problem.reference.sample(0).q[3] - q[1, 3]]))


def closed_form(xi, xj, c, w, vr, wr):
    """model.md's closed form of the weighted error dynamics (broadcast convention), one neighbour."""
    vi, vj = vr - xi[3], vr - xj[3]
    dth_ji = xi[2] - xj[2]            # theta_j - theta_i
    f = np.array([wr * xi[1] + c * (vr * np.cos(xi[2]) - vi) + w * (vj * np.cos(dth_ji) - vi),
                  -wr * xi[0] + c * vr * np.sin(xi[2]) + w * vj * np.sin(dth_ji), 0.0, 0.0])
    g = np.array([[-xi[1], 0], [xi[0], 0], [1, 0], [0, 1]])
    return f, g


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), c=st.floats(0, 2), w=st.floats(-2, 2), vr=st.floats(-1, 1), wr=st.floats(-1, 1))
def test_model_matches_closed_form_oracle(seed, c, w, vr, wr):
    rng = np.random.default_rng(seed)
    x_n = rng.uniform(-2, 2, size=(1, 8))
    params = np.array([[c, w, 1.0, vr, wr]])
    model = ErrorModel.build(1)
    f_ref, g_ref = closed_form(x_n[0, :4], x_n[0, 4:], c, w, vr, wr)
    assert np.allclose(model.f(x_n, params)[0], f_ref, atol=1e-12)
    assert np.allclose(model.g(x_n, params)[0], g_ref, atol=1e-12)


def test_linearisation_two_robots_matches_model_md():
    """model.md: A_{N_1} rows [0, w_r, 0, 2, 0, 0, 0, -1], [-w_r, 0, 2 v_r, 0, 0, 0, -v_r, 0], 0, 0."""
    vr, wr = 0.5, 0.25
    problem = Problem(robots=2, reference=Reference(kind="circle", speed=vr, radius=vr / wr))
    A, B = problem.linearise()
    expected = np.array([[0, wr, 0, 2, 0, 0, 0, -1], [-wr, 0, 2 * vr, 0, 0, 0, -vr, 0], [0] * 8, [0] * 8])
    assert np.allclose(A[0], expected, atol=1e-14)
    assert np.allclose(B[0], [[0, 0], [0, 0], [1, 0], [0, 1]])
    # The centralised linearisation is controllable (rank 8), and A is not Hurwitz.
    from solvers.lqr import stacked_linearisation
    Ag, Bg = stacked_linearisation(A, B, problem.coupling(0.0))
    ctrb = np.hstack([np.linalg.matrix_power(Ag, k) @ Bg for k in range(8)])
    assert np.linalg.matrix_rank(ctrb) == 8
    assert np.abs(np.linalg.eigvals(Ag).real).max() < 1e-9


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_error_zero_in_formation_and_rigid_motion_invariant(name, rng):
    problem = PROBLEMS[name]()
    for start, coupling in problem.phases:
        t = start + 0.3
        q_ref = problem.reference.sample(t).q
        q_star = desired_poses(q_ref, coupling)
        if problem.task.kind == "affine":
            # Followers sit at the affine image of the nominal shape; here the identity image.
            pass
        assert np.abs(error_state(q_star, q_ref, coupling)).max() < 1e-12
        q = q_star + rng.uniform(-0.7, 0.7, size=q_star.shape)
        x = error_state(q, q_ref, coupling)
        phi, shift = rng.uniform(-np.pi, np.pi), rng.uniform(-5, 5, size=2)
        rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])

        def move(poses):
            out = np.array(poses, float, copy=True, ndmin=2)
            out[:, :2] = out[:, :2] @ rot.T + shift
            out[:, 2] += phi
            return out

        # Offsets are world-frame constants, so rotate them with the motion too.
        from workbench.graph import Coupling
        moved = Coupling(coupling.neighbours, coupling.mask, coupling.weights, coupling.leader_weight,
                         coupling.offsets @ rot.T, coupling.bias @ rot.T)
        x_moved = error_state(move(q), move(q_ref)[0], moved)
        assert np.allclose(x, x_moved, atol=1e-12)


def test_affine_followers_accept_any_affine_image_of_the_leaders(rng):
    """Follower error vanishes when the whole team is an affine image of the nominal shape."""
    problem = Problem(task=Task(kind="affine"), reference=Reference(kind="arc-line"))
    c = problem.coupling(0.0)
    q_ref = problem.reference.sample(0.0).q
    shape = np.array(problem.task.shape or __import__("workbench.tasks", fromlist=["x"]).PAPER_AFFINE_SHAPE)
    Amat = np.array([[0.6, 0.3], [-0.2, 1.4]])
    pts = (shape - shape[0]) @ Amat.T + q_ref[:2]
    q = np.tile(q_ref, (problem.robots, 1))
    q[:, :2] = pts[1:]
    x = error_state(q, q_ref, c)
    assert np.abs(x[problem.task.affine_leaders:]).max() < 1e-12
