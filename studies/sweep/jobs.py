"""The work units of a sweep, as plain data in and plain data out.

A job is a dict: its ``kind`` (``cell``, ``train``, ``respond``, ``rollout``), its key, the back-end's
registry entry (``module:Class`` and defaults, so that plug-ins and names registered at run
time exist in spawned and Dask workers), its configuration in the TOML layout, and the
policies it uses (:func:`attach`), as the data the driver read and checked
(:func:`checked_policy`): the worker builds the learned attack from it, and gives it to a
back-end whose ``policy`` option takes data (``policy_data``, e.g. dslc), and reads no file; a
``policy`` option of any other back-end travels as the file's bytes.
:func:`execute` runs one anywhere -- in this process, a pool worker or a Dask worker in another
working directory without access to the sweep's folder -- and returns the result as data; it
never raises.

A cell is one :func:`studies.runner.run` from the group's common random numbers; its row is
the run's :meth:`~workbench.metrics.Metrics.to_dict`.
"""

from __future__ import annotations

import os
import tempfile
import time
import traceback
from dataclasses import fields
from pathlib import Path

import numpy as np

from solvers import registry
from workbench import config as wb_config
from workbench.adversary import BestResponseSettings, attacker_data, attacker_policy, train_best_response
from workbench.attacks import LearnedAttack, make_attack
from workbench.controller import Learner
from workbench.errors import ConfigError
from workbench.metrics import cost_to_go, running_cost
from workbench.policy import PolicyData, load_policy

from .. import runner
from .cells import group_draws

#: Trajectory positions are kept in the curve files only up to this team size.
CURVE_MAX_POSES = 20
#: At most this many per-robot rbar_i curves are kept (evenly spaced robots).
CURVE_MAX_ROBOTS = 100
#: runs.csv names of the :class:`~workbench.metrics.Metrics` fields that it spells differently.
METRIC_NAMES = {"iae": "IAE", "itae": "ITAE", "jc": "Jc"}
#: A policy file shipped inside a job: ``{"$file": name}`` stands for the file's path.
FILE_TAG = "$file"
#: A checked policy shipped inside a job: ``{"$policy": name}`` stands for the PolicyData whose
#: fields are ``job["files"][name]``.
POLICY_TAG = "$policy"
#: A back-end's checked ``policy`` option: ``{"$policy-data": name}`` stands for the fields
#: ``job["files"][name]`` themselves, the plain mapping the back-end checks where it enters.
DATA_TAG = "$policy-data"
#: Most policies :func:`checked_policy` keeps (a sweep meets a few: the replayed attacker, the
#: trained ones).
CHECKED_POLICIES = 64
_checked: dict = {}


def checked_policy(path, field: str = "policy") -> PolicyData:
    """The policy at ``path`` read and checked once (:func:`workbench.policy.load_policy`) and
    kept while the file is the same (path, inode, modification time, size): the sweep's checks
    and its jobs meet each file on many teams and cells, and read it once."""
    try:
        info = os.stat(path)
    except (OSError, TypeError, ValueError):
        return load_policy(path, field)  # which names the field and what is wrong
    key = (os.path.realpath(path), info.st_ino, info.st_mtime_ns, info.st_size)
    data = _checked.get(key)
    if data is None:
        if len(_checked) >= CHECKED_POLICIES:
            _checked.clear()
        data = _checked[key] = load_policy(path, field)
    return data


# ---------------------------------------------------------------------------- shipping files
def registry_entry(name: str) -> list:
    """``[module, class, defaults]`` of a registry name (or ``module:Class``)."""
    module, cls, defaults = registry.entry(name)
    return [module, cls, defaults]


def _takes_data(backend) -> bool:
    """Whether the back-end's ``policy`` option takes checked data (its class says ``policy_data``)."""
    try:
        return bool(getattr(registry.controller_class(backend), "policy_data", False))
    except (ConfigError, ImportError):   # not resolvable here (its worker reports it): the file goes
        return False


def checked_options(backend, opts: dict) -> dict:
    """``opts`` with a ``policy`` path replaced by the fields of its checked data
    (:func:`checked_policy`) when the back-end takes data: the back-end is built from the one
    read."""
    value = opts.get("policy")
    if not isinstance(value, str) or not Path(value).is_file() or not _takes_data(backend):
        return opts
    data = checked_policy(value, f"controller.{backend}.policy")
    return {**opts, "policy": {f.name: getattr(data, f.name) for f in fields(PolicyData)}}


