"""The stealthy attacker (issue 27 item 4): trained against a residual detector under the
constraint that its detection rate stays at most RATE, by the black-box search
(studies/best_response.py) and by the actor-critic trainer (workbench/adversary.py).

The properties: on fresh seeds the saved attacker's detection rate stays at most its rate
(within the 95 % CI of the mean over those seeds) while it still does damage (paired IAE
increase over no attack, CI above 0); the constraint ranks feasibility first; the residual
weights S are the residual's normalised square per unit input; and the bad-input contract of
``train-attacker --stealth``."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from studies.best_response import (SearchSettings, Start, _choose, rollout_detector, rollout_job, search,
                                   stealth_objective)
from studies.cli import main
from studies.sweep.executors import Evaluator
from studies.sweep.jobs import attach, execute, registry_entry
from solvers.registry import make_controller
from workbench import config as wb_config
from workbench.adversary import linear_attacker_weights, stealth_weights, train_best_response
from workbench.attacks import LearnedAttack
from workbench.detectors import nominal_model, normalised, residual_variance
from workbench.errors import ConfigError
from workbench.metrics import evaluate
from workbench.simulator import Simulator

#: 4 s runs at beta 1 (every step attacked), the IAE from t = 0; noise five times the
#: example's (examples/noise_detector.toml), so that a stealthy attack has room to do damage.
CONFIG = {"robots": 2, "attack": {"model": "none", "probability": 1.0}, "timing": {"duration": 4.0},
          "metrics": {"iae_start": 0.0}, "noise": {"process": 0.01, "measurement": 0.005},
          "detector": {"kind": "chi2", "calibration_runs": 3}}
RATE = 0.2
#: Fresh seeds of the check (a spawn-key head no search or trainer stream uses).
FRESH = 8
FRESH_STREAM = 9


def _problem(config=CONFIG):
    return wb_config.from_dict(config).problem


def _defender(backend="lqr", config=CONFIG):
    job = attach({"backend": backend, "registry": registry_entry(backend), "config": config, "options": {}})
    return {k: job[k] for k in ("backend", "registry", "config", "options", "files")}


def _fresh(problem, data, seed=0):
    """(detection rates, paired IAE increases over no attack) of the attacker ``data`` on the
    fresh seeds, at the problem's detector threshold."""
    from workbench.attacks import NoAttack

    cfg = wb_config.from_dict(CONFIG)
    det, gain = [], []
    for k in range(FRESH):
        runs = []
        for attack in (LearnedAttack(data), NoAttack()):
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(FRESH_STREAM, k)))
            runs.append(evaluate(Simulator(problem, make_controller("lqr"), attack).run(rng), cfg.metrics))
        det.append(0.0 if math.isnan(runs[0].detection_rate) else runs[0].detection_rate)
        gain.append(runs[0].iae - runs[1].iae)
    return np.array(det), np.array(gain)


def _ci(x):
    return 1.96 * float(np.std(x, ddof=1)) / math.sqrt(len(x))


@pytest.mark.slow
def test_stealthy_search_stays_within_its_rate_on_fresh_seeds_and_still_does_damage():
    """The black-box stealthy best response against lqr: its mean detection rate on 8 fresh
    seeds is at most RATE within that mean's 95 % CI (the rate is a mean over seeds, so a fresh
    draw can exceed it by sampling error only), and its paired IAE increase over no attack has
    a 95 % CI above 0. Its start, the linear attack, is detected well above the rate on the
    same seeds (so the constraint is what keeps it down)."""
    p = _problem()
    shape = (p.robots, p.neighbourhood_dim, p.robot.NU)
    settings = SearchSettings(population=5, generations=3, training_seeds=2, validation_seeds=3, finalists=2,
                              stealth_rate=RATE)
    starts = [Start("linear", "tanh", linear_attacker_weights(p), transferred=True)]
    with Evaluator(1) as ev:
        res = search(_defender(), shape, starts, settings, 5, ev.map)
    sel = res.selection
    assert sel["feasible"] and sel["detection_rate"] <= RATE and sel["stealth_rate"] == RATE
    h = sel["detector"]["threshold"]
    problem = p.replace(detector=replace(p.detector, threshold=h))
    from workbench.adversary import attacker_data

    det, gain = _fresh(problem, attacker_data(p, res.features, res.weights))
    assert det.mean() - _ci(det) <= RATE, (det, RATE)
    assert gain.mean() - _ci(gain) > 0, gain
    free_det, _ = _fresh(problem, attacker_data(p, "tanh", linear_attacker_weights(p)))
    assert free_det.mean() > 2 * RATE, free_det


