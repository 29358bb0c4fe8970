"""``workbench study NAME``: run a study of the catalogue (:mod:`studies.catalogue`).

Each study is one module of the catalogue: its sweeps, its tables and figures, its help line
and its findings.  :func:`run_study` runs its sweeps into ``results/NAME`` (or ``--out``),
writes the study's tables (each ``table_*.csv`` with a ``.md`` and a ``.tex``,
:func:`studies.tables.write_companions`) and figures (every study also draws the comparison
figures of ``workbench plot``, :func:`studies.catalogue.base.sweep_figures`), records
``study.json`` and prints the summary and the study's findings.

Measurement window: the paper's studies integrate the IAE from t = 0, as the paper's
eq. assess_control_performance does (``metrics.iae_start = 0``); ``--iae-start`` changes it,
and every sweep manifest and ``study.json`` record it.
"""

from __future__ import annotations

from pathlib import Path

import click

from workbench import config as wb_config
from workbench.errors import ConfigError
from workbench.io import atomic_write_json, record_files

from . import catalogue, tables
from .catalogue import STUDIES, StudyResult
from .catalogue.base import resolve as resolve_study
from .sweep import ATTACKS, parse_values, plan, run_sweep, store, strict_json, validate
from .sweep import iae_start as sweep_iae_start


def resolve(name: str, **adjustments) -> dict:
    """The sweeps of study ``name`` with the command's adjustments
    (:func:`studies.catalogue.base.resolve`); an unknown name is a ConfigError naming ``study``."""
    return resolve_study(catalogue.get(name), **adjustments)


def run_study(name: str, out=None, *, seeds: int | None = None, quick: bool = False, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False, quiet: bool = False, progress: bool = True,
              controllers: str | None = None, attack: str | None = None, iae_start: float | None = None,
              config: dict | None = None, draw: bool = True, ratios: tuple | None = None) -> StudyResult:
    """Run study ``name`` into ``out`` (default ``results/NAME``); ``draw=False`` skips the figures.

    Every sweep and every folder is checked before any sweep writes.  A sweep already finished
    in its folder keeps its tables and figures; ``StudyResult.written`` lists the tables and
    figures written for the others."""
    study = catalogue.get(name)
    specs = resolve_study(study, seeds=seeds, quick=quick, controllers=controllers, attack=attack,
                          iae_start=iae_start, config=config, ratios=ratios)
    for spec in specs.values():
        validate(spec, plan(spec))
    root = Path(out) if out is not None else Path("results") / name
    store.check_study_folder(root, tuple(specs), resume)   # a study never writes into a foreign folder
    for sub, spec in specs.items():
        store.prepare(spec, root / sub if sub else root, resume)
    sweeps, written = {}, {}
    for sub, spec in specs.items():
        res = sweeps[sub] = run_sweep(spec, root / sub if sub else root, workers=workers, scheduler=scheduler,
                                      resume=resume, quiet=quiet, progress=progress, command=f"study {name}")
        if res.finished_before:  # already finished here: its tables and figures stand
            continue
        paths = list(study.tables(res.out, spec))
        for table in sorted(res.out.glob("table_*.csv")):
            paths += tables.write_companions(table)
        if draw:
            paths += (study.quick_figures if quick and study.quick_figures is not None else study.figures)(res.out, spec)
        record_files(res.out, paths)   # the sweep's manifest lists them: its --force puts them aside
        written[sub] = paths
    result = StudyResult(name=name, root=root, folders={sub: res.out for sub, res in sweeps.items()}, specs=specs,
                         quick=quick, sweeps=sweeps, written=written)
    if all(res.finished_before for res in sweeps.values()) and (root / "study.json").is_file():
        return result
    record = {"study": name, "summary": study.summary, "quick": quick,
              "iae_start": {sub or ".": sweep_iae_start(spec) for sub, spec in specs.items()},
              "sweeps": {sub or ".": spec.to_dict() for sub, spec in specs.items()},
              **study.record(result)}
    atomic_write_json(root / "study.json", strict_json(record))
    return result


def _quick_text() -> str:
    """The studies' own ``--quick`` seeds, team sizes and betas, for the help (studies that share them joined)."""
    texts: dict = {}
    for s in STUDIES.values():
        parts = ([f"{s.quick['seeds']} seeds"] if "seeds" in s.quick else []) + \
            ([f"M = {', '.join(map(str, s.quick['robots']))}"] if "robots" in s.quick else []) + \
            ([f"beta = {', '.join(f'{b:g}' for b in s.quick['betas'])}"] if "betas" in s.quick else [])
        if parts:
            texts.setdefault(", ".join(parts), []).append(s.name)
    return "; ".join(f"{' and '.join(names)}: {text}" for text, names in texts.items())


def _ratio_default() -> str:
    return "; ".join(f"{s.name}: {','.join(f'{r:g}' for r in s.ratios)}" for s in STUDIES.values() if s.ratios)


@click.command("study")
@click.argument("name", metavar="NAME", type=click.Choice(list(STUDIES)))
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output folder (default results/NAME).")
@click.option("--seeds", type=int, default=None, help="Seeds per cell (default: the study's).")
@click.option("--workers", type=int, default=None, help="Local worker processes (default: number of cores).")
@click.option("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT.")
@click.option("--quick", is_flag=True, help="Short version: t_sim = 10 s, first and last beta, smaller teams, one seed "
              f"({_quick_text()}).")
@click.option("--controllers", default=None, help="Replace the study's controllers (comma list).")
@click.option("--attack", default=None,
              help=f"Replace the study's attack models (comma list of {', '.join(ATTACKS)}).")
@click.option("--iae-start", type=float, default=None,
              help="Lower limit of the IAE integral [s] (default: the study's, 0 as in the paper).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML file: [controller.NAME] options of the study's controllers (not of the learned "
                   "attacker's trainer) and problem settings (costs, timing, ...).")
@click.option("--ratios", default=None,
              help="A study over attack authority: attack bound / defence bound values, comma list or "
                   f"start:stop:step, each > 0 (default {_ratio_default()}).")
@click.option("--resume", is_flag=True, help="Run only missing cells.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of a progress bar.")
def study(name, out, seeds, workers, scheduler, quick, controllers, attack, iae_start, config_path, ratios, resume, quiet):
    """Run the named study NAME: its runs, CSV tables (each with a .md and a .tex) and PNG figures."""
    if seeds is not None and seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {seeds}")
    config = wb_config.read_toml(config_path) if config_path is not None else None
    if ratios is not None:
        ratios = parse_values(ratios, "--ratios")
    result = run_study(name, out, seeds=seeds, quick=quick, workers=workers, scheduler=scheduler, resume=resume,
                       quiet=quiet, controllers=controllers, attack=attack, iae_start=iae_start, config=config,
                       ratios=ratios)
    entry = STUDIES[name]
    for sub, res in result.sweeps.items():
        click.echo(f"\n{name}{' / ' + sub if sub else ''}: {len(res.rows)} runs "
                   f"({res.counts['ok']} ok, {res.counts['diverged']} diverged, {res.counts['error']} error) -> {res.out}")
        click.echo(entry.summary_text(res.out))
    found = entry.findings(result)
    if found:
        click.echo("\nfindings:\n" + "\n".join(f"  {f.line()}" for f in found))


study.help = (study.help + "\n\n\b\nSTUDIES\n"
              + "\n".join(f"  {name:<20}{s.help}" for name, s in STUDIES.items()))
