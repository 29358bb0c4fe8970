"""Learning that can be seen: named initialisations, DRHRL without attack knowledge, weight
drift, the frozen back-end, the retry rule and training over episodes."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from conftest import kernel_unavailable
from scipy.linalg import solve_continuous_are

from solvers.dslc import DSLCSettings, nominal_problem, relative_drift
from solvers.registry import make_controller
from workbench import AttackSpec, Problem, Timing
from workbench.attacks import draw_activation
from workbench.controller import Observation
from workbench.errors import ConfigError
from workbench.problem import Costs
from workbench.riccati import local_lqr
from workbench.simulator import simulate
from workbench.terminal_penalty import terminal_penalty


def _problem(m=2, beta=0.5, duration=2.0, attack="linear", **kw):
    return Problem(robots=m, attack=AttackSpec(model=attack, probability=beta), timing=Timing(duration=duration), **kw)


def _obs(problem, x, t=0.0):
    c = problem.coupling(t)
    return Observation(t, 0, x, c.gather(x), problem.model_parameters(t), c, problem.beta)


def _pair(p, seed=0):
    """Common initial poses and activations of one seed."""
    rng = np.random.default_rng(seed)
    return p.initial_state(rng), draw_activation(rng, p.beta, p.timing.n_control)


def _run(name, p, seed=0, **opts):
    q0, act = _pair(p, seed)
    c = make_controller(name, **opts)
    return c, simulate(p, c, np.random.default_rng(seed + 1000), initial_state=q0, activation=act)


# ----------------------------------------------------------------------------- the Riccati helper
def test_local_lqr_solves_each_robots_care():
    """P_i satisfies A_ii'P + PA_ii + Q - P B R^-1 B'P = 0 (residual ~1e-12 of |P|), K = R^-1 B'P,
    A - BK is Hurwitz, and robots of one role share the solve scipy gives for that role."""
    p = _problem(m=5)
    A_n, B = p.linearise(0.0)
    Q, R = p.costs.Q_block, p.costs.R_s
    P, K = local_lqr(A_n, B, Q, R)
    assert P.shape == (5, 4, 4) and K.shape == (5, 2, 4)
    for i in range(5):
        A = A_n[i, :, :4]
        res = A.T @ P[i] + P[i] @ A + Q - P[i] @ B[i] @ np.linalg.solve(R, B[i].T) @ P[i]
        assert np.abs(res).max() < 1e-9 * np.abs(P[i]).max()
        np.testing.assert_allclose(K[i], np.linalg.solve(R, B[i].T @ P[i]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(P[i], solve_continuous_are(A, B[i], Q, R), rtol=1e-10, atol=1e-12)
        assert np.linalg.eigvals(A - B[i] @ K[i]).real.max() < 0


# ----------------------------------------------------------------------------- initialisations
def test_nominal_init_is_the_riccati_gain_and_value():
    """Actor rows on x_i = -K^0_i', critic = x_i' P^0_i x_i, attacker = R_a^-1 B'P^0 (DSLC) or 0
    (DRHRL); with linear actor features the frozen nominal policy is the LQR baseline's law."""
    p = _problem(m=4, beta=0.5)
    A_n, B = p.linearise(0.0)
    P0, K0 = local_lqr(A_n, B, p.costs.Q_block, p.costs.R_s)
    for name in ("dslc", "drhrl"):
        c = make_controller(name, init="nominal", actor_features="linear", attacker_features="linear")
        c.reset(p, np.random.default_rng(0))
        np.testing.assert_allclose(c.Ws[:, :4, :], -np.swapaxes(K0, 1, 2), rtol=1e-12, atol=1e-14)
        assert not c.Ws[:, 4:, :].any()
        x_n = np.random.default_rng(1).normal(size=(4, p.neighbourhood_dim))
        np.testing.assert_allclose(c.critic_value(x_n), np.einsum("ma,mab,mb->m", x_n[:, :4], P0, x_n[:, :4]),
                                   rtol=1e-12)
        Ka = np.einsum("ab,mcb,mcd->mad", np.linalg.inv(p.costs.R_a), B, P0)
        np.testing.assert_allclose(c.Wa[:, :4, :], np.swapaxes(Ka, 1, 2) if name == "dslc" else 0.0, atol=1e-12)
    x = np.random.default_rng(2).uniform(-0.3, 0.3, (4, 4))
    frozen = make_controller("frozen", init="nominal", actor_features="linear")
    frozen.reset(p, np.random.default_rng(0))
    lqr = make_controller("lqr")
    lqr.reset(p, np.random.default_rng(0))
    box = p.limits.defence_box
    np.testing.assert_allclose(frozen.act(_obs(p, x)), np.clip(lqr.act(_obs(p, x)), -box, box), rtol=1e-12, atol=1e-14)


