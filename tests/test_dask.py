"""Dask on a cluster without a shared filesystem: every job carries its configuration and the
bytes of the policy files it reads, results come back as data, and workers run in their own
working directories.  The numbers equal those of one local process."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest

from studies import sweep as S

distributed = pytest.importorskip("dask.distributed")

DEPLOYED = {"backends": {"deployed": "dslc", "frozen": "frozen"},
            "options": {"deployed": {"policy": "@trained", "learn": False}, "frozen": {"policy": "@initial"}}}


def deterministic(folder: Path) -> pd.DataFrame:
    return pd.read_csv(folder / "runs.csv", keep_default_na=False).drop(columns=list(S.TIMING_COLUMNS))


def strings(obj):
    """Every string inside a job (keys and values, recursively)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from strings(k)
            yield from strings(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from strings(v)
    elif isinstance(obj, str):
        yield obj


@pytest.fixture
def cluster(tmp_path):
    """Two worker processes, each in its own temporary directory as working directory."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  local_directory=str(tmp_path / "workers")) as cluster:
        with distributed.Client(cluster) as client:
            def into_own_folder(dask_worker):
                os.chdir(dask_worker.local_directory)
                return os.getcwd()

            cwds = client.run(into_own_folder)
            assert len(set(cwds.values())) == 2
            yield cluster, client, cwds


def test_jobs_carry_their_files_and_the_numbers_equal_one_process(tmp_path, cluster, monkeypatch):
    """A learned attacker trained on the cluster, deployed as '@trained' and '@initial' next to
    lqr, with curves and trajectories; --out is relative to the client's working directory."""
    _, client, cwds = cluster
    sp = S.SweepSpec(controllers=("lqr", "deployed", "frozen"), robots=(2,), betas=(0.5,), seeds=2,
                     attacks=("learned",), config={"timing": {"duration": 0.5}, "metrics": {"iae_start": 0.0}},
                     train_overrides={"timing": {"duration": 0.5}}, curves=True, trajectories=True, **DEPLOYED)
    ref = S.run_sweep(sp, tmp_path / "local", workers=1, progress=False)
    client_dir = tmp_path / "client"
    client_dir.mkdir()
    monkeypatch.chdir(client_dir)
    sent = []
    real_map = client.map
    monkeypatch.setattr(client, "map", lambda fn, jobs, **kw: (sent.extend(jobs), real_map(fn, jobs, **kw))[1])
    res = S.run_sweep(sp, "out", client=client, progress=False)
    pd.testing.assert_frame_equal(deterministic(ref.out), deterministic(client_dir / "out"))
    assert {j["kind"] for j in sent} == {"train", "cell"} and len(sent) == 1 + len(S.plan(sp))
    # no job names a file of the sweep folder: the policies travel as bytes
    for job in sent:
        assert not any(str(client_dir) in s or "policies" in s for s in strings({**job, "files": {}})), job["key"]
    cells = [j for j in sent if j["kind"] == "cell"]
    assert all(len(j["files"]) == 1 for j in cells if j["backend"] == "lqr")               # the attacker
    assert all(len(j["files"]) == 2 for j in cells if j["backend"] != "lqr")               # attacker + policy
    # the workers wrote nothing where they run, and the extras came back as data
    for cwd in cwds.values():
        assert not any(p.suffix in (".json", ".csv", ".npz") for p in Path(cwd).rglob("*"))
    for c in S.plan(sp):
        assert (client_dir / "out" / "curves" / f"{c.key}.npz").is_file()
        assert (client_dir / "out" / "trajectories" / f"{c.key}.csv").read_bytes() == \
            (ref.out / "trajectories" / f"{c.key}.csv").read_bytes()
    assert res.counts["ok"] == len(S.plan(sp))


def test_an_attack_policy_given_by_a_relative_path_reaches_the_workers(tmp_path, cluster, monkeypatch):
    """``--attack-policy attacker.npz`` names a file in the client's directory only."""
    import numpy as np

    from workbench.policy import PolicyData

    _, client, _ = cluster
    n, rng = 8, np.random.default_rng(3)
    PolicyData("dslc", "formation", np.full(2, 0.5), n, "quadratic", "tanh", "linear", np.zeros((2, n * (n + 1) // 2)),
               np.zeros((2, n, 2)), rng.normal(0, 0.5, (2, n, 2)), {}).save(tmp_path / "attacker.npz")
    monkeypatch.chdir(tmp_path)
    sp = S.SweepSpec(controllers=("lqr",), betas=(1.0,), seeds=2, attacks=("learned", "none"),
                     attack_policy="attacker.npz", config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.0}})
    local = S.run_sweep(sp, "local", workers=1, progress=False)
    remote = S.run_sweep(sp, "remote", client=client, progress=False)
    frame = deterministic(remote.out)
    pd.testing.assert_frame_equal(deterministic(local.out), frame)
    assert set(frame.status) == {"ok"}
    learned, none = frame[frame.attack == "learned"], frame[frame.attack == "none"]
    assert (learned.Jc.values != none.Jc.values).all()                    # the attacker acted


@pytest.mark.slow
def test_a_named_study_runs_on_workers_in_other_directories(tmp_path, cluster, monkeypatch):
    from studies.named import run_study

    c, _, _ = cluster
    monkeypatch.chdir(tmp_path)
    local = run_study("table-performance", tmp_path / "local", quick=True, workers=1, progress=False, draw=False)
    remote = run_study("table-performance", "remote", quick=True, scheduler=c.scheduler_address, progress=False,
                       draw=False)
    pd.testing.assert_frame_equal(deterministic(local[""].out), deterministic(remote[""].out))
