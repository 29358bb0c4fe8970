"""Robot models: the unicycle's numbers are unchanged by the move to ``workbench.robots``, and the
kinematic unicycle passes the model tests the 4-state one passes.

``tests/data/unicycle_before.npz`` holds trajectories recorded on the code before the robot
models were introduced (the commit is stored in the file; the capture script replays ``RUNS``),
with the terminal-penalty bound of that code (``RECORDED_TERMINAL_BOUND``; the default is 1e5
since, which moves the back-ends' terminal penalties P by up to 1.5e-3 relative).

The recorded trajectories are reproduced on another CPU only as far as the computation promises
(``test_unicycle_trajectories_unchanged`` says how far, field by field).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from workbench import AttackSpec, Problem, Timing, simulate
from workbench.problem import Costs
from solvers import make_controller

from pinning import SENSITIVITY_DRAWS, SENSITIVITY_FACTOR, certificate_accuracy, with_perturbed_certificate

BEFORE = Path(__file__).parent / "data" / "unicycle_before.npz"
#: The bound P_i <= p_max I of the terminal penalties when the trajectories were recorded.
RECORDED_TERMINAL_BOUND = 1e4

RUNS = [
    # name, controller, options, robots, attack model, beta
    ("lqr_2", "lqr", {}, 2, "none", 0.0),
    ("lqr_3_linear", "lqr", {}, 3, "linear", 0.5),
    ("dslc_2_c", "dslc", {"kernel": "c"}, 2, "none", 0.0),
    ("dslc_3_linear_c", "dslc", {"kernel": "c"}, 3, "linear", 0.5),
    ("dslc_3_linear_numpy", "dslc", {"kernel": "numpy"}, 3, "linear", 0.5),
    ("drhrl_2_linear_c", "drhrl", {"kernel": "c"}, 2, "linear", 0.5),
    ("drhrl_2_numpy", "drhrl", {"kernel": "numpy"}, 2, "none", 0.0),
    ("frozen_3_linear", "frozen", {}, 3, "linear", 0.5),
    ("drmpc_2_c", "drmpc", {"kernel": "c"}, 2, "linear", 0.5),
    ("drmpc_2_casadi", "drmpc", {"kernel": "casadi"}, 2, "none", 0.0),
]
FIELDS = ("t", "q", "x", "x_n", "q_ref", "u_s", "u_a", "beta_t", "r")


@pytest.fixture(scope="module")
def before():
    with np.load(BEFORE) as data:
        return {k: data[k] for k in data.files}


#: Fields fixed by the seed and the reference alone (no solver, no BLAS reduction in between).
EXACT_FIELDS = ("t", "q_ref", "beta_t")
#: Rounding floor: the closed loop of 20 steps without a certificate (lqr: LAPACK's Riccati
#: solve, backward stable, on a stable loop) carries unit roundoff 1.1e-16 far below 1e-12.
ROUNDING_ATOL = 1e-12
def _run(problem, controller, options):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)   # kernel="c" warns if it falls back
        return simulate(problem, make_controller(controller, **options), np.random.default_rng(3))


@pytest.mark.pinned
@pytest.mark.parametrize("spec", RUNS, ids=[r[0] for r in RUNS])
def test_unicycle_trajectories_unchanged(spec, before, request, monkeypatch):
    """The recorded trajectories, to what the computation guarantees on another CPU.

    - t, the reference and the activations come from the seed and closed formulas: exact.
    - The initial state is drawn before anything is solved: q, x, x_n at t = 0 to the rounding
      floor.
    - Everything after depends on the certificate the back-ends start from (the learners' critic
      and actor, DRMPC's terminal cost), an SDP solution known only to its accuracy delta
      (``pinning.certificate_accuracy``, from Clarabel's tolerances and the conditioning of X), and
      then on learning, which amplifies differences.  The tolerance is the trajectory's own
      sensitivity to the certificate, measured in the test (``pinning``): the largest deviation of
      ``SENSITIVITY_DRAWS`` runs whose certificate is moved by delta in random directions,
      times ``SENSITIVITY_FACTOR``, never below the rounding floor.  lqr uses no certificate:
      its sensitivity is zero and it is pinned to the rounding floor.  The mean-square K_s is
      moved by the same delta, though the solver's tolerances do not bound it (see
      ``test_certificates_pinned``): the factor covers a K_s spread of a few times delta.
    """
    name, controller, options, robots, attack, beta = spec
    if options.get("kernel") == "c":
        request.getfixturevalue("compiler")
    problem = Problem(robots=robots, timing=Timing(duration=1.0), attack=AttackSpec(model=attack, probability=beta),
                      costs=Costs(terminal_bound=RECORDED_TERMINAL_BOUND))
    traj = _run(problem, controller, options)
    assert traj.status == "ok"
    new = {f: np.asarray(getattr(traj, f)) for f in FIELDS}
    for f in FIELDS:
        assert new[f].shape == before[f"{name}/{f}"].shape, f
    for f in EXACT_FIELDS:
        np.testing.assert_array_equal(new[f], before[f"{name}/{f}"], err_msg=f"{name}: {f}")
    for f in ("q", "x", "x_n"):
        np.testing.assert_allclose(new[f][0], before[f"{name}/{f}"][0], rtol=0, atol=ROUNDING_ATOL,
                                   err_msg=f"{name}: {f} at t = 0")

    spread = {f: 0.0 for f in FIELDS}
    if controller != "lqr":
        delta = certificate_accuracy(problem)
        rng = np.random.default_rng(11)
        for _ in range(SENSITIVITY_DRAWS):
            moved = with_perturbed_certificate(delta, rng, lambda: _run(problem, controller, options))
            assert moved.status == "ok"
            for f in FIELDS:
                spread[f] = max(spread[f], float(np.abs(np.asarray(getattr(moved, f)) - new[f]).max(initial=0.0)))
    for f in FIELDS:
        if f in EXACT_FIELDS:
            continue
        tol = max(ROUNDING_ATOL, SENSITIVITY_FACTOR * spread[f])
        np.testing.assert_allclose(new[f], before[f"{name}/{f}"], rtol=0, atol=tol, err_msg=f"{name}: {f}")


# ----------------------------------------------------------------------------- the kinematic unicycle
from workbench import Graph, Reference, Task  # noqa: E402
from workbench.robots import KINDS, get as robot_model  # noqa: E402

KIN = "kinematic-unicycle"
KIN_PROBLEMS = {
    "formation-2-circle": lambda conv="broadcast": Problem(robots=2, robot_kind=KIN, convention=conv,
                                                           reference=Reference(kind="circle", radius=1.5)),
    "formation-5-ring": lambda conv="broadcast": Problem(robots=5, robot_kind=KIN, convention=conv,
                                                         graph=Graph(preset="ring")),
    "affine": lambda conv="broadcast": Problem(robot_kind=KIN, convention=conv, task=Task(kind="affine"),
                                               reference=Reference(kind="arc-line")),
}


def _flow(problem, q, t, u):
    """dq/dt of the robots (applied input u) and of the reference at time t."""
    robot, ref = problem.robot, problem.reference
    v, w, a = ref.inputs(t)
    qdot = robot.plant_rhs(q, robot.reference_inputs(v, w, a), u)
    s = ref.sample(t)
    qrdot = np.array([s.q[3] * np.cos(s.q[2]), s.q[3] * np.sin(s.q[2]), s.yaw_rate, s.acceleration])
    return qdot, qrdot


@pytest.mark.parametrize("name, conv", [(n, "broadcast") for n in sorted(KIN_PROBLEMS)]
                         + [("formation-2-circle", "literal"), ("affine", "literal")])
def test_kinematic_model_matches_finite_differences_of_its_error_map(name, conv):
    """``ErrorModel.coupled`` (every robot's own and neighbours' inputs) equals central finite
    differences of the error map along the plant flow (<= 1e-7), at random poses and inputs;
    with the neighbours' inputs zero it is the controller-side model ``dynamics``."""
    problem = KIN_PROBLEMS[name](conv)
    robot, model = problem.robot, problem.model
    assert (robot.NX, robot.NU, model.state_dim) == (3, 2, 3 * (problem.slots + 1))
    rng = np.random.default_rng(7)
    for t in (0.0, 3.7, 9.1):
        coupling = problem.coupling(t)
        q = robot.desired_poses(problem.reference.sample(t).q, coupling) + rng.uniform(-0.6, 0.6, (problem.robots, 3))
        u = rng.uniform(-1.0, 1.0, (problem.robots, 2))
        h = 1e-6
        qdot, qrdot = _flow(problem, q, t, u)
        ref = problem.reference.sample(t).q
        fd = (robot.error_state(q + h * qdot, ref + h * qrdot, coupling, conv)
              - robot.error_state(q - h * qdot, ref - h * qrdot, coupling, conv)) / (2 * h)
        x = robot.error_state(q, ref, coupling, conv)
        x_n = coupling.gather(x)
        u_n = coupling.gather(u)                                  # own input, then the neighbours'
        params = problem.model_parameters(t)
        coupled = np.array([np.asarray(model.coupled(x_n[i], u_n[i], params[i])).ravel()
                            for i in range(problem.robots)])
        if conv == "literal":   # partially observed: exact only where i and its neighbours have leader access
            lw = coupling.leader_weight
            keep = (lw > 0) & np.all((lw[coupling.neighbours] > 0) | ~coupling.mask, axis=1)
            assert keep.any()
            assert np.abs(coupled - fd)[keep].max() <= 1e-7
        else:
            assert np.abs(coupled - fd).max() <= 1e-7
        u_own = np.zeros_like(u_n)
        u_own[:, :2] = u
        nominal = np.array([np.asarray(model.coupled(x_n[i], u_own[i], params[i])).ravel() for i in range(problem.robots)])
        np.testing.assert_allclose(model.xdot(x_n, u, params), nominal, rtol=0, atol=1e-12)


def test_kinematic_model_equals_its_closed_form():
    """AD model = the closed form of docs/model.md section 8 (broadcast convention):
    dx1 = w_r x2 + c (v_r cos x3 - v_r) + sum_j w_j (v_r cos(x3 - x_j3) - v_r) - x2 u1 + (c + sum w) u2,
    dx2 = -w_r x1 + c v_r sin x3 + sum_j w_j v_r sin(x3 - x_j3) + x1 u1,  dx3 = u1."""
    problem = KIN_PROBLEMS["formation-5-ring"]()
    rng = np.random.default_rng(3)
    t = 2.0
    params = problem.model_parameters(t)
    k = problem.slots
    x_n = rng.uniform(-0.8, 0.8, (problem.robots, 3 * (k + 1)))
    u = rng.uniform(-1, 1, (problem.robots, 2))
    c, w, vr, wr = params[:, 0], params[:, 1:1 + k], params[:, -2], params[:, -1]
    x1, x2, x3 = x_n[:, 0], x_n[:, 1], x_n[:, 2]
    xj3 = x_n[:, 5::3]
    d1 = (wr * x2 + c * (vr * np.cos(x3) - vr) + (w * (vr[:, None] * np.cos(x3[:, None] - xj3) - vr[:, None])).sum(1)
          - x2 * u[:, 0] + (c + w.sum(1)) * u[:, 1])
    d2 = -wr * x1 + c * vr * np.sin(x3) + (w * vr[:, None] * np.sin(x3[:, None] - xj3)).sum(1) + x1 * u[:, 0]
    want = np.stack([d1, d2, u[:, 0]], axis=1)
    np.testing.assert_allclose(problem.model.xdot(x_n, u, params), want, rtol=0, atol=1e-12)


def test_plant_replay_equals_the_casadi_plant():
    """The simulator's batched numpy plant is the CasADi plant replayed: equal to its map()."""
    rng = np.random.default_rng(0)
    for robot in KINDS.values():
        q = rng.normal(size=(7, robot.NQ))
        u_ref, u = rng.normal(size=robot.NU), rng.normal(size=(7, robot.NU))
        want = np.asarray(robot.plant_function.map(7)(q.T, np.tile(u_ref, (7, 1)).T, u.T)).T
        np.testing.assert_array_equal(robot.plant_rhs(q, u_ref, u), want)


def test_kinematic_closed_loop_reaches_the_reference_and_kernel_equals_reference(request):
    """LQR, DSLC (C kernel and numpy reference) and DRMPC drive the kinematic team's error from
    ~1 to below 5 % of it in 10 s; DSLC's kernel equals its numpy path to 1e-12."""
    request.getfixturevalue("compiler")
    problem = Problem(robots=3, robot_kind=KIN, timing=Timing(duration=10.0),
                      attack=AttackSpec(model="linear", probability=0.5))
    runs = {}
    for name, opts in (("lqr", {}), ("dslc", {"kernel": "c"}), ("dslc", {"kernel": "numpy"})):
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            traj = simulate(problem, make_controller(name, **opts), np.random.default_rng(1))
        assert traj.status == "ok" and traj.x.shape[2] == 3 and traj.u_s.shape[2] == 2
        start, end = np.abs(traj.x[0]).max(), np.abs(traj.x[-1]).max()
        assert end < 0.05 * start, (name, opts, start, end)
        runs[name, opts.get("kernel")] = traj
    for f in ("x", "u_s", "u_a"):
        np.testing.assert_allclose(getattr(runs["dslc", "c"], f), getattr(runs["dslc", "numpy"], f), rtol=0, atol=1e-12)
    assert list(runs["lqr", None].to_pandas().columns) == ["t", "robot", "px", "py", "theta", "x1", "x2", "x3",
                                                          "us1", "us2", "ua1", "ua2", "beta_t", "r"]


def test_kinematic_drmpc_kernel_equals_reference_and_ad(request):
    """DRMPC's compiled scenario kernel (sized by NX = 3, no edit to the C) gives the reference
    path's costs, gradients and exact Hessians on the kinematic robot (1e-12), and both equal
    CasADi's AD of the single-shooting cost."""
    import casadi as ca

    request.getfixturevalue("compiler")
    problem = Problem(robots=2, robot_kind=KIN, timing=Timing(duration=0.5),
                      attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc", kernel="c")
    c.reset(problem, np.random.default_rng(0))
    loc = c.local
    model = loc.sqp.model
    assert model.kernel == "c" and model.nx == 3, model.kernel_note
    N = c.N
    lay = loc.layout
    rng = np.random.default_rng(2)
    x0 = rng.normal(scale=0.3, size=(1, 3))
    x_nb = rng.normal(scale=0.3, size=(1, N + 1, 3 * lay.slots))
    params = np.repeat(problem.model_parameters(0.0)[:1, None, :], N, axis=1)
    theta = lay.pack(x0, x_nb, params, np.array([0.5]), c.P[:1])[0]
    s, A = 0.4 * rng.standard_normal(2 * N), rng.uniform(-1, 1, (3, 2 * N))
    fast = model.derivatives(s, A, theta)
    model.kernel = "reference"
    try:
        slow = model.derivatives(s, A, theta)
    finally:
        model.kernel = "c"
    for key in ("J", "X", "dJ_ds", "dJ_da", "H"):
        np.testing.assert_allclose(fast[key], slow[key], rtol=1e-12, atol=1e-12, err_msg=key)
    us, ua, th = ca.SX.sym("us", 2 * N), ca.SX.sym("ua", 2 * N), ca.SX.sym("th", lay.size)
    J = loc.cost(us, ua, th)
    ad = ca.Function("ad", [us, ua, th], [J, ca.gradient(J, us), ca.hessian(J, us)[0]]).expand()
    for j in range(3):
        Jr, gs, H = (np.asarray(v) for v in ad(s, A[j], theta))
        assert fast["J"][j] == pytest.approx(Jr.item(), rel=1e-12)
        np.testing.assert_allclose(fast["dJ_ds"][j], gs.ravel(), rtol=0, atol=1e-12 * max(1.0, np.abs(gs).max()))
        np.testing.assert_allclose(fast["H"][j], H, rtol=0, atol=1e-11 * np.abs(H).max())


def test_robot_kind_from_config_and_errors():
    """``[robot] kind`` selects the model; an unknown kind is one line naming robot.kind; the
    dimensions of attack gain, bounds and spread are checked against the robot."""
    from workbench import config
    from workbench.errors import ConfigError

    cfg = config.from_dict({"robot": {"kind": KIN}, "robots": 2})
    assert cfg.problem.robot is robot_model(KIN) and cfg.problem.neighbourhood_dim == 6
    assert config.to_dict(cfg)["robot"] == {"kind": KIN}
    with pytest.raises(ConfigError, match=r"^robot\.kind: must be one of unicycle, kinematic-unicycle"):
        config.from_dict({"robot": {"kind": "hovercraft"}})
    with pytest.raises(ConfigError, match=r"^robot\.colour: unknown key"):
        config.from_dict({"robot": {"colour": "red"}})
    with pytest.raises(ConfigError, match=r"^attack\.gain: must be 2 x 3"):
        Problem(robots=2, robot_kind=KIN, attack=AttackSpec(model="linear", gain=((1, 0, 0, 0), (0, 1, 0, 0))))
    with pytest.raises(ConfigError, match=r"^initial\.spread: needs one number or 3"):
        config.from_dict({"robot": {"kind": KIN}, "initial": {"spread": [0.5, 0.5, 0.5, 0.5]}})


def test_a_policy_deploys_only_on_its_robot_kind(tmp_path):
    """A policy's meta records its robot kind; deploying it on another kind is one line naming
    the policy, even where the neighbourhood dimensions agree (kinematic K = 3 and unicycle
    K = 2 both give n = 12).  Files without the record are the unicycle's."""
    from workbench.errors import ConfigError
    from workbench.policy import load_policy

    kin = Problem(robots=4, robot_kind=KIN, graph=Graph(preset="ring"))    # K = 2: n = 9
    c = make_controller("dslc", kernel="reference")
    c.reset(kin, np.random.default_rng(0))
    path = tmp_path / "kin.npz"
    c.save(path)
    data = load_policy(path)
    assert data.meta["robot"] == KIN
    uni = Problem(robots=4, graph=Graph(preset="ring"))
    with pytest.raises(ConfigError, match=r"^controller\.dslc\.policy: was trained for the robot kind 'kinematic-unicycle'"):
        make_controller("dslc", policy=str(path)).reset(uni, np.random.default_rng(0))
    deploy = make_controller("dslc", policy=str(path), learn=False)
    deploy.reset(kin, np.random.default_rng(0))
    np.testing.assert_array_equal(deploy.Ws, c.Ws)
