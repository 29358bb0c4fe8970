"""Running a sweep: check everything, then train the attackers and policies the cells need,
then run the cells, then rebuild runs.csv, the tables and the manifest from the cell files."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import click

from workbench import config as wb_config
from workbench import features
from workbench import validation as V
from workbench.adversary import BLACK_BOX_METHODS, attacker_weights, linear_attacker_weights
from workbench.errors import ConfigError
from workbench.io import OutputSet, atomic_write_json, atomic_write_text
from workbench.policy import load_policy

from .. import provenance, tables
from ..best_response import Start, each_search, search_policy, search_settings
from . import store
from .store import strict_json
from .cells import (Cell, cell_config, cell_seed, initial_path, keyed, plan, response_base, response_config,
                    response_seed, train_base, train_config, uses_initial)
from .checks import response_settings, validate
from .executors import SCHEDULER_TIMEOUT, WORKER_ENV, Evaluator, connect, results
from .jobs import attach, registry_entry
from .spec import INITIAL, PLACEHOLDERS, TRAINED, SweepSpec, beta_label, bound_label, iae_start


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns: the output folder, the rows of runs.csv (canonical
    order), how many cells ran in this invocation, the count of each status and whether the
    folder already held this sweep finished."""

    out: Path
    rows: list
    ran: int
    counts: dict
    #: True when ``out`` already held this sweep, finished, and nothing was run or written.
    finished_before: bool = False

    @property
    def all_failed(self) -> bool:
        """Whether every cell of the sweep is an error (the command then exits non-zero)."""
        return bool(self.rows) and self.counts["error"] == len(self.rows)


def resolve(opts: dict, policy_path: str | None) -> dict:
    """``opts`` with ``"@trained"`` / ``"@initial"`` replaced by the trained policy's paths."""
    if any(v in PLACEHOLDERS for v in opts.values()) and policy_path is None:
        raise RuntimeError("option '@trained' or '@initial' used but no trained policy is available")
    paths = {TRAINED: policy_path, INITIAL: initial_path(policy_path) if policy_path else None}
    return {k: (paths[v] if isinstance(v, str) and v in paths else v) for k, v in opts.items()}


def _options(spec: SweepSpec, label: str, policy_path: str | None) -> dict:
    """A label's options over its back-end's config table, placeholders resolved."""
    base = spec.config.get("controller", {}).get(spec.backend(label), {})
    return resolve({**base, **spec.options.get(label, {})}, policy_path)


def run_sweep(spec: SweepSpec, out, *, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, force: bool = False, quiet: bool = False, progress: bool = True,
              command: str = "sweep",
              scheduler_timeout: float = SCHEDULER_TIMEOUT, client=None,
              _interrupt_after: int | None = None) -> SweepResult:
    """Run (or finish, with ``resume``) the sweep ``spec`` into the folder ``out``.

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder (created).  See :mod:`studies.sweep.store` for what it holds and when
        it may be written.
    workers : int, optional
        Local worker processes (default ``os.cpu_count()``; 1 = in this process).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler; overrides ``workers``.
    scheduler_timeout : float
        Seconds allowed for connecting to ``scheduler`` (default :data:`SCHEDULER_TIMEOUT`);
        the connection is made before anything is written to ``out``.
    client : dask.distributed.Client, optional
        An open client to run on instead of ``scheduler`` (left open).
    resume : bool
        Run only the cells without a valid cell file.
    force : bool
        Start over in a non-empty ``out``: whatever sweep it holds is discarded (after every
        check; said on stderr unless ``progress=False``, and recorded in the manifest's
        ``discarded``), other files are kept.  Excludes ``resume``.
    quiet : bool
        Plain log lines instead of a progress bar; ``progress=False`` silences both.
    _interrupt_after : int, optional
        Test hook: raise KeyboardInterrupt after that many cells were persisted (a simulated
        Ctrl-C or kill).
    """
    workers = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError("--workers", f"must be an integer >= 1, got {workers!r}")
    cells = plan(spec)
    validate(spec, cells)
    if spec.response_method in BLACK_BOX_METHODS and any(c.response_key for c in cells):
        sweep_search_settings(spec)
    out = Path(V.path_text("--out", out))
    stale = store.prepare(spec, out, resume, force)
    if not (resume or force) and (rows := store.finished_rows(spec, out)) is not None:
        # the same sweep, finished, into its own folder: nothing to run, nothing rewritten
        if progress:
            click.echo(f"{out} already holds this sweep, finished: nothing run, nothing written", err=True)
        return SweepResult(out, rows, 0, {s: sum(r["status"] == s for r in rows) for s in store.STATUSES},
                           finished_before=True)
    # Connect before anything is created under out: an unreachable scheduler leaves no trace.
    own = client is None and scheduler is not None
    if own:
        client = connect(scheduler, scheduler_timeout)
    try:
        outputs = OutputSet(_made(out), command.split()[0])
        run = _Run(spec, out, cells, workers, client, quiet, progress)
        run.discarded, run.fresh, run.outputs = _put_aside(outputs, stale, force, progress), force, outputs
        return run.all(resume, command, scheduler, _interrupt_after)
    finally:
        if own:
            client.close()


