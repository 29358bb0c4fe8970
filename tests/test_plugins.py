"""Plug-in controllers: ``package.module:Class`` names and the ``dslc_workbench.controllers``
entry-point group, through run, sweep and study, in this process and in spawned workers."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pandas as pd
import pytest

from solvers import registry
from studies import sweep as S
from studies.cli import main

PLUGIN = '''
"""A proportional controller outside the workbench (a user's package)."""
import numpy as np

from workbench.controller import Controller


class Gain(Controller):
    name = "gain"

    def __init__(self, *, gain: float = 1.0):
        super().__init__()
        self.gain = float(gain)

    def reset(self, problem, rng):
        self.k = -self.gain * np.array([[0.0, 0.8, 1.5, 0.0], [1.0, 0.0, 0.0, 1.0]])

    def act(self, obs):
        return obs.x @ self.k.T                                                   # [M, 2]

    def summary(self):
        return {"plugin_calls": 1.0}


NotAController = 3


class NeedsProblem(Gain):
    """A constructor with a positional argument: not something the registry can build."""

    def __init__(self, problem, *, gain: float = 1.0):
        super().__init__(gain=gain)


class NeedsGain(Gain):
    def __init__(self, *, gain: float):
        super().__init__(gain=gain)
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """``myplug.ctrl:Gain`` importable here (sys.path) and in subprocesses (PYTHONPATH)."""
    root = tmp_path / "plugins"
    (root / "myplug").mkdir(parents=True)
    (root / "myplug" / "__init__.py").write_text("")
    (root / "myplug" / "ctrl.py").write_text(textwrap.dedent(PLUGIN))
    (root / "myplug" / "typo.py").write_text("class Broken(:\n    pass\n")
    (root / "myplug" / "raises.py").write_text("raise RuntimeError('licence server\\nunreachable')\n")
    (root / "myplug" / "bad.py").write_text(BAD_PLUGINS)
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setenv("PYTHONPATH", str(root))
    return "myplug.ctrl:Gain"


def one_line(capsys, argv, *needles):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    for needle in needles:
        assert needle in err[0], err
    return err[0]


def test_module_class_names_resolve_and_carry_their_options(plugin):
    from myplug.ctrl import Gain

    assert registry.controller_class(plugin) is Gain
    assert registry.make_controller(plugin, gain=2.0).gain == 2.0
    assert registry.entry(plugin) == ("myplug.ctrl", "Gain", {})


def test_run_and_sweep_with_two_spawned_workers(plugin, tmp_path, capsys):
    """A spawned worker knows nothing of this process's registry: it imports the class from the
    entry the job carries.  The numbers are those of the in-process run."""
    assert main(["run", "--controller", plugin, "--duration", "0.5", "--no-plot", "--quiet",
                 "--out", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "manifest.json").read_text())["controller"] == plugin
    argv = ["sweep", "--controllers", f"{plugin},lqr", "--beta", "0.3,0.6", "--attack", "linear", "--duration", "0.5", "--iae-start", "0",
            "--quiet"]
    assert main([*argv, "--workers", "2", "--out", str(tmp_path / "w2")]) == 0
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "w1")]) == 0
    two = pd.read_csv(tmp_path / "w2" / "runs.csv").drop(columns=list(S.TIMING_COLUMNS))
    one = pd.read_csv(tmp_path / "w1" / "runs.csv").drop(columns=list(S.TIMING_COLUMNS))
    pd.testing.assert_frame_equal(one, two)
    assert list(two.controller) == [plugin, "lqr", plugin, "lqr"] and set(two.status) == {"ok"}
    assert two[two.controller == plugin].Jc.ne(two[two.controller == "lqr"].Jc.values).all()


def test_entry_point_names_reach_spawned_workers(plugin, tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "entry_points", lambda: {"gain-plugin": plugin})
    monkeypatch.delitem(registry._REGISTRY, "gain-plugin", raising=False)
    assert "gain-plugin" in registry.available()
    sp = S.SweepSpec(controllers=("gain-plugin",), betas=(0.5,), seeds=2, attacks=("linear",),
                     config={"timing": {"duration": 0.5}, "metrics": {"iae_start": 0.0}})
    res = S.run_sweep(sp, tmp_path / "ep", workers=2, progress=False)
    assert [r["status"] for r in res.rows] == ["ok", "ok"]
    cell = json.loads(next((tmp_path / "ep" / "cells").glob("*.json")).read_text())
    assert cell["plugin_calls"] == 1.0                          # the plug-in's summary reached the record
    monkeypatch.delitem(registry._REGISTRY, "gain-plugin")


