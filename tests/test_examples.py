"""Every example runs, and the run uses the settings its file gives (issue 15, examples)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from studies.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TOMLS = sorted(EXAMPLES.glob("*.toml"))


def documented_controller(path: Path) -> str:
    """The controller of the file's ``# Run:`` line (each example says how it is meant to run)."""
    for line in path.read_text().splitlines():
        if line.startswith("# Run:") and "--controller" in line:
            return line.split("--controller", 1)[1].split()[0]
    raise AssertionError(f"{path.name} has no '# Run: ... --controller NAME' line")


def test_there_are_examples():
    assert {p.name for p in TOMLS} >= {"ring8_circle.toml", "per_robot_beta.toml", "affine.toml",
                                       "containment.toml", "consistent_preset.toml", "drmpc_options.toml"}


@pytest.mark.parametrize("path", TOMLS, ids=lambda p: p.stem)
def test_example_config_runs_and_is_honoured(path, tmp_path):
    """Run with its documented controller; every setting of the file is the one the run used:
    the problem sections as resolved in the manifest, and the controller's options as the
    controller itself reports them (not the echo of the parsed file)."""
    out = tmp_path / "run"
    controller = documented_controller(path)
    code = main(["run", "--config", str(path), "--controller", controller, "--duration", "1", "--no-plot",
                 "--quiet", "--out", str(out)])
    assert code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    used = manifest["config"]
    given = tomllib.loads(path.read_text())
    if "robots" in given:
        assert used["robots"] == given["robots"]
    for section, values in given.items():
        if not isinstance(values, dict) or section == "controller":
            continue
        for key, value in values.items():
            if (section, key) == ("timing", "duration"):
                continue  # overridden by the flag above, on purpose
            got = used[section][key]
            assert (list(got) if isinstance(got, (list, tuple)) else got) == value, (section, key)
    reported = manifest["controller_manifest"]
    for key, value in given.get("controller", {}).get(controller, {}).items():
        assert reported[key] == value, key


def test_example_controller_options_are_not_the_defaults():
    """Otherwise the check above could not tell a file that is read from one that is ignored."""
    import inspect

    from solvers.registry import controller_class

    for path in TOMLS:
        for name, options in tomllib.loads(path.read_text()).get("controller", {}).items():
            defaults = {k: p.default for k, p in inspect.signature(controller_class(name).__init__).parameters.items()}
            changed = [k for k, v in options.items() if defaults.get(k) != v]
            assert changed, f"{path.name}: [controller.{name}] only repeats defaults"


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
