"""Output ownership: where a command may write, and when an existing folder or file is its own.

Output paths go through :func:`check_out_writable` / :func:`prepare_out_dir` (folders) and
:func:`check_out_file` (files); see :data:`OUT_MARKERS` for when an existing folder is the
command's own.  ``--force`` (:func:`force_option`) is remembered in click's context.
"""

from __future__ import annotations

import os
import stat as _stat
from pathlib import Path

import click

from workbench import validation as V
from workbench.errors import ConfigError

#: Folders an output folder may never be: the file system root, its top-level folders and the
#: home folder (checked on the resolved path; ``--force`` does not override it).
SYSTEM_DIRS = ("/", "/bin", "/boot", "/dev", "/etc", "/home", "/lib", "/lib32", "/lib64", "/media", "/mnt", "/opt",
               "/proc", "/root", "/run", "/sbin", "/srv", "/sys", "/tmp", "/usr", "/var")
#: System trees nothing is ever written under.
SYSTEM_TREES = ("/bin", "/boot", "/dev", "/etc", "/lib", "/lib32", "/lib64", "/proc", "/sbin", "/sys", "/usr")
#: When an existing, non-empty output folder is the command's own: it holds this file and the
#: file's ``command`` is the command (written by an earlier run of the same command, which the
#: new run replaces).  Any other non-empty folder is refused unless ``--force`` is given.
#: ``sweep`` and ``study`` keep their own rules (``sweep.json`` fingerprint, ``--resume``).
OUT_MARKERS = {"run": ("manifest.json", "run"), "bench": ("bench.json", "workbench bench"),
               "reproduce": ("manifest.json", "reproduce")}
#: Key of click's ``ctx.meta`` under which ``--force`` is remembered.
FORCE_KEY = "workbench.force"


def _remember_force(ctx, param, value):
    if value:
        ctx.meta[FORCE_KEY] = True
    return value


def force_option(func):
    """``--force``: write into an existing non-empty folder (or over a file) that the command
    did not make.  Files of the same names are replaced; other files are kept."""
    return click.option("--force", is_flag=True, expose_value=False, callback=_remember_force,
                        help="Write into a non-empty output folder (or over an output file) this command did not "
                             "make; files of the same names are replaced, others kept.")(func)


# ---------------------------------------------------------------------------- output paths
def _context():
    """The running click context (None from the Python API)."""
    return click.get_current_context(silent=True)


def command_name(command):
    if command is not None:
        return command
    ctx = _context()
    return None if ctx is None else ctx.info_name


def _forced(force):
    """``force`` if given, else whether the running command got ``--force``."""
    if force is not None:
        return bool(force)
    ctx = _context()
    while ctx is not None:
        if ctx.meta.get(FORCE_KEY):
            return True
        ctx = ctx.parent
    return False


def _real(text: str) -> str:
    try:
        return os.path.realpath(text)
    except (OSError, RuntimeError, ValueError):
        return os.path.abspath(text)


def _system(real: str, *, folder: bool) -> bool:
    home = os.path.realpath(os.path.expanduser("~"))
    if folder and (real in SYSTEM_DIRS or real == home):
        return True
    return any(real == t or real.startswith(t + "/") for t in SYSTEM_TREES)


def _nearest_existing(field: str, text: str):
    """(path, stat) of ``text`` or of its nearest existing ancestor, each step checked."""
    path = os.path.abspath(text)
    while True:
        info = V.stat_path(field, path)
        if info is not None:
            return path, info
        parent = os.path.dirname(path)
        if parent == path:
            raise ConfigError(field, f"no existing folder above {text}")
        path = parent


def _is_ours(folder: Path, command: str) -> bool:
    marker = OUT_MARKERS.get(command)
    if marker is None:
        return False
    name, expected = marker
    try:
        from workbench.io import read_json

        doc = read_json(folder / name)
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and isinstance(doc.get("command"), str) and doc["command"].startswith(expected)


def folder_is_own(folder, command: str) -> bool:
    """Whether ``folder`` holds the marker of an earlier output of ``command``
    (:data:`OUT_MARKERS`): its files of the command's names are then that command's own."""
    return _is_ours(Path(folder), command)


def manifest_owner(folder: Path) -> str | None:
    """The command whose manifest.json ``folder`` holds (its first word: ``run``, ``sweep``,
    ``study``), ``"unknown"`` for an unreadable one, None when there is none."""
    path = folder / "manifest.json"
    if not os.path.lexists(path):
        return None
    try:
        from workbench.io import read_json

        doc = read_json(path)
    except (OSError, ValueError):
        return "unknown"
    cmd = doc.get("command") if isinstance(doc, dict) else None
    return cmd.split()[0] if isinstance(cmd, str) and cmd.split() else "unknown"


