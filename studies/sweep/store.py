"""The sweep folder: what it holds, when it may be written, and how its cells are read back.

Layout: ``sweep.json`` (the spec and its fingerprint, written first), ``cells/<key>.json`` (one
per finished cell, atomic, written last of a cell's files), ``policies/`` (trained attackers
and policies), ``trajectories/``, ``curves/``, and ``runs.csv``, ``table_performance.csv``,
``compute_time.csv``, ``manifest.json`` rebuilt from the cells at the end.

Rules
-----
* A sweep writes into a new or empty folder, or -- with ``resume`` -- into a folder whose
  ``sweep.json`` names the same sweep (same fingerprint).  Any other folder (one that ``run``
  made, a sweep.json that is not a sweep record, another sweep's) is refused with one line
  naming ``--out`` before anything is touched.  With ``force`` (``workbench sweep --force``)
  the sweep starts over instead: the files of the sweep named by the folder's ``sweep.json``
  (:func:`written_by`: its :func:`layout` and what its manifest lists) are put aside, after
  every check and said on stderr and in the manifest, and dropped once the new sweep is
  complete (:class:`workbench.io.OutputSet`); every other file is kept, inside ``cells/``,
  ``policies/`` ... too, and a folder without a sweep record loses nothing.  Trained policies
  already in the folder are not reused under ``force``.
* The same sweep run again, without ``resume`` or ``force``, into a folder that holds it
  finished (:func:`finished_rows`) runs nothing and writes nothing: its rows are returned as
  they stand.  Holding it unfinished, the folder is refused without ``resume``.
* A cell file is used only if it reads as a record of *that* cell: a JSON object with the
  cell's key, controller, beta, seed and attack, a known ``status``, numeric metrics and text
  messages.  Anything else (torn JSON, ``[1, 2, 3]``, a missing status, a non-numeric metric,
  a directory in its place) is torn: the cell is run again.  runs.csv is written only from
  validated records, and a fresh record is validated before its file is written.
"""

from __future__ import annotations

import json
import math
from numbers import Real
from pathlib import Path

import numpy as np

from workbench.errors import ConfigError
from workbench.io import OutputSet, is_debris, atomic_savez, atomic_write_json, atomic_write_text
from workbench.policy import load_policy

from .. import tables
from .cells import Cell, attack_bound_of, initial_path, plan
from .spec import SweepSpec, beta_label, bound_label

#: Columns of runs.csv, in order.
RUN_COLUMNS = ("controller", "robots", "beta", "seed", "attack", "attack_bound", "task", "IAE", "ITAE", "Jc",
               "completion_time", "compute_ms_median", "compute_ms_p90", "status", "diverged_at", "message")
#: Columns of runs.csv taken from the controller's per-run ``summary()`` when it reports them
#: (empty otherwise): the learners' initialisation and weight drift, DRMPC's solve quality.
SUMMARY_COLUMNS = ("init", "drift_actor", "drift_critic", "drift_attacker", "unconverged_fraction",
                   "ascent_gap_median", "ascent_gap_max", "critic")
#: The text columns among SUMMARY_COLUMNS (empty for controllers without them: lqr, drmpc).
TEXT_SUMMARY = ("init", "critic")
RUN_COLUMNS = RUN_COLUMNS + SUMMARY_COLUMNS
#: Detection metrics of runs.csv (``workbench.detectors.METRIC_NAMES``; empty without a detector).
DETECTION_COLUMNS = ("detection_rate", "false_alarm_rate", "time_to_detect", "undetected_robots")
RUN_COLUMNS = RUN_COLUMNS + DETECTION_COLUMNS
#: Measured wall-time columns: the only ones of runs.csv that differ between repeated sweeps.
TIMING_COLUMNS = ("compute_ms_median", "compute_ms_p90")
#: Numeric columns of a cell record (NaN allowed: an error cell has none of them).
NUMERIC = ("IAE", "ITAE", "Jc", "completion_time", "compute_ms_median", "compute_ms_p90", "diverged_at")
STATUSES = ("ok", "diverged", "error")
#: Tag of a non-finite float in the sweep's JSON files (strict JSON has no inf or NaN).
FLOAT_TAG = "$float"


