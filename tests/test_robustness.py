"""Bad input, faults and reproducibility (issue 8): a table of bad inputs through the CLI and
the Python API, injected faults, kills and resumes, reproducibility, hypothesis properties of
the error map and the config loader, and atomic, pickle-free, never-evaluated files.

Contract checked for every bad input: one line on stderr naming the field, exit code 2, no
traceback, a ``ValueError``/``TypeError`` from the API, and nothing created or changed under
``--out``.  Runs that exist elsewhere are not repeated (see tests/test_problem.py ``BAD``,
tests/test_cli_run.py, tests/test_sweep.py, tests/test_bench.py).
"""

from __future__ import annotations

import csv
import io
import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from solvers import registry
from studies import runner
from studies import sweep as S
from studies.cli import main
from workbench import Graph, Problem, Reference
from workbench import config as wb_config
from workbench.errors import ConfigError
from workbench.graph import Coupling
from workbench.io import atomic_write_text
from workbench.model import desired_poses, error_state, plant_rhs
from workbench.policy import PolicyData, load_policy

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _register():
    registry.register("nan-at-3", "robust_helpers", "NaNController")
    yield


# ---------------------------------------------------------------------------- helpers
def snapshot(folder: Path):
    """{relative path: bytes} of everything under ``folder`` (None if it does not exist)."""
    if not folder.exists():
        return None
    if folder.is_file():
        return {".": folder.read_bytes()}
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"<dir>") for p in sorted(folder.rglob("*"))}


