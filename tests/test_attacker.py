"""Best-response attacker (workbench/adversary.py, `workbench train-attacker`): known answers,
stated properties, reproducibility and the bad-input contract."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pandas as pd
import pytest
from scipy.linalg import solve_continuous_are

from solvers.lqr import stacked_linearisation
from solvers.registry import make_controller
from studies import sweep as S
from studies.cli import main
from workbench import AttackSpec, Graph, Problem, features
from workbench.adversary import (BestResponseLearner, BestResponseSettings, DefencePredictor, _policy_data,
                                 attacker_policy, episode_rng, own_block_values, train_best_response)
from workbench.attacks import AttackPolicy, LearnedAttack, draw_activation
from workbench.controller import Controller, Observation
from workbench.errors import ConfigError
from workbench.graph import neighbour_sum
from workbench.metrics import evaluate
from workbench.policy import PolicyData, load_policy
from workbench.problem import Costs, Limits, Timing
from workbench.simulator import Simulator


def _obs(problem, x, t=0.0, step=0):
    c = problem.coupling(t)
    return Observation(t, step, x, c.gather(x), problem.model_parameters(t), c, problem.beta)


def _train_cli(out, *args):
    return main(["train-attacker", "--robots", "2", "--out", str(out), "--quiet", *args])


def _meta(path):
    return json.loads(str(np.load(path)["meta"]), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))


# ----------------------------------------------------------------------------- pieces
def test_neighbour_sum_is_the_adjoint_of_gather(rng):
    """<gather(x), g> = <x, neighbour_sum(g)> for every x and g (the one implementation, in
    workbench.graph, shared by the learner and the best response), on a ring and on the paper's
    graph, where robot 1 is heard by two robots."""
    for p in (Problem(robots=7, graph=Graph(preset="ring")), Problem(robots=5)):
        c = p.coupling(0.0)
        x, grad = rng.normal(size=(p.robots, 4)), rng.normal(size=(p.robots, p.neighbourhood_dim))
        np.testing.assert_allclose(np.sum(c.gather(x) * grad), np.sum(x * neighbour_sum(grad, c)), rtol=1e-12)


def test_a_defender_refuses_an_attacker_file(tmp_path):
    """A best-response file (role 'attacker': zero actor, the attacker's own critic) is not a
    defence: dslc and frozen refuse it, naming their policy option."""
    path = tmp_path / "A.npz"
    attacker_policy(train_best_response(Problem(robots=2, attack=AttackSpec(probability=1.0), timing=Timing(duration=0.1)),
                                        make_controller("lqr"), episodes=1, seed=0, validation=0)).save(path)
    for name in ("dslc", "frozen"):
        with pytest.raises(ConfigError, match=rf"controller\.{name}\.policy: holds an attacker only"):
            make_controller(name, policy=str(path))


def test_simulator_shows_the_attack_the_defence_just_applied():
    """observe(obs, u_s) comes before __call__ at the same step, with the clipped u_s that is
    applied to the plant (what the hold and fitted predictions are built on)."""
    log = []

    class Recorder(AttackPolicy):
        def observe(self, obs, u_s):
            log.append(("observe", obs.step, u_s.copy()))

        def __call__(self, t, x, x_n):
            log.append(("call", None, None))
            return np.zeros((x.shape[0], 2))

    p = Problem(robots=2, timing=Timing(duration=0.5), limits=Limits(defence_bound=(0.05, 0.05)))
    traj = Simulator(p, make_controller("lqr"), Recorder()).run(np.random.default_rng(0))
    assert [e[0] for e in log] == ["observe", "call"] * p.timing.n_control
    seen = np.array([e[2] for e in log if e[0] == "observe"])
    np.testing.assert_array_equal(seen, traj.u_s)
    assert np.abs(seen).max() == 0.05  # clipped, as applied


class _NoLaw(Controller):
    """A defender without a feedback law whose applied input is the affine law u = c + x_N K."""

    name = "nolaw"

    def __init__(self, K, c):
        super().__init__()
        self.K, self.c = K, c

    def reset(self, problem, rng):
        pass

    def act(self, obs):
        return self.c + np.einsum("ma,mak->mk", obs.x_n, self.K)


def test_predictor_uses_the_law_holds_or_fits(rng):
    """feedback: the defender's law at the predicted state, -K x for lqr; hold (auto without a
    law): the input applied at t0 at every predicted state; fitted: recursive least squares recovers an affine
    defender u = c + x_N K (after 300 steps the ridge prior's weight has decayed to
    0.98^300 / 100 = 2e-5, against ~4.5 for the data: agreement to 1e-5)."""
    p = Problem(robots=3)
    lqr = make_controller("lqr")
    lqr.reset(p, rng)
    x0, x1 = rng.normal(0, 0.3, (3, 4)), rng.normal(0, 0.3, (3, 4))
    o0, o1 = _obs(p, x0), _obs(p, x1, t=0.3)
    pred = DefencePredictor(lqr, "auto", p.limits.defence_box)
    assert pred.begin(o0, lqr.act(o0)) == "feedback"
    np.testing.assert_array_equal(pred(0.3, x1, o1.x_n, o1.params, o1.coupling), np.clip(lqr.act(o1), -2, 2))

    n = p.neighbourhood_dim
    K, c = rng.normal(0, 0.2, (3, n, 2)), rng.normal(0, 0.1, (3, 2))
    nolaw = _NoLaw(K, c)
    hold = DefencePredictor(nolaw, "auto", p.limits.defence_box)
    assert hold.begin(o0, nolaw.act(o0)) == "hold"
    np.testing.assert_array_equal(hold(0.3, x1, o1.x_n, o1.params, o1.coupling), nolaw.act(o0))
    with pytest.raises(ConfigError, match="attacker.prediction"):
        DefencePredictor(nolaw, "feedback", p.limits.defence_box).begin(o0, nolaw.act(o0))

    fitted = DefencePredictor(nolaw, "fitted", p.limits.defence_box)
    for k in range(300):
        o = _obs(p, rng.normal(0, 0.3, (3, 4)), t=0.05 * k, step=k)
        assert fitted.begin(o, nolaw.act(o)) == "fitted"
    np.testing.assert_allclose(fitted(0.3, x1, o1.x_n, o1.params, o1.coupling), nolaw.act(o1), atol=1e-5)
    assert fitted.to_dict()["used"] == "fitted" and fitted.counts["fitted"] == 300


# ----------------------------------------------------------------------------- known answer
def test_critic_converges_near_the_riccati_value_against_lqr():
    """Linearised 2-robot line problem, large boxes (no clipping), linear attacker features,
    lqr defender u_s,i = -K_i x_i.  Against a fixed linear defender the attacker's problem is a
    maximising LQ problem; its value x' P x solves
    A_cl' P + P A_cl + 2 I + K' R_s K + beta P B R_a^-1 B' P = 0  (A_cl = A - B K).
    Compared quantity: the team value V_1 + V_2 as x' S x.  Tolerance: 25 % relative Frobenius
    error after 900 passes (measured 17.6 %, from 64.5 % at the greedy start; 2000 passes give
    7.4 %), and the attacker gain within 15 % of R_a^-1 B_i' P (measured ~9 %)."""
    beta = 0.5
    p = Problem(robots=2, costs=Costs(preset="consistent"), attack=AttackSpec(probability=beta),
                limits=Limits(defence_bound=(100, 100), attack_bound=(100, 100)))
    lqr = make_controller("lqr")
    lqr.reset(p, np.random.default_rng(0))
    A_n, B = p.linearise(0.0)
    A, Bg = stacked_linearisation(A_n, B, p.coupling(0.0))
    P_own, _ = own_block_values(p)
    K = np.zeros((4, 8))
    for i in range(2):
        K[2 * i:2 * i + 2, 4 * i:4 * i + 4] = np.linalg.solve(p.costs.R_s, B[i].T @ P_own[i])
    R_a = np.kron(np.eye(2), p.costs.R_a)
    A_cl = A - Bg @ K
    P_star = solve_continuous_are(A_cl, Bg, 2 * np.eye(8) + K.T @ np.kron(np.eye(2), p.costs.R_s) @ K, -R_a / beta)
    assert np.abs(A_cl.T @ P_star + P_star @ A_cl + 2 * np.eye(8) + K.T @ np.kron(np.eye(2), p.costs.R_s) @ K
                  + beta * P_star @ Bg @ np.linalg.inv(R_a) @ Bg.T @ P_star).max() < 1e-10

    learner = BestResponseLearner(p, BestResponseSettings(eta_c=10.0, eta_a=0.05, attacker_features="linear",
                                                          model="linear"))
    back = np.r_[4:8, 0:4]  # x_N of robot 1 is [x_2, x_1]

    def team_value():
        S = features.quadratic_matrix(learner.Wc, 8)
        return S[0] + S[1][np.ix_(back, back)]

    predictor = DefencePredictor(lqr, "feedback", p.limits.defence_box)
    rng = np.random.default_rng(0)
    start = np.linalg.norm(team_value() - P_star) / np.linalg.norm(P_star)
    for _ in range(900):
        obs = _obs(p, rng.uniform(-0.5, 0.5, (2, 4)))
        predictor.begin(obs, lqr.act(obs))
        learner.learning_pass(0.0, obs.x, predictor)
    err = np.linalg.norm(team_value() - P_star) / np.linalg.norm(P_star)
    assert err < 0.25 and err < start / 2, (start, err)
    gain = np.linalg.inv(p.costs.R_a) @ Bg[:4, :2].T @ P_star[:4]               # robot 0's attack on [x_1, x_2]
    gain_err = np.linalg.norm(learner.Wa[0].T - gain) / np.linalg.norm(gain)
    assert gain_err < 0.15, gain_err


