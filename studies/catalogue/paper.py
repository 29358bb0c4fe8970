r"""The paper's reported values as data, and their comparison with a study's runs.

Every table of the paper that a named study reproduces, and the statements the paper makes
about its figures, are CSV files of this package (package data), beside the study module that
reproduces them: ``NAME.csv``, described by a ``[tables.NAME]`` entry of the study module's
``<module>.toml`` (so ``table_performance.toml`` describes the tables that
``table_performance.py`` is put beside).  The files are data only.

A CSV is in long format, one paper value per row: the key columns (``keys``, named as in
runs.csv: ``controller``, ``beta``, ``robots``, ...), any descriptive columns (constant for one
study, e.g. ``scenario``, ``train_beta``), then ``metric``, ``value``, ``unit``, ``bold`` (the
paper typesets the value in bold) and ``tex_line`` (the line of dslc-paper.tex the value is
on).  ``beta`` is text, written as the sweeps write it (:func:`studies.sweep.beta_label`):
``0.5``, or a per-robot vector joined by ``;``.  A row whose unit is ``claim`` is a statement
without a number (metric ``stabilized``: the paper says the controller stabilizes the team
there).

Fields of a ``[tables.NAME]`` entry:

============ ==========================================================================
label        the paper's ``\label`` of the table or figure (``tex_lines`` [first, last] of it)
caption      the caption, verbatim LaTeX (whitespace runs collapsed to one space)
part         which part of the paper's table this file holds (a table split over studies)
kind         ``simulation`` (the paper's simulations) or ``experiment`` (real robots)
same_setting false where the study is only the nearest simulation to the paper's setting
keys         columns joined with the study's runs (runs.csv names)
run_columns  paper metric -> runs.csv column, where they differ
controllers  paper method -> study controller label, where they differ
select       runs.csv column = value the study's rows must have to count
units        metric -> unit, with how the paper states it
conditions   what the paper states about the setting: what, value, the .tex line
notes        what the paper leaves open or states inconsistently
============ ==========================================================================

The study of a table is the one whose module's file describes it; :func:`names` lists the
tables in the order they appear in the paper.

>>> from studies.catalogue import paper
>>> table = paper.load("table_performance")
>>> table.label, table.kind, table.study, len(table.to_pandas())
('access-control-performance', 'simulation', 'table-performance', 270)
"""

from __future__ import annotations

import functools
import io
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..sweep.spec import beta_label
from ..tables import mean_ci, median

#: Kinds of a paper table: the paper's simulations, or its real-robot experiments.
KINDS = ("simulation", "experiment")
#: Agreement labels of :func:`compare`, in the order the rule tries them.
LABELS = ("no_data", "diverged", "claim_holds", "within_ci", "within_factor", "outside")
#: Columns every CSV has after its key and descriptive columns.
VALUE_COLUMNS = ("metric", "value", "unit", "bold", "tex_line")
#: The unit of a statement without a number.
CLAIM = "claim"
_TEXT_COLUMNS = ("controller", "beta", "scenario", "train_beta", "panel", "metric", "unit")


@dataclass(frozen=True)
class Condition:
    """A condition the paper states: what, its value, and the line of the .tex it is on."""

    what: str
    value: str
    tex_line: int


@dataclass(frozen=True, eq=False)
class PaperTable:
    r"""One paper table (or one study's part of it) with its metadata and values.

    Attributes
    ----------
    name : str
        The CSV's stem, e.g. ``"table_performance"``.
    label, caption : str
        The paper's ``\label`` and caption (verbatim LaTeX, whitespace collapsed).
    tex_lines : tuple of int
        First and last line of the table (or figure) in ``dslc-paper.tex``.
    kind : {"simulation", "experiment"}
        The paper's simulations or its real-robot experiments.
    study : str
        The named study whose runs go beside the values (``workbench study NAME``).
    same_setting : bool
        False where the study is only the nearest simulation to the paper's setting.
    part : str
        Which part of the paper's table this is, where a table is split over studies.
    keys : tuple of str
        Columns joined with a study's runs (runs.csv names).
    run_columns : dict
        Paper metric -> runs.csv column, where they differ.
    controllers : dict
        Paper method -> study controller label, where they differ.
    select : dict
        runs.csv column -> the value a run must have to count.
    units : dict
        Metric -> unit as the paper states it.
    conditions : tuple of Condition
    notes : tuple of str
        What the paper leaves open or states inconsistently.
    frame : pandas.DataFrame
        The values; :meth:`to_pandas` returns a copy.
    """

    name: str
    label: str
    caption: str
    tex_lines: tuple
    kind: str
    study: str
    same_setting: bool
    keys: tuple
    frame: object = field(repr=False)
    part: str = ""
    run_columns: dict = field(default_factory=dict)
    controllers: dict = field(default_factory=dict)
    select: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)
    conditions: tuple = ()
    notes: tuple = ()

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"paper table {self.name}: kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        cols = list(self.frame.columns)
        missing = [c for c in (*self.keys, *VALUE_COLUMNS) if c not in cols]
        if missing:
            raise ValueError(f"paper table {self.name}: CSV lacks the columns {', '.join(missing)}")
        if cols[-len(VALUE_COLUMNS):] != list(VALUE_COLUMNS):
            raise ValueError(f"paper table {self.name}: the CSV must end with the columns {', '.join(VALUE_COLUMNS)}")
        if self.frame.duplicated(list(self.keys) + ["metric"]).any():
            raise ValueError(f"paper table {self.name}: a (keys, metric) cell appears twice")

    @property
    def descriptive(self) -> tuple:
        """The CSV's columns that are neither keys nor values (e.g. ``scenario``)."""
        return tuple(c for c in self.frame.columns if c not in self.keys and c not in VALUE_COLUMNS)

    def to_pandas(self):
        """The values as a pandas DataFrame (a copy)."""
        return self.frame.copy()


