"""What every study module of the catalogue shares: :class:`Study`, :class:`Finding`,
:class:`StudyResult`, the settings the paper's studies have in common, the ``--quick`` /
``--config`` / ``--ratios`` adjustments of a study's sweeps, and the generic table, figure and
summary writers a module builds on (from :mod:`studies.tables` and :mod:`studies.plots`).

A study module defines ``STUDY = Study(...)``; :mod:`studies.catalogue` finds it.  Its
``findings(result)`` turns the numbers of a run into :class:`Finding` statements: the sentence
that interprets the study is written once, beside the study, with the condition under which it
holds, and is printed as holding only where that condition holds on this run's numbers.

``--quick`` shrinks a study (:func:`quick_spec`: t_sim = :data:`QUICK_DURATION`, the first and
last beta, 100 and 1000 robots cut to 8 and 12, one seed; then the study's own ``quick``
fields) so that it runs in about a minute; it keeps the study's controllers and attack unless
``--controllers`` / ``--attack`` override them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np
import pandas as pd

from workbench import config as wb_config
from workbench.errors import ConfigError
from workbench.io import read_json
from workbench.problem import Limits

from .. import plots, tables
from ..plot_command import plot_sweep
from ..sweep import SweepSpec, beta_label, cell_config, parse_values, plan
from ..sweep import merge

KINDS = ("paper", "workbench")

# ---------------------------------------------------------------------------- shared settings
BETAS = parse_values("0.1:1:0.1", "beta")
#: The paper's eq. assess_control_performance integrates the IAE from t = 0.
PAPER_METRICS = {"metrics": {"iae_start": 0.0}}
#: A deployment study's rows: the trained policy deployed without learning, and the weights
#: that policy's training started from, deployed the same way, so the table shows what the
#: training added.
DEPLOYED_AND_FROZEN = {"backends": {"dslc-deployed": "dslc", "frozen": "frozen"},
                       "options": {"dslc-deployed": {"policy": "@trained", "learn": False},
                                   "frozen": {"policy": "@initial"}}}
#: The costate learner with the authors' public settings (rates 0.4 / 0.2 / 0.2; gamma, the
#: feature scale and the biases at their defaults, which are the authors').
COSTATE_AUTHORS = {"critic": "costate", "eta_c": 0.4, "eta_s": 0.2, "eta_a": 0.2}
#: The authors' half-width of the random initial weights (the value learner's default is 0.05).
AUTHORS_INIT_SCALE = 0.5
#: Simulated time of a ``--quick`` run (and of its training runs) [s].
QUICK_DURATION = 10.0


def costate_labels(inits=("certificate", "random")) -> dict:
    """label -> (back-end, options, (controller, init)) of the costate rows of a study:
    ``dslc-costate-<init>``, ``drhrl-costate-<init>`` and ``frozen-costate-<init>`` (DSLC's
    costate start; for ``certificate`` also ``frozen-drhrl-costate-certificate``), with
    :data:`COSTATE_AUTHORS`; ``random`` draws with :data:`AUTHORS_INIT_SCALE`.  The runs'
    ``critic`` column tells these rows from the value rows of the same (controller, init)."""
    out = {}
    for init in inits:
        extra = {"init": init, **({"init_scale": AUTHORS_INIT_SCALE} if init == "random" else {})}
        for ctrl in ("dslc", "drhrl"):
            out[f"{ctrl}-costate-{init}"] = (ctrl, {**COSTATE_AUTHORS, **extra}, (ctrl, init))
        out[f"frozen-costate-{init}"] = ("frozen", {"critic": "costate", **extra}, ("frozen", init))
        if init == "certificate":
            out["frozen-drhrl-costate-certificate"] = ("frozen", {"critic": "costate", **extra, "attacker": False},
                                                       ("frozen-drhrl", init))
    return out


# ---------------------------------------------------------------------------- the records
@dataclass(frozen=True)
class Finding:
    """One statement a study makes about its numbers.

    ``holds`` is the statement's condition evaluated on this run (e.g. a paired 95 % interval
    lying below 0); ``evidence`` gives the numbers it rests on, ``where`` the cells it covers."""

    claim: str
    holds: bool
    evidence: str
    where: str = ""

    def __post_init__(self):
        object.__setattr__(self, "holds", bool(self.holds))

    def line(self) -> str:
        """The finding as one printed line: ``[holds] claim (where): evidence``."""
        where = f" ({self.where})" if self.where else ""
        return f"[{'holds' if self.holds else 'does not hold'}] {self.claim}{where}: {self.evidence}"


@dataclass(frozen=True)
class StudyResult:
    """A study's folders and sweeps after :func:`studies.named.run_study` (or read back from a
    study folder by :func:`read_result`).

    ``folders`` maps each sweep's sub-folder (``""``: the study folder itself) to its folder,
    ``specs`` to its (adjusted) :class:`~studies.sweep.SweepSpec`; ``sweeps`` holds the
    :class:`~studies.sweep.driver.SweepResult` of each when the sweeps were run here (empty
    when read back); ``written`` the tables and figures written for each in this call."""

    name: str
    root: Path
    folders: dict
    specs: dict
    quick: bool = False
    sweeps: dict = field(default_factory=dict)
    written: dict = field(default_factory=dict)

    def __getitem__(self, sub: str):
        """The :class:`~studies.sweep.driver.SweepResult` of sweep ``sub`` (``result[""]``)."""
        return self.sweeps[sub]

    def table(self, csv_name: str, sub: str = "") -> pd.DataFrame:
        """The CSV ``csv_name`` of sweep ``sub`` (empty cells read as NaN, text kept as text)."""
        return pd.read_csv(self.folders[sub] / csv_name, keep_default_na=False, na_values=[""])

    def runs(self, sub: str = "") -> pd.DataFrame:
        """The ``runs.csv`` of sweep ``sub``."""
        return self.table("runs.csv", sub)

    def has(self, csv_name: str, sub: str = "") -> bool:
        """Whether sweep ``sub`` has the file ``csv_name``."""
        return (self.folders[sub] / csv_name).is_file()


def read_result(name: str, root) -> StudyResult:
    """The :class:`StudyResult` of the study folder ``root`` (its ``study.json``), without
    running anything: what a report or a re-reading of findings needs."""
    root = Path(root)
    path = root / "study.json"
    try:
        record = read_json(path)
        if not isinstance(record, dict) or record.get("study") != name:
            raise ValueError(f"not a record of study {name!r}")
        specs = {("" if sub == "." else sub): SweepSpec(**spec) for sub, spec in record["sweeps"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError, ConfigError) as exc:
        raise ConfigError("study.json", f"{path} is not a readable record of study {name!r} ({exc})") from None
    return StudyResult(name=name, root=root, folders={sub: root / sub if sub else root for sub in specs},
                       specs=specs, quick=bool(record.get("quick", False)))


def no_tables(folder: Path, spec: SweepSpec) -> list[Path]:
    """A study without tables of its own (the sweep writes table_performance.csv itself)."""
    return []


def no_findings(result: StudyResult) -> list[Finding]:
    """A study that states nothing about its numbers."""
    return []


def no_record(result: StudyResult) -> dict:
    """A study that adds nothing to ``study.json``."""
    return {}


# ---------------------------------------------------------------------------- the study
@dataclass(frozen=True)
class Study:
    """A named study: its sweeps (sub-folder -> spec), how it writes its tables and figures,
    how it is summarised and what it finds.

    ``tables(folder, spec)`` writes the study's own ``table_*.csv`` (each then gets its ``.md``
    and ``.tex``) and returns their paths; ``figures(folder, spec)`` draws the PNGs and returns
    their paths; ``summary_text(folder)`` is the terminal summary of one sweep folder;
    ``findings(result)`` the study's statements; ``record(result)`` extra entries of
    ``study.json``.  ``quick``: :class:`~studies.sweep.SweepSpec` fields that ``--quick`` sets
    after the generic shrinking (``"ratios"`` replaces :attr:`ratios`); ``ratios``: the
    attack-bound / defence-bound values of a study over attack authority; ``paper``: the names
    of the paper's tables it reproduces (:mod:`studies.catalogue.paper`); ``quick_figures``,
    where given, replaces ``figures`` in the ``--quick`` version (a study whose full figure set
    takes longer to draw than its quick runs take to compute).
    """

    name: str
    help: str
    summary: str
    sweeps: dict
    order: int
    kind: str = "paper"
    quick: dict = field(default_factory=dict)
    ratios: tuple | None = None
    paper: tuple = ()
    tables: Callable = no_tables
    figures: Callable = None
    summary_text: Callable = None
    findings: Callable = no_findings
    record: Callable = no_record
    quick_figures: Callable | None = None
    #: The sweeps of ``--quick`` instead of :attr:`sweeps` (None: the same), each then shrunk
    #: like the others (:func:`quick_spec`, :attr:`quick`).
    quick_sweeps: dict | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"study {self.name}: kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        if not self.help or "\n" in self.help:
            raise ValueError(f"study {self.name}: help must be one line")
        if not self.sweeps or not all(isinstance(s, SweepSpec) for s in self.sweeps.values()):
            raise ValueError(f"study {self.name}: sweeps must map sub-folders to SweepSpecs")
        if self.quick_sweeps is not None and not (self.quick_sweeps and all(
                isinstance(s, SweepSpec) for s in self.quick_sweeps.values())):
            raise ValueError(f"study {self.name}: quick_sweeps must map sub-folders to SweepSpecs")
        object.__setattr__(self, "paper", tuple(self.paper))
        if self.figures is None:
            object.__setattr__(self, "figures", standard_figures)
        if self.summary_text is None:
            object.__setattr__(self, "summary_text", performance_summary)


# ---------------------------------------------------------------------------- adjustments
def quick_spec(spec: SweepSpec) -> SweepSpec:
    """A seconds-long version of ``spec`` (see the module docstring)."""
    cut = {100: 8, 1000: 12}
    config = {**spec.config, "timing": {**spec.config.get("timing", {}), "duration": QUICK_DURATION}}
    train = {**spec.train_overrides, "timing": {"duration": QUICK_DURATION}}
    response = {**spec.response_overrides, "timing": {"duration": QUICK_DURATION}}
    betas = spec.betas if len(spec.betas) <= 2 else (spec.betas[0], spec.betas[-1])
    groups = None
    if spec.groups is not None:
        firsts = {}
        for m, b in spec.groups:
            firsts.setdefault(m, (cut.get(m, m), b))
        groups = tuple(firsts.values())
    robots = tuple(dict.fromkeys(cut.get(m, m) for m in spec.robots))
    return replace(spec, config=config, train_overrides=train, response_overrides=response, betas=betas, groups=groups,
                   robots=robots, seeds=1, max_robots=dict(spec.max_robots))


def options_for(spec: SweepSpec, labels: tuple) -> SweepSpec:
    """``spec`` with the controllers ``labels``, keeping the back-ends and options it has for them."""
    return replace(spec, controllers=labels, backends={k: v for k, v in spec.backends.items() if k in labels},
                   options={k: v for k, v in spec.options.items() if k in labels},
                   max_robots={k: v for k, v in spec.max_robots.items() if k in labels})


def with_config(spec: SweepSpec, data: dict) -> SweepSpec:
    """``spec`` with a configuration file's settings: its controller tables become the base
    options of every label whose back-end they name (the label's own options win), so that the
    trainer of the learned attacker is not changed and every configuration faces the same
    attacker; everything else (costs, timing, limits, ...) is merged into the sweep's config,
    the training runs' included.  ``robots``, ``seed`` and the attack's model, probability and
    policy are the study's: a file that sets them is refused (one line naming the key)."""
    data = dict(data)
    tables = data.pop("controller", {}) or {}
    for key in ("robots", "seed"):  # refused, not dropped: the user would believe them in force
        if key in data:
            raise ConfigError(key, f"a study sets its own {key}; remove {key!r} from --config")
    if isinstance(data.get("attack"), dict):
        for key in ("model", "probability", "policy"):
            if key in data["attack"]:
                raise ConfigError(f"attack.{key}", f"a study sets its own attack {key}; remove it from --config "
                                                   f"(--attack replaces the study's attack model)")
    if not isinstance(tables, dict) or not all(isinstance(v, dict) for v in tables.values()):
        raise ConfigError("controller", "must hold one table of options per back-end, e.g. [controller.dslc]")
    used = {spec.backend(label) for label in spec.controllers}
    for backend in tables:
        if backend not in used:
            raise ConfigError(f"controller.{backend}", f"no controller of this study uses that back-end; "
                                                       f"its back-ends: {', '.join(sorted(used))}")
    options = dict(spec.options)
    for label in spec.controllers:
        base = tables.get(spec.backend(label))
        if base:
            options[label] = {**base, **spec.options.get(label, {})}
    return replace(spec, config=merge(spec.config, data), options=options)


def check_ratios(ratios) -> tuple:
    """Validate authority ratios (ConfigError naming ``--ratios``): finite numbers > 0, each once."""
    if len(ratios) == 0:
        raise ConfigError("--ratios", "give at least one ratio > 0")
    for r in ratios:
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ConfigError("--ratios", f"every ratio (attack bound / defence bound) must be a finite number > 0, got {r!r}")
    if len(set(ratios)) != len(ratios):
        raise ConfigError("--ratios", f"each ratio may appear once, got {list(ratios)}")
    return tuple(float(r) for r in ratios)


def defence_bound(spec: SweepSpec) -> np.ndarray:
    """The defence box [2] of a sweep's configuration (or the default)."""
    return np.broadcast_to(np.asarray(spec.config.get("limits", {}).get("defence_bound", Limits().defence_bound),
                                      float), (2,))


def bounds_of_ratios(spec: SweepSpec, ratios) -> tuple:
    """Attack bounds ratio x defence bound (one number when the channels are equal)."""
    d = defence_bound(spec)
    out = []
    for r in ratios:
        b = [float(f"{r * v:.12g}") for v in d]
        out.append(b[0] if b[0] == b[1] else tuple(b))
    return tuple(out)


def ratios_of(spec: SweepSpec) -> list:
    """The attack-bound / defence-bound ratios of a sweep's attack bounds (a pair stays a pair)."""
    return [float(f"{b / defence_bound(spec)[0]:.12g}") if np.ndim(b) == 0 else list(b) for b in spec.attack_bounds]


def resolve(study: Study, *, seeds: int | None = None, quick: bool = False, controllers: str | None = None,
            attack: str | None = None, iae_start: float | None = None, config: dict | None = None,
            ratios: tuple | None = None) -> dict[str, SweepSpec]:
    """The sweeps of ``study`` with the command's adjustments applied (``config``: a
    configuration file's contents, see :func:`with_config`; ``ratios``: the attack-authority
    ratios instead of the study's)."""
    if ratios is not None:
        if study.ratios is None:
            raise ConfigError("--ratios", f"only for a study over attack authority (attack-authority), not "
                                          f"{study.name!r}")
        ratios = check_ratios(ratios)
    quick_fields = {k: v for k, v in study.quick.items() if k != "ratios"}
    chosen = ratios if ratios is not None else (study.quick.get("ratios", study.ratios) if quick else study.ratios)
    out = {}
    chosen_sweeps = study.quick_sweeps if quick and study.quick_sweeps is not None else study.sweeps
    for sub, spec in chosen_sweeps.items():
        if config:
            spec = with_config(spec, config)
        if chosen is not None:
            # the defence box is the study's (or the configuration file's); the attack box follows the ratio
            if "attack_bound" in spec.config.get("limits", {}):
                limits = {k: v for k, v in spec.config["limits"].items() if k != "attack_bound"}
                spec = replace(spec, config={**spec.config, "limits": limits})
            spec = replace(spec, attack_bounds=bounds_of_ratios(spec, chosen))
        if quick:
            spec = replace(quick_spec(spec), **quick_fields)
        if seeds is not None:
            spec = replace(spec, seeds=seeds)
        if controllers is not None:
            spec = options_for(spec, tuple(s.strip() for s in controllers.split(",") if s.strip()))
        if attack is not None:
            spec = replace(spec, attacks=tuple(s.strip() for s in attack.split(",") if s.strip()))
        if iae_start is not None:
            spec = replace(spec, config=merge(spec.config, {"metrics": {"iae_start": iae_start}}))
        out[sub] = spec
    return out


# ---------------------------------------------------------------------------- tables
def run_records(folder: Path) -> list[dict]:
    """The rows of a sweep folder's runs.csv as dicts (``attack_bound`` kept as text)."""
    runs = pd.read_csv(folder / "runs.csv", keep_default_na=False, na_values=[""], dtype={"attack_bound": str})
    return runs.to_dict("records")


def shown(v) -> str:
    """A number as the summaries print it: 4 significant digits, undefined as ``-``."""
    return "-" if v != v else f"{v:.4g}"


def frame_text(frame: pd.DataFrame) -> str:
    """A table for the terminal (:func:`shown` numbers)."""
    return frame.to_string(index=False, float_format=shown, na_rep="-")


def performance_summary(folder: Path) -> str:
    """The IAE / ITAE / J_c means of ``table_performance.csv``, for the terminal."""
    frame = pd.read_csv(folder / "table_performance.csv")
    keep = ["attack", "beta", "controller"] + [c for c in frame.columns if "_mean_" in c]
    return frame_text(frame[keep])


# ---------------------------------------------------------------------------- figures
def load_curves(folder: Path, key: str):
    """The arrays of ``curves/<key>.npz`` (None when the cell wrote none)."""
    path = folder / "curves" / f"{key}.npz"
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def pick(values: list, most: int = 3) -> list:
    """At most ``most`` of ``values``: all of them, or the first, the middle and the last."""
    if len(values) <= most:
        return list(values)
    return [values[0], values[len(values) // 2], values[-1]]


def figure_folder(folder: Path) -> Path:
    """``folder/figures``, made if absent."""
    fig_dir = folder / "figures"
    fig_dir.mkdir(exist_ok=True)
    return fig_dir


def curve_groups(folder: Path, spec: SweepSpec):
    """The seed-0 cells with curves, per (attack, M, label): yields ``(attack, M, label, cells,
    curves)`` with ``curves`` {cell key: arrays} (groups without any curve are skipped)."""
    groups: dict = {}
    for c in plan(spec):
        if c.seed == 0:
            groups.setdefault((c.attack, c.robots, c.label), []).append(c)
    for (attack, m, label), sel in groups.items():
        curves = {c.key: load_curves(folder, c.key) for c in sel}
        curves = {k: v for k, v in curves.items() if v is not None}
        if curves:
            yield attack, m, label, [c for c in sel if c.key in curves], curves


def team_name(m) -> str:
    """A team size as figure names and titles write it (``task``: the task fixes it)."""
    return "task" if m is None else str(m)


def jp_figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """``jp_<attack>_M<M>_<label>.png``: J_p against time, one line per beta (seed 0)."""
    written = []
    fig_dir = figure_folder(folder)
    for attack, m, label, sel, curves in curve_groups(folder, spec):
        lines = {f"beta={beta_label(c.beta)}": (curves[c.key]["t"], curves[c.key]["Jp"]) for c in sel}
        path = fig_dir / f"jp_{attack}_M{team_name(m)}_{label}.png"
        plots.curves_figure(lines, path, ylabel="J_p",
                            title=f"cost to go, {label}, M={team_name(m)}, {attack} attack")
        written.append(path)
    return written


def trajectory_figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """``trajectory_<key>.png`` of up to four seed-0 cells per (attack, M, label)."""
    written = []
    fig_dir = figure_folder(folder)
    for attack, _, label, sel, curves in curve_groups(folder, spec):
        for c in pick([c for c in sel if "q" in curves[c.key]], 4):
            d = curves[c.key]
            traj = SimpleNamespace(t=d["t"], q=d["q"], q_ref=d["q_ref"], robots=d["q"].shape[1], status=str(d["status"]))
            path = fig_dir / f"trajectory_{c.key}.png"
            plots.trajectory_figure(traj, path, problem=problem_of(spec, c),
                                    title=f"{label}, M = {traj.robots}, beta = {beta_label(c.beta)}, {attack} attack, "
                                          f"seed {c.seed}")
            written.append(path)
    return written


def sweep_figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The comparison figures of ``workbench plot`` (:func:`studies.plot_command.plot_sweep`):
    IAE against beta and against team size per controller, J_p of every controller on one axes."""
    return plot_sweep(folder, metrics=("IAE",), companions=False)


def table_figures(folder: Path, spec: SweepSpec, table: str, figure: str, draw) -> list[Path]:
    """A study's own figure ``figures/<figure>``, drawn by ``draw(table_path, figure_path)`` from
    its table ``folder/<table>`` when that is written, then :func:`sweep_figures`."""
    written = []
    if (folder / table).exists():
        path = figure_folder(folder) / figure
        draw(folder / table, path)
        written.append(path)
    return written + sweep_figures(folder, spec)


def standard_figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The J_p curves and trajectories of the seed-0 cells, then :func:`sweep_figures`."""
    return jp_figures(folder, spec) + trajectory_figures(folder, spec) + sweep_figures(folder, spec)


def problem_of(spec: SweepSpec, cell):
    """The problem of a cell, for its figures (graph, task roles, reference); the attack is
    left out, so that a learned attack needs no policy file here."""
    data = dict(cell_config(spec, cell, None))
    data.pop("attack", None)
    try:
        return wb_config.from_dict(data).problem
    except ConfigError:  # a figure without the graph is better than no figure
        return None


# ---------------------------------------------------------------------------- findings
def interval_text(mean: float, ci: float, n: int | None = None) -> str:
    """``mean [lo, hi]`` of a 95 % interval (``mean`` alone where the interval is undefined)."""
    text = shown(mean)
    if math.isfinite(mean) and ci == ci and math.isfinite(ci):
        text += f" [{shown(mean - ci)}, {shown(mean + ci)}]"
    return text + (f", n = {n}" if n is not None else "")


def split_findings(claim: str, cells: list) -> list[Finding]:
    """The findings of one claim over cells ``[(where, holds, evidence)]``: one :class:`Finding`
    for the cells where it holds and one for those where it does not (each only if there are
    such cells), so that the claim is printed as holding exactly where its condition holds."""
    out = []
    for holds in (True, False):
        sel = [(w, e) for w, h, e in cells if bool(h) == holds]
        if sel:
            out.append(Finding(claim, holds, "; ".join(f"{w}: {e}" for w, e in sel),
                               where=f"{len(sel)} of {len(cells)} cells"))
    return out


def cell_text(attack, robots, beta) -> str:
    """A (attack, M, beta) cell as findings name it."""
    return f"{attack}, M = {robots}, beta = {beta_label(beta) if not isinstance(beta, str) else beta}"


def paired_findings(runs: pd.DataFrame, claim: str, first: str, second: str, metric_text: str = "IAE") -> list[Finding]:
    """``claim`` that controller ``first`` has a lower IAE than ``second``, per (attack, M,
    beta): it holds where the paired difference first - second (by seed, common random
    numbers; :func:`studies.tables.paired_difference`) lies below 0 (the upper end of its 95 %
    interval; with one seed the difference itself).  Nothing where either is absent."""
    rows = runs.to_dict("records")
    cells = []
    for key in dict.fromkeys((r["attack"], r["robots"], r["beta"]) for r in rows):
        a = [r for r in rows if (r["attack"], r["robots"], r["beta"]) == key and r["controller"] == first]
        b = [r for r in rows if (r["attack"], r["robots"], r["beta"]) == key and r["controller"] == second]
        if a and b:
            d = tables.paired_difference(a, b)
            cells.append((cell_text(*key), d["below"], interval_text(d["mean"], d["ci95"], d["n"])))
    return split_findings(f"{claim} (paired {metric_text} difference {first} - {second}, 95 % CI below 0; one seed: the difference)", cells)


def stability_findings(runs: pd.DataFrame, claim: str, controllers=None) -> list[Finding]:
    """``claim`` that a controller keeps the team stable, per (controller, attack, M): it holds
    where no run of the cell diverged (runs with status ``error`` left out)."""
    ok = runs[runs["status"] != "error"]
    cells = []
    for (ctrl, attack, m), sel in ok.groupby(["controller", "attack", "robots"], sort=False):
        if controllers is not None and ctrl not in controllers:
            continue
        bad = int((sel["status"] == "diverged").sum())
        cells.append((f"{ctrl}, {attack}, M = {m}", bad == 0, f"{bad} of {len(sel)} runs diverged"))
    return split_findings(claim, cells)


def independent_difference(a: float, ha: float, b: float, hb: float) -> tuple[bool, str]:
    """Whether a - b lies below 0 when a and b (95 % half-widths ha, hb) are treated as
    independent: a - b + sqrt(ha^2 + hb^2) < 0, or a - b < 0 where an interval is undefined;
    and the difference as text."""
    d = a - b if not (math.isinf(a) and math.isinf(b)) else math.nan
    h = math.hypot(ha, hb) if ha == ha and hb == hb else math.nan
    holds = (d + h < 0) if h == h else (d < 0)
    return bool(holds), interval_text(d, h)
