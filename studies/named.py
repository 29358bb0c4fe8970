"""Named studies: the paper's tables and figures as sweeps (``workbench study NAME``).

Each study is defined once, in :data:`STUDIES`, as one or more :class:`~studies.sweep.SweepSpec`
plus the figures drawn from the cells' curve files; adding a study is adding one entry.
``--quick`` shrinks a study (t_sim = 10 s, the first and last beta, 100 and 1000 robots cut
to 8 and 12, one seed; then the study's own ``quick`` fields, which keep three seeds and M = 2,
4 for ``learning-ablation``, M = 2 for ``exploitability`` and ``attack-authority``) so that it
runs in about a minute; it keeps the study's controllers and attack unless ``--controllers`` / ``--attack``
override them (the tests use ``--controllers lqr --attack linear``, which needs no learner).

Measurement window: the paper's studies integrate the IAE from t = 0, as the paper's
eq. assess_control_performance does (``metrics.iae_start = 0``; ``--iae-start`` changes it,
and every sweep manifest and ``study.json`` record it).

Frozen rows (a learner's initial policy, never updated, beside the learners, so that a reader
sees what learning adds): ``table-performance`` (``frozen``: DSLC's certificate start),
``scalability`` and ``mismatched-beta`` (``frozen``: the weights the deployed policy's training
started from), ``learning-ablation`` (``frozen-<init>`` for each init, and
``frozen-drhrl-certificate``), ``exploitability`` and ``attack-authority`` (``frozen``).
``compute-time``, ``attacker-linear``, ``heterogeneous-beta``, ``affine`` and ``containment``
have none (``--controllers`` adds one, e.g. ``--controllers dslc,drhrl,frozen``).

Every study writes, besides its own figures, the comparison figures of ``workbench plot``
(:func:`studies.plot_command.plot_sweep`: metric against beta and against team size per
controller with 95 % CI bands, J_p curves of every controller on one axes) and a ``.md`` and
``.tex`` next to every ``table_*.csv`` (:func:`studies.tables.write_companions`).

==================== =====================================================================
table-performance    IAE / ITAE / J_c of dslc, drhrl, frozen, drmpc; M = 2, 4, 6;
                     beta = 0, 0.1, .., 1; learned attack; J_p curves and trajectories; the
                     costate rows (``*-costate-certificate``, ``*-costate-random``: the authors'
                     critic and rates, random start U[-0.5, 0.5)) beside the value rows
compute-time         per-call compute time of dslc and drmpc at the paper's (M, beta) pairs,
                     M = 2, 4, 6, 100 (drmpc up to 6 robots, as in the paper); linear attack
scalability          dslc policy trained on 2 robots (one per beta), deployed frozen on 100 and
                     1000 robots, next to the weights that training started from (frozen);
                     beta = 0.1 .. 1; rbar_i curves
mismatched-beta      6 robots; policies trained at beta = 0.4 (deployed at 0.1, 0.2, 0.3, 0.5)
                     and 0.7 (deployed at 0.6, 0.8, 0.9, 1), frozen, next to their starts
attacker-linear      6 robots, u_a = K x attacker (the paper's K), beta = 0.5, 1
heterogeneous-beta   6 robots, dslc, the paper's four per-robot beta vectors
affine               Section VI affine formation (4 robots, arc-line reference), dslc vs drhrl,
                     beta = 0.5, 1
containment          Section VI containment (4 leaders, one joining at t = 10 s, 1 follower,
                     line-arc-line reference), dslc vs drhrl, beta = 0.5, 1
learning-ablation    what learning adds: dslc, drhrl and frozen from the certificate, nominal
                     and random inits, the costate learners and their frozen starts from the
                     certificate and random (U[-0.5, 0.5)) inits, and lqr; beta = 0, 0.5, 1; M = 2, 4, 8, 12; linear and learned
                     attacks; 5 seeds; ``table_learning_ablation.csv`` and IAE-against-beta
                     figure (``--quick``: M = 2, 4, three seeds)
exploitability       every defender (dslc, drhrl, frozen, lqr, drmpc) under no attack, the
                     paper's linear attack, the transferred DSLC-trained attacker
                     (``dslc-learned``) and its own best-response attacker; beta = 0.5, 1;
                     M = 2, 4; 5 seeds; ``table_exploitability.csv`` (worst attack,
                     exploitability, whether the best response was weaker than a transferred
                     attack) and a bar figure (``--quick``: M = 2, 1 seed, 3 actor-critic
                     episodes, a smaller search)
attack-authority     ratio = attack bound / defence bound in 0.25, 0.5, 1, 1.5, 2 (defence box
                     fixed); lqr, frozen, dslc, drhrl, drmpc; beta = 0.5, 1; M = 2, 4 (drmpc
                     2 only); 5 seeds;
                     unattacked and under a DSLC-trained attacker trained at each bound;
                     ``table_attack_authority.csv``, ``breakdown_attack_authority.csv`` and
                     IAE-against-ratio figure (``--quick``: M = 2, ratios 0.25, 1, 2, 1 seed)
==================== =====================================================================

Adversarial studies
-------------------
``exploitability`` judges each defender by the worst attack it concedes
(``/work/wt/shared/design/evaluation.md``, principle 2): the best response is found against
that defender, one per (defender, M, beta), seeded from the base seed, by a black-box CMA-ES
search on closed-loop rollouts of the defender as deployed (:mod:`studies.best_response`,
budget :data:`EXPLOITABILITY_SEARCH`, ``--quick`` :data:`EXPLOITABILITY_QUICK_SEARCH`) started
from the actor-critic trainer's result (:mod:`workbench.adversary`), the DSLC-trained attacker
and the linear attack, so it is a lower bound on the damage the defender concedes. Every attack
of a defender is scored on the same draws (``paired_attacks``); where the best response does
less damage than a transferred attack (the paired difference's 95 % interval below 0, with one
seed the difference itself) the search did not find the worst case, and the table says so
(``best_response_weaker``) instead of reporting it as robustness.  ``exploitability`` = IAE under
the worst attack minus IAE unattacked.  :data:`COSTATE_DEFENDERS` adds the learners with the
costate critic as rows ``<name>-costate``.

``attack-authority`` varies the attack box against the fixed defence box.  Its attack is the
attacker trained alongside DSLC *at each bound* (the issue's measurements used that attacker:
it is the attack the paper's learner prepares for, and at every bound it sits where the
learner's own maximiser puts it); a best response per (controller, bound) would take 100
trainings of 32 closed-loop runs each on this grid, where the DSLC-trained attacker takes 20
single runs.  ``--attack`` replaces it (``linear``, ``best-response``).  The unattacked runs are made at every
bound, because DSLC's learner and DRMPC plan against the attack box even when no attack comes.
DRMPC runs on 2 robots only: its min-max over a larger attack box costs much more (measured, 2
robots, 20 s, unattacked: 4 s per run at ratio 0.25, 15 s at 0.5 and about 95 s at 1.5 with
beta = 1), which would make the 4-robot cells alone take hours on two cores.
The breakdown ratio of a (controller, beta, M) is the smallest ratio at which the median IAE
exceeds 10 times the unattacked median at that ratio, or at least half the runs diverge
(:func:`studies.tables.breakdown_table`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace

import click
import numpy as np

from workbench.errors import ConfigError

from .sweep import ATTACKS, SweepSpec, beta_label, parse_values, plan, run_sweep

BETAS = parse_values("0.1:1:0.1", "beta")
#: table-performance covers beta = 0, 0.1, ..., 1, as the paper's table does.
TABLE_BETAS = parse_values("0:1:0.1", "beta")
#: The paper's eq. assess_control_performance integrates the IAE from t = 0.
PAPER_METRICS = {"metrics": {"iae_start": 0.0}}
DEPLOYED = {"backends": {"dslc-deployed": "dslc"}, "options": {"dslc-deployed": {"policy": "@trained", "learn": False}}}
#: A deployment study's frozen row: the weights the deployed policy's training started from,
#: deployed the same way, so the table shows what the training added.
DEPLOYED_AND_FROZEN = {"backends": {"dslc-deployed": "dslc", "frozen": "frozen"},
                       "options": {"dslc-deployed": {"policy": "@trained", "learn": False},
                                   "frozen": {"policy": "@initial"}}}
#: The paper's per-robot attack probabilities (Fig. six-robots-different).
HETEROGENEOUS = ((0.4, 0.8, 0.6, 0.6, 0.4, 0.4), (0.3, 0.2, 0.3, 0.5, 0.2, 0.6),
                 (0.3, 0.5, 0.4, 1.0, 0.9, 0.3), (0.9, 0.3, 0.5, 0.1, 0.1, 0.9))
#: The paper's computation-time table: (robots, beta) pairs.
COMPUTE_PAIRS = ((2, 0.1), (2, 0.4), (2, 0.7), (4, 0.2), (4, 0.5), (4, 0.8), (6, 0.3), (6, 0.6), (6, 0.9),
                 (100, 0.1), (100, 0.4), (100, 0.7))


#: The costate learner with the authors' public settings (rates 0.4 / 0.2 / 0.2; gamma, the
#: feature scale and the biases at their defaults, which are the authors').
COSTATE_AUTHORS = {"critic": "costate", "eta_c": 0.4, "eta_s": 0.2, "eta_a": 0.2}
#: The authors' half-width of the random initial weights (the value learner's default is 0.05).
AUTHORS_INIT_SCALE = 0.5


def costate_labels(inits=("certificate", "random")) -> dict:
    """label -> (back-end, options, (controller, init)) of the costate rows of a study:
    ``dslc-costate-<init>``, ``drhrl-costate-<init>`` and ``frozen-costate-<init>`` (DSLC's
    costate start; for ``certificate`` also ``frozen-drhrl-costate-certificate``), with
    :data:`COSTATE_AUTHORS`; ``random`` draws with :data:`AUTHORS_INIT_SCALE`.  The runs'
    ``critic`` column tells these rows from the value rows of the same (controller, init)."""
    out = {}
    for init in inits:
        extra = {"init": init, **({"init_scale": AUTHORS_INIT_SCALE} if init == "random" else {})}
        for ctrl in ("dslc", "drhrl"):
            out[f"{ctrl}-costate-{init}"] = (ctrl, {**COSTATE_AUTHORS, **extra}, (ctrl, init))
        out[f"frozen-costate-{init}"] = ("frozen", {"critic": "costate", **extra}, ("frozen", init))
        if init == "certificate":
            out["frozen-drhrl-costate-certificate"] = ("frozen", {"critic": "costate", **extra, "attacker": False},
                                                       ("frozen-drhrl", init))
    return out


def ablation_labels(inits=("certificate", "nominal", "random"), costate_inits=("certificate", "random")) -> dict:
    """label -> (back-end, options, (controller, init)) of the learning-ablation grid.

    dslc, drhrl and frozen for every init, the costate rows of :func:`costate_labels` for
    ``costate_inits``, and the ``lqr`` reference; ``frozen`` is DSLC's initial policy.  DRHRL's certificate start is not DSLC's, so its own frozen start is the
    extra row ``frozen-drhrl`` / certificate (for nominal and random the two starts are the same
    policy: the same LQR, the same draws).

    The two certificate starts (measured, ``solvers.dslc`` ``_init_certificate`` and
    :func:`workbench.terminal_penalty.terminal_penalty`): DRHRL's is the beta = 0 certificate's
    own graph-structured gain K_s.  DSLC's comes from the run's beta; with the ``paper`` cost
    preset the mean-square certificate does not exist for any beta > 0 (measured at M = 2 and
    4: the attack's R_a is too cheap), so the penalty falls back to the beta = 0 certificate's
    P (``feasible`` False) and DSLC's actor is the best response -R_s^-1 B_i' P_i to that P on the own block,
    not K_s.  The two actors therefore coincide at beta = 0 only (at beta = 0.5, M = 2 they
    differ by 0.90 in the largest weight, and the IAE of one run by about 1 %).  Tables made
    before the mean-square certificate showed the two rows identical at every beta; they are
    not, with this code.
    """
    out = {}
    for init in inits:
        for ctrl in ("dslc", "drhrl", "frozen"):
            out[f"{ctrl}-{init}"] = (ctrl, {"init": init}, (ctrl, init))
        if init == "certificate":
            out["frozen-drhrl-certificate"] = ("frozen", {"init": init, "attacker": False}, ("frozen-drhrl", init))
    out.update(costate_labels(costate_inits))
    out["lqr"] = ("lqr", {}, ("lqr", ""))   # the reference: the beta = 0 local LQR the nominal start copies
    return out


ABLATION = ablation_labels()
#: The costate rows of table-performance (beside dslc, drhrl and frozen from the certificate).
PERFORMANCE_COSTATE = costate_labels()
#: The defenders of the exploitability study.
DEFENDERS = ("dslc", "drhrl", "frozen", "lqr", "drmpc")
#: Learners of the exploitability study that also run with the costate critic, as the rows
#: ``<name>-costate`` (the options of :func:`costate_labels`, from the certificate).
COSTATE_DEFENDERS: tuple = ("dslc", "drhrl", "frozen")
#: Black-box search of the exploitability study's best responses (:class:`studies.best_response.SearchSettings`).
EXPLOITABILITY_SEARCH = {"population": 8, "generations": 6, "training_seeds": 2, "validation_seeds": 5,
                         "finalists": 3}
#: ... and of its ``--quick`` version.
EXPLOITABILITY_QUICK_SEARCH = {"population": 8, "generations": 4, "training_seeds": 2, "validation_seeds": 4,
                               "finalists": 2}


def exploitability_spec() -> SweepSpec:
    """The exploitability study's sweep: every defender (and the costate rows of
    :data:`COSTATE_DEFENDERS`) under every attack, the attacks paired seed by seed."""
    costate = {f"{name}-costate": name for name in COSTATE_DEFENDERS}
    rows = costate_labels(("certificate",))   # frozen takes no learning rates
    options = {label: dict(rows[f"{name}-costate-certificate"][1]) for label, name in costate.items()}
    return SweepSpec(controllers=DEFENDERS + tuple(costate), robots=(2, 4), betas=(0.5, 1.0), seeds=5,
                     attacks=("none", "linear", "learned", "best-response"), config=PAPER_METRICS,
                     backends=costate, options=options,
                     paired_attacks=True, response_method="cma", response_search=EXPLOITABILITY_SEARCH)
#: Attack bound / defence bound of the attack-authority study.
RATIOS = (0.25, 0.5, 1.0, 1.5, 2.0)


@dataclass(frozen=True)
class Study:
    """A named study: its sweeps (sub-folder -> spec) and the figures drawn from them."""

    name: str
    summary: str
    sweeps: dict
    figures: tuple = ("jp", "trajectories")
    #: Metric columns printed in the closing summary (``ablation`` also writes that table).
    table: str = "performance"
    #: SweepSpec fields that ``--quick`` sets after the generic shrinking (:func:`_quick`);
    #: ``"ratios"`` replaces :attr:`ratios`.
    quick: dict = field(default_factory=dict)
    #: Attack bounds as ratios of the defence bound (the sweep's ``attack_bounds`` are these
    #: times the defence bound of its configuration, a configuration file's included).
    ratios: tuple | None = None


STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("table-performance", "IAE/ITAE/J_c for 2, 4, 6 robots, beta = 0, 0.1, .., 1 (IAE from t = 0)",
          {"": SweepSpec(controllers=("dslc", "drhrl", "frozen", *PERFORMANCE_COSTATE, "drmpc"), robots=(2, 4, 6),
                         betas=TABLE_BETAS, seeds=5, attacks=("learned",), config=PAPER_METRICS, curves=True,
                         backends={k: v[0] for k, v in PERFORMANCE_COSTATE.items()},
                         options={k: v[1] for k, v in PERFORMANCE_COSTATE.items()})}),
    Study("compute-time", "compute time per call at 2, 4, 6 and 100 robots",
          {"": SweepSpec(controllers=("dslc", "drmpc"), groups=COMPUTE_PAIRS, seeds=1, attacks=("linear",),
                         config=PAPER_METRICS, max_robots={"drmpc": 6})}, figures=("compute",), table="compute"),
    Study("scalability", "policy trained on 2 robots deployed on 100 and 1000, next to its untrained start",
          {"": SweepSpec(controllers=("dslc-deployed", "frozen"), robots=(100, 1000), betas=BETAS, seeds=1,
                         attacks=("learned",), train_robots=2, config=PAPER_METRICS, curves=True,
                         **DEPLOYED_AND_FROZEN)}, figures=("rbar", "jp")),
    Study("mismatched-beta", "policies trained at beta = 0.4 and 0.7 deployed at other beta, next to their starts",
          {"trained-0.4": SweepSpec(controllers=("dslc-deployed", "frozen"), robots=(6,), betas=(0.1, 0.2, 0.3, 0.5),
                                    seeds=1, attacks=("learned",), train_beta=0.4, config=PAPER_METRICS, curves=True,
                                    **DEPLOYED_AND_FROZEN),
           "trained-0.7": SweepSpec(controllers=("dslc-deployed", "frozen"), robots=(6,), betas=(0.6, 0.8, 0.9, 1.0),
                                    seeds=1, attacks=("learned",), train_beta=0.7, config=PAPER_METRICS, curves=True,
                                    **DEPLOYED_AND_FROZEN)}),
    Study("attacker-linear", "the u_a = K x attacker",
          {"": SweepSpec(controllers=("dslc", "drhrl", "drmpc"), robots=(6,), betas=(0.5, 1.0), seeds=1,
                         attacks=("linear",), config=PAPER_METRICS, curves=True)}),
    Study("heterogeneous-beta", "per-robot beta vectors",
          {"": SweepSpec(controllers=("dslc",), robots=(6,), betas=HETEROGENEOUS, seeds=1, attacks=("learned",),
                         config=PAPER_METRICS, curves=True)}),
    Study("affine", "Section VI affine formation",
          {"": SweepSpec(controllers=("dslc", "drhrl"), robots=(4,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                         config={"task": {"kind": "affine"}, "reference": {"kind": "arc-line"}, **PAPER_METRICS},
                         curves=True)}),
    Study("containment", "Section VI containment, a leader joining at t = 10 s",
          {"": SweepSpec(controllers=("dslc", "drhrl"), robots=(5,), betas=(0.5, 1.0), seeds=1, attacks=("learned",),
                         config={"task": {"kind": "containment", "join_time": 10.0},
                                 "reference": {"kind": "line-arc-line"}, **PAPER_METRICS}, curves=True)}),
    Study("learning-ablation", "what learning adds: dslc, drhrl and frozen from each init, 2-12 robots",
          {"": SweepSpec(controllers=tuple(ABLATION), robots=(2, 4, 8, 12), betas=(0.0, 0.5, 1.0), seeds=5,
                         attacks=("linear", "learned"), config=PAPER_METRICS,
                         backends={k: v[0] for k, v in ABLATION.items()},
                         options={k: v[1] for k, v in ABLATION.items() if v[1]})},
          figures=("ablation",), table="ablation", quick={"robots": (2, 4), "betas": (0.0, 0.5, 1.0), "seeds": 3}),
    Study("exploitability", "each defender under no attack, linear, the DSLC-trained attacker and its own best response",
          {"": exploitability_spec()}, figures=("exploitability",), table="exploitability",
          quick={"robots": (2,), "response_episodes": 3, "response_validation": 1,
                 "response_search": EXPLOITABILITY_QUICK_SEARCH}),
    Study("attack-authority", "IAE against the attack bound / defence bound ratio, DSLC-trained attacker per bound",
          {"": SweepSpec(controllers=("lqr", "frozen", "dslc", "drhrl", "drmpc"), robots=(2, 4), betas=(0.5, 1.0),
                         seeds=5, attacks=("none", "learned"), config=PAPER_METRICS, max_robots={"drmpc": 2})},
          figures=("authority",), table="authority", ratios=RATIOS,
          quick={"robots": (2,), "ratios": (0.25, 1.0, 2.0)}),
)}

#: One line per study for ``workbench study --help`` (what it runs and what it writes).
STUDY_HELP = {
    "table-performance": "paper's IAE/ITAE/J_c table: dslc, drhrl, frozen (value, costate), drmpc; M 2-6",
    "compute-time": "paper's compute-time table: dslc, drmpc per call at its (M, beta), up to M 100",
    "scalability": "dslc trained on 2 robots, deployed on 100 and 1000, beside its untrained start",
    "mismatched-beta": "policies trained at beta 0.4 and 0.7 deployed at other beta (M 6), with starts",
    "attacker-linear": "dslc, drhrl, drmpc on 6 robots under the u_a = K x attacker, beta 0.5 and 1",
    "heterogeneous-beta": "dslc on 6 robots under the paper's four per-robot beta vectors",
    "affine": "Sec. VI affine formation (4 robots, arc-line): dslc vs drhrl, beta 0.5 and 1",
    "containment": "Sec. VI containment (4 leaders, one joins at 10 s, 1 follower): dslc vs drhrl",
    "learning-ablation": "what learning adds: dslc, drhrl, frozen x inits x critics and lqr, M 2-12",
    "exploitability": "each defender vs none, linear, DSLC-trained and its own best-response attack",
    "attack-authority": "IAE against attack bound / defence bound per controller, breakdown ratios",
}
assert set(STUDY_HELP) == set(STUDIES), "every study needs its line in STUDY_HELP"

#: Simulated time of a ``--quick`` run (and of its training runs) [s].
QUICK_DURATION = 10.0


def _quick(spec: SweepSpec) -> SweepSpec:
    """A seconds-long version of ``spec`` (see the module docstring)."""
    cut = {100: 8, 1000: 12}
    config = {**spec.config, "timing": {**spec.config.get("timing", {}), "duration": QUICK_DURATION}}
    train = {**spec.train_overrides, "timing": {"duration": QUICK_DURATION}}
    response = {**spec.response_overrides, "timing": {"duration": QUICK_DURATION}}
    betas = spec.betas if len(spec.betas) <= 2 else (spec.betas[0], spec.betas[-1])
    groups = None
    if spec.groups is not None:
        firsts = {}
        for m, b in spec.groups:
            firsts.setdefault(m, (cut.get(m, m), b))
        groups = tuple(firsts.values())
    robots = tuple(dict.fromkeys(cut.get(m, m) for m in spec.robots))
    max_robots = {k: v for k, v in spec.max_robots.items()}
    return replace(spec, config=config, train_overrides=train, response_overrides=response, betas=betas, groups=groups,
                   robots=robots, seeds=1, max_robots=max_robots)


def _options_for(spec: SweepSpec, labels: tuple) -> SweepSpec:
    return replace(spec, controllers=labels, backends={k: v for k, v in spec.backends.items() if k in labels},
                   options={k: v for k, v in spec.options.items() if k in labels},
                   max_robots={k: v for k, v in spec.max_robots.items() if k in labels})


def with_config(spec: SweepSpec, data: dict) -> SweepSpec:
    """``spec`` with a configuration file's settings: its controller tables become the base
    options of every label whose back-end they name (the label's own options win), so that the
    trainer of the learned attacker is not changed and every configuration faces the same
    attacker; everything else (costs, timing, limits, ...) is merged into the sweep's config,
    the training runs' included.  ``robots``, ``seed`` and the attack's model, probability and
    policy are the study's: a file that sets them is refused (one line naming the key)."""
    from .sweep import _merge

    data = dict(data)
    tables = data.pop("controller", {}) or {}
    for key in ("robots", "seed"):  # refused, not dropped: the user would believe them in force
        if key in data:
            raise ConfigError(key, f"a study sets its own {key}; remove {key!r} from --config")
    if isinstance(data.get("attack"), dict):
        for key in ("model", "probability", "policy"):
            if key in data["attack"]:
                raise ConfigError(f"attack.{key}", f"a study sets its own attack {key}; remove it from --config "
                                                   f"(--attack replaces the study's attack model)")
    if not isinstance(tables, dict) or not all(isinstance(v, dict) for v in tables.values()):
        raise ConfigError("controller", "must hold one table of options per back-end, e.g. [controller.dslc]")
    used = {spec.backend(label) for label in spec.controllers}
    for backend in tables:
        if backend not in used:
            raise ConfigError(f"controller.{backend}", f"no controller of this study uses that back-end; "
                                                       f"its back-ends: {', '.join(sorted(used))}")
    options = dict(spec.options)
    for label in spec.controllers:
        base = tables.get(spec.backend(label))
        if base:
            options[label] = {**base, **spec.options.get(label, {})}
    return replace(spec, config=_merge(spec.config, data), options=options)


def check_ratios(ratios) -> tuple:
    """Validate authority ratios (ConfigError naming ``--ratios``): finite numbers > 0, each once."""
    import math as _math

    if len(ratios) == 0:
        raise ConfigError("--ratios", "give at least one ratio > 0")
    for r in ratios:
        if not (isinstance(r, (int, float)) and _math.isfinite(r) and r > 0):
            raise ConfigError("--ratios", f"every ratio (attack bound / defence bound) must be a finite number > 0, got {r!r}")
    if len(set(ratios)) != len(ratios):
        raise ConfigError("--ratios", f"each ratio may appear once, got {list(ratios)}")
    return tuple(float(r) for r in ratios)


def defence_bound(spec: SweepSpec) -> np.ndarray:
    """The defence box [2] of a sweep's configuration (or the default)."""
    from workbench.problem import Limits

    return np.broadcast_to(np.asarray(spec.config.get("limits", {}).get("defence_bound", Limits().defence_bound),
                                      float), (2,))


def bounds_of_ratios(spec: SweepSpec, ratios) -> tuple:
    """Attack bounds ratio x defence bound (one number when the channels are equal)."""
    d = defence_bound(spec)
    out = []
    for r in ratios:
        b = [float(f"{r * v:.12g}") for v in d]
        out.append(b[0] if b[0] == b[1] else tuple(b))
    return tuple(out)


def resolve(name: str, *, seeds: int | None = None, quick: bool = False, controllers: str | None = None,
            attack: str | None = None, iae_start: float | None = None, config: dict | None = None,
            ratios: tuple | None = None) -> dict[str, SweepSpec]:
    """The sweeps of study ``name`` with the command's adjustments applied (``config``: a
    configuration file's contents, see :func:`with_config`; ``ratios``: the attack-authority
    ratios instead of the study's)."""
    from .sweep import _merge

    if name not in STUDIES:
        raise ConfigError("study", f"must be one of {', '.join(STUDIES)}; got {name!r}")
    study = STUDIES[name]
    if ratios is not None:
        if study.ratios is None:
            raise ConfigError("--ratios", f"only for a study over attack authority (attack-authority), not {name!r}")
        ratios = check_ratios(ratios)
    quick_fields = {k: v for k, v in study.quick.items() if k != "ratios"}
    chosen = ratios if ratios is not None else (study.quick.get("ratios", study.ratios) if quick else study.ratios)
    out = {}
    for sub, spec in study.sweeps.items():
        if config:
            spec = with_config(spec, config)
        if chosen is not None:
            # the defence box is the study's (or the configuration file's); the attack box follows the ratio
            if "attack_bound" in spec.config.get("limits", {}):
                limits = {k: v for k, v in spec.config["limits"].items() if k != "attack_bound"}
                spec = replace(spec, config={**spec.config, "limits": limits})
            spec = replace(spec, attack_bounds=bounds_of_ratios(spec, chosen))
        if quick:
            spec = replace(_quick(spec), **quick_fields)
        if seeds is not None:
            spec = replace(spec, seeds=seeds)
        if controllers is not None:
            spec = _options_for(spec, tuple(s.strip() for s in controllers.split(",") if s.strip()))
        if attack is not None:
            spec = replace(spec, attacks=tuple(s.strip() for s in attack.split(",") if s.strip()))
        if iae_start is not None:
            spec = replace(spec, config=_merge(spec.config, {"metrics": {"iae_start": iae_start}}))
        out[sub] = spec
    return out


# ---------------------------------------------------------------------------- figures
def _load_curves(folder: Path, key: str):
    path = folder / "curves" / f"{key}.npz"
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _pick(values: list, most: int = 3) -> list:
    if len(values) <= most:
        return list(values)
    return [values[0], values[len(values) // 2], values[-1]]


#: Figures :func:`figures` draws under fixed names.
FIXED_FIGURES = ("learning_ablation_iae.png", "exploitability_iae.png", "attack_authority_iae.png", "compute_time.png")


def figure_names(cells) -> list[str]:
    """Every name in ``figures/`` that :func:`figures` can draw for a sweep of these cells
    (whatever the study): what ``sweep --force`` discards of an earlier sweep's figures."""
    names = list(FIXED_FIGURES)
    for c in cells:
        mname = "task" if c.robots is None else c.robots
        names += [f"jp_{c.attack}_M{mname}_{c.label}.png", f"rbar_{c.attack}_M{mname}_{c.label}.png"]
        if c.seed == 0:
            names.append(f"trajectory_{c.key}.png")
    return list(dict.fromkeys(names))


def figures(study: Study, folder: Path, spec: SweepSpec) -> list[Path]:
    """Draw the study's figures for one sweep folder; returns the PNG paths written."""
    from . import plots

    written = []
    fig_dir = folder / "figures"
    fig_dir.mkdir(exist_ok=True)
    cells = [c for c in plan(spec) if c.seed == 0]
    if "ablation" in study.figures and (folder / ABLATION_TABLE).exists():
        path = fig_dir / FIXED_FIGURES[0]
        ablation_figure(folder / ABLATION_TABLE, path)
        written.append(path)
    if "exploitability" in study.figures and (folder / EXPLOITABILITY_TABLE).exists():
        path = fig_dir / FIXED_FIGURES[1]
        plots.exploitability_figure(folder / EXPLOITABILITY_TABLE, path)
        written.append(path)
    if "authority" in study.figures and (folder / AUTHORITY_TABLE).exists():
        path = fig_dir / FIXED_FIGURES[2]
        brk = folder / BREAKDOWN_TABLE
        plots.authority_figure(folder / AUTHORITY_TABLE, brk if brk.exists() else None, path)
        written.append(path)
    if "compute" in study.figures:
        path = fig_dir / FIXED_FIGURES[3]
        compute_figure(folder / "runs.csv", path)
        written.append(path)
    groups = {}
    for c in cells:
        groups.setdefault((c.attack, c.robots, c.label), []).append(c)
    for (attack, m, label), sel in groups.items():
        curves = {c.key: _load_curves(folder, c.key) for c in sel}
        curves = {k: v for k, v in curves.items() if v is not None}
        if not curves:
            continue
        mname = "task" if m is None else m
        if "jp" in study.figures:
            lines = {f"beta={beta_label(c.beta)}": (curves[c.key]["t"], curves[c.key]["Jp"])
                     for c in sel if c.key in curves}
            path = fig_dir / f"jp_{attack}_M{mname}_{label}.png"
            plots.curves_figure(lines, path, ylabel="J_p", title=f"cost to go, {label}, M={mname}, {attack} attack")
            written.append(path)
        if "trajectories" in study.figures:
            for c in _pick([c for c in sel if c.key in curves and "q" in curves[c.key]], 4):
                d = curves[c.key]
                traj = SimpleNamespace(t=d["t"], q=d["q"], q_ref=d["q_ref"], robots=d["q"].shape[1], status=str(d["status"]))
                path = fig_dir / f"trajectory_{c.key}.png"
                plots.trajectory_figure(traj, path, problem=_problem_of(spec, c),
                                        title=f"{label}, M = {traj.robots}, beta = {beta_label(c.beta)}, {attack} attack, "
                                              f"seed {c.seed}")
                written.append(path)
        if "rbar" in study.figures:
            sel_c = [c for c in sel if c.key in curves]
            path = fig_dir / f"rbar_{attack}_M{mname}_{label}.png"
            rbar_figure([(f"beta = {beta_label(c.beta)}", curves[c.key]) for c in sel_c], path,
                        title=f"rbar_i(t), {label}, M = {mname}, {attack} attack, seed 0")
            written.append(path)
    from .plot_command import plot_sweep

    written += plot_sweep(folder, metrics=("IAE",), companions=False)
    return written


def _problem_of(spec: SweepSpec, cell):
    """The problem of a cell, for its figures (graph, task roles, reference); the attack is
    left out, so that a learned attack needs no policy file here."""
    from workbench import config as wb_config

    from .sweep import cell_config

    data = dict(cell_config(spec, cell, None))
    data.pop("attack", None)
    try:
        return wb_config.from_dict(data).problem
    except ConfigError:  # a figure without the graph is better than no figure
        return None


def rbar_figure(panels: list, path, title: str = "") -> None:
    """rbar_i(t) = |x_Ni|^2_Qi + |u_s,i|^2_Rs, one panel per beta: thin lines for (up to 100)
    robots, the team mean in black; log y scale with labelled decades on every panel."""
    import matplotlib.pyplot as plt

    from workbench.io import atomic_savefig

    from .plots import _log_ticks

    n = max(1, len(panels))
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.8 * rows + 0.4), squeeze=False, sharex=True)
    for ax, (label, d) in zip(axes.ravel(), panels):
        t = d["t"][: d["rbar"].shape[0]]
        rbar = np.asarray(d["rbar"], float)
        ax.plot(t, rbar, lw=0.4, alpha=0.5)
        ax.plot(t, d["rbar_mean"], "k", lw=1.2, label="team mean")
        positive = rbar[np.isfinite(rbar) & (rbar > 0)]
        if positive.size:
            ax.set_yscale("log")
            top = positive.max()
            ax.set_ylim(max(positive.min(), top * 1e-8) / 2, top * 2)
            _log_ticks(ax)
        ax.set_title(label, fontsize=8)
        ax.set_ylabel(r"$\bar r_i = |x_{N_i}|^2_{Q_i} + |u_{s,i}|^2_{R_s}$", fontsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    if panels:
        axes.ravel()[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title + " (thin: robots, black: team mean)", fontsize=9)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


ABLATION_TABLE = "table_learning_ablation.csv"
#: Line colour per init and line style per controller of the ablation figure.
_INIT_COLOURS = {"certificate": "tab:blue", "nominal": "tab:orange", "random": "tab:green", "zeros": "tab:red"}
_CTRL_STYLES = {"dslc": ("-", "o"), "drhrl": ("--", "s"), "frozen": (":", "^"), "frozen-drhrl": ((0, (1, 3)), "v"),
                "lqr": ("-", "x")}
#: Colours of the costate rows (darker shades of the init's colour).
_COSTATE_COLOURS = {"certificate": "navy", "nominal": "saddlebrown", "random": "darkgreen", "zeros": "darkred"}


def write_ablation_table(folder: Path, spec: SweepSpec) -> Path:
    """``table_learning_ablation.csv`` from the folder's runs.csv (labels resolved through the
    study's back-ends and options)."""
    import pandas as pd

    from workbench.io import atomic_write_text

    from . import tables

    runs = pd.read_csv(folder / "runs.csv", keep_default_na=False, na_values=[""])
    rows = runs.to_dict("records")
    labels = {}
    for label in spec.controllers:
        known = ABLATION.get(label)
        if known is not None and spec.backend(label) == known[0]:
            labels[label] = known[2]
        elif "init" in spec.options.get(label, {}):
            labels[label] = (spec.backend(label), spec.options[label]["init"])
    for r in rows:
        r["init"] = "" if not isinstance(r.get("init"), str) else r["init"]
    frame = tables.ablation_table(rows, labels)
    path = folder / ABLATION_TABLE
    atomic_write_text(path, tables.to_csv_text(frame))
    return path


EXPLOITABILITY_TABLE = "table_exploitability.csv"
AUTHORITY_TABLE = "table_attack_authority.csv"
BREAKDOWN_TABLE = "breakdown_attack_authority.csv"


def _runs(folder: Path) -> list[dict]:
    import pandas as pd

    runs = pd.read_csv(folder / "runs.csv", keep_default_na=False, na_values=[""], dtype={"attack_bound": str})
    return runs.to_dict("records")


def write_exploitability_table(folder: Path, spec: SweepSpec) -> Path:
    """``table_exploitability.csv`` from the folder's runs.csv and best-response records."""
    from workbench.io import atomic_write_text

    from . import tables
    from .sweep import response_record

    rows = _runs(folder)
    responses = {}
    for c in plan(spec):
        if c.response_key and (c.label, beta_label(c.beta), c.robots) not in responses:
            record = response_record(folder, c.response_key)
            if record is not None:
                responses[(c.label, beta_label(c.beta), c.robots)] = record
    for r in rows:  # runs.csv reads beta back as a number; the records are keyed by its label
        r["beta"] = beta_label(r["beta"]) if not isinstance(r["beta"], str) else r["beta"]
    frame = tables.exploitability_table(rows, responses)
    if len(frame):
        frame["beta"] = frame["beta"].astype(float)
    path = folder / EXPLOITABILITY_TABLE
    atomic_write_text(path, tables.to_csv_text(frame))
    return path


def write_authority_tables(folder: Path, spec: SweepSpec) -> tuple[Path, Path]:
    """``table_attack_authority.csv`` and ``breakdown_attack_authority.csv`` from runs.csv."""
    from workbench.io import atomic_write_text

    from . import tables

    frame = tables.authority_table(_runs(folder), defence_bound(spec))
    path, brk = folder / AUTHORITY_TABLE, folder / BREAKDOWN_TABLE
    atomic_write_text(path, tables.to_csv_text(frame))
    atomic_write_text(brk, tables.to_csv_text(tables.breakdown_table(frame)))
    return path, brk


def ablation_figure(table_csv, path) -> None:
    """IAE (mean and 95 % CI band) against beta, one line per (controller, init), one panel per
    (attack, robots).  Where a seed diverged the mean is inf: the median is drawn instead as an
    open marker, with the diverged count."""
    import matplotlib.pyplot as plt
    import pandas as pd

    from workbench.io import atomic_savefig

    from .plots import _log_ticks

    tab = pd.read_csv(table_csv)
    for col in ("init", "critic"):   # controllers without an init or a critic (lqr, drmpc)
        if col not in tab:
            tab[col] = ""
        vals = tab[col].astype(object)
        tab[col] = vals.where(vals.notna(), "")
    panels = list(dict.fromkeys(zip(tab.attack, tab.robots)))
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.9 * rows + 1.0), squeeze=False, sharex=True)
    for ax, (attack, m) in zip(axes.ravel(), panels):
        sel = tab[(tab.attack == attack) & (tab.robots == m)]
        seen = np.concatenate([sel.IAE_mean.to_numpy(float), sel.IAE_median.to_numpy(float)])
        seen = seen[np.isfinite(seen) & (seen > 0)]
        for (ctrl, init, crit), line in sel.groupby(["controller", "init", "critic"], sort=False):
            line = line.sort_values("beta")
            ls, mk = _CTRL_STYLES.get(ctrl, ("-.", "d"))
            costate = crit == "costate"
            colour = (_COSTATE_COLOURS if costate else _INIT_COLOURS).get(init, "k")
            b, mean, ci = line.beta.to_numpy(), line.IAE_mean.to_numpy(float), line.IAE_ci95.to_numpy(float)
            finite = np.isfinite(mean)
            name = f"{ctrl} costate" if costate else ctrl
            ax.plot(b[finite], mean[finite], ls=ls, marker="D" if costate else mk, ms=3, color=colour,
                    lw=1.6 if costate else 1.1, label=f"{name}, {init}" if init else name)
            band = finite & np.isfinite(ci)
            if band.any():
                ax.fill_between(b[band], np.maximum(mean[band] - ci[band], 1e-9), mean[band] + ci[band],
                                color=colour, alpha=0.12, lw=0)
            bad = ~finite
            if bad.any():
                med = line.IAE_median.to_numpy(float)[bad]
                shown = np.isfinite(med)
                ax.plot(b[bad][shown], med[shown], ls="none", marker=mk, ms=6, mfc="none", color=colour)
                for bi, mi, d in zip(b[bad], med, line.diverged.to_numpy()[bad]):
                    # a median that is inf (most seeds diverged) is marked at the top of the panel
                    at, coords = ((bi, mi), "data") if np.isfinite(mi) else ((bi, 0.96), ax.get_xaxis_transform())
                    if not np.isfinite(mi):
                        ax.plot(*at, marker="x", ms=6, color=colour, transform=coords, clip_on=False)
                    ax.annotate(f"{d}d", at, xycoords=coords, fontsize=6, color=colour, xytext=(2, 2),
                                textcoords="offset points")
        ax.set_yscale("log")
        if seen.size:  # the means decide the scale; a wide band (few seeds) is cut by the panel
            ax.set_ylim(seen.min() / 3, seen.max() * 3)
        ax.set_title(f"{attack} attack, M={m}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("beta (attack probability)")
    for ax in axes.ravel()[:len(panels)]:
        ax.set_ylabel("IAE [|x| s]")
        _log_ticks(ax)
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    legend_rows = math.ceil(len(labels) / 5) if labels else 0
    fig.suptitle("learning ablation: IAE (mean, 95 % CI band; where seeds diverged: open marker = median, "
                 "x at the top = median inf; nd = n seeds diverged)", fontsize=9)
    # the legend gets its own strip below the panels, so that it never covers the x labels
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, min(0.5, (0.25 + 0.2 * legend_rows) / height), 1, 1))
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=7, frameon=False)
    atomic_savefig(path, fig)
    plt.close(fig)


