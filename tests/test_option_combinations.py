"""Valid input never crashes (issue 16, class 5): every combination of ``workbench lmi``'s
enum options, and every value of the shared problem options, at the smallest size.

Property checked for each combination: the command either succeeds (exit 0) and writes a
strict-JSON document (or a CSV) that records the options it was given, or refuses the
combination as unsupported with exit 2 and one line naming one of the options involved.  Never
a traceback, never another exit code.  (``workbench lmi --robots 2 --beta 0.1 --structure full
--out P.json`` once crashed with "not JSON serialisable: bool".)
"""

from __future__ import annotations

import csv
import itertools
import json

import pytest

from studies.cli import main

FORMULATIONS = ("mean-square", "continuous")
STRUCTURES = ("block", "full")
ATTACKERS = ("worst", "fixed")
ROUTES = ("auto", "direct", "decomposed")
PRESETS = ("paper", "consistent")
LMI_FIELDS = ("--route", "--attacker", "--structure", "--formulation")


def strict(text):
    def refuse(name):
        raise ValueError(name)

    return json.loads(text, parse_constant=refuse)


def run_lmi(tmp_path, capsys, formulation, structure, attacker, route, preset, sweep):
    out = tmp_path / ("s.csv" if sweep else "P.json")
    code = main(["lmi", "--robots", "2", "--beta", "0:0.1:0.1" if sweep else "0.1", "--formulation", formulation,
                 "--structure", structure, "--attacker", attacker, "--route", route, "--preset", preset,
                 "--out", str(out), "--quiet", "--force"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and any(f in lines[0] for f in LMI_FIELDS), err
        return
    assert code == 0, err
    if sweep:
        rows = list(csv.DictReader(out.open()))
        assert [float(r["beta"]) for r in rows] == [0.0, 0.1]
        assert {r["formulation"] for r in rows} == {formulation} and {r["structure"] for r in rows} == {structure}
        assert {r["feasible"] for r in rows} <= {"True", "False"}
    else:
        doc = strict(out.read_text())
        assert (doc["formulation"], doc["structure"], doc["preset"]) == (formulation, structure, preset)
        assert doc["route"] in ("direct", "decomposed") and (route == "auto" or doc["route"] == route)
        assert isinstance(doc["feasible"], bool) and isinstance(doc["inequality_holds"], bool)
        if doc["feasible"]:
            assert len(doc["P"]) == 2


COMBOS = list(itertools.product(FORMULATIONS, STRUCTURES, ATTACKERS, ROUTES))


@pytest.mark.parametrize("k", range(len(COMBOS)))
def test_every_lmi_combination_runs_or_is_refused_in_one_line(k, tmp_path, capsys):
    """All 24 formulation x structure x attacker x route combinations; the preset and the
    single-beta / sweep mode alternate so that each appears with every structure."""
    formulation, structure, attacker, route = COMBOS[k]
    run_lmi(tmp_path, capsys, formulation, structure, attacker, route, PRESETS[k % 2], sweep=(k // 2) % 2 == 1)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(itertools.product(FORMULATIONS, STRUCTURES, ATTACKERS, ROUTES, PRESETS,
                                                         (False, True))))
def test_every_lmi_combination_full_product(combo, tmp_path, capsys):
    run_lmi(tmp_path, capsys, *combo)


def _problem_variants():
    from workbench.attacks import MODELS
    from workbench.reference import KINDS
    from workbench.tasks import KINDS as TASKS

    out = [("--task", t) for t in TASKS] + [("--reference", r) for r in KINDS] + [("--preset", p) for p in PRESETS]
    return out + [("--attack", a) for a in MODELS]


@pytest.mark.parametrize("flag, value", _problem_variants())
def test_every_problem_option_value_runs(flag, value, tmp_path, capsys):
    """Each value of each enum of the shared problem options, through ``run`` (a learned attack
    replays a policy trained here first)."""
    extra = []
    if value == "learned":
        pol = tmp_path / "pol.npz"
        assert main(["train", "--duration", "0.5", "--beta", "0.5", "--quiet", "--out", str(pol)]) == 0
        extra = ["--attack-policy", str(pol), "--beta", "0.5"]
    if value == "segments":   # the kind needs the user's segments (the default's last duration is inf)
        cfg = tmp_path / "seg.toml"
        cfg.write_text("[reference]\nsegments = [[0.3, 0.1, 0.0], [1.0, 0.0, 0.1]]\n")
        extra = ["--config", str(cfg)]
    code = main(["run", flag, value, *extra, "--duration", "0.5", "--quiet", "--no-plot", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "Traceback" not in err
    manifest = strict((tmp_path / "o" / "manifest.json").read_text())
    section = {"--task": "task", "--reference": "reference", "--preset": "costs", "--attack": "attack"}[flag]
    key = {"--preset": "preset", "--attack": "model"}.get(flag, "kind")
    assert manifest["config"][section][key] == value