# ----------------------------------------------------------------------------- damage
def _replayed_iae(policy_path, beta, attack, seeds=5, duration=10.0):
    """IAE of lqr under ``attack`` at evaluation seeds 100.. (same initial poses and activations
    for every attack: common random numbers)."""
    spec = AttackSpec(model=attack, probability=beta, policy=policy_path if attack == "learned" else None)
    p = Problem(robots=2, attack=spec, timing=Timing(duration=duration))
    out = []
    for s in range(seeds):
        rng = np.random.default_rng(100 + s)
        q0, act = p.initial_state(rng), draw_activation(rng, p.beta, p.timing.n_control)
        out.append(evaluate(Simulator(p, make_controller("lqr")).run(rng, initial_state=q0, activation=act)).iae)
    return np.array(out)


@pytest.mark.parametrize("init,eta_c,beta,duration,episodes", [
    # The defaults.  Measured over training seeds 0-4: margin min(best - linear) 4.14-4.15, ratio 2.77-2.78.
    ("greedy", 0.4, 0.5, 2.0, 2),
    # Learning alone, from zero weights, with a faster critic.  Measured over training seeds
    # 0-4: margin 3.58-5.46, ratio 1.49-1.74.  (With eta_c = 0.4, 5 episodes fail for seed 0,
    # ratio 0.71; 10 episodes give margins 4.05-5.45.)
    ("zeros", 2.0, 1.0, 5.0, 5),
])
def test_best_response_to_lqr_does_more_damage_than_the_linear_attack(tmp_path, init, eta_c, beta, duration, episodes):
    """Trained against lqr, saved, replayed frozen through the 'learned' attack: on each of 5
    evaluation seeds (10 s, same initial poses and activations) lqr's IAE under the best
    response is at least its IAE under the paper's linear attack."""
    p = Problem(robots=2, attack=AttackSpec(probability=beta), timing=Timing(duration=duration))
    result = train_best_response(p, make_controller("lqr"), episodes=episodes, seed=0,
                                 settings=BestResponseSettings(init=init, eta_c=eta_c))
    path = tmp_path / "A.npz"
    attacker_policy(result).save(path)
    best, linear = _replayed_iae(str(path), beta, "learned"), _replayed_iae(None, beta, "linear")
    assert np.all(best >= linear), (best, linear)


