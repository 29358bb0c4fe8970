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
``critic_kind``     optional: ``"value"`` (default when absent: W_c [M_train, F_c], the value
                    critic W_c' phi_c) or ``"costate"`` (W_c [M_train, F_c, n], the costate
                    critic lambda = W_c' phi_c + b_c; the members below are then present)
``feature_scale``   costate only: s of the tanh features tanh(x_N / s) (value files: 1)
``critic_bias``     costate only: b_c [M_train, n]
``actor_bias``      costate only: b_s [M_train, 2]
``attacker_bias``   costate only: b_a [M_train, 2]
==================  ======================================================================

A file without ``critic_kind`` (every file written before the costate critic) reads as a
value critic with zero biases and s = 1, and is still valid.

Files are byte-reproducible (:func:`workbench.io.atomic_savez`): the zip entries carry a fixed
timestamp (``np.savez`` stamps the current time), so the same weights and metadata give the
same bytes.

Reading (:func:`load_policy`, the one reader on every route: ``--policy``, ``--attack-policy``,
``[controller.*] policy``, ``[attack] policy``, sweeps) never unpickles and never trusts a
declared size: the archive is opened with :mod:`zipfile`, each member's ``.npy`` header is read
before its data, the texts and scalars are bounded first, and the weights' shapes must be the
ones the feature kinds and the neighbourhood dimension imply (at most :data:`MAX_POLICY_BYTES`
in all).  :func:`check_policy_file` then checks the file against its use.

Deployment to another team size maps robot i to training robot ``min(i, M_train - 1)``: in
the paper's graphs robots 0 and 1 hear the reference and each other, every later robot hears
one predecessor, so the last trained robot is the one whose role the extra robots share.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib  # noqa: F401  (zlib.error is caught by load_policy)
from dataclasses import dataclass, field

import numpy as np

from . import features
from .errors import ConfigError, ConfigTypeError
from .io import atomic_savez, loads, strict_json
from .robots import KINDS, check_policy_robot, get as robot_model
from . import validation as V
from .validation import MAX_ROBOTS, input_file

FORMAT = "dslc-policy/1"
ROLES = ("learner", "attacker")
#: Critic kinds of a policy file (``critic_kind``; absent means ``value``).
CRITIC_KINDS = ("value", "costate")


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
    critic_kind: str = "value"
    feature_scale: float = 1.0
    critic_bias: np.ndarray | None = None
    actor_bias: np.ndarray | None = None
    attacker_bias: np.ndarray | None = None

    def __post_init__(self):
        if self.role not in ROLES:
            raise ConfigError("policy.role", f"must be one of {', '.join(ROLES)}; got {self.role!r}")
        if self.critic_kind not in CRITIC_KINDS:
            raise ConfigError("policy.critic_kind", f"must be one of {', '.join(CRITIC_KINDS)}; got {self.critic_kind!r}")
        m, nu = self.actor.shape[0], self.actor.shape[-1]
        # Zero biases where none are given (value files): every reader sees the same members.
        for name, width in (("critic_bias", self.neighbourhood if self.critic_kind == "costate" else 0),
                            ("actor_bias", nu), ("attacker_bias", nu)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros((m, width)))

    def attacker_output(self, x_n: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The attacker's raw output W_a' phi_a(x_N) + b_a [M, NU] of the training robots ``idx``
        [M] at x_N [M, n] (no clip: the learned attack model replays it as saved)."""
        phi = features.evaluate(self.attacker_features, x_n, self.feature_scale)             # [M, F]
        return np.einsum("mf,mfk->mk", phi, self.attacker[idx]) + self.attacker_bias[idx]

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
        if self.critic_kind != "value":  # absent means value: files of older writers stay valid
            arrays.update(critic_kind=np.array(self.critic_kind), feature_scale=np.array(float(self.feature_scale)),
                          critic_bias=np.asarray(self.critic_bias, float), actor_bias=np.asarray(self.actor_bias, float),
                          attacker_bias=np.asarray(self.attacker_bias, float))
        atomic_savez(path, **arrays)


#: Hard cap on the bytes of one policy file and on the declared size of its arrays together.
MAX_POLICY_BYTES = 1 << 30
#: Largest number of members of a policy archive (a policy has 13).
MAX_MEMBERS = 64
#: Longest text member (format, controller, task, feature kinds, role), in characters.
MAX_NAME_CHARS = 256
#: Longest ``meta`` JSON text, in characters.
MAX_META_CHARS = 1 << 20
#: Largest team a policy can have been trained on (the problem's own bound).
MAX_TRAINED_ROBOTS = MAX_ROBOTS

REQUIRED = ("format", "controller", "task", "beta", "neighbourhood", "critic_features", "actor_features",
            "attacker_features", "critic", "actor", "attacker", "meta")
_TEXT = ("format", "controller", "task", "critic_features", "actor_features", "attacker_features", "role",
         "critic_kind")
#: The members of a costate policy beyond :data:`REQUIRED`.
COSTATE_MEMBERS = ("critic_kind", "feature_scale", "critic_bias", "actor_bias", "attacker_bias")
#: Uses of a policy file (:func:`check_policy_file`): deployed as a defence, or replayed as an attack.
USES = ("learner", "attacker")


def _strict(value):
    """Strict-JSON copy of ``value`` (:func:`workbench.io.strict_json`)."""
    return strict_json(value)


class _Bad(Exception):
    """A malformed policy archive (turned into one ConfigError line by :func:`load_policy`)."""


def _header(fh, name: str):
    """(shape, fortran_order, dtype) of the .npy member ``name``, from its header alone."""
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = fmt.read_array_header_1_0(fh, max_header_size=10_000)
    elif version == (2, 0):
        shape, fortran, dtype = fmt.read_array_header_2_0(fh, max_header_size=10_000)
    else:
        raise _Bad(f"member {name!r} has unsupported .npy version {version}")
    if dtype.hasobject:
        raise _Bad(f"member {name!r} holds Python objects (loading it would need pickle)")
    if dtype.kind not in "biufU":
        raise _Bad(f"member {name!r} has dtype {dtype.str}; expected numbers or text")
    if len(shape) > 3 or any(d < 0 for d in shape):
        raise _Bad(f"member {name!r} has shape {shape}")
    return shape, fortran, dtype


def _expect(name: str, shape: tuple, dtype, small: dict) -> None:
    """Bound ``name``'s declared shape before its data is read: text and scalars are scalars of
    bounded length; weights and beta have the shapes the scalar members imply."""
    if name in _TEXT or name == "meta":
        limit = MAX_META_CHARS if name == "meta" else MAX_NAME_CHARS
        if shape != () or dtype.kind != "U" or dtype.itemsize // 4 > limit:
            raise _Bad(f"member {name!r} must be a text of at most {limit} characters")
        return
    if name == "neighbourhood":
        if shape != () or dtype.kind not in "iu":
            raise _Bad("member 'neighbourhood' must be an integer")
        return
    if name == "feature_scale":
        if shape != () or dtype.kind not in "iuf":
            raise _Bad("member 'feature_scale' must be a number")
        return
    if dtype.kind not in "iuf":
        raise _Bad(f"member {name!r} must be numeric")
    n = small["neighbourhood"]
    try:
        f = {"critic": features.count(small["critic_features"], n), "actor": features.count(small["actor_features"], n),
             "attacker": features.count(small["attacker_features"], n)}
    except ValueError as exc:
        raise _Bad(str(exc)) from None
    costate = small.get("critic_kind", "value") == "costate"
    want = {"beta": 1, "critic": 3 if costate else 2, "actor": 3, "attacker": 3, "critic_bias": 2, "actor_bias": 2,
            "attacker_bias": 2}.get(name)
    if want is None:
        return  # an unknown member: bounded by the byte cap only (newer writers may add members)
    if len(shape) != want or not 1 <= shape[0] <= MAX_TRAINED_ROBOTS:
        raise _Bad(f"member {name!r} has shape {shape}; expected {want} axes and 1 to {MAX_TRAINED_ROBOTS} robots")
    m = shape[0]
    full = {"beta": (m,), "critic": (m, f["critic"], n) if costate else (m, f["critic"]),
            "actor": (m, f["actor"], 2), "attacker": (m, f["attacker"], 2), "critic_bias": (m, n),
            "actor_bias": (m, 2), "attacker_bias": (m, 2)}[name]
    if shape != full:
        raise _Bad(f"weight shapes do not match its features: {name} has shape {shape}, expected {full}")
    small.setdefault("robots", m)
    if m != small["robots"]:
        raise _Bad(f"member {name!r} is for {m} robots, other members for {small['robots']}")


def _read_archive(path) -> dict:
    """The members of the policy archive at ``path``, each header read and bounded before its
    data; raises :class:`_Bad`, ``OSError`` or a zip/zlib error for a malformed file."""

    with open(path, "rb") as raw:
        with zipfile.ZipFile(raw) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_MEMBERS:
                raise _Bad(f"{len(infos)} members; a policy has at most {MAX_MEMBERS}")
            names = [i.filename for i in infos]
            if len(set(names)) != len(names):
                raise _Bad("duplicate member names")
            by_name = {}
            for info in infos:
                if info.flag_bits & 0x1:
                    raise _Bad(f"member {info.filename!r} is encrypted")
                if not info.filename.endswith(".npy"):
                    raise _Bad(f"member {info.filename!r} is not an .npy array")
                by_name[info.filename[:-4]] = info
            if sum(i.file_size for i in infos) > MAX_POLICY_BYTES:
                raise _Bad(f"members declare more than {MAX_POLICY_BYTES} bytes")
            missing = [k for k in REQUIRED if k not in by_name]
            if "critic_kind" in by_name:
                missing += [k for k in COSTATE_MEMBERS if k not in by_name]
            if missing:
                raise _Bad(f"not a policy file (missing {', '.join(missing)})")
            # scalars and texts first: they bound the shapes of the arrays
            order = [k for k in _TEXT + ("neighbourhood", "meta") if k in by_name]
            order += [k for k in by_name if k not in order]
            small, data, total = {}, {}, 0
            for name in order:
                info = by_name[name]
                with zf.open(info) as fh:
                    shape, fortran, dtype = _header(fh, name)
                    _expect(name, shape, dtype, small)
                    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
                    nbytes = count * dtype.itemsize
                    total += nbytes
                    if nbytes > info.file_size or total > MAX_POLICY_BYTES:
                        raise _Bad(f"member {name!r} declares {nbytes} bytes, more than the archive holds")
                    buf = fh.read(nbytes)
                    if len(buf) != nbytes:
                        raise _Bad(f"member {name!r} is truncated")
                arr = np.frombuffer(buf, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")
                arr = arr.astype(dtype.newbyteorder("="), copy=True)
                data[name] = arr
                if name in _TEXT:
                    small[name] = str(arr)
                elif name == "neighbourhood":
                    n = int(arr)
                    dims = _state_dims()
                    if not (min(dims) <= n <= max(dims) * MAX_TRAINED_ROBOTS and any(n % d == 0 for d in dims)):
                        raise _Bad(f"neighbourhood must be NX (K + 1) for K >= 0 neighbour slots, NX one of "
                                   f"{sorted(set(dims))} (the robot models' state dimensions), got {n}")
                    small[name] = n
                if name == "format" and small["format"] != FORMAT:
                    raise _Bad(f"has format {small['format']!r}, expected {FORMAT!r}")
    return data


def _state_dims() -> tuple[int, ...]:
    """The state dimension NX of every registered robot model (bounds a file's neighbourhood
    before its robot kind, in the meta, is read)."""
    return tuple(robot_model(kind).NX for kind in KINDS)


def load_policy(path, what: str = "policy") -> PolicyData:
    """Read a policy file without pickle; a missing, unreadable or malformed file raises
    :class:`ConfigError` naming ``what`` and the file.

    The archive is read with :mod:`zipfile` and each member's ``.npy`` header
    (:func:`numpy.lib.format.read_magic` and ``read_array_header_*``) before its data: texts and
    scalars are bounded first, and the weights' declared shapes must be those that the feature
    kinds and the neighbourhood dimension imply, for 1 to ``MAX_TRAINED_ROBOTS`` robots, with at
    most :data:`MAX_POLICY_BYTES` in all.  Object arrays, corrupt deflate streams, bad CRCs,
    truncated members, non-finite weights and ill-formed meta are all one-line errors.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ConfigTypeError(what, f"must be the path of a policy .npz file, got {type(path).__name__} {path!r}")
    input_file(what, path, max_bytes=MAX_POLICY_BYTES)
    try:
        data = _read_archive(path)
    except _Bad as exc:
        raise ConfigError(what, f"{path}: {exc}") from None
    except FileNotFoundError:
        raise ConfigError(what, f"file not found: {path}") from None
    except zipfile.BadZipFile:
        raise ConfigError(what, f"{path} is not a policy file (not a valid .npz archive)") from None
    except Exception as exc:  # zlib.error, OSError, EOFError, NotImplementedError (zip method), ValueError (header)
        if isinstance(exc, (ConfigError, KeyboardInterrupt)):
            raise
        detail = str(exc).splitlines()[0][:120] if str(exc) else ""
        raise ConfigError(what, f"cannot read {path} as a policy file ({type(exc).__name__}"
                                f"{': ' + detail if detail else ''})") from None
    try:
        return _parse(data, path, what)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:  # wrong dtypes or shapes of a field: malformed file
        raise ConfigError(what, f"{path} is not a valid policy file ({type(exc).__name__}: {exc})".replace("\n", " ")) from None


def _parse(data: dict, path, what: str) -> PolicyData:
    n = int(data["neighbourhood"])
    kinds = {k: str(data[k]) for k in ("critic_features", "actor_features", "attacker_features")}
    actor, attacker, critic = (np.asarray(data[k], float) for k in ("actor", "attacker", "critic"))
    if not all(np.isfinite(w).all() for w in (actor, attacker, critic)):
        raise ConfigError(what, f"{path}: weights contain non-finite numbers")
    beta = np.asarray(data["beta"], float)
    try:   # the attack's rule (workbench.validation.probability), said of the file
        V.probability(what, beta)
    except ConfigError as exc:
        raise ConfigError(what, f"{path}: training beta: {exc.reason}") from None
    try:
        meta = loads(str(data["meta"]))
    except ValueError:
        try:  # older writers: NaN literals in meta (read, then kept strict)
            meta = _strict(json.loads(str(data["meta"])))
        except (ValueError, RecursionError):
            raise ConfigError(what, f"{path}: meta is not valid JSON") from None
    if not isinstance(meta, dict):
        raise ConfigError(what, f"{path}: meta must be a JSON object, got {type(meta).__name__}")
    role = str(data["role"]) if "role" in data else "learner"
    if role not in ROLES:
        raise ConfigError(what, f"{path}: role must be one of {', '.join(ROLES)}; got {role!r}")
    critic_kind = str(data["critic_kind"]) if "critic_kind" in data else "value"
    if critic_kind not in CRITIC_KINDS:
        raise ConfigError(what, f"{path}: critic_kind must be one of {', '.join(CRITIC_KINDS)}; got {critic_kind!r}")
    extra = {}
    if critic_kind == "costate":
        scale = float(data["feature_scale"])
        if not (math.isfinite(scale) and scale > 0):
            raise ConfigError(what, f"{path}: feature_scale must be a finite number > 0, got {scale}")
        extra = {k: np.asarray(data[k], float) for k in ("critic_bias", "actor_bias", "attacker_bias")}
        if not all(np.isfinite(b).all() for b in extra.values()):
            raise ConfigError(what, f"{path}: biases contain non-finite numbers")
        if any(b.shape[0] != actor.shape[0] for b in extra.values()):
            raise ConfigError(what, f"{path}: biases are for another number of robots than the weights")
        extra["feature_scale"] = scale
    return PolicyData(str(data["controller"]), str(data["task"]), beta, n,
                      kinds["critic_features"], kinds["actor_features"], kinds["attacker_features"],
                      critic, actor, attacker, meta, role, critic_kind, **extra)


def check_policy_file(path, problem, role: str = "learner", field: str = "policy", *,
                      controller: str | None = None) -> tuple[PolicyData, list[str]]:
    """Load the policy at ``path`` (:func:`load_policy`) and check it against its use on
    ``problem``, before anything runs or is written.

    Parameters
    ----------
    path : path
    problem : workbench.Problem
        The team it is used on.
    role : {"learner", "attacker"}
        ``learner``: deployed as a defence (``--policy``, ``[controller.*] policy``);
        ``attacker``: its attacker replayed (``--attack-policy``, ``attack.policy``).
    field : str
        The option named in errors.
    controller : str, optional
        The back-end deploying it (``learner`` use): a different trainer is a note.

    Returns
    -------
    (PolicyData, notes)
        ``notes`` are one-line remarks for stderr about legitimate but notable uses.

    Refused (ConfigError naming ``field``): a malformed file; a neighbourhood dimension other
    than the team's (the weights cannot be evaluated); an attacker-only file deployed as a
    defence; a file whose attacker weights are all zero (a DRHRL policy) replayed as an attack.
    Noted, not refused: a task, beta or trainer other than the file's.  Deploying a policy
    trained at another beta is the mismatched-beta study, transferring a formation policy to
    another task with the same neighbourhood is a transfer study, and a DSLC policy deployed by
    DRHRL (which drops the attacker) is an ablation: all are questions a researcher asks.
    """
    if role not in USES:
        raise ConfigError("role", f"must be one of {', '.join(USES)}; got {role!r}")
    data = load_policy(path, field)
    return data, check_policy_use(data, path, problem, role, field, controller=controller)


def check_policy_use(data: PolicyData, path, problem, role: str = "learner", field: str = "policy", *,
                     controller: str | None = None) -> list[str]:
    """The checks of :func:`check_policy_file` on a policy already read (``data``, from ``path``):
    a reader that meets one file on many teams (a sweep) reads it once and checks each use.
    Returns the notes; raises ConfigError naming ``field``."""
    if role not in USES:
        raise ConfigError("role", f"must be one of {', '.join(USES)}; got {role!r}")
    check_policy_robot(data, problem, field)  # first: the dimension alone can mislead across robot kinds
    data.check_compatible(problem.neighbourhood_dim, field)
    if role == "learner" and data.role == "attacker":
        raise ConfigError(field, f"{path} holds an attacker only (role 'attacker', e.g. from train-attacker), not a "
                                 f"defence to deploy; replay it with --attack learned --attack-policy")
    if role == "attacker" and not np.any(data.attacker):
        raise ConfigError(field, f"{path} holds no attacker (every attacker weight is zero, as {data.controller} "
                                 f"policies have); train one with dslc or train-attacker")
    notes = []
    if data.task != problem.task.kind:
        notes.append(f"{field}: {path} was trained on task {data.task!r}, used on {problem.task.kind!r}")
    trained = np.unique(np.round(data.beta, 9))
    used = np.unique(np.round(np.asarray(problem.beta, float), 9))
    if trained.shape != used.shape or not np.allclose(trained, used, rtol=0, atol=1e-9):
        fmt = lambda b: ",".join(f"{v:g}" for v in b)  # noqa: E731
        notes.append(f"{field}: {path} was trained at beta {fmt(trained)}, used at beta {fmt(used)}")
    if role == "learner" and controller is not None and data.controller != controller:
        notes.append(f"{field}: {path} was trained by {data.controller}, deployed by {controller}")
    return notes
