"""Where a command may write, checked before the work: system folders, ``--force``, and whose
output an existing folder or file is.

The files a command writes are committed as a set by :class:`workbench.io.OutputSet`, whose
manifest lists them and whose journal marks an unfinished set as its command's own
(CONTRIBUTING.md, "Outputs").  This module only answers, without writing anything, whether a
command may start: :func:`check_out_dir` for a folder, :func:`check_out_file` for a file.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import click

from workbench import validation as V
from workbench.errors import ConfigError
from workbench.io import OutputSet, is_debris
from workbench.policy import load_policy

#: Folders an output folder may never be: the file system root, its top-level folders and the
#: home folder (checked on the resolved path; ``--force`` does not override it).
SYSTEM_DIRS = ("/", "/bin", "/boot", "/dev", "/etc", "/home", "/lib", "/lib32", "/lib64", "/media", "/mnt", "/opt",
               "/proc", "/root", "/run", "/sbin", "/srv", "/sys", "/tmp", "/usr", "/var")
#: System trees nothing is ever written under.
SYSTEM_TREES = ("/bin", "/boot", "/dev", "/etc", "/lib", "/lib32", "/lib64", "/proc", "/sbin", "/sys", "/usr")
#: The folder commands and their manifest: a non-empty folder is theirs when its manifest (or
#: the journal of an unfinished set) names them; any other needs ``--force``.
MANIFESTS = {"run": "manifest.json", "reproduce": "manifest.json", "bench": "bench.json"}
#: Key of click's ``ctx.meta`` under which ``--force`` is remembered.
FORCE_KEY = "workbench.force"


def _remember_force(ctx, param, value):
    if value:
        ctx.meta[FORCE_KEY] = True   # click shares ctx.meta with every context of the invocation
    return value


def force_option(func):
    """``--force``: write into a non-empty folder (or over a file) that the command did not make."""
    return click.option("--force", is_flag=True, expose_value=False, callback=_remember_force,
                        help="Write into a non-empty output folder (or over an output file) this command did not "
                             "make; files of the same names are replaced, others kept.")(func)


def command_name(command):
    """``command``, else the running click command's name (None from the Python API)."""
    ctx = click.get_current_context(silent=True)
    return command if command is not None or ctx is None else ctx.info_name


def forced(force=None) -> bool:
    """``force`` if given, else whether the running command got ``--force``."""
    ctx = click.get_current_context(silent=True)
    return bool(force) if force is not None else bool(ctx is not None and ctx.meta.get(FORCE_KEY))


def _system(path: str, *, folder: bool) -> bool:
    real = os.path.realpath(path)
    home = os.path.realpath(os.path.expanduser("~"))
    return (folder and real in (*SYSTEM_DIRS, home)) or any(real == t or real.startswith(t + "/") for t in SYSTEM_TREES)


def _writable_folder(field: str, path: str) -> None:
    info = V.stat_path(field, path)
    if info is None:
        raise ConfigError(field, f"folder {path} does not exist")
    if not stat.S_ISDIR(info.st_mode):
        raise ConfigError(field, f"{path} is not a directory")
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(field, f"cannot write to {path}: permission denied")


def check_out_dir(out, field: str = "--out", *, command: str | None = None, force: bool | None = None,
                  files=()) -> Path:
    """Raise a ConfigError naming ``field`` unless ``out`` may be the command's output folder;
    creates nothing.

    Refused: a path the file system cannot take; an existing file; a system folder
    (:data:`SYSTEM_DIRS`, :data:`SYSTEM_TREES`, even with ``--force``); a folder holding
    another command's output, finished or not (never taken, even with ``--force``); a
    non-empty folder that a folder command (:data:`MANIFESTS`) did not make, unless
    ``--force``; any of ``files`` (the names the command writes) standing there as something
    other than a regular file.  ``command`` and ``force`` default to the running click command
    and its ``--force``."""
    text = V.path_text(field, out)
    target = os.path.abspath(text)
    if _system(target, folder=True):
        raise ConfigError(field, f"{text} is a system folder ({os.path.realpath(target)}); give a folder of its own, "
                                 f"e.g. results/NAME")
    where = target
    while V.stat_path(field, where) is None and os.path.dirname(where) != where:
        where = os.path.dirname(where)
    _writable_folder(field, where)
    if where != target:
        return Path(text)
    cmd = command_name(command)
    owner = None
    for manifest in dict.fromkeys((MANIFESTS.get(cmd, "manifest.json"), "manifest.json")):   # bench: a run's too
        owner = owner or OutputSet(target, cmd or "", manifest).check_foreign(field, text)
    entries = [e for e in os.listdir(target) if not is_debris(e)]   # a killed write's temporary file is not output
    if cmd in MANIFESTS and owner is None and not forced(force) and entries:
        raise ConfigError(field, f"{text} is not empty and was not made by `workbench {cmd}` (no "
                                 f"{MANIFESTS[cmd]} of it); choose a new or empty folder, or pass --force")
    for name in files:
        path = os.path.join(target, name)
        if os.path.lexists(path) and not os.path.isfile(path):
            raise ConfigError(field, f"{os.path.join(text, name)} is in the way ("
                                     f"{'a directory' if os.path.isdir(path) else 'not a regular file'}); the command "
                                     f"writes a file of that name: move it away (nothing was written)")
    return Path(text)