def attach(job: dict) -> dict:
    """``job`` with every policy path it names replaced, so that the job runs where the path does
    not exist and no worker reads a file: the fields of the checked data (:func:`checked_policy`)
    go in ``job["files"][name]``, the learned attack's path (``config.attack.policy``) becomes
    ``{"$policy": name}``, and the ``policy`` option of a back-end that takes data
    (``config.controller.<backend>.policy``, ``options.policy``) ``{"$policy-data": name}``.
    Another back-end's ``policy`` becomes ``{"$file": name}`` with the file's bytes.  A path
    that does not exist here is left as it is (the worker reports it)."""
    files = {}

    def ship(value, tag=FILE_TAG, field: str = "policy"):
        if not isinstance(value, str) or not Path(value).is_file():
            return value
        name = f"{len(files)}-{Path(value).name}"
        if tag == FILE_TAG:
            files[name] = Path(value).read_bytes()
        else:
            data = checked_policy(value, field)
            files[name] = {f.name: getattr(data, f.name) for f in fields(PolicyData)}
        return {tag: name}

    def options(backend, opts):
        if "policy" not in opts:
            return opts
        tag = DATA_TAG if _takes_data(backend) else FILE_TAG
        return {**opts, "policy": ship(opts["policy"], tag, f"controller.{backend}.policy")}

    config = dict(job["config"])
    if "attack" in config:
        tag = POLICY_TAG if config["attack"].get("model") == "learned" else FILE_TAG
        config["attack"] = {k: ship(v, tag, "attack.policy") if k == "policy" else v for k, v in config["attack"].items()}
    if "controller" in config:
        config["controller"] = {b: options(b, o) for b, o in config["controller"].items()}
    return {**job, "config": config, "options": options(job.get("backend"), job.get("options", {})), "files": files}


def _materialise(job: dict, folder: str) -> dict:
    """``job`` with its shipped files written under ``folder`` and their tags replaced by paths;
    a checked policy's tag by its name, the PolicyData in ``job["policies"][name]``."""
    paths, policies = {}, {}
    for name, data in job.get("files", {}).items():
        if isinstance(data, dict):   # a checked policy's fields: no file, nothing read again
            paths[name], policies[name] = name, PolicyData(**data)
            continue
        paths[name] = os.path.join(folder, name)
        with open(paths[name], "wb") as fh:
            fh.write(data)

    def walk(obj):
        if isinstance(obj, dict):
            if set(obj) in ({FILE_TAG}, {POLICY_TAG}):
                return paths[next(iter(obj.values()))]
            if set(obj) == {DATA_TAG}:
                return job["files"][obj[DATA_TAG]]
            return {k: walk(v) for k, v in obj.items()}
        return obj

    return {**job, "config": walk(job["config"]), "options": walk(job.get("options", {})), "policies": policies}


def _attack(job: dict, cfg):
    """The job's attack built from the checked policy it carries (None: the configuration's own,
    built by :func:`studies.runner.build`)."""
    spec = cfg.problem.attack
    data = job.get("policies", {}).get(spec.policy) if spec.model == "learned" else None
    return None if data is None else make_attack(spec, data)


def _register(job: dict) -> None:
    """Register the job's back-end in this process if it is unknown here or differs."""
    entry = job.get("registry")
    if entry is None:
        return
    name = job["backend"]
    try:
        here = registry.entry(name)
    except ConfigError:  # a name registered at run time in the driver only
        here = None
    if here is None or list(here[0:2]) != entry[0:2]:
        registry.register(name, entry[0], entry[1], **entry[2])


# ---------------------------------------------------------------------------- running a job
def execute(job: dict) -> dict:
    """Run one job (a cell or a training run) from plain data; never raises."""
    started = time.perf_counter()
    try:
        run = {"train": run_train, "respond": run_response, "cell": run_cell, "rollout": run_rollout}[job["kind"]]
        _register(job)
        with tempfile.TemporaryDirectory(prefix="sweep-job-") as folder:
            out = run(_materialise(job, folder))
        out.setdefault("status", "ok")
    except Exception as exc:  # a failing cell is recorded, the sweep goes on
        out = {"status": "error", "message": f"{type(exc).__name__}: {exc}".replace("\n", " "),
               "traceback": traceback.format_exc()}
    out["key"] = job["key"]
    out["kind"] = job["kind"]
    out["wall_s"] = time.perf_counter() - started
    return out


def _seed_sequence(job: dict) -> np.random.SeedSequence:
    return np.random.SeedSequence(job["entropy"], spawn_key=tuple(job["spawn_key"]))


def metrics_row(metrics) -> dict:
    """A run's :meth:`Metrics.to_dict` under the names of runs.csv (IAE, ITAE, Jc, ...)."""
    return {METRIC_NAMES.get(k, k): v for k, v in metrics.to_dict().items()}