def check_out_dir(out, field: str = "--out", *, command: str | None = None, force: bool | None = None,
                  files=()) -> Path:
    """Raise a ConfigError naming ``field`` unless ``out`` can be used as the output folder,
    without creating anything.

    Refused: a path the file system cannot take (too long, NUL, symlink loop, a file where a
    folder should be, no permission); an existing file; the root, a top-level or home folder,
    or anything under a system tree (:data:`SYSTEM_DIRS`, :data:`SYSTEM_TREES`; even with
    ``--force``); a folder holding another command's ``manifest.json`` (a sweep resumed into a
    run's folder would overwrite it; also refused with ``--force``); a non-empty folder that is not the command's own
    (:data:`OUT_MARKERS`) unless ``--force``.  ``command`` and ``force`` default to the running click command and its
    ``--force`` flag; with neither (the Python API, sweep and study) the last rule is not applied.
    ``files`` are the names the command writes into the folder: each that exists must be a
    regular file (or a link to one), so that a folder named ``metrics.csv`` in the way is
    refused here, before the work, instead of failing the command half-way through writing.
    """
    text = V.path_text(field, out)
    where, info = _nearest_existing(field, text)
    target = os.path.abspath(text)
    real = _real(target)
    if _system(real, folder=True):
        raise ConfigError(field, f"{text} is a system folder ({real}); give a folder of its own, e.g. results/NAME")
    if where == target:
        if not _stat.S_ISDIR(info.st_mode):
            raise ConfigError(field, f"{text} exists and is not a directory")
        if not os.access(target, os.W_OK | os.X_OK):
            raise ConfigError(field, f"cannot write to {text}: permission denied")
        cmd = command_name(command)
        owner = manifest_owner(Path(target))
        if cmd is not None and owner is not None and owner != cmd:  # absolute: --force never takes another's output
            raise ConfigError(field, f"{text} holds the output of `workbench {owner}` (its manifest.json); "
                                     f"choose another folder")
        if cmd in OUT_MARKERS and not _forced(force):
            try:
                entries = [e for e in os.listdir(target)]
            except OSError as exc:
                raise ConfigError(field, f"cannot list {text}: {V._os_reason(exc)}") from None
            if entries and not _is_ours(Path(target), cmd):
                raise ConfigError(field, f"{text} is not empty and was not made by `workbench {cmd}` (no "
                                         f"{OUT_MARKERS[cmd][0]} of it); choose a new or empty folder, or pass --force")
        for name in files:
            where_file = os.path.join(target, name)
            if os.path.lexists(where_file) and not os.path.isfile(where_file):
                kind = "a directory" if os.path.isdir(where_file) else "not a regular file"
                raise ConfigError(field, f"{os.path.join(text, name)} is in the way ({kind}); the command writes "
                                         f"a file of that name: move it away (nothing was written)")
    else:
        if not _stat.S_ISDIR(info.st_mode):
            raise ConfigError(field, f"{where} is not a directory")
        if not os.access(where, os.W_OK | os.X_OK):
            raise ConfigError(field, f"cannot write to {where}: permission denied")
    return Path(text)


def check_out_writable(out, field: str = "--out", *, command: str | None = None, force: bool | None = None,
                       files=()) -> None:
    """Raise unless ``--out`` could be created or written, without creating anything
    (:func:`check_out_dir`)."""
    check_out_dir(out, field, command=command, force=force, files=files)


def prepare_out_dir(out, field: str = "--out", *, command: str | None = None, force: bool | None = None,
                    files=()) -> Path:
    """Check ``--out`` (:func:`check_out_dir`) and create it (after all validation), or raise a
    ConfigError naming it."""
    path = check_out_dir(out, field, command=command, force=force, files=files)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(field, f"cannot write to {path}: {V._os_reason(exc)}") from None
    return path


def _npz_is_policy(path: Path) -> bool:
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            return "format.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile, ValueError):
        return False


