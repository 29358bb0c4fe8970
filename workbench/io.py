"""Atomic file output: write to a temporary file in the same folder, then rename.

A reader (or a resumed sweep) never sees a half-written file: it sees the old file or the new.

``.npz`` archives are byte-reproducible: ``np.savez`` stamps every zip entry with the current
time, so :func:`npz_bytes` rewrites the entries with the zip epoch as their timestamp; the same
arrays give the same bytes (policy files, curve files).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux /proc)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: the classic swap (not thread-safe, but only a fallback)
    os.umask(mask)
    return mask


def _atomic(path, write) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600; a file written in place would follow the umask, so this one does too.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


#: Timestamp of every zip entry of an .npz archive (the zip epoch), so that equal arrays give equal bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    _atomic(path, lambda fh: fh.write(data))


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")


def npz_bytes(arrays: dict) -> bytes:
    """The uncompressed ``np.savez`` archive of ``arrays``, every entry stamped with :data:`ZIP_TIME`."""
    raw, out = io.BytesIO(), io.BytesIO()
    np.savez(raw, **arrays)
    with zipfile.ZipFile(raw) as src, zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            dst.writestr(zipfile.ZipInfo(info.filename, date_time=ZIP_TIME), src.read(info))
    return out.getvalue()


def atomic_savez(path, **arrays) -> None:
    """Write ``arrays`` as an .npz archive atomically and byte-reproducibly (:func:`npz_bytes`)."""
    atomic_write_bytes(path, npz_bytes(arrays))


def atomic_savefig(path, fig) -> None:
    fmt = Path(path).suffix.lstrip(".") or "png"
    _atomic(path, lambda fh: fig.savefig(fh, format=fmt, dpi=110, bbox_inches="tight"))


def json_default(obj):
    """``json.dumps`` fallback for numpy arrays and scalars and paths."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