def _files():
    return resources.files(__package__)


@functools.cache
def _index() -> dict:
    """NAME -> metadata (with ``study``, from the file) of every table, in the paper's order."""
    tables = {}
    for entry in sorted(_files().iterdir(), key=lambda e: e.name):
        if not entry.name.endswith(".toml"):
            continue
        study = entry.name[: -len(".toml")].replace("_", "-")
        for name, meta in tomllib.loads(entry.read_text(encoding="utf-8"))["tables"].items():
            if name in tables:
                raise ValueError(f"paper table {name} is described twice")
            tables[name] = {**meta, "study": study}
    return dict(sorted(tables.items(), key=lambda item: tuple(item[1]["tex_lines"])))


def names() -> list[str]:
    """Names of the paper tables, in the order they appear in the paper."""
    return list(_index())


def tables_of(study: str) -> tuple[str, ...]:
    """Names of the paper tables that the named study ``study`` is put beside (may be empty)."""
    return tuple(name for name, meta in _index().items() if meta["study"] == study)


def _read_csv(name: str):
    import pandas as pd

    text = (_files() / name).read_text(encoding="utf-8")
    frame = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
    for col in frame.columns:
        if col in ("robots", "tex_line"):
            frame[col] = frame[col].astype(int)
        elif col == "value":
            frame[col] = frame[col].astype(float)
        elif col == "bold":
            if not frame[col].isin(["true", "false"]).all():
                raise ValueError(f"{name}: bold must be true or false")
            frame[col] = frame[col] == "true"
    return frame


def load(name: str) -> PaperTable:
    """The paper table ``name`` (one of :func:`names`) with its metadata.

    Raises
    ------
    ValueError
        For an unknown name (the message lists the known ones).
    """
    tables = _index()
    if name not in tables:
        raise ValueError(f"paper table: must be one of {', '.join(tables)}; got {name!r}")
    meta = dict(tables[name])
    frame = _read_csv(f"{name}.csv")
    conditions = tuple(Condition(**c) for c in meta.pop("conditions", ()))
    return PaperTable(name=name, frame=frame, conditions=conditions, tex_lines=tuple(meta.pop("tex_lines")),
                      keys=tuple(meta.pop("keys")), notes=tuple(meta.pop("notes", ())), **meta)


def _beta_text(value) -> str:
    """A beta as :func:`beta_label` writes it, from a number or a text such as ``0.4;0.8``."""
    if isinstance(value, str):
        parts = [float(p) for p in value.split(";")]
        return beta_label(parts[0] if len(parts) == 1 else parts)
    return beta_label(value)


def _key_value(column: str, value):
    if column == "beta":
        return _beta_text(value)
    if column == "robots":
        return int(value)
    return str(value)


def _cell_stats(values: np.ndarray) -> dict:
    """median, mean, ci95 (Student t, :func:`studies.tables.mean_ci`) of the non-NaN values."""
    seen = values[~np.isnan(values)]
    mean, half, _ = mean_ci(seen)
    return {"median": median(seen), "mean": mean, "ci95": half, "missing": int(values.size - seen.size)}


def agreement(paper: float, stats: dict, n: int, diverged: int, factor: float, claim: bool) -> str:
    """The agreement label of one cell (the rule of :func:`compare`)."""
    if n == 0:
        return "no_data"
    if claim:
        return "diverged" if diverged else "claim_holds"
    med, mean, half = stats["median"], stats["mean"], stats["ci95"]
    if math.isnan(med):
        return "no_data"
    if not math.isfinite(med):
        return "diverged"
    if math.isfinite(mean) and math.isfinite(half) and abs(mean - paper) <= half:
        return "within_ci"
    if med > 0 and paper > 0 and max(med / paper, paper / med) <= factor:
        return "within_factor"
    return "outside"


