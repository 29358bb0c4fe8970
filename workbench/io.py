"""Atomic file output: write to a temporary file in the same folder, then rename.

A reader (or a resumed sweep) never sees a half-written file: it sees the old file or the new.

JSON is strict (RFC 8259): :func:`strict_json` is the one sanitiser (numpy arrays, scalars and
booleans to Python, paths to text, NaN and +-inf to ``null``), :func:`dumps` and
:func:`atomic_write_json` write through it with ``allow_nan=False``, and :func:`read_json` /
:func:`loads` reject the ``NaN`` and ``Infinity`` literals that Python's ``json`` would accept.
Because ``null`` cannot say *which* non-finite number it was, a reader names the fields where
``null`` stands for one: ``read_json(path, nonfinite={"IAE": math.inf, "ITAE": math.inf})``
maps a ``null`` under those keys (at any depth) back to the given value (see
:func:`restore_nonfinite`); ``read_json(path, nonfinite=NONFINITE)`` does it for every such
field the workbench writes (:data:`NONFINITE`), e.g. to rebuild a run's configuration from its
manifest.  The sweep's cell and policy records (studies/sweep/store.py) keep a second,
lossless strict form on purpose, a non-finite float as ``{"$float": "inf" | "-inf" | "nan"}``:
there a diverged run's ``inf`` and an error cell's ``nan`` must stay apart through a resume,
which ``null`` cannot do; :func:`restore_nonfinite` reads those tags too.

``.npz`` archives are byte-reproducible: ``np.savez`` stamps every zip entry with the current
time, so :func:`npz_bytes` rewrites the entries with the zip epoch as their timestamp; the same
arrays give the same bytes (policy files, curve files).

The files one command writes together are committed as a set (:class:`OutputSet`): a kill at
any moment leaves the complete old set, the complete new set, or an unfinished set whose
journal names the command that will replace it (CONTRIBUTING.md, "Outputs").
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import shutil
import signal
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np

from .errors import ConfigError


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


class OutputError(OSError):
    """A file could not be written (full disk, file-size limit, folder gone ...): ``filename``
    is the file meant, never the temporary one, and ``str()`` is one line naming it and the
    cause.  Nothing is left half-written: the temporary file is removed."""

    def __str__(self) -> str:
        return f"cannot write {self.filename}: {self.strerror}"


#: The causes of a failed write in words (errno -> text); others keep the system's message.
WRITE_CAUSES = {errno.ENOSPC: "no space left on device", errno.EFBIG: "file size limit reached (ulimit -f)",
                errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system",
                errno.EACCES: "permission denied", errno.ENOENT: "its folder no longer exists",
                errno.EIO: "input/output error"}


def output_error(path, exc: OSError) -> OutputError:
    """:class:`OutputError` for a failed write of ``path`` (cause in words, :data:`WRITE_CAUSES`)."""
    cause = WRITE_CAUSES.get(exc.errno) or exc.strerror or str(exc)
    return OutputError(exc.errno or 0, cause, str(path))


#: Signals held back while a temporary file exists (see :func:`signals_deferred`).
DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def signals_deferred():
    """Hold back SIGINT and SIGTERM for the duration of the block (in the main thread).

    A Ctrl-C or ``kill`` that lands between creating a temporary file and its rename (or its
    removal) would leave the file behind.  Inside the block a handler only records the signal;
    when the block ends the former handlers are restored and the first recorded signal is
    passed to its handler (Python's ``KeyboardInterrupt``, the CLI's SIGTERM unwinding, or the
    default action), with the file committed or removed.  A per-thread signal mask would not
    do: the kernel hands a process-directed signal to any thread that has it unblocked.  Python
    runs signal handlers in the main thread only, so elsewhere the block changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list = []
    former: dict = {}
    try:
        for sig in DEFERRED_SIGNALS:
            former[sig] = signal.signal(sig, lambda signum, frame: pending.append(signum))
    except (ValueError, OSError):   # signals not settable here: nothing is deferred
        for sig, handler in former.items():
            signal.signal(sig, handler)
        former.clear()
    try:
        yield
    finally:
        for sig, handler in former.items():
            signal.signal(sig, handler)
        if pending:
            sig = pending[0]
            handler = former.get(sig)
            if callable(handler):
                handler(sig, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), sig)