def test_random_init_in_range_and_reproducible_by_seed():
    p = _problem(m=3)
    RANDOM_SCALE = DSLCSettings().init_scale   # the default half-width (0.05)
    draws = {}
    for seed in (4, 4, 5):
        c = make_controller("dslc", init="random")
        c.reset(p, np.random.default_rng(seed))
        for w in (c.Wc, c.Ws, c.Wa):
            assert np.abs(w).max() <= RANDOM_SCALE and np.abs(w).max() > 0.9 * RANDOM_SCALE
        draws.setdefault(seed, []).append((c.Wc.copy(), c.Ws.copy(), c.Wa.copy()))
    for a, b in zip(*draws[4]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(draws[4][0][1], draws[5][0][1])
    d = make_controller("drhrl", init="random")
    d.reset(p, np.random.default_rng(4))
    np.testing.assert_array_equal(d.Ws, draws[4][0][1])  # same critic and actor draws as DSLC
    assert not d.Wa.any()
    wide = make_controller("dslc", init="random", init_scale=0.5)   # the authors' half-width
    wide.reset(p, np.random.default_rng(4))
    np.testing.assert_allclose(wide.Ws, 10 * draws[4][0][1], rtol=0, atol=1e-15)   # same uniform draws, scaled


def test_certificate_init_takes_the_certificates_gains():
    """The actor and attacker are the certificate's K_s, K_a on x_N (the gains the mean-square
    certificate holds for: graph-structured, not -R_s^-1 B'P), the critic its P; consistent
    preset, a feasible beta."""
    p = _problem(m=3, beta=0.5, costs=Costs(preset="consistent"))
    pen = terminal_penalty(p)
    assert pen.feasible and pen.details["mean_square_radius"] < 1
    c = make_controller("dslc", actor_features="linear", attacker_features="linear")
    c.reset(p, np.random.default_rng(0))
    np.testing.assert_array_equal(c.Ws, np.swapaxes(pen.K_s, 1, 2))
    np.testing.assert_array_equal(c.Wa, np.swapaxes(pen.K_a, 1, 2))
    x_n = np.random.default_rng(1).normal(size=(3, p.neighbourhood_dim))
    np.testing.assert_allclose(c.critic_value(x_n), np.einsum("ma,mab,mb->m", x_n[:, :4], pen.P, x_n[:, :4]), rtol=1e-12)


def test_drhrl_knows_nothing_about_the_attack():
    """DRHRL's terminal penalty (and certificate start) is the beta = 0 problem's; DSLC's is the
    attack-aware one, which differs where the attack-aware certificate exists."""
    p = _problem(m=3, beta=0.5, costs=Costs(preset="consistent"))
    nominal = nominal_problem(p)
    assert not nominal.beta.any() and nominal.robots == 3
    d, s = make_controller("drhrl"), make_controller("dslc")
    for c in (d, s):
        c.reset(p, np.random.default_rng(0))
    np.testing.assert_array_equal(d.P, terminal_penalty(nominal).P)
    np.testing.assert_array_equal(s.P, terminal_penalty(p).P)
    assert not np.allclose(d.P, s.P)
    assert d.manifest()["terminal_penalty"]["problem"].startswith("beta = 0")


def test_unknown_init_is_a_config_error():
    with pytest.raises(ConfigError, match="controller.drhrl.init: must be one of certificate, nominal, random, zeros"):
        make_controller("drhrl", init="lqr")
    with pytest.raises(ConfigError, match="controller.frozen.init"):
        make_controller("frozen", init="ones")
    with pytest.raises(ConfigError, match="controller.frozen.eta_c: unknown option"):
        make_controller("frozen", eta_c=0.1)


# ----------------------------------------------------------------------------- drift and frozen
def test_drift_is_zero_without_learning_and_positive_with_it():
    """Exactly 0 with learn=False and with zero learning rates (both back-ends); > 0 when
    learning from zeros at beta = 0; the attacker drift is reported for DSLC only."""
    p = _problem(beta=0.5)
    for opts in ({"learn": False}, {"eta_c": 0.0, "eta_s": 0.0, "eta_a": 0.0}):
        for name in ("dslc", "drhrl"):
            c, traj = _run(name, p, **opts)
            s = c.summary()
            assert traj.status == "ok" and s["drift_actor"] == 0.0 and s["drift_critic"] == 0.0
            assert ("drift_attacker" in s) == (name == "dslc") and s.get("drift_attacker", 0.0) == 0.0
    c, _ = _run("dslc", _problem(beta=0.0, attack="none"), init="zeros")
    s = c.summary()
    assert s["init"] == "zeros" and s["drift_actor"] > 0 and s["drift_critic"] > 0 and s["drift_attacker"] > 0
    assert relative_drift(np.zeros(3), np.zeros(3)) == 0.0
    assert relative_drift(np.zeros(3), np.ones(3)) == 1.0
    # a non-finite end (or start) is NaN, also from a zero start (max(0.0, nan) would be 0.0)
    assert math.isnan(relative_drift(np.zeros(3), np.array([0.0, np.nan, 0.0])))
    assert math.isnan(relative_drift(np.array([np.inf, 0.0]), np.zeros(2)))
    assert relative_drift(np.ones(2), -np.ones(2)) == 2.0


@pytest.mark.parametrize("init", ["certificate", "nominal", "random"])
def test_frozen_equals_dslc_without_learning_bit_for_bit(init):
    p = _problem(m=3, beta=1.0)
    a, ta = _run("frozen", p, seed=2, init=init)
    b, tb = _run("dslc", p, seed=2, init=init, learn=False)
    for field in ("x", "u_s", "u_a", "r"):
        np.testing.assert_array_equal(getattr(ta, field), getattr(tb, field))
    assert a.summary() == b.summary() and a.name == "frozen" and a.summary()["drift_actor"] == 0.0
    a.learn(True)
    assert a.learning is False
    x = np.random.default_rng(0).uniform(-0.2, 0.2, (3, 4))
    np.testing.assert_array_equal(a.feedback(_obs(p, x)), b.feedback(_obs(p, x)))


def test_dslc_and_drhrl_learn_identically_without_attack():
    """At beta = 0 the attack term of DSLC's prediction and cost vanishes exactly (beta * u_a = 0),
    and DRHRL's beta = 0 penalty is DSLC's: the critic and actor updates are the same numbers."""
    p = _problem(m=4, beta=0.0, duration=1.5)
    (d, td), (s, ts) = _run("drhrl", p, init="random"), _run("dslc", p, init="random")
    np.testing.assert_array_equal(d.Ws, s.Ws)
    np.testing.assert_array_equal(d.Wc, s.Wc)
    np.testing.assert_array_equal(td.x, ts.x)
    assert s.summary()["drift_attacker"] > 0


# ----------------------------------------------------------------------------- the retry rule
@pytest.mark.parametrize("kernel", ["numpy", "auto"])
def test_retry_rule_counts_and_bounds(kernel):
    """Bound 0: every pass leaves it, so each control step learns 1 + retries passes and none is
    within the bound; a huge bound: no repeat, and the run equals the one without the rule."""
    p = _problem(m=3, beta=0.5, duration=0.5)
    n = p.timing.n_control
    c, _ = _run("dslc", p, retries=3, retry_bound=1e-12, kernel=kernel)
    s = c.summary()
    assert s["learning_retries"] == 3 * n and s["retries_exhausted"] == n
    assert s["learning_updates"] == 4 * n * p.timing.horizon_steps
    c1, t1 = _run("dslc", p, retries=3, retry_bound=1e6, kernel=kernel)
    c0, t0 = _run("dslc", p, kernel=kernel)
    assert c1.summary()["learning_retries"] == 0
    np.testing.assert_array_equal(t1.x, t0.x)
    np.testing.assert_array_equal(c1.Ws, c0.Ws)


def test_retry_bound_tracking_agrees_between_kernel_and_numpy():
    from solvers import dslc_kernel

    p = _problem(m=13, beta=0.5)
    try:
        dslc_kernel.kernel_for(p.model)
    except dslc_kernel.KernelUnavailable as exc:
        kernel_unavailable(f"{exc}")
    x0 = np.random.default_rng(3).uniform(-0.8, 0.8, (13, 4))
    got = {}
    for kernel in ("numpy", "c"):
        c = make_controller("dslc", init="random", retries=1, kernel=kernel)
        c.reset(p, np.random.default_rng(1))
        c.learning_pass(0.0, x0)
        got[kernel] = c.last_pass_xmax
    assert got["numpy"] > 0.8 and got["c"] == pytest.approx(got["numpy"], rel=1e-13)


# ----------------------------------------------------------------------------- train --episodes
def test_train_episodes_reproducible_with_one_curve_row_each(tmp_path):
    from studies.cli import main

    args = ["train", "--robots", "2", "--beta", "0.5", "--attack", "linear", "--duration", "1.5", "--episodes", "3",
            "--init", "nominal", "--seed", "7", "--quiet"]
    for name in ("a", "b"):
        assert main([*args, "--out", str(tmp_path / f"{name}.npz")]) == 0
    curve = pd.read_csv(tmp_path / "a.curve.csv")
    assert list(curve.columns) == ["episode", "IAE", "Jc", "drift_actor", "drift_critic", "drift_attacker", "status"]
    assert list(curve.episode) == [1, 2, 3] and set(curve.status) == {"ok"} and (curve.drift_actor > 0).all()
    assert (tmp_path / "a.curve.csv").read_text() == (tmp_path / "b.curve.csv").read_text()
    a, b = (np.load(tmp_path / f"{n}.npz") for n in "ab")
    for key in ("actor", "critic", "attacker"):
        np.testing.assert_array_equal(a[key], b[key])
    meta = json.loads(str(a["meta"]))
    assert meta["episodes"] == 3 and meta["init"] == "nominal" and meta["status"] == "ok"   # episode 1's init
    assert (tmp_path / "a.curve.png").stat().st_size > 2000
    # episodes differ in their initial conditions: the IAE is not the same number three times
    assert curve.IAE.nunique() == 3


def test_train_stops_at_a_diverged_episode_and_keeps_the_last_finite_weights(tmp_path):
    from studies.cli import main
    from workbench.policy import load_policy

    cfg = tmp_path / "c.toml"
    cfg.write_text("[controller.dslc]\neta_c = 1e200\neta_s = 1e200\neta_a = 1e200\n")
    out = tmp_path / "p.npz"
    with np.errstate(all="ignore"):
        assert main(["train", "--config", str(cfg), "--duration", "1", "--episodes", "4", "--quiet", "--beta", "0.5",
                     "--attack", "linear", "--out", str(out)]) == 0
    curve = pd.read_csv(tmp_path / "p.curve.csv")
    assert list(curve.status) == ["diverged"]
    pol = load_policy(out)                       # finite: the weights the episode started from
    c = make_controller("dslc")
    c.reset(_problem(beta=0.5), np.random.default_rng(0))
    np.testing.assert_array_equal(pol.actor, c.Ws)
    assert pol.meta["status"] == "diverged"


def test_train_rejects_bad_episodes_and_init(tmp_path, capsys):
    from studies.cli import main

    for extra, field in ((["--episodes", "0"], "--episodes"), (["--init", "lqr"], "controller.dslc.init")):
        assert main(["train", "--quiet", "--out", str(tmp_path / "p.npz"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0]
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- records
def test_init_and_drift_reach_metrics_csv_runs_csv_and_manifest(tmp_path):
    from studies import sweep as S
    from studies.cli import main

    out = tmp_path / "run"
    assert main(["run", "--controller", "drhrl", "--init", "nominal", "--duration", "1", "--beta", "0.5",
                 "--attack", "linear", "--no-plot", "--quiet", "--out", str(out)]) == 0
    metrics = pd.read_csv(out / "metrics.csv")
    assert metrics.loc[0, "init"] == "nominal" and metrics.loc[0, "drift_actor"] > 0 and np.isnan(metrics.loc[0, "drift_attacker"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["controller_manifest"]["init"] == "nominal" and manifest["controller_options"]["init"] == "nominal"
    spec = S.spec_from_flags(controllers="dslc,frozen,lqr", robots="2", beta="0.5", seeds=1, attack="linear",
                             duration=1.0, iae_start=0.0, init="random")
    assert spec.options == {"dslc": {"init": "random"}, "frozen": {"init": "random"}}
    res = S.run_sweep(spec, tmp_path / "sw", workers=1, progress=False)
    runs = pd.read_csv(res.out / "runs.csv", keep_default_na=False)
    assert list(runs.init) == ["random", "random", ""]
    assert runs.drift_actor[1] == "0" and float(runs.drift_actor[0]) > 0 and runs.drift_attacker[2] == ""
    assert runs.drift_actor[0] == f"{float(runs.drift_actor[0]):.9g}"  # numeric column, written %.9g
    with pytest.raises(ConfigError, match="--init"):
        S.spec_from_flags(controllers="lqr", robots="2", beta="0", seeds=1, attack="none", init="nominal")


# ----------------------------------------------------------------------------- measured relationships
def _second_half_jc(traj):
    """J_c = int |x|^2 + 0.5 |u|^2 over the second half of the run (left rectangle rule)."""
    k0 = len(traj.u_s) // 2
    dt = np.diff(traj.t)[k0:]
    u = traj.applied_input[k0:]
    return float(np.sum((np.sum(traj.x[k0:-1] ** 2, axis=(1, 2)) + 0.5 * np.sum(u**2, axis=(1, 2))) * dt))


def _learned_and_frozen(p, name, init, seeds=range(5), **opts):
    out = []
    for seed in seeds:
        _, learned = _run(name, p, seed=seed, init=init, **opts)
        _, frozen = _run("frozen", p, seed=seed, init=init)
        out.append((learned, frozen))
    return out


def test_learning_from_zeros_does_worse_than_zero_control():
    """Measured, and against the issue's guess: from zeros at beta = 0 (2 robots, 20 s, the paper's
    settings) online learning ends with a *higher* second-half J_c than the zero policy it started
    from, or diverges: on seeds 0-4 all five (9 of seeds 0-9).  Zeros is not admissible (the
    open loop has integrators) and the critic, learning at eta_c = 0.02 from x' 0 x, gives the
    actor no useful target before the state has grown."""
    p = _problem(beta=0.0, attack="none", duration=20.0)
    worse = sum(_second_half_jc(learned) > _second_half_jc(frozen) if learned.status == "ok" else True
                for learned, frozen in _learned_and_frozen(p, "drhrl", "zeros"))
    assert worse >= 4, worse


def test_a_learning_critic_from_nominal_beats_its_start_under_attack():
    """Measured: DRHRL from the nominal LQR start with a bootstrapped critic learning at eta_c = 1
    (``terminal="critic"``; the settings the study found to learn) against the paper's linear
    attacker at beta = 1 (2 robots, 20 s) ends below its frozen start: total IAE over seeds 0-4
    30.6 against 83.9, lower on 4 of 5 seeds (seed 4: 3.61 against 3.44)."""
    p = _problem(beta=1.0, duration=20.0)
    runs = _learned_and_frozen(p, "drhrl", "nominal", terminal="critic", eta_c=1.0)
    from workbench.metrics import MetricSettings, evaluate

    ms = MetricSettings(iae_start=0.0)
    iae = np.array([[evaluate(t, ms).iae for t in pair] for pair in runs])
    assert all(t.status == "ok" for pair in runs for t in pair)
    assert (iae[:, 0] < iae[:, 1]).sum() >= 4 and iae[:, 0].sum() < 0.5 * iae[:, 1].sum(), iae


def test_dslc_critic_fails_where_the_game_is_ill_posed():
    """Measured: with a critic that learns (terminal="critic", eta_c = 1, from nominal) DSLC fails
    at beta = 1 under the paper's weights, where R_s^-1 - beta R_a^-1 = -8 I and the game has no
    value (model.md): on seeds 0-9 its critic moved by more than 97 % and the run diverged (6 of
    10) or reached IAE 280-720, while DRHRL, which ignores the attack, reached 3.6-9.1.  Under the
    consistent preset (R_s^-1 - R_a^-1 = 8 I) DSLC and DRHRL both stay at IAE 1-3.4."""
    from workbench.metrics import MetricSettings, evaluate

    ms = MetricSettings(iae_start=0.0)
    opts = {"terminal": "critic", "eta_c": 1.0, "init": "nominal"}
    for preset in ("paper", "consistent"):
        p = _problem(beta=1.0, duration=20.0, costs=Costs(preset=preset))
        for seed in range(3):
            c, dslc = _run("dslc", p, seed=seed, **opts)
            _, drhrl = _run("drhrl", p, seed=seed, **opts)
            assert drhrl.status == "ok" and evaluate(drhrl, ms).iae < 10, (preset, seed)
            if preset == "paper":
                assert c.summary()["drift_critic"] > 0.9 and evaluate(dslc, ms).iae > 100, seed
            else:
                assert dslc.status == "ok" and evaluate(dslc, ms).iae < 5, seed
