"""Controllers that misbehave on purpose, for tests/test_robustness.py.

Importable as ``robust_helpers`` when ``tests/`` is on ``sys.path`` (pytest's rootdir insertion,
or ``PYTHONPATH=tests`` for a subprocess); registered with
``solvers.registry.register("nan-at-3", "robust_helpers", "NaNController")``.
"""

from __future__ import annotations

import numpy as np

from workbench.controller import Controller


class NaNController(Controller):
    """Zero defence, then a NaN input at its ``at``-th control call (a non-finite update)."""

    name = "nan-at-3"

    def __init__(self, *, at: int = 3):
        super().__init__()
        self.at = int(at)

    def reset(self, problem, rng):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        u = np.zeros((obs.x.shape[0], 2))
        if self.calls >= self.at:
            u[0, 0] = np.nan
        return u

    def summary(self):
        return {"nan_calls": float(self.calls)}
