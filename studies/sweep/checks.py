"""Everything about a sweep that can be checked before its folder is made: every cell's
configuration, every controller's options, the trainer's interface, the best-response
settings and every policy file against the teams it will meet (raises ConfigError)."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from solvers.registry import check_options, make_controller
from workbench import config as wb_config
from workbench.adversary import BestResponseSettings
from workbench.controller import LEARNER_METHODS, is_learner
from workbench.errors import ConfigError
from workbench.policy import check_policy_use

from .cells import Cell, cell_config, response_config, train_config
from .jobs import checked_options, checked_policy
from .spec import PLACEHOLDERS, RESPONSE, SweepSpec, beta_label, bound_label


def check_policy(path, problem, field: str, role: str = "attacker"):
    """The policy file ``path``, read once per sweep (:func:`~.jobs.checked_policy`: headers
    before data) and checked against ``problem`` (:func:`workbench.policy.check_policy_use`); a
    ConfigError naming ``field`` otherwise.  The notes are the cells' business, not the sweep's."""
    data = checked_policy(path, field)
    check_policy_use(data, path, problem, role, field)
    return data


def _check_keys(backend: str, options: dict, field: str):
    """The class of ``backend`` with ``options``' keys checked (:func:`solvers.registry.check_options`);
    a back-end whose optional dependency is missing is a ConfigError naming ``field``."""
    try:
        return check_options(backend, options, field)
    except ModuleNotFoundError as exc:
        raise ConfigError(field, f"back-end {backend!r} is not available ({exc.name} is not installed)") from None


def _check_controllers(spec: SweepSpec) -> None:
    base_opts = spec.config.get("controller", {})
    if not isinstance(base_opts, dict):
        raise ConfigError("controller", "must hold one table of options per back-end, e.g. [controller.dslc]")
    for label in spec.controllers:
        backend = spec.backend(label)
        opts = {**base_opts.get(backend, {}), **spec.options.get(label, {})}
        _check_keys(backend, opts, "--controllers")
        if not any(v in PLACEHOLDERS for v in opts.values()):
            make_controller(backend, **checked_options(backend, opts))  # option values are checked by the constructor
    used = {spec.backend(label) for label in spec.controllers}
    for backend, opts in base_opts.items():  # the tables no label uses: a typo must not pass silently
        if backend in used:
            continue
        if not isinstance(opts, dict):
            raise ConfigError(f"controller.{backend}", "must be a table of options")
        _check_keys(backend, opts, f"controller.{backend}")
        if not any(v in PLACEHOLDERS for v in opts.values()):
            make_controller(backend, **checked_options(backend, opts))


def _check_trainer(spec: SweepSpec) -> None:
    base_opts = spec.config.get("controller", {})
    cls = _check_keys(spec.trainer, {**base_opts.get(spec.trainer, {}), **spec.train_options}, "--attack")
    if not is_learner(cls):
        raise ConfigError("--attack", f"trainer {spec.trainer!r} is not a learner (workbench.controller.Learner: "
                                      f"{', '.join(LEARNER_METHODS)}); it cannot provide a learned attacker")


def _deployed_policies(spec: SweepSpec, label: str) -> list:
    """Policy files a label's options name (not placeholders): checked against every team."""
    opts = {**spec.config.get("controller", {}).get(spec.backend(label), {}), **spec.options.get(label, {})}
    value = opts.get("policy")
    return [value] if isinstance(value, str) and value not in PLACEHOLDERS else []


def _check_problem(spec: SweepSpec, c: Cell, labels: list) -> None:
    """The configurations of ``c``'s (attack, M, beta, bound) and the policy files it meets."""
    problem = wb_config.from_dict(cell_config(spec, c, spec.attack_policy)).problem
    if c.attack == "learned" and spec.attack_policy is not None:
        check_policy(spec.attack_policy, problem, "--attack-policy")
    for label in labels:
        for path in _deployed_policies(spec, label):
            check_policy(path, problem, f"controller.{spec.backend(label)}.policy", role="learner")
    if c.train_key:
        wb_config.from_dict(train_config(spec, c.robots, c.beta, c.bound))
    if c.response_key:
        if not np.any(np.asarray(c.beta, float) > 0):
            raise ConfigError("--beta", f"the {RESPONSE} attack needs beta > 0 (for at least one robot): an attack "
                                        f"that is never active learns nothing; got beta {beta_label(c.beta)}")
        wb_config.from_dict(response_config(spec, c))


def validate(spec: SweepSpec, cells: list[Cell]) -> None:
    """Build every cell's configuration and check every controller's options and every policy
    file, before any output is written (raises ConfigError)."""
    _check_controllers(spec)
    if any(c.train_key for c in cells):
        _check_trainer(spec)
    seen: dict[tuple, list] = {}
    for c in cells:
        what = (c.attack, c.robots, beta_label(c.beta), None if c.bound is None else bound_label(c.bound))
        seen.setdefault(what, (c, []))[1].append(c.label)
    for c, labels in seen.values():
        _check_problem(spec, c, sorted(set(labels)))
    if any(c.response_key for c in cells):
        response_settings(spec)
    if spec.attack_policy is not None and not any(c.attack == "learned" for c in cells):
        checked_policy(spec.attack_policy, "--attack-policy")


def response_settings(spec: SweepSpec):
    """The :class:`~workbench.adversary.BestResponseSettings` of ``spec.response_options``
    (unknown keys are a ConfigError naming them)."""
    allowed = [f.name for f in fields(BestResponseSettings)]
    for key in spec.response_options:
        if key not in allowed:
            raise ConfigError(f"response_options.{key}", f"unknown option; allowed: {', '.join(allowed)}")
    return BestResponseSettings(**spec.response_options)
