"""The sweep folder's rules (studies.sweep.store): resume only into the same sweep, damaged
cells run again, runs.csv only from validated cells; checks before the folder is made; one
cell per (attack, robots, beta, bound, seed, controller)."""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from studies import sweep as S
from studies.cli import main
from workbench.controller import Controller
from workbench.errors import ConfigError
from workbench.policy import PolicyData

SHORT = {"timing": {"duration": 0.5}, "metrics": {"iae_start": 0.0}}  # an IAE window of 0.5 s


def tree_digest(folder: Path) -> dict:
    """Every path under ``folder`` with the sha256 of its bytes (None for a folder)."""
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def refused(argv, field, capsys, folder=None) -> str:
    """Run the CLI: exit 2, one stderr line naming ``field``, no traceback, ``folder`` unchanged."""
    before = tree_digest(folder) if folder is not None and folder.exists() else None
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and field in err[0] and "Traceback" not in err[0], err
    if folder is not None:
        assert (tree_digest(folder) if folder.exists() else None) == before
    return err[0]


def without_timing(path: Path) -> str:
    rows = list(csv.reader(io.StringIO(path.read_text())))
    drop = [rows[0].index(c) for c in S.TIMING_COLUMNS]
    return "\n".join(",".join(v for i, v in enumerate(r) if i not in drop) for r in rows)


def spec(**kw) -> S.SweepSpec:
    base = dict(controllers=("lqr",), robots=(2,), betas=(0.3, 0.8), seeds=2, attacks=("linear",), config=SHORT)
    return S.SweepSpec(**{**base, **kw})


SWEEP = ["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0.3,0.8", "--seeds", "2", "--attack", "linear",
         "--duration", "0.5", "--iae-start", "0", "--workers", "1", "--quiet"]


def sweep_with(**flags) -> list:
    """:data:`SWEEP` with some flag values replaced (``seeds=3`` sets ``--seeds 3``)."""
    argv = list(SWEEP)
    for name, value in flags.items():
        argv[argv.index("--" + name.replace("_", "-")) + 1] = str(value)
    return argv


# ---------------------------------------------------------------------------- foreign folders
def test_resume_into_a_run_folder_is_refused_and_touches_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["run", "--controller", "lqr", "--duration", "0.5", "--out", str(run)]) == 0
    capsys.readouterr()
    assert (run / "manifest.json").exists()
    refused([*SWEEP, "--out", str(run), "--resume"], "--out", capsys, run)
    refused(["study", "table-performance", "--quick", "--resume", "--out", str(run)], "--out", capsys, run)


@pytest.mark.parametrize("content", ["[]", "{}", '{"fingerprint": 3}', "{torn", "null"])
def test_a_sweep_json_that_is_not_a_sweep_record_is_one_line(tmp_path, capsys, content):
    out = tmp_path / "o"
    out.mkdir()
    (out / "sweep.json").write_text(content)
    assert "not a sweep record" in refused([*SWEEP, "--out", str(out), "--resume"], "--out", capsys, out)


def test_resume_into_another_sweep_or_a_cells_file_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    assert main([*SWEEP, "--out", str(out)]) == 0
    capsys.readouterr()
    assert "different sweep" in refused([*sweep_with(seeds=3), "--out", str(out), "--resume"],
                                        "--out", capsys, out)
    other = tmp_path / "p"
    assert main([*SWEEP, "--out", str(other)]) == 0
    capsys.readouterr()
    for p in sorted((other / "cells").iterdir()):
        p.unlink()
    (other / "cells").rmdir()
    (other / "cells").write_text("not a folder")
    refused([*SWEEP, "--out", str(other), "--resume"], "--out", capsys, other)


# ---------------------------------------------------------------------------- damaged cells
DAMAGE = {
    "list": lambda p: p.write_text("[1, 2, 3]"),
    "torn": lambda p: p.write_text(p.read_text()[:40]),
    "no-status": lambda p: p.write_text(json.dumps({k: v for k, v in json.loads(p.read_text()).items() if k != "status"})),
    "text-metric": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "IAE": "abc"})),
    "other-cell": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "seed": 7})),
    "unknown-status": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "status": "fine"})),
    "text-summary": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "drift_actor": "x"})),
}


def _damage_dir(p: Path) -> None:
    p.unlink()
    p.mkdir()
    (p / "note.txt").write_text("kept")


