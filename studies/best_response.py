r"""Black-box best response: the attacker's weights searched on closed-loop rollouts of the
actual defender.

The actor-critic trainer of :mod:`workbench.adversary` learns against a *prediction* of the
defender (its feedback law, its last input, or a fitted linear model). A defender that learns
online, DRMPC and plug-ins are predicted poorly, so that trainer can end weaker than an attacker
transferred from elsewhere. This module optimises the same attacker directly on what it is
judged by: closed-loop runs of the defender as it is deployed, online learning included.

Parametrisation
---------------
The paper's attacker, as the trainer and :class:`~workbench.attacks.LearnedAttack` use it:
:math:`u_{a,i} = \mathrm{clip}_{U_a}(W_{a,i}^\top \varphi_a(x_{N_i}))` with ``W_a [M, F_a, NU]``,
per robot, ``tanh`` features by default (:attr:`SearchSettings.features`). The search vector is
``W_a`` flattened, every entry in ``[-weight_bound, weight_bound]``: with tanh features and the
clip, a weight far beyond the attack box changes nothing but the switching surface, so the box
loses no attack that matters and gives differential evolution the bounds it needs.

Objective (common random numbers)
---------------------------------
A candidate's training score is the mean over ``training_seeds`` rollouts of the damage score

.. math::

    s = \begin{cases} \min(\mathrm{IAE}, c) & \text{the run stayed finite,}\\
                      c\,(2 - t_d / t_{sim}) & \text{it diverged at } t_d, \end{cases}

with :math:`c` = :attr:`SearchSettings.iae_cap`. The IAE is the study's damage measure (the
run's ``metrics.iae``, over its ``iae_start`` window). A diverged run scores above every finite
one, an earlier divergence higher, and the score stays bounded, so a mean over seeds can rank
candidates that diverge on some seeds only. Every candidate meets the same seeds: rollout k is
drawn from ``SeedSequence(seed, spawn_key=(2, k))`` (validation: ``(3, k)``); the activations
and initial poses are therefore common to all candidates, and a difference in score is the
attacker's, not the draw's. (The trainer's episodes use spawn keys ``(0, k)`` and ``(1, k)`` and
a sweep cell a four-word key, so no stream is shared.)

Search
------
``cma``: CMA-ES (the ``cma`` package) from the start with the best training score, step size
``sigma0``, ``population`` candidates per generation for ``generations`` generations, the other
starts injected into the first generation. ``de``: scipy's ``differential_evolution`` whose
initial population is the starts and Gaussian perturbations (``sigma0``) of the best one,
``generations - 1`` further generations (``updating = "deferred"``, no polishing). Both draw
from a Generator seeded by ``SeedSequence(seed, spawn_key=(4,))``; CMA-ES through its ``randn``
option, so numpy's global state is never used.

Selection
---------
The candidates are every start (exactly as given, in its own feature kind) and the
``finalists`` best distinct search points by training score. Each is replayed on
``validation_seeds`` held-out rollouts (the same seeds for all). The incumbent is the
*transferred* start (:attr:`Start.transferred`: the attacks a study compares the best response
with) of the largest mean validation score, ties to the earlier. Another candidate (a search
point, the actor-critic result) replaces it only if it does more damage by a clear margin on
every validation seed: a score at least ``(1 + min_gain)`` times the incumbent's on each seed
(so on the mean too); of those, the one with the largest mean. Without transferred starts the
incumbent is the best start, and without starts the best candidate.

Why not simply the largest mean: the finalists and the starts are often nearly the same attack
(a saturating attacker moves little under small weight changes), and among near-ties the
largest mean over a few seeds is a coin flip on the next draw. A best response that does less
damage than the transferred attacker it started from, on the study's own seeds, is the failure
this search exists to remove; keeping the transferred attacker unless something is clearly and
consistently stronger makes the result never weaker than it on validation (by construction)
and, on fresh draws, either that attacker itself or one clearly stronger on every seed seen. The
margin is asked of every seed, not only of the mean: a candidate far ahead on some seeds and
level with the incumbent on another (both saturating the attack box there) is not stronger
there, and on a fresh draw like that one it can as well be a little weaker.
``selection`` records every candidate's scores, so the choice can be checked.

Stealth (``stealth_rate`` = rho, ``train-attacker --method cma --stealth RATE``)
------------------------------------------------------------------------------
The stealthy best response maximises the damage subject to its mean detection rate over the
seeds, :math:`\bar D = \frac1K\sum_k D_k` (:mod:`workbench.detectors`: alarms over attacked
robot-steps; a rollout with no attacked step counts as 0), staying at most rho. The constraint
is handled by feasibility first (Deb's rule), not by a penalty weight: the ranked objective is

.. math::

    o = \begin{cases} \bar s & \bar D \le \rho,\\ -(\bar D - \rho) & \text{otherwise,}\end{cases}

so every candidate within the rate ranks above every one beyond it (damage scores are
>= 0), and among those beyond it the smaller excess ranks higher. CMA-ES and differential
evolution use only the ranking, so o needs no scale. The curve's ``best`` and ``mean`` are
then of o. The detector's threshold is fixed for the whole search: the configuration's
``detector.threshold``, or one calibration on the defender's attack-free runs
(:func:`calibrate_defender`, stream ``SeedSequence(seed, spawn_key=(5,))``) set in every
rollout's configuration (``selection["detector"]`` records it). A search without a rate
switches the rollouts' detector off instead (a run's draws do not depend on it).

A stealthy attack is usually a weak copy of a strong one, far from the starts in weight space,
so the search also scores the most damaging start scaled by :data:`STEALTH_SCALES` (down to the
null attack, always within the rate) as generation-0 search points, starts CMA-ES from the best
of all these by o, with a step no larger than half the largest weight of that start (the
scale of the feasible region it lies in). Selection keeps only candidates within the rate on
the validation seeds (the rule of Selection applies among them); ``selection["feasible"]`` says
whether the kept one is within it, and with none within it the lowest mean rate is kept.

Budget (closed-loop rollouts per best response)
-----------------------------------------------
``starts x training_seeds + population x generations x training_seeds + (starts + finalists) x
validation_seeds`` at most (:meth:`SearchSettings.budget`), plus ``len(STEALTH_SCALES) x
training_seeds`` for a stealthy search and its calibration's runs; a rollout already made (same
weights, same seed) is not repeated, so the count used (recorded) can be lower.

Parallelism
-----------
Every rollout is a job of kind ``rollout`` (plain data: the defender's registry entry, its
configuration and options with the policy files' bytes, the attacker's weights as lists and
the seed), run through :class:`studies.sweep.executors.Evaluator`: in this process, a process
pool or a Dask cluster. Results are put back in job order, so the search and its result do not
depend on the executor or on the number of workers.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass

import numpy as np

from workbench import validation as V
from workbench.adversary import BLACK_BOX_METHODS
from workbench.adversary import CALIBRATION_STREAM as _CALIBRATION_STREAM
from workbench.adversary import STEALTH_SCALES
from workbench.errors import ConfigError

#: Most closed-loop rollouts one best response may spend (:meth:`SearchSettings.budget`).
MAX_ROLLOUTS = 1_000_000
#: Spawn-key heads of the search's streams: training rollouts, validation rollouts, the optimiser,
#: the detector's calibration.
TRAINING_STREAM, VALIDATION_STREAM, OPTIMISER_STREAM = 2, 3, 4
CALIBRATION_STREAM = _CALIBRATION_STREAM  # the actor-critic trainer's, so both calibrate on the same runs

#: Columns of a search's curve (one row per generation; generation 0 holds the starts).
CURVE_COLUMNS = ("generation", "rollouts", "best", "mean", "best_so_far", "diverged")


@dataclass(frozen=True)
class SearchSettings:
    """Settings of a black-box best response (the module docstring gives the mathematics).

    Parameters
    ----------
    method : {"cma", "de"}
        CMA-ES or differential evolution.
    population : int
        Candidates per generation, in [5, 1000] (differential evolution needs 5).
    generations : int
        Generations, in [1, 10000]; the search makes population x generations candidates.
    training_seeds : int
        Rollouts per candidate in its training score, in [1, 1000] (the same seeds for all).
    validation_seeds : int
        Held-out rollouts per finalist and start in the selection, in [1, 1000].
    sigma0 : float
        Initial step size of CMA-ES, and the spread of differential evolution's initial
        population around the best start, in weight units; in (0, weight_bound].
    weight_bound : float
        Every searched weight lies in [-weight_bound, weight_bound] (> 0, finite).
    finalists : int
        Best search points (by training score) replayed on the validation seeds, in [1, 1000].
    min_gain : float
        Relative margin in [0, 1) by which a candidate's validation score must exceed the best
        transferred start's on every validation seed to replace it (module docstring, Selection). The default is
        above the seed-to-seed spread of the paired difference between two nearby attackers
        (a few per cent), so that a replacement is expected to win on a fresh draw too.
    features : {"tanh", "linear"}
        Attacker features phi_a of the searched weights (the trainer's default is tanh).
    iae_cap : float
        c of the damage score: finite IAEs are capped at c, a diverged run scores
        c (2 - t_d / t_sim) (> 0, finite).
    stealth_rate : float, optional
        rho in (0, 1): the stealthy best response, whose mean detection rate under the
        defender's residual detector must stay at most rho (module docstring, Stealth). It
        needs a detector in the defender's configuration, and rho above its false-alarm rate
        (checked by :func:`search`). Default None: no constraint.
    """

    method: str = "cma"
    population: int = 8
    generations: int = 6
    training_seeds: int = 2
    validation_seeds: int = 3
    sigma0: float = 0.3
    weight_bound: float = 5.0
    finalists: int = 3
    min_gain: float = 0.05
    features: str = "tanh"
    iae_cap: float = 1e4
    stealth_rate: float | None = None

    def __post_init__(self):
        V.choice("search.method", self.method, BLACK_BOX_METHODS)
        V.integer("search.population", self.population, low=5, high=1000)
        V.integer("search.generations", self.generations, low=1, high=10_000)
        V.integer("search.training_seeds", self.training_seeds, low=1, high=1000)
        V.integer("search.validation_seeds", self.validation_seeds, low=1, high=1000)
        V.real("search.weight_bound", self.weight_bound, low=0.0, low_open=True)
        V.real("search.sigma0", self.sigma0, low=0.0, high=self.weight_bound, low_open=True)
        V.integer("search.finalists", self.finalists, low=1, high=1000)
        V.real("search.min_gain", self.min_gain, low=0.0, high=1.0, high_open=True)
        V.choice("search.features", self.features, ("tanh", "linear"))
        V.real("search.iae_cap", self.iae_cap, low=0.0, low_open=True)
        if self.stealth_rate is not None:
            V.real("search.stealth_rate", self.stealth_rate, low=0.0, high=1.0, low_open=True, high_open=True)
        if self.budget(3) > MAX_ROLLOUTS:
            raise ConfigError("search.generations", f"the search would make up to {self.budget(3)} rollouts (population "
                                                    f"x generations x training_seeds + validation); at most "
                                                    f"{MAX_ROLLOUTS} (MAX_ROLLOUTS)")

    def budget(self, starts: int) -> int:
        """Most closed-loop rollouts of a search from ``starts`` start candidates (a stealthy
        search adds the scaled copies of its best start, :data:`STEALTH_SCALES`)."""
        ladder = len(STEALTH_SCALES) if self.stealth_rate is not None else 0
        return ((starts + ladder) * self.training_seeds + self.population * self.generations * self.training_seeds
                + (starts + self.finalists + (ladder > 0)) * self.validation_seeds)

    def to_dict(self) -> dict:
        return asdict(self)


def search_settings(options: dict | None, field_prefix: str = "search") -> SearchSettings:
    """:class:`SearchSettings` of a dict of its fields; an unknown key is a ConfigError naming it."""
    from dataclasses import fields

    options = dict(options or {})
    allowed = [f.name for f in fields(SearchSettings)]
    for key in options:
        if key not in allowed:
            raise ConfigError(f"{field_prefix}.{key}", f"unknown option; allowed: {', '.join(allowed)}")
    return SearchSettings(**options)


@dataclass(frozen=True)
class Start:
    """A start candidate: its label, feature kind and weights W_a [M, F_a, NU], and whether it
    is a transferred attack (one the result is compared with: see the module docstring,
    Selection)."""

    label: str
    features: str
    weights: np.ndarray
    transferred: bool = False


@dataclass
class SearchResult:
    """What :func:`search` returns: the chosen attacker and the record of the search."""

    features: str
    weights: np.ndarray
    chosen: str
    curve: list
    selection: dict
    budget: dict

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame(self.curve, columns=list(CURVE_COLUMNS))


def damage_score(iae: float, status: str, diverged_at: float, duration: float, cap: float) -> float:
    """The bounded damage score of one rollout (module docstring)."""
    if status == "ok" and math.isfinite(iae):
        return min(float(iae), cap)
    t = diverged_at if math.isfinite(diverged_at) else 0.0
    return cap * (2.0 - min(max(t / duration, 0.0), 1.0))


def rollout_job(defender: dict, features: str, weights: np.ndarray, seed: int, stream: tuple, key: str) -> dict:
    """The job of one rollout: ``defender`` (``backend``, ``registry``, ``config``, ``options``,
    ``files``: a sweep job's defender part, files attached) against the attacker ``weights``."""
    return {**defender, "kind": "rollout", "key": key, "seed": int(seed), "stream": [int(s) for s in stream],
            "attacker": {"features": features, "weights": np.asarray(weights, float).tolist()}}


class _Search:
    """One black-box best response (see :func:`search`)."""

    def __init__(self, defender, shape, starts, settings, seed, evaluate, label):
        self.defender, self.shape, self.s, self.seed = defender, tuple(shape), settings, int(seed)
        self.starts, self.evaluate, self.label = list(starts), evaluate, label
        self.cache: dict = {}
        self.rollouts = 0
        self.curve: list[dict] = []
        self.points: list[tuple[float, int, np.ndarray]] = []     # (training score, order, W) of search points
        self.best_so_far = -math.inf
        self.detector: dict | None = None     # the threshold the rollouts ran with (stealthy search)

    # ------------------------------------------------------------------ scoring
    def scores(self, candidates: list[tuple[str, np.ndarray]], stream_head: int, seeds: int) -> list[dict]:
        """Mean damage score, mean IAE (inf when a run diverged) and diverged count of every
        (features, W) candidate over ``seeds`` rollouts of stream ``stream_head``."""
        jobs, slots = [], []
        for features, W in candidates:
            for k in range(seeds):
                ckey = (features, np.asarray(W, float).tobytes(), stream_head, k)
                slots.append(ckey)
                if ckey not in self.cache and ckey not in {j[0] for j in jobs}:
                    jobs.append((ckey, rollout_job(self.defender, features, W, self.seed, (stream_head, k),
                                                   f"{self.label}-{stream_head}-{len(self.cache) + len(jobs)}")))
        if jobs:
            for (ckey, _), res in zip(jobs, self.evaluate([j for _, j in jobs])):
                if res.get("status") == "error":
                    raise RuntimeError(f"a rollout of the best-response search failed: {res['message']}")
                self.cache[ckey] = res
            self.rollouts += len(jobs)
        out = []
        for i in range(len(candidates)):
            runs = [self.cache[c] for c in slots[i * seeds:(i + 1) * seeds]]
            sc = [damage_score(r["IAE"], r["run_status"], r["diverged_at"], r["duration"], self.s.iae_cap) for r in runs]
            diverged = sum(r["run_status"] != "ok" for r in runs)
            det = [_rate(r.get("detection_rate", math.nan)) for r in runs]
            row = {"score": float(np.mean(sc)), "IAE": float(np.mean([r["IAE"] for r in runs])) if not diverged
                   else math.inf, "diverged": diverged, "per_seed": sc}
            if self.s.stealth_rate is not None:
                row.update(detection_rate=float(np.mean(det)), detection_per_seed=det)
            row["objective"] = stealth_objective(row["score"], row.get("detection_rate", 0.0), self.s.stealth_rate)
            out.append(row)
        return out

    def generation(self, g: int, X: np.ndarray) -> list[float]:
        """Training scores of the search points X [P, d], recorded in the curve."""
        res = self.scores([(self.s.features, x.reshape(self.shape)) for x in X], TRAINING_STREAM, self.s.training_seeds)
        sc = [r["objective"] for r in res]
        for x, r in zip(X, res):
            self.points.append((r["objective"], len(self.points), np.array(x.reshape(self.shape))))
        self.record(g, sc, sum(r["diverged"] for r in res))
        return sc

    def record(self, g: int, sc: list[float], diverged: int) -> None:
        self.best_so_far = max(self.best_so_far, max(sc))
        self.curve.append({"generation": g, "rollouts": self.rollouts, "best": max(sc), "mean": float(np.mean(sc)),
                           "best_so_far": self.best_so_far, "diverged": diverged})

    # ------------------------------------------------------------------ the search
    def run(self) -> SearchResult:
        s = self.s
        started = time.perf_counter()
        start_res = self.scores([(st.features, st.weights) for st in self.starts], TRAINING_STREAM, s.training_seeds)
        if self.starts:
            self.record(0, [r["objective"] for r in start_res], sum(r["diverged"] for r in start_res))
        mapped = [(r["objective"], -i, np.clip(np.asarray(st.weights, float).ravel(), -s.weight_bound, s.weight_bound),
                   r["score"]) for i, (st, r) in enumerate(zip(self.starts, start_res))
                  if st.features == s.features and np.shape(st.weights) == self.shape]
        mapped.sort(key=lambda t: (t[0], t[1]), reverse=True)
        if s.stealth_rate is not None:
            # the ladder: the most damaging start scaled towards the null attack (Stealth)
            top = max(mapped, key=lambda t: (t[3], t[1]))[2] if mapped else np.zeros(int(np.prod(self.shape)))
            ladder = np.array([f * top for f in STEALTH_SCALES])
            for obj, x in zip(self.generation(0, ladder), ladder):
                mapped.append((obj, -len(mapped), x, math.nan))
            mapped.sort(key=lambda t: (t[0], t[1]), reverse=True)
        x0 = mapped[0][2] if mapped else np.zeros(int(np.prod(self.shape)))
        others = [m[2] for m in mapped[1:]]
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(OPTIMISER_STREAM,)))
        self.sigma = s.sigma0
        if s.stealth_rate is not None:  # a step on the scale of the stealthy start (Stealth)
            top = float(np.max(np.abs(x0)))
            self.sigma = min(s.sigma0, 0.5 * top) if top > 0 else s.sigma0 * min(f for f in STEALTH_SCALES if f > 0)
        (self._cma if s.method == "cma" else self._de)(x0, others, rng)
        return self.select(start_res, time.perf_counter() - started)

    def _cma(self, x0, others, rng) -> None:
        import cma

        s = self.s
        opts = {"popsize": s.population, "bounds": [-s.weight_bound, s.weight_bound],
                "randn": lambda lam, n: rng.standard_normal((lam, n)), "seed": math.nan,
                "verbose": -9, "verb_disp": 0, "verb_log": 0, "verb_filenameprefix": "",
                "tolfun": 0, "tolfunhist": 0, "tolx": 0, "tolflatfitness": 10**9, "tolstagnation": 10**9,
                "maxiter": s.generations + 1}
        es = cma.CMAEvolutionStrategy(list(x0), self.sigma, opts)
        if others:
            es.inject([list(x) for x in others[:s.population]], force=True)
        for g in range(1, s.generations + 1):
            X = np.array(es.ask(), float)
            sc = self.generation(g, X)
            es.tell(list(X), [-v for v in sc])

    def _de(self, x0, others, rng) -> None:
        from scipy.optimize import differential_evolution

        s = self.s
        d = x0.size
        init = [x0] + others[:s.population - 1]
        while len(init) < s.population:
            init.append(x0 + self.sigma * rng.standard_normal(d))
        init = np.clip(np.array(init, float), -s.weight_bound, s.weight_bound)
        count = [0]

        def batch(_func, xs):
            # scipy evaluates each generation as workers(func, population): the population
            # goes out as rollout jobs instead of calls of func
            count[0] += 1
            return [-v for v in self.generation(count[0], np.array(list(xs), float))]

        import inspect

        # scipy >= 1.15 names the Generator rng; older versions take it as seed
        key = "rng" if "rng" in inspect.signature(differential_evolution).parameters else "seed"
        differential_evolution(_not_called, [(-s.weight_bound, s.weight_bound)] * d, init=init,
                               maxiter=s.generations - 1, polish=False, updating="deferred", workers=batch,
                               tol=0.0, atol=0.0, **{key: rng})

    def select(self, start_res, wall: float) -> SearchResult:
        s = self.s
        start_keys = {(st.features, np.asarray(st.weights, float).tobytes()) for st in self.starts}
        finalists, seen = [], set()
        for score, order, W in sorted(self.points, key=lambda p: (-p[0], p[1])):
            k = W.tobytes()
            if k in seen or (s.features, k) in start_keys:
                continue
            seen.add(k)
            finalists.append((f"search {len(finalists) + 1}", score, W))
            if len(finalists) == s.finalists:
                break
        cands = ([(f"start:{st.label}", r["score"], st.features, np.asarray(st.weights, float))
                  for st, r in zip(self.starts, start_res)]
                 + [(label, score, s.features, W) for label, score, W in finalists])
        if s.stealth_rate is not None:  # the null attack is always within the rate: a feasible fallback
            cands.append(("null", math.nan, s.features, np.zeros(self.shape)))
        val = self.scores([(f, W) for _, _, f, W in cands], VALIDATION_STREAM, s.validation_seeds)
        rho = s.stealth_rate
        eligible = None if rho is None else [v["detection_rate"] <= rho for v in val]
        best = _choose(val, [st.transferred for st in self.starts], s.min_gain, eligible)
        label, _, features, W = cands[best]
        rows = []
        for c, v in zip(cands, val):
            rows.append({"candidate": c[0], "training_score": c[1], "validation_score": v["score"], "IAE": v["IAE"],
                         "diverged": v["diverged"], "validation_per_seed": v["per_seed"]})
            if rho is not None:
                rows[-1].update(detection_rate=v["detection_rate"], detection_per_seed=v["detection_per_seed"])
        selection = {"validation_seeds": s.validation_seeds, "chosen": label, "candidates": rows}
        if rho is not None:
            selection.update(stealth_rate=rho, feasible=bool(eligible[best]), detection_rate=val[best]["detection_rate"],
                             detector=self.detector)
        budget = {**s.to_dict(), "starts": len(self.starts), "rollouts_max": s.budget(len(self.starts)),
                  "rollouts_used": self.rollouts, "wall_s": wall}
        return SearchResult(features, np.array(W), label, self.curve, selection, budget)


