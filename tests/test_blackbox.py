"""The black-box best response (studies/best_response.py): it improves on a weak start by a
measurable margin, it never does less validation damage than a start, its saved attacker
replays to the damage it recorded, the executor does not change its result, the paired flag of
the exploitability table, and the bad-input contract of ``train-attacker --method``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from studies import tables
from studies.best_response import (VALIDATION_STREAM, SearchSettings, Start, _choose, damage_score, search,
                                   search_policy, search_settings)
from studies.cli import main
from studies.sweep.executors import Evaluator
from studies.sweep.jobs import attach, registry_entry
from workbench import config as wb_config
from workbench.adversary import attacker_weights, linear_attacker_weights
from workbench.attacks import LearnedAttack
from workbench.errors import ConfigError
from workbench.metrics import evaluate
from workbench.simulator import Simulator

#: 3 s runs at beta 1 with the IAE from t = 0: an attack shows within them, and a rollout of
#: lqr costs about 50 ms, so a search of ~50 rollouts stays within a few seconds.
CONFIG = {"robots": 2, "attack": {"model": "none", "probability": 1.0}, "timing": {"duration": 3.0},
          "metrics": {"iae_start": 0.0}}
SMALL = dict(population=6, generations=3, training_seeds=2, validation_seeds=2, finalists=2)


def _defender(backend="lqr", options=None):
    job = attach({"backend": backend, "registry": registry_entry(backend), "config": CONFIG, "options": options or {}})
    return {k: job[k] for k in ("backend", "registry", "config", "options", "files")}


def _problem():
    return wb_config.from_dict(CONFIG).problem


def _shape(problem):
    return (problem.robots, problem.neighbourhood_dim, problem.robot.NU)


def _search(starts, workers=1, backend="lqr", **kw):
    p = _problem()
    with Evaluator(workers) as ev:
        return search(_defender(backend), _shape(p), starts, SearchSettings(**{**SMALL, **kw}), 11, ev.map)


def _validation(result, label):
    return next(c for c in result.selection["candidates"] if c["candidate"] == label)["validation_score"]


# ----------------------------------------------------------------------------- the search
@pytest.mark.parametrize("method", ["cma", "de"])
def test_search_from_a_zero_attacker_against_lqr_finds_real_damage(method):
    """Started from u_a = 0 only (the unattacked run), the search must find an attack: its
    validation damage is at least 1.3 x the zero attacker's, the unattacked IAE (a search that
    did not apply its weights, or kept the start, stays at 1 x; measured with these settings:
    about 1.5 x for de, whose 6 members barely recombine in 3 generations, and several times
    for cma, so the margin holds with room across machines).
    The kept candidate is never below a start on validation (by construction), and beats the
    start it replaced on every validation seed."""
    p = _problem()
    res = _search([Start("zeros", "tanh", np.zeros(_shape(p)))], method=method)
    zero = _validation(res, "start:zeros")
    chosen = _validation(res, res.chosen)
    assert res.chosen != "start:zeros" and chosen >= 1.3 * zero, (zero, chosen)
    assert all(chosen >= c["validation_score"] for c in res.selection["candidates"] if c["candidate"].startswith("start:"))
    assert res.budget["rollouts_used"] <= res.budget["rollouts_max"] == SearchSettings(**SMALL).budget(1)
    assert [r["generation"] for r in res.curve] == list(range(SMALL["generations"] + 1))
    assert all(a["best_so_far"] <= b["best_so_far"] for a, b in zip(res.curve, res.curve[1:]))


def test_saved_attacker_replays_to_its_recorded_validation_damage():
    """The policy file of the result, replayed through LearnedAttack on the first validation
    seed's generator, gives the IAE the search recorded for it (same code path, same machine:
    equal to rounding; the tolerance only allows for the mean over two seeds)."""
    p = _problem()
    res = _search([Start("linear", "tanh", linear_attacker_weights(p))], generations=2)
    data = search_policy(res, p)
    np.testing.assert_array_equal(attacker_weights(data, p.robots), res.weights)
    from solvers.registry import make_controller

    iaes = []
    for v in range(SMALL["validation_seeds"]):
        rng = np.random.default_rng(np.random.SeedSequence(11, spawn_key=(VALIDATION_STREAM, v)))
        iaes.append(evaluate(Simulator(p, make_controller("lqr"), LearnedAttack(data)).run(rng),
                             wb_config.from_dict(CONFIG).metrics).iae)
    assert math.isclose(float(np.mean(iaes)), _validation(res, res.chosen), rel_tol=1e-12)


def test_search_dominates_its_transferred_starts_against_a_learning_defender():
    """Against dslc learning online (the actual closed loop), with the linear attack and a
    strong saturating start: the result's validation damage is at least each start's."""
    p = _problem()
    strong = np.zeros(_shape(p))
    strong[:, :4, :] = 3.0 * np.swapaxes(np.broadcast_to(p.attack.gain_for(p.robot), (2, 2, 4)), 1, 2)
    starts = [Start("linear", "tanh", linear_attacker_weights(p), transferred=True),
              Start("strong", "tanh", strong, transferred=True)]
    with Evaluator(1) as ev:
        res = search(_defender("dslc"), _shape(p), starts,
                     SearchSettings(**{**SMALL, "generations": 2}), 3, ev.map)
    chosen = _validation(res, res.chosen)
    for label in ("start:linear", "start:strong"):
        assert chosen >= _validation(res, label)


def test_executor_route_gives_the_same_result_with_one_and_two_workers():
    """Results come back in job order, so the search does not depend on the executor: the same
    weights (bytes), curve and selection with 1 and 2 workers."""
    p = _problem()
    starts = [Start("linear", "tanh", linear_attacker_weights(p))]
    one, two = _search(starts, workers=1, generations=2), _search(starts, workers=2, generations=2)
    assert one.weights.tobytes() == two.weights.tobytes()
    assert one.curve == two.curve and one.selection == two.selection


@pytest.mark.slow
def test_dask_route_gives_the_same_result_as_one_process():
    """The same search on a two-worker Dask cluster (rollout jobs as plain data) keeps the same
    weights (bytes), curve and selection as in this process."""
    distributed = pytest.importorskip("dask.distributed")
    p = _problem()
    starts = [Start("linear", "tanh", linear_attacker_weights(p), transferred=True)]
    settings = SearchSettings(**{**SMALL, "generations": 2})
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client, Evaluator(client=client) as ev:
        on_dask = search(_defender(), _shape(p), starts, settings, 11, ev.map)
    here = _search(starts, generations=2)
    assert on_dask.weights.tobytes() == here.weights.tobytes()
    assert on_dask.curve == here.curve and on_dask.selection == here.selection


def test_selection_keeps_the_transferred_attacker_unless_a_candidate_is_clearly_and_consistently_stronger():
    """Candidates 0, 1: starts (0 not transferred, 1 transferred); 2, 3: search points."""
    def v(*per_seed):
        return {"score": float(np.mean(per_seed)), "per_seed": list(per_seed)}

    flags = [False, True]
    # a near-tie (1 % better on the mean and on every seed) does not replace the transferred start
    assert _choose([v(1, 1), v(10, 10), v(10.1, 10.1), v(9, 9)], flags, 0.02) == 1
    # 5 % better on every seed does; the larger of two such candidates wins
    assert _choose([v(1, 1), v(10, 10), v(10.5, 10.5), v(11, 10.6)], flags, 0.02) == 3
    # much better on the mean but weaker on one seed: not consistent, the transferred start stays
    assert _choose([v(30, 1), v(10, 10), v(20, 9.9), v(9, 9)], flags, 0.02) == 1
    # much better on the mean, level on one seed (both saturate there): not clearly stronger there
    assert _choose([v(1, 1), v(10, 10), v(20, 10.01), v(9, 9)], flags, 0.02) == 1
    # the margin is relative on each seed: 2.5 % above on two seeds of different sizes replaces it
    assert _choose([v(1, 1), v(10, 100), v(10.25, 102.5), v(9, 9)], flags, 0.02) == 2
    # without transferred starts the best start is the incumbent, without starts the best candidate
    assert _choose([v(3, 3), v(2, 2), v(3.01, 3.01)], [False, False], 0.02) == 0
    assert _choose([v(3, 3), v(4, 4)], [], 0.02) == 1


def test_damage_score_ranks_divergence_above_any_finite_run_and_stays_bounded():
    cap = 100.0
    assert damage_score(3.0, "ok", math.nan, 10.0, cap) == 3.0
    assert damage_score(1e9, "ok", math.nan, 10.0, cap) == cap
    late, early = (damage_score(math.inf, "diverged", t, 10.0, cap) for t in (9.0, 1.0))
    assert cap < late < early <= 2 * cap


# ----------------------------------------------------------------------------- the paired flag
def _rows(attack, iaes):
    return [{"controller": "A", "attack": attack, "beta": "1", "robots": 2, "seed": s, "IAE": v, "Jc": v,
             "status": "diverged" if math.isinf(v) else "ok", "attack_bound": "1"} for s, v in enumerate(iaes)]


def test_paired_flag_never_flags_an_identical_attacker_and_flags_a_weaker_one():
    """Seed-to-seed spread far larger than the difference: an attacker identical to the
    transferred one (difference 0 on every seed) is never flagged; one that is 0.5 weaker on
    every seed is flagged by the paired interval although the unpaired intervals overlap."""
    rng = np.random.default_rng(0)
    base = list(10 + 5 * rng.standard_normal(5))
    same = tables.paired_difference(_rows("best-response", base), _rows("learned", base))
    assert same["mean"] == 0 and not same["below"]
    weaker = tables.paired_difference(_rows("best-response", [v - 0.5 for v in base]), _rows("learned", base))
    assert weaker["below"] and math.isclose(weaker["mean"], -0.5) and weaker["ci95"] < 1e-9
    rows = _rows("none", [1] * 5) + _rows("linear", [2] * 5) + _rows("learned", base)
    flagged = tables.exploitability_table(rows + _rows("best-response", [v - 0.5 for v in base]))
    equal = tables.exploitability_table(rows + _rows("best-response", base))
    assert flagged.best_response_weaker.all() and not equal.best_response_weaker.any()
    assert math.isclose(flagged.margin_dslc_learned.iloc[0], -0.5) and equal.margin_linear.iloc[0] > 0


def test_paired_flag_with_one_seed_and_with_divergence():
    one = lambda a, b: tables.paired_difference(_rows("best-response", [a]), _rows("learned", [b]))  # noqa: E731
    assert one(3.0, 3.0)["below"] is False and one(2.9, 3.0)["below"] is True
    tie = tables.paired_difference(_rows("best-response", [math.inf, 1.0]), _rows("learned", [math.inf, 2.0]))
    assert tie["below"] is False and tie["mean"] == -0.5           # both diverged: d_0 = 0; d = (0, -1): CI spans 0
    weaker = tables.paired_difference(_rows("best-response", [1.0, 1.0]), _rows("learned", [math.inf, 2.0]))
    assert weaker["below"] is True and math.isnan(weaker["ci95"])   # d = (-inf, -1): no interval, every d_s < 0
    stronger = tables.paired_difference(_rows("best-response", [math.inf, 1.0]), _rows("learned", [5.0, 2.0]))
    assert stronger["below"] is False


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("field,kw", [
    ("search.method", {"method": "actor-critic"}), ("search.population", {"population": 4}),
    ("search.generations", {"generations": 0}), ("search.training_seeds", {"training_seeds": 0}),
    ("search.validation_seeds", {"validation_seeds": 0}), ("search.sigma0", {"sigma0": 0.0}),
    ("search.sigma0", {"sigma0": 6.0}), ("search.weight_bound", {"weight_bound": math.inf}),
    ("search.iae_cap", {"iae_cap": -1.0}), ("search.min_gain", {"min_gain": 1.0}), ("search.generations", {"generations": 10_000, "population": 1000}),
])
def test_search_settings_refuse_out_of_range_fields(field, kw):
    with pytest.raises(ConfigError) as exc:
        SearchSettings(**kw)
    assert exc.value.field == field
    with pytest.raises(ConfigError, match="response_search.popsize"):
        search_settings({"popsize": 8}, "response_search")


@pytest.mark.parametrize("args,field", [
    (["--method", "cmaes"], "--method"),
    (["--method", "cma", "--population", "3"], "--population"),
    (["--method", "de", "--generations", "0"], "--generations"),
    (["--method", "cma", "--sigma0", "-1"], "--sigma0"),
    (["--method", "cma", "--training-seeds", "0"], "--training-seeds"),
    (["--method", "cma", "--validation-seeds", "100000"], "--validation-seeds"),
    (["--method", "cma", "--workers", "0"], "--workers"),
    (["--population", "8"], "--population"),
    (["--critic", "value"], "--critic"),                 # lqr has no critic
    (["--critic", "q-function"], "--critic"),
])
def test_train_attacker_bad_method_and_budget_one_line_exit_2_nothing_written(tmp_path, capsys, args, field):
    out = tmp_path / "A.npz"
    code = main(["train-attacker", "--against", "lqr", "--beta", "1", *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and field in err[0], err
    assert list(tmp_path.iterdir()) == []
    if field == "--method":
        assert all(m in err[0] for m in ("actor-critic", "cma", "de"))


def test_train_attacker_cma_writes_the_attacker_and_its_search_curve(tmp_path, capsys):
    """End to end: the file replays as a learned attack, its meta records the method, budget and
    selection (starts: the actor-critic result and the linear attack), the curve one row per
    generation."""
    import pandas as pd

    from workbench.policy import load_policy

    out = tmp_path / "A.npz"
    code = main(["train-attacker", "--against", "lqr", "--beta", "1", "--duration", "2", "--episodes", "1",
                 "--method", "cma", "--population", "5", "--generations", "2", "--training-seeds", "1",
                 "--validation-seeds", "1", "--workers", "1", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    data = load_policy(out)
    assert data.role == "attacker" and data.meta["method"] == "cma"
    assert [c["candidate"] for c in data.meta["selection"]["candidates"][:2]] == ["start:actor-critic", "start:linear"]
    assert data.meta["search"]["rollouts_used"] <= data.meta["search"]["rollouts_max"] == 2 + 10 + 2 + 3
    curve = pd.read_csv(tmp_path / "A.curve.csv")
    assert list(curve.columns) == ["generation", "rollouts", "best", "mean", "best_so_far", "diverged"]
    assert list(curve.generation) == [0, 1, 2]
