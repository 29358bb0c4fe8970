"""From the folders of finished studies to the report's sections (:mod:`studies.report.document`).

Everything here reads what the studies wrote (``runs.csv``, ``table_*.csv``, ``figures/``,
``manifest.json``) and the paper's values (:mod:`studies.catalogue.paper`); nothing is run.  The agreement of a paper cell is the rule of
``paper.compare``: within the 95 % CI of the workbench's mean (possible only with two or more
seeds, so in the full report), within a stated factor of the median (``factor``, both
reports), or not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from workbench.io import read_json
from workbench.problem import Timing

from studies.catalogue import paper
from studies.sweep.spec import beta_label, iae_start

from .document import Facts, Figure, Findings, Section, Table, Text, anchor

#: Agreement label of ``paper.compare`` -> CSS class of the cell.
AGREEMENT_CLASSES = {"within_ci": "agree-ci", "within_factor": "agree-factor", "outside": "disagree",
                     "diverged": "diverged", "no_data": "nodata", "claim_holds": "claim"}
#: Agreement labels in the order of the summary's columns.
SUMMARY_LABELS = ("within_ci", "within_factor", "outside", "diverged", "no_data", "claim_holds")
SUMMARY_HEADS = ("within CI", "within factor", "not", "diverged", "no data", "claim holds")
#: Figure names shown first, in this order (the rest of a study's figures after them, up to
#: :data:`MOST_FIGURES`); the other files stay in the study's folder.
FIGURE_ORDER = ("learning_ablation_iae.png", "exploitability_iae.png", "attack_authority_iae.png",
                "compute_time.png", "IAE_vs_beta.png", "IAE_vs_robots.png", "jp_compare.png")
MOST_FIGURES = 6
#: Columns of runs.csv that describe DRMPC's solves (its ``summary()``).
DRMPC_COLUMNS = ("unconverged_fraction", "ascent_gap_median", "ascent_gap_max")
#: DRMPC's claimed speed: the median wall time of a control call per robot at most this [ms]
#: (docs/measurements.md section 5, measured on a quiet machine; load raises the wall time).
DRMPC_MS_PER_ROBOT = 5.0


def paper_module():
    """The paper's values and their comparison (:mod:`studies.catalogue.paper`)."""

    return paper


def shown(v, digits: int = 4) -> str:
    """A number as the report prints it: ``digits`` significant digits, ``inf``, ``-`` for none."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.{digits}g}"


def mean_ci_text(mean, half) -> str:
    """``mean ± half`` (``mean`` alone where the interval is undefined: one seed, a diverged run)."""
    m, h = shown(mean), shown(half, 2)
    return m if h in ("-", "inf") or m in ("-", "inf") else f"{m} ± {h}"


def agreement_text(row, factor: float) -> str:
    """What the agreement of one compared cell says, in words."""
    label = row["agreement"]
    ratio = row.get("ratio", math.nan)
    if label == "within_ci":
        return "within CI"
    if label == "within_factor":
        return f"within factor {factor:g} (x{shown(ratio, 3)})"
    if label == "outside":
        return f"not (x{shown(ratio, 3)})"
    if label == "diverged":
        return f"diverged ({int(row['diverged'])} of {int(row['n'])})"
    if label == "claim_holds":
        return f"holds ({int(row['n'])} runs, none diverged)"
    return "no data"


@dataclass
class StudyData:
    """What the report knows of one study: its catalogue entry, folders, specs and result."""

    study: object          # the catalogue's Study (or an adapter with the same attributes)
    root: Path
    specs: dict            # sub -> SweepSpec
    result: object = None  # what run_study returned (StudyResult), for the findings

    @property
    def folders(self) -> dict:
        return {sub: (self.root / sub if sub else self.root) for sub in self.specs}

    def runs(self):
        """runs.csv of every sub-folder, one frame (``sub`` column added where there are several)."""
        import pandas as pd

        frames = []
        for sub, folder in self.folders.items():
            path = folder / "runs.csv"
            if path.is_file():
                frame = pd.read_csv(path, keep_default_na=False, na_values=[""], dtype={"beta": str})
                frame["sub"] = sub
                frames.append(frame)
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


# ---------------------------------------------------------------------------- conditions
def _duration(spec) -> float:

    return float(spec.config.get("timing", {}).get("duration", Timing().duration))


def _list(values) -> str:

    return ", ".join(beta_label(v) if not isinstance(v, int) else str(v) for v in values)


def conditions(spec) -> list:
    """(label, text) of what a sweep ran: controllers, teams, beta, attacks, duration, IAE window."""

    items = [("controllers", ", ".join(spec.controllers))]
    if spec.groups is not None:
        items.append(("(M, beta)", ", ".join(f"({m}, {_list([b])})" for m, b in spec.groups)))
    else:
        items += [("robots M", ", ".join(str(m) for m in spec.robots)), ("beta", _list(spec.betas))]
    items.append(("attacks", ", ".join(spec.attacks)))
    if spec.attack_bounds is not None:
        items.append(("attack bounds", ", ".join(str(b) for b in spec.attack_bounds)))
    cfg = spec.config
    task = cfg.get("task", {}).get("kind")
    ref = cfg.get("reference", {}).get("kind")
    if task or ref:
        items.append(("task", ", ".join(x for x in (task and f"{task}", ref and f"{ref} reference") if x)))
    if spec.train_beta is not None:
        items.append(("policy trained at beta", _list([spec.train_beta])))
    if spec.train_robots is not None:
        items.append(("policy trained on M", str(spec.train_robots)))
    items.append(("simulated time", f"{_duration(spec):g} s per run, IAE from t = {iae_start(spec):g} s"))
    return items


def seeds_text(spec) -> str:
    return (f"{spec.seeds} per cell (seeds 0..{spec.seeds - 1}), base seed {spec.base_seed}; each cell's draws "
            f"come from (base seed, cell key)")


def sweep_commit(folder: Path) -> str:
    """The commit recorded in a sweep's manifest.json (``unknown`` without one)."""

    try:
        doc = read_json(folder / "manifest.json")
    except (OSError, ValueError):
        return "unknown"
    return str(doc.get("git_commit", "unknown")) if isinstance(doc, dict) else "unknown"