# ---------------------------------------------------------------------------- strict JSON
def strict_json(obj):
    """``obj`` with every non-finite float replaced by ``{"$float": "inf" | "-inf" | "nan"}``, so
    that the cell and policy records are strict JSON and a diverged run's ``inf`` survives a
    reload (:func:`read_json`)."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return {FLOAT_TAG: "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")}
    return obj


def _from_strict(obj: dict):
    if len(obj) == 1 and FLOAT_TAG in obj and obj[FLOAT_TAG] in ("nan", "inf", "-inf"):
        return float(obj[FLOAT_TAG])
    return obj


def _no_literal(name: str):
    """NaN / Infinity literals are not JSON: a record holding one was not written by the store."""
    raise ValueError(f"non-JSON literal {name}")


def read_json(path: Path):
    """The JSON value of ``path`` (tagged floats restored), or None if it cannot be read."""
    try:
        return json.loads(Path(path).read_text(), object_hook=_from_strict, parse_constant=_no_literal)
    except (OSError, ValueError, RecursionError):
        return None


# ---------------------------------------------------------------------------- the folder
def _refuse(text: str) -> ConfigError:
    return ConfigError("--out", f"{text}; choose a new or empty folder (nothing was changed)")


#: The top-level files a sweep writes into its folder (and the companions of its table).
TOP_FILES = ("sweep.json", "manifest.json", "runs.csv", "compute_time.csv", "table_performance.csv",
             "table_performance.md", "table_performance.tex")
#: The sub-folders a sweep writes into (only its own files in them are ever removed).
SUB_FOLDERS = ("cells", "policies", "trajectories", "curves", "figures")
#: Every name a sweep writes at its folder's top level: none may be a symbolic link, nor a file
#: where a folder belongs (or the reverse), when a sweep writes into the folder again.
STORE_ENTRIES = TOP_FILES + SUB_FOLDERS


def _record(out: Path):
    """The content of ``out/sweep.json`` (None: absent, a link, not a file or not JSON)."""
    meta = out / "sweep.json"
    return read_json(meta) if meta.is_file() and not meta.is_symlink() else None


def earlier_spec(out: Path) -> SweepSpec | None:
    """The spec of the sweep whose ``sweep.json`` is in ``out`` (None: no sweep record there).

    A record that names a sweep but does not rebuild to the same fingerprint is refused (one
    line naming ``--out``): what that sweep wrote cannot be told from other files."""
    record = _record(out)
    if not isinstance(record, dict) or not isinstance(record.get("fingerprint"), str) \
            or not isinstance(record.get("spec"), dict):
        return None
    try:
        spec = SweepSpec(**record["spec"])
        same = spec.fingerprint() == record["fingerprint"]
    except (ConfigError, TypeError, ValueError, KeyError, AttributeError):
        same = False
    if not same:
        raise _refuse(f"{out / 'sweep.json'} records a sweep this version cannot rebuild, so --force cannot tell "
                      f"which files it wrote; move them away yourself")
    return spec


def layout(spec: SweepSpec) -> list[str]:
    """The names the sweep ``spec`` itself writes: its top-level files and its cells', policies'
    files (what other commands add to the folder, ``workbench plot``'s figures, its manifest
    lists: :func:`workbench.io.record_files`)."""
    names = list(TOP_FILES)
    for c in plan(spec):
        names += [f"cells/{c.key}.json", f"trajectories/{c.key}.csv", f"curves/{c.key}.npz"]
        if c.train_key:
            names += [f"policies/{c.train_key}{ext}" for ext in (".npz", ".json", ".initial.npz")]
        if c.response_key:
            # with a black-box method also its actor-critic start (studies.sweep.driver.actor_critic_files)
            names += [f"policies/{c.response_key}{ext}" for ext in (".npz", ".json", ".curve.csv", ".actor-critic.json",
                                                                 ".actor-critic.curve.csv", ".actor-critic.npz")]
    return names


def written_by(spec: SweepSpec, out: Path) -> list[str]:
    """The files of the sweep ``spec`` in ``out``, by name: its :func:`layout` and what its
    manifest lists, those that exist as regular files.  Other files, inside its sub-folders
    too, are not listed."""
    names = dict.fromkeys([*layout(spec), *OutputSet(out, "sweep").files()])
    return [n for n in names if (out / n).is_file() and not (out / n).is_symlink()]


def prepare(spec: SweepSpec, out: Path, resume: bool, force: bool = False) -> list[str]:
    """Check that the sweep may write into ``out`` (see the module rules); touches nothing.

    A non-empty folder must be a sweep's, with no entry of :data:`STORE_ENTRIES` a symbolic link
    (never written through, never followed) or a file where a folder belongs, or the reverse.
    With ``force`` (``--force``: start over) it is taken unless it holds another command's
    output: the names of the files of the sweep recorded in its ``sweep.json``
    (:func:`written_by`) are returned, to be put aside until the new sweep is complete
    (:class:`workbench.io.OutputSet`); every other file is kept, inside the sweep's
    sub-folders too.  Without ``force`` it must hold this sweep (the same fingerprint), and
    unfinished only with ``resume``; the list is then empty.  ``force`` and ``resume`` exclude
    each other."""
    if force and resume:
        raise ConfigError("--force", "starts the sweep over, discarding what --out holds, and --resume finishes it; "
                                     "give one of them")
    if not out.exists() or (out.is_dir() and all(is_debris(p.name) for p in out.iterdir())):
        return []   # new, empty, or holding only the temporary file of a killed write
    if not out.is_dir():
        raise _refuse(f"{out} exists and is not a folder")
    if force:
        OutputSet(out, "sweep").check_foreign("--out")   # as for every command: never another's output
    else:
        record = _record(out)
        if not (out / "sweep.json").exists():
            raise _refuse(f"{out} is not empty and holds no sweep.json (not a sweep folder)")
        if not isinstance(record, dict) or not isinstance(record.get("fingerprint"), str):
            raise _refuse(f"{out / 'sweep.json'} is not a sweep record")
        if record["fingerprint"] != spec.fingerprint():
            raise _refuse(f"{out} holds a different sweep (other settings)")
    for name in STORE_ENTRIES:
        path = out / name
        if path.is_symlink():
            raise _refuse(f"{path} is a symbolic link")
        if path.exists() and (name in SUB_FOLDERS) != path.is_dir():
            raise _refuse(f"{path} is not a {'folder' if name in SUB_FOLDERS else 'file'}")
    if force:
        earlier = earlier_spec(out)
        return [] if earlier is None else written_by(earlier, out)
    cells = out / "cells"
    if not resume and cells.is_dir() and any(cells.iterdir()) and finished_rows(spec, out) is None:
        raise ConfigError("--out", f"{out} already holds cells of this sweep, unfinished; pass --resume to finish it "
                                   "or choose another folder")
    return []


def finished_rows(spec: SweepSpec, out: Path) -> list[dict] | None:
    """The runs.csv rows of the sweep ``spec`` if ``out`` holds it finished, else None.

    Finished means: the manifest (written last, atomically) names this sweep's fingerprint and
    counts every cell of it, runs.csv is there, and every cell has a valid record.  Running
    such a sweep again without ``--resume`` or ``--force`` re-runs and rewrites nothing
    (:func:`studies.sweep.driver.run_sweep` returns these rows); an unfinished one still asks
    for ``--resume``.  Touches nothing."""
    manifest, record = out / "manifest.json", _record(out)
    if not (manifest.is_file() and (out / "runs.csv").is_file()):
        return None
    done, fingerprint = read_json(manifest), spec.fingerprint()
    if not (isinstance(record, dict) and isinstance(done, dict)
            and record.get("fingerprint") == fingerprint == done.get("fingerprint")):
        return None
    cells = plan(spec)
    counts = done.get("counts")
    if not isinstance(counts, dict) or sum(v for v in counts.values() if isinstance(v, int)) != len(cells):
        return None
    rows = []
    for c in cells:
        rec = load_cell(out / "cells" / f"{c.key}.json", c)
        if rec is None:
            return None
        rows.append(row(rec))
    return rows


def check_study_folder(root: Path, subs, resume: bool) -> None:
    """The rule of :func:`prepare` for the root folder of a study whose sweeps live in the
    sub-folders ``subs`` (``""``: the root itself, which :func:`prepare` checks): the root may
    hold only ``study.json`` and those sub-folders, each then checked by :func:`prepare`.
    Touches nothing."""
    root = Path(root)
    if "" in subs or not root.exists():
        return
    if not root.is_dir():
        raise _refuse(f"{root} exists and is not a folder")
    foreign = sorted({p.name for p in root.iterdir()} - {"study.json", *subs})
    if foreign:
        raise _refuse(f"{root} holds {foreign[0]!r}, which is not part of this study")


def policy_usable(path: Path) -> bool:
    """Whether a saved policy can be reused on resume (a damaged one is trained again)."""
    if not path.is_file():
        return False
    try:
        load_policy(path, "policy")
    except ConfigError:
        return False
    return True


# ---------------------------------------------------------------------------- cell records
def make_record(c: Cell, res: dict, spec: SweepSpec) -> dict:
    """The cell file's record of a job result: the cell's identity, then its metrics (a
    controller's summary counters cannot overwrite the identity)."""
    rec = {"index": c.index, "key": c.key, "controller": c.label, "backend": c.backend, "robots": c.robots,
           "beta": beta_label(c.beta), "seed": c.seed, "attack": c.attack,
           "attack_bound": bound_label(attack_bound_of(spec, c.bound)),
           "task": spec.config.get("task", {}).get("kind", "formation")}
    rec.update({k: math.nan for k in NUMERIC})
    rec["message"] = ""
    identity = set(rec) - set(NUMERIC) - {"message", "robots", "task"}
    metrics = res.get("metrics", {})
    rec.update({k: v for k, v in res.items() if k not in ("trajectory_csv", "curves", "kind", "key", "metrics")})
    rec.update({k: v for k, v in metrics.items() if k not in identity})
    problem = check_record(rec, c)
    if problem is not None:
        rec = {k: rec[k] for k in identity | {"robots", "task"}}
        rec.update({k: math.nan for k in NUMERIC})
        rec.update(status="error", message=f"invalid cell record: {problem}")
    return rec


def _number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def check_record(rec, c: Cell) -> str | None:
    """What is wrong with ``rec`` as the record of cell ``c`` (None: it is valid)."""
    if not isinstance(rec, dict):
        return f"not a JSON object ({type(rec).__name__})"
    want = {"key": c.key, "controller": c.label, "beta": beta_label(c.beta), "seed": c.seed, "attack": c.attack}
    if c.robots is not None:
        want["robots"] = c.robots
    for k, v in want.items():
        if rec.get(k) != v or type(rec.get(k)) is bool:
            return f"{k} is {rec.get(k)!r}, not {v!r}"
    if rec.get("status") not in STATUSES:
        return f"status is {rec.get('status')!r}, not one of {', '.join(STATUSES)}"
    bad = [k for k in NUMERIC if not _number(rec.get(k))]
    extra = rec.get("extra", {})
    if not isinstance(extra, dict):
        return "extra is not an object"
    numeric = [k for k in SUMMARY_COLUMNS if k not in TEXT_SUMMARY]
    summary = [rec.get(k, extra.get(k)) for k in numeric]
    bad += [k for k, v in zip(numeric, summary) if v is not None and not _number(v)]
    if bad:
        return f"non-numeric {', '.join(bad)}"
    if not isinstance(rec.get("message"), str) or not all(isinstance(rec.get(k, extra.get(k, "")), str)
                                                          for k in TEXT_SUMMARY):
        return "message, init or critic is not text"
    robots = rec.get("robots")
    if not ((isinstance(robots, int) and not isinstance(robots, bool)) or (robots is None and c.robots is None)):
        return f"robots is {robots!r}"
    if not isinstance(rec.get("attack_bound"), str):
        return "attack_bound is not text"
    return None


def load_cell(path: Path, c: Cell) -> dict | None:
    """The validated record of ``c`` at ``path``, or None (absent or torn: run it again)."""
    if not path.is_file():
        return None
    rec = read_json(path)
    return rec if check_record(rec, c) is None else None


def clear_torn(path: Path) -> None:
    """Make room for a cell file where something that is not one stands: a directory is moved
    aside to ``<key>.json.torn[N]`` (kept, never deleted); a file is simply overwritten."""
    if path.is_dir() or path.is_symlink():
        target, n = path.with_name(path.name + ".torn"), 1
        while target.exists() or target.is_symlink():
            target, n = path.with_name(f"{path.name}.torn{n}"), n + 1
        path.rename(target)


def save_cell(out: Path, c: Cell, rec: dict, res: dict) -> None:
    """Write a cell's extras, then its record (its presence means the cell is done)."""
    if "trajectory_csv" in res:
        (out / "trajectories").mkdir(exist_ok=True)
        atomic_write_text(out / "trajectories" / f"{c.key}.csv", res["trajectory_csv"])
    if "curves" in res:
        (out / "curves").mkdir(exist_ok=True)
        atomic_savez(out / "curves" / f"{c.key}.npz", **res["curves"])
    path = out / "cells" / f"{c.key}.json"
    clear_torn(path)
    atomic_write_json(path, strict_json(rec))


def row(rec: dict) -> dict:
    """The runs.csv row of a validated record (older records keep summaries under ``extra``)."""
    extra = rec.get("extra") or {}
    # summary columns a controller does not report are empty: "" (text) or NaN (numbers, so
    # that the column stays numeric and is written %.9g like the others)
    missing = {k: ("" if k in TEXT_SUMMARY else math.nan) for k in SUMMARY_COLUMNS}
    missing.update({k: math.nan for k in DETECTION_COLUMNS})   # records written before detectors
    return {k: rec.get(k, extra.get(k, missing.get(k))) for k in RUN_COLUMNS}


def write_outputs(rows: list[dict], out: Path) -> None:
    """runs.csv, table_performance.csv and compute_time.csv from the rows (canonical order)."""
    import pandas as pd

    frame = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    atomic_write_text(out / "runs.csv", tables.to_csv_text(frame))
    tables.write_table(tables.performance_table(rows), out / "table_performance.csv")
    atomic_write_text(out / "compute_time.csv", tables.to_csv_text(tables.compute_time_table(rows)))


# ---------------------------------------------------------------------------- policies
def save_training(pol_dir: Path, res: dict) -> None:
    """A trained policy: its initial weights and record first, the policy last (its presence
    means all are there)."""
    if "initial_policy" in res:
        res["initial_policy"].save(initial_path(str(pol_dir / f"{res['key']}.npz")))
    atomic_write_json(pol_dir / f"{res['key']}.json", strict_json({"metrics": res["metrics"], "wall_s": res["wall_s"]}))
    res["policy"].save(pol_dir / f"{res['key']}.npz")


def save_response(pol_dir: Path, res: dict) -> None:
    """A trained best response: its record and curve first, the policy last (its presence
    means all three are there)."""
    import pandas as pd

    key = res["key"]
    atomic_write_json(pol_dir / f"{key}.json", strict_json({"selection": res["selection"], "prediction": res["prediction"],
                                                            "curve": res["curve"], "wall_s": res["wall_s"]}))
    curve = pd.DataFrame(res["curve"], columns=["episode", "IAE", "Jc", "status"])
    atomic_write_text(pol_dir / f"{key}.curve.csv", tables.to_csv_text(curve))
    res["policy"].save(pol_dir / f"{key}.npz")


def response_record(out, key: str) -> dict | None:
    """The ``.json`` record of the best response ``key`` in sweep folder ``out`` (None if absent)."""
    path = Path(out) / "policies" / f"{key}.json"
    rec = read_json(path) if path.is_file() else None
    return rec if isinstance(rec, dict) else None