def test_the_kept_candidate_is_the_one_doing_most_validation_damage():
    """Selection replays every candidate (initial weights, then after each episode) on the
    validation episodes and keeps the largest mean IAE; replaying the kept weights again gives
    that same number (the selection measured the file that is written), and the training curve
    is the same as without validation."""
    p = Problem(robots=2, attack=AttackSpec(probability=1.0), timing=Timing(duration=2.0))
    lqr = make_controller("lqr")
    result = train_best_response(p, lqr, episodes=3, seed=1, settings=BestResponseSettings(init="zeros"), validation=2)
    sel = result.selection
    scores = [c["IAE"] for c in sel["validation_IAE"]]
    assert [c["candidate"] for c in sel["validation_IAE"]] == ["initial", 1, 2, 3]
    chosen = [c["candidate"] for c in sel["validation_IAE"]].index(sel["chosen"])
    assert scores[chosen] == max(scores)
    again = [evaluate(Simulator(p, lqr, LearnedAttack(_policy_data(result.learner))).run(
        episode_rng(1, v, validation=True))).iae for v in range(2)]
    assert float(np.mean(again)) == scores[chosen]
    final = train_best_response(p, lqr, episodes=3, seed=1, settings=BestResponseSettings(init="zeros"), validation=0)
    assert final.selection["chosen"] == "final" and final.selection["validation_IAE"] == []
    # validation runs neither draw from the training episodes' generators nor change the weights
    assert list(final.to_pandas().IAE) == [r.IAE for r in result.curve]


