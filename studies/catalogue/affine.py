"""``affine``: the paper's Section VI affine formation (4 robots, arc-line reference), DSLC
against DRHRL, beta = 0.5 and 1, under the attacker learned alongside DSLC.  The paper's
values are its real-robot experiment (``affine_experiment.csv``, ``affine_completion.csv``):
the study is their simulation.
"""

from __future__ import annotations

from ..sweep import SweepSpec
from . import paper
from .base import PAPER_METRICS, Study, StudyResult, paired_findings, stability_findings


def findings(result: StudyResult) -> list:
    """DSLC's IAE below DRHRL's (the paper's experiment table), and no DSLC run diverged."""
    runs = result.runs()
    return (paired_findings(runs, "DSLC has a lower IAE than DRHRL, as the paper's experiments show", "dslc", "drhrl")
            + stability_findings(runs, "DSLC keeps the affine formation stable", controllers=("dslc",)))


STUDY = Study(
    name="affine",
    help="Sec. VI affine formation (4 robots, arc-line): dslc vs drhrl, beta 0.5 and 1",
    summary="Section VI affine formation",
    sweeps={"": SweepSpec(controllers=("dslc", "drhrl"), robots=(4,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                          config={"task": {"kind": "affine"}, "reference": {"kind": "arc-line"}, **PAPER_METRICS},
                          curves=True)},
    order=70,
    kind="paper",
    paper=paper.tables_of("affine"),
    findings=findings,
)