check_out_writable = check_out_dir


def prepare_out_dir(out, field: str = "--out", *, command: str | None = None, force: bool | None = None,
                    files=()) -> Path:
    """Check ``out`` (:func:`check_out_dir`) and create it, or raise a ConfigError naming it."""
    path = check_out_dir(out, field, command=command, force=force, files=files)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(field, f"cannot write to {path}: {V.os_reason(exc)}") from None
    return path


def policy_written_by(command: str, main=None):
    """Ownership test for :func:`check_out_file`: whether a file is the command's own -- the
    policy ``main`` (default: the file itself) is an archive whose meta names ``command``, or
    the journal of an unfinished set of ``command`` stands beside it.  A policy of ``train`` is
    never silently replaced by ``train-attacker`` nor the other way round; a curve beside no
    policy of the command (or beside a foreign one) needs ``--force``."""
    def judge(path: Path) -> bool:
        m = Path(main if main is not None else path)
        if OutputSet(m.parent, command, m.name).pending() == command:
            return True
        try:   # the one reader of policy files; anything it refuses is not the command's own
            meta = load_policy(m, "--out").meta
        except ConfigError:
            return False
        return isinstance(meta, dict) and meta.get("command") == command
    return judge


def json_written_by(command: str):
    """Ownership test for :func:`check_out_file` of a JSON file that is its own set's manifest
    (lmi's result): the file, or the journal of its unfinished set, names ``command``."""
    return lambda path: OutputSet(Path(path).parent, command, Path(path).name).owner() == command


def first_line_is(line: str):
    """Ownership test for :func:`check_out_file` of a text file the command marks by its first
    line (a CSV header, a generated file's mark)."""
    def judge(path) -> bool:
        try:
            with open(path, encoding="utf-8") as fh:
                return fh.readline().rstrip("\n") == line
        except (OSError, UnicodeDecodeError):
            return False
    return judge


def companion_path(main, suffix: str) -> Path:
    """``A.npz`` -> ``A<suffix>`` (``.curve.csv``, ``.curve.png``)."""
    return Path(main).with_suffix(suffix)


def check_companion_files(main, suffixes, command: str, *, inputs: dict | None = None, field: str = "--out",
                          force: bool | None = None) -> list[Path]:
    """The files a command writes next to its main output ``main``, each checked as the main
    output is (:func:`check_out_file`), their owner being the main output's."""
    return [check_out_file(companion_path(main, s), s, field, ours=policy_written_by(command, main), force=force,
                           inputs=inputs) for s in suffixes]


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError, TypeError):
        return False


def check_out_file(out, suffix: str = ".npz", field: str = "--out", *, ours=None, force: bool | None = None,
                   inputs: dict | None = None) -> Path:
    """The output file ``out`` checked without creating anything: a name ending in ``suffix``,
    never one of the command's ``inputs`` (``{flag: path}``, ``--force`` or not), not a
    directory or device, in a writable folder that is not a system folder, not a folder's
    manifest; an existing file is replaced only when ``ours(path)`` (default: never) or with
    ``--force``.  Raises a ConfigError naming ``field``."""
    text = V.path_text(field, out)
    path = Path(text)
    for name, given in (inputs or {}).items():
        if given is not None and _same_file(text, given):
            raise ConfigError(field, f"{path} is also the {name} input of this command; choose another name")
    if not path.name.lower().endswith(suffix.lower()):
        raise ConfigError(field, f"must end in {suffix}, got {path.name!r}")
    info = V.stat_path(field, text)
    if info is not None and stat.S_ISDIR(info.st_mode):
        raise ConfigError(field, f"{path} is a directory; give a file name ending in {suffix}")
    parent = os.path.dirname(os.path.abspath(text))
    _writable_folder(field, parent)
    if _system(parent, folder=False) or os.path.realpath(parent) == "/":
        raise ConfigError(field, f"{parent} is a system folder; write the file somewhere of its own")
    if info is None:
        return path
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(field, f"{path} exists and is not a regular file")
    if path.name == "manifest.json" and OutputSet(path.parent, "").owner() is not None:
        raise ConfigError(field, f"{path} is the manifest of another command's output; choose another name")
    if not forced(force) and not (ours is not None and ours(path)):
        raise ConfigError(field, f"{path} exists and was not written by this command; choose another name or "
                                 f"pass --force")
    return path