# ----------------------------------------------------------------------------- CLI, files
def test_train_attacker_is_reproducible_and_replays_identically_on_any_worker_count(tmp_path):
    """Same seed: byte-identical A.npz and curve.  The file is an attacker (role, zero actor),
    its meta says lqr was predicted by its feedback law, and replaying it in a sweep gives the
    same runs.csv with 1 and 2 workers (timing columns aside)."""
    a, b = tmp_path / "a" / "A.npz", tmp_path / "b" / "A.npz"
    for out in (a, b):
        out.parent.mkdir()
        assert _train_cli(out, "--against", "lqr", "--beta", "1", "--duration", "1", "--episodes", "2", "--seed", "4") == 0
    assert a.read_bytes() == b.read_bytes()
    assert (a.parent / "A.curve.csv").read_bytes() == (b.parent / "A.curve.csv").read_bytes()
    curve = pd.read_csv(a.parent / "A.curve.csv")
    assert list(curve.columns) == ["episode", "IAE", "Jc", "status"] and list(curve.episode) == [1, 2]
    data = load_policy(a)
    assert data.role == "attacker" and data.controller == "best-response" and not data.actor.any()
    meta = _meta(a)
    assert meta["prediction"]["used"] == "feedback" and meta["prediction"]["windows"]["fitted"] == 0
    assert meta["defender"]["name"] == "lqr" and meta["episodes"] == 2 and meta["seed"] == 4
    assert meta["problem"]["beta"] == [1.0, 1.0] and meta["problem"]["attack_bound"] == [1.0, 1.0]

    spec = S.SweepSpec(controllers=("lqr", "drhrl"), robots=(2, 3), betas=(1.0,), seeds=2, attacks=("learned",),
                       config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.0}}, attack_policy=str(a),
                       options={"drhrl": {"learn": False, "kernel": "numpy"}})
    frames = []
    for workers in (1, 2):
        S.run_sweep(spec, tmp_path / f"w{workers}", workers=workers, progress=False)
        frames.append(pd.read_csv(tmp_path / f"w{workers}" / "runs.csv", keep_default_na=False)
                      .drop(columns=list(S.TIMING_COLUMNS)))
    pd.testing.assert_frame_equal(*frames)
    assert (frames[0].status == "ok").all() and len(frames[0]) == 8
    assert main(["run", "--controller", "lqr", "--attack", "learned", "--attack-policy", str(a), "--beta", "1",
                 "--duration", "1", "--out", str(tmp_path / "run"), "--quiet", "--no-plot"]) == 0


