"""Hostile input at the sweep, the bench and the problem's dataclasses: each is refused in one
line naming the field (exit 2), before anything is written, and ``sweep --force`` never removes
a file the earlier sweep did not write."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from studies import sweep as S
from studies.cli import main
from workbench.errors import ConfigError


def cli(argv, capsys):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def one_line(code, err, field):
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and field in lines[0] and "Traceback" not in err, (code, err)


SWEEP = ["sweep", "--controllers", "lqr", "--robots", "2", "--duration", "0.3", "--workers", "1", "--quiet"]


# ---------------------------------------------------------------------------- sweep --force
def test_force_in_a_folder_without_a_sweep_removes_nothing(tmp_path, capsys):
    out = tmp_path / "uf"
    for name in ("cells/my_experiment.dat", "policies/mine.npz", "figures/f.png", "curves/c.npz", "runs.txt"):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(f"user {name}")
    code, err = cli([*SWEEP, "--force", "--out", out], capsys)
    assert code == 0 and "discarding" not in err, err
    for name in ("cells/my_experiment.dat", "policies/mine.npz", "figures/f.png", "curves/c.npz", "runs.txt"):
        assert (out / name).read_text() == f"user {name}"
    assert len(list((out / "cells").glob("*.json"))) == 1 and (out / "runs.csv").is_file()


def test_force_removes_only_what_the_earlier_sweep_wrote(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli([*SWEEP, "--robots", "3", "--seeds", "2", "--trajectories", "--out", out], capsys)[0] == 0
    assert cli(["plot", out], capsys)[0] == 0
    earlier = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert any(p.parts[0] == "figures" for p in earlier) and any(p.parts[0] == "trajectories" for p in earlier)
    foreign = ["cells/notes.json", "trajectories/mine.csv", "figures/mine.png", "policies/mine.npz", "notes.txt"]
    for name in foreign:
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_text("mine")
    code, err = cli([*SWEEP, "--force", "--out", out], capsys)
    assert code == 0 and "--force: discarding the earlier sweep" in err, err
    for name in foreign:
        assert (out / name).read_text() == "mine", name
    left = {p.relative_to(out) for p in out.rglob("*") if p.is_file()} - {Path(f) for f in foreign}
    # what is left is the new sweep's: one cell of M = 2; the earlier M = 3 cells, trajectories, figures are gone
    assert {p.parts[0] for p in left} == {"cells", "sweep.json", "runs.csv", "table_performance.csv",
                                           "table_performance.md", "table_performance.tex", "compute_time.csv",
                                           "manifest.json"}, left
    assert [p.name for p in (out / "cells").glob("*.json") if p.name != "notes.json"] == ["none_M2_b0_s0_lqr.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"cells", "figures", "trajectories", "runs.csv", "sweep.json"} <= set(manifest["discarded"])
    fresh = tmp_path / "fresh"
    assert cli([*SWEEP, "--out", fresh], capsys)[0] == 0
    keep = [c for c in pd.read_csv(out / "runs.csv").columns if c not in S.TIMING_COLUMNS]
    pd.testing.assert_frame_equal(pd.read_csv(out / "runs.csv")[keep], pd.read_csv(fresh / "runs.csv")[keep])


def test_force_refuses_a_sweep_record_it_cannot_rebuild(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"fingerprint": "abc", "spec": {"no_such_field": 1}}))
    (out / "cells").mkdir()
    (out / "cells" / "x.json").write_text("{}")
    one_line(*cli([*SWEEP, "--force", "--out", out], capsys), "--out")
    assert sorted(p.name for p in out.rglob("*")) == ["cells", "sweep.json", "x.json"]
