"""``attacker-linear``: DSLC, DRHRL and DRMPC on 6 robots under the paper's destabilizing
attack u_a = K x (Fig. six-robots-attack-model), beta = 0.5 and 1.  The paper's claim
(``attacker_linear.csv``): DSLC still stabilizes the team under this unseen attack.
"""

from __future__ import annotations

from ..sweep import SweepSpec
from . import paper
from .base import PAPER_METRICS, Study, StudyResult, paired_findings, stability_findings


def findings(result: StudyResult) -> list:
    """The paper's claim (no DSLC run diverged), and DSLC's IAE against DRHRL's and DRMPC's."""
    runs = result.runs()
    return (stability_findings(runs, "DSLC stabilizes the team under the u_a = K x attack, as the paper claims",
                               controllers=("dslc",))
            + paired_findings(runs, "DSLC has a lower IAE than DRHRL", "dslc", "drhrl")
            + paired_findings(runs, "DSLC has a lower IAE than DRMPC", "dslc", "drmpc"))


STUDY = Study(
    name="attacker-linear",
    help="dslc, drhrl, drmpc on 6 robots under the u_a = K x attacker, beta 0.5 and 1",
    summary="the u_a = K x attacker",
    sweeps={"": SweepSpec(controllers=("dslc", "drhrl", "drmpc"), robots=(6,), betas=(0.5, 1.0), seeds=1,
                          attacks=("linear",), config=PAPER_METRICS, curves=True)},
    order=50,
    kind="paper",
    paper=paper.tables_of("attacker-linear"),
    findings=findings,
)