def _choose(val: list[dict], transferred: list[bool], min_gain: float, eligible: list[bool] | None = None) -> int:
    """Index of the kept candidate (module docstring, Selection). ``val``: the validation
    scores of the starts (flags ``transferred``) followed by the finalists; ``eligible``: the
    candidates within the stealth rate (default all). With none eligible, the candidate of the
    lowest validation detection rate (then the most damage, then the earlier)."""
    ok = [True] * len(val) if eligible is None else list(eligible)
    if not any(ok):
        return min(range(len(val)), key=lambda i: (val[i]["detection_rate"], -val[i]["score"], i))
    order = lambda i: (val[i]["score"], -i)  # noqa: E731
    n = len(transferred)
    pool = ([i for i in range(n) if transferred[i] and ok[i]] or [i for i in range(n) if ok[i]]
            or [i for i in range(len(val)) if ok[i]])
    best = max(pool, key=order)
    need = val[best]["score"] + min_gain * abs(val[best]["score"])
    for j in sorted((j for j in range(len(val)) if j != best and ok[j]), key=order, reverse=True):
        if val[j]["score"] >= need and val[j]["score"] > val[best]["score"] and all(
                a >= b + min_gain * abs(b) for a, b in zip(val[j]["per_seed"], val[best]["per_seed"])):
            return j
    return best


