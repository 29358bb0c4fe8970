"""Reading a record of the authors' script (the format of ``shared/reference/authors-dlpc``).

Every member's ``.npy`` header is read and checked (name, dtype, shape) before any data, no
pickle ever; a bad record is one :class:`~workbench.errors.ConfigError` line naming the field.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass

import numpy as np

from workbench.errors import ConfigError
from workbench.problem import MAX_ROBOTS

from . import port

#: Largest record read (bytes): a 10 000-robot, 200-step record is about 0.3 GB.
MAX_RECORD_BYTES = 1 << 30
#: Most control steps a record may hold.
MAX_RECORD_STEPS = 100_000
#: Integer scalars and vectors of a record; everything else is float64.
INTEGER_ARRAYS = ("passes", "reinit", "steps_done", "k_stuck", "seed")
#: Per-robot arrays: name prefix -> shape given the steps n.
PER_ROBOT = {"X": lambda n: (4, n), "E": lambda n: (4, n), "U": lambda n: (2, n),
             "ANN_W0": lambda n: (2, 12), "ANN_B0": lambda n: (2, 1), "CNN_W0": lambda n: (12, 12),
             "CNN_B0": lambda n: (12, 1), "ANN_W": lambda n: (2, 12), "ANN_B": lambda n: (2, 1),
             "CNN_W": lambda n: (12, 12), "CNN_B": lambda n: (12, 1)}
#: The final weights: the weights where the recorder stopped a stuck run (not compared then,
#: and allowed to be non-finite: the script's failed passes can overflow).
FINAL_WEIGHTS = ("ANN_W", "ANN_B", "CNN_W", "CNN_B")


def team_shapes(M: int, n: int) -> dict:
    """Every array of a record of ``M`` robots and ``n`` steps, with its shape."""
    shapes = {"t": (n,), "State0": (M, 4), "DesiredF": (4, 2 * (M - 1)), "Xend": (M, 4), "Eend": (M, 4),
              "passes": (n,), "reinit": (n,), "step_time": (n,), "wnorm": (n, 2 * M), "steps_done": (),
              "k_stuck": (), "P_terminal": (M, 4, 4), "R_State0": (4,), "seed": ()}
    for i in range(1, M + 1):
        for prefix, shape in PER_ROBOT.items():
            shapes[f"{prefix}{i}"] = shape(n)
    return shapes


@dataclass
class Record:
    """A record's arrays, 0-based robots (see the records' README for the meaning).

    Attributes
    ----------
    q : [n, M, 4], e : [n, M, 4], u : [n, M, 2]   poses, errors, inputs [a, omega] per step
    q_end, e_end : [M, 4]                         after the last step
    weights0, weights : port.Weights              initial and final
    """

    path: str
    M: int
    n: int
    steps_done: int
    k_stuck: int
    seed: int
    t: np.ndarray
    q0: np.ndarray
    r0: np.ndarray
    desired_f: np.ndarray
    P: np.ndarray
    q: np.ndarray
    e: np.ndarray
    u: np.ndarray
    q_end: np.ndarray
    e_end: np.ndarray
    weights0: port.Weights
    weights: port.Weights
    passes: np.ndarray
    reinit: np.ndarray
    wnorm: np.ndarray
    step_time: np.ndarray

    def setting(self) -> port.Setting:
        """What the reproduction runs from: up to ``steps_done`` steps, at most as many passes
        per step as the record took or :data:`port.DEFAULT_MAX_PASSES`."""
        k = self.steps_done
        cap = np.maximum(self.passes[:k] + 1, port.DEFAULT_MAX_PASSES)
        return port.Setting(self.q0, self.r0, self.desired_f, self.P, self.weights0, self.seed, k, cap)


def _header(zf: zipfile.ZipFile, member: str, field: str):
    with zf.open(member) as fp:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unknown .npy version {version}")
    return shape, dtype


def _read(zf: zipfile.ZipFile, member: str):
    with zf.open(member) as fp:
        return np.lib.format.read_array(fp, allow_pickle=False)


def load_record(path: str, field: str = "RECORD") -> Record:
    """Read and check a record; raises a ConfigError naming ``field`` (or the array) otherwise.

    Refused: not a zip/npz archive, a missing or unknown array, a wrong dtype (object arrays
    are never unpickled) or shape, fewer than :data:`port.MIN_ROBOTS` robots, ``steps_done``
    outside [0, n], ``k_stuck`` < -1, a seed outside [0, 2^32), non-finite values (the final
    weights of a stuck record excepted: they are the recorder's stop, not compared).
    """
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile, ValueError) as exc:
        raise ConfigError(field, f"{path} is not a readable .npz record ({exc})") from None
    with zf:
        members = {}
        for name in zf.namelist():
            if not name.endswith(".npy"):
                raise ConfigError(field, f"{path}: member {name!r} is not an .npy array")
            members[name[:-4]] = name
        if len(members) > 11 * MAX_ROBOTS + 20:
            raise ConfigError(field, f"{path}: {len(members)} arrays is more than any record holds")
        for need in ("State0", "t"):
            if need not in members:
                raise ConfigError(field, f"{path}: missing array {need!r}")
        headers = {}
        try:
            for key, member in members.items():
                headers[key] = _header(zf, member, field)
        except (ValueError, OSError, zipfile.BadZipFile, KeyError, EOFError) as exc:
            raise ConfigError(field, f"{path}: unreadable array header ({exc})") from None
        s0, t = headers["State0"][0], headers["t"][0]
        if len(s0) != 2 or s0[1] != 4:
            raise ConfigError("State0", f"shape {s0}; must be (robots, 4)")
        if len(t) != 1:
            raise ConfigError("t", f"shape {t}; must be (steps,)")
        M, n = int(s0[0]), int(t[0])
        if M < port.MIN_ROBOTS:
            raise ConfigError("State0", f"{M} robots; the script's ring index sets need at least {port.MIN_ROBOTS}")
        if M > MAX_ROBOTS:
            raise ConfigError("State0", f"{M} robots; at most {MAX_ROBOTS}")
        if n > MAX_RECORD_STEPS:
            raise ConfigError("t", f"{n} steps; at most {MAX_RECORD_STEPS}")
        shapes = team_shapes(M, n)
        missing = [k for k in shapes if k not in members]
        if missing:
            raise ConfigError(field, f"{path}: missing array {missing[0]!r}"
                                     + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
        unknown = sorted(set(members) - set(shapes))
        if unknown:
            raise ConfigError(field, f"{path}: unknown array {unknown[0]!r} for a {M}-robot record")
        for key, shape in shapes.items():
            got, dtype = headers[key]
            kind = "iu" if key in INTEGER_ARRAYS else "f"
            if dtype.kind not in kind or dtype.hasobject or dtype.itemsize > 8:
                raise ConfigError(key, f"dtype {dtype}; must be {'an integer' if kind == 'iu' else 'float64'}")
            if tuple(got) != shape:
                raise ConfigError(key, f"shape {tuple(got)}; must be {shape} for {M} robots and {n} steps")
        try:
            a = {key: _read(zf, members[key]) for key in shapes}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise ConfigError(field, f"{path}: unreadable array data ({exc})") from None
    steps_done, k_stuck, seed = int(a["steps_done"]), int(a["k_stuck"]), int(a["seed"])
    if not 0 <= steps_done <= n:
        raise ConfigError("steps_done", f"{steps_done}; must be in [0, {n}] (the record's steps)")
    if k_stuck < -1:
        raise ConfigError("k_stuck", f"{k_stuck}; must be -1 or a step")
    if not 0 <= seed < 2 ** 32:
        raise ConfigError("seed", f"{seed}; numpy's legacy seed must be in [0, 2**32)")
    final = {f"{p}{i}" for p in FINAL_WEIGHTS for i in range(1, M + 1)}
    for key, val in a.items():
        if key in INTEGER_ARRAYS or (k_stuck >= 0 and key in final):
            continue
        if not np.all(np.isfinite(val)):
            raise ConfigError(key, "non-finite values; a record holds finite numbers")
    for key in ("passes", "reinit"):
        if np.any(a[key][:steps_done] < (1 if key == "passes" else 0)):
            raise ConfigError(key, "must be >= 1 (passes) / >= 0 (reinit) at every step done")

    def robots(prefix, cols=None):
        return np.stack([a[f"{prefix}{i}"] if cols is None else a[f"{prefix}{i}"][:, :cols].T
                         for i in range(1, M + 1)], axis=1 if cols is not None else 0)

    def weights(suffix):
        return port.Weights(robots(f"ANN_W{suffix}"), robots(f"ANN_B{suffix}")[:, :, 0],
                            robots(f"CNN_W{suffix}"), robots(f"CNN_B{suffix}")[:, :, 0])

    return Record(path=str(path), M=M, n=n, steps_done=steps_done, k_stuck=k_stuck, seed=seed, t=a["t"],
                  q0=a["State0"], r0=a["R_State0"], desired_f=a["DesiredF"], P=a["P_terminal"],
                  q=robots("X", n), e=robots("E", n), u=robots("U", n), q_end=a["Xend"], e_end=a["Eend"],
                  weights0=weights("0"), weights=weights(""), passes=a["passes"].astype(np.int64),
                  reinit=a["reinit"].astype(np.int64), wnorm=a["wnorm"], step_time=a["step_time"])
