"""Outputs are committed as a set (workbench.io.OutputSet; CONTRIBUTING.md, "Outputs").

Each command is killed (SIGKILL, in a forked child) before each of its file-system steps in turn
(every ``os.replace``, ``os.unlink`` and ``shutil.rmtree``: each atomic write, each file put
aside, the commit, the clean-up), and file-system faults are injected at each write (no space
left, read-only file system) or set for real (``ulimit -f``, stdout on ``/dev/full``).  After
each, the folder must hold

* the complete old set (byte for byte, a killed write's hidden ``.*.tmp`` aside),
* the complete new set (the manifest, written last, lists exactly the command's files there,
  and they are the new call's), or
* an unfinished set whose journal names the command, the old set kept aside whole,

and the next call of the same command must then finish with the complete new set.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import resource
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from studies.cli import main
from workbench.io import OutputSet, is_debris, read_json
from workbench.policy import load_policy

DATA = Path(__file__).parent / "data" / "authors_dlpc"
SHORT = ["--duration", "0.5", "--iae-start", "0"]
SLOW = pytest.mark.slow
#: Kill at a few steps (default suite) or at every step (slow).
POINTS = pytest.mark.parametrize("points", ["a_few", pytest.param(None, marks=SLOW, id="every")])


# ---------------------------------------------------------------------------- the harness
def child(argv, *, kill_at=0, fault_at=0, fault=errno.ENOSPC, fsize=None, stdout_full=False) -> dict:
    """Run ``main(argv)`` in a forked child: SIGKILL before its ``kill_at``-th file-system step,
    or ``OSError(fault)`` from its ``fault_at``-th ``os.replace``, or with a file-size limit of
    ``fsize`` bytes, or with stdout on /dev/full.  Returns ``{"killed", "code", "steps", "err"}``."""
    r, w = os.pipe()
    er, ew = os.pipe()
    pid = os.fork()
    if pid == 0:   # pragma: no cover - the child
        try:
            os.close(r)
            os.close(er)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(os.open("/dev/full", os.O_WRONLY) if stdout_full else null, 1)
            os.dup2(ew, 2)
            if fsize is not None:
                signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
                resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
            steps = [0]

            def counted(real, raises=False):
                def step(*a, **kw):
                    steps[0] += 1
                    if steps[0] == kill_at:
                        os.kill(os.getpid(), signal.SIGKILL)
                    if raises and steps[0] == fault_at:
                        raise OSError(fault, os.strerror(fault))
                    return real(*a, **kw)
                return step

            if fault_at:
                os.replace = counted(os.replace, raises=True)
            else:
                os.replace, os.unlink, shutil.rmtree = counted(os.replace), counted(os.unlink), counted(shutil.rmtree)
            import sys

            sys.stdout, sys.stderr = open(1, "w", closefd=False), open(2, "w", closefd=False)
            code = main([str(a) for a in argv])
            os.write(w, f"{code} {steps[0]}".encode())
        except BaseException:   # noqa: BLE001 - a traceback is a failure the parent reports
            import traceback

            os.write(ew, traceback.format_exc().encode())
            os.write(w, b"99 0")
        finally:
            os._exit(0)
    os.close(w)
    os.close(ew)
    _, status = os.waitpid(pid, 0)
    out, err = os.read(r, 100).decode(), b""
    while chunk := os.read(er, 65536):
        err += chunk
    os.close(r)
    os.close(er)
    if os.WIFSIGNALED(status):
        return {"killed": True, "code": None, "steps": None, "err": err.decode()}
    code, steps = map(int, out.split())
    return {"killed": False, "code": code, "steps": steps, "err": err.decode()}


def digest(folder: Path) -> dict:
    """Every file under ``folder`` (a killed write's temporary file aside) -> sha256 of its bytes."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not is_debris(p.name)} if folder.exists() else {}


def visible(tree: dict) -> dict:
    """The files of a digest outside the hidden journal, staging and aside names."""
    return {k: v for k, v in tree.items() if not k.startswith(".")}


class Case:
    """One command writing one set: ``argv`` the new call; ``make_old`` builds the folder the
    call starts from; ``is_new(folder)`` says whether the folder holds the new call's complete
    set; ``journal`` the set's OutputSet."""

    def __init__(self, argv, folder, make_old, is_new, outputs, unfinished=None):
        self.argv, self.folder, self.make_old, self.is_new, self.outputs = argv, folder, make_old, is_new, outputs
        self.unfinished = unfinished or (lambda folder: False)


def check_state(case: Case, old: dict, what: str) -> str:
    """Which of old / new / unfinished the folder holds; fails when it is none of them."""
    now = digest(case.folder)
    outputs = case.outputs()
    if os.path.lexists(outputs.journal):   # unfinished, or committed and not yet cleaned up
        assert outputs.owner() == outputs.command, what
        prefix = outputs.aside.name + "/"
        aside = {k[len(prefix):]: v for k, v in now.items() if k.startswith(prefix)}
        lost = [k for k, v in visible(old).items() if now.get(k) != v and aside.get(k) != v]
        committed = read_json(outputs.journal).get("commit")   # the new set is whole, staged manifest or not
        assert not lost or (committed and (outputs.staged.name in now or case.is_new(case.folder))), (what, lost)
        return "unfinished"
    if now == old:
        return "old"
    if case.unfinished(case.folder):
        return "unfinished"
    assert not any(k.startswith(".") for k in now), (what, sorted(now))
    assert case.is_new(case.folder), (what, sorted(now))
    return "new"


def kill_everywhere(case: Case, tmp_path: Path, points=None) -> dict:
    """Kill ``case`` before each step in ``points`` (default: every step), check the folder, run
    the same command again and check that it then holds the new set.  Returns state counts."""
    template = tmp_path / "template"
    case.make_old(template)
    old = digest(template)

    def fresh():
        shutil.rmtree(case.folder, ignore_errors=True)
        if template.exists():
            shutil.copytree(template, case.folder, symlinks=True)

    fresh()
    total = child(case.argv)
    assert total["code"] == 0 and not total["killed"], total["err"]
    assert case.is_new(case.folder)
    states = {}
    for k in (a_few if points == "a_few" else points)(total["steps"]) if points else range(1, total["steps"] + 1):
        fresh()
        res = child(case.argv, kill_at=k)
        assert res["killed"] or res["code"] == 0, (k, res["err"])
        state = check_state(case, old, f"killed before step {k} of {total['steps']}")
        states[state] = states.get(state, 0) + 1
        again = child(case.argv)
        assert again["code"] == 0, (k, state, again["err"])
        assert case.is_new(case.folder) and case.outputs().pending() is None, (k, state)
        assert not any(p.startswith(".") for p in digest(case.folder)), (k, state, sorted(digest(case.folder)))
    return states


def a_few(n: int) -> list[int]:
    """Before the journal, mid-way and in the clean-up after the commit, of ``n`` steps."""
    return sorted({1, n // 2, max(n - 1, 1)})


# ---------------------------------------------------------------------------- run
def run_case(tmp_path, old_seed=1, new_seed=2, plot=False):
    """A run (``plot``: with its figures) into a folder holding the run of ``old_seed`` with its
    figures (None: a new folder); without ``plot`` the old figures must go with the old set."""
    folder = tmp_path / "r"
    argv = ["run", *SHORT, "--seed", new_seed, "--quiet", "--out", folder, *([] if plot else ["--no-plot"])]
    reference = tmp_path / "reference"
    assert main([str(a) for a in ["run", *SHORT, "--seed", new_seed, "--quiet", "--no-plot", "--out", reference]]) == 0
    want = (reference / "trajectory.csv").read_bytes()

    def make_old(where):
        if old_seed is not None:
            assert main([str(a) for a in ["run", *SHORT, "--seed", old_seed, "--quiet", "--out", where]]) == 0

    def is_new(where):
        man = read_json(where / "manifest.json")
        files = {p.name for p in where.iterdir() if not p.name.startswith(".")}
        return (man["seed"] == new_seed and (where / "trajectory.csv").read_bytes() == want
                and files == set(man["files"]) == {"trajectory.csv", "metrics.csv", "manifest.json",
                                                   *(["trajectory.png", "signals.png"] if plot else [])})

    return Case(argv, folder, make_old, is_new, lambda: OutputSet(folder, "run"))


@POINTS
def test_run_into_an_earlier_runs_folder_killed(points, tmp_path):
    """The issue's case: killed after manifest.json changes, the old figures never sit beside
    the new data; the next run replaces the unfinished set without --force."""
    states = kill_everywhere(run_case(tmp_path, plot=points is None), tmp_path, points)
    assert states.get("unfinished", 0) >= 2 and states.get("old", 0) >= 1, states


def test_a_run_killed_in_a_new_folder_is_its_own_next_time(tmp_path):
    """A run folder half-written by a killed run is taken by the same command without --force,
    and refused by another (sweep) in one line."""
    case = run_case(tmp_path, old_seed=None)
    states = kill_everywhere(case, tmp_path, a_few)
    assert states.get("unfinished", 0) >= 1, states
    shutil.rmtree(case.folder)
    assert child(case.argv, kill_at=3)["killed"]
    res = child(["sweep", "--workers", "1", "--quiet", *SHORT, "--out", case.folder])
    assert res["code"] == 2 and "workbench run" in res["err"] and len(res["err"].strip().splitlines()) == 1


# ---------------------------------------------------------------------------- train, train-attacker
def policy_case(tmp_path, command):
    folder = tmp_path / "p"
    out = folder / "A.npz"
    extra = ["--against", "lqr", "--beta", "1", "--validation", "0"] if command == "train-attacker" else []
    curves = ["A.curve.csv"] + (["A.curve.png"] if command == "train" else [])

    def call(episodes):
        return [command, *extra, *SHORT, "--episodes", episodes, "--quiet", "--out", out, "--force"]

    def make_old(where):
        where.mkdir()
        assert main([str(a) for a in call(1)[:-3]] + ["--out", str(where / "A.npz")]) == 0

    def is_new(where):
        meta = load_policy(where / "A.npz", "p").meta
        rows = (where / "A.curve.csv").read_text().strip().splitlines()
        files = {p.name for p in where.iterdir() if not p.name.startswith(".")}
        return meta["command"] == command and len(rows) == 3 and files == {"A.npz", *curves}   # header, 2 episodes

    return Case(call(2), folder, make_old, is_new, lambda: OutputSet(folder, command, "A.npz"))


@pytest.mark.parametrize("command", ["train", "train-attacker"])
@POINTS
def test_a_policy_and_its_curves_killed(command, points, tmp_path):
    """train --force killed after the policy changes: never the old curve beside the new
    policy (nor the reverse); train-attacker's curve likewise."""
    states = kill_everywhere(policy_case(tmp_path, command), tmp_path, points)
    assert states.get("unfinished", 0) >= 2 and states.get("old", 0) >= 1, states


# ---------------------------------------------------------------------------- sweep
SWEEP = ["sweep", "--controllers", "lqr", "--robots", "2", "--attack", "linear", "--workers", "1", "--quiet", *SHORT]


def sweep_case(tmp_path, old_betas, new_betas, force):
    folder = tmp_path / "s"
    argv = [*SWEEP, "--beta", new_betas, "--out", folder, *(["--force"] if force else [])]
    cells = len(new_betas.split(","))

    def make_old(where):
        if old_betas is not None:
            assert main([*SWEEP, "--beta", old_betas, "--out", str(where)]) == 0
            assert main(["plot", str(where)]) == 0        # its figures are listed in its manifest

    def is_new(where):
        man = read_json(where / "manifest.json")
        listed = set(man["files"])
        present = {str(p.relative_to(where)) for p in where.rglob("*") if p.is_file() and not
                   str(p.relative_to(where)).startswith(".") and not is_debris(p.name)}
        return (sum(man["counts"].values()) == cells and listed == present
                and len(list((where / "cells").glob("*.json"))) == cells
                and (where / "runs.csv").read_text().count("\n") == cells + 1)

    def unfinished(where):   # a sweep without its manifest: --resume finishes it
        return (where / "sweep.json").exists() and not (where / "manifest.json").exists() and not force

    return Case(argv, folder, make_old, is_new, lambda: OutputSet(folder, "sweep"), unfinished)


@POINTS
def test_sweep_force_killed_keeps_the_old_sweep_aside(points, tmp_path):
    """sweep --force over a finished sweep (its figures drawn by plot): until the new sweep is
    complete the old one is kept whole, in place or aside; the next --force finishes."""
    states = kill_everywhere(sweep_case(tmp_path, "0,1", "0.5", force=True), tmp_path, points)
    assert states.get("unfinished", 0) >= 2 and states.get("old", 0) >= 1, states


def test_a_sweep_killed_mid_force_is_finished_by_resume(tmp_path):
    case = sweep_case(tmp_path, "0,1", "0.5,0.7", force=True)
    case.make_old(case.folder)
    total = child(case.argv)["steps"]
    shutil.rmtree(case.folder)
    case.make_old(case.folder)
    old = digest(case.folder)
    # the steps after the first cell file: the old runs.csv is aside, the new sweep unfinished
    res = child(case.argv, kill_at=total // 2)
    assert res["killed"] and check_state(case, old, "mid") == "unfinished"
    assert digest(case.folder / ".manifest.json.old")["runs.csv"] == old["runs.csv"]
    assert child(case.argv[:-1])["code"] == 2                           # neither --force nor --resume: refused
    resumed = child([*case.argv[:-1], "--resume"])
    assert resumed["code"] == 0, resumed["err"]
    assert case.is_new(case.folder) and not (case.folder / ".manifest.json.old").exists()


@SLOW
def test_a_plain_sweep_killed_at_a_few_steps(tmp_path):
    """Into a new folder: the unfinished sweep (sweep.json, some cells, no manifest) is finished
    by --resume, as today; the checks of the kill harness hold at each step."""
    case = sweep_case(tmp_path, None, "0,0.5", force=False)
    case.argv = [*case.argv, "--resume"]      # the next call finishes what the killed one began
    kill_everywhere(case, tmp_path, a_few)


# ---------------------------------------------------------------------------- lmi, reproduce
def test_lmi_killed_at_every_step_leaves_the_old_or_the_new_file(tmp_path):
    folder = tmp_path / "l"
    out = folder / "c.json"

    def make_old(where):
        where.mkdir()
        assert main(["lmi", "--beta", "0.1", "--quiet", "--out", str(where / "c.json")]) == 0

    def is_new(where):
        return np.allclose(json.loads(out.read_text())["beta"], 0.2)

    case = Case(["lmi", "--beta", "0.2", "--quiet", "--out", out], folder, make_old, is_new,
                lambda: OutputSet(folder, "lmi", "c.json"))
    assert set(kill_everywhere(case, tmp_path, a_few)) <= {"old", "new"}


@SLOW
def test_reproduce_killed_at_every_step(tmp_path):
    folder = tmp_path / "rp"

    def make_old(where):
        assert main(["reproduce", "authors-dlpc", str(DATA / "a6_s1.npz"), "--out", str(where), "--quiet"]) == 0

    def is_new(where):
        man = read_json(where / "manifest.json")
        files = {p.name for p in where.iterdir() if not p.name.startswith(".")}
        return man["record"].endswith("a6_s0.npz") and files == set(man["files"])

    case = Case(["reproduce", "authors-dlpc", DATA / "a6_s0.npz", "--out", folder, "--quiet"], folder, make_old,
                is_new, lambda: OutputSet(folder, "reproduce"))
    assert kill_everywhere(case, tmp_path).get("unfinished", 0) >= 3


# ---------------------------------------------------------------------------- file-system faults
def fault_then_again(case: Case, tmp_path: Path, **fault) -> str:
    """Run ``case`` under ``fault`` (exit 1, one line, no traceback), check the folder, then run it
    again without the fault (the new set)."""
    case.make_old(case.folder)
    old = digest(case.folder)
    res = child(case.argv, **fault)
    lines = [line for line in res["err"].strip().splitlines() if not line.startswith(("[", "0/", "--force: "))]
    assert res["code"] == 1 and len(lines) == 1 and "Traceback" not in res["err"], res   # a sweep's log aside
    check_state(case, old, str(fault))
    again = child(case.argv)
    assert again["code"] == 0 and case.is_new(case.folder), again["err"]
    return lines[0]


@pytest.mark.parametrize("fault,words", [(errno.ENOSPC, "no space left"),
                                         pytest.param(errno.EROFS, "read-only", marks=SLOW)])
@pytest.mark.parametrize("command", ["run", pytest.param("train", marks=SLOW),
                                     pytest.param("train-attacker", marks=SLOW), "sweep --force"])
def test_a_full_or_read_only_disk_at_each_write(command, fault, words, tmp_path):
    """ENOSPC / EROFS raised by the n-th write (the os.replace that commits it), n at a few
    places: one line naming the cause, exit 1, the folder old or unfinished, never mixed."""
    make = {"run": lambda: run_case(tmp_path), "train": lambda: policy_case(tmp_path, "train"),
            "train-attacker": lambda: policy_case(tmp_path, "train-attacker"),
            "sweep --force": lambda: sweep_case(tmp_path, "0,1", "0.5", force=True)}[command]
    case = make()
    case.make_old(case.folder)
    total = child(case.argv, fault_at=10**9)
    assert total["code"] == 0, total["err"]
    for n in sorted({3, total["steps"] // 2}):   # putting the old set aside, writing the new one
        shutil.rmtree(case.folder)
        line = fault_then_again(case, tmp_path, fault_at=n, fault=fault)
        assert words in line, line


@pytest.mark.parametrize("command", ["run", pytest.param("train", marks=SLOW), pytest.param("sweep --force", marks=SLOW)])
def test_a_file_size_limit_is_one_line_and_loses_nothing(command, tmp_path):
    """``ulimit -f`` of 8 KiB: the first file larger than that fails with EFBIG."""
    case = {"run": lambda: run_case(tmp_path, plot=True), "train": lambda: policy_case(tmp_path, "train"),
            "sweep --force": lambda: sweep_case(tmp_path, "0,1", "0.5", force=True)}[command]()
    line = fault_then_again(case, tmp_path, fsize=2048 if command.startswith("sweep") else 8192)
    assert "file size limit" in line, line


def test_stdout_on_dev_full_after_a_complete_set(tmp_path):
    """The files are whole (the new set) when only the summary on stdout cannot be written."""
    case = run_case(tmp_path)
    case.argv = [a for a in case.argv if a != "--quiet"]
    case.make_old(case.folder)
    res = child(case.argv, stdout_full=True)
    assert res["code"] == 1 and "standard output" in res["err"] and len(res["err"].strip().splitlines()) == 1
    assert case.is_new(case.folder) and case.outputs().pending() is None
