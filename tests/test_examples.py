"""Every example runs, and the run uses the settings its file gives (issue 15, examples)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from studies.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TOMLS = sorted(EXAMPLES.glob("*.toml"))
CONTROLLER = {"drmpc_options.toml": "drmpc"}


def test_there_are_examples():
    assert {p.name for p in TOMLS} >= {"ring8_circle.toml", "per_robot_beta.toml", "affine.toml",
                                       "containment.toml", "consistent_preset.toml", "drmpc_options.toml"}


@pytest.mark.parametrize("path", TOMLS, ids=lambda p: p.stem)
def test_example_config_runs_and_is_honoured(path, tmp_path):
    out = tmp_path / "run"
    controller = CONTROLLER.get(path.name, "lqr")
    code = main(["run", "--config", str(path), "--controller", controller, "--duration", "1", "--no-plot",
                 "--quiet", "--out", str(out)])
    assert code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    used = manifest["config"]
    given = tomllib.loads(path.read_text())
    if "robots" in given:
        assert used["robots"] == given["robots"]
    for section, values in given.items():
        if not isinstance(values, dict) or section in ("controller", "timing"):
            continue
        for key, value in values.items():
            got = used[section][key]
            assert (list(got) if isinstance(got, (list, tuple)) else got) == value, (section, key)
    for key, value in given.get("controller", {}).get(controller, {}).items():
        assert manifest["controller_options"].get(key, used["controller"][controller][key]) == value


def test_custom_controller_example_runs(monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(EXAMPLES))  # importable by name, as the registry imports it
    example = importlib.import_module("custom_controller")
    results = example.main(["--duration", "2"])
    assert set(results) == {"proportional", "lqr"}
    assert all(m.status == "ok" for m in results.values())


def test_config_layout_in_the_docstring_is_valid_toml():
    from workbench import config as wb_config

    doc = wb_config.__doc__
    block = doc.split("::", 1)[1].split("\n\nEvery section")[0]
    text = "\n".join(line[4:] for line in block.splitlines())
    cfg = wb_config.from_dict(tomllib.loads(text))
    assert cfg.problem.robots == 4 and cfg.problem.attack.probability == 0.5
    assert cfg.controller_options == {"dslc": {"iterations": 1}}