def test_every_damaged_cell_is_rerun_and_runs_csv_is_byte_identical(tmp_path):
    sp = spec(seeds=5)                                          # 10 cells
    full = S.run_sweep(sp, tmp_path / "full", workers=1, progress=False)
    reference = without_timing(full.out / "runs.csv")
    cells = sorted((full.out / "cells").glob("*.json"))
    (full.out / "runs.csv").unlink()
    for damage, path in zip(DAMAGE.values(), cells):
        damage(path)
    _damage_dir(cells[len(DAMAGE)])
    again = S.run_sweep(sp, full.out, workers=1, progress=False, resume=True)
    assert again.ran == len(DAMAGE) + 1
    assert without_timing(again.out / "runs.csv") == reference
    assert (cells[len(DAMAGE)].with_name(cells[len(DAMAGE)].name + ".torn") / "note.txt").read_text() == "kept"
    for c in S.plan(sp):
        assert S.store.check_record(S.store.read_json(again.out / "cells" / f"{c.key}.json"), c) is None


def test_runs_csv_is_not_written_from_a_cell_that_fails_validation(tmp_path):
    """A resumed sweep interrupted after rerunning its damaged cell leaves runs.csv as it was:
    runs.csv is written only once every cell has a validated record."""
    sp = spec()
    res = S.run_sweep(sp, tmp_path / "s", workers=1, progress=False)
    before = (res.out / "runs.csv").read_bytes()
    bad = sorted((res.out / "cells").glob("*.json"))[0]
    DAMAGE["text-metric"](bad)
    with pytest.raises(KeyboardInterrupt):
        S.run_sweep(sp, res.out, workers=1, progress=False, resume=True, _interrupt_after=0)
    assert (res.out / "runs.csv").read_bytes() == before


class TextSummary(Controller):
    """Zero defence whose summary reports a text where runs.csv has a number."""

    name = "text-summary"

    def __init__(self):
        super().__init__()

    def reset(self, problem, rng):
        pass

    def act(self, obs):
        return np.zeros((obs.x.shape[0], 2))

    def summary(self):
        return {"drift_actor": "not a number"}


def test_a_fresh_record_is_validated_before_it_is_written(tmp_path):
    res = S.run_sweep(spec(controllers=(f"{__name__}:TextSummary",), betas=(0.3,), seeds=1), tmp_path / "v",
                      workers=1, progress=False)
    assert res.counts["error"] == 1 and res.all_failed
    assert "invalid cell record: non-numeric drift_actor" in res.rows[0]["message"]


