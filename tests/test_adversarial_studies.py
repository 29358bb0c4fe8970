"""Adversarial evaluation in sweeps and studies: the best-response attack, the attack-bound axis,
the exploitability and attack-authority tables and their bad-input contract."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pandas as pd
import pytest

from solvers.registry import make_controller
from studies import named as N
from studies.catalogue import base, exploitability
from studies import sweep as S
from studies import tables
from studies.cli import main
from workbench.metrics import MetricSettings
from workbench import config as wb_config
from workbench.adversary import train_best_response
from workbench.attacks import LearnedAttack
from workbench.errors import ConfigError
from workbench.metrics import evaluate
from workbench.policy import load_policy
from workbench.simulator import Simulator

#: 2 s runs with the IAE from t = 0: long enough for an attack to show, short enough for the default suite.
SHORT = {"timing": {"duration": 2.0}, "metrics": {"iae_start": 0.0}}


def _runs(folder) -> pd.DataFrame:
    return pd.read_csv(folder / "runs.csv", keep_default_na=False, dtype={"attack_bound": str})


# ----------------------------------------------------------------------------- best response in a sweep
def _response_spec(**kw):
    base = dict(controllers=("lqr", "frozen"), robots=(2,), betas=(1.0,), seeds=2, attacks=("best-response",),
                config=SHORT, response_episodes=1, response_validation=1, options={"frozen": {"kernel": "numpy"}},
                response_method="actor-critic")
    return S.SweepSpec(**{**base, **kw})


def test_best_response_is_trained_once_per_defender_seeded_by_its_key_and_replayed(tmp_path, monkeypatch):
    """One attacker per (controller, M, beta), trained against that controller with the seed
    derived from the base seed and its key (the same weights as a direct train_best_response
    call with that seed), replayed in every seed's cell with the cell's common random numbers;
    --resume trains nothing again and gives the same runs.csv."""
    spec = _response_spec()
    S.run_sweep(spec, tmp_path / "a", workers=1, progress=False)
    files = sorted(p.name for p in (tmp_path / "a" / "policies").glob("*.npz"))
    assert files == ["best-response_frozen_M2_b1.npz", "best-response_lqr_M2_b1.npz"]
    runs = _runs(tmp_path / "a")
    cfg = wb_config.from_dict(S.response_config(spec, S.plan(spec)[0]))
    for label in ("lqr", "frozen"):
        path = tmp_path / "a" / "policies" / f"best-response_{label}_M2_b1.npz"
        data = load_policy(path)
        seed = S.response_seed(0, f"best-response_{label}_M2_b1")
        assert data.role == "attacker" and data.meta["seed"] == seed and data.meta["defender"]["label"] == label
        direct = train_best_response(cfg.problem, make_controller(label, **spec.options.get(label, {})), episodes=1,
                                     seed=seed, validation=1, metrics=cfg.metrics)
        np.testing.assert_array_equal(data.attacker, direct.learner.Wa)
        for seed_ in (0, 1):   # the cell replays that file on its own draws
            cell = wb_config.from_dict(S.cell_config(spec, S.plan(spec)[0], str(path)))
            q0, act, rng = S.group_draws(cell.problem, S.group_seed(0, "best-response", 2, 1.0, seed_))
            traj = Simulator(cell.problem, make_controller(label, **spec.options.get(label, {})),
                             LearnedAttack(data)).run(rng, initial_state=q0, activation=act)
            rec = json.loads((tmp_path / "a" / "cells" / f"best-response_M2_b1_s{seed_}_{label}.json").read_text())
            assert rec["IAE"] == evaluate(traj, cell.metrics).iae
    record = S.response_record(tmp_path / "a", "best-response_lqr_M2_b1")
    assert record["selection"]["chosen"] in ("initial", 0) and record["prediction"]["used"] == "feedback"
    (tmp_path / "a" / "cells" / "best-response_M2_b1_s1_lqr.json").unlink()
    monkeypatch.setattr(S.jobs, "run_response", lambda job: pytest.fail("retrained a saved best response"))
    S.run_sweep(spec, tmp_path / "a", workers=1, progress=False, resume=True)
    pd.testing.assert_frame_equal(runs.drop(columns=list(S.TIMING_COLUMNS)),
                                  _runs(tmp_path / "a").drop(columns=list(S.TIMING_COLUMNS)))


def test_best_response_sweep_is_identical_on_one_and_two_workers(tmp_path):
    """The trained attackers (bytes) and runs.csv (timing columns aside) do not depend on the
    number of workers; the cell files are strict JSON."""
    spec = _response_spec(controllers=("lqr",), seeds=1, betas=(0.5, 1.0))
    for w in (1, 2):
        S.run_sweep(spec, tmp_path / f"w{w}", workers=w, progress=False)
    for name in ("best-response_lqr_M2_b0.5.npz", "best-response_lqr_M2_b1.npz"):
        assert (tmp_path / "w1" / "policies" / name).read_bytes() == (tmp_path / "w2" / "policies" / name).read_bytes()
    pd.testing.assert_frame_equal(*(_runs(tmp_path / f"w{w}").drop(columns=list(S.TIMING_COLUMNS)) for w in (1, 2)))
    for path in (tmp_path / "w1").rglob("*.json"):
        json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{path.name}: non-strict JSON {c}"))


def _searched_spec(**kw):
    base = dict(controllers=("lqr",), robots=(2,), betas=(1.0,), seeds=2, attacks=("none", "learned", "best-response"),
                config=SHORT, train_overrides=SHORT, response_episodes=1, response_validation=1, paired_attacks=True,
                response_search={"population": 5, "generations": 2, "training_seeds": 1, "validation_seeds": 2,
                                 "finalists": 2}, trajectories=True)
    return S.SweepSpec(**{**base, **kw})


def test_black_box_best_response_in_a_paired_sweep(tmp_path):
    """The default sweep method: the search starts from the actor-critic result, the
    DSLC-trained attacker of the same (M, beta) and the linear attack, never does less
    validation damage than the two transferred ones, and records its budget and curve; with
    paired_attacks every attack of a seed meets the same initial poses and activations.  (That
    the executor does not change the search: tests/test_blackbox.py.)"""
    spec = _searched_spec()
    assert spec.response_method == "cma"
    S.run_sweep(spec, tmp_path / "w1", workers=1, progress=False)
    name = "best-response_lqr_M2_b1"
    pol = tmp_path / "w1" / "policies"
    record = S.response_record(tmp_path / "w1", name)
    assert record["method"] == "cma" and record["starts"] == ["actor-critic", "dslc-learned", "linear"]
    cands = {c["candidate"]: c["validation_score"] for c in record["selection"]["candidates"]}
    kept = cands[record["selection"]["chosen"]]
    assert all(kept >= cands[k] for k in ("start:dslc-learned", "start:linear"))   # the transferred starts
    assert record["budget"]["rollouts_used"] <= record["budget"]["rollouts_max"] == 3 + 10 + 5 * 2
    curve = pd.read_csv(pol / f"{name}.curve.csv")
    assert list(curve.generation) == [0, 1, 2] and (curve.best_so_far.diff().dropna() >= 0).all()
    poses = {}
    for seed in (0, 1):   # paired: the same initial poses and activations under every attack
        frames = [pd.read_csv(tmp_path / "w1" / "trajectories" / f"{a}_M2_b1_s{seed}_lqr.csv")
                  for a in ("none", "learned", "best-response")]
        drawn = [pd.concat([f[f.t == 0].iloc[:, 2:6].reset_index(drop=True), f[["beta_t"]]], axis=1) for f in frames]
        assert all(d.equals(drawn[0]) for d in drawn[1:])
        poses[seed] = drawn[0].iloc[:2, :4]
    assert not poses[0].equals(poses[1])   # while the seeds differ
    unpaired = _searched_spec(paired_attacks=False)
    c_learned, c_br = (next(c for c in S.plan(unpaired) if c.attack == a) for a in ("learned", "best-response"))
    assert S.cell_seed(unpaired, c_learned).spawn_key != S.cell_seed(unpaired, c_br).spawn_key
    assert S.cell_seed(spec, c_learned).spawn_key == S.cell_seed(spec, c_br).spawn_key


def test_sweep_search_method_comes_from_response_method_and_bad_settings_are_refused(tmp_path):
    from studies.sweep.driver import sweep_search_settings

    assert sweep_search_settings(_searched_spec(response_method="de")).method == "de"
    for kw, field in ((dict(response_search={"method": "de"}), "response_search.method"),
                      (dict(response_search={"population": 2}), "search.population"),
                      (dict(response_search={"pop": 8}), "response_search.pop")):
        with pytest.raises(ConfigError) as exc:
            S.run_sweep(_searched_spec(**kw), tmp_path / "bad", workers=1, progress=False)
        assert exc.value.field == field
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ConfigError, match="--response-method"):
        _searched_spec(response_method="cmaes")


def test_best_response_to_a_deployed_trained_policy_waits_for_its_training(tmp_path):
    """A defender deploying '@trained' is attacked only after its policy is trained: the best
    response's record names the trained file as the defender's policy, and the cells run."""
    spec = _response_spec(controllers=("dslc-deployed",), seeds=1, backends={"dslc-deployed": "dslc"},
                          options={"dslc-deployed": {"policy": "@trained", "learn": False, "kernel": "numpy"}},
                          train_overrides={"timing": {"duration": 1.0}})
    res = S.run_sweep(spec, tmp_path / "w", workers=1, progress=False)
    assert res.counts["ok"] == 1
    data = load_policy(tmp_path / "w" / "policies" / "best-response_dslc-deployed_M2_b1.npz")
    trained = tmp_path / "w" / "policies" / "dslc_M2_b1_none.npz"
    assert data.meta["defender"]["options"]["policy"] == str(trained.resolve()) and trained.exists()
    assert data.meta["prediction"]["used"] == "feedback"   # a frozen deployed policy has a feedback law


def test_diverged_cells_keep_inf_through_a_strict_json_cell_file(tmp_path):
    """A diverged cell's IAE is inf in runs.csv after a resume rebuilt it from its (strict
    JSON) cell file."""
    config = {**SHORT, "limits": {"defence_bound": [0.05, 0.05], "attack_bound": [2.0, 2.0], "divergence_bound": 2.0}}
    spec = S.SweepSpec(controllers=("lqr",), robots=(2,), betas=(1.0,), seeds=1, attacks=("linear",), config=config)
    S.run_sweep(spec, tmp_path / "d", workers=1, progress=False)
    cell = next((tmp_path / "d" / "cells").glob("*.json")).read_text()
    assert "Infinity" not in cell and '"$float": "inf"' in cell
    S.run_sweep(spec, tmp_path / "d", workers=1, progress=False, resume=True)
    runs = _runs(tmp_path / "d")
    assert runs.status.iloc[0] == "diverged" and math.isinf(float(runs.IAE.iloc[0]))


# ----------------------------------------------------------------------------- the attack-bound axis
def test_attack_bound_axis_shares_draws_clips_the_attack_and_keeps_old_numbers(tmp_path):
    """Cells differing only in the bound share their draws (lqr, which ignores the attack box,
    has identical unattacked IAEs at every bound); each cell's attack stays in its box and the
    learned attacker is trained per bound; a sweep without the axis keeps its keys, and its
    numbers equal the axis sweep's at the configuration's bound; the hashed key is the
    documented sha256('attack|M|beta|seed'), which has no bound in it."""
    axis = S.SweepSpec(controllers=("lqr",), robots=(2,), betas=(1.0,), seeds=1, attacks=("none", "linear", "learned"),
                       attack_bounds=(0.25, 1.0), config=SHORT, trajectories=True, train_overrides={"timing": {"duration": 1.0}})
    plain = S.SweepSpec(**{**axis.__dict__, "attack_bounds": None})
    S.run_sweep(axis, tmp_path / "axis", workers=1, progress=False)
    S.run_sweep(plain, tmp_path / "plain", workers=1, progress=False)
    runs = _runs(tmp_path / "axis")
    assert list(runs.attack_bound) == ["0.25", "1"] * 3
    none = runs[runs.attack == "none"].IAE.to_numpy(float)
    assert none[0] == none[1] > 0
    for c in S.plan(axis):
        ua = pd.read_csv(tmp_path / "axis" / "trajectories" / f"{c.key}.csv")[["ua1", "ua2"]].abs().max().max()
        assert ua <= c.bound + 1e-12 and (c.attack == "none" or ua > 0)
    assert sorted(p.name for p in (tmp_path / "axis" / "policies").glob("*[0-9].npz")) == \
        ["dslc_M2_b1_none_a0.25.npz", "dslc_M2_b1_none_a1.npz"]
    old = _runs(tmp_path / "plain")
    assert [c.key for c in S.plan(plain)] == ["none_M2_b1_s0_lqr", "linear_M2_b1_s0_lqr", "learned_M2_b1_s0_lqr"]
    assert list(old.attack_bound) == ["1"] * 3    # the configuration's (default) bound
    np.testing.assert_array_equal(old.IAE.to_numpy(float), runs[runs.attack_bound == "1"].IAE.to_numpy(float))
    words = np.frombuffer(hashlib.sha256(b"linear|2|1|0").digest()[:16], dtype="<u4")
    assert S.group_seed(0, "linear", 2, 1.0, 0).spawn_key == tuple(int(w) for w in words)
    # the fingerprint of a sweep without the new fields is what it was before they existed,
    # plus the default IAE window when the configuration leaves it to the default
    d = plain.to_dict()
    for name in ("trajectories", "curves", *S.LATER_FIELDS):
        d.pop(name)
    if "iae_start" not in plain.config.get("metrics", {}):
        d["iae_start_default"] = MetricSettings().iae_start
    assert plain.fingerprint() == hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# ----------------------------------------------------------------------------- tables (known answers)
def _rows(ctrl, attack, iaes, beta="1", robots=2):
    return [{"controller": ctrl, "attack": attack, "beta": beta, "robots": robots, "seed": s, "IAE": v, "Jc": 2 * v,
             "status": "diverged" if math.isinf(v) else "ok", "attack_bound": "1"} for s, v in enumerate(iaes)]


def test_exploitability_table_worst_attack_exploitability_and_failed_training():
    """Defender A: the DSLC-trained attack diverges one seed (mean inf), so it is the worst
    attack, exploitability is inf, its median version 5 - 1 = 4, and the best response (3) did
    less damage than it on every seed (paired differences -2, -2, -inf): flagged.  Defender B:
    the best response (4) is the worst, exploitability 4 - 1 = 3, its paired margins +2 over
    linear and +1 over the DSLC-trained attacker (zero spread: interval 0), not flagged."""
    rows = (_rows("A", "none", [1, 1, 1]) + _rows("A", "linear", [2, 2, 2]) + _rows("A", "learned", [5, 5, math.inf])
            + _rows("A", "best-response", [3, 3, 3]) + _rows("B", "none", [1, 1, 1]) + _rows("B", "linear", [2, 2, 2])
            + _rows("B", "learned", [3, 3, 3]) + _rows("B", "best-response", [4, 4, 4]))
    responses = {("A", "1", 2): {"selection": {"chosen": "initial"}, "prediction": {"used": "hold"}},
                 ("B", "1", 2): {"selection": {"chosen": 2}, "prediction": {"used": "feedback"}}}
    tab = tables.exploitability_table(rows, responses)
    assert list(tab.columns) == ["defender", "attack", "beta", "robots", "IAE_mean", "IAE_ci95", "IAE_median",
                                 "Jc_mean", "Jc_ci95", "Jc_median", "n", "diverged", "worst_attack", "exploitability",
                                 "exploitability_ci95", "exploitability_median", "best_response_margin", "best_response_margin_ci95",
                                 "best_response_weaker", "best_response_kept", "best_response_prediction",
                                 "margin_linear", "margin_linear_ci95", "margin_dslc_learned", "margin_dslc_learned_ci95"]
    assert list(tab.attack[:4]) == ["none", "linear", "dslc-learned", "best-response"]
    a, b = tab[tab.defender == "A"], tab[tab.defender == "B"]
    assert set(a.worst_attack) == {"dslc-learned"} and np.isinf(a.exploitability).all()
    assert (a.exploitability_median == 4.0).all() and (a.best_response_weaker == True).all()  # noqa: E712
    assert (a.best_response_kept == "initial").all() and (a.best_response_prediction == "hold").all()
    assert set(b.worst_attack) == {"best-response"} and (b.exploitability == 3.0).all()
    assert (b.best_response_margin == 1.0).all() and (b.best_response_weaker == False).all()  # noqa: E712
    assert (b.margin_linear == 2.0).all() and (b.margin_dslc_learned_ci95 == 0.0).all()
    assert (b.best_response_kept == "episode 2").all() and (a.n == 3).all()
    assert int(a[a.attack == "dslc-learned"].diverged.iloc[0]) == 1


def test_breakdown_ratio_is_the_first_ratio_past_ten_times_unattacked_or_half_diverged():
    """X: attacked medians 5, 11, 50 against unattacked 1 -> breaks at ratio 1 (median).
    Y: 3 of 5 runs diverge at ratio 2 (median finite) -> breaks at 2 (diverged).
    W: the unattacked median grows with the ratio (1, 2, 10) and the attacked one stays below
    ten times it (9, 15, 90): not reached, although 15 > 10 x the ratio-0.5 baseline, where
    the second column (reference: the smallest ratio's unattacked median) breaks."""
    def lines(ctrl, attack, medians, diverged=(0, 0, 0)):
        return [{"controller": ctrl, "attack": attack, "beta": 1.0, "robots": 2, "ratio": r, "IAE_median": v,
                 "n": 5, "diverged": d} for r, v, d in zip((0.5, 1.0, 2.0), medians, diverged)]

    frame = pd.DataFrame(lines("X", "none", (1, 1, 1)) + lines("X", "dslc-learned", (5, 11, 50))
                         + lines("Y", "none", (1, 1, 1)) + lines("Y", "dslc-learned", (2, 3, 4), (0, 2, 3))
                         + lines("W", "none", (1, 2, 10)) + lines("W", "dslc-learned", (9, 15, 90)))
    brk = tables.breakdown_table(frame).set_index("controller")
    assert brk.loc["X", "breakdown_ratio"] == 1.0 and brk.loc["X", "criterion"] == "median"
    assert brk.loc["Y", "breakdown_ratio"] == 2.0 and brk.loc["Y", "criterion"] == "diverged"
    assert np.isnan(brk.loc["W", "breakdown_ratio"]) and brk.loc["W", "criterion"] == "not reached"
    assert brk.loc["W", "largest_ratio"] == 2.0
    # against the unattacked median at the smallest ratio (1), W breaks at ratio 1 (15 > 10)
    assert brk.loc["W", "breakdown_ratio_vs_smallest"] == 1.0 and brk.loc["W", "IAE_median_unattacked_smallest"] == 1
    assert brk.loc["X", "breakdown_ratio_vs_smallest"] == 1.0 and brk.loc["Y", "criterion_vs_smallest"] == "diverged"


def test_authority_table_ratio_follows_the_defence_box():
    rows = _rows("lqr", "learned", [1.0, 2.0]) + [{**r, "attack_bound": "3"} for r in _rows("lqr", "learned", [4.0])]
    tab = tables.authority_table(rows, (2.0, 2.0))
    assert list(tab.ratio) == [0.5, 1.5] and list(tab.IAE_mean) == [1.5, 4.0] and list(tab.attack) == ["dslc-learned"] * 2
    assert list(tables.authority_table(rows, (1.0, 4.0)).ratio) == [1.0, 3.0]   # the larger channel ratio


# ----------------------------------------------------------------------------- the studies
def test_adversarial_studies_are_the_issues_grids():
    ex = N.resolve("exploitability")[""]
    assert ex.controllers == ("dslc", "drhrl", "frozen", "lqr", "drmpc", "dslc-costate", "drhrl-costate",
                              "frozen-costate") and ex.robots == (2, 4)
    assert all(ex.options[f"{c}-costate"]["critic"] == "costate" and ex.backend(f"{c}-costate") == c
               for c in ("dslc", "drhrl", "frozen"))
    for label in ex.controllers:   # every row's options build its back-end
        make_controller(ex.backend(label), **ex.options.get(label, {}))
    assert ex.attacks == ("none", "linear", "learned", "best-response") and ex.betas == (0.5, 1.0) and ex.seeds == 5
    au = N.resolve("attack-authority")[""]
    assert au.controllers == ("lqr", "frozen", "dslc", "drhrl", "drmpc") and au.seeds == 5 and au.robots == (2, 4)
    assert au.attack_bounds == (0.5, 1.0, 2.0, 3.0, 4.0) and au.attacks == ("none", "learned")   # defence bound 2
    assert au.max_robots == {"drmpc": 2}
    # a configuration's defence box is kept fixed and the attack boxes follow the ratios
    cfg = N.resolve("attack-authority", config={"limits": {"defence_bound": [1.0, 3.0], "attack_bound": [9.0, 9.0]}})[""]
    assert cfg.attack_bounds == ((0.25, 0.75), (0.5, 1.5), (1.0, 3.0), (1.5, 4.5), (2.0, 6.0))
    assert "attack_bound" not in cfg.config["limits"]
    quick = N.resolve("attack-authority", quick=True, ratios=(0.5, 1.5))[""]
    assert quick.attack_bounds == (1.0, 3.0) and quick.robots == (2,) and quick.seeds == 1
    q = N.resolve("exploitability", quick=True)[""]
    assert q.response_episodes == 1 and q.response_overrides["timing"]["duration"] == base.QUICK_DURATION
    assert q.robots == (2,) and q.betas == (1.0,) and q.seeds == 1
    assert S.SweepSpec(**q.__dict__).response_search == exploitability.QUICK_SEARCH


def test_quick_attack_authority_writes_its_tables_figure_and_breakdown(tmp_path, capsys):
    out = tmp_path / "aa"
    assert main(["study", "attack-authority", "--quick", "--controllers", "lqr", "--ratios", "0.5,2", "--workers", "1",
                 "--out", str(out), "--quiet"]) == 0
    tab = pd.read_csv(out / "table_attack_authority.csv")
    assert list(tab.columns[:6]) == ["controller", "attack", "beta", "robots", "attack_bound", "ratio"]
    assert set(tab.ratio) == {0.5, 2.0} and set(tab.attack) == {"none", "dslc-learned"} and len(tab) == 8
    brk = pd.read_csv(out / "breakdown_attack_authority.csv")
    assert len(brk) == 2 and set(brk.controller) == {"lqr"}
    study = json.loads((out / "study.json").read_text())
    assert study["ratios"]["."] == [0.5, 2.0] and len(study["breakdown"]["."]) == 2
    assert (out / "figures" / "attack_authority_iae.png").stat().st_size > 0
    assert "breakdown ratio" in capsys.readouterr().out


def test_quick_exploitability_writes_its_table_and_figure(tmp_path):
    """Through the API with 2 s runs: the table has one row per (defender, attack, beta, robots)
    with the group's worst attack and exploitability repeated, and the figure is drawn."""
    spec = N.resolve("exploitability", quick=True, controllers="lqr")[""]
    spec = S.SweepSpec(**{**spec.__dict__, "betas": (1.0,), "config": {**spec.config, **SHORT},
                          "response_overrides": SHORT, "train_overrides": SHORT})
    S.run_sweep(spec, tmp_path / "ex", workers=1, progress=False)
    assert exploitability.write_table(tmp_path / "ex", spec) == [tmp_path / "ex" / "table_exploitability.csv"]
    drawn = exploitability.STUDY.figures(tmp_path / "ex", spec)
    tab = pd.read_csv(tmp_path / "ex" / "table_exploitability.csv")
    assert list(tab.attack) == ["none", "linear", "dslc-learned", "best-response"] and set(tab.defender) == {"lqr"}
    worst = tab.loc[tab.IAE_mean.idxmax(), "attack"]
    assert (tab.worst_attack == worst).all()
    none = float(tab[tab.attack == "none"].IAE_mean.iloc[0])
    assert np.allclose(tab.exploitability, tab.IAE_mean.max() - none)
    kept = tab.best_response_kept.iloc[0]   # the black-box search: a start or a search point
    assert kept in ("start:actor-critic", "start:dslc-learned", "start:linear") or kept.startswith("search "), kept
    assert (tab.best_response_prediction == "closed-loop").all()
    assert (tmp_path / "ex" / "figures" / "exploitability_iae.png").stat().st_size > 0
    assert tmp_path / "ex" / "figures" / "exploitability_iae.png" in drawn and all(p.is_file() for p in drawn)


def test_frozen_within_drhrl_ci_finding_holds_exactly_where_the_interval_covers_it():
    """The finding 'frozen's exploitability is within the 95 % CI of drhrl's' holds in a cell
    where |e_frozen - e_drhrl| <= h_drhrl (10 against 11 +- 2; also at the edge, 13 against
    11 +- 2), does not where it lies outside (10 against 15 +- 2), and a cell without drhrl's
    interval (one seed: NaN) is not judged at all."""
    nan = math.nan
    rows = []
    for (m, beta), (ef, ed, hd) in {(2, 0.5): (10.0, 11.0, 2.0), (2, 1.0): (10.0, 15.0, 2.0),
                                    (4, 0.5): (13.0, 11.0, 2.0), (4, 1.0): (10.0, 11.0, nan)}.items():
        rows += [{"defender": "frozen", "beta": beta, "robots": m, "exploitability": ef, "exploitability_ci95": 1.0},
                 {"defender": "drhrl", "beta": beta, "robots": m, "exploitability": ed, "exploitability_ci95": hd}]
    found = exploitability.within_findings(exploitability._groups(pd.DataFrame(rows)), "frozen", "drhrl")
    by = {f.holds: f for f in found}
    assert set(by) == {True, False}
    assert by[True].where == "2 of 3 cells" and "M = 2, beta = 0.5" in by[True].evidence
    assert "M = 4, beta = 0.5" in by[True].evidence and "M = 2, beta = 1" in by[False].evidence
    assert all("M = 4, beta = 1" not in f.evidence for f in found)
    one_seed = [{**r, "exploitability_ci95": nan} for r in rows]
    assert exploitability.within_findings(exploitability._groups(pd.DataFrame(one_seed)), "frozen", "drhrl") == []


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("args,field", [
    (["sweep", "--attack-bound", "0"], "--attack-bound"),
    (["sweep", "--attack-bound", "-1,1"], "--attack-bound"),
    (["sweep", "--attack-bound", "nan"], "--attack-bound"),
    (["sweep", "--attack-bound", ""], "--attack-bound"),
    (["sweep", "--attack", "best-response", "--beta", "0"], "--beta"),
    (["sweep", "--attack", "best-response", "--beta", "1", "--response-episodes", "0"], "--response-episodes"),
    (["study", "attack-authority", "--ratios", "0"], "--ratios"),
    (["study", "attack-authority", "--ratios", "-0.5,1"], "--ratios"),
    (["study", "attack-authority", "--ratios", "1,1"], "--ratios"),
    (["study", "exploitability", "--ratios", "1"], "--ratios"),
])
def test_bad_bounds_and_ratios_are_one_line_exit_2_and_write_nothing(tmp_path, capsys, args, field):
    out = tmp_path / "out"
    code = main([*args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and field in err[0], err
    assert not out.exists()


# ----------------------------------------------------------------------------- measured relationship (slow)
@pytest.mark.slow
def test_best_response_to_lqr_is_not_weaker_than_a_transferred_attack():
    """Through the sweep (5 seeds, 10 s, 5 training episodes): against lqr the best response
    does at least as much damage as the paper's linear attack, and no less than the
    DSLC-trained attacker beyond their combined 95 % interval, at beta 0.5 and 1 (against lqr
    any attack on its box edge is near optimal, so the two are close)."""
    import tempfile
    from pathlib import Path

    spec = N.resolve("exploitability", quick=True, controllers="lqr", seeds=5)[""]
    spec = S.SweepSpec(**{**spec.__dict__, "response_episodes": 5, "response_validation": 2})
    with tempfile.TemporaryDirectory() as tmp:
        S.run_sweep(spec, Path(tmp), workers=2, progress=False)
        tab = tables.exploitability_table(_runs(Path(tmp)).to_dict("records"))
    for beta in (0.5, 1.0):
        sel = tab[tab.beta.astype(float) == beta].set_index("attack")
        assert sel.loc["best-response", "IAE_mean"] >= sel.loc["linear", "IAE_mean"]
        # not weaker than the DSLC-trained attacker beyond the noise of 5 unpaired seeds
        br = sel.loc["best-response"]
        assert br.best_response_margin >= -br.best_response_margin_ci95, br
