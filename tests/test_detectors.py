"""Noise on the poses and the residual detectors (workbench/noise.py, workbench/detectors.py).

Short runs of 2 robots with LQR (40 control steps) keep these fast.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from solvers import make_controller
from studies.cli import main
from workbench import AttackSpec, Controller, Problem, Timing, evaluate, simulate
from workbench.attacks import AttackPolicy, draw_activation
from workbench.simulator import calibrate
from workbench.detectors import (DetectorSpec, Detection, attacked_steps, detect, detection_metrics,
                                 nominal_model, normalised, residual_variance, residuals, statistic)
from workbench.errors import ConfigError
from workbench.io import dumps
from workbench.noise import NoiseSpec
from workbench.simulator import Simulator
from workbench.trajectory import Trajectory

SIGMA_P, SIGMA_M = 0.002, 0.001
NOISE = NoiseSpec(process=SIGMA_P, measurement=SIGMA_M)


def problem(duration=2.0, robot_kind="unicycle", **changes) -> Problem:
    return Problem(robots=2, robot_kind=robot_kind, timing=Timing(duration=duration), **changes)


class ConstantAttack(AttackPolicy):
    """u_a = value for every robot and step (clipped to the attack box by the simulator)."""

    name = "constant"

    def __init__(self, value):
        self.value = np.asarray(value, float)

    def __call__(self, t, x, x_n):
        return np.tile(self.value, (x.shape[0], 1))


class Probe(Controller):
    """LQR that records every observation it is handed."""

    name = "probe"

    def __init__(self):
        super().__init__()
        self.inner = make_controller("lqr")
        self.seen = []

    def reset(self, problem, rng):
        self.seen = []
        self.inner.reset(problem, rng)

    def act(self, obs):
        self.seen.append(obs.x.copy())
        return self.inner.act(obs)


# ---------------------------------------------------------------------------- noise off: today's run
def reference_run(p: Problem, controller, rng) -> Trajectory:
    """The loop as it was before noise existed, driven through the simulator's public step API
    (observe, advance) in the documented draw order: initial state, activation, the attack's and
    the controller's child seeds."""
    from workbench.attacks import make_attack

    sim = Simulator(p, controller)
    attack = make_attack(p.attack)
    n = p.timing.n_control
    q = p.initial_state(rng)
    act = draw_activation(rng, p.beta, n)
    attack.reset(p, np.random.default_rng(rng.integers(2**63)))
    controller.reset(p, np.random.default_rng(rng.integers(2**63)))
    qs, us_all, ua_all = [q], [], []
    for k in range(n):
        t = k * p.timing.control_interval
        obs = sim.observe(q, t, k)
        us = np.clip(controller.act(obs), -p.limits.defence_box, p.limits.defence_box)
        attack.observe(obs, us)
        ua = np.clip(attack(t, obs.x, obs.x_n), -p.limits.attack_box, p.limits.attack_box)
        q = sim.advance(q, us + act[k][:, None] * ua, t)
        qs.append(q)
        us_all.append(us)
        ua_all.append(ua)
    return np.array(qs), np.array(us_all), np.array(ua_all), rng.integers(2**63)


@pytest.mark.parametrize("spec", [NoiseSpec(), NoiseSpec(process=(0, 0, 0, 0), measurement=0.0)],
                         ids=["default", "explicit-zero"])
def test_noise_off_is_bit_identical_to_the_loop_without_noise(spec):
    p = problem(attack=AttackSpec(model="linear", probability=0.5), noise=spec)
    q, us, ua, after = reference_run(p, make_controller("lqr"), np.random.default_rng(7))
    rng = np.random.default_rng(7)
    traj = simulate(p, make_controller("lqr"), rng)
    np.testing.assert_array_equal(traj.q, q)
    np.testing.assert_array_equal(traj.u_s, us)
    np.testing.assert_array_equal(traj.u_a, ua)
    assert traj.q_meas is None and traj.detection is None
    assert rng.integers(2**63) == after          # no extra draw from the run's generator
    m = evaluate(traj)
    assert all(math.isnan(getattr(m, k)) for k in ("detection_rate", "false_alarm_rate", "time_to_detect",
                                                   "undetected_robots"))