def test_study_with_a_plugin_controller(plugin, tmp_path):
    from studies.named import run_study

    res = run_study("attacker-linear", tmp_path / "study", quick=True, controllers=f"{plugin},lqr", workers=2,
                    progress=False, draw=False)
    rows = res[""].rows
    assert {r["controller"] for r in rows} == {plugin, "lqr"} and {r["status"] for r in rows} == {"ok"}


def test_misspelt_and_broken_names_are_one_line(plugin, tmp_path, capsys):
    out = str(tmp_path / "x")
    one_line(capsys, ["run", "--controller", "lqrr", "--out", out], "controller", "did you mean", "'lqr'")
    one_line(capsys, ["sweep", "--controllers", "dsl", "--out", out], "--controllers", "dslc")
    one_line(capsys, ["sweep", "--controllers", "myplug.ctrl:Gian", "--out", out], "--controllers", "no class 'Gian'")
    one_line(capsys, ["sweep", "--controllers", "myplug.ctrl:NotAController", "--out", out], "not a controller class")
    one_line(capsys, ["sweep", "--controllers", "no_such_pkg.mod:X", "--out", out], "cannot import no_such_pkg.mod")
    one_line(capsys, ["sweep", "--controllers", "my-plug:3x", "--out", out], "package.module:Class")
    assert not (tmp_path / "x").exists()


def test_examples_custom_controller_is_a_plugin(tmp_path):
    """The documented example class runs by its module:Class name (examples/ on sys.path)."""
    from pathlib import Path

    examples = Path(__file__).resolve().parents[1] / "examples"
    import sys

    sys.path.insert(0, str(examples))
    try:
        ctrl = registry.make_controller("custom_controller:ProportionalController", heading_gain=2.0)
        assert ctrl.gain[0, 2] == -2.0
    finally:
        sys.path.remove(str(examples))
    assert np.isfinite(ctrl.gain).all()


def test_the_protocol_example_of_docs_plugins_runs(tmp_path):
    """The controller class printed in docs/plugins.md is a working controller."""
    import re
    from pathlib import Path

    from workbench import Problem, Timing, evaluate, simulate

    text = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    namespace = {}
    exec(compile(block, "docs/plugins.md", "exec"), namespace)  # noqa: S102  (our own documentation)
    ctrl = namespace["Proportional"](gain=1.0)
    problem = Problem(robots=3, timing=Timing(duration=2.0))
    metrics = evaluate(simulate(problem, ctrl, np.random.default_rng(0)))
    zero = evaluate(simulate(problem, namespace["Proportional"](gain=0.0), np.random.default_rng(0)))
    assert metrics.status == "ok" and metrics.jc < zero.jc                  # the feedback reduces the cost


@pytest.mark.parametrize("module, needle", [("typo", "SyntaxError"), ("raises", "RuntimeError: licence server unreachable")])
def test_a_plugin_that_fails_to_import_is_one_line(plugin, tmp_path, capsys, module, needle):
    """Whatever a plug-in module raises at import, run and sweep print one line naming the field."""
    out = tmp_path / "x"
    name = f"myplug.{module}:Broken"
    one_line(capsys, ["run", "--controller", name, "--out", str(out)], "controller", f"cannot import myplug.{module}",
             needle)
    one_line(capsys, ["sweep", "--controllers", name, "--out", str(out)], "--controllers", needle)
    assert not out.exists()


def test_a_plugin_constructor_with_a_positional_argument_is_one_line(plugin, tmp_path, capsys):
    out = tmp_path / "x"
    name = "myplug.ctrl:NeedsProblem"
    one_line(capsys, ["run", "--controller", name, "--out", str(out)], "controller", "positional argument(s) problem")
    one_line(capsys, ["sweep", "--controllers", name, "--out", str(out)], "--controllers", "positional argument(s)")
    assert not out.exists()