def atomic_write(path, write) -> None:
    """Call ``write(fh)`` on a temporary file beside ``path``, fsync it, then rename it to ``path``
    (:class:`OutputError` on a failure of the file system; the temporary file removed).  SIGINT
    and SIGTERM wait until the file is renamed or removed (:func:`signals_deferred`)."""
    with signals_deferred():
        _atomic_write(Path(path), write)


def _atomic_write(path: Path, write) -> None:
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OutputError:
        raise
    except OSError as exc:
        raise output_error(path, exc) from exc
    try:
        # mkstemp creates 0600; a file written in place would follow the umask, so this one does too.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            Path(tmp).unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise output_error(path, exc) from exc
        raise


#: Timestamp of every zip entry of an .npz archive (the zip epoch), so that equal arrays give equal bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj) -> None:
    """Write ``obj`` as strict JSON (:func:`dumps`), atomically."""
    atomic_write_text(path, dumps(obj) + "\n")


# ---------------------------------------------------------------------------- strict JSON
#: Tag of a non-finite float in sweep files written before strict JSON meant null (still read).
LEGACY_FLOAT_TAG = "$float"


def strict_json(obj):
    """A copy of ``obj`` that strict JSON accepts.

    Mappings -> dicts with string keys, tuples/lists/sets/arrays -> lists, numpy scalars ->
    ``int``/``float``/``bool``, ``os.PathLike`` -> ``str``, and every non-finite float (NaN,
    +inf, -inf) -> ``None``.  ``json.dumps(strict_json(x), allow_nan=False)`` cannot fail on a
    number; anything else it cannot serialise raises ``TypeError`` naming the type.

    Examples
    --------
    >>> strict_json({"a": np.float64("inf"), "b": np.array([1, 2]), "c": np.bool_(True)})
    {'a': None, 'b': [1, 2], 'c': True}
    """
    if isinstance(obj, dict):
        return {str(k) if not isinstance(k, str) else k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [strict_json(v) for v in (sorted(obj) if isinstance(obj, (set, frozenset)) else obj)]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.generic):  # np.str_ and friends
        return obj.item()
    return obj


def dumps(obj, *, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (through :func:`strict_json`; keys sorted)."""
    return json.dumps(strict_json(obj), indent=indent, sort_keys=True, allow_nan=False, default=json_default)


def _no_constants(name):
    raise ValueError(f"{name} is not JSON (strict JSON has no NaN or Infinity literals)")


#: Fields of the workbench's JSON files whose ``null`` stands for a non-finite number, and that
#: number: a diverged run's IAE, ITAE and J_c are +inf (:mod:`workbench.metrics`; both the
#: runs.csv and the metrics.csv spellings), and a ``null`` inside ``reference.segments`` is the
#: last segment's infinite duration.  Completion and compute times are NaN when undefined, which
#: a reader may keep as ``None`` or map with ``{"completion_time": math.nan}``.
NONFINITE = {"IAE": math.inf, "ITAE": math.inf, "Jc": math.inf, "iae": math.inf, "itae": math.inf, "jc": math.inf,
             "segments": math.inf}


def _fill(value, fill):
    if value is None:
        return fill
    if isinstance(value, list):
        return [_fill(v, fill) for v in value]
    return value


def restore_nonfinite(obj, nonfinite: dict):
    """``obj`` with ``null`` under the keys of ``nonfinite`` replaced by their values, at any
    depth, including inside lists held by such a key (``{"IAE": math.inf}``: a null IAE was an
    infinite one; ``{"segments": math.inf}``: ``[[null, 0, 0]]`` -> ``[[inf, 0, 0]]``); legacy
    ``{"$float": "inf"}`` tags become floats wherever they are.  :data:`NONFINITE` lists the
    workbench's own such fields."""
    if isinstance(obj, dict):
        if len(obj) == 1 and LEGACY_FLOAT_TAG in obj and obj[LEGACY_FLOAT_TAG] in ("inf", "-inf", "nan"):
            return float(obj[LEGACY_FLOAT_TAG])
        out = {}
        for k, v in obj.items():
            v = restore_nonfinite(v, nonfinite)
            out[k] = _fill(v, nonfinite[k]) if k in nonfinite else v
        return out
    if isinstance(obj, list):
        return [restore_nonfinite(v, nonfinite) for v in obj]
    return obj


def loads(text, *, nonfinite: dict | None = None):
    """Parse strict JSON: ``NaN``, ``Infinity`` and ``-Infinity`` are errors (``ValueError``).

    ``nonfinite`` maps keys whose ``null`` means a non-finite number to that number
    (:func:`restore_nonfinite`).  Nesting too deep for the parser is a ``ValueError`` too.
    """
    try:
        obj = json.loads(text, parse_constant=_no_constants)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    return restore_nonfinite(obj, nonfinite or {})


def read_json(path, *, nonfinite: dict | None = None):
    """Read the strict JSON file ``path`` (:func:`loads`); raises ``OSError`` or ``ValueError``
    (``json.JSONDecodeError`` is one) for a missing, unreadable or non-strict file."""
    return loads(Path(path).read_text(encoding="utf-8"), nonfinite=nonfinite)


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
    atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=110, bbox_inches="tight"))