def policy_written_by(command: str):
    """Ownership test for :func:`check_out_file`: whether an existing ``.npz`` is a policy
    archive whose meta says ``command`` wrote it (``"command": "train"``).  A defender written
    by ``train`` is therefore never silently replaced by ``train-attacker`` and the other way
    round, and neither replaces a sweep's policies or an archive of unknown origin."""
    def judge(path: Path) -> bool:
        from workbench.policy import load_policy

        try:  # the one reader of policy files; anything it refuses is not the command's own
            meta = load_policy(path, "--out").meta
        except ConfigError:
            return False
        return isinstance(meta, dict) and meta.get("command") == command
    return judge


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _head(path: Path, most: int) -> bytes | None:
    """The first ``most`` bytes of ``path`` (None when it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(most)
    except OSError:
        return None


def _first_line(path: Path, most: int = 4096) -> bytes | None:
    head = _head(path, most)
    return None if head is None else head.split(b"\n", 1)[0].rstrip(b"\r")


def companion_written_by(main: Path, command: str, *, header: str | None = None):
    """Ownership test for :func:`check_out_file` of a file written next to a command's main
    output (train's ``<stem>.curve.csv`` and ``<stem>.curve.png``): it is the command's own when
    the main output beside it is (:func:`policy_written_by`) and the file is of the kind the
    command writes there: a CSV whose first line is ``header``, or a PNG.  Anything else (a
    foreign file that happens to have the name, a curve next to a policy of unknown origin)
    needs ``--force``."""
    main_is_ours = policy_written_by(command)

    def judge(path: Path) -> bool:
        if header is not None:
            kind_ok = _first_line(path) == header.encode()
        else:
            kind_ok = _head(path, len(PNG_SIGNATURE)) == PNG_SIGNATURE
        return kind_ok and main_is_ours(Path(main))
    return judge


def companion_path(main, suffix: str) -> Path:
    """``A.npz`` -> ``A<suffix>`` (``.curve.csv``, ``.curve.png``)."""
    return Path(main).with_suffix(suffix)


def check_companion_files(main, suffixes, command: str, *, inputs: dict | None = None,
                          headers: dict | None = None, field: str = "--out",
                          force: bool | None = None) -> list[Path]:
    """The files a command writes next to its main output ``main`` (``suffixes``:
    ``(".curve.csv", ".curve.png")``), each checked as the main output is
    (:func:`check_out_file`, before the work): never one of the command's ``inputs`` (``--force``
    or not), never a directory or device, and an existing one replaced only when it is the
    command's own (:func:`companion_written_by`; ``headers``: ``{suffix: CSV header}``) or with
    ``--force``."""
    out = []
    for suffix in suffixes:
        path = companion_path(main, suffix)
        judge = companion_written_by(Path(main), command, header=(headers or {}).get(suffix))
        out.append(check_out_file(path, suffix, field, ours=judge, force=force, inputs=inputs))
    return out


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError, TypeError):
        return False


def check_out_file(out, suffix: str = ".npz", field: str = "--out", *, ours=None, force: bool | None = None,
                   inputs: dict | None = None) -> Path:
    """The output file ``out`` of a command that writes one file (a policy, an LMI result),
    checked without creating anything: a name the file system takes, not a directory or
    device, its folder exists, is writable and is not a system folder, and its name ends in
    ``suffix``.  An existing file is replaced only when ``ours(path)`` says the command wrote it
    (default for ``.npz``: a policy archive) or ``--force`` is given; never when it is one of the
    command's ``inputs`` (``{field: path}``, e.g. ``{"--policy": ...}``), ``--force`` or not.
    Raises a ConfigError naming ``field``."""
    text = V.path_text(field, out)
    path = Path(text)
    for name, given in (inputs or {}).items():
        if given is not None and _same_file(text, given):
            raise ConfigError(field, f"{path} is also the {name} input of this command; choose another name")
    if path.suffix.lower() != suffix.lower() and not path.name.lower().endswith(suffix.lower()):
        raise ConfigError(field, f"must end in {suffix}, got {path.name!r}")
    info = V.stat_path(field, text)
    parent_text = os.path.dirname(os.path.abspath(text))
    parent_info = V.stat_path(field, parent_text)
    if info is not None and _stat.S_ISDIR(info.st_mode):
        raise ConfigError(field, f"{path} is a directory; give a file name ending in {suffix}")
    if parent_info is None:
        raise ConfigError(field, f"folder {parent_text} does not exist")
    if not _stat.S_ISDIR(parent_info.st_mode):
        raise ConfigError(field, f"{parent_text} is not a directory")
    if _system(_real(parent_text), folder=False) or _real(parent_text) == "/":
        raise ConfigError(field, f"{parent_text} is a system folder; write the file somewhere of its own")
    if not os.access(parent_text, os.W_OK | os.X_OK):
        raise ConfigError(field, f"cannot write to {parent_text}: permission denied")
    if info is not None:
        if not _stat.S_ISREG(info.st_mode):
            raise ConfigError(field, f"{path} exists and is not a regular file")
        if path.name == "manifest.json" and manifest_owner(path.parent) is not None:
            raise ConfigError(field, f"{path} is the manifest of another command's output; choose another name")
        judge = ours if ours is not None else (_npz_is_policy if suffix == ".npz" else (lambda p: False))
        if not _forced(force) and not judge(path):
            raise ConfigError(field, f"{path} exists and was not written by this command; choose another name or "
                                     f"pass --force")
    return path


# ---------------------------------------------------------------------------- lists and ranges
