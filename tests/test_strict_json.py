"""Strict JSON everywhere (issue 15 item 1): every command, run at its smallest size, writes
only JSON that a parser rejecting NaN and Infinity accepts, including the cell and policy
records of a sweep and the ``meta`` text inside every policy ``.npz``.

The parser here is independent of :mod:`workbench.io` (``json.loads`` with a
``parse_constant`` that refuses the three non-standard literals), so the writer is not checked
by itself.  Non-finite values are provoked on purpose: a diverging controller (``nan-at-3``,
IAE = inf) in the sweep and ``reference.segments`` (an infinite last duration) in every
manifest.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from solvers import registry
from studies.cli import main
from workbench.io import NONFINITE, dumps, loads, read_json, restore_nonfinite, strict_json


def strict_parse(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON literal {name}")

    return json.loads(text, parse_constant=refuse)


def json_texts(folder: Path) -> dict[str, str]:
    """{name: JSON text} of every *.json under ``folder`` and of the meta of every policy .npz."""
    out = {}
    for p in sorted(folder.rglob("*.json")):
        out[str(p.relative_to(folder))] = p.read_text()
    for p in sorted(folder.rglob("*.npz")):
        with np.load(p, allow_pickle=False) as z:
            if "meta" in z.files:
                out[f"{p.relative_to(folder)}::meta"] = str(z["meta"])
    return out


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """Every command at its smallest size, in one folder (about 20 s in-process)."""
    registry.register("nan-at-3", "robust_helpers", "NaNController")
    root = tmp_path_factory.mktemp("strict")
    short = ["--duration", "1", "--quiet"]
    commands = {
        "run": ["run", "--attack", "linear", "--beta", "0.5", "--no-plot", "--out", str(root / "run"), *short],
        "lmi": ["lmi", "--robots", "2", "--beta", "0.1", "--structure", "full", "--out", str(root / "lmi" / "P.json"),
                "--quiet"],
        "lmi-sweep": ["lmi", "--robots", "2", "--beta", "0:0.2:0.1", "--out", str(root / "lmi" / "sweep.csv"), "--quiet"],
        "train": ["train", "--beta", "0.5", "--out", str(root / "train" / "pol.npz"), *short],
        "train-attacker": ["train-attacker", "--against", "lqr", "--episodes", "1", "--validation", "0", "--beta", "1",
                           "--out", str(root / "ta" / "A.npz"), *short],
        "sweep": ["sweep", "--controllers", "lqr,dslc,nan-at-3", "--attack", "none,learned,best-response",
                  "--beta", "0.5", "--train-duration", "1", "--response-episodes", "1", "--workers", "1",
                  "--out", str(root / "sweep"), "--iae-start", "0", *short],
        "bench": ["bench", "--robots", "2", "--repeats", "1", "--warmup", "0", "--backends", "simulator",
                  "--out", str(root / "bench"), "--quiet"],
    }
    for sub in ("lmi", "train", "ta"):
        (root / sub).mkdir()
    codes = {name: main(argv) for name, argv in commands.items()}
    return root, codes


@pytest.mark.parametrize("command, folder, least", [
    ("run", "run", 1), ("lmi", "lmi", 1), ("train", "train", 1), ("train-attacker", "ta", 1),
    ("sweep", "sweep", 9 + 3 + 2), ("bench", "bench", 1)])
def test_every_json_file_is_strict(outputs, command, folder, least):
    root, codes = outputs
    assert codes[command] == 0
    texts = json_texts(root / folder)
    assert len(texts) >= least, sorted(texts)
    for name, text in texts.items():
        try:
            strict_parse(text)
        except ValueError as exc:
            pytest.fail(f"{folder}/{name} is not strict JSON: {exc}")


def test_non_finite_values_are_null_and_map_back(outputs):
    """The provoked non-finite numbers really are there, as null, and the reader restores them."""
    root, _ = outputs
    manifest = strict_parse((root / "run" / "manifest.json").read_text())
    assert manifest["config"]["reference"]["segments"] == [[None, 0.0, 0.0]]
    back = read_json(root / "run" / "manifest.json", nonfinite=NONFINITE)
    assert back["config"]["reference"]["segments"] == [[math.inf, 0.0, 0.0]]
    cells = [strict_parse(p.read_text()) for p in (root / "sweep" / "cells").glob("*nan-at-3.json")]
    assert len(cells) == 3
    assert all(c["status"] == "diverged" for c in cells)


def test_strict_writer_and_reader_known_answers():
    doc = {"a": np.bool_(True), "b": np.float64("nan"), "c": [np.inf, 1.0, -np.inf], "d": np.arange(2),
           "e": np.int32(3), "f": Path("x/y"), 4: np.float32(0.5)}
    assert strict_json(doc) == {"a": True, "b": None, "c": [None, 1.0, None], "d": [0, 1], "e": 3, "f": "x/y", "4": 0.5}
    assert json.loads(dumps(doc, indent=None)) == strict_json(doc)
    for bad in ("NaN", "[Infinity]", '{"a": -Infinity}'):
        with pytest.raises(ValueError):
            loads(bad)
    with pytest.raises(ValueError):
        loads("[" * 100_000 + "]" * 100_000)
    assert loads('{"IAE": null, "x": [null], "segments": [[null, 0]]}', nonfinite=NONFINITE) == \
        {"IAE": math.inf, "x": [None], "segments": [[math.inf, 0]]}
    # sweep files of the tagged format are still read
    assert restore_nonfinite({"IAE": {"$float": "inf"}, "m": [{"$float": "-inf"}]}, {}) == {"IAE": math.inf, "m": [-math.inf]}
    with pytest.raises(TypeError):
        dumps({"a": object()})


@pytest.mark.slow
def test_quick_study_writes_strict_json(tmp_path):
    out = tmp_path / "study"
    assert main(["study", "table-performance", "--quick", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    texts = json_texts(out)
    assert any(name.endswith("study.json") for name in texts)
    for name, text in texts.items():
        strict_parse(text)
