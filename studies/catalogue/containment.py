"""``containment``: the paper's Section VI containment (4 leaders, one joining at t = 10 s, 1
follower, line-arc-line reference), DSLC against DRHRL, beta = 0.5 and 1, under the attacker
learned alongside DSLC.  The paper's values are its real-robot experiment
(``containment_experiment.csv``, ``containment_completion.csv``): the study is their simulation.
"""

from __future__ import annotations

from ..sweep import SweepSpec
from . import paper
from .base import PAPER_METRICS, Study, StudyResult, paired_findings, stability_findings


def findings(result: StudyResult) -> list:
    """DSLC's IAE below DRHRL's (the paper's experiment table), and no DSLC run diverged."""
    runs = result.runs()
    return (paired_findings(runs, "DSLC has a lower IAE than DRHRL, as the paper's experiments show", "dslc", "drhrl")
            + stability_findings(runs, "DSLC keeps the containment stable", controllers=("dslc",)))


STUDY = Study(
    name="containment",
    help="Sec. VI containment (4 leaders, one joins at 10 s, 1 follower): dslc vs drhrl",
    summary="Section VI containment, a leader joining at t = 10 s",
    sweeps={"": SweepSpec(controllers=("dslc", "drhrl"), robots=(5,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                          config={"task": {"kind": "containment", "join_time": 10.0},
                                  "reference": {"kind": "line-arc-line"}, **PAPER_METRICS}, curves=True)},
    order=80,
    kind="paper",
    paper=paper.tables_of("containment"),
    findings=findings,
)