# ---------------------------------------------------------------------------- the measured state
def test_the_controller_sees_the_measured_state_and_the_plant_the_true_one():
    p = problem(noise=NOISE)
    probe = Probe()
    traj = simulate(p, probe, np.random.default_rng(3))
    n = traj.u_s.shape[0]
    assert traj.q_meas.shape == traj.q.shape and len(probe.seen) == n
    sim = Simulator(p, None)
    for k in range(n):
        measured = sim.observe(traj.q_meas[k], traj.t[k], k).x
        np.testing.assert_array_equal(probe.seen[k], measured)
        np.testing.assert_array_equal(traj.x[k], sim.observe(traj.q[k], traj.t[k], k).x)   # the log: the truth
    v = traj.q_meas - traj.q
    # the measurement error has the configured spread (n+1 samples x 2 robots x 4 channels = 328
    # draws: the sample sd lies within 25 % of sigma_m with probability > 0.999)
    assert abs(v.std() / SIGMA_M - 1) < 0.25 and not np.allclose(probe.seen[5], traj.x[5])


def noise_sequences(traj, p):
    """v(k) = q_meas - q and w(k) = q(k+1) - Phi(q(k), u(k)) of a run."""
    v = traj.q_meas - traj.q
    u = traj.applied_input
    predict = nominal_model(p)
    w = np.array([traj.q[k + 1] - predict(traj.q[k], u[k], traj.t[k]) for k in range(u.shape[0])])
    return v, w


def test_common_random_numbers_two_controllers_see_the_same_noise():
    """As a study cell runs them: the same group generator state for each controller."""
    from studies.sweep.cells import group_draws

    p = problem(attack=AttackSpec(model="linear", probability=0.5), noise=NOISE)
    seq = np.random.SeedSequence(11, spawn_key=(0, 1, 2, 3))
    runs = []
    for name in ("lqr", "frozen"):
        q0, act, rng = group_draws(p, seq)
        runs.append(simulate(p, make_controller(name), rng, initial_state=q0, activation=act))
    a, b = (noise_sequences(t, p) for t in runs)
    assert not np.allclose(runs[0].u_s, runs[1].u_s)          # two different closed loops ...
    # ... with the same noise, up to the rounding of q + v - q and of the replayed RK4 step
    # (|q| ~ 1: a few ulp of 1)
    np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-12)
    assert abs(a[1].std() / SIGMA_P - 1) < 0.25