@pytest.mark.slow
def test_stealthy_actor_critic_stays_within_its_rate_on_fresh_seeds_and_still_does_damage():
    """The actor-critic stealthy best response (Lagrangian penalty and validation selection):
    the same two properties on fresh seeds as the black-box one."""
    p = _problem()
    cfg = wb_config.from_dict(CONFIG)
    res = train_best_response(p, make_controller("lqr"), episodes=4, seed=5, validation=3, metrics=cfg.metrics,
                              stealth_rate=RATE)
    st = res.selection["stealth"]
    assert st["feasible"] and st["detection_rate"] <= RATE
    assert [e["episode"] for e in st["episodes"]] == [1, 2, 3, 4]
    problem = p.replace(detector=replace(p.detector, threshold=st["detector"]["threshold"]))
    from workbench.adversary import _policy_data

    det, gain = _fresh(problem, _policy_data(res.learner))
    assert det.mean() - _ci(det) <= RATE, (det, RATE)
    assert gain.mean() - _ci(gain) > 0, gain


# ----------------------------------------------------------------------------- the constraint
def test_objective_ranks_every_feasible_candidate_above_every_infeasible_one():
    """Deb's rule: within the rate, the damage score; beyond it, minus the excess, so less
    violation ranks higher and any feasible candidate (score >= 0) above all."""
    assert stealth_objective(3.0, 0.5, None) == 3.0
    assert stealth_objective(0.0, 0.2, 0.2) == 0.0
    assert stealth_objective(1e4, 0.21, 0.2) < 0 <= stealth_objective(0.0, 0.19, 0.2)
    assert stealth_objective(1e4, 0.9, 0.2) < stealth_objective(0.0, 0.3, 0.2)


def test_selection_keeps_only_candidates_within_the_rate():
    """_choose with ``eligible``: the strongest eligible candidate (an ineligible stronger one
    is never kept); none eligible: the lowest detection rate."""
    val = [{"score": 10.0, "per_seed": [10.0, 10.0], "detection_rate": 0.9},
           {"score": 3.0, "per_seed": [3.0, 3.0], "detection_rate": 0.1},
           {"score": 5.0, "per_seed": [5.0, 5.0], "detection_rate": 0.15},
           {"score": 20.0, "per_seed": [20.0, 20.0], "detection_rate": 0.5}]
    ok = [v["detection_rate"] <= 0.2 for v in val]
    assert _choose(val, [True, False], 0.05, ok) == 2
    assert _choose(val, [True, False], 0.05, [False] * 4) == 1


def test_stealth_weights_are_the_normalised_residual_per_unit_input():
    """One interval of a single-channel input u_j from the desired pose: the residual's
    normalised square is t_c S_j u_j^2 (S is the diagonal of J' Sigma^-1 J / t_c; with one
    channel the diagonal is exact). u_j = 1e-3 keeps the flow linear in u to ~1e-3 relative,
    the tolerance."""
    p = _problem()
    S = stealth_weights(p)                                                      # [M, NU]
    q0 = p.robot.desired_poses(p.reference.sample(0.0).q, p.coupling(0.0))
    advance = nominal_model(p)
    for j in range(p.robot.NU):
        u = np.zeros((p.robots, p.robot.NU))
        u[:, j] = 1e-3
        r = advance(q0, u, 0.0) - advance(q0, np.zeros_like(u), 0.0)
        e, _ = normalised(r, residual_variance(p))
        np.testing.assert_allclose(e, p.timing.control_interval * S[:, j] * 1e-6, rtol=1e-3)


def test_a_search_without_stealth_runs_its_rollouts_without_the_detector_and_the_same_draws():
    """Without a rate the rollouts' detector is off (no rollout calibrates) and a rollout's IAE
    is the one with the detector on: the run's draws do not depend on it (bit-identical on one
    machine)."""
    p = _problem()
    d = _defender()
    off, record = rollout_detector(d, SearchSettings(), 1)
    assert record is None and off["config"]["detector"]["kind"] == "none"
    W = linear_attacker_weights(p)
    a = execute(rollout_job(off, "tanh", W, 1, (2, 0), "a"))
    b = execute(rollout_job(d, "tanh", W, 1, (2, 0), "b"))
    assert a["status"] == b["status"] == "ok" and a["IAE"] == b["IAE"]
    assert math.isnan(a["detection_rate"]) and 0 <= b["detection_rate"] <= 1