def test_a_constructor_type_error_names_the_controller(plugin):
    """A required keyword option left out: the constructor's TypeError becomes a ConfigError."""
    from workbench.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        registry.make_controller("myplug.ctrl:NeedsGain")
    assert err.value.field == "controller.myplug.ctrl:NeedsGain" and "TypeError" in str(err.value)
    assert registry.make_controller("myplug.ctrl:NeedsGain", gain=3.0).gain == 3.0


def test_entry_scans_the_entry_points_once(plugin, monkeypatch):
    from workbench.errors import ConfigError

    scans = []

    def installed():
        scans.append(1)
        return {"gain-plugin": plugin}

    monkeypatch.setattr(registry, "entry_points", installed)
    monkeypatch.delitem(registry._REGISTRY, "gain-plugin", raising=False)
    assert registry.entry("gain-plugin") == ("myplug.ctrl", "Gain", {}) and len(scans) == 1
    assert registry.entry("gain-plugin") == ("myplug.ctrl", "Gain", {}) and len(scans) == 1  # registered now
    with pytest.raises(ConfigError, match="gain-plugin"):  # the unknown name's list of choices: the same scan
        registry.entry("gain-plugn")
    assert len(scans) == 2
    monkeypatch.delitem(registry._REGISTRY, "gain-plugin")


BAD_PLUGINS = """
import numpy as np
from workbench.controller import Controller


class WrongShape(Controller):
    def reset(self, problem, rng):
        pass

    def act(self, obs):
        return np.zeros(3)

    def manifest(self):
        return {}


class ActRaises(Controller):
    # fails in its second control call (a bug in the plug-in's own act)

    def reset(self, problem, rng):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        if self.calls == 2:
            raise KeyError("gain table")
        return np.zeros((obs.x.shape[0], 2))


class Raises(Controller):
    def __init__(self):
        raise RuntimeError("no licence")

    def reset(self, problem, rng):
        pass

    def act(self, obs):
        return np.zeros((obs.x.shape[0], 2))
"""


@pytest.mark.parametrize("cls, needles", [("WrongShape", ("controller:", "(3,)", "(2, 2)")),
                                          ("Raises", ("controller.myplug.bad:Raises", "RuntimeError: no licence")),
                                          ("ActRaises", ("controller.myplug.bad:ActRaises", "ActRaises.act raised",
                                                         "control step 1", "KeyError: 'gain table'"))])
def test_a_plugin_that_fails_at_run_time_is_one_line(plugin, tmp_path, capsys, cls, needles):
    out = tmp_path / "o"
    one_line(capsys, ["run", "--controller", f"myplug.bad:{cls}", "--duration", "0.3", "--out", str(out)], *needles)
    assert not out.exists()


def test_a_plugin_act_that_raises_in_a_sweep_is_a_recorded_cell_with_its_traceback(plugin, tmp_path):
    """In a sweep the same failure is a failing cell (the sweep goes on) whose record keeps the
    plug-in's own traceback, and a built-in's failure is not turned into a one-line error."""
    sp = S.SweepSpec(controllers=("myplug.bad:ActRaises",), robots=(2,), betas=(0.5,), seeds=1, attacks=("none",),
                     config={"timing": {"duration": 0.3}, "metrics": {"iae_start": 0.0}})
    res = S.run_sweep(sp, tmp_path / "s", workers=1, progress=False)
    assert res.counts["error"] == 1
    rec = json.loads(next((res.out / "cells").glob("*.json")).read_text())
    assert "ActRaises.act raised at control step 1" in rec["message"]
    assert "KeyError: 'gain table'" in rec["traceback"] and "in act" in rec["traceback"]
    assert registry.is_builtin("dslc") and not registry.is_builtin("myplug.bad:ActRaises")



def test_the_abstract_base_class_is_not_a_controller(tmp_path, capsys):
    out = tmp_path / "x"
    one_line(capsys, ["run", "--controller", "workbench.controller:Controller", "--out", str(out)], "controller",
             "does not implement reset and act")
    assert not out.exists()