def _made(out: Path) -> Path:
    """``out``, created (a ConfigError naming ``--out`` when it cannot be)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--out", f"cannot write to {out}: {V.os_reason(exc)}") from None
    return out


def _put_aside(outputs: OutputSet, stale: list[str], force: bool, progress: bool) -> list[str]:
    """``force``: open the new sweep's set, the earlier sweep's files ``stale`` put aside until it
    is complete (an unfinished one of an earlier ``--force`` is replaced), saying so on stderr
    unless silenced; returns the top-level names touched."""
    if not force:
        return []
    outputs.begin([], old=stale)
    counts: dict[str, int] = {}
    for name in stale:
        top = Path(name).parts[0]
        counts[top] = counts.get(top, 0) + 1
    if stale and progress:
        what = ", ".join(f"{top} ({n} files)" if top in store.SUB_FOLDERS else top for top, n in counts.items())
        click.echo(f"--force: discarding the earlier sweep in {outputs.folder}: {what} (kept aside in "
                   f"{outputs.aside.name} until this sweep is complete)", err=True)
    return list(counts)


class _Run:
    """One invocation of a sweep into a checked folder (see :func:`run_sweep`)."""

    def __init__(self, spec, out, cells, workers, client, quiet, progress):
        self.spec, self.out, self.cells, self.workers, self.client = spec, out, cells, workers, client
        self.log = _Reporter(len(cells), quiet, progress)
        self.pol_dir = out / "policies"
        self.policies: dict[str, str] = {}
        self.responses: dict[str, str] = {}
        self.train_errors: dict[str, str] = {}
        self.actor_critic: dict[str, dict] = {}  # black-box method: the actor-critic results, its starts
        self.discarded: list[str] = []          # entries of an earlier sweep removed by force
        self.fresh = False                      # force: a policy file already there is not reused
        self.outputs = OutputSet(out, "sweep")  # commits the sweep's files as a set

    def all(self, resume, command, scheduler, interrupt_after) -> SweepResult:
        started = provenance.now()
        atomic_write_json(self.out / "sweep.json", {"fingerprint": self.spec.fingerprint(), "spec": self.spec.to_dict()})
        (self.out / "cells").mkdir(exist_ok=True)
        self.train()
        done = {c.key: rec for c in self.cells
                if (rec := store.load_cell(self.out / "cells" / f"{c.key}.json", c)) is not None} if resume else {}
        ran = self.run_cells(done, interrupt_after)
        rows = [store.row(done[c.key]) for c in self.cells]
        store.write_outputs(rows, self.out)
        counts = {s: sum(r["status"] == s for r in rows) for s in store.STATUSES}
        manifest = {**self.manifest(command, scheduler, resume, ran, counts), "started": started,
                    "finished": provenance.now(), **provenance.provenance(),
                    "files": sorted({*store.written_by(self.spec, self.out), *self.actor_critic_written(),
                                     "manifest.json"})}
        self.outputs.commit(lambda staged: atomic_write_json(staged, manifest))
        return SweepResult(self.out, rows, ran, counts)

    # ----------------------------------------------------------------- training
    def train(self) -> None:
        """Learned attackers / trained policies (once per training key, reused on resume), then
        best responses (once per response key); a best response whose defender deploys a
        trained policy ('@trained', '@initial') waits for that training.

        Every result is committed into ``policies/`` as soon as its job ends, and a later call
        into the same folder (``resume``, or the same sweep run again) reuses it: a trained
        policy, a best response, and with a black-box method also the actor-critic start of a
        best response whose search had not ended (:func:`actor_critic_files`)."""
        train_jobs, response_jobs = self.train_jobs(), self.response_jobs()
        waiting = [j for j in response_jobs if j["train_key"]]
        first = train_jobs + [j for j in response_jobs if not j["train_key"]]
        if first or waiting:
            self.pol_dir.mkdir(exist_ok=True)
        black_box = self.spec.response_method in BLACK_BOX_METHODS
        if black_box and not self.fresh:   # committed actor-critic starts are not trained again
            for job in response_jobs:
                if (ac := self.committed_actor_critic(job["key"])) is not None:
                    self.actor_critic[job["key"]] = ac
            if self.actor_critic:
                self.log.line(f"reusing {len(self.actor_critic)} actor-critic best responses committed earlier")
        searched = []
        for batch in (first, waiting):
            if batch:
                ready = [self.ready(job) for job in batch]
                searched += [j for j in ready if j["kind"] == "respond"]
                todo = [j for j in ready if j["kind"] != "respond" or j["key"] not in self.actor_critic]
                if todo:
                    self.run_training(todo)
        if searched and black_box:
            self.search_responses(searched)

    def train_jobs(self) -> list[dict]:
        spec, jobs = self.spec, []
        for c in self.cells:
            if not c.train_key or c.train_key in self.policies:
                continue
            path = (self.pol_dir / f"{c.train_key}.npz").resolve()
            self.policies[c.train_key] = str(path)
            reusable = store.policy_usable(path) and (not uses_initial(spec)
                                                      or store.policy_usable(Path(initial_path(str(path)))))
            if reusable and not self.fresh:
                continue
            # the bound is not in the seed's key: every bound trains from the same draws
            seq = keyed(spec.base_seed, f"train|{train_base(spec, c.robots, c.beta)}")
            jobs.append({"kind": "train", "key": c.train_key, "backend": spec.trainer,
                         "registry": registry_entry(spec.trainer), "options": spec.train_options,
                         "config": train_config(spec, c.robots, c.beta, c.bound),
                         "entropy": seq.entropy, "spawn_key": list(seq.spawn_key)})
        return jobs

    def response_jobs(self) -> list[dict]:
        spec, jobs = self.spec, []
        settings = response_settings(spec).to_dict() if any(c.response_key for c in self.cells) else None
        for c in self.cells:
            if not c.response_key or c.response_key in self.responses:
                continue
            path = (self.pol_dir / f"{c.response_key}.npz").resolve()
            self.responses[c.response_key] = str(path)
            if not self.fresh and store.policy_usable(path):
                continue
            jobs.append({"kind": "respond", "key": c.response_key, "label": c.label, "backend": c.backend,
                         "registry": registry_entry(c.backend), "train_key": c.train_key,
                         "config": response_config(spec, c), "settings": settings,
                         "episodes": spec.response_episodes, "validation": spec.response_validation,
                         "seed": response_seed(spec.base_seed, response_base(c.label, c.robots, c.beta))})
        return jobs

    def ready(self, job: dict) -> dict:
        """A training job with its defender's options resolved and its files attached."""
        if job["kind"] == "respond":
            policy = self.policies.get(job["train_key"]) if job["train_key"] else None
            job = {**job, "train_error": self.train_errors.get(job["train_key"])}
            try:
                job["options"] = _options(self.spec, job["label"], policy)
            except RuntimeError as exc:
                job["options"], job["train_error"] = {}, str(exc)
            job["recorded_options"] = job["options"]
        return attach(job)

    def run_training(self, batch: list[dict]) -> None:
        n_train, n_resp = sum(j["kind"] == "train" for j in batch), sum(j["kind"] == "respond" for j in batch)
        self.log.line(", ".join(text for n, text in (
            (n_train, f"training {n_train} policies with {self.spec.trainer} (learned attacker)"),
            (n_resp, f"training {n_resp} best-response attackers")) if n))
        for res in results(batch, self.workers, self.client):
            if res.get("status") == "error":
                self.train_errors[res["key"]] = res["message"]
                self.log.line(f"training {res['key']} failed: {res['message']}")
                continue
            if res["kind"] == "respond" and self.spec.response_method in BLACK_BOX_METHODS:
                # a start of the search: committed now, so that a kill does not lose it, and read
                # back, so that a resumed sweep starts its search from exactly the same data
                store.save_response(self.pol_dir, {**res, "key": actor_critic_stem(res["key"])})
                self.actor_critic[res["key"]] = self.committed_actor_critic(res["key"]) or res
            else:
                (store.save_response if res["kind"] == "respond" else store.save_training)(self.pol_dir, res)
            self.log.line(f"trained {res['key']} in {res['wall_s']:.1f} s")

    # ----------------------------------------------------------------- black-box best responses
    def committed_actor_critic(self, key: str) -> dict | None:
        """The actor-critic start of the best response ``key`` committed in ``policies/``
        (``<key>.actor-critic.npz`` and its record; :func:`actor_critic_files`), as the
        trainer's result reads (policy, selection, prediction, curve, wall_s), or None when
        it is not there whole (then it is trained again)."""
        stem = self.pol_dir / actor_critic_stem(key)
        path = stem.with_name(stem.name + ".npz")
        record = store.read_json(stem.with_name(stem.name + ".json"))
        if not (isinstance(record, dict) and {"selection", "prediction", "curve", "wall_s"} <= set(record)
                and store.policy_usable(path)):
            return None
        return {**record, "key": key, "kind": "respond", "policy": load_policy(path, "policy")}

    def transferred_policy(self, c: Cell) -> str | None:
        """The attacker file replayed by the ``learned`` cells of ``c``'s (robots, beta, bound):
        the black-box search starts from it (None: the sweep has no such attacker)."""
        spec = self.spec
        if "learned" not in spec.attacks:
            return None
        if spec.attack_policy is not None:
            return str(Path(spec.attack_policy).resolve())
        same = (c.robots, beta_label(c.beta), None if c.bound is None else bound_label(c.bound))
        for other in self.cells:
            if other.attack == "learned" and other.train_key and (
                    other.robots, beta_label(other.beta), None if other.bound is None else bound_label(other.bound)) == same:
                path = self.policies.get(other.train_key)
                return path if other.train_key not in self.train_errors and path and Path(path).is_file() else None
        return None

    def search_starts(self, job: dict, c: Cell, problem, settings) -> list:
        """The starts of a search: the actor-critic result, and the transferred attacks (the
        attacker the ``learned`` cells replay, the linear attack mapped into the parametrisation)."""
        starts = []
        ac = self.actor_critic.get(job["key"])
        if ac is not None:
            pol = ac["policy"]
            starts.append(Start("actor-critic", pol.attacker_features, attacker_weights(pol, problem.robots)))
        path = self.transferred_policy(c)
        if path is not None:
            pol = load_policy(path, "attack.policy")
            if pol.neighbourhood == problem.neighbourhood_dim:
                starts.append(Start(f"{self.spec.trainer}-learned", pol.attacker_features,
                                    attacker_weights(pol, problem.robots), transferred=True))
        starts.append(Start("linear", settings.features, linear_attacker_weights(problem, settings.features),
                            transferred=True))
        return starts

    def search_responses(self, jobs: list[dict]) -> None:
        """The black-box search of every best response in ``jobs`` (their actor-critic results
        are starts), all sharing one evaluator; each result is committed as a best response as
        soon as its search ends (a kill keeps every search that ended; a rerun or ``--resume``
        searches only the others)."""
        spec = self.spec
        settings = sweep_search_settings(spec)
        cells = {c.response_key: c for c in self.cells if c.response_key}
        requests, meta = [], []
        for job in jobs:
            key = job["key"]
            if job.get("train_error"):  # recorded when its actor-critic job failed
                continue
            c = cells[key]
            problem = wb_config.from_dict(response_config(spec, c)).problem
            starts = self.search_starts(job, c, problem, settings)
            shape = (problem.robots, _feature_count(settings.features, problem.neighbourhood_dim), problem.robot.NU)
            defender = {k: job[k] for k in ("backend", "registry", "config", "options", "files")}
            requests.append({"defender": defender, "shape": shape, "starts": starts, "settings": settings,
                             "seed": job["seed"], "label": key})
            meta.append((key, job, problem, [s.label for s in starts]))
        if not requests:
            return
        self.log.line(f"searching {len(requests)} best responses ({settings.method}, at most "
                      f"{settings.budget(3)} closed-loop rollouts each)")
        with Evaluator(self.workers, self.client) as evaluator:
            for i, result in each_search(requests, evaluator):
                key, job, problem, labels = meta[i]
                if isinstance(result, Exception):
                    self.train_errors[key] = f"{type(result).__name__}: {result}".replace("\n", " ")
                    self.log.line(f"best-response search {key} failed: {self.train_errors[key]}")
                    continue
                self.save_search(key, job, problem, labels, result)
                self.train_errors.pop(key, None)  # a failed actor-critic start is logged; the search found one
                self.log.line(f"best response {key}: kept {result.chosen} after {result.budget['rollouts_used']} "
                              f"rollouts in {result.budget['wall_s']:.1f} s")

    def save_search(self, key: str, job: dict, problem, labels: list, result) -> None:
        """A searched best response: its record and curve first, the policy last (its presence
        means all three are there), as :func:`studies.sweep.store.save_response` does."""

        ac = self.actor_critic.get(key)
        ac_record = None if ac is None else {"selection": ac["selection"], "prediction": ac["prediction"],
                                             "curve": ac["curve"], "wall_s": ac["wall_s"]}
        record = {"label": job["label"], "backend": job["backend"], "options": job.get("recorded_options", {})}
        # wall times stay in the record only: the file's bytes do not depend on the executor
        ac_meta = None if ac_record is None else {k: v for k, v in ac_record.items() if k != "wall_s"}
        data = search_policy(result, problem, defender=record, seed=job["seed"], command="sweep", starts=labels,
                             actor_critic=ac_meta)
        atomic_write_json(self.pol_dir / f"{key}.json", strict_json({
            "method": result.budget["method"], "selection": result.selection, "prediction": {"used": "closed-loop"},
            "curve": result.curve, "budget": result.budget, "starts": labels, "actor_critic": ac_record,
            "wall_s": result.budget["wall_s"] + (ac["wall_s"] if ac else 0.0)}))
        atomic_write_text(self.pol_dir / f"{key}.curve.csv", tables.to_csv_text(result.to_pandas()))
        data.save(self.pol_dir / f"{key}.npz")

    def actor_critic_written(self) -> list[str]:
        """The committed actor-critic starts' files, by name under the folder (the manifest
        lists them, so that ``--force`` puts them aside with the rest of the sweep)."""
        names = [f"policies/{name}" for key in self.responses for name in actor_critic_files(key)]
        return [n for n in names if (self.out / n).is_file() and not (self.out / n).is_symlink()]

    # ----------------------------------------------------------------- cells
    def cell_job(self, c: Cell) -> dict:
        spec = self.spec
        if c.attack == "learned" and spec.attack_policy is not None:
            policy = str(Path(spec.attack_policy).resolve())
        else:
            policy = self.policies.get(c.train_key) if c.train_key else None
        attacker = self.responses[c.response_key] if c.response_key else policy
        seq = cell_seed(spec, c)
        failed = [f"{what} {key}: {self.train_errors[key]}" for what, key in
                  (("policy", c.train_key), ("best response", c.response_key)) if key in self.train_errors]
        job = {"kind": "cell", "key": c.key, "backend": c.backend, "registry": registry_entry(c.backend),
               "config": cell_config(spec, c, attacker), "train_error": "; ".join(failed) or None,
               "entropy": seq.entropy, "spawn_key": list(seq.spawn_key),
               "trajectories": spec.trajectories, "curves": spec.curves}
        try:
            job["options"] = _options(spec, c.label, self.policies.get(c.train_key) if c.train_key else None)
        except RuntimeError as exc:
            job["options"], job["train_error"] = {}, str(exc)
        return attach(job)

    def run_cells(self, done: dict, interrupt_after: int | None) -> int:
        """Run every cell without a valid record into ``done``; returns how many ran."""
        by_key = {c.key: c for c in self.cells}
        jobs = (self.cell_job(c) for c in self.cells if c.key not in done)
        self.log.start(len(done))
        ran = 0
        try:
            for res in results(list(jobs), self.workers, self.client):
                c = by_key[res["key"]]
                rec = store.make_record(c, res, self.spec)
                store.save_cell(self.out, c, rec, res)
                done[c.key] = rec
                ran += 1
                self.log.step(c, rec)
                if interrupt_after is not None and ran >= interrupt_after:
                    raise KeyboardInterrupt
        finally:
            self.log.close()
        return ran

    # ----------------------------------------------------------------- record
    def manifest(self, command, scheduler, resume, ran, counts) -> dict:
        spec, root = self.spec, self.out.resolve()
        return {"command": command, "spec": spec.to_dict(), "fingerprint": spec.fingerprint(), "cells": len(self.cells),
                "iae_start": iae_start(spec), "ran_this_invocation": ran, "resumed": bool(resume), "counts": counts,
                "discarded": self.discarded,
                "seeds": {"base_seed": spec.base_seed, "seeds": list(range(spec.seeds)),
                          "derivation": "SeedSequence(base_seed, spawn_key=sha256('attack|M|beta|seed')[:16 bytes] as 4 uint32)"
                                        + (" with attack = 'paired' for every attack (paired_attacks: common random "
                                           "numbers across attacks)" if spec.paired_attacks else ""),
                          "attack_bound": "not in the key: cells that differ only in the bound share their draws",
                          "training": "SeedSequence(base_seed, spawn_key=sha256('train|' + key without the bound))",
                          "best_response": "seed = first uint64 of SeedSequence(base_seed, spawn_key="
                                           "sha256('best-response|' + key without the bound))"},
                "policies": {k: str(Path(v).relative_to(root)) if Path(v).is_relative_to(root) else v
                             for k, v in {**self.policies, **self.responses}.items()},
                "executor": {"workers": self.workers, "scheduler": scheduler, "worker_env": WORKER_ENV},
                "non_deterministic_columns": list(store.TIMING_COLUMNS)}