def test_stealthy_search_refuses_a_defender_without_detector_or_a_rate_at_the_false_alarm():
    nodet = {k: v for k, v in CONFIG.items() if k != "detector"}
    with pytest.raises(ConfigError, match="detector"):
        rollout_detector(_defender(config=nodet), SearchSettings(stealth_rate=0.2), 1)
    with pytest.raises(ConfigError, match="false-alarm"):
        rollout_detector(_defender(), SearchSettings(stealth_rate=0.01), 1)
    for bad in (0.0, 1.0, -0.1, math.nan):
        with pytest.raises(ConfigError):
            SearchSettings(stealth_rate=bad)


# ----------------------------------------------------------------------------- the command
@pytest.fixture
def detector_toml(tmp_path):
    path = tmp_path / "nd.toml"
    path.write_text('robots = 2\n[timing]\nduration = 2.0\n[attack]\nprobability = 1.0\n'
                    '[noise]\nprocess = 0.002\nmeasurement = 0.001\n[detector]\nkind = "chi2"\ncalibration_runs = 2\n')
    return path


@pytest.mark.parametrize("args, field", [
    (["--beta", "1"], "--stealth"),                                   # no detector configured
    (["--config", "{cfg}", "--stealth", "0.01"], "--stealth"),          # at the false-alarm rate
    (["--config", "{cfg}", "--stealth", "1"], "--stealth"),
    (["--config", "{cfg}", "--validation", "0"], "--validation"),
    (["--config", "{cfg}", "--method", "cma", "--stealth", "0"], "--stealth"),
])
def test_train_attacker_stealth_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, detector_toml, args,
                                                                         field):
    out = tmp_path / "a.npz"
    args = [a.replace("{cfg}", str(detector_toml)) for a in args]
    argv = ["train-attacker", "--against", "lqr", "--episodes", "1", "--stealth", "0.2", *args, "--out", str(out)]
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and field in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nd.toml"]


def test_train_attacker_stealth_writes_a_feasible_attacker(tmp_path, capsys, detector_toml):
    """The actor-critic route end to end: the file records the rate, the calibrated threshold,
    the multiplier of every episode and a kept candidate within the rate on validation."""
    from workbench.policy import load_policy

    out = tmp_path / "a.npz"
    main(["train-attacker", "--against", "lqr", "--config", str(detector_toml), "--episodes", "2", "--stealth", "0.3",
          "--out", str(out), "--quiet"])
    st = load_policy(out, "a").meta["selection"]["stealth"]
    assert st["rate"] == 0.3 and st["detector"]["source"] == "calibrated" and len(st["episodes"]) == 2
    assert st["feasible"] and st["detection_rate"] <= 0.3


# ----------------------------------------------------------------------------- the study
def _study_runs(root, sigma, rate, rows):
    """A sweep folder's runs.csv of the study (only the columns the table reads)."""
    import pandas as pd

    from studies.catalogue import stealth as S

    sub = S.sub_name(sigma, rate)
    folder = root / sub if sub else root
    folder.mkdir(parents=True, exist_ok=True)
    cols = ["controller", "robots", "beta", "seed", "attack", "status", "IAE", "critic", "detection_rate",
            "false_alarm_rate", "time_to_detect"]
    pd.DataFrame(rows, columns=cols).to_csv(folder / "runs.csv", index=False)


def _row(ctrl, attack, seed, iae, det, status="ok", fa=0.01, ttd=0.5):
    return [ctrl, 2, 1.0, seed, attack, status, iae, "", det, fa, ttd]


def _fake_study(tmp_path):
    from studies.catalogue import stealth as S

    lo, hi = S.NOISE_LEVELS
    _study_runs(tmp_path, lo, None, [_row("lqr", "none", s, 1.0 + 0.1 * s, "") for s in range(3)]
                + [_row("lqr", "linear", s, 2.0 + 0.1 * s, 0.01) for s in range(3)]
                + [_row("lqr", "learned", s, 9.0, 0.9) for s in range(3)]
                + [_row("lqr", "best-response", s, 11.0 + 0.1 * s, 1.0) for s in range(3)])
    # rate 0.05: a paired increase of 0.5 on every seed, within the rate; rate 0.2: no damage
    _study_runs(tmp_path, lo, S.RATES[0], [_row("lqr", "best-response", s, 1.5 + 0.1 * s, 0.04) for s in range(3)])
    _study_runs(tmp_path, lo, S.RATES[1], [_row("lqr", "best-response", s, 1.0 + 0.1 * s + (0.01, -0.01, 0.0)[s], 0.3)
                                           for s in range(3)])
    return S