def _rate(value) -> float:
    """A rollout's detection rate as the constraint reads it: NaN (no attacked step) is 0."""
    v = float(value)
    return 0.0 if math.isnan(v) else v


def stealth_objective(score: float, detection_rate: float, rate: float | None) -> float:
    """The ranked objective of a candidate (module docstring, Stealth): its damage score within
    the rate (or without one), else minus its excess detection rate, below every candidate
    within the rate (damage scores are >= 0)."""
    if rate is None or detection_rate <= rate:
        return float(score)
    return -float(detection_rate - rate)


def _not_called(x):  # differential_evolution's func: the population is scored in batch (workers)
    raise AssertionError("the search scores candidates in batches")


def search(defender: dict, shape, starts: list[Start], settings: SearchSettings, seed: int, evaluate,
           label: str = "search") -> SearchResult:
    """A black-box best response against ``defender`` (module docstring).

    Parameters
    ----------
    defender : dict
        The defender part of a job: ``backend``, ``registry``, ``config`` (its problem with
        ``attack.model = "none"`` and the attack probability), ``options``, ``files``.
    shape : tuple
        (M, F_a, NU) of the searched weights (:attr:`SearchSettings.features`).
    starts : list of Start
        Start candidates (transferred attackers, the actor-critic result, the linear attack).
    settings : SearchSettings
    seed : int
        Entropy of the rollouts' and the optimiser's SeedSequences.
    evaluate : callable
        ``evaluate(jobs) -> results`` in job order (:meth:`studies.sweep.executors.Evaluator.map`).
    label : str
        Prefix of the jobs' keys.

    With ``settings.stealth_rate`` the defender's configuration must hold a detector (module
    docstring, Stealth; :func:`rollout_detector`); ``selection`` then also records
    ``stealth_rate``, ``feasible``, the kept candidate's ``detection_rate`` and the
    ``detector`` threshold, and every candidate's validation detection rates.
    """
    defender, detector = rollout_detector(defender, settings, seed)
    run = _Search(defender, shape, starts, settings, seed, evaluate, label)
    run.detector = detector
    return run.run()