# ---------------------------------------------------------------------------- checks up front
def test_attack_policy_of_another_neighbourhood_is_refused_before_the_folder(tmp_path, capsys):
    n = 12                                                      # a 3-robot chain's x_N; 2 robots have 8
    policy = PolicyData("dslc", "formation", np.full(2, 0.5), n, "quadratic", "tanh", "linear",
                        np.zeros((2, n * (n + 1) // 2)), np.zeros((2, n, 2)), np.zeros((2, n, 2)), {})
    path = tmp_path / "wide.npz"
    policy.save(path)
    out = tmp_path / "o"
    line = refused([*SWEEP, "--attack", "learned", "--attack-policy", str(path), "--out", str(out)],
                   "--attack-policy", capsys, out)
    assert "dimension 12" in line and not out.exists()


def test_a_sweep_whose_cells_all_fail_exits_non_zero(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", "--controllers", f"{__name__}:TextSummary", "--beta", "0.5", "--duration", "0.5", "--iae-start", "0",
              "--workers", "1", "--quiet", "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and "all 1 cells failed" in err.strip().splitlines()[-1]
    assert (tmp_path / "f" / "runs.csv").exists()               # the record of the failure is kept


def test_grid_size_is_bounded_before_planning(tmp_path, capsys):
    refused([*sweep_with(seeds=10**12), "--out", str(tmp_path / "x")], "--seeds", capsys)
    line = refused(["sweep", "--robots", "2:400:1", "--beta", "0:1:0.004",
                    "--out", str(tmp_path / "x")], "--seeds", capsys)
    assert f"at most {S.MAX_CELLS}" in line and not (tmp_path / "x").exists()
    with pytest.raises(ConfigError, match="--robots"):
        spec(robots=(10**12,))


# ---------------------------------------------------------------------------- duplicates
def test_equal_axis_values_make_one_cell(tmp_path):
    sp = spec(robots=(2, 2), betas=(0.0, -0.0, 0.1, 0.1000000001, 0.1), attacks=("linear", "linear"),
              attack_bounds=(1.0, 1, [1.0, 1.0]))
    cells = S.plan(sp)
    assert [(c.beta, c.seed) for c in cells] == [(0.0, 0), (0.0, 1), (0.1, 0), (0.1, 1)]
    assert str(cells[0].beta) == "0.0" and S.beta_label(-0.0) == "0"
    assert len({c.key for c in cells}) == len(cells)
    assert S.group_seed(0, "linear", 2, -0.0, 0).spawn_key == S.group_seed(0, "linear", 2, 0.0, 0).spawn_key
    groups = spec(groups=((2, 0.5), (2, 0.5000000001), (3, 0.5), (2, (0.2, -0.0)), (2, (0.2, 0.0))))
    assert groups.group_list() == [(2, 0.5), (3, 0.5), (2, (0.2, 0.0))]
    res = S.run_sweep(sp, tmp_path / "d", workers=1, progress=False)
    assert len(res.rows) == 4


def test_a_study_root_with_foreign_files_is_refused(tmp_path):
    """store.check_study_folder: the rule for a study whose sweeps live in sub-folders."""
    root = tmp_path / "study"
    S.store.check_study_folder(root, ("a", "b"), resume=False)            # new: fine
    root.mkdir()
    (root / "a").mkdir()
    (root / "study.json").write_text("{}")
    S.store.check_study_folder(root, ("a", "b"), resume=True)             # its own parts: fine
    (root / "manifest.json").write_text("{}")                               # what `run` writes
    with pytest.raises(ConfigError, match="--out.*'manifest.json'"):
        S.store.check_study_folder(root, ("a", "b"), resume=True)


def test_a_multi_sweep_study_resumed_into_a_run_folder_touches_nothing(tmp_path, capsys):
    """mismatched-beta has two sub-sweeps: its folder rule is checked before any training."""
    out = tmp_path / "run"
    assert main(["run", "--robots", "2", "--duration", "0.2", "--no-plot", "--quiet", "--out", str(out)]) == 0
    refused(["study", "mismatched-beta", "--quick", "--resume", "--out", str(out)], "--out", capsys, out)


def test_a_plain_sweep_writes_its_table_as_md_and_tex(tmp_path):
    out = tmp_path / "s"
    assert main(["sweep", "--controllers", "lqr", "--robots", "2", "--beta", "0,0.5", "--seeds", "2",
                 "--attack", "linear", "--duration", "0.5", "--iae-start", "0", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    md = (out / "table_performance.md").read_text()
    tex = (out / "table_performance.tex").read_text()
    assert "lqr" in md and "\\toprule" in tex and "\\bottomrule" in tex


@pytest.mark.parametrize("damage", ["cells_link", "runs_csv_dir"])
def test_resume_never_writes_through_links_or_over_folders(tmp_path, capsys, damage):
    flags = ["sweep", "--controllers", "lqr", "--beta", "0,1", "--attack", "linear", "--duration", "0.3", "--iae-start", "0",
             "--workers", "1", "--quiet"]
    other = tmp_path / "run"
    assert main(["run", "--duration", "0.3", "--no-plot", "--quiet", "--out", str(other)]) == 0
    out = tmp_path / "s"
    assert main([*flags, "--out", str(out)]) == 0
    capsys.readouterr()
    if damage == "cells_link":
        import shutil

        shutil.rmtree(out / "cells")
        (out / "cells").symlink_to(other, target_is_directory=True)
    else:
        (out / "runs.csv").unlink()
        (out / "runs.csv").mkdir()
    before_other = tree_digest(other)
    refused([*flags, "--resume", "--out", str(out)], "--out", capsys, out)
    assert tree_digest(other) == before_other


def test_a_long_per_robot_beta_vector_gets_a_hashed_key(tmp_path):
    """40 robots with 9-digit betas: the key (a file name) stays short, the record keeps the vector."""
    betas = np.random.default_rng(0).uniform(0, 1, 40).round(9)
    out = tmp_path / "v"
    assert main(["sweep", "--beta", "[" + ",".join(f"{b:.9f}" for b in betas) + "]", "--attack", "linear",
                 "--duration", "0.3", "--iae-start", "0", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    (cell,) = list((out / "cells").glob("*.json"))
    assert len(cell.name) < 100
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert rows[0]["status"] == "ok" and rows[0]["robots"] == "40"
    assert np.allclose([float(v) for v in rows[0]["beta"].split(";")], betas)


def test_force_never_takes_another_commands_output(tmp_path, capsys):
    run_dir, sweep_dir = tmp_path / "r", tmp_path / "s"
    assert main(["run", "--duration", "0.3", "--no-plot", "--quiet", "--out", str(run_dir)]) == 0
    assert main(["sweep", "--duration", "0.3", "--iae-start", "0", "--workers", "1", "--quiet", "--out", str(sweep_dir)]) == 0
    capsys.readouterr()
    refused(["run", "--force", "--duration", "0.3", "--out", str(sweep_dir)], "--out", capsys, sweep_dir)
    refused(["lmi", "--robots", "2", "--beta", "0", "--force", "--out", str(run_dir / "manifest.json")], "--out",
            capsys, run_dir)
