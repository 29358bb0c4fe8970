"""Each input rule lives in one place, the engine knows no CLI, and a sweep reads each policy once.

The properties (issue 26, items 1 and 2):

* the shared bounds are one object each (``workbench.validation``), and every place that takes a
  beta, a team size or a seed refuses and accepts the same values;
* a constructor's error names its field; a command names the flag the user typed, the field
  kept in the line (``flags.FLAG_FIELDS``);
* the modules of the ground floor and of the sweep engine import nothing above them, and no
  two of them import each other;
* the learned attack's policy is read and checked once, in the driver; a worker builds the
  attack from the checked data and reads no file.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path

import click
import numpy as np
import pytest

from studies import flags as O
from studies import sweep as S
from studies.sweep import jobs
from workbench import AttackSpec, Problem
from workbench import validation as V
from workbench.errors import ConfigError
from workbench.metrics import MetricSettings, iae_window_limit
from workbench.policy import PolicyData
from workbench.problem import MAX_ROBOTS, Timing

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- one rule, one place
def test_the_shared_bounds_are_one_object_each():
    assert MAX_ROBOTS is V.MAX_ROBOTS
    assert O.MAX_SEEDS is V.MAX_SEEDS and O.MAX_CELLS is V.MAX_CELLS and S.MAX_CELLS is V.MAX_CELLS
    assert V.MAX_SEED == 2**63 - 1   # a TOML integer is a signed 64-bit one


BAD_BETAS = [-0.1, 1.5, math.nan, math.inf, "0.5", True, [0.2, 2.0], [0.2, "x"], []]
GOOD_BETAS = [0.0, 1.0, 0.5, 1, (0.1, 0.9), [0.0, 1.0]]


@pytest.mark.parametrize("beta", BAD_BETAS, ids=repr)
def test_every_route_refuses_the_same_betas(beta):
    """The attack's rule, applied by the attack settings, the sweep's grid and the bench."""
    with pytest.raises(ConfigError, match=r"^attack\.probability: "):
        AttackSpec(probability=beta)
    with pytest.raises(ConfigError, match=r"^--beta: "):
        S.SweepSpec(betas=(beta,), robots=(None,))
    with pytest.raises(ConfigError, match=r"^x: "):
        V.probability("x", beta)


@pytest.mark.parametrize("beta", GOOD_BETAS, ids=repr)
def test_every_route_accepts_the_same_betas(beta):
    assert AttackSpec(probability=beta).probability == V.probability("x", beta)
    S.SweepSpec(betas=(tuple(beta) if isinstance(beta, list) else beta,), robots=(None,))


def test_a_beta_vector_is_counted_before_it_is_converted():
    too_long = ["not a number"] * (MAX_ROBOTS + 1)   # the count is the first complaint, not the text
    for make, field in ((lambda: AttackSpec(probability=too_long), "attack.probability"),
                        (lambda: S.SweepSpec(betas=(tuple(too_long),), robots=(None,)), "--beta")):
        with pytest.raises(ConfigError, match=rf"^{field}: .*at most {MAX_ROBOTS} \(MAX_ROBOTS\)"):
            make()


@pytest.mark.parametrize("m", [0, MAX_ROBOTS + 1])
def test_every_route_bounds_the_team_alike(m):
    with pytest.raises(ConfigError, match=rf"^robots: must be an integer in \[1, {MAX_ROBOTS}\]"):
        Problem(robots=m)
    with pytest.raises(ConfigError, match=rf"^--robots: must be an integer in \[1, {MAX_ROBOTS}\]"):
        S.SweepSpec(robots=(m,))
    Problem(robots=3)


def test_the_seed_bound_is_the_same_for_the_config_and_the_sweep():
    from workbench.config import from_dict

    assert from_dict({"seed": V.MAX_SEED}).seed == V.MAX_SEED
    assert S.SweepSpec(base_seed=V.MAX_SEED).base_seed == V.MAX_SEED
    with pytest.raises(ConfigError, match=r"^seed: "):
        from_dict({"seed": V.MAX_SEED + 1})
    with pytest.raises(ConfigError, match=r"^--seed: "):
        S.SweepSpec(base_seed=V.MAX_SEED + 1)


@pytest.mark.parametrize("duration", [0.05, 0.5, 1.0, 20.0])
def test_the_iae_window_has_one_limit(duration):
    """The limit is the start of the last control interval: (n_control - 1) t_c; the sweep and the
    commands refuse just above it and accept it."""
    timing = Timing(duration=duration)
    limit = iae_window_limit(timing)
    assert limit == pytest.approx((timing.n_control - 1) * timing.control_interval, abs=1e-12)
    MetricSettings(iae_start=limit).check_window(timing)
    O.check_iae_window(limit, timing)
    config = {"timing": {"duration": duration}}
    S.SweepSpec(config={**config, "metrics": {"iae_start": limit}})
    above = limit + 1e-6
    with pytest.raises(ConfigError, match=r"^metrics\.iae_start: must be <= "):
        MetricSettings(iae_start=above).check_window(timing)
    with pytest.raises(ConfigError, match=r"^--iae-start: must be <= "):
        O.check_iae_window(above, timing, iae_field="--iae-start")
    with pytest.raises(ConfigError, match=r"^metrics\.iae_start: must be <= "):
        S.SweepSpec(config={**config, "metrics": {"iae_start": above}})


# ---------------------------------------------------------------------------- the flag in the line
@pytest.mark.parametrize("flags, flag, field", [
    (dict(beta=1.5), "--beta", "attack.probability"),
    (dict(robots=0), "--robots", "robots"),
    (dict(seed=-1), "--seed", "seed"),
    (dict(duration=-1.0), "--duration", "timing.duration"),
])
def test_a_flag_names_itself_and_the_field(flags, flag, field):
    with pytest.raises(ConfigError) as err:
        O.load_config(None, evaluates=False, **flags)
    assert err.value.field == flag and err.value.reason.endswith(f"({field})")
    assert "\n" not in str(err.value)


def test_a_value_from_the_file_names_the_key(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[attack]\nprobability = 1.5\n")
    with pytest.raises(ConfigError, match=r"^attack\.probability: must be in"):
        O.load_config(str(cfg), evaluates=False)
    cfg.write_text("robots = 0\n")
    with pytest.raises(ConfigError, match=r"^robots: must be an integer"):
        O.load_config(str(cfg), evaluates=False)
    with pytest.raises(ConfigError, match=r"^--robots: must be an integer.*\(robots\)$"):   # the flag overrides
        O.load_config(str(cfg), evaluates=False, robots=-1)


def test_sweep_declares_the_problem_flags_once():
    """The sweep's --robot, --task, --preset, --reference, --duration, --config, --attack-policy and
    --seed are the problem's declarations (their types and choices), not copies."""
    params = {p.name: p for p in S.sweep.params}
    for name, (decls, kwargs) in O.PROBLEM_FLAGS.items():
        if name in ("robots", "beta", "attack"):   # the sweep takes lists of these
            continue
        param = params[decls[-1].lstrip("-").replace("-", "_") if len(decls) == 1 else decls[1]]
        assert param.type is click.types.convert_type(kwargs["type"]), name   # the same object (FLOAT for float)