@pytest.mark.parametrize("args,used", [([], "hold"), (["--prediction", "fitted"], "fitted")])
def test_against_drmpc_the_defence_is_predicted_without_a_law(tmp_path, args, used):
    """drmpc has no feedback law: auto falls back to holding the applied input (or the fitted
    model if asked); the meta records which prediction was used in every window."""
    out = tmp_path / "D.npz"
    assert _train_cli(out, "--against", "drmpc", "--beta", "0.5", "--duration", "0.25", "--episodes", "1", *args) == 0
    pred = _meta(out)["prediction"]
    assert pred["used"] == used and pred["windows"][used] == 5 and pred["windows"]["feedback"] == 0
    assert pred["option"] == ("auto" if not args else "fitted")


def test_a_diverged_episode_is_recorded_and_training_goes_on(tmp_path):
    """An attack box 20 times the defence box, starting from the paper's linear attacker:
    episodes diverge (measured: 2 of 3 with this seed).  The curve records each diverged one
    with IAE = J_c = inf and the next episode still runs, the weights are finite and the meta
    is strict JSON (a diverged IAE is null)."""
    cfg = tmp_path / "strong.toml"
    cfg.write_text("[limits]\nattack_bound = [2.0, 2.0]\ndefence_bound = [0.1, 0.1]\ndivergence_bound = 3.0\n")
    out = tmp_path / "A.npz"
    assert _train_cli(out, "--against", "lqr", "--beta", "1", "--duration", "4", "--episodes", "3",
                      "--config", str(cfg), "--init", "linear") == 0
    curve = pd.read_csv(tmp_path / "A.curve.csv")
    diverged = curve.status == "diverged"
    assert list(curve.episode) == [1, 2, 3] and diverged.iloc[:-1].any()
    assert np.isinf(curve.IAE[diverged]).all() and np.isfinite(curve.IAE[~diverged]).all()
    data = load_policy(out)  # the loader rejects non-finite weights
    assert np.abs(data.attacker).max() > 0
    meta = _meta(out)
    assert meta["diverged_episodes"] == int(diverged.sum())
    assert (meta["final_episode"]["IAE"] is None) == bool(diverged.iloc[-1])


