"""Saved policies: one ``.npz`` format, written atomically and read without pickle.

Keys (all plain arrays or strings, loadable with ``allow_pickle=False``):

==================  ======================================================================
``format``          ``"dslc-policy/1"``
``controller``      back-end that trained it (``dslc`` or ``drhrl``)
``task``            task kind it was trained on
``beta``            training attack probabilities [M_train]
``neighbourhood``   n, the dimension of x_{N_i} the weights expect
``critic_features``, ``actor_features``, ``attacker_features``: feature kinds
``critic``          W_c [M_train, F_c]
``actor``           W_s [M_train, F_s, 2]
``attacker``        W_a [M_train, F_a, 2] (zeros for DRHRL)
``meta``            JSON text: seed, team size, versions, problem summary
``role``            optional: ``"learner"`` (default when absent: defence and attack of one
                    learner) or ``"attacker"`` (an attack policy alone, e.g. a best response
                    from ``workbench train-attacker``: ``critic`` is the attacker's own critic,
                    ``actor`` is all zero and is not a defence)
==================  ======================================================================

Files are byte-reproducible (:func:`workbench.io.atomic_savez`): the zip entries carry a fixed
timestamp (``np.savez`` stamps the current time), so the same weights and metadata give the
same bytes.

Deployment to another team size maps robot i to training robot ``min(i, M_train - 1)``: in
the paper's graphs robots 0 and 1 hear the reference and each other, every later robot hears
one predecessor, so the last trained robot is the one whose role the extra robots share.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from . import features
from .errors import ConfigError, ConfigTypeError
from .io import atomic_savez

FORMAT = "dslc-policy/1"
ROLES = ("learner", "attacker")


@dataclass(frozen=True, eq=False)
class PolicyData:
    """Weights and metadata of a saved policy (see the module docstring for the fields)."""

    controller: str
    task: str
    beta: np.ndarray
    neighbourhood: int
    critic_features: str
    actor_features: str
    attacker_features: str
    critic: np.ndarray
    actor: np.ndarray
    attacker: np.ndarray
    meta: dict = field(default_factory=dict)
    role: str = "learner"

    def __post_init__(self):
        if self.role not in ROLES:
            raise ConfigError("policy.role", f"must be one of {', '.join(ROLES)}; got {self.role!r}")

    @property
    def trained_robots(self) -> int:
        return self.actor.shape[0]

    def robot_map(self, robots: int) -> np.ndarray:
        """Training robot used by each of ``robots`` deployed robots [M]."""
        return np.minimum(np.arange(robots), self.trained_robots - 1)

    def check_compatible(self, neighbourhood: int, what: str = "policy") -> None:
        if neighbourhood != self.neighbourhood:
            raise ConfigError(what, f"was trained for x_N of dimension {self.neighbourhood}, this team has {neighbourhood}")

    def save(self, path) -> None:
        """Write the policy to ``path`` (atomic, no pickle, byte-reproducible).

        ``meta`` is written as strict JSON: non-finite floats (a diverged run's IAE) become null.
        """
        arrays = dict(format=np.array(FORMAT), controller=np.array(self.controller), task=np.array(self.task),
                      beta=np.asarray(self.beta, float), neighbourhood=np.array(self.neighbourhood),
                      critic_features=np.array(self.critic_features), actor_features=np.array(self.actor_features),
                      attacker_features=np.array(self.attacker_features), critic=np.asarray(self.critic, float),
                      actor=np.asarray(self.actor, float), attacker=np.asarray(self.attacker, float),
                      meta=np.array(json.dumps(_strict(self.meta), sort_keys=True, allow_nan=False)))
        if self.role != "learner":  # absent means learner: files of older writers stay valid
            arrays["role"] = np.array(self.role)
        atomic_savez(path, **arrays)


def _strict(value):
    """``value`` with every non-finite float replaced by None (strict JSON has no NaN or inf)."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _strict(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def load_policy(path, what: str = "policy") -> PolicyData:
    """Read a policy file; a missing, unreadable or malformed file raises :class:`ConfigError`."""
    if not isinstance(path, (str, os.PathLike)):
        raise ConfigTypeError(what, f"must be the path of a policy .npz file, got {type(path).__name__} {path!r}")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a bare .npy array is not a policy
            raise ConfigError(what, f"{path} is not a policy file (a single array, not an .npz archive)")
        with z:
            data = {k: z[k] for k in z.files}
    except ConfigError:
        raise
    except FileNotFoundError:
        raise ConfigError(what, f"file not found: {path}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ConfigError(what, f"cannot read {path} as a policy file ({type(exc).__name__})") from None
    required = ("format", "controller", "task", "beta", "neighbourhood", "critic_features", "actor_features",
                "attacker_features", "critic", "actor", "attacker", "meta")
    missing = [k for k in required if k not in data]
    if missing:
        raise ConfigError(what, f"{path} is not a policy file (missing {', '.join(missing)})")
    if str(data["format"]) != FORMAT:
        raise ConfigError(what, f"{path} has format {str(data['format'])!r}, expected {FORMAT!r}")
    try:
        return _parse(data, path, what)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:  # wrong dtypes or shapes of a field: malformed file
        raise ConfigError(what, f"{path} is not a valid policy file ({type(exc).__name__}: {exc})".replace("\n", " ")) from None


def _parse(data: dict, path, what: str) -> PolicyData:
    n = int(data["neighbourhood"])
    kinds = {k: str(data[k]) for k in ("critic_features", "actor_features", "attacker_features")}
    try:
        f_c, f_s, f_a = (features.count(kinds[k], n) for k in ("critic_features", "actor_features", "attacker_features"))
    except ValueError as exc:
        raise ConfigError(what, f"{path}: {exc}") from None
    actor, attacker, critic = (np.asarray(data[k], float) for k in ("actor", "attacker", "critic"))
    m = actor.shape[0] if actor.ndim == 3 else -1
    if actor.shape != (m, f_s, 2) or attacker.shape != (m, f_a, 2) or critic.shape != (m, f_c) or m < 1:
        raise ConfigError(what, f"{path}: weight shapes {actor.shape}, {attacker.shape}, {critic.shape} do not match its features")
    if not all(np.isfinite(w).all() for w in (actor, attacker, critic)):
        raise ConfigError(what, f"{path}: weights contain non-finite numbers")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError:
        raise ConfigError(what, f"{path}: meta is not valid JSON") from None
    role = str(data["role"]) if "role" in data else "learner"
    if role not in ROLES:
        raise ConfigError(what, f"{path}: role must be one of {', '.join(ROLES)}; got {role!r}")
    return PolicyData(str(data["controller"]), str(data["task"]), np.asarray(data["beta"], float), n,
                      kinds["critic_features"], kinds["actor_features"], kinds["attacker_features"],
                      critic, actor, attacker, meta, role)