# ---------------------------------------------------------------------------- paper tables
def compared(data: StudyData, names, factor: float) -> list:
    """[(PaperTable, compared frame, key columns the runs lack)] of the paper tables ``names``
    beside the study's runs."""
    paper = paper_module()
    runs = data.runs()
    out = []
    for name in names:
        table = paper.load(name)
        if runs.empty:
            continue
        # a key no run has (the paper's `scenario` of its robot experiments): no run is of
        # that setting, so every cell is shown as without data rather than left out
        absent = [k for k in table.keys if k not in runs.columns]
        frame = paper.compare(table, runs.assign(**{k: "" for k in absent}), factor=factor)
        out.append((table, frame, tuple(absent)))
    return out


def paper_table_block(table, frame, factor: float, absent=()) -> Table:
    """One paper table beside the workbench's values, each cell labelled with its agreement."""
    keys = [k for k in table.keys] + [c for c in table.descriptive]
    header = (*keys, "metric", "paper", "workbench median", "mean ± 95 % CI", "n", "diverged", "agreement")
    rows, classes = [], []
    for _, r in frame.iterrows():
        claim = r["unit"] == "claim"
        paper_value = ("stabilizes" if r["metric"] == "stabilized" else r["metric"]) if claim else shown(r["paper"])
        if bool(r.get("bold", False)) and not claim:
            paper_value += " (bold)"
        row = [str(r[k]) for k in keys] + [r["metric"], paper_value,
                                           "-" if claim else shown(r["median"]),
                                           "-" if claim else mean_ci_text(r["mean"], r["ci95"]),
                                           str(int(r["n"])), str(int(r["diverged"])), agreement_text(r, factor)]
        cls = AGREEMENT_CLASSES.get(r["agreement"], "")
        if claim and r["agreement"] == "diverged":
            cls = "claim-diverged"
        rows.append(tuple(row))
        classes.append(tuple([""] * (len(row) - 1) + [cls]))
    kind = ("the paper's simulation" if table.kind == "simulation" else
            "the paper's real-robot experiment, beside the workbench's simulation of "
            + ("the same setting" if table.same_setting else "the nearest setting it has"))
    part = f", {table.part}" if table.part else ""
    caption = f"Paper table `{table.label}`{part} ({kind}): {table.caption}"
    units = "; ".join(f"{m}: {u}" for m, u in table.units.items())
    lacking = (f"No run of the study has the column(s) {', '.join(absent)}: it does not simulate this setting, "
               "so every cell is without data. " if absent else "")
    note = lacking + (f"Units: {units}. " if units else "") + ("Agreement: within the 95 % CI of the workbench's mean, "
                                                     f"else within a factor {factor:g} of its median, else not.")
    return Table(caption=caption, header=header, rows=tuple(rows), classes=tuple(classes), note=note,
                 anchor=f"paper-{anchor(table.name)}")


