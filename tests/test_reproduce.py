"""``workbench reproduce authors-dlpc``: the port of the authors' DRHRL script against records
of the script itself (tests/data/authors_dlpc: the four shared records, and runs recorded from
the authors' script with the README's recording changes: 8 robots seed 1 with one retried
pass, 12 robots seed 3, 5 robots seed 0 stopped at step 8 after six redraws).

Tolerances: the reference path reproduces poses, inputs and final weights within 1e-8 (the
issue's bound).  The port differs from the script only in floating-point summation order;
rounding-level changes to the initial weights move the shared runs by less than 1e-13, so 1e-8
leaves five orders of margin on any x86-64 BLAS.  The compiled path (generated C, other sums)
is held to 1e-6.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studies.cli import main
from studies.reproduce import compare, port, stream_check
from studies.reproduce.record import PER_ROBOT, load_record
from workbench.io import read_json
from workbench.trajectory import Trajectory

DATA = Path(__file__).parent / "data" / "authors_dlpc"
SHARED = ("a6_s0", "a6_s1", "a6_s2", "a10_s0")
OWN_FULL = ("a8_s1", "a12_s3")
TOL = 1e-8


def _run(name):
    rec = load_record(str(DATA / f"{name}.npz"))
    return rec, port.reproduce(rec.setting())


def _assert_reproduced(rec, res, tol=TOL):
    c = compare(rec, res)
    assert c["steps"] == rec.steps_done
    assert c["max_pose_diff"] <= tol and c["max_input_diff"] <= tol and c["max_error_diff"] <= tol
    assert c["max_weight_diff"] <= tol
    assert c["first_step_above_1e-6"] is None
    assert c["passes_match"] and c["redraws_match"]
    return c


def test_stream_gives_the_records_initial_draws():
    # MT19937 and its doubles are platform-independent: bit-identical, on any machine
    for name in SHARED + OWN_FULL + ("a5_s0",):
        rec = load_record(str(DATA / f"{name}.npz"))
        assert stream_check(rec), name


def test_cli_reproduces_a_shared_record(tmp_path):
    out = tmp_path / "rep"
    assert main(["reproduce", "authors-dlpc", str(DATA / "a6_s0.npz"), "--out", str(out), "--quiet"]) == 0
    cmp = read_json(out / "comparison.json")
    for key in ("max_pose_diff", "max_input_diff", "max_weight_diff"):
        assert cmp[key] <= TOL, key
    assert cmp["first_step_above_1e-6"] is None and cmp["steps"] == 200
    assert cmp["max_final_weight_diff"] is not None
    man = read_json(out / "manifest.json")
    assert man["command"] == "reproduce authors-dlpc" and man["path"]["used"] == "reference"
    assert (out / "poses.png").stat().st_size > 0
    import pandas as pd

    frame = pd.read_csv(out / "trajectory.csv")
    cols = Trajectory(np.zeros(1), np.zeros((1, 1, 4)), np.zeros((1, 1, 4)), np.zeros((1, 1, 12)), np.zeros((1, 4)),
                      np.zeros((0, 1, 2)), np.zeros((0, 1, 2)), np.zeros((0, 1)), np.zeros((0, 1)),
                      np.zeros(0)).columns()
    assert list(frame.columns) == ["t", "robot", *cols]
    rec = load_record(str(DATA / "a6_s0.npz"))
    assert len(frame) == rec.M * 201 and sorted(frame.robot.unique()) == list(range(rec.M))
    k = 37
    row = frame[(np.isclose(frame.t, 0.05 * k)) & (frame.robot == 2)].iloc[0]
    # csv holds 9 significant digits
    assert np.allclose([row.px, row.py, row.theta, row.v], rec.q[k, 2], rtol=1e-8, atol=1e-9)
    assert np.allclose([row.us1, row.us2], [-rec.u[k, 2, 1], -rec.u[k, 2, 0]], rtol=1e-8, atol=1e-9)
    assert np.allclose([row.x1, row.x2, row.x3, row.x4], rec.e[k, 2], rtol=1e-8, atol=1e-9)
    last = frame[np.isclose(frame.t, 10.0)]
    assert len(last) == rec.M and last[["us1", "us2", "ua1", "ua2", "beta_t", "r"]].isna().all().all()
    assert np.allclose(last[["px", "py", "theta", "v"]].to_numpy(), rec.q_end, rtol=1e-8, atol=1e-9)


def test_retried_pass_reproduces():
    rec, res = _run("a8_s1")
    assert rec.passes.max() > 1  # this record holds a redone pass
    _assert_reproduced(rec, res)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHARED + OWN_FULL)
def test_every_full_record_reproduces(name):
    rec, res = _run(name)
    _assert_reproduced(rec, res)


def _stopped_copy(tmp_path, stop: int, keep_length: bool) -> Path:
    """a8_s1 as if the recorder had stopped it at step ``stop`` (arrays cut to ``stop`` steps, or
    kept at full length with ``steps_done`` below it); the final pose and error are the
    recorded ones at that step, the final weights (where a stuck recorder stops) are not
    compared."""
    src = dict(np.load(DATA / "a8_s1.npz", allow_pickle=False))
    out = dict(src)
    M = src["State0"].shape[0]
    out["Xend"] = np.stack([src[f"X{i}"][:, stop] for i in range(1, M + 1)])
    out["Eend"] = np.stack([src[f"E{i}"][:, stop] for i in range(1, M + 1)])
    out["steps_done"], out["k_stuck"] = np.array(stop), np.array(stop)
    if not keep_length:
        for key, val in src.items():
            if key in ("t", "passes", "reinit", "step_time", "wnorm"):
                out[key] = val[:stop]
            elif key[0] in "XEU" and key[1:].isdigit():
                out[key] = val[:, :stop]
    path = tmp_path / f"stopped_{stop}_{keep_length}.npz"
    np.savez(path, **out)
    return path


@pytest.mark.parametrize("keep_length", [False, True])
def test_stopped_record_is_reproduced_up_to_steps_done(tmp_path, keep_length):
    path = _stopped_copy(tmp_path, 60, keep_length)
    rec = load_record(str(path))
    assert rec.steps_done == 60 and (rec.n == 200) == keep_length
    res = port.reproduce(rec.setting())
    c = _assert_reproduced(rec, res)
    assert c["max_final_weight_diff"] is None and res.q.shape[0] == 61


def test_stopped_record_through_the_cli(tmp_path):
    out = tmp_path / "rep"
    path = _stopped_copy(tmp_path, 40, False)
    assert main(["reproduce", "authors-dlpc", str(path), "--out", str(out), "--quiet"]) == 0
    assert read_json(out / "comparison.json")["steps"] == 40


def test_redraws_continue_the_legacy_stream():
    """a5_s0 (5 robots) redraws every network at steps 2, 3, 5 and 6; its weights then explode
    (norms 1e5 by step 4, 1e8 by step 7), so rounding grows by about 1e6 at step 5 and later
    steps are not determined by the script itself beyond rounding (a 1e-15 relative change of
    its initial actor weights changes its pass count at step 7).  Up to step 4 the poses after
    two redraws agree within 1e-8 (measured: about 1e-12): a redraw from any other stream
    position would move them by O(1)."""
    rec, res = _run("a5_s0")
    assert rec.k_stuck == 8 and rec.steps_done == 8 and rec.reinit[:7].sum() == 4
    assert np.array_equal(res.passes[:7], rec.passes[:7]) and np.array_equal(res.reinit[:7], rec.reinit[:7])
    assert np.abs(res.q[:5] - rec.q[:5]).max() <= TOL
    assert np.abs(res.u[:4] - rec.u[:4]).max() <= TOL


def test_mismatch_exits_1_after_writing(tmp_path):
    src = dict(np.load(_stopped_copy(tmp_path, 60, False), allow_pickle=False))
    src["X3"][0, 30] += 1e-3
    path = tmp_path / "moved.npz"
    np.savez(path, **src)
    out = tmp_path / "rep"
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "authors-dlpc", str(path), "--out", str(out), "--quiet"])
    assert exit_.value.code == 1
    cmp = read_json(out / "comparison.json")
    assert cmp["first_step_above_1e-6"] == 30 and abs(cmp["max_pose_diff"] - 1e-3) < 1e-9
    assert read_json(out / "manifest.json")["status"] == "mismatch"


def _bad(tmp_path, name, change):
    src = dict(np.load(DATA / "a6_s0.npz", allow_pickle=False))
    change(src)
    path = tmp_path / f"{name}.npz"
    np.savez(path, **src)
    return path


def _four_robots(src):
    for i in (5, 6):
        for prefix in PER_ROBOT:
            del src[f"{prefix}{i}"]
    src["State0"], src["DesiredF"] = src["State0"][:4], src["DesiredF"][:, :6]
    src["Xend"], src["Eend"], src["P_terminal"] = src["Xend"][:4], src["Eend"][:4], src["P_terminal"][:4]
    src["wnorm"] = src["wnorm"][:, :8]


CASES = {
    "shape": (lambda s: s.__setitem__("DesiredF", np.zeros((4, 9))), "DesiredF"),
    "few_robots": (_four_robots, "State0"),
    "nan": (lambda s: s["X2"].__setitem__((1, 7), np.nan), "X2"),
    "inf_weight": (lambda s: s["CNN_W03"].__setitem__((0, 0), np.inf), "CNN_W03"),
    "missing": (lambda s: s.pop("U4"), "U4"),
    "unknown": (lambda s: s.__setitem__("extra", np.zeros(3)), "extra"),
    "dtype": (lambda s: s.__setitem__("passes", np.ones(200)), "passes"),
    "steps_done": (lambda s: s.__setitem__("steps_done", np.array(201)), "steps_done"),
    "pickled": (lambda s: s.__setitem__("seed", np.array({"a": 1}, dtype=object)), "seed"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_record_one_line_exit_2_nothing_written(tmp_path, capsys, case):
    change, field = CASES[case]
    path = _bad(tmp_path, case, change)
    out = tmp_path / "rep"
    assert main(["reproduce", "authors-dlpc", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err, err
    assert not out.exists()


@pytest.mark.parametrize("content", [b"not a zip at all", b""])
def test_unreadable_record(tmp_path, capsys, content):
    path = tmp_path / "broken.npz"
    path.write_bytes(content)
    out = tmp_path / "rep"
    assert main(["reproduce", "authors-dlpc", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "RECORD" in err and not out.exists()


def test_missing_record_and_foreign_folder(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["reproduce", "authors-dlpc", str(tmp_path / "nope.npz"), "--out", str(out)]) == 2
    assert not out.exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["reproduce", "authors-dlpc", str(DATA / "a6_s0.npz"), "--out", str(other)]) == 2
    assert "--out" in capsys.readouterr().err and sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def _compiled(rec):
    from studies.reproduce.compiled import build

    stepper, used, note = build(rec.desired_f, rec.P)
    assert used == "c", note
    return port.reproduce(rec.setting(), stepper)


def test_compiled_path_reproduces_the_retried_record(compiler):
    rec = load_record(str(DATA / "a8_s1.npz"))
    _assert_reproduced(rec, _compiled(rec), tol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHARED + OWN_FULL)
def test_compiled_path_reproduces_every_full_record(compiler, name):
    rec = load_record(str(DATA / f"{name}.npz"))
    _assert_reproduced(rec, _compiled(rec), tol=1e-6)


def test_casadi_fallback_is_the_same_pass(tmp_path):
    """Without a compiler the same MX functions run on CasADi's virtual machine."""
    from studies.reproduce.compiled import CompiledPass, team_functions

    rec = load_record(str(_stopped_copy(tmp_path, 30, False)))
    learn, plant_fn = team_functions(rec.desired_f, rec.P)
    _assert_reproduced(rec, port.reproduce(rec.setting(), CompiledPass(learn, plant_fn, rec.M)), tol=1e-6)