def compare(paper: PaperTable, runs, factor: float = 2.0):
    r"""Put a study's runs beside the paper's values, cell by cell, and label the agreement.

    Parameters
    ----------
    paper : PaperTable
        From :func:`load`.
    runs : pandas.DataFrame
        Rows as in a sweep's ``runs.csv``: the columns ``paper.keys`` (``controller`` holds the
        study's labels; :attr:`PaperTable.controllers` maps the paper's methods onto them),
        ``status`` (``ok`` / ``diverged`` / ``error``), the columns of :attr:`PaperTable.select`
        and the metric columns (:attr:`PaperTable.run_columns`, else the metric's own name).
    factor : float
        The ratio within which a median agrees with the paper's value (> 1).

    Returns
    -------
    pandas.DataFrame
        One row per paper value: the paper's columns (``value`` renamed ``paper``), then the
        cell's ``n`` (runs, errors left out), ``diverged``, ``missing`` (runs without a value,
        e.g. a completion time never reached), ``median``, ``mean``, ``ci95`` (half-width),
        ``ratio`` = median / paper and ``agreement``.

    Notes
    -----
    A cell holds the runs whose key columns equal the paper row's (beta compared as
    :func:`studies.sweep.beta_label` text, robots as integers) and that pass ``select``;
    runs with status ``error`` are left out.  Over the cell's values y_1..y_n that are not
    NaN, with mean \bar y and the Student-t half-width
    h = t_{0.975, n-1} s_y / \sqrt n (undefined for n < 2 or a non-finite value), the label
    of a paper value p is the first of

    * ``no_data``: no run, or no run with a value;
    * ``diverged``: the median is infinite (at least half the runs diverged);
    * ``within_ci``: h is defined and |\bar y - p| <= h;
    * ``within_factor``: median m > 0, p > 0 and max(m / p, p / m) <= ``factor``;
    * ``outside``: otherwise.

    A claim (unit ``claim``) is ``no_data`` without runs, ``diverged`` if any run of the
    cell diverged, and ``claim_holds`` otherwise.

    Raises
    ------
    ValueError
        For a ``factor`` that is not a finite number > 1, or ``runs`` without a column the
        comparison needs (the message names it).
    """
    import pandas as pd

    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 1):
        raise ValueError(f"factor: must be a finite number > 1, got {factor!r}")
    frame = paper.to_pandas()
    metrics = [paper.run_columns.get(m, m) for m in frame.metric[frame.unit != CLAIM].unique()]
    needed = [*paper.keys, "status", *paper.select, *metrics]
    absent = [c for c in dict.fromkeys(needed) if c not in runs.columns]
    if absent:
        raise ValueError(f"runs: lacks the column(s) {', '.join(absent)} that {paper.name} needs")
    sel = runs[runs["status"] != "error"]
    for col, want in paper.select.items():
        sel = sel[sel[col].astype(str) == str(want)]
    cells: dict = {}
    for pos, row in enumerate(sel[list(paper.keys)].itertuples(index=False)):
        cells.setdefault(tuple(_key_value(k, v) for k, v in zip(paper.keys, row)), []).append(pos)
    status = sel["status"].to_numpy()
    out = []
    for _, row in frame.iterrows():
        key = tuple(_key_value(k, paper.controllers.get(row[k], row[k]) if k == "controller" else row[k])
                    for k in paper.keys)
        idx = np.asarray(cells.get(key, []), int)
        claim = row["unit"] == CLAIM
        if claim or idx.size == 0:
            values = np.full(idx.size, np.nan)
        else:
            values = pd.to_numeric(sel[paper.run_columns.get(row["metric"], row["metric"])].iloc[idx],
                                   errors="coerce").to_numpy(float)
        stats = _cell_stats(values) if not claim else {"median": math.nan, "mean": math.nan, "ci95": math.nan,
                                                        "missing": 0}
        diverged = int((status[idx] == "diverged").sum())
        med = stats["median"]
        line = {c: row[c] for c in frame.columns if c != "value"}
        line.update(paper=row["value"], n=int(idx.size), diverged=diverged, missing=stats["missing"], median=med,
                    mean=stats["mean"], ci95=stats["ci95"],
                    ratio=med / row["value"] if not claim and row["value"] and not math.isnan(med) else math.nan,
                    agreement=agreement(row["value"], stats, int(idx.size), diverged, factor, claim))
        out.append(line)
    return pd.DataFrame(out)


def agreement_counts(compared) -> dict:
    """label -> number of cells, for every label of :data:`LABELS` (from :func:`compare`)."""
    counts = compared["agreement"].value_counts()
    return {label: int(counts.get(label, 0)) for label in LABELS}