def sweep_search_settings(spec: SweepSpec):
    """The :class:`~studies.best_response.SearchSettings` of a sweep: ``response_search`` with
    the method of ``response_method`` (a different ``response_search.method`` is a ConfigError)."""
    given = dict(spec.response_search)
    if given.get("method", spec.response_method) != spec.response_method:
        raise ConfigError("response_search.method", f"is set by response_method ({spec.response_method!r}); got "
                                                    f"{given['method']!r}")
    return search_settings({**given, "method": spec.response_method}, "response_search")


#: Suffix of the files of a black-box best response's actor-critic start in ``policies/``.
ACTOR_CRITIC_SUFFIX = ".actor-critic"


def actor_critic_stem(key: str) -> str:
    """The file stem of the actor-critic start of the best response ``key``."""
    return key + ACTOR_CRITIC_SUFFIX


def actor_critic_files(key: str) -> list[str]:
    """The files of that start, as :func:`studies.sweep.store.save_response` writes them (the
    record and curve first, the policy last: its presence means all three are there)."""
    return [actor_critic_stem(key) + ext for ext in (".json", ".curve.csv", ".npz")]


def _feature_count(kind: str, n: int) -> int:
    return features.count(kind, n)


class _Reporter:
    """tqdm bar (cells done / total, ETA) or plain log lines (``quiet``)."""

    def __init__(self, total: int, quiet: bool, enabled: bool):
        self.total, self.quiet, self.enabled = total, quiet, enabled
        self.bar, self.count = None, 0

    def line(self, text: str) -> None:
        if self.enabled:
            if self.bar is not None:
                self.bar.write(text)
            else:
                click.echo(text, err=True)

    def start(self, already: int) -> None:
        self.count = already
        if not self.enabled:
            return
        if self.quiet:
            click.echo(f"{already}/{self.total} cells already done", err=True)
        else:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=already, unit="cell", desc="sweep", dynamic_ncols=True)

    def step(self, cell: Cell, rec: dict) -> None:
        self.count += 1
        if not self.enabled:
            return
        failed = rec["status"] == "error"
        if self.bar is not None:
            self.bar.update(1)
            if failed:
                self.bar.write(f"cell {cell.key}: error: {rec['message']}")
        else:
            click.echo(f"[{self.count}/{self.total}] {cell.key}: {rec['status']}"
                       + (f" ({rec['message']})" if failed else ""), err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
