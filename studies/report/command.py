"""``workbench report``: run or resume every study and write the reproduction report."""

from __future__ import annotations

import click

from workbench.errors import ConfigError

from studies.flags import parse_names

from . import ReportSettings, echo_findings, run_report, times_text


@click.command("report")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Report folder: index.html, report.md, the studies' folders under studies/.")
@click.option("--quick", is_flag=True, help="Every study's --quick version (one seed: agreement only within a factor).")
@click.option("--only", default=None, help="Comma list of studies (default: every study of the catalogue).")
@click.option("--workers", type=int, default=None, help="Local worker processes per study (default: number of cores).")
@click.option("--resume", is_flag=True, help="Finish the unfinished studies of an earlier report in --out.")
@click.option("--factor", type=float, default=2.0, show_default=True,
              help="A median within this factor of the paper's value agrees 'within a factor'.")
@click.option("--findings", type=click.Path(dir_okay=False), default=None,
              help="Also write the Markdown as this file in the docs/findings.md form (generated header, "
                   "figures named, not linked).")
@click.option("--force", is_flag=True, help="Replace a --findings file this command did not write.")
@click.option("--no-certificates", is_flag=True, help="Leave out the `workbench lmi` sweeps of the certificates section.")
@click.option("--quiet", is_flag=True, help="Plain log lines instead of progress bars.")
def report(out, quick, only, workers, resume, factor, findings, force, no_certificates, quiet):
    """Run (or resume) every named study and write the reproduction report: the paper's tables
    beside the workbench's, the workbench's own results, and each study's findings."""
    names = tuple(parse_names(only, "--only")) if only is not None else ()
    if only is not None and not names:
        raise ConfigError("--only", "give at least one study name")
    settings = ReportSettings(out=out, quick=quick, only=names, workers=workers, resume=resume, factor=factor,
                              findings=findings, certificates=not no_certificates, quiet=quiet)
    record = run_report(settings, force=force)
    counts = record.get("agreement", {})
    click.echo(f"report: {out}/index.html, {out}/report.md ({record.get('wall_seconds', 0):.0f} s)")
    click.echo("paper cells: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    echo_findings(record)
    text = times_text(record)
    if text:
        click.echo("\ntime (wall and CPU seconds; CPU includes the sweeps' worker processes):\n" + text)