def test_stealth_table_has_the_issue_columns_one_row_per_cell(tmp_path):
    """table_stealth.csv of hand-made runs: exactly the columns of issue 27, one row per
    (defender, attack, rate, noise, M, beta), the learned attack named dslc-learned, the means
    and counts of its runs, detection rate empty for no attack."""
    S = _fake_study(tmp_path)
    tab = S.stealth_table(S._runs(tmp_path))
    assert tuple(tab.columns) == S.COLUMNS == (
        "defender", "critic", "attack", "stealth_rate", "noise", "robots", "beta", "n", "IAE_mean", "IAE_ci95",
        "IAE_median", "diverged", "detection_rate", "false_alarm_rate", "time_to_detect")
    assert list(tab.attack) == ["none", "linear", "dslc-learned", "best-response", "best-response", "best-response"]
    assert list(tab.stealth_rate)[-3:] == [S.RATES[0], S.RATES[1], ""]     # the frontier's order
    none = tab.iloc[0]
    assert none.n == 3 and math.isclose(none.IAE_mean, 1.1) and math.isnan(none.detection_rate)
    assert math.isclose(tab.iloc[3].detection_rate, 0.04) and tab.iloc[3].diverged == 0


def test_stealth_findings_answer_both_questions_on_the_numbers(tmp_path):
    S = _fake_study(tmp_path)
    S.write_table(tmp_path, None)
    from studies.catalogue.base import StudyResult

    out = S.findings(StudyResult("stealth", tmp_path, {"": tmp_path}, {}))
    by = {(f.claim.split(" (")[0], f.holds): f for f in out}
    assert ("the paper's linear attack is stealthy under the chi-square residual detector", True) in by
    assert ("the paper's dslc-learned attack is stealthy under the chi-square residual detector", False) in by
    dmg = by[(f"a stealthy attacker at rate {S.RATES[0]:g} still does damage", True)]
    assert "IAE increase 0.5 [" in dmg.evidence and "(5 % of the unconstrained best response's)" in dmg.evidence
    assert (f"a stealthy attacker at rate {S.RATES[1]:g} still does damage", False) in by
    assert (f"the stealthy best response at rate {S.RATES[1]:g} stays within its rate on the evaluation runs", False) \
        in by


def test_stealth_frontier_figure_is_drawn(tmp_path):
    S = _fake_study(tmp_path)
    S.write_table(tmp_path, None)
    (path,) = S.figures(tmp_path, None)
    assert path.name == S.FIGURE and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stealth_study_full_grid_and_its_quick_version():
    """The full study keeps the issue's grid (5 defenders, 2 noise levels, 2 rates, M = 2, 4,
    beta 0.5, 1, 5 seeds); --quick keeps one noise level and one rate with a small search, and
    every sweep's detector is calibrated on the noise model (one threshold per problem)."""
    from studies import catalogue
    from studies.catalogue.base import resolve
    from studies.catalogue import stealth as S

    study = catalogue.get("stealth")
    full = resolve(study)
    assert list(full)[0] == "" and len(full) == len(S.NOISE_LEVELS) * (1 + len(S.RATES)) == 6
    for sub, spec in full.items():
        assert spec.controllers == S.DEFENDERS and spec.robots == (2, 4) and spec.betas == (0.5, 1.0)
        assert spec.seeds == 5 and spec.config["detector"]["calibration"] == "model"
        assert {k: v for k, v in spec.response_search.items() if k != "stealth_rate"} == S.SEARCH
    quick = resolve(study, quick=True)
    assert list(quick) == ["", f"noise-{S.ROOT_NOISE:g}-stealth-{S.QUICK_RATES[0]:g}"]
    for sub, spec in quick.items():
        assert spec.robots == (2,) and spec.betas == (1.0,) and spec.seeds == 1
        assert spec.config["timing"]["duration"] == 10.0 and spec.config["detector"]["kind"] == "chi2"
        assert spec.config["noise"]["process"] == S.ROOT_NOISE
        rate = spec.response_search.get("stealth_rate")
        assert (rate is None) == ("stealth" not in sub) and (rate is None or f"stealth-{rate:g}" in sub)
        assert {k: v for k, v in spec.response_search.items() if k != "stealth_rate"} == S.QUICK_SEARCH
        assert spec.attacks == (("best-response",) if rate else ("none", "linear", "learned", "best-response"))


