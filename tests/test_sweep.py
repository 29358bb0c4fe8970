"""Sweep engine: ranges, common random numbers, durability, executors, failing cells, tables."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from solvers import registry
from studies import sweep as S
from studies import tables
from workbench import config as wb_config
from workbench.controller import Controller
from workbench.errors import ConfigError
from workbench.policy import PolicyData

SHORT = {"timing": {"duration": 1.5}}


# ---------------------------------------------------------------------------- helpers
class FailingController(Controller):
    """Raises at its third control call (a deliberately failing back-end)."""

    name = "failing"

    def __init__(self):
        super().__init__()

    def reset(self, problem, rng):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("deliberate failure")
        return np.zeros((obs.x.shape[0], 2))


def handmade_policy(robots: int = 2, n: int = 8, seed: int = 3, controller: str = "dslc") -> PolicyData:
    """A tiny PolicyData with linear attacker features u_a = W_a' x_N (no training)."""
    rng = np.random.default_rng(seed)
    fc = n * (n + 1) // 2
    return PolicyData(controller, "formation", np.full(robots, 0.5), n, "quadratic", "tanh", "linear",
                      np.zeros((robots, fc)), np.zeros((robots, n, 2)), rng.normal(0, 0.5, (robots, n, 2)), {})


class FakeTrainer(Controller):
    """Stands in for DSLC as a trainer: zero defence, policy_data() from a handmade policy."""

    name = "fake-trainer"

    def __init__(self):
        super().__init__()

    def reset(self, problem, rng):
        self.problem = problem

    def act(self, obs):
        return np.zeros((obs.x.shape[0], 2))

    def policy_data(self, **meta):
        return handmade_policy(self.problem.robots, self.problem.neighbourhood_dim, seed=11, controller="dslc")

    # the rest of workbench.controller.Learner, which a trainer must implement
    initial_policy_data = policy_data

    def set_policy(self, data):
        pass

    def weights(self):
        data = self.policy_data()
        return {"critic": data.Wc, "actor": data.Ws, "attacker": data.Wa}

    def weights_finite(self):
        return True

    def drift(self):
        return {}


@pytest.fixture(autouse=True, scope="module")
def _register():
    registry.register("failing", __name__, "FailingController")
    registry.register("fake-trainer", __name__, "FakeTrainer")
    registry.register("lqr-central", "solvers.lqr", "LQRController", mode="central")
    yield


def deterministic_runs(folder) -> pd.DataFrame:
    """runs.csv without the measured compute-time columns."""
    return pd.read_csv(folder / "runs.csv", keep_default_na=False).drop(columns=list(S.TIMING_COLUMNS))


def spec(**kw) -> S.SweepSpec:
    base = dict(controllers=("lqr", "lqr-central"), robots=(2, 3), betas=(0.3, 0.8), seeds=2, attacks=("linear",),
                config=SHORT)
    base.update(kw)
    return S.SweepSpec(**base)


def trajectory(folder, cell_key):
    return pd.read_csv(folder / "trajectories" / f"{cell_key}.csv")


# ---------------------------------------------------------------------------- ranges
def test_parse_values_ranges_and_lists():
    values = S.parse_values("0:1:0.1", "--beta")
    assert values == tuple(k / 10 for k in range(11))
    assert S.parse_values("0.2,0.5", "--beta") == (0.2, 0.5)
    assert S.parse_values("2:6:2", "--robots", integer=True) == (2, 4, 6)
    assert S.parse_values("0.5:0.5:0.1", "--beta") == (0.5,)
    for bad in ("0:1:0", "1:0:0.1", "0:1:-0.1", "a,b", "0:1", "", "nan"):
        with pytest.raises(ConfigError, match="--beta"):
            S.parse_values(bad, "--beta")


def test_cli_bad_range_exits_2(tmp_path, capsys):
    from studies.cli import main

    assert main(["sweep", "--beta", "0:1:0", "--out", str(tmp_path / "x")]) == 2
    assert "--beta" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("value", ["cmaes", "", "CMA", "actor_critic"])