def json_default(obj):
    """``json.dumps`` fallback for numpy arrays, scalars and booleans and paths (non-finite
    numbers become null: prefer :func:`strict_json` on the whole object)."""
    if isinstance(obj, (np.ndarray, np.generic, os.PathLike)):
        return strict_json(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


# ---------------------------------------------------------------------------- output sets
class OutputSet:
    """The files one command writes together into ``folder``, committed as a set.

    ``manifest`` is the file written last; its presence, with no journal beside it, means the
    set is complete (``manifest.json`` of a folder; for a command writing files next to a main
    file, the main file, e.g. a policy ``.npz`` beside its ``.curve.csv``).  The protocol:

    1. :meth:`begin` writes the journal ``.<manifest>.set.json`` (phase ``aside``: the command
       and the names of the set in place -- ``old``, and any file of a new name), moves those
       files aside into ``.<manifest>.old/``, the manifest first, and sets the journal's phase
       to ``write``;
    2. the command writes its files in place, each atomically;
    3. :meth:`commit` stages the manifest as ``.new.<manifest>``, marks the journal committed
       (the commit point), renames the manifest into place, then drops the aside folder and
       the journal.

    A kill before 1 leaves the old set; after 3, the new one; in between, the journal names
    the command.  The next :meth:`begin` of that command finishes what the journal says: a
    committed set is cleaned up, an interrupted ``aside`` phase completed, and the files of an
    unfinished ``write`` phase (its own) deleted, while what was put aside stays aside until a
    set is committed.  Any other command is refused by the folder rules (:meth:`owner`).
    """

    def __init__(self, folder, command: str, manifest: str = "manifest.json"):
        self.folder, self.command, self.manifest = Path(folder), command, manifest
        self.journal = self.folder / f".{manifest}.set.json"
        self.aside = self.folder / f".{manifest}.old"
        self.staged = self.folder / f".new.{manifest}"

    def _read(self, path: Path) -> dict | None:
        """The JSON object at ``path``: None when absent, ``{}`` when unreadable or not an object."""
        if not os.path.lexists(path):
            return None
        try:
            doc = read_json(path)
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def _record(self) -> dict | None:
        doc = self._read(self.journal)
        return None if doc is None else doc if isinstance(doc.get("command"), str) else {"command": "unknown"}

    def pending(self) -> str | None:
        """The command of an unfinished set in the folder (its journal), else None."""
        doc = self._record()
        return None if doc is None or doc.get("commit") else doc["command"]

    def owner(self) -> str | None:
        """The command whose set the folder holds, finished or not (first word of the journal's or
        the manifest's ``command``; ``"unknown"`` when unreadable), None when there is none."""
        doc = self._record() or self._read(self.folder / self.manifest)
        if doc is None:
            return None
        words = doc["command"].split() if isinstance(doc.get("command"), str) else []
        words = words[1:] if words[:1] == ["workbench"] else words   # bench.json: "workbench bench ..."
        return words[0] if words else "unknown"

    def check_foreign(self, field: str, shown=None) -> str | None:
        """:meth:`owner`, refused (a ConfigError naming ``field``) when it is another command: a
        folder holding another command's output, finished or not, is never taken, even with
        ``--force``.  A set without a command (``""``: the Python API) refuses none."""
        owner = self.owner()
        if self.command and owner not in (None, self.command):
            raise ConfigError(field, f"{shown or self.folder} holds the output of `workbench {owner}` (its "
                                     f"{self.manifest}); choose another folder")
        return owner

    def files(self) -> list[str]:
        """The names the folder's manifest lists as its set (none when it lists none)."""
        names = (self._read(self.folder / self.manifest) or {}).get("files")
        return [n for n in names if _inside(n)] if isinstance(names, list) else []

    def begin(self, new, old=()) -> list[str]:
        """Open the set of the ``new`` names, ``old`` those of the set in place (see the class);
        returns the names put aside."""
        doc = self._record()
        if doc is not None and doc.get("commit"):
            self._finish()
            doc = None
        new = [str(n) for n in new]
        names = [n for n in dict.fromkeys([self.manifest, *map(str, old), *new]) if _inside(n)]
        _remove_debris(self.folder, [*names, self.journal.name, self.staged.name])
        here = [n for n in names if (self.folder / n).is_file() or (self.folder / n).is_symlink()]
        ours, moved = doc is not None and doc["command"] == self.command, []
        if ours and doc.get("phase") == "aside":   # finish what a kill cut short
            moved = self._put_aside([n for n in doc.get("old", []) if _inside(n)])
        elif ours:
            for name in here:   # the unfinished set's files (the last complete one is aside): replaced
                _unlink(self.folder / name)
        else:
            atomic_write_json(self.journal, {"command": self.command, "phase": "aside", "old": here})
            moved = self._put_aside(here)
        atomic_write_json(self.journal, {"command": self.command, "phase": "write", "new": sorted(set(new))})
        return moved

    def _put_aside(self, names) -> list[str]:
        moved = []
        for name in names:
            src, dst = self.folder / name, self.aside / name
            if not (src.is_file() or src.is_symlink()):
                continue
            try:
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
            except OSError as exc:
                raise output_error(src, exc) from exc
            moved.append(name)
        return moved

    def commit(self, write) -> None:
        """Close the set: ``write(path)`` writes the manifest at the staging path given, then the
        commit point, the rename and the clean-up (see the class)."""
        write(self.staged)
        atomic_write_json(self.journal, {"command": self.command, "commit": True})
        self._finish()

    def _finish(self) -> None:
        try:
            if os.path.lexists(self.staged):
                os.replace(self.staged, self.folder / self.manifest)
            shutil.rmtree(self.aside, ignore_errors=True)
            self.journal.unlink(missing_ok=True)
        except OSError as exc:
            raise output_error(self.folder / self.manifest, exc) from exc


def _unlink(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        raise output_error(path, exc) from exc


def is_debris(name: str) -> bool:
    """Whether ``name`` is the temporary file of a write that a kill interrupted (:func:`atomic_write`)."""
    return name.startswith(".") and name.endswith(".tmp")


def _remove_debris(folder: Path, names) -> None:
    """Remove the temporary files that killed writes of ``names`` left (each folder listed once)."""
    by_parent: dict[Path, set] = {}
    for name in names:
        by_parent.setdefault((folder / name).parent, set()).add(Path(name).name)
    for parent, stems in by_parent.items():
        try:
            entries = os.listdir(parent)
        except OSError:
            continue
        for entry in entries:
            if is_debris(entry) and entry[1:].rsplit(".", 2)[0] in stems:
                (parent / entry).unlink(missing_ok=True)


def _inside(name) -> bool:
    """Whether ``name`` is a relative path inside the folder (a manifest is data, not a command)."""
    return isinstance(name, str) and bool(name) and not os.path.isabs(name) and ".." not in Path(name).parts \
        and "\0" not in name


def record_files(folder, paths, manifest: str = "manifest.json") -> None:
    """Add ``paths`` (files written into ``folder`` after its set was committed, e.g. the
    figures ``workbench plot`` draws into a run or sweep folder) to the manifest's ``files``,
    so that ``--force`` and the folder rules act on them too.  No manifest: nothing is done."""
    outputs = OutputSet(folder, "", manifest)
    doc, root = outputs._read(outputs.folder / manifest), outputs.folder.resolve()
    if not doc:
        return
    names = {str(Path(p).resolve().relative_to(root)) for p in paths if Path(p).resolve().is_relative_to(root)}
    atomic_write_json(outputs.folder / manifest, {**doc, "files": sorted(set(outputs.files()) | names)})
