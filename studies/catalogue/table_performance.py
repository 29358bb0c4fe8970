"""``table-performance``: the paper's table of IAE, ITAE and J_c (access-control-performance).

DSLC, DRHRL, their untrained start ``frozen`` (DSLC's certificate start) and DRMPC on 2, 4 and
6 robots, beta = 0, 0.1, ..., 1, under the attacker learned alongside DSLC; the costate rows
(``*-costate-certificate``, ``*-costate-random``: the authors' critic and rates, random start
U[-0.5, 0.5)) beside the value rows.  J_p curves and trajectories of seed 0 (``--quick``:
the comparison figures only).  The paper's
values are ``table_performance.csv`` (and its general-formation experiments, the nearest
simulated setting of which is this study) in ``table_performance.toml``.

Findings: the paper's reading of its table, DSLC below DRHRL and DRMPC, and learning below its
start, each per (attack, M, beta) where the paired difference over the seeds lies below 0; and
DRMPC's solves converging.
"""

from __future__ import annotations

from ..sweep import SweepSpec, beta_label, parse_values
from . import paper
from .base import (PAPER_METRICS, Study, StudyResult, costate_labels, paired_findings, shown, split_findings,
                   sweep_figures)

#: table-performance covers beta = 0, 0.1, ..., 1, as the paper's table does.
TABLE_BETAS = parse_values("0:1:0.1", "beta")
#: The costate rows (beside dslc, drhrl and frozen from the certificate).
PERFORMANCE_COSTATE = costate_labels()
#: (claim, first, second): first has the lower IAE, as the paper claims or as learning should give.
CLAIMS = (("DSLC has a lower IAE than DRHRL, as the paper's table claims", "dslc", "drhrl"),
          ("DSLC has a lower IAE than DRMPC, as the paper's table claims", "dslc", "drmpc"),
          ("DSLC's learning improves on its untrained start", "dslc", "frozen"),
          ("with the costate critic from a random start, DSLC has a lower IAE than DRHRL",
           "dslc-costate-random", "drhrl-costate-random"))


def findings(result: StudyResult) -> list:
    """:data:`CLAIMS`, per (attack, M, beta) (:func:`~studies.catalogue.base.paired_findings`),
    and DRMPC's min-max solves converging (a mean unconverged fraction of 0 in every cell of
    ``table_performance.csv``)."""
    runs = result.runs()
    out = [f for claim, first, second in CLAIMS for f in paired_findings(runs, claim, first, second)]
    if result.has("table_performance.csv"):
        tab = result.table("table_performance.csv")
        cells = [(f"{r['attack']}, M = {col.rsplit('_M', 1)[1]}, beta = {beta_label(r['beta'])}", r[col] == 0,
                  f"unconverged fraction {shown(r[col])}")
                 for _, r in tab[tab.controller.astype(str).str.startswith("drmpc")].iterrows()
                 for col in tab.columns if col.startswith("unconverged_fraction_mean_M") and r[col] == r[col]]
        out += split_findings("DRMPC's min-max solves converge (mean unconverged fraction 0)", cells)
    return out


STUDY = Study(
    name="table-performance",
    help="paper's IAE/ITAE/J_c table: dslc, drhrl, frozen (value, costate), drmpc; M 2-6",
    summary="IAE/ITAE/J_c for 2, 4, 6 robots, beta = 0, 0.1, .., 1 (IAE from t = 0)",
    sweeps={"": SweepSpec(controllers=("dslc", "drhrl", "frozen", *PERFORMANCE_COSTATE, "drmpc"), robots=(2, 4, 6),
                          betas=TABLE_BETAS, seeds=5, attacks=("learned",), config=PAPER_METRICS, curves=True,
                          backends={k: v[0] for k, v in PERFORMANCE_COSTATE.items()},
                          options={k: v[1] for k, v in PERFORMANCE_COSTATE.items()})},
    order=10,
    kind="paper",
    paper=paper.tables_of("table-performance"),
    findings=findings,
    # the quick version's 66 cells would get 99 J_p and trajectory figures, which take longer
    # to draw than the cells to run; it draws the comparison figures only
    quick_figures=sweep_figures,
)
