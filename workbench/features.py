"""Basis functions of the critic, actor and attacker (shared by the learners and by the
learned-attack model, which replays a saved attacker without importing a back-end).

All evaluations are batched: ``x_n`` is [M, n], one padded neighbourhood state per robot.

* ``quadratic`` (critic): the monomials x_a x_b, a <= b, of x_{N_i}: n (n + 1) / 2 features.
  A quadratic critic represents the game/LQR value x' P x of the linearised problem exactly,
  so a Riccati solution is a known answer for the learned critic.
* ``tanh`` (actor, attacker; the costate critic): tanh(x_{N_i} / s), n features (s = 1 for the
  value learner, ``feature_scale`` for the costate learner).  Bounded features keep
  W' phi bounded for bounded weights; the policy output is then clipped to its input box,
  as the paper's convergence proof assumes bounded policies (docs/model.md).
* ``linear``: x_{N_i} itself (the paper's printed weights are 8 x 2 for 8-dimensional x_{N_i}).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

KINDS = ("quadratic", "tanh", "linear")


def count(kind: str, n: int) -> int:
    """Number of features of ``kind`` for an n-dimensional x_{N_i}."""
    if kind == "quadratic":
        return n * (n + 1) // 2
    if kind in ("tanh", "linear"):
        return n
    raise ValueError(f"features: kind must be one of {', '.join(KINDS)}; got {kind!r}")


@lru_cache(maxsize=None)
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n)


def evaluate(kind: str, x_n: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """phi(x_{N_i}) for every robot: [M, n] -> [M, F].

    ``scale`` s > 0 is the input scale of the ``tanh`` features, tanh(x / s) (the costate
    learner's ``feature_scale``; 1 for the value learner); the other kinds ignore it.
    """
    if kind == "quadratic":
        a, b = _triu(x_n.shape[1])
        return x_n[:, a] * x_n[:, b]
    if kind == "tanh":
        return np.tanh(x_n) if scale == 1.0 else np.tanh(x_n / scale)
    if kind == "linear":
        return x_n.copy()
    raise ValueError(f"features: kind must be one of {', '.join(KINDS)}; got {kind!r}")


def quadratic_matrix(weights: np.ndarray, n: int) -> np.ndarray:
    """Symmetric S [M, n, n] with W' phi(x) = x' S x for quadratic features, W [M, F]."""
    a, b = _triu(n)
    s = np.zeros(weights.shape[:-1] + (n, n))
    s[..., a, b] = weights
    return 0.5 * (s + np.swapaxes(s, -1, -2))


def value_gradient(kind: str, weights: np.ndarray, x_n: np.ndarray) -> np.ndarray:
    """Gradient of W' phi(x) with respect to x for every robot: W [M, F], x [M, n] -> [M, n]."""
    if kind == "quadratic":
        s = quadratic_matrix(weights, x_n.shape[1])
        return 2.0 * np.einsum("mab,mb->ma", s, x_n)
    if kind == "tanh":
        return weights * (1.0 - np.tanh(x_n) ** 2)
    if kind == "linear":
        return weights.copy()
    raise ValueError(f"features: kind must be one of {', '.join(KINDS)}; got {kind!r}")
