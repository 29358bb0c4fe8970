"""``heterogeneous-beta``: DSLC on 6 robots under the paper's four per-robot attack
probability vectors (Fig. six-robots-different).  The paper's claim
(``heterogeneous_beta.csv``): DSLC is effective (stabilizes the team) under each of them.
"""

from __future__ import annotations

from ..sweep import SweepSpec
from . import paper
from .base import PAPER_METRICS, Study, StudyResult, split_findings

#: The paper's per-robot attack probabilities (Fig. six-robots-different).
VECTORS = ((0.4, 0.8, 0.6, 0.6, 0.4, 0.4), (0.3, 0.2, 0.3, 0.5, 0.2, 0.6),
           (0.3, 0.5, 0.4, 1.0, 0.9, 0.3), (0.9, 0.3, 0.5, 0.1, 0.1, 0.9))


def findings(result: StudyResult) -> list:
    """The paper's claim per beta vector: no DSLC run diverged."""
    runs = result.runs()
    runs = runs[(runs["status"] != "error") & (runs["controller"] == "dslc")]
    cells = [(f"beta = {beta}", (sel["status"] != "diverged").all(),
              f"{int((sel['status'] == 'diverged').sum())} of {len(sel)} runs diverged")
             for beta, sel in runs.groupby("beta", sort=False)]
    return split_findings("DSLC stabilizes the team under per-robot attack probabilities, as the paper claims", cells)


STUDY = Study(
    name="heterogeneous-beta",
    help="dslc on 6 robots under the paper's four per-robot beta vectors",
    summary="per-robot beta vectors",
    sweeps={"": SweepSpec(controllers=("dslc",), robots=(6,), betas=VECTORS, seeds=1, attacks=("learned",),
                          config=PAPER_METRICS, curves=True)},
    order=60,
    kind="paper",
    paper=paper.tables_of("heterogeneous-beta"),
    findings=findings,
)