def rollout_detector(defender: dict, settings: SearchSettings, seed: int) -> tuple[dict, dict | None]:
    """The defender's job part as the rollouts run it, and the detector record (None without
    a stealth rate).

    Without a stealth rate the rollouts need no detector: it is switched off (the draws of a
    run do not depend on it, :meth:`workbench.simulator.Simulator.run`), so no rollout
    calibrates. With one, the threshold is the configuration's ``detector.threshold`` or is
    calibrated once here (:func:`calibrate_defender`) and set in every rollout's configuration.
    """
    config = dict(defender["config"])
    det = dict(config.get("detector", {}))
    on = det.get("kind", "none") != "none"
    rho = settings.stealth_rate
    if rho is None:
        if on:
            config["detector"] = {**det, "kind": "none"}
        return {**defender, "config": config}, None
    if not on:
        raise ConfigError("search.stealth_rate", "needs a residual detector ([detector] kind = chi2 or cusum, "
                                                 "with noise) in the defender's configuration")
    from workbench.detectors import DetectorSpec

    spec = DetectorSpec(**det)
    if rho <= spec.false_alarm:
        raise ConfigError("search.stealth_rate", f"must be above the detector's false-alarm rate "
                                                 f"{spec.false_alarm:g}, got {rho:g}")
    if spec.threshold is not None:
        record = {"source": "given", "kind": spec.kind, "threshold": spec.threshold}
    else:
        record = calibrate_defender(defender, seed)
        config["detector"] = {**det, "threshold": record["threshold"]}
    return {**defender, "config": config}, record