@pytest.mark.slow
def test_cli_compiled_path_into_an_earlier_reproduction(tmp_path, compiler):
    out = tmp_path / "rep"
    path = _stopped_copy(tmp_path, 30, False)
    assert main(["reproduce", "authors-dlpc", str(path), "--out", str(out), "--quiet"]) == 0
    # the folder is the command's own now: a second reproduction replaces its files
    assert main(["reproduce", "authors-dlpc", str(path), "--out", str(out), "--path", "compiled", "--quiet"]) == 0
    assert read_json(out / "manifest.json")["path"] == {"requested": "compiled", "used": "c", "note": ""}
    assert read_json(out / "comparison.json")["max_pose_diff"] <= 1e-6


def test_scaled_setting_is_the_scripts_initial_setting():
    """The script's formation recursion and initial draws at another team size give exactly
    the recorded setting of that size (P from the 6-robot record, P6 beyond the sixth robot)."""
    P6 = load_record(str(DATA / "a6_s0.npz")).P
    for name in ("a10_s0", "a12_s3", "a8_s1", "a5_s0"):
        rec = load_record(str(DATA / f"{name}.npz"))
        s = port.scaled_setting(P6, rec.M, rec.seed, rec.steps_done)
        assert np.array_equal(s.desired_f, rec.desired_f) and np.array_equal(s.q0, rec.q0)
        assert np.array_equal(s.P, rec.P) and np.array_equal(s.r0, rec.r0)
        assert all(np.array_equal(getattr(s.weights0, k), getattr(rec.weights0, k)) for k in ("Wa", "ba", "Wc", "bc"))


def test_bound_test_is_the_scripts_builtin_max(rng):
    """port.bound_ok against the script's own expression on (4, 1) arrays, NaNs included."""
    for _ in range(300):
        e = rng.normal(scale=2.0, size=(4, 1))
        e[rng.random(4) < 0.3] = np.nan
        bound = np.array([[2], [2], [2], [2]])
        with np.errstate(invalid="ignore"):
            script = bool(max(abs(e) - bound) <= 0)
        assert port.bound_ok(e[:, 0], 2.0) == script