def _policy(path, n):
    PolicyData("dslc", "formation", np.full(2, 0.5), n, "quadratic", "tanh", "tanh", np.zeros((2, n * (n + 1) // 2)),
               np.zeros((2, n, 2)), np.zeros((2, n, 2)), {}).save(path)
    return str(path)


@pytest.mark.parametrize("case,field", [
    ("--against pid", "--against"),
    ("--against dslc --policy {shape}", "--policy"),
    ("--against lqr --policy {fits}", "--policy: controller 'lqr' has no 'policy' option"),
    ("--against dslc --policy {attacker}", "--policy"),
    ("--against lqr --out-name A.csv", "--out"),
    ("--against lqr --out-name sub", "--out"),
    ("--against lqr --attack linear", "--attack"),
    ("--against lqr --attack-policy {shape}", "--attack-policy"),
    ("--against lqr --config {linear}", "attack.model"),
    ("--against lqr --beta 0", "--beta"),
    ("--against lqr --episodes 0", "--episodes"),
    ("--against lqr --eta-c -1", "attacker.eta_c"),
    ("--against lqr --duration -1", "timing.duration"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, case, field):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    shape = _policy(inputs / "shape.npz", 12)  # two neighbour slots; the default team has one (n = 8)
    fits = _policy(inputs / "fits.npz", 8)
    attacker = inputs / "attacker.npz"
    attacker_policy(train_best_response(Problem(robots=2, attack=AttackSpec(probability=1.0), timing=Timing(duration=0.1)),
                                        make_controller("lqr"), episodes=1, seed=0, validation=0)).save(attacker)
    linear = inputs / "linear.toml"
    linear.write_text('[attack]\nmodel = "linear"\nprobability = 0.5\n')
    work = tmp_path / "work"
    work.mkdir()
    (work / "sub").mkdir()
    args = case.format(shape=shape, fits=fits, attacker=attacker, linear=linear).split()
    name = "A.npz"
    if "--out-name" in args:
        i = args.index("--out-name")
        name = args[i + 1]
        del args[i:i + 2]
    if "--beta" not in args:
        args += ["--beta", "1"]
    capsys.readouterr()
    code = main(["train-attacker", "--duration", "1", "--episodes", "1", "--out", str(work / name), "--quiet", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and field in err[0], err
    assert sorted(p.name for p in work.iterdir()) == ["sub"] and not any((work / "sub").iterdir())


# ----------------------------------------------------------------------------- policy files
def test_policy_files_do_not_depend_on_the_clock(tmp_path, monkeypatch):
    """np.savez stamps each zip entry with the current time; the policy writer does not, so a
    retrained policy is byte-identical.  A file without a role key is a learner's."""
    data = PolicyData("dslc", "formation", np.full(2, 0.5), 8, "quadratic", "tanh", "tanh", np.zeros((2, 36)),
                      np.zeros((2, 8, 2)), np.ones((2, 8, 2)), {"iae": math.inf})
    data.save(tmp_path / "now.npz")
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 86400 * 400)
    data.save(tmp_path / "later.npz")
    assert (tmp_path / "now.npz").read_bytes() == (tmp_path / "later.npz").read_bytes()
    back = load_policy(tmp_path / "now.npz")
    assert back.role == "learner" and "role" not in np.load(tmp_path / "now.npz").files
    assert back.meta == {"iae": None}


def test_fitted_prediction_uses_a_one_sample_fit_in_its_first_window():
    """The ``fitted`` predictor updates its recursive least squares before the first window:
    Theta = z u' / (|z|^2 + lambda / 100), z = [x_N(t0), 1] (one RLS step from the prior
    Theta = 0, P = 100 I), and the window's law is u(t0) + Theta[:-1]' (x_N - x_N(t0)), clipped."""
    from workbench.adversary import DefencePredictor
    from workbench.controller import Observation

    p = Problem(robots=2, attack=AttackSpec(probability=0.5))
    rng = np.random.default_rng(0)
    lqr = make_controller("lqr")
    lqr.reset(p, rng)
    pred = DefencePredictor(lqr, mode="fitted", box=(10.0, 10.0), forgetting=0.9)
    coupling = p.coupling(0.0)
    x = rng.normal(scale=0.3, size=(2, 4))
    obs = Observation(0.0, 0, x, coupling.gather(x), p.model_parameters(0.0), coupling, p.beta)
    u0 = rng.normal(size=(2, 2))
    assert pred.begin(obs, u0) == "fitted" and pred.counts["fitted"] == 1
    z = np.concatenate([obs.x_n, np.ones((2, 1))], axis=1)
    want = z[:, :, None] * u0[:, None, :] / (np.sum(z * z, axis=1) + 0.9 / 100)[:, None, None]
    np.testing.assert_allclose(pred._theta, want, rtol=1e-12, atol=1e-15)
    dx = rng.normal(scale=0.1, size=obs.x_n.shape)
    got = pred(0.0, x, obs.x_n + dx, obs.params, coupling)
    np.testing.assert_allclose(got, u0 + np.einsum("ma,mak->mk", dx, want[:, :-1, :]), rtol=1e-12)


@pytest.mark.parametrize("against,flags,field,needle", [
    ("frozen", ["--no-learn"], "--no-learn", "frozen never learns"),
    ("lqr", ["--policy", "{policy}"], "--policy", "has no 'policy' option"),
    ("lqr", ["--no-learn"], "--no-learn", "has no 'learn' option"),
])
def test_train_attacker_names_the_flag_its_defender_cannot_take(tmp_path, capsys, against, flags, field, needle):
    from studies.cli import main

    policy = tmp_path / "d.npz"
    policy.write_bytes(b"not read: the flag is refused first")
    out = tmp_path / "A.npz"
    argv = ["train-attacker", "--against", against, *[f.format(policy=policy) for f in flags], "--beta", "1",
            "--episodes", "1", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {field}:") and needle in err[0] and "controller." not in err[0]
    assert not out.exists()