def test_sweep_response_method_flag_is_checked_once_one_line_exit_2(tmp_path, capsys, value):
    """An unknown --response-method is refused by SweepSpec in one line naming the flag and the
    allowed values, exit 2, nothing written."""
    from studies.cli import main

    out = tmp_path / "x"
    assert main(["sweep", "--attack", "best-response", "--response-method", value, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --response-method:")
    assert all(m in err[0] for m in ("actor-critic", "cma", "de"))
    assert not out.exists()
    with pytest.raises(ConfigError) as exc:
        S.SweepSpec(controllers=("lqr",), attacks=("best-response",), response_method=value)
    assert exc.value.field == "--response-method"


def test_sweep_response_method_flag_chooses_the_method(tmp_path, capsys):
    """--response-method is listed in --help with its values and sets the sweep's method: with
    actor-critic the best response is the trainer's result (its record has no search), with de
    a differential-evolution search; not given, the default, cma."""
    from studies.cli import main
    from studies.sweep.command import spec_from_flags

    assert main(["sweep", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--response-method" in text and "cma, de (default cma)" in " ".join(text.split())
    assert spec_from_flags(controllers="lqr", attack="best-response").response_method == S.SweepSpec.response_method
    assert spec_from_flags(controllers="lqr", attack="best-response", response_method="de").response_method == "de"
    out = tmp_path / "ac"
    assert main(["sweep", "--attack", "best-response", "--response-method", "actor-critic", "--response-episodes", "1",
                 "--beta", "1", "--duration", "1", "--train-duration", "1", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    record = S.response_record(out, "best-response_lqr_M2_b1")
    assert record is not None and "budget" not in record and record["prediction"]["used"] == "feedback"
    assert json.loads((out / "sweep.json").read_text())["spec"]["response_method"] == "actor-critic"


# ---------------------------------------------------------------------------- common random numbers
def test_seeds_depend_on_cell_values_not_grid_position(tmp_path):
    a = S.run_sweep(spec(betas=(0.8,), robots=(3,), seeds=1), tmp_path / "a", workers=1, progress=False)
    b = S.run_sweep(spec(betas=(0.3, 0.8), robots=(3,), seeds=1), tmp_path / "b", workers=1, progress=False)
    ra = deterministic_runs(a.out)
    rb = deterministic_runs(b.out)
    rb = rb[(rb.robots == 3) & (rb.beta == 0.8)].reset_index(drop=True)
    pd.testing.assert_frame_equal(ra, rb)
    s1 = S.group_seed(0, "linear", 3, 0.8, 0)
    assert s1.spawn_key == S.group_seed(0, "linear", 3, 0.8, 0).spawn_key
    assert s1.spawn_key != S.group_seed(0, "linear", 3, 0.8, 1).spawn_key


def test_same_initial_state_activation_and_attack_across_controllers(tmp_path):
    res = S.run_sweep(spec(attacks=("signal",), robots=(3,), betas=(0.5,), seeds=2, trajectories=True),
                      tmp_path / "s", workers=1, progress=False)
    cells = S.plan(res_spec := spec(attacks=("signal",), robots=(3,), betas=(0.5,), seeds=2))
    by_seed = {}
    for c in cells:
        by_seed.setdefault(c.seed, []).append(trajectory(res.out, c.key))
    for seed, (a, b) in by_seed.items():
        first_a, first_b = a[a.t == 0], b[b.t == 0]
        np.testing.assert_array_equal(first_a[["px", "py", "theta", "v"]].values, first_b[["px", "py", "theta", "v"]].values)
        np.testing.assert_array_equal(a["beta_t"].values, b["beta_t"].values)
        # the signal attack does not depend on the state: the sequences must be equal
        np.testing.assert_array_equal(a[["ua1", "ua2"]].values, b[["ua1", "ua2"]].values)
        assert 0 < np.nanmean(a["beta_t"]) < 1
    # different seeds draw different activations
    assert not np.array_equal(by_seed[0][0]["beta_t"].values, by_seed[1][0]["beta_t"].values)
    assert res_spec.seeds == 2


def test_learned_attack_replays_one_frozen_policy_for_every_controller(tmp_path):
    """A handmade PolicyData stands in for a DSLC training run."""
    from workbench.attacks import LearnedAttack

    policy = handmade_policy()
    path = tmp_path / "attacker.npz"
    policy.save(path)
    sp = spec(attacks=("learned",), robots=(2,), betas=(1.0,), seeds=1, attack_policy=str(path), trajectories=True)
    res = S.run_sweep(sp, tmp_path / "l", workers=1, progress=False)
    assert set(r["status"] for r in res.rows) == {"ok"}
    cfg = wb_config.from_dict(S.cell_config(sp, S.plan(sp)[0], str(path)))
    problem = cfg.problem
    box = problem.limits.attack_box
    recorded = []
    for c in S.plan(sp):
        traj = trajectory(res.out, c.key)
        traj = traj[traj.t < traj.t.max()]                    # the last sample has no input
        x = traj[["x1", "x2", "x3", "x4"]].values.reshape(-1, 2, 4)
        att = LearnedAttack(policy)
        att.reset(problem, np.random.default_rng(0))
        replay = np.array([np.clip(att(0.0, xk, problem.coupling(0.0).gather(xk)), -box, box) for xk in x])
        ua = traj[["ua1", "ua2"]].values.reshape(-1, 2, 2)
        np.testing.assert_allclose(ua, replay, rtol=1e-7, atol=1e-9)
        recorded.append(ua)
    assert np.abs(recorded[0]).max() > 0


def test_trainer_is_run_once_per_robots_and_beta(tmp_path):
    sp = spec(attacks=("learned",), robots=(2,), betas=(0.4, 0.9), seeds=2, trainer="fake-trainer")
    res = S.run_sweep(sp, tmp_path / "t", workers=1, progress=False)
    assert set(r["status"] for r in res.rows) == {"ok"}
    pols = sorted(p.name for p in (res.out / "policies").glob("*.npz"))
    assert pols == ["fake-trainer_M2_b0.4_none.initial.npz", "fake-trainer_M2_b0.4_none.npz",
                    "fake-trainer_M2_b0.9_none.initial.npz", "fake-trainer_M2_b0.9_none.npz"]
    manifest = json.loads((res.out / "manifest.json").read_text())
    assert set(manifest["policies"]) == {"fake-trainer_M2_b0.4_none", "fake-trainer_M2_b0.9_none"}


def test_a_trainer_that_is_not_a_learner_is_refused_before_any_output(tmp_path):
    """The trainer is checked against workbench.controller.Learner (not by probing attributes):
    LQR cannot provide a learned attacker, and nothing is written."""
    from workbench.controller import LEARNER_METHODS, is_learner

    assert is_learner(FakeTrainer) and is_learner(registry.controller_class("dslc"))
    assert not is_learner(registry.controller_class("lqr"))
    assert set(LEARNER_METHODS) == {"policy_data", "initial_policy_data", "set_policy", "weights", "weights_finite",
                                    "drift"}
    sp = spec(attacks=("learned",), robots=(2,), betas=(0.4,), seeds=1, trainer="lqr")
    with pytest.raises(ConfigError, match="--attack.*not a learner"):
        S.run_sweep(sp, tmp_path / "t", workers=1, progress=False)
    assert not (tmp_path / "t").exists()


def test_trained_option_and_training_knobs_are_resolved(tmp_path):
    sp = spec(attacks=("learned",), robots=(3,), betas=(0.6,), seeds=1, trainer="fake-trainer", train_robots=2,
              train_beta=0.4)
    cells = S.plan(sp)
    assert {c.train_key for c in cells} == {"fake-trainer_M2_b0.4_none"}
    cfg = wb_config.from_dict(S.train_config(sp, 3, 0.6))
    assert cfg.problem.robots == 2 and cfg.problem.attack.probability == 0.4 and cfg.problem.attack.model == "none"
    assert S.resolve({"policy": S.TRAINED, "learn": False}, "/p.npz") == {"policy": "/p.npz", "learn": False}


# ---------------------------------------------------------------------------- durability
def test_resume_after_interruption_gives_the_same_csv(tmp_path):
    sp = spec()
    full = S.run_sweep(sp, tmp_path / "full", workers=1, progress=False)
    with pytest.raises(KeyboardInterrupt):
        S.run_sweep(sp, tmp_path / "cut", workers=1, progress=False, _interrupt_after=5)
    assert len(list((tmp_path / "cut" / "cells").glob("*.json"))) == 5
    assert not (tmp_path / "cut" / "runs.csv").exists()
    with pytest.raises(ConfigError, match="--out"):
        S.run_sweep(sp, tmp_path / "cut", workers=1, progress=False)       # needs --resume
    resumed = S.run_sweep(sp, tmp_path / "cut", workers=1, progress=False, resume=True)
    assert resumed.ran == len(S.plan(sp)) - 5
    pd.testing.assert_frame_equal(deterministic_runs(full.out), deterministic_runs(resumed.out))
    # a torn cell file and a deleted one are both rerun; nothing lost, nothing duplicated
    cells = sorted((tmp_path / "cut" / "cells").glob("*.json"))
    cells[0].write_text('{"index": 0, "contr')
    cells[1].unlink()
    again = S.run_sweep(sp, tmp_path / "cut", workers=1, progress=False, resume=True)
    assert again.ran == 2
    frame = deterministic_runs(again.out)
    pd.testing.assert_frame_equal(deterministic_runs(full.out), frame)
    assert not frame.duplicated(["controller", "robots", "beta", "seed", "attack"]).any()


def test_resume_into_a_different_sweep_is_refused(tmp_path):
    S.run_sweep(spec(seeds=1), tmp_path / "o", workers=1, progress=False)
    with pytest.raises(ConfigError, match="--out.*different sweep"):
        S.run_sweep(spec(seeds=2), tmp_path / "o", workers=1, progress=False, resume=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match="--out.*not empty"):
        S.run_sweep(spec(seeds=1), tmp_path / "other", workers=1, progress=False)


def test_force_starts_over_in_a_folder_of_another_sweep_and_says_so(tmp_path, capsys):
    """--force discards the earlier sweep's store (its cells would otherwise be mixed with the
    new ones), keeps other files, says what it discarded; the result equals a fresh sweep."""
    folder = tmp_path / "o"
    S.run_sweep(spec(seeds=1, robots=(3,)), folder, workers=1, progress=False)
    (folder / "notes.txt").write_text("mine")
    (folder / "figures").mkdir()
    (folder / "figures" / "old.png").write_bytes(b"x")
    old_cells = {p.name for p in (folder / "cells").glob("*.json")}
    with pytest.raises(ConfigError, match="--force.*--resume"):
        S.run_sweep(spec(seeds=1, robots=(2,)), folder, workers=1, progress=False, force=True, resume=True)
    assert {p.name for p in (folder / "cells").glob("*.json")} == old_cells          # nothing touched
    forced = S.run_sweep(spec(seeds=1, robots=(2,)), folder, workers=1, progress=True, quiet=True, force=True)
    err = capsys.readouterr().err
    assert "--force: discarding the earlier sweep" in err and "cells" in err and "runs.csv" in err
    fresh = S.run_sweep(spec(seeds=1, robots=(2,)), tmp_path / "fresh", workers=1, progress=False)
    pd.testing.assert_frame_equal(deterministic_runs(forced.out), deterministic_runs(fresh.out))
    assert not old_cells & {p.name for p in (folder / "cells").glob("*.json")}
    # a file the sweep did not write is kept, in its sub-folders too
    assert (folder / "notes.txt").read_text() == "mine" and (folder / "figures" / "old.png").read_bytes() == b"x"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert "cells" in manifest["discarded"] and "sweep.json" in manifest["discarded"]
    # the same sweep again with --force: started over, every cell run again
    assert S.run_sweep(spec(seeds=1, robots=(2,)), folder, workers=1, progress=False, force=True).ran == len(forced.rows)


def test_force_never_takes_another_commands_folder(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"command": "run"}))
    with pytest.raises(ConfigError, match="--out.*workbench run"):
        S.run_sweep(spec(seeds=1, robots=(2,)), folder, workers=1, progress=False, force=True)
    assert sorted(p.name for p in folder.iterdir()) == ["manifest.json"]


def test_failing_cell_is_recorded_and_the_sweep_goes_on(tmp_path):
    sp = spec(controllers=("lqr", "failing"), robots=(2,), betas=(0.5,), seeds=2)
    res = S.run_sweep(sp, tmp_path / "f", workers=1, progress=False)
    frame = pd.read_csv(res.out / "runs.csv", keep_default_na=False)
    assert list(frame.controller) == ["lqr", "failing", "lqr", "failing"]
    assert list(frame.status) == ["ok", "error", "ok", "error"]
    assert all("deliberate failure" in m for m in frame.message[frame.status == "error"])
    rec = json.loads(next((res.out / "cells").glob("*failing.json")).read_text())
    assert "RuntimeError" in rec["traceback"]
    perf = pd.read_csv(res.out / "table_performance.csv")
    assert perf.set_index("controller").loc["failing", "n_M2"] == 0
    assert res.counts == {"ok": 2, "diverged": 0, "error": 2}


# ---------------------------------------------------------------------------- executors
def test_one_worker_two_workers_and_dask_give_identical_csv(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    sp = spec(robots=(2,), seeds=2)
    one = S.run_sweep(sp, tmp_path / "w1", workers=1, progress=False)
    two = S.run_sweep(sp, tmp_path / "w2", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = S.run_sweep(sp, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    ref = deterministic_runs(one.out)
    pd.testing.assert_frame_equal(ref, deterministic_runs(two.out))
    pd.testing.assert_frame_equal(ref, deterministic_runs(dask.out))
    timing = [S.RUN_COLUMNS.index(c) for c in S.TIMING_COLUMNS]
    strip = lambda p: "\n".join(",".join(v for i, v in enumerate(line.split(",")) if i not in timing)
                                 for line in p.read_text().splitlines())
    assert strip(one.out / "runs.csv") == strip(two.out / "runs.csv") == strip(dask.out / "runs.csv")
    manifest = json.loads((two.out / "manifest.json").read_text())
    assert manifest["executor"]["worker_env"]["OMP_NUM_THREADS"] == "1"
    assert manifest["non_deterministic_columns"] == list(S.TIMING_COLUMNS)


# ---------------------------------------------------------------------------- outputs and tables
def test_outputs_and_table_layouts(tmp_path):
    sp = spec(controllers=("lqr", "lqr-central"), robots=(2, 3), betas=(0.3, 0.8), seeds=2, max_robots={"lqr-central": 2})
    res = S.run_sweep(sp, tmp_path / "o", workers=1, progress=False)
    runs = pd.read_csv(res.out / "runs.csv")
    assert tuple(runs.columns) == S.RUN_COLUMNS
    assert len(runs) == 2 * 2 * 2 + 1 * 2 * 2        # lqr-central skipped at M = 3
    perf = pd.read_csv(res.out / "table_performance.csv")
    assert list(perf[["beta", "controller"]].itertuples(index=False, name=None)) == [
        (0.3, "lqr"), (0.3, "lqr-central"), (0.8, "lqr"), (0.8, "lqr-central")]
    for m in (2, 3):
        for metric in ("IAE", "ITAE", "Jc"):
            assert f"{metric}_mean_M{m}" in perf and f"{metric}_ci95_M{m}" in perf
    sel = runs[(runs.controller == "lqr") & (runs.robots == 2) & (runs.beta == 0.3)]
    mean, half, n = tables.mean_ci(sel.IAE)
    row = perf[(perf.controller == "lqr") & (perf.beta == 0.3)].iloc[0]
    assert row["IAE_mean_M2"] == pytest.approx(mean, rel=1e-7) and row["IAE_ci95_M2"] == pytest.approx(half, rel=1e-6)
    assert math.isnan(perf[perf.controller == "lqr-central"].iloc[0]["IAE_mean_M3"])
    ct = pd.read_csv(res.out / "compute_time.csv")
    assert list(ct.columns) == ["attack", "robots", "beta", "lqr", "lqr-central"]
    assert list(ct[["robots", "beta"]].itertuples(index=False, name=None)) == [(2, 0.3), (2, 0.8), (3, 0.3), (3, 0.8)]
    assert ct["lqr-central"].isna().tolist() == [False, False, True, True]
    manifest = json.loads((res.out / "manifest.json").read_text())
    for key in ("spec", "seeds", "versions", "git_commit", "started", "finished"):
        assert key in manifest


def test_mean_ci_known_values():
    mean, half, n = tables.mean_ci([1.0, 2.0, 3.0])
    # Student t with 2 degrees of freedom has the closed-form quantile
    # t_p = (2p - 1) sqrt(2 / (4 p (1 - p))); here p = 0.975 and s = 1.
    p = 0.975
    t = (2 * p - 1) * math.sqrt(2 / (4 * p * (1 - p)))
    assert (mean, n) == (2.0, 3) and half == pytest.approx(t / math.sqrt(3), rel=1e-10)
    assert tables.mean_ci([1.0, math.inf])[0] == math.inf
    assert math.isnan(tables.mean_ci([1.0])[1])


def _rows(controller, values, status=None, **extra):
    status = status or ["ok"] * len(values)
    return [{"controller": controller, "robots": 2, "beta": "0.5", "seed": s, "attack": "linear", "IAE": v,
             "ITAE": v, "Jc": v, "status": st, "compute_ms_median": 1.0, **extra} for s, (v, st) in enumerate(zip(values, status))]


def test_tables_carry_median_diverged_and_drmpc_convergence():
    """One diverged seed makes the mean inf; the median and the diverged count stay readable; a table
    with DRMPC shows its unconverged fraction (mean over seeds), one without does not."""
    rows = _rows("dslc", [1.0, 3.0, math.inf], ["ok", "ok", "diverged"]) + \
        _rows("drmpc", [2.0, 4.0, 6.0], unconverged_fraction=0.25)
    rows[-1]["unconverged_fraction"] = 0.5
    perf = tables.performance_table(rows)
    d, m = perf.iloc[0], perf.iloc[1]
    assert d.IAE_mean_M2 == math.inf and d.IAE_median_M2 == 3.0 and d.diverged_M2 == 1 and d.n_M2 == 3
    assert m.IAE_median_M2 == 4.0 and m.unconverged_fraction_mean_M2 == pytest.approx(1 / 3)
    assert math.isnan(d.unconverged_fraction_mean_M2)
    assert "unconverged_fraction_mean_M2" not in tables.performance_table(rows[:3]).columns
    ct = tables.compute_time_table(rows)
    assert list(ct.columns) == ["attack", "robots", "beta", "dslc", "drmpc", "drmpc_unconverged_fraction"]
    assert ct.drmpc_unconverged_fraction[0] == pytest.approx(1 / 3)


def test_ablation_table_groups_by_controller_and_init():
    rows = (_rows("dslc-nominal", [1.0, 2.0], init="nominal", drift_actor=0.1, drift_critic=0.2, drift_attacker=0.3)
            + _rows("frozen-drhrl-certificate", [5.0, 7.0], init="certificate", drift_actor=0.0, drift_critic=0.0,
                    drift_attacker=""))
    rows[1]["drift_actor"] = math.nan   # a run whose weights became NaN has no drift
    tab = tables.ablation_table(rows)
    assert list(tab.controller) == ["dslc", "frozen-drhrl"] and list(tab.init) == ["nominal", "certificate"]
    assert tab.IAE_mean[0] == 1.5 and tab.IAE_median[1] == 6.0 and list(tab.n) == [2, 2]
    assert tab.drift_actor_mean[0] == 0.1 and math.isnan(tab.drift_actor_ci95[0])   # one finite drift
    assert math.isnan(tab.drift_attacker_mean[1]) and tab.drift_attacker_mean[0] == pytest.approx(0.3)


def test_sweep_command_end_to_end(tmp_path):
    from studies.cli import main

    out = tmp_path / "cli"
    argv = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0:1:0.5", "--seeds", "1", "--attack", "linear",
            "--duration", "1.5", "--out", str(out), "--workers", "1", "--quiet", "--trajectories"]
    assert main(argv) == 0
    runs = pd.read_csv(out / "runs.csv")
    assert list(runs.beta) == [0.0, 0.5, 1.0] and set(runs.status) == {"ok"}
    assert len(list((out / "trajectories").glob("*.csv"))) == 3
    before = (out / "manifest.json").read_bytes()
    assert main(argv) == 0                                  # finished: nothing run, nothing written
    assert (out / "manifest.json").read_bytes() == before
    (out / "cells" / sorted(p.name for p in (out / "cells").iterdir())[0]).unlink()
    assert main(argv) == 2                                  # unfinished cells, no --resume
    assert main(argv + ["--resume"]) == 0


# ---------------------------------------------------------------------------- numbers unchanged
#: runs.csv of this sweep at commit a7a5dc8 (before studies/sweep.py became a package), without
#: the measured compute-time columns: tests/data/sweep_fixture_runs.csv.
FIXTURE_COMMIT = "a7a5dc8eb96fd0e51aafc00da90221bfeb9ce9f9"


def fixture_spec() -> S.SweepSpec:
    return S.SweepSpec(controllers=("lqr", "dslc"), seeds=1, attacks=("linear", "learned"), attack_bounds=(0.5, 1.0),
                       groups=((2, 0.3), (2, (0.2, 0.8))),
                       config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.0},
                               "costs": {"terminal_bound": RECORDED_TERMINAL_BOUND}},
                       base_seed=3, train_overrides={"timing": {"duration": 0.5}})


#: The terminal-penalty bound when the fixture was captured (the default is 1e5 since).
RECORDED_TERMINAL_BOUND = 1e4


def _runs_rows(res) -> list[list[str]]:
    """runs.csv of ``res`` as rows, without the measured compute-time columns."""
    import csv
    import io

    rows = list(csv.reader(io.StringIO((res.out / "runs.csv").read_text())))
    drop = [rows[0].index(c) for c in S.TIMING_COLUMNS]
    return [[v for i, v in enumerate(r) if i not in drop] for r in rows]


@pytest.fixture(scope="module")
def fixture_sweep(tmp_path_factory):
    return S.run_sweep(fixture_spec(), tmp_path_factory.mktemp("fx") / "fx", workers=1, progress=False)


@pytest.mark.slow
def test_runs_csv_is_byte_identical_for_any_worker_count(fixture_sweep, tmp_path):
    """On one machine the sweep's numbers do not depend on the worker count: each cell's seeds
    come from (base seed, cell key), never from worker order, and the same process image runs
    the same kernels.  runs.csv of 1 and 2 workers, byte for byte (compute times aside), on the
    fixture's sweep (learned attacker, per-robot beta, bound axis; spawned workers take about
    15 s, hence slow: ``test_one_worker_two_workers_and_dask_give_identical_csv`` checks the
    same on a smaller sweep in the default run)."""
    two = S.run_sweep(fixture_spec(), tmp_path / "fx2", workers=2, progress=False)
    assert _runs_rows(two) == _runs_rows(fixture_sweep)


#: Columns the fixture records as text or as exact inputs (compared as strings).
FIXTURE_EXACT = ("controller", "robots", "beta", "seed", "attack", "attack_bound", "task", "status", "message",
                 "init", "critic", "diverged_at")
#: runs.csv prints 9 significant digits: each side is within half a unit of the 9th digit, so two
#: prints of one number differ by at most 1e-8 relative.
PRINT_RTOL = 1e-8


def _fixture_tolerances(spec) -> dict:
    """Per numeric column, the deviation another CPU may show: the certificate's accuracy
    (``pinning.certificate_accuracy``) carried through the sweep, measured as the sweep's
    sensitivity to it (``pinning.SENSITIVITY_DRAWS`` sweeps with the certificate moved in random
    directions, times ``pinning.SENSITIVITY_FACTOR``)."""
    import tempfile
    from pathlib import Path

    from pinning import SENSITIVITY_DRAWS, SENSITIVITY_FACTOR, certificate_accuracy, with_perturbed_certificate
    from workbench import AttackSpec, Problem
    from workbench.problem import Costs

    delta = max(certificate_accuracy(Problem(robots=2, attack=AttackSpec(model="linear", probability=beta),
                                             costs=Costs(terminal_bound=RECORDED_TERMINAL_BOUND)))
                for _, beta in spec.groups)
    rng = np.random.default_rng(11)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(SENSITIVITY_DRAWS):
            res = with_perturbed_certificate(delta, rng, lambda: S.run_sweep(spec, Path(tmp) / f"p{k}", workers=1,
                                                                              progress=False))
            runs.append(_runs_rows(res))
    return delta, runs, SENSITIVITY_FACTOR


@pytest.mark.pinned
def test_runs_csv_matches_the_fixture(fixture_sweep):
    """The learned attacker's training, per-robot beta, the bound axis and the learners' summary
    columns: runs.csv equals the one captured before the refactor, column by column on the
    fixture's columns (later columns may follow them), to what another CPU guarantees.

    Text and input columns are exact.  A numeric value may differ by the print rounding
    (``PRINT_RTOL``) plus the sweep's sensitivity to the certificate the learners start from,
    an SDP solution known only to its solver's accuracy (``_fixture_tolerances``; see
    ``tests/pinning.py``): the same reasoning as ``test_unicycle_trajectories_unchanged``."""
    import csv
    import io
    from pathlib import Path

    fixture = list(csv.reader(io.StringIO((Path(__file__).parent / "data" / "sweep_fixture_runs.csv").read_text())))
    rows = _runs_rows(fixture_sweep)
    head = fixture[0]
    assert rows[0][:len(head)] == head                        # the fixture's columns, in order, first
    assert len(rows) == len(fixture)
    _, moved, factor = _fixture_tolerances(fixture_spec())
    for col, name in enumerate(head):
        for r in range(1, len(fixture)):
            old, new = fixture[r][col], rows[r][col]
            where = f"row {r} ({fixture[r][0]}, {fixture[r][4]}), column {name}"
            if name in FIXTURE_EXACT or old == "" or new == "":
                assert new == old, where
                continue
            spread = max(abs(float(m[r][col]) - float(new)) for m in moved)
            tol = PRINT_RTOL * abs(float(old)) + factor * spread
            assert abs(float(new) - float(old)) <= tol, f"{where}: {new} against {old} (tolerance {tol:.3g})"


# ---------------------------------------------------------------------------- --config honoured
RING = """robots = 8
[graph]
preset = "ring"
[timing]
duration = 0.5
[metrics]
iae_start = 0.0
[attack]
model = "linear"
probability = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
"""


def test_sweep_config_robots_and_per_robot_beta_attack_are_honoured(tmp_path, capsys):
    """The issue's case: ring.toml with 8 robots and a per-robot linear attack ran 2 robots
    unattacked.  Now the file applies where no flag is given, and a flag overrides it."""
    from studies.cli import main

    ring = tmp_path / "ring.toml"
    ring.write_text(RING)
    assert main(["sweep", "--config", str(ring), "--out", str(tmp_path / "a"), "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    runs = pd.read_csv(tmp_path / "a" / "runs.csv", keep_default_na=False)
    assert runs[["robots", "beta", "attack"]].values.tolist() == [[8, "0.1;0.2;0.3;0.4;0.5;0.6;0.7;0.8", "linear"]]
    from_file = S.spec_from_flags(controllers="lqr", config_path=ring)
    cfg = wb_config.from_dict(S.cell_config(from_file, S.plan(from_file)[0], None))
    assert cfg.problem.robots == 8 and cfg.problem.attack.model == "linear" and cfg.problem.graph.preset == "ring"
    np.testing.assert_array_equal(cfg.problem.beta, np.arange(1, 9) / 10)
    sp = S.spec_from_flags(controllers="lqr", config_path=ring, robots="4", beta="0.5", attack="signal")
    assert (sp.robots, sp.betas, sp.attacks) == ((4,), (0.5,), ("signal",))
    # a flag that contradicts the file's per-robot vector is one line, nothing written
    code = main(["sweep", "--config", str(ring), "--robots", "4", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "attack.probability" in err[0] and not (tmp_path / "b").exists()


def test_per_robot_beta_vectors_from_the_flag(tmp_path):
    assert S.command.parse_betas("[0.1,0.9],[0.5, 0.5],0.3") == ((0.1, 0.9), (0.5, 0.5), 0.3)
    for bad in ("[0.1,0.9", "[]", "[0:1:0.5]", "0.1]", "[0.1,2][3]"):
        with pytest.raises(ConfigError, match="--beta"):
            S.command.parse_betas(bad)
    sp = S.spec_from_flags(controllers="lqr", beta="[0.1,0.9],[0.9,0.1]", attack="linear", duration=1.0, iae_start=0.0)
    assert sp.robots == (2,)                                   # the vectors' length
    res = S.run_sweep(sp, tmp_path / "v", workers=1, progress=False)
    assert [r["beta"] for r in res.rows] == ["0.1;0.9", "0.9;0.1"]
    assert res.rows[0]["Jc"] != res.rows[1]["Jc"]


@pytest.mark.parametrize("toml,field", [
    ('robots = "eight"\n', "robots"),
    ('robots = 0\n', "robots"),
    ('[attack]\nmodel = "lineer"\n', "attack.model"),
    ('[attack]\nprobability = "high"\n', "attack.probability"),
    ('[attack]\nprobability = [0.5, 1.5]\n', "attack.probability"),
    ('attack = 3\n', "attack"),
])
def test_bad_sweep_config_values_are_named_by_their_file_field(tmp_path, toml, field):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as err:
        S.spec_from_flags(controllers="lqr", config_path=path)
    assert str(err.value).split(":")[0] == field


@pytest.mark.parametrize("text, field", [("seed = 'x'", "seed"), ("seed = 1.5", "seed"),
                                         ("[attack]\nprobability = '0.5'", "attack.probability"),
                                         ("[attack]\nprobability = true", "attack.probability"),
                                         ("[attack]\nprobability = []", "attack.probability")])
def test_sweep_config_values_are_checked_as_run_checks_them(tmp_path, capsys, text, field):
    from studies.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(text + "\n")
    out = tmp_path / "s"
    assert main(["sweep", "--config", str(cfg), "--duration", "0.3", "--iae-start", "0", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {field}:"), err
    assert not out.exists()


@pytest.mark.parametrize("flags", [["--beta", "[0.1,0.9]", "--robots", "3"], ["--beta", "[0.1,0.9],[0.1,0.2,0.3]"]])
def test_per_robot_vectors_of_the_flag_are_checked_under_its_name(tmp_path, capsys, flags):
    from studies.cli import main

    out = tmp_path / "s"
    assert main(["sweep", *flags, "--duration", "0.3", "--iae-start", "0", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --beta:"), err
    assert not out.exists()


def test_sweep_cli_force_and_resume(tmp_path, capsys):
    from studies.cli import main

    out = tmp_path / "cli"
    argv = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0.5", "--seeds", "1", "--attack", "none",
            "--duration", "0.3", "--iae-start", "0", "--workers", "1", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 0 and "nothing run" in capsys.readouterr().err        # finished cells are never re-run
    assert main([*argv, "--force", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--force" in err[0] and "--resume" in err[0]
    assert main([*argv, "--force"]) == 0
    assert "--force: discarding the earlier sweep" in capsys.readouterr().err