def closed_port() -> int:
    """A localhost TCP port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def handmade_policy(robots=2, n=8, controller="dslc") -> PolicyData:
    """A valid policy with the DSLC default feature kinds (no training)."""
    rng = np.random.default_rng(3)
    return PolicyData(controller, "formation", np.full(robots, 0.5), n, "quadratic", "tanh", "tanh",
                      np.zeros((robots, n * (n + 1) // 2)), np.zeros((robots, n, 2)), rng.normal(0, 0.1, (robots, n, 2)), {})


def write_bad_policies(folder: Path) -> dict:
    """Corrupt policy files of every kind, by name."""
    folder.mkdir(exist_ok=True)
    files = {}
    files["garbage"] = folder / "garbage.npz"
    files["garbage"].write_bytes(b"PK\x03\x04 this is not a zip archive")
    files["object"] = folder / "object.npz"
    np.savez(files["object"], format=np.array(["dslc-policy/1"], dtype=object))  # needs pickle to load
    files["npy"] = folder / "array.npy"
    np.save(files["npy"], np.zeros(3))
    files["missing"] = folder / "missing.npz"
    files["empty"] = folder / "empty.npz"
    np.savez(files["empty"])
    good = handmade_policy()
    files["nonfinite"] = folder / "nonfinite.npz"
    PolicyData(**{**good.__dict__, "actor": np.full_like(good.actor, np.nan)}).save(files["nonfinite"])
    files["wrong-n"] = folder / "wrong_n.npz"
    handmade_policy(n=12).save(files["wrong-n"])
    files["truncated"] = folder / "truncated.npz"
    good.save(folder / "good.npz")
    files["truncated"].write_bytes((folder / "good.npz").read_bytes()[:200])
    return files


def run_main(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


def assert_one_line(code, err, field):
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert field in lines[0], err
    assert "Traceback" not in err


def strip_timing(path: Path) -> list[list[str]]:
    """runs.csv as raw text fields, without the measured compute-time columns
    (:data:`studies.sweep.TIMING_COLUMNS`, documented as non-deterministic)."""
    rows = list(csv.reader(io.StringIO(path.read_text())))
    drop = [rows[0].index(c) for c in S.TIMING_COLUMNS]
    return [[v for i, v in enumerate(r) if i not in drop] for r in rows]


# ---------------------------------------------------------------------------- bad config files
#: (id, TOML text, field named in the message, controller).  Each is run through
#: ``workbench run --config`` and through the API (config.load + runner.build).
BAD_TOML = [
    ("nan-step", "[timing]\nstep = nan\n", "timing.step", "lqr"),
    ("inf-horizon", "[timing]\nhorizon = inf\n", "timing.horizon", "lqr"),
    ("nan-beta", "[attack]\nprobability = nan\n", "attack.probability", "lqr"),
    ("nan-in-beta-vector", "robots = 2\n[attack]\nprobability = [0.1, nan]\n", "attack.probability", "lqr"),
    ("beta-matrix", "[attack]\nprobability = [[0.1]]\n", "attack.probability", "lqr"),
    ("nan-spread", "[initial]\nspread = [nan, 0.0, 0.0, 0.0]\n", "initial.spread", "lqr"),
    ("short-spread", "[initial]\nspread = [1.0, 2.0]\n", "initial.spread", "lqr"),
    ("matrix-spread", "[initial]\nspread = [[1.0, 2.0], [3.0, 4.0]]\n", "initial.spread", "lqr"),
    ("inf-attack-bound", "[limits]\nattack_bound = [inf, 1.0]\n", "limits.attack_bound", "lqr"),
    ("defence-bound-shape", "[limits]\ndefence_bound = [1.0, 2.0, 3.0]\n", "limits.defence_bound", "lqr"),
    ("bound-is-table", "[limits]\nattack_bound = {a = 1}\n", "limits.attack_bound", "lqr"),
    ("negative-radius", "[reference]\nkind = \"circle\"\nradius = -1.0\n", "reference.radius", "lqr"),
    ("speed-string", "[reference]\nspeed = \"fast\"\n", "reference.speed", "lqr"),
    ("step-string", "[timing]\nstep = \"0.1\"\n", "timing.step", "lqr"),
    ("huge-duration", "[timing]\nduration = 1e300\n", "timing.duration", "lqr"),
    ("unreachable-graph", "robots = 3\n[graph]\npreset = \"custom\"\nadjacency = [[0, 1, 0], [1, 0, 0], [0, 0, 0]]\n"
                          "leader_access = [1, 0, 0]\n", "graph", "lqr"),
    ("ragged-adjacency", "[graph]\npreset = \"custom\"\nadjacency = [[0, 1], [1]]\nleader_access = [1, 0]\n",
     "graph.adjacency", "lqr"),
    ("adjacency-size", "robots = 3\n[graph]\npreset = \"custom\"\nadjacency = [[0, 1], [1, 0]]\nleader_access = [1, 0]\n",
     "graph.adjacency", "lqr"),
    ("custom-without-adjacency", "[graph]\npreset = \"custom\"\n", "graph.adjacency", "lqr"),
    ("preset-is-table", "[graph]\npreset = {a = 1}\n", "graph.preset", "lqr"),
    ("robots-bool", "robots = true\n", "robots", "lqr"),
    ("robots-string", "robots = \"2\"\n", "robots", "lqr"),
    ("robots-huge", "robots = 10000000\n", "robots", "lqr"),
    ("seed-negative", "seed = -1\n", "seed", "lqr"),
    ("seed-float", "seed = 1.5\n", "seed", "lqr"),
    ("metrics-nan", "[metrics]\niae_start = nan\n", "metrics.iae_start", "lqr"),
    ("metrics-unknown", "[metrics]\nbogus = 1\n", "metrics.bogus", "lqr"),
    ("metrics-not-table", "metrics = 3\n", "metrics", "lqr"),
    ("controller-not-table", "controller = 3\n", "controller", "lqr"),
    ("controller-unknown-option", "[controller.lqr]\nbogus = 1\n", "controller.lqr.bogus", "lqr"),
    ("drmpc-max-iter-0", "[controller.drmpc]\nmax_iter = 0\n", "controller.drmpc.max_iter", "drmpc"),
    ("dslc-eta-string", "[controller.dslc]\neta_c = \"big\"\n", "controller.dslc.eta_c", "dslc"),
    ("attack-policy-int", "[attack]\nmodel = \"learned\"\npolicy = 5\n", "attack.policy", "lqr"),
    ("attack-policy-missing", "[attack]\nmodel = \"learned\"\npolicy = \"/nonexistent/p.npz\"\n", "attack.policy", "lqr"),
    ("offsets-string", "[task]\noffsets = \"a\"\n", "task.offsets", "lqr"),
    ("eval-task-kind", "[task]\nkind = \"__import__('os').system('touch PWNED')\"\n", "task.kind", "lqr"),
    ("eval-robots", "robots = \"__import__('os').cpu_count()\"\n", "robots", "lqr"),
    ("duplicate-key", "robots = 2\nrobots = 3\n", "config", "lqr"),
    ("not-utf8", b"robots = \"\xff\xfe\"\n", "config", "lqr"),
    ("unknown-section", "[solver]\nname = \"ipopt\"\n", "solver", "lqr"),
]


@pytest.mark.parametrize("name,text,field,controller", BAD_TOML, ids=[c[0] for c in BAD_TOML])
def test_bad_config_file_cli_and_api(tmp_path, capsys, monkeypatch, name, text, field, controller):
    monkeypatch.chdir(tmp_path)                      # 'touch PWNED' would land here if evaluated
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    # API: ConfigError is both the documented type and a ValueError (or TypeError)
    with pytest.raises((ValueError, TypeError)) as info:
        runner.build(wb_config.load(cfg), controller)
    assert isinstance(info.value, ConfigError) and field in str(info.value) and "\n" not in str(info.value)
    # CLI, --out missing: exit 2, one line, nothing created
    short = [] if "duration" in name else ["--duration", "1"]   # (a flag would override the file)
    out = tmp_path / "never"
    code, err = run_main(capsys, ["run", "--config", str(cfg), "--controller", controller, *short,
                                  "--out", str(out), "--quiet", "--no-plot"])
    assert_one_line(code, err, field)
    assert not out.exists()
    # CLI, --out pre-existing with a file (--force: a foreign folder is taken): listing and bytes unchanged
    out.mkdir()
    (out / "keep.txt").write_text("results of yesterday\n")
    before = snapshot(out)
    code, err = run_main(capsys, ["run", "--config", str(cfg), "--controller", controller, *short,
                                  "--out", str(out), "--quiet", "--no-plot", "--force"])
    assert_one_line(code, err, field)
    assert snapshot(out) == before
    assert not (tmp_path / "PWNED").exists()


def test_config_directory_and_unreadable_file(tmp_path, capsys, monkeypatch):
    with pytest.raises(ConfigError, match="^config: cannot read"):
        wb_config.load(tmp_path)                                # a directory in place of the file
    cfg = tmp_path / "locked.toml"
    cfg.write_text("robots = 2\n")
    cfg.chmod(0)
    if os.geteuid() == 0:  # root reads a mode-000 file: make every read of it fail as it would for a user
        from pathlib import Path

        real_read, real_open, real_access = Path.read_bytes, Path.open, os.access

        def denied(path):
            raise PermissionError(13, "Permission denied", str(path))

        monkeypatch.setattr(Path, "read_bytes", lambda self: denied(self) if self == cfg else real_read(self))
        monkeypatch.setattr(Path, "open", lambda self, *a, **k: denied(self) if self == cfg else real_open(self, *a, **k))
        monkeypatch.setattr(os, "access", lambda path, mode, *a, **k: False if str(path) == str(cfg)
                            else real_access(path, mode, *a, **k))
    try:
        with pytest.raises(ConfigError, match="^config: cannot read"):
            wb_config.load(cfg)
        code, err = run_main(capsys, ["run", "--config", str(cfg), "--out", str(tmp_path / "o")])
        assert_one_line(code, err, "config")
        assert not (tmp_path / "o").exists()
    finally:
        cfg.chmod(0o600)


# ---------------------------------------------------------------------------- bad policy files
POLICY_CASES = ["garbage", "object", "npy", "missing", "empty", "nonfinite", "wrong-n", "truncated"]


@pytest.mark.parametrize("kind", POLICY_CASES)
def test_bad_policy_file_cli_and_api(tmp_path, capsys, kind):
    path = write_bad_policies(tmp_path / "pol")[kind]
    with pytest.raises(ConfigError, match="policy"):
        policy = load_policy(path)
        policy.check_compatible(Problem(robots=2).neighbourhood_dim)
    out = tmp_path / "never"
    code, err = run_main(capsys, ["run", "--controller", "dslc", "--policy", str(path), "--no-learn", "--duration", "1",
                                  "--out", str(out), "--quiet", "--no-plot"])
    assert_one_line(code, err, "policy")
    assert not out.exists()


# ---------------------------------------------------------------------------- bad command lines
def _cli_cases(tmp: Path):
    pol = write_bad_policies(tmp / "pol")
    nan_cfg = tmp / "nan.toml"
    nan_cfg.write_text("[timing]\nstep = nan\n")
    blocker = tmp / "blocker"
    blocker.write_text("a file in the way\n")
    port = closed_port()
    sweep = ["sweep", "--duration", "1", "--iae-start", "0", "--workers", "1", "--quiet"]
    return [
        ("sweep-range-reversed", [*sweep, "--beta", "1:0:0.1"], "--beta", None),
        ("sweep-range-zero-step", [*sweep, "--robots", "2:4:0"], "--robots", None),
        ("sweep-robots-reversed", [*sweep, "--robots", "3:2:1"], "--robots", None),
        ("sweep-robots-zero", [*sweep, "--robots", "0"], "--robots", None),
        ("sweep-seeds-zero", [*sweep, "--seeds", "0"], "--seeds", None),
        ("sweep-workers-zero", ["sweep", "--duration", "1", "--iae-start", "0", "--workers", "0", "--quiet"], "--workers", None),
        ("sweep-duplicate-controllers", [*sweep, "--controllers", "lqr,lqr"], "--controllers", None),
        ("sweep-unknown-controller", [*sweep, "--controllers", "lqr,pid"], "controller", None),
        ("sweep-unknown-attack", [*sweep, "--attack", "jamming"], "--attack", None),
        ("sweep-bad-attack-policy", [*sweep, "--attack", "learned", "--attack-policy", str(pol["garbage"])],
         "--attack-policy", None),
        ("sweep-nan-config", [*sweep, "--config", str(nan_cfg)], "timing.step", None),
        ("sweep-unreachable-scheduler", [*sweep, "--scheduler", f"tcp://127.0.0.1:{port}", "--scheduler-timeout", "1"],
         "--scheduler", None),
        ("sweep-malformed-scheduler", [*sweep, "--scheduler", "no-port-here"], "--scheduler", None),
        ("sweep-scheduler-timeout-zero", [*sweep, "--scheduler", f"tcp://127.0.0.1:{port}", "--scheduler-timeout", "0"],
         "--scheduler-timeout", None),
        ("sweep-out-is-file", [*sweep], "--out", blocker),
        ("sweep-out-under-file", [*sweep], "--out", blocker / "sub"),
        ("run-out-is-file", ["run", "--duration", "1", "--quiet"], "--out", blocker),
        ("train-out-is-directory", ["train", "--duration", "1", "--quiet"], "--out", tmp / "pol"),
        ("train-out-not-npz", ["train", "--duration", "1", "--quiet"], "--out", tmp / "policy.txt"),
        ("train-not-a-learner", ["train", "--controller", "lqr", "--duration", "1", "--quiet"], "--controller", None),
        ("lmi-range-reversed", ["lmi", "--beta", "1:0:0.1", "--quiet"], "--beta", tmp / "lmi.csv"),
        ("sweep-beta-nan", [*sweep, "--beta", "nan"], "--beta", None),
    ]


CLI_IDS = ["sweep-range-reversed", "sweep-range-zero-step", "sweep-robots-reversed", "sweep-robots-zero",
           "sweep-seeds-zero", "sweep-workers-zero", "sweep-duplicate-controllers", "sweep-unknown-controller",
           "sweep-unknown-attack", "sweep-bad-attack-policy", "sweep-nan-config", "sweep-unreachable-scheduler",
           "sweep-malformed-scheduler", "sweep-scheduler-timeout-zero", "sweep-out-is-file", "sweep-out-under-file",
           "run-out-is-file", "train-out-is-directory", "train-out-not-npz", "train-not-a-learner",
           "lmi-range-reversed", "sweep-beta-nan"]


#: Cases caught by click's own parameter types (Path(file_okay=False) and friends).


@pytest.mark.parametrize("name", CLI_IDS)
def test_bad_command_line(tmp_path, capsys, name):
    cases = {c[0]: c[1:] for c in _cli_cases(tmp_path)}
    assert sorted(cases) == sorted(CLI_IDS)
    argv, field, out = cases[name]
    out = out if out is not None else tmp_path / "never"
    before = snapshot(out)
    listing = sorted(p.name for p in tmp_path.iterdir())
    code, err = run_main(capsys, [*argv, "--out", str(out)])
    assert_one_line(code, err, field)
    assert snapshot(out) == before, name
    assert sorted(p.name for p in tmp_path.iterdir()) == listing, name


def test_unreachable_scheduler_leaves_no_trace_subprocess(tmp_path):
    """The reported bug: the sweep exited 2 but had already made OUT/cells and OUT/sweep.json."""
    out = tmp_path / "o"
    res = subprocess.run([sys.executable, "-m", "studies.cli", "sweep", "--scheduler", f"tcp://127.0.0.1:{closed_port()}",
                          "--scheduler-timeout", "1", "--duration", "1", "--iae-start", "0", "--out", str(out)],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "--scheduler" in res.stderr
    assert not out.exists()


# ---------------------------------------------------------------------------- faults
def test_ipopt_failure_is_recorded_and_the_run_continues(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("robots = 2\n[timing]\nduration = 0.25\n[controller.drmpc]\nmax_iter = 1\n")
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--controller", "drmpc", "--out", str(out), "--quiet", "--no-plot"]) == 0
    metrics = pd.read_csv(out / "metrics.csv")
    n = wb_config.load(cfg).problem.timing.n_control
    assert metrics.loc[0, "status"] == "ok"
    assert metrics.loc[0, "solver_failures"] == n * 2            # every local NLP of every robot
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "ok" and manifest["config"]["controller"]["drmpc"]["max_iter"] == 1
    traj = pd.read_csv(out / "trajectory.csv")
    assert np.isfinite(traj[["x1", "x2", "x3", "x4"]].to_numpy()).all()


def test_nonfinite_learner_update_marks_the_run_diverged(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("robots = 2\n[timing]\nduration = 2.0\n[attack]\nmodel = \"linear\"\nprobability = 0.5\n"
                   "[controller.dslc]\neta_c = 1e200\neta_s = 1e200\neta_a = 1e200\n")
    out = tmp_path / "run"
    with np.errstate(all="ignore"):
        assert main(["run", "--config", str(cfg), "--controller", "dslc", "--out", str(out), "--quiet", "--no-plot"]) == 0
    metrics = pd.read_csv(out / "metrics.csv")
    assert metrics.loc[0, "status"] == "diverged" and np.isfinite(metrics.loc[0, "diverged_at"])
    assert metrics.loc[0, "learner_nonfinite"] >= 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "diverged" and manifest["reason"]


def test_injected_nan_input_is_diverged_in_run_and_recorded_in_sweep(tmp_path):
    cfg = wb_config.from_dict({"robots": 2, "timing": {"duration": 1.0}})
    res = runner.run(cfg, "nan-at-3")
    assert res.trajectory.status == "diverged" and res.trajectory.reason == "controller output not finite"
    assert res.metrics.diverged_at == pytest.approx(2 * cfg.problem.timing.control_interval)
    sp = S.SweepSpec(controllers=("lqr", "nan-at-3"), robots=(2,), betas=(0.5,), seeds=2, attacks=("linear",),
                     config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.0}})
    out = S.run_sweep(sp, tmp_path / "s", workers=1, progress=False)
    frame = pd.read_csv(out.out / "runs.csv", keep_default_na=False)
    assert list(frame.status) == ["ok", "diverged", "ok", "diverged"]
    assert out.counts == {"ok": 2, "diverged": 2, "error": 0}


#: A sweep of 6 lqr cells, each long enough (t_sim = 6 s) that a kill lands between cells.
KILL_SWEEP = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0,0.5,1", "--seeds", "2", "--attack", "linear",
              "--duration", "6", "--workers", "1", "--quiet"]


def test_sigkill_mid_sweep_then_resume_gives_the_same_runs_csv(tmp_path, capsys):
    full = tmp_path / "full"
    assert main([*KILL_SWEEP, "--out", str(full)]) == 0
    total = len(list((full / "cells").glob("*.json")))
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "studies.cli", *KILL_SWEEP, "--out", str(cut)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list((cut / "cells").glob("*.json"))) >= 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    done = len(list((cut / "cells").glob("*.json")))
    assert 0 < done < total and not (cut / "runs.csv").exists()
    assert main([*KILL_SWEEP, "--out", str(cut), "--resume"]) == 0
    manifest = json.loads((cut / "manifest.json").read_text())
    assert manifest["ran_this_invocation"] == total - done
    # The deterministic columns are byte-identical; compute_ms_* are measured wall time.
    assert strip_timing(cut / "runs.csv") == strip_timing(full / "runs.csv")
    assert len(strip_timing(full / "runs.csv")) == total + 1


def test_killed_dask_worker_loses_no_cell(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    sp = S.SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.0, 0.5, 1.0), seeds=3, attacks=("linear",),
                     config={"timing": {"duration": 6.0}})
    ref = S.run_sweep(sp, tmp_path / "ref", workers=1, progress=False)
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        result, failure = {}, {}

        def target():
            try:
                result["r"] = S.run_sweep(sp, out, scheduler=cluster.scheduler_address, progress=False)
            except BaseException as exc:  # reported below
                failure["e"] = exc

        thread = threading.Thread(target=target)
        thread.start()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and thread.is_alive() and not list((out / "cells").glob("*.json")):
            time.sleep(0.02)
        pids = list(client.run(os.getpid).values())           # {worker address: pid}
        killed = len(list((out / "cells").glob("*.json")))
        os.kill(pids[0], signal.SIGKILL)
        thread.join(timeout=300)
    assert not failure, failure
    assert 0 < killed < len(S.plan(sp)), "the kill did not land mid-sweep"
    res = result["r"]
    assert len(res.rows) == len(S.plan(sp)) and res.counts["ok"] == len(S.plan(sp))
    assert strip_timing(out / "runs.csv") == strip_timing(ref.out / "runs.csv")


# ---------------------------------------------------------------------------- reproducibility
REPRO_TOML = """robots = 3
seed = 7
[graph]
preset = "ring"
[reference]
kind = "circle"
radius = 2.0
[attack]
model = "linear"
probability = 0.4
[timing]
duration = 3.0
"""


def test_run_is_byte_reproducible_and_the_manifest_reruns_it(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(REPRO_TOML)
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert main(["run", "--config", str(cfg), "--out", str(out), "--quiet", "--no-plot"]) == 0
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()
    ma, mb = (pd.read_csv(p / "metrics.csv").drop(columns=["compute_ms_median", "compute_ms_p90"]) for p in (a, b))
    pd.testing.assert_frame_equal(ma, mb)
    # Rerun from the manifest alone: its resolved config (every default filled in) and options.
    from workbench.io import NONFINITE, read_json

    manifest = read_json(a / "manifest.json", nonfinite=NONFINITE)   # strict JSON: null where inf was
    rerun_cfg = wb_config.from_dict(manifest["config"])
    assert rerun_cfg == wb_config.load(cfg)
    res = runner.run(rerun_cfg, manifest["controller"], manifest["controller_options"])
    metrics = pd.read_csv(a / "metrics.csv")
    for key, column in (("iae", "IAE"), ("itae", "ITAE"), ("jc", "Jc")):   # metrics.csv: runs.csv's names
        assert float(f"{getattr(res.metrics, key):.9g}") == metrics.loc[0, column]
    assert res.trajectory.status == manifest["status"]
    (tmp_path / "c2").mkdir()
    res.trajectory.to_csv(tmp_path / "c2" / "trajectory.csv")
    assert (tmp_path / "c2" / "trajectory.csv").read_bytes() == (a / "trajectory.csv").read_bytes()


def test_manifest_config_roundtrips_for_every_section():
    """to_dict -> JSON -> from_dict is the identity on a configuration touching every section."""
    data = {"robots": 3, "convention": "literal", "seed": 11,
            "graph": {"preset": "custom", "adjacency": [[0, 1, 0.5], [1, 0, 0], [0, 2, 0]], "leader_access": [1, 0.5, 0]},
            "reference": {"kind": "circle", "radius": 1.5}, "timing": {"step": 0.05, "horizon": 0.5, "duration": 2.0},
            "costs": {"preset": "consistent"}, "limits": {"attack_bound": [0.5, 0.5]},
            "attack": {"model": "signal", "probability": [0.1, 0.2, 0.3]}, "initial": {"spread": [0.2, 0.2, 0.1, 0.1]},
            "metrics": {"iae_start": 0.5}, "controller": {"dslc": {"eta_c": 0.01}}}
    cfg = wb_config.from_dict(data)
    again = wb_config.from_dict(json.loads(json.dumps(wb_config.to_dict(cfg), default=lambda o: o.tolist())))
    assert again == cfg


# ---------------------------------------------------------------------------- properties
@st.composite
def reachable_graphs(draw):
    """A random spanning tree grown from the leader (every robot has a path from it) plus
    random extra edges, with random positive weights; M in 1..8."""
    m = draw(st.integers(1, 8))
    adj = np.zeros((m, m))
    lead = np.zeros(m)
    weight = st.floats(0.25, 2.0)
    for i in range(m):
        parent = draw(st.integers(-1, i - 1))            # -1: the leader; else an earlier robot
        if parent < 0:
            lead[i] = draw(weight)
        else:
            adj[i, parent] = draw(weight)
    for i, j in draw(st.lists(st.tuples(st.integers(0, m - 1), st.integers(0, m - 1)), max_size=2 * m)):
        if i != j:
            adj[i, j] = draw(weight)
    return Graph(preset="custom", adjacency=tuple(map(tuple, adj)), leader_access=tuple(lead))


def _poses(problem, rng, t):
    q = desired_poses(problem.reference.sample(t).q, problem.coupling(t))
    return q + rng.uniform(-0.8, 0.8, size=q.shape)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=reachable_graphs(), seed=st.integers(0, 2**32 - 1), t=st.floats(0.0, 10.0),
       kind=st.sampled_from(["line", "circle"]))
def test_dynamics_match_finite_differences_on_random_graphs(graph, seed, t, kind):
    """f + g u of the CasADi model equals d/dt of the error map along the plant flow (central
    differences, h = 1e-6), for random reachable graphs and team sizes."""
    problem = Problem(robots=len(graph.leader_access), graph=graph, reference=Reference(kind=kind))
    rng = np.random.default_rng(seed)
    q = _poses(problem, rng, t)
    u = rng.uniform(-1.5, 1.5, size=(problem.robots, 2))
    c, ref = problem.coupling(t), problem.reference.sample(t)
    x = error_state(q, ref.q, c)
    rate = problem.model.xdot(c.gather(x), u, problem.model_parameters(t))
    h = 1e-6
    qdot = plant_rhs(q, ref.yaw_rate - u[:, 0], ref.acceleration - u[:, 1])
    qrdot = plant_rhs(ref.q[None], np.array([ref.yaw_rate]), np.array([ref.acceleration]))[0]
    fd = (error_state(q + h * qdot, ref.q + h * qrdot, c) - error_state(q - h * qdot, ref.q - h * qrdot, c)) / (2 * h)
    assert rate.shape == (problem.robots, 4)
    assert np.abs(rate - fd).max() <= 1e-6 * max(1.0, np.abs(fd).max())


@settings(max_examples=25, deadline=None)
@given(graph=reachable_graphs(), seed=st.integers(0, 2**32 - 1), phi=st.floats(-np.pi, np.pi),
       shift=st.tuples(st.floats(-5, 5), st.floats(-5, 5)))
def test_error_is_zero_in_formation_and_invariant_under_rigid_motion(graph, seed, phi, shift):
    problem = Problem(robots=len(graph.leader_access), graph=graph)
    rng = np.random.default_rng(seed)
    c, q_ref = problem.coupling(0.5), problem.reference.sample(0.5).q
    q_star = desired_poses(q_ref, c)
    assert np.abs(error_state(q_star, q_ref, c)).max() < 1e-12
    q = q_star + rng.uniform(-0.7, 0.7, size=q_star.shape)
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])

    def move(poses):
        out = np.array(poses, float, copy=True, ndmin=2)
        out[:, :2] = out[:, :2] @ rot.T + np.asarray(shift)
        out[:, 2] += phi
        return out

    moved = Coupling(c.neighbours, c.mask, c.weights, c.leader_weight, c.offsets @ rot.T, c.bias @ rot.T)
    assert np.allclose(error_state(q, q_ref, c), error_state(move(q), move(q_ref)[0], moved), atol=1e-10)


_SUBKEYS = sorted({f for cls in wb_config.SECTIONS.values() for f in cls.__dataclass_fields__} | {"bogus", "iae_start"})
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(), st.text(max_size=6),
                     st.sampled_from(["paper", "custom", "formation", "affine", "containment", "circle", "learned",
                                      "linear", "consistent", "ring", "literal", "__import__('os')"]))
_VALUES = st.recursive(_SCALARS, lambda ch: st.one_of(st.lists(ch, max_size=4),
                                                      st.dictionaries(st.sampled_from(_SUBKEYS), ch, max_size=3)),
                       max_leaves=10)
_DOCS = st.dictionaries(st.sampled_from([*wb_config.TOP_LEVEL, "junk"]),
                        st.one_of(st.dictionaries(st.sampled_from(_SUBKEYS), _VALUES, max_size=4), _VALUES), max_size=5)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_DOCS)
def test_config_loader_raises_only_config_errors(doc):
    """Random documents (random keys, nesting and values, NaN and inf included): the loader
    returns a RunConfig or raises ConfigError (a ValueError; ConfigTypeError also a TypeError)
    with a one-line message, never KeyError, AttributeError, IndexError, ..."""
    try:
        wb_config.from_dict(doc)
    except ConfigError as exc:
        assert "\n" not in str(exc) and exc.field


# ---------------------------------------------------------------------------- files
def test_interrupted_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    import workbench.io as wio

    target = tmp_path / "runs.csv"
    target.write_text("old,complete\n1,2\n")
    with pytest.raises(RuntimeError):
        wio.atomic_write(target, lambda fh: (fh.write(b"new,half"), (_ for _ in ()).throw(RuntimeError("disk full"))))
    assert target.read_text() == "old,complete\n1,2\n"
    monkeypatch.setattr(wio.os, "replace", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(OSError):
        atomic_write_text(target, "new,complete\n3,4\n")
    assert target.read_text() == "old,complete\n1,2\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs.csv"]


def test_policy_save_interrupted_mid_write_keeps_the_old_policy(tmp_path, monkeypatch):
    import workbench.io as wio

    path = tmp_path / "policy.npz"
    handmade_policy().save(path)
    before = path.read_bytes()

    def torn_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half an archive")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(wio.np, "savez", torn_savez)
    with pytest.raises(OSError):
        handmade_policy(robots=3).save(path)
    assert path.read_bytes() == before and load_policy(path).trained_robots == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.npz"]


def test_sweep_tables_rewrite_interrupted_keeps_the_old_runs_csv(tmp_path, monkeypatch):
    import workbench.io as wio

    sp = S.SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.5,), attacks=("linear",),
                     config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.0}})
    res = S.run_sweep(sp, tmp_path / "s", workers=1, progress=False)
    before = snapshot(res.out)
    real = wio.os.replace

    def failing(src, dst):
        if Path(dst).name == "runs.csv":
            raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(wio.os, "replace", failing)
    with pytest.raises(OSError):
        S.write_outputs([{**r, "IAE": 0.0} for r in res.rows], res.out)
    assert snapshot(res.out)["runs.csv"] == before["runs.csv"]
    assert not [p for p in res.out.rglob("*.tmp")]


class _Marker:
    """Unpickling this object would create a file: the proof that a load did not unpickle."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_policy_with_an_object_array_is_rejected_without_unpickling(tmp_path):
    marker = tmp_path / "unpickled"
    payload = handmade_policy()
    path = tmp_path / "evil.npz"
    arrays = {"format": np.array("dslc-policy/1"), "controller": np.array("dslc"), "task": np.array("formation"),
              "beta": payload.beta, "neighbourhood": np.array(8), "critic_features": np.array("quadratic"),
              "actor_features": np.array("tanh"), "attacker_features": np.array("tanh"), "critic": payload.critic,
              "actor": payload.actor, "meta": np.array("{}"),
              "attacker": np.array([_Marker(marker)], dtype=object)}
    np.savez(path, **arrays)
    assert b"unpickled" in path.read_bytes()                  # the pickle is really in the file
    with pytest.raises(ConfigError, match="policy"):
        load_policy(path)
    assert not marker.exists()
    with pytest.raises(Exception):                             # and it would have run under pickle
        pickle.loads(pickle.dumps(_Marker(tmp_path / "nodir" / "x")))