def calibrate_defender(defender: dict, seed: int) -> dict:
    """:func:`workbench.simulator.calibrate` of the defender's detector on its attack-free runs,
    from ``SeedSequence(seed, spawn_key=(CALIBRATION_STREAM,))`` (its own stream), in this
    process (a handful of runs, against the search's hundreds)."""
    import tempfile

    from workbench import config as wb_config
    from workbench.simulator import calibrate

    from . import runner
    from .sweep.jobs import _materialise, _register

    _register(defender)
    with tempfile.TemporaryDirectory(prefix="calibrate-") as folder:
        job = _materialise(defender, folder)
        cfg = wb_config.from_dict(job["config"])
        ctrl, _ = runner.build(cfg, job["backend"], job["options"])
        return calibrate(cfg.problem, ctrl, np.random.SeedSequence(int(seed), spawn_key=(CALIBRATION_STREAM,)))


def search_policy(result: SearchResult, problem, **meta):
    """The chosen attacker as a policy file's contents (``role = "attacker"``), its meta holding
    the method, the search budget and selection and a summary of the curve, merged with ``meta``."""
    from importlib import metadata

    from workbench.adversary import attacker_data

    versions = {}
    for pkg in ("dslc-workbench", "numpy", "scipy", "cma"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    # the wall time stays out of the file (it is in the sweep's record): the file's bytes depend
    # on the search alone, not on the executor or the machine's load
    budget = {k: v for k, v in result.budget.items() if k != "wall_s"}
    info = {"method": result.budget["method"], "search": budget, "selection": result.selection,
            "chosen": result.chosen, "final_generation": result.curve[-1] if result.curve else None,
            "problem": {"robots": problem.robots, "task": problem.task.kind, "beta": np.asarray(problem.beta).tolist(),
                        "attack_bound": list(problem.limits.attack_bound),
                        "defence_bound": list(problem.limits.defence_bound), "duration": problem.timing.duration},
            "versions": versions}
    info.update(meta)
    return attacker_data(problem, result.features, result.weights, info)


def run_searches(requests: list[dict], evaluator, threads: int | None = None) -> list:
    """Run several searches (``requests``: keyword arguments of :func:`search` without
    ``evaluate``) sharing one evaluator (:func:`each_search`). Returns, in order, each
    SearchResult or the exception it raised."""
    out = [None] * len(requests)
    for i, result in each_search(requests, evaluator, threads):
        out[i] = result
    return out


class _Cancelled(Exception):
    """Raised in a search thread whose caller stopped listening (an interrupt, a failed save)."""


def each_search(requests: list[dict], evaluator, threads: int | None = None):
    """Yield ``(index, result)`` of every search in ``requests`` as soon as it ends: its
    SearchResult, or the exception it raised (one failed best response does not stop the
    others). With a parallel evaluator each search runs in its own thread, so that the
    rollouts of all of them keep the workers busy; each search's result still depends on its
    request alone (rollouts are put back in job order), not on which ends first.

    The caller can commit each result when it is yielded: a sweep killed during the stage
    keeps every search that ended. If the caller stops (an exception at the ``yield``, or it
    closes the generator), the searches still running stop at their next batch of rollouts."""
    stop = threading.Event()

    def evaluate(jobs):
        if stop.is_set():
            raise _Cancelled("the best-response stage was stopped")
        return evaluator.map(jobs)

    def one(req):
        try:
            return search(evaluate=evaluate, **req)
        except Exception as exc:  # one failed best response is recorded, the others go on
            return exc

    if not getattr(evaluator, "parallel", False) or len(requests) <= 1:
        for i, req in enumerate(requests):
            yield i, one(req)
        return
    from concurrent.futures import ThreadPoolExecutor, as_completed

    pool = ThreadPoolExecutor(max_workers=threads or min(len(requests), 32))
    try:
        futures = {pool.submit(one, req): i for i, req in enumerate(requests)}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    finally:
        stop.set()
        pool.shutdown(wait=True, cancel_futures=True)
