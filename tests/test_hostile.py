"""Hostile input, second round (issue 16): one test per class of input that broke the promise
"one line naming the field, exit code 2, no traceback, nothing written, nothing lost".

Each CLI case checks the exit code, that stderr is exactly one line naming the field, that no
traceback is printed, and that a listing and checksum of the output tree are the same before and
after the command.
"""

from __future__ import annotations

import hashlib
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
    """{relative path: sha256 (or '<dir>')} of everything under ``folder``."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): ("<dir>" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*"))}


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