def _study_cell(backend="lqr"):
    """(configuration, problem, controller) of the quick stealth study's unattacked cell."""
    from studies import runner
    from studies.catalogue import stealth as S
    from studies.catalogue.base import resolve
    from studies.sweep.cells import cell_config, plan

    spec = resolve(S.STUDY, quick=True)[""]
    cell = next(c for c in plan(spec) if c.attack == "none" and c.label == backend)
    cfg = wb_config.from_dict(cell_config(spec, cell, None))
    return spec, cfg, runner.build(cfg, cell.backend, spec.options.get(backend))[0]


def test_the_study_cells_and_the_stealthy_search_share_one_threshold():
    """The stealth study's cells and its stealthy best response's calibration (the search's
    problem: attack off, response_overrides) get the same threshold, whatever their seeds, so
    the attacker is judged at the threshold it was trained against."""
    from studies.best_response import calibrate_defender
    from studies.sweep.cells import plan, response_config
    from workbench.simulator import calibrate

    spec, cfg, ctrl = _study_cell("lqr")
    cell = next(c for c in plan(spec) if c.attack == "best-response" and c.label == "lqr")
    trained = calibrate_defender(_defender("lqr", response_config(spec, cell)), 11)
    cell_h = calibrate(cfg.problem, ctrl, 12)
    assert trained["source"] == cell_h["source"] == "model" and trained["threshold"] == cell_h["threshold"]


@pytest.mark.slow
@pytest.mark.parametrize("backend, runs", [("lqr", 60), ("dslc", 40), ("drmpc", 12)])
def test_a_study_cell_detector_meets_its_false_alarm_rate_on_fresh_attack_free_runs(backend, runs):
    """The quick stealth study's unattacked cell: the detector calibrated as the study
    calibrates it, on ``runs`` fresh attack-free runs of that cell (the cell's own draws for
    seeds 0 .. runs - 1, as a sweep makes them): the mean alarm rate is alpha within the CI of
    tests/test_detectors.py (units (run, robot), whose alarm rates scatter several times more
    than a binomial count of robot-steps because alarms cluster; 99.9 %)."""
    from workbench.attacks import NoAttack
    from studies.sweep.cells import group_draws, group_seed

    spec, cfg, ctrl = _study_cell(backend)
    p = cfg.problem
    units = []
    for seed in range(runs):
        q0, act, rng = group_draws(p, group_seed(spec.base_seed, "paired", 2, 1.0, seed))
        traj = Simulator(p, ctrl, NoAttack()).run(rng, initial_state=q0, activation=act)
        units.append(traj.detection.alarm.mean(axis=0))
    units = np.concatenate(units)
    alpha = p.detector.false_alarm
    se = units.std(ddof=1) / math.sqrt(units.size)
    assert abs(units.mean() - alpha) <= 3.29 * se, (units.mean(), se)
    assert 3.29 * se < alpha


def test_false_alarm_range_is_the_model_laws_scatter_around_alpha():
    """The yardstick of the unattacked runs' false-alarm rate: the model's mean alarm rate over
    k runs. It holds alpha (the threshold is calibrated to it on the same law), shrinks as k
    grows (about as 1 / sqrt(k): a 20-run range is at most half a 1-run range), and for one run
    is far wider than a binomial interval of its robot-steps (alarms cluster)."""
    from studies.catalogue import stealth as S

    p = wb_config.from_dict({"robots": 2, "timing": {"duration": 10.0}, **S.noise_config(S.ROOT_NOISE)}).problem
    alpha = p.detector.false_alarm
    one, many = S.false_alarm_range(p, 1), S.false_alarm_range(p, 20)
    assert one[0] <= alpha <= one[1] and many[0] <= alpha <= many[1]
    assert many[1] - many[0] <= 0.5 * (one[1] - one[0])
    steps = p.timing.n_control * p.robots
    assert one[1] - one[0] > 2 * 1.96 * math.sqrt(alpha * (1 - alpha) / steps)
