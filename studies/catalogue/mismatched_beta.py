"""``mismatched-beta``: policies trained at one attack probability deployed at others (the
paper's Fig. deploy-different): 6 robots; trained at beta = 0.4 (deployed at 0.1, 0.2, 0.3,
0.5, sub-folder ``trained-0.4``) and at 0.7 (deployed at 0.6, 0.8, 0.9, 1, ``trained-0.7``),
frozen, next to their starts.  The paper's claim (``mismatched_beta.csv``): the deployed policy
stabilizes the team.
"""

from __future__ import annotations

from ..sweep import SweepSpec
from . import paper
from .base import DEPLOYED_AND_FROZEN, PAPER_METRICS, Study, StudyResult, stability_findings


def _deployed(train_beta: float, betas: tuple) -> SweepSpec:
    return SweepSpec(controllers=("dslc-deployed", "frozen"), robots=(6,), betas=betas, seeds=1, attacks=("learned",),
                     train_beta=train_beta, config=PAPER_METRICS, curves=True, **DEPLOYED_AND_FROZEN)


def findings(result: StudyResult) -> list:
    """The paper's claim per sweep (training beta): no run of the deployed policy diverged."""
    return [f for sub in result.folders
            for f in stability_findings(result.runs(sub), f"the policy trained at beta = {sub.split('-')[-1]} "
                                        "stabilizes the team at the other beta, as the paper claims",
                                        controllers=("dslc-deployed",))]


STUDY = Study(
    name="mismatched-beta",
    help="policies trained at beta 0.4 and 0.7 deployed at other beta (M 6), with starts",
    summary="policies trained at beta = 0.4 and 0.7 deployed at other beta, next to their starts",
    sweeps={"trained-0.4": _deployed(0.4, (0.1, 0.2, 0.3, 0.5)), "trained-0.7": _deployed(0.7, (0.6, 0.8, 0.9, 1.0))},
    order=40,
    kind="paper",
    paper=paper.tables_of("mismatched-beta"),
    findings=findings,
)