def test_process_noise_does_not_move_the_measurement_stream():
    """Two streams: switching process noise on leaves the measurement errors unchanged."""
    runs = [simulate(problem(noise=NoiseSpec(process=s, measurement=SIGMA_M)), make_controller("lqr"),
                     np.random.default_rng(5)) for s in (0.0, SIGMA_P)]
    np.testing.assert_allclose(runs[0].q_meas - runs[0].q, runs[1].q_meas - runs[1].q, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- residuals and statistics
def test_residual_is_zero_without_noise_and_minus_tc_u_a_under_attack():
    """theta and v integrate omega_r - u_1 and a_r - u_2 alone, so a held attack u_a shifts
    them by exactly -t_c u_a; without attack the nominal model is the plant (same RK4)."""
    p = problem(attack=AttackSpec(probability=1.0))
    for value, expect in (((0.0, 0.0), 0.0), ((0.3, -0.2), None)):
        traj = Simulator(p, make_controller("lqr"), ConstantAttack(value)).run(np.random.default_rng(1))
        r = residuals(traj, p)
        if expect == 0.0:
            assert np.all(r == 0.0)
        else:
            tc = p.timing.control_interval
            np.testing.assert_allclose(r[..., 2], -tc * value[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(r[..., 3], -tc * value[1], rtol=0, atol=1e-12)


def test_statistics_match_their_definitions():
    rng = np.random.default_rng(0)
    e = rng.chisquare(4, size=(30, 3))
    w = 6
    g = statistic(e, DetectorSpec(kind="chi2", window=w), 4)
    direct = np.array([e[max(0, k - w + 1):k + 1].sum(axis=0) for k in range(30)])
    np.testing.assert_allclose(g, direct, rtol=1e-12)
    drift, h = 0.7, 6.0
    for threshold in (math.inf, h):            # Page's CUSUM, without and with its restarts
        g = statistic(e, DetectorSpec(kind="cusum", cusum_drift=drift), 4, threshold)
        s, direct = np.zeros(3), []
        for k in range(30):
            s = np.maximum(0.0, s + e[k] - 4 - drift)
            direct.append(s.copy())
            s[s > threshold] = 0.0
        # (the code subtracts d + delta at once: rounding of a few ulp of the sum)
        np.testing.assert_allclose(g, np.array(direct), rtol=1e-12, atol=1e-12)
    assert (g > h).sum() >= 2 and np.any(g[1:][(g[:-1] > h)] < h)   # alarms occurred and restarted the sum
    e[10, 1] = np.nan                          # a diverging sample: only windows that hold it
    g = statistic(e, DetectorSpec(kind="chi2", window=w), 4)
    assert np.isnan(g[10:16, 1]).all() and np.isfinite(g[:10, 1]).all() and np.isfinite(g[16:, 1]).all()


def test_the_analytic_normalisation_gives_unit_mean_per_channel():
    """E[e] = d to leading order in t_c (Sigma = sigma_p^2 + 2 sigma_m^2 per channel); over
    80 robot-steps x 10 runs the mean of e / d lies within 10 % of 1 (sd of the mean about 2.5 %
    with the MA(1) correlation, plus the O(t_c) terms)."""
    p = problem(noise=NOISE)
    es = []
    for seed in range(10):
        traj = simulate(p, make_controller("lqr"), np.random.default_rng(seed))
        e, d = normalised(residuals(traj, p), residual_variance(p))
        es.append(e)
    assert d == 4 and abs(np.mean(es) / d - 1) < 0.1


# ---------------------------------------------------------------------------- calibration and detection
def unit_alarm_rates(p: Problem, threshold: float, rngs) -> np.ndarray:
    """The alarm rate of every (run, robot) of attack-free runs [runs x M]."""
    from workbench.attacks import NoAttack

    controller = make_controller("lqr")
    rates = []
    for rng in rngs:
        traj = Simulator(p, controller, NoAttack())._simulate(rng)
        rates.append(detect(traj, p, threshold).alarm.mean(axis=0))
    return np.concatenate(rates)


@pytest.mark.parametrize("kind", ["chi2", "cusum"])
def test_calibrated_detector_meets_its_false_alarm_rate_on_fresh_seeds(kind):
    """Calibrated on 20 attack-free runs of 16 robots (12800 robot-steps; robots are batched, so
    a wide team is as cheap as two), checked on 20 runs of fresh seeds.

    The CI: alarms cluster (a window or the CUSUM's memory holds an excursion for several
    steps), so the plain binomial standard error of a rate is too small.  Each (run, robot) is
    an independent unit (its own noise); the standard deviation of the unit rates, from the
    calibration's units (the calibration re-run here from its documented seeds, which also
    checks them) and the fresh ones together, gives the standard error of the difference of the
    two means, sd sqrt(1/U_cal + 1/U_fresh): the binomial CI with the clustering's design effect.
    99.9 % (z = 3.29); the CI is narrower than alpha, so it excludes a detector that never
    alarms and one that alarms twice as often."""
    alpha, runs = 0.01, 20
    p = Problem(robots=16, timing=Timing(duration=2.0), noise=NOISE,
                detector=DetectorSpec(kind=kind, false_alarm=alpha, calibration_runs=runs))
    cal = calibrate(p, make_controller("lqr"), 2026)
    assert cal["robot_steps"] == runs * 40 * 16 and alpha - 2 / cal["robot_steps"] <= cal["achieved_rate"] <= alpha
    h = cal["threshold"]
    calibration = unit_alarm_rates(p, h, [np.random.default_rng(c) for c in np.random.SeedSequence(2026).spawn(runs)])
    assert calibration.mean() == pytest.approx(cal["achieved_rate"], rel=1e-12)
    fresh = unit_alarm_rates(p, h, [np.random.default_rng(1000 + j) for j in range(runs)])
    sd = np.concatenate([calibration - calibration.mean(), fresh - fresh.mean()]).std(ddof=2)
    se = sd * math.sqrt(1 / calibration.size + 1 / fresh.size)
    assert fresh.mean() > 0 and abs(fresh.mean() - cal["achieved_rate"]) <= 3.29 * se, (fresh.mean(), se)
    assert 3.29 * se < alpha


@pytest.mark.parametrize("kind, robot", [("chi2", "unicycle"), ("cusum", "unicycle"), ("chi2", "kinematic-unicycle")])
def test_model_calibration_meets_its_false_alarm_rate_on_attack_free_runs(kind, robot):
    """The threshold of ``calibration = "model"`` (the noise model's residual law, no run) on 20
    attack-free runs of 16 robots: their alarm rate is alpha within the CI of the test above
    (units (run, robot), 99.9 %); the model's own sampling error (10^6 robot-steps, a relative
    few %) is far inside it."""
    alpha, runs = 0.01, 20
    p = Problem(robots=16, robot_kind=robot, timing=Timing(duration=2.0), noise=NOISE,
                detector=DetectorSpec(kind=kind, false_alarm=alpha, calibration="model"))
    cal = calibrate(p, None, 0)
    assert cal["source"] == "model" and cal["robot_steps"] >= 10**6
    assert alpha - 2 / cal["robot_steps"] <= cal["achieved_rate"] <= alpha
    fresh = unit_alarm_rates(p, cal["threshold"], [np.random.default_rng(3000 + j) for j in range(runs)])
    se = fresh.std(ddof=1) / math.sqrt(fresh.size)
    assert abs(fresh.mean() - alpha) <= 3.29 * se, (fresh.mean(), se)
    assert 3.29 * se < alpha


def test_model_calibration_is_one_threshold_per_problem():
    """The model's threshold depends on the problem alone: not on the controller, the seed, the
    attack, or on how many times it is asked (it is cached, and a copy is returned)."""
    det = DetectorSpec(kind="chi2", calibration="model")
    p = problem(noise=NOISE, detector=det)
    a = calibrate(p, make_controller("lqr"), 1)
    b = calibrate(p.replace(attack=AttackSpec(model="linear", probability=0.5)), None, 2)
    assert a == b
    a["threshold"] = -1.0
    assert calibrate(p, None, 3)["threshold"] == b["threshold"]
    # a run calibrates on the model: its record is the model's, whatever its seed
    traj = simulate(p, make_controller("lqr"), np.random.default_rng(5))
    assert traj.detection.calibration == b
    # the model's residual is linear in the noise and normalised by its levels: scaling every
    # level by 10 leaves h unchanged (up to rounding)
    louder = problem(noise=NoiseSpec(process=10 * SIGMA_P, measurement=10 * SIGMA_M), detector=det)
    assert calibrate(louder, None, 0)["threshold"] == pytest.approx(b["threshold"], rel=1e-9)
    with pytest.raises(ConfigError, match="detector.calibration"):
        DetectorSpec(kind="chi2", calibration="bootstrap")


def test_the_model_law_is_the_residual_of_attack_free_runs():
    """Per pose channel, the residual variance of attack-free runs is the model's,
    sigma_p^2 + sigma_m^2 (1 + sum_j A_ij^2) (about the normalisation sigma_p^2 + 2 sigma_m^2);
    30 runs of 16 robots, 4 standard errors."""
    from workbench.attacks import NoAttack
    from workbench.detectors import model_jacobians

    p = Problem(robots=16, timing=Timing(duration=2.0), noise=NOISE)
    sim = Simulator(p, make_controller("lqr"), NoAttack())
    r = np.stack([residuals(sim._simulate(np.random.default_rng(50 + j)), p) for j in range(30)])  # [R, n, M, NQ]
    A = model_jacobians(p)                                                                        # [n, M, NQ, NQ]
    model = SIGMA_P**2 + SIGMA_M**2 * (1 + np.mean(np.sum(A**2, axis=-1), axis=(0, 1)))          # [NQ]
    unit = np.mean(r**2, axis=1)                                                                  # [R, M, NQ]
    se = unit.reshape(-1, 4).std(axis=0, ddof=1) / math.sqrt(unit.shape[0] * unit.shape[1])
    assert np.all(np.abs(unit.mean(axis=(0, 1)) - model) <= 4 * se), (unit.mean(axis=(0, 1)) / model, se / model)
    assert np.all(4 * se < 0.05 * model)


@pytest.mark.parametrize("kind, robot", [("chi2", "unicycle"), ("cusum", "unicycle"),
                                         ("chi2", "kinematic-unicycle")])
def test_a_large_constant_attack_is_detected_at_once(kind, robot):
    """u_a = (1, 1) shifts theta (and v, or the position along the heading for the kinematic
    unicycle) by t_c = 0.05 per step, 20 residual standard deviations: the first attacked step
    alarms, its alarm raised one control step later."""
    p = problem(robot_kind=robot, attack=AttackSpec(probability=1.0), noise=NOISE, detector=DetectorSpec(kind=kind))
    traj = Simulator(p, make_controller("lqr"), ConstantAttack((1.0, 1.0))).run(np.random.default_rng(4))
    m = evaluate(traj)
    assert traj.detection.calibration["source"] == "calibrated"
    assert m.time_to_detect == pytest.approx(p.timing.control_interval, rel=1e-9)
    assert m.undetected_robots == 0 and m.detection_rate == 1.0 and math.isnan(m.false_alarm_rate)


def test_a_given_threshold_skips_the_calibration():
    p = problem(noise=NOISE, detector=DetectorSpec(kind="chi2", threshold=1e9))
    rng = np.random.default_rng(2)
    traj = simulate(p, make_controller("lqr"), rng)
    assert traj.detection.calibration == {"source": "given", "kind": "chi2", "threshold": 1e9}
    assert not traj.detection.alarm.any()
    # draws: initial, activation, attack, controller, noise -- no calibration seed
    check = np.random.default_rng(2)
    p.initial_state(check)
    draw_activation(check, p.beta, p.timing.n_control)
    [check.integers(2**63) for _ in range(3)]
    assert rng.integers(2**63) == check.integers(2**63)


def test_detection_metrics_on_a_hand_made_record():
    """Robot 0 attacked at steps 2-5 and alarmed at 4 (delay: t_5 - t_2 = 0.3 s); robot 1
    attacked at step 6, never alarmed at or after it (the rest of the run: t_10 - t_6 = 0.4 s);
    robot 2 never attacked, one alarm in 10 steps."""
    n, m = 10, 3
    t = np.arange(n + 1) * 0.1
    beta = np.zeros((n, m))
    beta[2:6, 0] = 1
    beta[6, 1] = beta[8, 1] = 1
    u_a = np.ones((n, m, 2))
    u_a[8, 1] = 0                              # active but zero: not an attacked step
    alarm = np.zeros((n, m), bool)
    alarm[4, 0] = alarm[1, 0] = True           # the step-1 alarm is before the attack: a false alarm
    alarm[3, 2] = True
    traj = Trajectory(t, np.zeros((n + 1, m, 4)), np.zeros((n + 1, m, 4)), np.zeros((n + 1, m, 8)),
                      np.zeros((n + 1, 4)), np.zeros((n, m, 2)), u_a, beta, np.zeros((n, m)), np.zeros(n))
    assert attacked_steps(traj).sum() == 5
    d = detection_metrics(traj, alarm)
    assert d["detection_rate"] == pytest.approx(1 / 5)
    assert d["false_alarm_rate"] == pytest.approx(2 / 25)
    assert d["time_to_detect"] == pytest.approx(np.median([0.3, 0.4]))
    assert d["undetected_robots"] == 1
    assert math.isnan(detection_metrics(traj)["detection_rate"])     # no detector on the record
    traj.detection = Detection("chi2", np.zeros((n, m)), 1.0, alarm)
    m_ = evaluate(traj)
    assert (m_.detection_rate, m_.undetected_robots) == (d["detection_rate"], 1)
    text = dumps(evaluate(simulate(problem(), make_controller("lqr"), np.random.default_rng(0))).to_dict())
    assert "NaN" not in text and json.loads(text)["detection_rate"] is None      # strict JSON: null


# ---------------------------------------------------------------------------- the CLI
def test_run_writes_the_detection_metrics_and_the_calibration(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('robots = 2\n[timing]\nduration = 2.0\n[attack]\nmodel = "linear"\nprobability = 0.5\n'
                   '[noise]\nprocess = 0.002\nmeasurement = [0.001, 0.001, 0.001, 0.001]\n'
                   '[detector]\nkind = "cusum"\n')
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--controller", "lqr", "--out", str(out), "--quiet"]) == 0
    row = pd.read_csv(out / "metrics.csv").loc[0]
    for k in ("detection_rate", "false_alarm_rate", "time_to_detect", "undetected_robots"):
        assert np.isfinite(row[k]), k
    text = (out / "manifest.json").read_text()
    manifest = json.loads(text)
    assert manifest["detector"]["source"] == "calibrated" and manifest["detector"]["runs"] == 5
    assert manifest["config"]["noise"]["process"] == 0.002 and manifest["config"]["detector"]["kind"] == "cusum"
    assert "NaN" not in text
    plain = tmp_path / "plain"
    assert main(["run", "--controller", "lqr", "--robots", "2", "--duration", "1", "--out", str(plain),
                 "--quiet", "--no-plot"]) == 0
    row = pd.read_csv(plain / "metrics.csv").loc[0]
    assert all(np.isnan(row[k]) for k in ("detection_rate", "time_to_detect", "undetected_robots"))
    assert json.loads((plain / "manifest.json").read_text())["detector"] is None


BAD = [
    ("[noise]\nprocess = -0.1\n", "noise.process"),
    ("[noise]\nprocess = [0.1, nan, 0.1, 0.1]\n", "noise.process"),
    ("[noise]\nmeasurement = inf\n", "noise.measurement"),
    ("[noise]\nmeasurement = [0.1, 0.1, 0.1]\n", "noise.measurement"),
    ('[robot]\nkind = "kinematic-unicycle"\n[noise]\nprocess = [0.1, 0.1, 0.1, 0.1]\n', "noise.process"),
    ('[detector]\nkind = "chi2"\n', "detector.kind"),
    ('[noise]\nprocess = [0.0, 0.0, 0.0, 0.0]\n[detector]\nkind = "cusum"\n', "detector.kind"),
    ('[noise]\nprocess = 0.01\n[detector]\nkind = "chi2"\nfalse_alarm = 0.0\n', "detector.false_alarm"),
    ('[noise]\nprocess = 0.01\n[detector]\nkind = "chi2"\nfalse_alarm = 1.0\n', "detector.false_alarm"),
    ('[noise]\nprocess = 0.01\n[detector]\nkind = "chi2"\nwindow = 0\n', "detector.window"),
    ('[noise]\nprocess = 0.01\n[detector]\nkind = "chi2"\nwindow = 21\n', "detector.window"),
    ('[noise]\nprocess = 0.01\n[detector]\nkind = "chi2x"\n', "detector.kind"),
]


@pytest.mark.parametrize("text, field", BAD, ids=[f"{f}-{i}" for i, (_, f) in enumerate(BAD)])
def test_bad_noise_and_detector_input_is_one_line_and_exit_2(tmp_path, capsys, text, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("robots = 2\n[timing]\nduration = 1.0\n" + text)
    out = tmp_path / "out"
    code = main(["run", "--config", str(cfg), "--controller", "lqr", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and not out.exists()
    assert len(err.splitlines()) == 1 and field in err and "Traceback" not in err, err


def test_bad_settings_raise_in_the_python_api():
    with pytest.raises(ConfigError, match="noise.process"):
        NoiseSpec(process=(-1.0, 0, 0, 0))
    with pytest.raises(ConfigError, match="detector.false_alarm"):
        DetectorSpec(false_alarm=1.5)
    with pytest.raises(ConfigError, match="detector.window"):
        problem(duration=1.0, noise=NOISE, detector=DetectorSpec(kind="chi2", window=21))
    with pytest.raises(ConfigError, match="noise.process"):
        problem(robot_kind="kinematic-unicycle", noise=NoiseSpec(process=(0.1,) * 4))
    with pytest.raises(ConfigError, match="detector.false_alarm"):   # too rare for 1 x 20 x 2 robot-steps
        problem(duration=1.0, noise=NOISE, detector=DetectorSpec(kind="chi2", false_alarm=1e-3, calibration_runs=1))
    problem(robot_kind="kinematic-unicycle", noise=NoiseSpec(process=(0.1,) * 3))


# ---------------------------------------------------------------------------- issue 25 item 5
def test_simulate_and_evaluate_name_the_bad_argument():
    p = problem()
    rng = np.random.default_rng(0)
    with pytest.raises(TypeError, match=r"^controller: .*make_controller\('lqr'\)"):
        simulate(p, "lqr", rng)
    with pytest.raises(TypeError, match=r"^rng: must be a numpy.random.Generator"):
        simulate(p, make_controller("lqr"), 42)
    with pytest.raises(TypeError, match=r"^problem: must be a workbench.Problem"):
        simulate({"robots": 2}, make_controller("lqr"), rng)
    with pytest.raises(TypeError, match=r"^traj: must be a workbench.Trajectory"):
        evaluate("x")
    with pytest.raises(TypeError, match=r"^settings: "):
        evaluate(simulate(p, make_controller("lqr"), rng), {"iae_start": 0})


def test_score_is_the_metrics_of_the_run_at_the_same_threshold():
    """The hook for trainers: scoring a rollout gives what evaluate reports for the run."""
    from workbench.detectors import score

    p = problem(attack=AttackSpec(model="linear", probability=0.5), noise=NOISE,
                detector=DetectorSpec(kind="chi2", threshold=300.0))
    traj = simulate(p, make_controller("lqr"), np.random.default_rng(9))
    m = evaluate(traj)
    off = p.replace(detector=DetectorSpec())
    plain = simulate(off, make_controller("lqr"), np.random.default_rng(9))   # the same run, no detector
    np.testing.assert_array_equal(plain.q_meas, traj.q_meas)
    d = score(plain, p, 300.0)
    assert d == {k: getattr(m, k) for k in d} and 0 < d["detection_rate"] < 1