def compute_figure(runs_csv, path) -> None:
    """Median compute time per call [ms] against team size, one line per controller."""
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    import pandas as pd

    from workbench.io import atomic_savefig

    runs = pd.read_csv(runs_csv)
    runs = runs[runs["status"] != "error"]
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for ctrl, sel in runs.groupby("controller", sort=False):
        means = sel.groupby("robots")["compute_ms_median"].mean()
        ax.plot(means.index, means.values, "o-", label=ctrl)
    ax.set_xlabel("robots M")
    ax.set_ylabel("compute time per call [ms]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    sizes = sorted(runs["robots"].unique())
    ax.set_xticks(sizes)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    from .plots import _log_ticks

    _log_ticks(ax)
    ax.set_title("median compute time per controller call (mean over seeds and beta)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(path, fig)
    plt.close(fig)


def summary_text(study: Study, folder: Path) -> str:
    """A short table for the terminal: IAE/ITAE/J_c means, or compute times."""
    import pandas as pd

    if study.table == "compute":
        frame = pd.read_csv(folder / "compute_time.csv")
    elif study.table == "ablation":
        frame = pd.read_csv(folder / ABLATION_TABLE)
        frame = frame[["controller", "init", "critic", "attack", "beta", "robots", "IAE_mean", "IAE_ci95",
                       "IAE_median", "drift_actor_mean", "n", "diverged"]]
    elif study.table == "exploitability":
        frame = pd.read_csv(folder / EXPLOITABILITY_TABLE)
        keep = ["defender", "attack", "beta", "robots", "IAE_mean", "IAE_ci95", "IAE_median", "n", "diverged",
                "worst_attack", "exploitability", "best_response_weaker", "best_response_kept"]
        frame = frame[[c for c in keep + ["unconverged_fraction"] if c in frame.columns]]
    elif study.table == "authority":
        tab = pd.read_csv(folder / AUTHORITY_TABLE)
        tab = tab[tab.attack != "none"][["controller", "attack", "beta", "robots", "ratio", "IAE_mean", "IAE_ci95",
                                         "IAE_median", "n", "diverged"]]
        brk = pd.read_csv(folder / BREAKDOWN_TABLE)
        return (tab.to_string(index=False, float_format=_shown, na_rep="-") + "\n\nbreakdown ratio (median IAE > 10 x "
                "unattacked, or half the runs diverged):\n" + brk.to_string(index=False, float_format=_shown, na_rep="-"))
    else:
        frame = pd.read_csv(folder / "table_performance.csv")
        keep = ["attack", "beta", "controller"] + [c for c in frame.columns if "_mean_" in c]
        frame = frame[keep]
    return frame.to_string(index=False, float_format=_shown, na_rep="-")


def _shown(v) -> str:
    """A number as the summaries print it: 4 significant digits, undefined as ``-``."""
    return "-" if v != v else f"{v:.4g}"


#: Writers of a study's own tables, by :attr:`Study.table`.
TABLE_WRITERS = {"ablation": lambda folder, spec: write_ablation_table(folder, spec),
                 "exploitability": lambda folder, spec: write_exploitability_table(folder, spec),
                 "authority": lambda folder, spec: write_authority_tables(folder, spec)}


def run_study(name: str, out=None, *, seeds: int | None = None, quick: bool = False, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False, quiet: bool = False, progress: bool = True,
              controllers: str | None = None, attack: str | None = None, iae_start: float | None = None,
              config: dict | None = None, draw: bool = True, ratios: tuple | None = None) -> dict:
    """Run study ``name`` into ``out`` (default ``results/NAME``); returns {sub-folder: SweepResult}.
    ``draw=False`` skips the figures."""
    from workbench.io import atomic_write_json

    from .sweep import iae_start as sweep_iae_start
    from .sweep import strict_json, validate

    specs = resolve(name, seeds=seeds, quick=quick, controllers=controllers, attack=attack, iae_start=iae_start,
                    config=config, ratios=ratios)
    for spec in specs.values():  # every sweep is checked before any of them writes
        validate(spec, plan(spec))
    study = STUDIES[name]
    root = Path(out) if out is not None else Path("results") / name
    from .sweep import store

    # every folder is checked before any sweep writes: a study never writes into a foreign folder
    store.check_study_folder(root, tuple(specs), resume)
    for sub, spec in specs.items():
        store.prepare(spec, root / sub if sub else root, resume)
    results = {}
    for sub, spec in specs.items():
        folder = root / sub if sub else root
        results[sub] = run_sweep(spec, folder, workers=workers, scheduler=scheduler, resume=resume, quiet=quiet,
                                 progress=progress, command=f"study {name}")
        if results[sub].finished_before:  # already finished here: its tables and figures stand
            continue
        if study.table in TABLE_WRITERS:
            TABLE_WRITERS[study.table](results[sub].out, spec)
        from . import tables

        for table in sorted(results[sub].out.glob("table_*.csv")):
            tables.write_companions(table)
        if draw:
            figures(study, results[sub].out, spec)
    if all(res.finished_before for res in results.values()) and (root / "study.json").is_file():
        return results
    record = {"study": name, "summary": study.summary, "quick": quick,
              "iae_start": {sub or ".": sweep_iae_start(spec) for sub, spec in specs.items()},
              "sweeps": {sub or ".": spec.to_dict() for sub, spec in specs.items()}}
    if study.ratios is not None:
        import pandas as pd

        record["ratios"] = {sub or ".": [float(f"{b / defence_bound(spec)[0]:.12g}") if np.ndim(b) == 0 else list(b)
                                         for b in spec.attack_bounds] for sub, spec in specs.items()}
        record["breakdown"] = {sub or ".": pd.read_csv(results[sub].out / BREAKDOWN_TABLE).to_dict("records")
                               for sub in specs}
    atomic_write_json(root / "study.json", strict_json(record))
    return results


@click.command("study")
@click.argument("name", metavar="NAME", type=click.Choice(list(STUDIES)))
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output folder (default results/NAME).")
@click.option("--seeds", type=int, default=None, help="Seeds per cell (default: the study's).")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: number of cores).")
@click.option("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT.")
@click.option("--quick", is_flag=True, help="Short version: t_sim = 10 s, first and last beta, smaller teams, one seed "
              "(learning-ablation: 3 seeds, M = 2, 4; exploitability and attack-authority: M = 2).")
@click.option("--controllers", default=None, help="Replace the study's controllers (comma list).")
@click.option("--attack", default=None,
              help=f"Replace the study's attack models (comma list of {', '.join(ATTACKS)}).")
@click.option("--iae-start", type=float, default=None,
              help="Lower limit of the IAE integral [s] (default: the study's, 0 as in the paper).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML file: [controller.NAME] options of the study's controllers (not of the learned "
                   "attacker's trainer) and problem settings (costs, timing, ...).")
@click.option("--ratios", default=None,
              help="attack-authority: attack bound / defence bound values, comma list or start:stop:step, each > 0 "
                   f"(default {','.join(f'{r:g}' for r in RATIOS)}).")
@click.option("--resume", is_flag=True, help="Run only missing cells.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of a progress bar.")
def study(name, out, seeds, workers, scheduler, quick, controllers, attack, iae_start, config_path, ratios, resume, quiet):
    """Run the named study NAME: its runs, CSV tables (each with a .md and a .tex) and PNG figures."""
    if seeds is not None and seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {seeds}")
    config = None
    if config_path is not None:
        from workbench import config as wb_config

        config = wb_config.read_toml(config_path)
    if ratios is not None:
        ratios = parse_values(ratios, "--ratios")
    results = run_study(name, out, seeds=seeds, quick=quick, workers=workers, scheduler=scheduler, resume=resume,
                        quiet=quiet, controllers=controllers, attack=attack, iae_start=iae_start, config=config,
                        ratios=ratios)
    for sub, res in results.items():
        click.echo(f"\n{name}{' / ' + sub if sub else ''}: {len(res.rows)} runs "
                   f"({res.counts['ok']} ok, {res.counts['diverged']} diverged, {res.counts['error']} error) -> {res.out}")
        click.echo(summary_text(STUDIES[name], res.out))


study.help = (study.help + "\n\n\b\nSTUDIES\n"
              + "\n".join(f"  {name:<20}{line}" for name, line in STUDY_HELP.items()))