def paper_table_facts(table) -> list:
    out = [Facts(tuple((c.what, f"{c.value} (tex line {c.tex_line})") for c in table.conditions))]
    if table.notes:
        out.append(Text("What the paper leaves open: " + " ".join(table.notes)))
    return out


# ---------------------------------------------------------------------------- own tables, figures
def csv_table_block(path: Path, caption: str, most_rows: int = 600) -> Table:
    """A study's own ``table_*.csv`` as a table (numbers to 4 digits; columns empty everywhere left out)."""
    import pandas as pd

    frame = pd.read_csv(path, keep_default_na=False, na_values=[""])
    frame = frame[[c for c in frame.columns if frame[c].notna().any()]]
    note = ""
    if len(frame) > most_rows:
        note = f"First {most_rows} of {len(frame)} rows; the whole table is {path.name} in the study's folder."
        frame = frame.head(most_rows)
    rows = tuple(tuple("" if (isinstance(v, float) and math.isnan(v)) else
                       (shown(v) if isinstance(v, float) else str(v)) for v in rec)
                 for rec in frame.itertuples(index=False))
    return Table(caption=caption, header=tuple(frame.columns), rows=rows, note=note)


def pick_figures(folders: dict, most: int = MOST_FIGURES) -> tuple[list, int]:
    """(paths to show, how many others there are) over a study's ``figures/`` folders."""
    found = []
    for folder in folders.values():
        fig_dir = folder / "figures"
        if fig_dir.is_dir():
            found += sorted(p for p in fig_dir.glob("*.png") if p.is_file())
    rank = {name: i for i, name in enumerate(FIGURE_ORDER)}
    ordered = sorted(found, key=lambda p: (rank.get(p.name, len(rank)), p.name.startswith("trajectory_"),
                                           str(p)))
    return ordered[:most], max(0, len(ordered) - most)


def findings_of(data: StudyData) -> list:
    """The study's ``findings(result)`` as (claim, holds, evidence, where) tuples."""
    if data.result is None:
        return []
    return [(f.claim, bool(f.holds), f.evidence, f.where) for f in data.study.findings(data.result)]


# ---------------------------------------------------------------------------- sections
def study_sections(data: StudyData, factor: float, quick: bool, out_rel: str, figure_dir: Path | None,
                   findings: list, compared_tables: list) -> list:
    """The sections of one study: what it ran, how to reproduce it and what it finds (level
    3), then one section per paper table beside the paper's values and one with its own
    tables and figures (level 4)."""
    study = data.study
    kind = study.kind
    title = f"{study.name}: {study.help}"
    sec = Section(title=title, anchor=f"study-{anchor(study.name)}", level=3)
    sec.blocks.append(Text(study.summary + (" (kind: reproduces the paper)" if kind == "paper"
                                            else " (kind: the workbench's own study, beyond the paper)")))
    quick_flag = " --quick" if quick else ""
    for sub, spec in data.specs.items():
        folder = data.folders[sub]
        if sub:
            sec.blocks.append(Text(f"Sweep `{sub}`:"))
        facts = conditions(spec) + [("seeds", seeds_text(spec)), ("commit", sweep_commit(folder))]
        sec.blocks.append(Facts(tuple(facts)))
    sec.blocks.append(Facts((("reproduce", f"`workbench study {study.name}{quick_flag} --out {out_rel}`"),
                             ("or", f"`workbench report{quick_flag} --only {study.name} --out DIR`"))))
    sec.blocks.append(Text("Findings (each statement evaluated on this run's numbers):"))
    sec.blocks.append(Findings(tuple(findings)))
    out = [sec]
    for table, frame, absent in compared_tables:
        part = f", {table.part}" if table.part else ""
        sub_sec = Section(title=f"{study.name}: paper table `{table.label}`{part}",
                          anchor=f"{sec.anchor}-{anchor(table.name)}", level=4)
        sub_sec.blocks.append(paper_table_block(table, frame, factor, absent))
        sub_sec.blocks += paper_table_facts(table)
        out.append(sub_sec)
    rest = Section(title=f"{study.name}: tables and figures", anchor=f"{sec.anchor}-figures", level=4)
    own = []
    for sub, folder in data.folders.items():
        found = sorted(folder.glob("table_*.csv"))
        # table_performance.csv is every sweep's; a study with a table of its own is shown by that one
        mine = [p for p in found if p.name != "table_performance.csv"]
        own += [(sub, p) for p in (mine or found)]
    if kind == "workbench" or not compared_tables:
        own += [(sub, p) for sub, folder in data.folders.items() for p in sorted(folder.glob("breakdown_*.csv"))]
        for sub, path in own:
            rest.blocks.append(csv_table_block(path, f"{path.name}{' (' + sub + ')' if sub else ''}"))
    paths, more = pick_figures(data.folders)
    for path in paths:
        rel = path.relative_to(data.root)
        link = f"figures/{study.name}/{'/'.join(rel.parts)}"
        if figure_dir is not None:
            target = figure_dir / study.name / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
        rest.blocks.append(Figure(path=path, caption=f"{study.name}: {path.stem.replace('_', ' ')}", link=link))
    if more:
        rest.blocks.append(Text(f"{more} more figures in `{out_rel}/figures/`."))
    if rest.blocks:
        out.append(rest)
    return out


