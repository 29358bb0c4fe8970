"""Small validators shared by the settings dataclasses.

Each returns the normalised value or raises :class:`~workbench.errors.ConfigError` naming the
field.  Dataclasses call them from ``__post_init__`` so that an invalid object never exists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from typing import Any

import numpy as np

from .errors import ConfigError, ConfigTypeError


def real(field: str, value: Any, *, low: float | None = None, high: float | None = None,
         low_open: bool = False, high_open: bool = False) -> float:
    """A finite real number inside the given interval."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(field, f"must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(field, f"must be finite, got {v}")
    lo = "(" if low_open else "["
    hi = ")" if high_open else "]"
    rng = f"{lo}{'-inf' if low is None else low}, {'inf' if high is None else high}{hi}"
    if low is not None and (v < low or (low_open and v == low)):
        raise ConfigError(field, f"must be in {rng}, got {v}")
    if high is not None and (v > high or (high_open and v == high)):
        raise ConfigError(field, f"must be in {rng}, got {v}")
    return v


def integer(field: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """An integer inside [low, high]."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigTypeError(field, f"must be an integer, got {value!r}")
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        raise ConfigError(field, f"must be an integer in [{low}, {high if high is not None else 'inf'}], got {v}")
    return v


def did_you_mean(value: Any, allowed: Sequence[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest allowed name, or ``""`` when none is close."""
    import difflib

    if not isinstance(value, str):
        return ""
    close = difflib.get_close_matches(value, list(allowed), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def choice_error(field: str, value: Any, allowed: Sequence[str]) -> ConfigError:
    """The one-line error for a name outside ``allowed``, with a did-you-mean when one is close."""
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:75] + "...'"
    hint = did_you_mean(value, allowed) if isinstance(value, str) and len(value) <= 200 else ""
    return ConfigError(field, f"must be one of {', '.join(allowed)}; got {shown}{hint}")


def choice(field: str, value: Any, allowed: Sequence[str]) -> str:
    """One of a fixed set of names."""
    if not isinstance(value, str) or value not in allowed:
        raise choice_error(field, value, allowed)
    return value


def _non_numeric_leaf(value: Any, where: tuple = ()):
    """``(index, leaf)`` of the first boolean or text leaf of a nested list / array (None if
    there is none): numpy would read ``true`` as 1 and ``"1.5"`` as 1.5, which the scalar
    checks (:func:`real`) refuse."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "bUSO" or value.size == 0:
            return None
        value = value.tolist()  # (an empty boolean array is an empty array, refused by its shape)
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return where, value
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            found = _non_numeric_leaf(item, where + (i,))
            if found is not None:
                return found
    return None


def matrix(field: str, value: Any, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """A finite float array of the given shape (``None`` entries are free); booleans and text
    are refused at any depth, as :func:`real` refuses them as scalars."""
    found = _non_numeric_leaf(value)
    if found is not None:
        where, leaf = found
        at = "".join(f"[{int(i)}]" for i in where)
        kind = "a boolean" if isinstance(leaf, (bool, np.bool_)) else "text"
        shown = repr(leaf.item() if isinstance(leaf, np.generic) else leaf)
        shown = shown if len(shown) <= 40 else shown[:35] + "...'"
        raise ConfigTypeError(field, f"must be numbers; entry {at or '(the value)'} is {kind} ({shown})")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigTypeError(field, f"must be a numeric array, got {value!r}") from None
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "x".join("n" if s is None else str(s) for s in shape)
            raise ConfigError(field, f"must have shape {want}, got shape {'x'.join(map(str, arr.shape)) or 'scalar'}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "must contain only finite numbers")
    return arr


def spd(field: str, value: Any, n: int) -> np.ndarray:
    """A symmetric positive-definite n x n matrix; a scalar s means s * I."""
    if np.isscalar(value):
        value = real(field, value, low=0.0, low_open=True) * np.eye(n)
    arr = matrix(field, value, (n, n))
    if not np.allclose(arr, arr.T, atol=1e-12, rtol=0):
        raise ConfigError(field, "must be symmetric")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise ConfigError(field, f"must be positive definite (smallest eigenvalue {np.linalg.eigvalsh(arr).min():.3g})")
    return arr


def freeze(arr: np.ndarray) -> tuple:
    """Nested tuples of floats: hashable and TOML/JSON friendly, for frozen dataclass fields."""
    a = np.asarray(arr, dtype=float)
    if a.ndim == 0:
        return float(a)
    return tuple(freeze(row) if a.ndim > 1 else float(row) for row in a)


def reject_unknown(cls: type, data: dict, prefix: str) -> None:
    """Raise for keys of ``data`` that are not fields of dataclass ``cls``."""
    known = [f.name for f in fields(cls) if f.init]
    for key in data:
        if key not in known:
            raise ConfigError(f"{prefix}{key}", f"unknown key; allowed keys: {', '.join(known)}")


# ---------------------------------------------------------------------------- paths
#: Longest path accepted, in bytes (Linux PATH_MAX is 4096; a component is at most 255).
MAX_PATH_BYTES = 4096
MAX_NAME_BYTES = 255


def _os_reason(exc: BaseException) -> str:
    """What an OSError (or the RuntimeError of a symlink loop) means, in words."""
    import errno

    if isinstance(exc, RuntimeError):
        return "symlink loop"
    code = getattr(exc, "errno", None)
    return {errno.ENAMETOOLONG: "name too long", errno.ELOOP: "symlink loop", errno.ENOTDIR: "a part of it is not a directory",
            errno.EACCES: "permission denied", errno.EPERM: "permission denied", errno.ENOENT: "does not exist",
            errno.EROFS: "read-only file system", errno.ENOSPC: "no space left"}.get(code) or (
        getattr(exc, "strerror", None) or type(exc).__name__)


os_reason = _os_reason  # the public name (studies.outputs)


def path_text(field: str, value: Any) -> str:
    """``value`` as a path string, refusing what no file system accepts: not text, empty, a NUL
    byte, not encodable, longer than :data:`MAX_PATH_BYTES` or a component longer than
    :data:`MAX_NAME_BYTES`."""
    import os

    if not isinstance(value, (str, os.PathLike)):
        raise ConfigTypeError(field, f"must be a path, got {type(value).__name__} {value!r}")
    text = os.fspath(value)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if not text.strip():
        raise ConfigError(field, "must be a path, got an empty string")
    if "\x00" in text:
        raise ConfigError(field, "path contains a NUL byte")
    try:
        raw = os.fsencode(text)
    except UnicodeError:
        raise ConfigError(field, f"path {text!r} cannot be encoded for this file system") from None
    if len(raw) > MAX_PATH_BYTES:
        raise ConfigError(field, f"path is {len(raw)} bytes long; at most {MAX_PATH_BYTES} are allowed (name too long)")
    longest = max(len(part) for part in raw.split(b"/"))
    if longest > MAX_NAME_BYTES:
        raise ConfigError(field, f"a name in the path is {longest} bytes long; at most {MAX_NAME_BYTES} are allowed "
                                 f"(name too long)")
    return text


def stat_path(field: str, text: str):
    """``os.stat`` of ``text`` (following symlinks), or None when nothing is there; any other
    failure (symlink loop, a file where a folder should be, permission) is a ConfigError."""
    import errno
    import os

    try:
        return os.stat(text)
    except FileNotFoundError:
        if os.path.islink(text):
            raise ConfigError(field, f"{text} is a broken symbolic link") from None
        return None
    except OSError as exc:
        if exc.errno == errno.ENOTDIR:
            raise ConfigError(field, f"{text}: a part of the path is a file, not a directory") from None
        raise ConfigError(field, f"{text}: {_os_reason(exc)}") from None
    except ValueError as exc:  # embedded NUL and friends
        raise ConfigError(field, f"{text}: {exc}") from None


def input_file(field: str, path: Any, *, max_bytes: int | None = None) -> str:
    """An existing, readable regular file (not a folder, FIFO or device), at most ``max_bytes``
    long; returns the path text or raises a ConfigError naming ``field``."""
    import os
    import stat as st

    text = path_text(field, path)
    info = stat_path(field, text)
    if info is None:
        raise ConfigError(field, f"file not found: {text}")
    if st.S_ISDIR(info.st_mode):
        raise ConfigError(field, f"{text} is a directory, not a file")
    if not st.S_ISREG(info.st_mode):
        raise ConfigError(field, f"{text} is not a regular file (a device, FIFO or socket)")
    if max_bytes is not None and info.st_size > max_bytes:
        raise ConfigError(field, f"{text} is {info.st_size} bytes; at most {max_bytes} are allowed")
    if not os.access(text, os.R_OK):
        raise ConfigError(field, f"cannot read {text}: permission denied")
    return text
