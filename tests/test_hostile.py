"""Hostile input, second round (issue 16): one test per class of input that broke the promise
"one line naming the field, exit code 2, no traceback, nothing written, nothing lost".

Each CLI case checks the exit code, that stderr is exactly one line naming the field, that no
traceback is printed, and that a listing and checksum of the output tree are the same before and
after the command.
"""

from __future__ import annotations

import hashlib
import math
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from studies.cli import main
from workbench import Graph
from workbench.errors import ConfigError
from workbench.io import atomic_write_json, atomic_write_text

REPO = Path(__file__).resolve().parents[1]


def tree_digest(folder: Path) -> dict:
    """{relative path: sha256, '<dir>', '-> target' (symlinks) or '<special>'} of everything under
    ``folder``."""
    if not folder.exists():
        return {}
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(folder))] = f"-> {os.readlink(p)}"
        elif p.is_dir():
            out[str(p.relative_to(folder))] = "<dir>"
        elif p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[str(p.relative_to(folder))] = "<special>"
    return out


def cli(args, capsys) -> tuple[int, str]:
    code = main(args)
    err = capsys.readouterr().err
    return code, err


def assert_refused(args, field: str, tmp_path: Path, capsys) -> None:
    before = tree_digest(tmp_path)
    code, err = cli(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert field in lines[0], err
    assert "Traceback" not in err
    assert tree_digest(tmp_path) == before


# ---------------------------------------------------------------------------- class 2: parser limits
def test_deeply_nested_toml_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "deep.toml"
    cfg.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert_refused(["run", "--config", str(cfg), "--out", str(tmp_path / "out")], "config", tmp_path, capsys)


# ---------------------------------------------------------------------------- class 4: graphs
@pytest.mark.parametrize("adjacency, lead, field", [
    (((0, -1.0), (1.0, 0)), (1.0, 1.0), "graph.adjacency"),
    (((0, 1.0), (1.0, 0)), (1.0, -0.5), "graph.leader_access"),
])
def test_negative_graph_weights_are_refused(adjacency, lead, field, tmp_path, capsys):
    with pytest.raises(ConfigError, match=field):
        Graph(preset="custom", adjacency=adjacency, leader_access=lead)
    cfg = tmp_path / "g.toml"
    cfg.write_text(f"robots = 2\n[graph]\npreset = 'custom'\nadjacency = {[list(r) for r in adjacency]}\n"
                   f"leader_access = {list(lead)}\n")
    assert_refused(["run", "--config", str(cfg), "--out", str(tmp_path / "out")], field, tmp_path, capsys)


@pytest.mark.parametrize("adjacency, lead, field, words", [
    (((0, 1e300), (1.0, 0)), (1.0, 1.0), "graph.adjacency", "must be in [0.0001, 10000]"),
    (((0, 1.0), (1.0, 0)), (1e-300, 1.0), "graph.leader_access", "must be in [0.0001, 10000]"),
    (((0, 1e4), (1.0, 0)), (0.5, 1.0), "graph.adjacency", "a ratio of 2e+04; at most 10000"),
    (((0, 1.0), (1.0, 0)), (1e-4, 2.0), "graph.leader_access", "a ratio of 2e+04; at most 10000"),
])
def test_graph_weights_are_bounded(adjacency, lead, field, words, tmp_path, capsys):
    """Weights of any size reached the solvers (non-finite arrays at 1e300, a failed Riccati
    solve at 1e-300): every nonzero weight is in [1/MAX_GRAPH_WEIGHT, MAX_GRAPH_WEIGHT] and
    their ratio at most MAX_GRAPH_WEIGHT."""
    with pytest.raises(ConfigError, match=field) as exc:
        Graph(preset="custom", adjacency=adjacency, leader_access=lead)
    assert words in str(exc.value)
    cfg = tmp_path / "g.toml"
    cfg.write_text(f"robots = 2\n[graph]\npreset = 'custom'\nadjacency = {[list(r) for r in adjacency]}\n"
                   f"leader_access = {list(lead)}\n")
    assert_refused(["run", "--config", str(cfg), "--out", str(tmp_path / "out")], field, tmp_path, capsys)


@pytest.mark.parametrize("controller", ["lqr", "dslc", "drmpc"])
def test_graph_weights_at_the_bound_reach_a_verdict(controller):
    """At the bounds (largest weight, smallest weight, largest ratio) every back-end runs to a
    verdict (ok or diverged: a high-gain error may diverge at the sampling rate), no exception."""
    from solvers import make_controller
    from workbench import Problem, Timing, simulate
    from workbench.graph import MAX_GRAPH_WEIGHT as W

    for adjacency, lead in ((((0, W), (W, 0)), (W, W)), (((0, 1 / W), (1 / W, 0)), (1 / W, 1 / W)),
                            (((0, 1.0), (1.0, 0)), (1 / W, 1.0))):
        p = Problem(robots=2, graph=Graph(preset="custom", adjacency=adjacency, leader_access=lead),
                    timing=Timing(duration=0.2))
        assert simulate(p, make_controller(controller), np.random.default_rng(0)).status in ("ok", "diverged")


# ---------------------------------------------------------------------------- output permissions
def test_output_files_follow_the_umask(tmp_path):
    """Atomic writes go through mkstemp (0600); the result must look like a plain write."""
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        atomic_write_json(tmp_path / "b.json", {"a": 1})
        os.umask(0o077)
        atomic_write_text(tmp_path / "c.txt", "x")
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE((tmp_path / p).stat().st_mode)  # noqa: E731
    assert mode("a.txt") == 0o644
    assert mode("b.json") == 0o644
    assert mode("c.txt") == 0o600


# ---------------------------------------------------------------------------- class 6: unbounded work
@pytest.mark.parametrize("args, field", [
    (["run", "--robots", "200000"], "robots"),
    (["run", "--robots", "20000", "--duration", "1000"], "timing.duration"),
    (["bench", "--robots", "100000000"], "robots"),
    (["bench", "--robots", ",".join(str(m) for m in range(2, 1100))], "--robots"),
    (["bench", "--robots", "2,2"], "--robots"),
    (["bench", "--backends", "dslx"], "--backends"),
])
def test_work_is_bounded_before_anything_is_allocated(args, field, tmp_path, capsys):
    """A team or a run too large to record fails at construction, naming what to change."""
    assert_refused(args + ["--out", str(tmp_path / "out")], field, tmp_path, capsys)


def test_run_size_bound_is_the_recorded_arrays():
    from workbench import Problem, Timing
    from workbench.problem import MAX_RUN_BYTES

    p = Problem(robots=10, timing=Timing(duration=1.0))
    steps, m, n = p.timing.n_control + 1, p.robots, p.neighbourhood_dim
    assert p.run_bytes == 8 * steps * m * (4 + 4 + n + 2 + 2 + 1 + 1)
    # The largest duration that fits is accepted; twice it is not.
    per_second = p.run_bytes / (steps * p.timing.control_interval)
    fits = 0.9 * MAX_RUN_BYTES / per_second
    Problem(robots=10, timing=Timing(duration=fits))
    with pytest.raises(ConfigError, match="timing.duration"):
        Problem(robots=10, timing=Timing(duration=2.2 * fits))


# ---------------------------------------------------------------------------- helpers (round 2)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from robust_helpers import hostile_policies  # noqa: E402


def good_policy(robots=2, n=8, controller="dslc", role="learner", attacker=True):
    from workbench.policy import PolicyData

    rng = np.random.default_rng(3)
    wa = rng.normal(0, 0.1, (robots, n, 2)) if attacker else np.zeros((robots, n, 2))
    return PolicyData(controller, "formation", np.full(robots, 0.5), n, "quadratic", "tanh", "tanh",
                      np.zeros((robots, n * (n + 1) // 2)), np.zeros((robots, n, 2)), wa, {}, role)


def refused_everywhere(cases, tmp_path, capsys):
    """Run every (argv, field) of ``cases`` through assert_refused; the whole tree is compared."""
    for argv, field in cases:
        assert_refused(argv, field, tmp_path, capsys)


# ---------------------------------------------------------------------------- class 1: paths
def _path_cases(tmp_path: Path, bad: str) -> list:
    """Every path option of every command given ``bad``, with the field it must name."""
    cfg = tmp_path / "ok.toml"
    pol = tmp_path / "ok.npz"
    return [
        (["run", "--duration", "0.5", "--out", bad], "--out"),
        (["run", "--duration", "0.5", "--config", bad, "--out", str(tmp_path / "o")], "--config"),
        (["run", "--duration", "0.5", "--attack", "learned", "--attack-policy", bad, "--out", str(tmp_path / "o")],
         "--attack-policy"),
        (["run", "--controller", "dslc", "--policy", bad, "--duration", "0.5", "--out", str(tmp_path / "o")], "policy"),
        (["sweep", "--duration", "0.5", "--iae-start", "0", "--workers", "1", "--out", bad], "--out"),
        (["lmi", "--beta", "0.1", "--out", bad + ".json"], "--out"),
        (["lmi", "--beta", "0.1", "--config", bad, "--out", str(tmp_path / "P.json")], "--config"),
        (["train", "--duration", "0.5", "--out", bad + ".npz"], "--out"),
        (["train-attacker", "--against", "lqr", "--beta", "1", "--out", bad + ".npz"], "--out"),
        (["train-attacker", "--against", "dslc", "--beta", "1", "--policy", bad, "--out", str(pol)], "--policy"),
        (["bench", "--robots", "2", "--repeats", "1", "--out", bad], "--out"),
    ] if cfg else []


@pytest.mark.parametrize("kind", ["too-long", "loop", "under-a-file", "nul"])
def test_every_path_option_refuses_unusable_paths(kind, tmp_path, capsys):
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    (tmp_path / "afile").write_text("x\n")
    bad = {"too-long": str(tmp_path / ("n" * 300)), "loop": str(tmp_path / "loop" / "x"),
           "under-a-file": str(tmp_path / "afile" / "x"), "nul": str(tmp_path / "a\x00b")}[kind]
    refused_everywhere(_path_cases(tmp_path, bad), tmp_path, capsys)


def test_input_files_must_be_regular_files(tmp_path, capsys):
    os.mkfifo(tmp_path / "fifo")       # reading it would block for ever
    (tmp_path / "adir").mkdir()
    for bad in (str(tmp_path / "fifo"), "/dev/zero", str(tmp_path / "adir"), str(tmp_path / "missing.toml")):
        assert_refused(["run", "--config", bad, "--out", str(tmp_path / "o")], "--config", tmp_path, capsys)
        assert_refused(["run", "--attack", "learned", "--attack-policy", bad, "--out", str(tmp_path / "o")],
                       "--attack-policy", tmp_path, capsys)


def test_system_folders_are_refused_even_with_force(tmp_path, capsys):
    from studies.outputs import check_out_dir

    before = sorted(os.listdir("/"))
    for root in ("/", "/usr", "/tmp", os.path.expanduser("~")):
        code, err = cli(["run", "--duration", "0.5", "--quiet", "--no-plot", "--force", "--out", root], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and "--out" in err and "system folder" in err, err
    assert sorted(os.listdir("/")) == before
    with pytest.raises(ConfigError, match="--out: .*system folder"):
        check_out_dir("/etc/workbench-results")
    code, err = cli(["train", "--duration", "0.5", "--quiet", "--out", "/usr/policy.npz"], capsys)
    assert code == 2 and "--out" in err and "system folder" in err


def test_foreign_folder_needs_force_and_keeps_its_files(tmp_path, capsys):
    out = tmp_path / "results"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work\n")
    argv = ["run", "--duration", "0.5", "--quiet", "--no-plot", "--out", str(out)]
    assert_refused(argv, "--out", tmp_path, capsys)
    # --force: written beside the foreign file, which is kept byte for byte
    assert cli(argv + ["--force"], capsys)[0] == 0
    assert (out / "thesis.tex").read_text() == "years of work\n"
    assert (out / "manifest.json").exists()
    # a folder run made is run's own: a second run replaces its files without --force
    mine = tmp_path / "mine"
    assert cli(["run", "--duration", "0.5", "--quiet", "--no-plot", "--out", str(mine)], capsys)[0] == 0
    assert cli(["run", "--duration", "0.5", "--quiet", "--no-plot", "--seed", "3", "--out", str(mine)], capsys)[0] == 0
    # a sweep folder is not run's
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "manifest.json").write_text('{"command": "sweep"}\n')
    assert_refused(["run", "--duration", "0.5", "--out", str(sweep)], "--out", tmp_path, capsys)
    # a file that is not a policy is not overwritten by train unless --force
    victim = tmp_path / "data.npz"
    np.savez(victim, x=np.arange(3))
    assert_refused(["train", "--duration", "0.5", "--quiet", "--out", str(victim)], "--out", tmp_path, capsys)
    victim_json = tmp_path / "notes.json"
    victim_json.write_text('{"mine": true}\n')
    assert_refused(["lmi", "--beta", "0.1", "--quiet", "--out", str(victim_json)], "--out", tmp_path, capsys)


def test_permission_denied_is_one_line(tmp_path, capsys, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if os.geteuid() == 0:  # root ignores the mode: deny through os.access, which the checks consult
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda path, mode, *a, **k: False if str(path).startswith(str(locked))
                            else real_access(path, mode, *a, **k))
    try:
        assert_refused(["run", "--duration", "0.5", "--out", str(locked / "o")], "--out", tmp_path, capsys)
        assert_refused(["train", "--duration", "0.5", "--out", str(locked / "p.npz")], "--out", tmp_path, capsys)
    finally:
        locked.chmod(0o700)


# ---------------------------------------------------------------------------- class 3: policy files
HOSTILE = ["deflate", "huge-shape", "huge-robots", "huge-text", "lying-shape", "object", "complex", "missing-actor",
           "bad-header", "not-npy", "many-members", "nan-beta", "deep-meta", "meta-list", "neighbourhood-5",
           "neighbourhood-huge", "truncated", "empty-file"]


@pytest.mark.parametrize("kind", HOSTILE)
def test_hostile_policy_is_refused_on_every_route(kind, tmp_path, capsys):
    """--policy, --attack-policy (run and sweep), [controller.dslc] policy and [attack] policy
    all read through the one loader: one line naming the route, nothing written."""
    path = hostile_policies(tmp_path / "pol", good_policy())[kind]
    cfg_ctrl = tmp_path / "ctrl.toml"
    cfg_ctrl.write_text(f"[controller.dslc]\npolicy = '{path}'\nlearn = false\n")
    cfg_att = tmp_path / "att.toml"
    cfg_att.write_text(f"[attack]\nmodel = 'learned'\npolicy = '{path}'\nprobability = 1.0\n")
    out = str(tmp_path / "o")
    refused_everywhere([
        (["run", "--controller", "dslc", "--policy", str(path), "--no-learn", "--duration", "0.5", "--out", out], "policy"),
        (["run", "--attack", "learned", "--attack-policy", str(path), "--duration", "0.5", "--out", out], "--attack-policy"),
        (["run", "--controller", "dslc", "--config", str(cfg_ctrl), "--duration", "0.5", "--out", out],
         "controller.dslc.policy"),
        (["run", "--config", str(cfg_att), "--duration", "0.5", "--out", out], "attack.policy"),
        (["sweep", "--attack", "learned", "--attack-policy", str(path), "--beta", "1", "--duration", "0.5", "--iae-start", "0",
          "--workers", "1", "--out", out], "--attack-policy"),
        (["train-attacker", "--against", "dslc", "--policy", str(path), "--beta", "1", "--out",
          str(tmp_path / "A.npz")], "--policy"),
    ], tmp_path, capsys)


def test_policy_use_is_checked_and_legitimate_transfers_are_noted(tmp_path, capsys):
    from workbench import Problem
    from workbench.policy import check_policy_file

    attacker_only = tmp_path / "attacker.npz"
    good_policy(role="attacker").save(attacker_only)
    no_attacker = tmp_path / "drhrl.npz"
    good_policy(controller="drhrl", attacker=False).save(no_attacker)
    wide = tmp_path / "wide.npz"
    good_policy(n=12).save(wide)
    out = str(tmp_path / "o")
    refused_everywhere([
        (["run", "--controller", "dslc", "--policy", str(attacker_only), "--duration", "0.5", "--out", out], "policy"),
        (["run", "--attack", "learned", "--attack-policy", str(no_attacker), "--duration", "0.5", "--out", out],
         "--attack-policy"),
        (["run", "--attack", "learned", "--attack-policy", str(wide), "--duration", "0.5", "--out", out],
         "--attack-policy"),
    ], tmp_path, capsys)
    # trained at beta 0.5 on formation, used at beta 0.9 on formation by drhrl: noted, not refused
    ok = tmp_path / "ok.npz"
    good_policy().save(ok)
    from workbench import AttackSpec

    data, notes = check_policy_file(ok, Problem(robots=3, attack=AttackSpec(probability=0.9)), "learner", "--policy",
                                    controller="drhrl")
    assert data.trained_robots == 2
    assert notes == [f"--policy: {ok} was trained at beta 0.5, used at beta 0.9",
                     f"--policy: {ok} was trained by dslc, deployed by drhrl"]
    assert check_policy_file(ok, Problem(robots=2, attack=AttackSpec(probability=0.5)), "learner", "--policy",
                             controller="dslc")[1] == []
    code, err = cli(["run", "--attack", "learned", "--attack-policy", str(ok), "--beta", "0.9", "--duration", "0.5",
                     "--quiet", "--no-plot", "--out", out], capsys)
    assert code == 0
    assert err.strip().splitlines() == [f"note: --attack-policy: {ok} was trained at beta 0.5, used at beta 0.9"]


# ---------------------------------------------------------------------------- class 6: unbounded work
@pytest.mark.parametrize("args, field", [
    (["lmi", "--beta", "0:1:1e-9", "--out", "{tmp}/s.csv"], "--beta"),
    (["lmi", "--robots", "5000", "--beta", "0.1", "--out", "{tmp}/P.json"], "--robots"),
    (["lmi", "--beta", "0:1e308:1e-308", "--out", "{tmp}/s.csv"], "--beta"),
    (["sweep", "--beta", "0:1:1e-13", "--out", "{tmp}/o"], "--beta"),
    (["sweep", "--robots", "1:100000000000000:1", "--out", "{tmp}/o"], "--robots"),
    (["sweep", "--robots", "2," * 5000 + "3", "--out", "{tmp}/o"], "--robots"),
    (["sweep", "--attack-bound", "0.001:1000:0.001", "--out", "{tmp}/o"], "--attack-bound"),
])
def test_lists_and_ranges_are_bounded_before_any_work(args, field, tmp_path, capsys):
    assert_refused([a.replace("{tmp}", str(tmp_path)) for a in args], field, tmp_path, capsys)


def test_list_bounds_are_the_named_constants():
    from studies import flags as O

    assert len(O.parse_values(f"0:{O.MAX_LIST_VALUES - 1}:1", "--robots", integer=True)) == O.MAX_LIST_VALUES
    with pytest.raises(ConfigError, match=f"at most {O.MAX_LIST_VALUES}"):
        O.parse_values(f"0:{O.MAX_LIST_VALUES}:1", "--robots", integer=True)
    with pytest.raises(ConfigError, match=f"at most MAX_CELLS = {O.MAX_CELLS}"):
        O.check_cell_count({"--controllers": 10, "--seeds": O.MAX_CELLS // 10 + 1})
    assert O.check_cell_count({"--controllers": 10, "--seeds": O.MAX_CELLS // 10}) == O.MAX_CELLS
    with pytest.raises(ConfigError, match="--seeds"):
        O.check_seeds(O.MAX_SEEDS + 1)


# ---------------------------------------------------------------------------- class 7: duplicates
@pytest.mark.parametrize("args, field", [
    (["sweep", "--robots", "2,2"], "--robots"),
    (["sweep", "--beta", "0.5,0.5"], "--beta"),
    (["sweep", "--beta", "0.1,0.1000000001"], "--beta"),
    (["sweep", "--beta", "0,-0"], "--beta"),
    (["sweep", "--attack-bound", "1,1.0"], "--attack-bound"),
    (["sweep", "--controllers", "lqr,lqr"], "--controllers"),
    (["lmi", "--beta", "0.2,0.2"], "--beta"),
])
def test_a_value_given_twice_is_refused(args, field, tmp_path, capsys):
    suffix = ["--out", str(tmp_path / ("s.csv" if args[0] == "lmi" else "o"))]
    assert_refused(args + ["--duration", "0.5", "--iae-start", "0"] * (args[0] == "sweep") + suffix, field, tmp_path, capsys)


def test_minus_zero_is_zero_and_close_floats_are_one_value():
    from studies.flags import EQUAL_TOL, parse_values

    (zero,) = parse_values("-0", "--beta")
    assert zero == 0.0 and math.copysign(1.0, zero) == 1.0
    assert parse_values("0.1,0.1000001", "--beta") == (0.1, 0.1000001)     # 1e-7 apart: two values
    with pytest.raises(ConfigError):
        parse_values(f"0.1,{0.1 + EQUAL_TOL / 2}", "--beta")


# ---------------------------------------------------------------------------- did-you-mean
@pytest.mark.parametrize("args, field, hint", [
    (["run", "--task", "formaton"], "--task", "formation"),
    (["run", "--preset", "consistant"], "--preset", "consistent"),
    (["run", "--attack", "linaer"], "--attack", "linear"),
    (["run", "--reference", "circel"], "--reference", "circle"),
    (["lmi", "--formulation", "mean-sqare", "--beta", "0.1"], "--formulation", "mean-square"),
    (["lmi", "--route", "decomposd", "--beta", "0.1"], "--route", "decomposed"),
    (["sweep", "--task", "containmnt"], "--task", "containment"),
    (["train-attacker", "--against", "lqr", "--prediction", "fited"], "--prediction", "fitted"),
    (["study", "scalabilty"], "NAME", "scalability"),
    (["swep"], "command", "sweep"),
])
def test_misspelt_names_get_the_closest_name(args, field, hint, tmp_path, capsys):
    out = ["--out", str(tmp_path / ("P.json" if args[0] == "lmi" else "o.npz" if args[0] == "train-attacker" else "o"))]
    before = tree_digest(tmp_path)
    code, err = cli(args + (out if args[0] not in ("study", "swep") else []), capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert field in err and f"did you mean {hint!r}" in err, err
    assert tree_digest(tmp_path) == before


# ---------------------------------------------------------------------------- class 8 (shared part)
def test_no_command_writes_over_another_commands_manifest(tmp_path, capsys):
    """`sweep --resume` into a folder that `run` made would overwrite run's manifest.json."""
    out = tmp_path / "run-folder"
    assert cli(["run", "--duration", "0.5", "--quiet", "--no-plot", "--out", str(out)], capsys)[0] == 0
    assert_refused(["sweep", "--resume", "--duration", "0.5", "--iae-start", "0", "--workers", "1", "--quiet", "--out", str(out)], "--out",
                   tmp_path, capsys)
    assert_refused(["bench", "--robots", "2", "--repeats", "1", "--out", str(out)], "--out", tmp_path, capsys)


# ---------------------------------------------------------------------------- the Python API: life cycle
@pytest.mark.parametrize("name", ["lqr", "dslc", "drhrl", "frozen", "drmpc"])
def test_act_before_reset_names_what_to_call(name):
    """act() before reset() was an AttributeError from inside the back-end; it is a RuntimeError
    naming reset(problem, rng), as feedback() is where it needs the state reset builds, and a
    running controller is unaffected (a guard is gone after its first call that succeeds)."""
    from solvers import make_controller
    from workbench import Problem, Timing, simulate
    from workbench.controller import Observation

    p = Problem(robots=2, timing=Timing(duration=0.1))
    x = np.zeros((2, 4))
    c0 = p.coupling(0.0)
    obs = Observation(0.0, 0, x, c0.gather(x), p.model_parameters(0.0), c0, p.beta)
    c = make_controller(name)
    with pytest.raises(RuntimeError, match=r"act\(\) failed .*: call reset\(problem, rng\) before act\(\)"):
        c.act(obs)
    try:
        assert c.feedback(obs) is None          # no law to give (a learner while learning, MPC)
    except RuntimeError as exc:
        assert "call reset(problem, rng) before" in str(exc)
    traj = simulate(p, c, np.random.default_rng(0))
    assert traj.status == "ok" and "act" not in vars(c)  # the first call that succeeded removed the guard


def test_act_set_by_the_caller_is_kept():
    """A warning a back-end's reset gives points at the caller of reset (no wrapper frame in
    between), and an act the caller set on the instance is never removed."""
    import warnings as w

    from solvers import make_controller
    from workbench import Problem
    from workbench.controller import Controller

    class Warns(Controller):
        def reset(self, problem, rng):
            w.warn("from reset", RuntimeWarning, stacklevel=2)

        def act(self, obs):
            return None

    with pytest.warns(RuntimeWarning, match="from reset") as rec:
        Warns().reset(Problem(robots=2), np.random.default_rng(0))
    assert rec[0].filename == __file__

    c = make_controller("lqr")
    mine = lambda obs: None  # noqa: E731
    c.act = mine
    c.reset(Problem(robots=2), np.random.default_rng(0))
    c.act(None)
    assert c.act is mine


# ---------------------------------------------------------------------------- faults of the file system and the environment
def _no_temporary_files(folder: Path) -> None:
    assert not [p for p in folder.rglob(".*.tmp")], "a temporary file was left behind"


def _one_line(err: str, *words) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], err


def _full_disk(monkeypatch, after: int = 0):
    """Every atomic write after the first ``after`` fails with ENOSPC when it syncs (as a full
    disk fails a write or its flush)."""
    import errno

    from workbench import io as wio

    real, count = wio.os.fsync, [0]

    def fsync(fd):
        count[0] += 1
        if count[0] > after:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(wio.os, "fsync", fsync)


@pytest.mark.parametrize("args, name", [
    (["run", "--controller", "lqr", "--robots", "2", "--duration", "1.5", "--no-plot"], "out"),
    (["train", "--controller", "dslc", "--robots", "2", "--duration", "0.5", "--episodes", "1"], "policy.npz"),
    (["lmi", "--robots", "2", "--beta", "0.1", "--preset", "consistent"], "P.json"),
    (["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0", "--seeds", "1", "--attack", "linear",
      "--duration", "1.5", "--workers", "1", "--quiet"], "out"),
])
def test_full_disk_under_out_is_one_line(args, name, tmp_path, capsys, monkeypatch):
    """A full disk under --out: one line naming the file and the cause, exit 1, no temporary
    file left, no file half-written (every write is atomic)."""
    out = tmp_path / name
    _full_disk(monkeypatch)
    code, err = cli([*args, "--out", str(out)], capsys)
    assert code == 1, err
    _one_line(err, "error: cannot write", str(tmp_path), "no space left on device")
    _no_temporary_files(tmp_path)


def test_sweep_with_a_full_disk_midway_keeps_its_whole_cells(tmp_path, capsys, monkeypatch):
    """The disk fills after the first cell: the cells written are whole (a resume reads them),
    the rest is one line; --resume with space again finishes the sweep."""
    args = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0,0.5", "--seeds", "1", "--attack", "linear",
            "--duration", "1.5", "--workers", "1", "--quiet", "--out", str(tmp_path / "s")]
    _full_disk(monkeypatch, after=2)
    code, err = cli(args, capsys)
    assert code == 1 and "no space left on device" in err.strip().splitlines()[-1], err
    _no_temporary_files(tmp_path)
    monkeypatch.undo()
    assert main([*args, "--resume"]) == 0


def _workbench(args, tmp_path, *, env=None, cwd=None, preexec=None, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
               **kw):
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "studies.cli", *args], cwd=cwd or tmp_path, env=full_env,
                          preexec_fn=preexec, stdout=stdout, stderr=stderr, text=True, timeout=300, **kw)


RUN = ["run", "--controller", "lqr", "--robots", "2", "--duration", "1.5"]


def test_file_size_limit_is_one_line(tmp_path):
    """ulimit -f: the write that crosses it fails with EFBIG (Python ignores SIGXFSZ)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))

    done = _workbench([*RUN, "--no-plot", "--out", str(tmp_path / "r")], tmp_path, preexec=limit)
    assert done.returncode == 1, done.stderr
    _one_line(done.stderr, "cannot write", "file size limit reached (ulimit -f)")
    _no_temporary_files(tmp_path)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_stdout_on_dev_full_is_one_line(tmp_path):
    with open("/dev/full", "w") as full:
        done = _workbench(["controllers"], tmp_path, stdout=full)
    assert done.returncode == 1
    _one_line(done.stderr, "cannot write to standard output: no space left on device")


def test_closed_stderr_still_runs(tmp_path):
    """stderr closed (2>&-): the run goes on and reports on stdout (it exited 1 silently), and
    nothing meant for stderr lands in an output file (descriptor 2 is /dev/null)."""
    out = tmp_path / "r"
    done = _workbench([*RUN, "--out", str(out)], tmp_path, stderr=None, pass_fds=(),
                      preexec=lambda: os.close(2))
    assert done.returncode == 0 and "lqr: status ok" in done.stdout
    assert {"manifest.json", "metrics.csv", "trajectory.csv", "trajectory.png", "signals.png"} <= {
        p.name for p in out.iterdir()}
    from workbench.io import read_json
    read_json(out / "manifest.json")


def test_garbage_mplbackend_falls_back_to_agg(tmp_path):
    out = tmp_path / "r"
    done = _workbench([*RUN, "--out", str(out)], tmp_path, env={"MPLBACKEND": "garbage"})
    assert done.returncode == 0, done.stderr
    assert "warning: MPLBACKEND='garbage' is not a matplotlib backend; figures use Agg" in done.stderr
    assert "Traceback" not in done.stderr and (out / "trajectory.png").stat().st_size > 0


def test_deleted_working_directory_is_one_line(tmp_path):
    gone = tmp_path / "gone"
    gone.mkdir()

    def leave():
        os.chdir(gone)
        os.rmdir(gone)

    done = _workbench([*RUN, "--out", "r"], tmp_path, cwd=tmp_path, preexec=leave)
    assert done.returncode == 1
    _one_line(done.stderr, "working directory")


def test_working_directory_deleted_during_the_command_is_one_line(tmp_path, capsys, monkeypatch):
    """The folder the command writes into vanishes under it (its working directory deleted
    with a relative --out): one line naming the file, the cause and nothing else."""
    from workbench import io as wio

    real = wio.tempfile.mkstemp

    def vanished(*a, **k):
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr(wio.tempfile, "mkstemp", vanished)
    code, err = cli([*RUN, "--no-plot", "--out", str(tmp_path / "r")], capsys)
    assert code == 1
    _one_line(err, "cannot write", "its folder no longer exists")
    monkeypatch.setattr(wio.tempfile, "mkstemp", real)


def test_lost_dask_scheduler_says_resume_finishes_the_sweep(tmp_path, capsys, monkeypatch):
    """The scheduler goes away after the first cell: one line saying --resume finishes the sweep
    (the finished cell is kept), and the resume does."""
    distributed = pytest.importorskip("distributed")
    from studies.sweep import driver, executors

    class Client:
        def close(self):
            pass

    def lost(jobs, client):
        yield executors.execute(jobs[0])
        raise distributed.client.FutureCancelledError(jobs[1]["key"], "scheduler-connection-lost")

    monkeypatch.setattr(driver, "connect", lambda *a, **k: Client())
    monkeypatch.setattr(executors, "_dask", lost)
    args = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0,0.5", "--seeds", "1", "--attack", "linear",
            "--duration", "1.5", "--quiet", "--out", str(tmp_path / "s")]
    code, err = cli([*args, "--scheduler", "tcp://127.0.0.1:1"], capsys)
    assert code == 1
    last = err.strip().splitlines()[-1]
    assert "Dask scheduler (tcp://127.0.0.1:1) was lost" in last and "--resume" in last and "Traceback" not in err
    assert len(list((tmp_path / "s" / "cells").glob("*.json"))) == 1
    monkeypatch.undo()
    assert main([*args, "--workers", "1", "--resume"]) == 0


# ---------------------------------------------------------------------------- a newcomer's first steps
NEW_SWEEP = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0.3", "--seeds", "2", "--attack", "linear",
             "--duration", "0.5", "--workers", "1", "--quiet"]


def test_finished_sweep_run_again_reprints_and_writes_nothing(tmp_path, capsys):
    """The same sweep run again into its own folder, finished, exits 0 with the same table on
    stdout and leaves every byte as it was; with one cell gone (unfinished) it still asks for
    --resume, and --resume then finishes it."""
    out = tmp_path / "s"
    assert main([*NEW_SWEEP, "--out", str(out)]) == 0
    first = capsys.readouterr().out
    before = tree_digest(out)
    assert main([*NEW_SWEEP, "--out", str(out)]) == 0
    again = capsys.readouterr()
    assert again.out == first.replace("; 2 run now", "; 0 run now") and "finished" in again.err
    assert tree_digest(out) == before
    next(iter(sorted((out / "cells").iterdir()))).unlink()
    assert_refused([*NEW_SWEEP, "--out", str(out)], "--resume", tmp_path, capsys)
    assert main([*NEW_SWEEP, "--out", str(out), "--resume"]) == 0


def test_finished_sweep_other_settings_is_still_refused(tmp_path, capsys):
    """Finished is a property of *this* sweep: another seed count into the folder is refused."""
    out = tmp_path / "s"
    assert main([*NEW_SWEEP, "--out", str(out)]) == 0
    capsys.readouterr()
    argv = list(NEW_SWEEP)
    argv[argv.index("--seeds") + 1] = "3"
    assert_refused([*argv, "--out", str(out)], "--out", tmp_path, capsys)


@pytest.mark.slow
def test_finished_study_run_again_reprints_its_table(tmp_path, capsys):
    """The README's main job run twice: the second exits 0, prints the same table, writes nothing."""
    argv = ["study", "table-performance", "--quick", "--controllers", "lqr", "--attack", "linear", "--workers", "1",
            "--quiet", "--out", str(tmp_path / "first-study")]
    assert main(argv) == 0
    first = capsys.readouterr().out
    before = tree_digest(tmp_path)
    assert main(argv) == 0
    assert capsys.readouterr().out == first
    assert tree_digest(tmp_path) == before


def test_iae_window_is_one_default_and_run_takes_the_flag(tmp_path, capsys):
    """Every command integrates the IAE from the one default, MetricSettings.iae_start = 0 (the
    paper's formula); ``run --iae-start 1`` integrates the same trajectory from 1 s: ITAE and
    J_c (from 0 whatever the window) are equal, the IAE smaller by the positive integral over
    [0, 1 s]."""
    import pandas as pd

    from studies.sweep import iae_start
    from workbench import MetricSettings

    assert MetricSettings().iae_start == 0.0 and iae_start(S_spec()) == 0.0
    base = ["run", "--controller", "lqr", "--attack", "linear", "--duration", "3", "--no-plot", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--iae-start", "1", "--out", str(tmp_path / "b")]) == 0
    a = pd.read_csv(tmp_path / "a" / "metrics.csv").iloc[0]
    b = pd.read_csv(tmp_path / "b" / "metrics.csv").iloc[0]
    assert a.ITAE == b.ITAE and a.Jc == b.Jc and a.IAE > b.IAE > 0
    for command in ("run", "train", "train-attacker"):
        code = main([command, "--help"])
        assert code == 0 and "--iae-start" in capsys.readouterr().out
    assert_refused([*base, "--iae-start", "5", "--out", str(tmp_path / "c")], "--iae-start", tmp_path, capsys)


def S_spec():
    from studies.sweep import SweepSpec

    return SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.5,), seeds=1, attacks=("linear",))


def test_study_attack_help_lists_the_models(capsys):
    from studies.sweep import ATTACKS

    assert main(["study", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"comma list of {', '.join(ATTACKS)}" in text


def test_metrics_csv_is_runs_csv_columns_then_counters(tmp_path, capsys):
    """What the README says: metrics.csv holds runs.csv's columns in their order, then the
    back-end's own counters."""
    import pandas as pd

    assert main(["run", "--controller", "dslc", "--robots", "2", "--duration", "0.5", "--no-plot", "--quiet",
                 "--out", str(tmp_path / "r")]) == 0
    assert main([*NEW_SWEEP, "--controllers", "dslc", "--seeds", "1", "--out", str(tmp_path / "s")]) == 0
    metrics = list(pd.read_csv(tmp_path / "r" / "metrics.csv").columns)
    runs = list(pd.read_csv(tmp_path / "s" / "runs.csv").columns)
    assert metrics[:len(runs)] == runs and len(metrics) > len(runs)


# ---------------------------------------------------------------------------- one controller, one thread
def test_controller_in_a_run_is_refused_to_a_second_thread():
    """A controller object carries its run's state, so a second thread's run of the same object
    is refused (RuntimeError naming the rule) while the first is in progress; the first run is
    unharmed and equals a run of a fresh controller (bit-identical on one machine); once it
    ended, the object runs again, and runs nested in one thread are allowed."""
    import threading

    from solvers import make_controller
    from workbench import Problem, Timing, simulate
    from workbench.controller import claimed

    p = Problem(robots=2, timing=Timing(duration=0.5))
    inside, release = threading.Event(), threading.Event()
    shared = make_controller("lqr")
    act = type(shared).act

    def slow_act(obs):
        inside.set()
        release.wait(10)
        return act(shared, obs)

    shared.act = slow_act
    result = {}
    worker = threading.Thread(target=lambda: result.update(t=simulate(p, shared, np.random.default_rng(3))))
    worker.start()
    assert inside.wait(10)
    with pytest.raises(RuntimeError, match="already in a run in another thread"):
        simulate(p, shared, np.random.default_rng(3))
    release.set()
    worker.join(10)
    fresh = simulate(p, make_controller("lqr"), np.random.default_rng(3))
    np.testing.assert_array_equal(result["t"].x, fresh.x)
    del shared.act
    np.testing.assert_array_equal(simulate(p, shared, np.random.default_rng(3)).x, fresh.x)
    with claimed(shared), claimed(shared):
        pass


# ---------------------------------------------------------------------------- probe round 3: fixed classes
def test_control_characters_in_a_path_keep_the_error_one_line(tmp_path, capsys):
    """A path holding a newline (or other control character) is escaped in the error line, so
    the message stays one line and names the path unambiguously."""
    for name in ("a\nb.toml", "a\rb.toml", "a\x1bb.toml"):
        code, err = cli(["run", "--controller", "lqr", "--config", str(tmp_path / name), "--out",
                         str(tmp_path / "o")], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and "--config" in err, err
        assert repr(name)[1:-1].split(".")[0] in err
    assert not (tmp_path / "o").exists()


def test_attack_policy_must_be_a_path():
    from pathlib import PurePath

    from workbench import AttackSpec

    for bad in (3, 2.5, ["p.npz"], b"p.npz"):
        with pytest.raises(TypeError, match="attack.policy: must be a path"):
            AttackSpec(model="learned", policy=bad)
    assert AttackSpec(model="learned", policy=PurePath("p.npz")).policy == PurePath("p.npz")


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_mid_command_is_one_line_nonzero_and_nothing_torn(sig, tmp_path):
    """SIGTERM (like Ctrl-C) mid-sweep: exit non-zero, one line besides the sweep's log, every
    file in --out whole (JSON parses, no temporary file left), and --resume finishes it."""
    import json
    import re
    import signal as sg
    import time

    out = tmp_path / "o"
    argv = [sys.executable, "-m", "studies.cli", "sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0:1:0.1",
            "--seeds", "3", "--duration", "2", "--workers", "1", "--quiet", "--out", str(out)]
    p = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "cells").is_dir() or not any((out / "cells").iterdir()):
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)
    p.send_signal(getattr(sg, sig))
    _, err = p.communicate(timeout=120)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()
             and not re.match(r"^\[\d+/\d+\] |^\d+/\d+ cells already done", ln)]
    assert p.returncode not in (0, None) and p.returncode > 0 and len(lines) == 1 and "Traceback" not in err, err
    for f in out.rglob("*"):
        assert ".tmp" not in f.name and not f.name.startswith(".")
        if f.suffix == ".json":
            json.loads(f.read_text())
    assert subprocess.run([*argv, "--resume"], cwd=REPO, capture_output=True).returncode == 0