def summary_table(all_compared: list, factor: float) -> Table:
    """One row per paper table: how many of its cells agree, and how."""
    paper = paper_module()
    rows, total = [], {k: 0 for k in SUMMARY_LABELS}
    for table, frame, *_ in all_compared:
        counts = paper.agreement_counts(frame)
        for k in SUMMARY_LABELS:
            total[k] += counts.get(k, 0)
        rows.append((f"{table.name}", f"`{table.label}`", table.study, table.kind, str(len(frame)),
                     *[str(counts.get(k, 0)) for k in SUMMARY_LABELS]))
    rows.append(("all", "", "", "", str(sum(len(c[1]) for c in all_compared)), *[str(total[k]) for k in SUMMARY_LABELS]))
    return Table(caption="Agreement with the paper, per paper table (cells)",
                 header=("paper table", "label", "study", "kind", "cells", *SUMMARY_HEADS), rows=tuple(rows),
                 note=f"within CI: the paper's value lies in the workbench's 95 % CI (two or more seeds); within "
                      f"factor: the workbench's median is within a factor {factor:g} of it; claim holds: the "
                      "paper states the team is stabilised and no run of the cell diverged.",
                 anchor="agreement-summary")


def drmpc_section(datas: list) -> Section | None:
    """DRMPC's convergence over every study that ran it: the fraction of solves that did not
    converge and the inner maximisation's ascent gap, from runs.csv (DRMPC's ``summary()``)."""
    import pandas as pd

    frames = []
    for d in datas:
        runs = d.runs()
        if runs.empty or "unconverged_fraction" not in runs:
            continue
        sel = runs[runs["controller"].astype(str).str.startswith("drmpc") & (runs["status"] != "error")]
        if len(sel):
            sel = sel.assign(study=d.study.name)
            frames.append(sel)
    if not frames:
        return None
    runs = pd.concat(frames, ignore_index=True)
    rows = []
    for key, g in runs.groupby(["study", "controller", "attack", "robots", "beta"], sort=False):
        num = {c: pd.to_numeric(g[c], errors="coerce") for c in (*DRMPC_COLUMNS, "compute_ms_median")}
        rows.append((*[str(k) for k in key], str(len(g)), str(int((g["status"] == "diverged").sum())),
                     shown(num["unconverged_fraction"].mean()), shown(num["unconverged_fraction"].max()),
                     shown(num["ascent_gap_median"].median()), shown(num["ascent_gap_max"].max()),
                     shown(num["compute_ms_median"].median())))
    sec = Section(title="DRMPC convergence (from the studies' runs)", anchor="drmpc-convergence")
    sec.blocks.append(Text("Every DRMPC run of the studies above: the fraction of its solves that did not converge "
                           "(mean and largest over the runs), the inner maximisation's ascent gap (median of the "
                           "runs' medians, largest of their maxima) and the median compute time per call. Taken from "
                           "runs.csv (DRMPC's per-run summary); no separate study."))
    findings = []
    for (study, attack, m), g in runs.groupby(["study", "attack", "robots"], sort=False):
        frac = pd.to_numeric(g["unconverged_fraction"], errors="coerce")
        worst = frac.max()
        findings.append(("DRMPC's min-max solves converge in every run (largest unconverged fraction 0)",
                         bool(worst == 0), f"largest unconverged fraction {shown(worst)} over {len(g)} runs",
                         f"{study}, {attack} attack, M = {m}"))
    findings += drmpc_speed_findings(runs)
    sec.blocks.append(Findings(tuple(findings)))
    sec.blocks.append(Table(caption="DRMPC solve quality",
                            header=("study", "controller", "attack", "M", "beta", "runs", "diverged",
                                    "unconverged mean", "unconverged max", "ascent gap median", "ascent gap max",
                                    "compute ms median"), rows=tuple(rows)))
    return sec