def run_cell(job: dict) -> dict:
    """One cell: the group's initial poses, activations and child-seed generator, then
    :func:`studies.runner.run`."""
    if job.get("train_error"):
        raise RuntimeError(f"training failed: {job['train_error']}")
    cfg = wb_config.from_dict(job["config"])
    q0, act, rng = group_draws(cfg.problem, _seed_sequence(job))
    # runner.run seeds with default_rng(seed), which returns a Generator unchanged: the run
    # goes on drawing from the group's generator after its common numbers
    result = runner.run(cfg, job["backend"], job["options"], attack=_attack(job, cfg), initial_state=q0,
                        activation=act, seed=rng)
    traj = result.trajectory
    out = {"robots": cfg.problem.robots, "task": cfg.problem.task.kind, "message": traj.reason,
           "metrics": metrics_row(result.metrics)}
    if job.get("trajectories"):
        out["trajectory_csv"] = traj.to_pandas().to_csv(index=False, float_format="%.9g")
    if job.get("curves"):
        out["curves"] = curves(traj, cfg.problem)
    return out


def curves(traj, problem) -> dict:
    """J_p(t), rbar_i(t) (a subset of robots plus mean and max over all) and, for small teams,
    the poses: what the figures need, without the full trajectory."""
    rbar = running_cost(traj, problem)                                              # [n, M]
    m = traj.robots
    sel = np.unique(np.linspace(0, m - 1, min(m, CURVE_MAX_ROBOTS)).astype(int))
    out = {"t": traj.t, "Jp": cost_to_go(traj), "rbar": rbar[:, sel].astype(np.float32), "rbar_robots": sel,
           "rbar_mean": rbar.mean(axis=1) if m else rbar[:, :0], "rbar_max": rbar.max(axis=1) if rbar.size else rbar[:, 0],
           "q_ref": traj.q_ref, "status": np.array(traj.status)}
    if m <= CURVE_MAX_POSES:
        out["q"] = traj.q
    return out


def run_train(job: dict) -> dict:
    """One training run of the trainer: its final and initial weights, and its metrics."""
    cfg = wb_config.from_dict(job["config"])
    result = runner.run(cfg, job["backend"], job["options"], seed=np.random.default_rng(_seed_sequence(job)))
    ctrl = result.controller
    if not isinstance(ctrl, Learner):  # checks.validate refuses such a trainer before any job runs
        raise TypeError(f"trainer {job['backend']!r} is not a workbench.controller.Learner")
    return {"policy": ctrl.policy_data(), "initial_policy": ctrl.initial_policy_data(),
            "metrics": {k: v for k, v in result.metrics.to_dict().items() if not isinstance(v, dict)}}


def run_response(job: dict) -> dict:
    """Train one best-response attacker against the job's defender."""
    if job.get("train_error"):
        raise RuntimeError(f"training of the defender's policy failed: {job['train_error']}")
    cfg = wb_config.from_dict(job["config"])
    defender, _ = runner.build(cfg, job["backend"], job["options"])
    result = train_best_response(cfg.problem, defender, episodes=job["episodes"], seed=job["seed"],
                                 settings=BestResponseSettings(**job["settings"]), validation=job["validation"],
                                 metrics=cfg.metrics)
    opts = {**cfg.controller_options.get(job["backend"], {}), **job["options"]}
    record = {"label": job["label"], "backend": job["backend"], "options": job.get("recorded_options", opts)}
    data = attacker_policy(result, defender=record, seed=job["seed"], command="sweep")
    return {"policy": data, "curve": result.to_pandas().to_dict("records"), "selection": result.selection,
            "prediction": result.prediction}


def run_rollout(job: dict) -> dict:
    """One closed-loop rollout of a black-box best-response search (:mod:`studies.best_response`):
    the job's defender against the attacker ``job["attacker"]`` (features and weights W_a
    [M, F_a, NU] as lists), replayed as a saved attacker is (:class:`~workbench.attacks.LearnedAttack`),
    on the generator ``SeedSequence(seed, spawn_key=stream)``."""
    cfg = wb_config.from_dict(job["config"])
    attacker = job["attacker"]
    attack = LearnedAttack(attacker_data(cfg.problem, attacker["features"], np.array(attacker["weights"], float)))
    defender, _ = runner.build(cfg, job["backend"], job["options"], attack=attack)
    rng = np.random.default_rng(np.random.SeedSequence(int(job["seed"]), spawn_key=tuple(job["stream"])))
    m = runner.run(cfg, job["backend"], job["options"], built=(defender, attack), seed=rng).metrics
    return {"IAE": float(m.iae), "run_status": m.status, "diverged_at": float(m.diverged_at),
            "duration": float(cfg.problem.timing.duration), "detection_rate": float(m.detection_rate)}
