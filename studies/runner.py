"""One closed-loop run from a resolved configuration: the unit that `run`, `sweep` and the
named studies share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solvers.registry import is_builtin, make_controller
from workbench import config as wb_config
from workbench.attacks import make_attack
from workbench.controller import ActError
from workbench.errors import ConfigError
from workbench.metrics import Metrics, evaluate
from workbench.simulator import Simulator
from workbench.trajectory import Trajectory


@dataclass
class RunResult:
    trajectory: Trajectory
    metrics: Metrics
    controller: object
    attack: object


def build(cfg: wb_config.RunConfig, controller: str, options: dict | None = None, attack=None):
    """Controller and attack objects for ``cfg`` (raises ConfigError on bad options)."""
    opts = {**cfg.controller_options.get(controller, {}), **(options or {})}
    ctrl = make_controller(controller, **opts)
    att = attack if attack is not None else make_attack(cfg.problem.attack)
    return ctrl, att


def run(cfg: wb_config.RunConfig, controller: str, options: dict | None = None, *, attack=None,
        initial_state=None, activation=None, seed: int | None = None, built=None) -> RunResult:
    """Simulate ``controller`` on ``cfg.problem`` with a Generator seeded by ``seed`` (default cfg.seed)."""
    ctrl, att = built if built is not None else build(cfg, controller, options, attack)
    rng = np.random.default_rng(cfg.seed if seed is None else seed)
    try:
        traj = Simulator(cfg.problem, ctrl, att).run(rng, initial_state=initial_state, activation=activation)
    except ActError as exc:
        if is_builtin(controller):  # our bug: keep the traceback
            raise
        # a plug-in's act failing is the plug-in's bug, named in one line (its traceback stays the cause)
        raise ConfigError(f"controller.{controller}", str(exc)) from exc
    return RunResult(traj, evaluate(traj, cfg.metrics), ctrl, att)