def drmpc_speed_findings(runs) -> list:
    """DRMPC converges at :data:`DRMPC_MS_PER_ROBOT` ms per robot: per (study, attack, M, beta),
    the median over the runs of their median wall time per call, divided by M, at most that.
    Wall time: a loaded machine raises it (the evidence says it is wall time)."""
    import pandas as pd

    cells = []
    for (study, attack, m, beta), g in runs.groupby(["study", "attack", "robots", "beta"], sort=False):
        per = (pd.to_numeric(g["compute_ms_median"], errors="coerce") / float(m)).median()
        if per == per:
            cells.append((f"{study}, {attack}, M = {m}, beta = {beta}", bool(per <= DRMPC_MS_PER_ROBOT),
                          f"{shown(per, 3)} ms"))
    out = []
    for holds in (True, False):
        sel = [(w, e) for w, h, e in cells if h == holds]
        if sel:
            out.append((f"DRMPC's min-max step takes at most {DRMPC_MS_PER_ROBOT:g} ms of wall time per robot "
                        "(median over the runs of the median call, / M; machine load raises it)", holds,
                        "; ".join(f"{w}: {e}" for w, e in sel), f"{len(sel)} of {len(cells)} cells"))
    return out


#: Columns of an lmi sweep CSV shown in the certificates section.
LMI_SHOWN = ("beta", "feasible", "inequality_holds", "min_eig_P", "mean_square_radius", "closed_loop_ok", "reason")


def certificates_section(files: list) -> Section | None:
    """The terminal-penalty certificates over beta (``workbench lmi`` sweeps the report ran)."""
    import pandas as pd

    if not files:
        return None
    sec = Section(title="Terminal-penalty certificates over beta (`workbench lmi`)", anchor="certificates")
    sec.blocks.append(Text("The mean-square terminal-penalty LMI solved at each beta (cvxpy + Clarabel) and checked "
                           "without trusting the solver (recomputed inequality, mean-square radius of the sampled "
                           "loop, a nonlinear closed-loop run). Made by the `workbench lmi` command given with each "
                           "table; no study."))
    for path, command in files:
        frame = pd.read_csv(path, keep_default_na=False, na_values=[""])
        frame = frame[[c for c in LMI_SHOWN if c in frame.columns]]
        rows = []
        for rec in frame.itertuples(index=False):
            cells = []
            for col, v in zip(frame.columns, rec):
                if col == "reason":
                    text = "" if (isinstance(v, float) and math.isnan(v)) else str(v)
                    cells.append(text if len(text) <= 90 else text[:87] + "...")
                elif isinstance(v, float):
                    cells.append("" if math.isnan(v) else shown(v))
                else:
                    cells.append(str(v))
            rows.append(tuple(cells))
        sec.blocks.append(Table(caption=f"{path.stem}: `{command}`", header=tuple(frame.columns), rows=tuple(rows)))
        found = certificate_findings(frame, path.stem)
        if found:
            sec.blocks.append(Findings(tuple(found)))
    return sec


def certified(frame):
    """Which rows of an lmi sweep hold a certificate: feasible, the inequality rechecked, and
    (where the column is there) the sampled loop mean-square stable (radius < 1)."""
    import pandas as pd

    ok = frame["feasible"].astype(str).eq("True") & frame["inequality_holds"].astype(str).eq("True")
    if "mean_square_radius" in frame.columns:
        ok &= pd.to_numeric(frame["mean_square_radius"], errors="coerce") < 1
    return ok


def certificate_findings(frame, stem: str) -> list:
    """The certificates section's statements over one ``lmi_<preset>_M<M>`` sweep:

    * a certificate exists at every beta of the sweep (the consistent preset's claim);
    * with the paper's weights (preset ``paper``) only beta = 0 is certified: beyond it the
      sampled min-max game has no value (docs/model.md).
    """
    if not {"feasible", "inequality_holds", "beta"} <= set(frame.columns):
        return []
    import re

    ok = certified(frame)
    betas = [float(b) for b in frame["beta"][ok]]
    text = f"certified at beta = {', '.join(shown(b) for b in betas) or 'none'} of {len(frame)} values"
    out = [("a certificate exists (feasible, inequality rechecked, sampled loop mean-square stable) at every beta "
            "of the sweep", bool(ok.all()), text, stem)]
    match = re.fullmatch(r"lmi_(.+)_M(\d+)", stem)
    if match and match.group(1) == "paper":
        out.append(("with the paper's weights only beta = 0 is certified (the sampled min-max game has no value "
                    "beyond it)", betas == [0.0], text, stem))
    return out