# ---------------------------------------------------------------------------- imports
def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or in a function (relative ones resolved)."""
    rel = path.relative_to(ROOT).with_suffix("")
    package = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


ENGINE = ["studies/sweep/spec.py", "studies/sweep/cells.py", "studies/sweep/jobs.py", "studies/sweep/executors.py",
          "studies/sweep/checks.py", "studies/runner.py"]
CLI = ("studies.flags", "studies.outputs", "studies.cli", "studies.named", "studies.catalogue", "studies.sweep.command")


@pytest.mark.parametrize("path", ENGINE)
def test_the_sweep_engine_imports_no_cli_module(path):
    bad = {m for m in _imports(ROOT / path) if m.startswith(CLI) or m.endswith("_command")}
    assert not bad, bad


def test_no_cycle_between_the_spec_and_the_cells():
    assert not any(m.startswith("studies.sweep.cells") for m in _imports(ROOT / "studies/sweep/spec.py"))


@pytest.mark.parametrize("path", ["workbench/attacks.py", "workbench/policy.py", "workbench/validation.py",
                                  "workbench/errors.py", "workbench/metrics.py"])
def test_the_settings_below_the_problem_do_not_import_it(path):
    """problem -> attacks -> policy -> problem was a cycle (MAX_ROBOTS tied it)."""
    assert "workbench.problem" not in _imports(ROOT / path)


# ---------------------------------------------------------------------------- checked once
def _attacker(path) -> str:
    n = 8   # one neighbour slot of the unicycle: x_N has 2 x 4 entries
    PolicyData("dslc", "formation", np.full(2, 0.5), n, "quadratic", "tanh", "tanh", np.zeros((2, n * (n + 1) // 2)),
               np.zeros((2, n, 2)), np.full((2, n, 2), 0.05), {}).save(path)
    return str(path)


def test_a_sweep_reads_the_attack_policy_once_and_workers_read_none(tmp_path, monkeypatch):
    """The checks and the jobs share one read (jobs.checked_policy); a cell's job carries the
    checked data, from which the worker builds the attack (workbench.attacks reads no file)."""
    path = _attacker(tmp_path / "a.npz")
    reads = {"driver": 0, "worker": 0}
    import workbench.attacks as attacks
    from workbench.policy import load_policy

    def counted(where):
        def read(*args, **kwargs):
            reads[where] += 1
            return load_policy(*args, **kwargs)
        return read

    monkeypatch.setattr(jobs, "load_policy", counted("driver"))
    monkeypatch.setattr(attacks, "load_policy", counted("worker"))
    monkeypatch.setattr(jobs, "_checked", {})
    spec = S.SweepSpec(controllers=("lqr",), robots=(2,), betas=(0.5, 1.0), seeds=2, attacks=("learned",),
                       attack_policy=path, config={"timing": {"duration": 0.2}, "metrics": {"iae_start": 0.0}})
    res = S.run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert len(res.rows) == 4 and all(r["status"] == "ok" for r in res.rows)
    assert reads == {"driver": 1, "worker": 0}


def test_a_cell_job_carries_the_checked_policy_not_its_path(tmp_path):
    path = _attacker(tmp_path / "a.npz")
    job = jobs.attach({"kind": "cell", "key": "k", "config": {"attack": {"model": "learned", "policy": path}},
                       "options": {}})
    tag = job["config"]["attack"]["policy"]
    assert set(tag) == {jobs.POLICY_TAG} and isinstance(job["files"][tag[jobs.POLICY_TAG]], dict)
    assert path not in repr(job["config"])
    # a policy file changed in place is read again (its identity is path, inode, time and size)
    first = jobs.checked_policy(path)
    assert jobs.checked_policy(path) is first
    _attacker(tmp_path / "a.npz")
    assert jobs.checked_policy(path) is not first


def test_a_sweep_reads_a_controllers_policy_once_and_workers_read_none(tmp_path, monkeypatch):
    """A controller's own ``policy`` option (dslc, drhrl, frozen) is read and checked in the driver
    (jobs.checked_policy) and shipped as the checked data: the worker builds the controller from
    it (solvers.dslc reads no file while a cell runs), and the cells equal those of the controller
    built from the file in the worker (the former route)."""
    import solvers.dslc as dslc
    from workbench.policy import load_policy

    path = _attacker(tmp_path / "p.npz")   # role learner: a zero actor and critic deploy as a defence
    reads = {"checked": 0, "worker": 0, "driver's controller": 0}
    in_cell = []

    def counted(where):
        def read(*args, **kwargs):
            reads["worker" if in_cell else where] += 1
            return load_policy(*args, **kwargs)
        return read

    run_cell = jobs.run_cell

    def cell(job):
        in_cell.append(1)
        try:
            return run_cell(job)
        finally:
            in_cell.pop()

    monkeypatch.setattr(jobs, "load_policy", counted("checked"))
    monkeypatch.setattr(dslc, "load_policy", counted("driver's controller"))
    monkeypatch.setattr(jobs, "run_cell", cell)
    monkeypatch.setattr(jobs, "_checked", {})
    spec = S.SweepSpec(controllers=("frozen",), robots=(2,), betas=(0.0, 1.0), seeds=2, attacks=("linear",),
                       options={"frozen": {"policy": path, "kernel": "reference"}},
                       config={"timing": {"duration": 0.2}, "metrics": {"iae_start": 0.0}})
    res = S.run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert len(res.rows) == 4 and all(r["status"] == "ok" for r in res.rows)
    assert reads["checked"] == 1 and reads["worker"] == 0 and reads["driver's controller"] == 0
    monkeypatch.setattr(jobs, "_takes_data", lambda backend: False)
    again = S.run_sweep(spec, tmp_path / "again", workers=1, progress=False)
    assert reads["worker"] == 4   # the former route: every cell's worker reads the shipped file
    assert [r["IAE"] for r in again.rows] == [r["IAE"] for r in res.rows]   # same machine, same arithmetic


def test_a_controller_job_carries_the_checked_policy_data(tmp_path):
    path = _attacker(tmp_path / "p.npz")
    job = jobs.attach({"kind": "cell", "key": "k", "backend": "dslc", "config": {"controller": {"dslc": {"policy": path}}},
                       "options": {"policy": path}})
    for tag in (job["config"]["controller"]["dslc"]["policy"], job["options"]["policy"]):
        assert set(tag) == {jobs.DATA_TAG} and isinstance(job["files"][tag[jobs.DATA_TAG]], dict)
    assert path not in repr(job["config"]) + repr(job["options"])
    plug = jobs.attach({"kind": "cell", "key": "k", "backend": "lqr", "config": {}, "options": {"policy": path}})
    assert set(plug["options"]["policy"]) == {jobs.FILE_TAG}   # a back-end that takes only a path gets the file


@pytest.mark.parametrize("change, message", [
    (dict(actor=np.full((2, 8, 2), np.nan)), "actor contains non-finite numbers"),
    (dict(critic=np.zeros((2, 3))), r"critic has shape \(2, 3\), expected \(2, 36\)"),
    (dict(beta=np.array([0.5, 2.0])), "training beta"),
    (dict(surplus=1), "unknown fields: surplus"),
    (dict(task=3), "texts must be str"),
    (dict(actor=[["x"]]), "is not valid policy data"),
])
def test_policy_data_is_checked_where_it_enters(tmp_path, change, message):
    """The data a job carries is checked by the controller's settings as load_policy checks a file."""
    from dataclasses import fields

    from solvers.registry import make_controller

    data = jobs.checked_policy(_attacker(tmp_path / "p.npz"))
    good = {f.name: getattr(data, f.name) for f in fields(PolicyData)}
    assert make_controller("dslc", policy=good, learn=False).init_label == "policy"
    with pytest.raises(ConfigError, match=rf"^controller\.dslc\.policy: .*{message}"):
        make_controller("dslc", policy={**good, **change})
