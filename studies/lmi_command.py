"""``workbench lmi``: synthesise the terminal penalty (eq. Lyapunov-equation) by LMI.

One beta writes a JSON file with P_i, K_s, K_a, Gamma_i, tau_P, the independent residuals,
``feasible`` and ``reason``; a range ``start:stop:step`` sweeps beta and writes a CSV with
columns beta, feasible, reason, min_eig_P, lmi_max_eig, solve_ms.  The exit code is 0 whenever
it ran (feasible or not) and 2 for bad input; everything is validated before anything is
written, and files are written atomically.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import replace

import click
import numpy as np

from workbench.errors import ConfigError

from . import options as O


def parse_range(text: str, field: str) -> list[float]:
    """A float ``"0.1"`` or an inclusive range ``"start:stop:step"`` -> the list of values
    (see :func:`studies.options.parse_values`; a comma list is accepted too)."""
    return list(O.parse_values(text, field))

def _lmi_options(func):
    """The shared problem options, with --beta taking a float or a range."""
    holder = O.problem_options(lambda **kw: None)
    params = [p for p in holder.__click_params__ if p.name != "beta"]
    func.__click_params__ = getattr(func, "__click_params__", []) + params
    return click.option("--beta", "beta_text", default=None,
                        help="beta in [0, 1], or a sweep start:stop:step (inclusive), e.g. 0:1:0.1.")(func)


@click.command()
@_lmi_options
@click.option("--structure", type=click.Choice(["block", "full"]), default="block", show_default=True,
              help="block: distributed certificate (block-diagonal P, graph-structured K); full: centralised.")
@click.option("--attacker", type=click.Choice(["worst", "fixed"]), default="worst", show_default=True,
              help="worst: the game's maximising K_a; fixed: the configured attack.gain (labelled, not worst case).")
@click.option("--margin", type=float, default=None, help="tau used inside the SDP (default 1e-2).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Output .json (one beta) or .csv (sweep).")
@click.option("--quiet", is_flag=True, help="No summary on stdout.")
def lmi(beta_text, structure, attacker, margin, out, quiet, config_path, **flags):
    """Synthesise P_i, K_s, K_a, Gamma_i, tau_P of the terminal-penalty inequality (LMI, cvxpy +
    CLARABEL) and check them independently of the solver."""
    from pathlib import Path

    from workbench import terminal_penalty as tp
    from workbench.io import atomic_write_json, atomic_write_text

    betas = None if beta_text is None else parse_range(beta_text, "--beta")
    if betas is not None and any(not 0.0 <= b <= 1.0 for b in betas):
        raise ConfigError("--beta", f"every beta must be in [0, 1], got {beta_text!r}")
    if margin is not None and not (math.isfinite(margin) and margin > 0):
        raise ConfigError("--margin", f"must be > 0, got {margin}")
    cfg = O.load_config(config_path, **flags)
    sweep = betas is not None and (len(betas) > 1 or ":" in beta_text)
    out_path = Path(out)
    want = ".csv" if sweep else ".json"
    if out_path.suffix.lower() != want:
        raise ConfigError("--out", f"must end in {want} for {'a sweep' if sweep else 'one beta'}, got {out}")
    parent = out_path.resolve().parent
    if not parent.is_dir():
        raise ConfigError("--out", f"folder {parent} does not exist")
    if out_path.is_dir():
        raise ConfigError("--out", f"{out_path} is a directory")
    base = cfg.problem
    problems = [base] if betas is None else [base.replace(attack=replace(base.attack, probability=b)) for b in betas]
    kw = {"structure": structure, "attacker": attacker, "margin": tp.MARGIN if margin is None else margin}

    results = [(p, tp.synthesise_problem(p, **kw)) for p in problems]
    if sweep:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["beta", "feasible", "reason", "min_eig_P", "lmi_max_eig", "solve_ms"])
        for b, (_, s) in zip(betas, results):
            w.writerow([f"{b:.12g}", s.feasible, s.reason, _num(s.residuals.get("min_eig_P")),
                        _num(s.residuals.get("lmi_max_eig")), f"{s.solve_ms:.4g}"])
        atomic_write_text(out_path, buf.getvalue())
        if not quiet:
            click.echo(f"lmi sweep: task {base.task.kind}, M = {base.robots}, preset {base.costs.preset}, "
                       f"{structure} structure, {results[0][1].attacker}")
            click.echo(f"{'beta':>6}  {'feasible':>8}  {'min eig P':>10}  {'lmi max eig':>11}  {'ms':>7}  reason")
            for b, (_, s) in zip(betas, results):
                click.echo(f"{b:6.3g}  {str(s.feasible):>8}  {_num(s.residuals.get('min_eig_P')):>10}  "
                           f"{_num(s.residuals.get('lmi_max_eig')):>11}  {s.solve_ms:7.0f}  {_short(s.reason)}")
            click.echo(f"-> {out_path}")
        return
    p, s = results[0]
    doc = {"command": "lmi", "task": p.task.kind, "robots": p.robots, "preset": p.costs.preset,
           "beta": p.beta, "structure": structure, "attacker": s.attacker, "margin": kw["margin"],
           "feasible": s.feasible, "reason": s.reason, "status": s.status, "solve_ms": s.solve_ms,
           "tau": s.tau, "P": s.P, "K_s": s.K_s, "K_a": s.K_a, "Gamma": s.Gamma, "residuals": s.residuals,
           "R_s": p.costs.R_s, "R_a": p.costs.R_a, "Q_block": p.costs.Q_block}
    if structure == "full" and s.P_global is not None:
        doc["P_global"] = s.P_global
        doc["K_s_global"] = s.K_s_global
    doc = _finite(doc)
    atomic_write_json(out_path, doc)
    if not quiet:
        r = s.residuals
        click.echo(f"lmi: task {p.task.kind}, M = {p.robots}, preset {p.costs.preset} (R_s = {tp._fmt(p.costs.R_s)}, "
                   f"R_a = {tp._fmt(p.costs.R_a)}), beta = {_betas(p.beta)}, {structure} structure, {s.attacker}")
        click.echo(f"  feasible: {s.feasible}   status: {s.status}   solve {s.solve_ms:.0f} ms")
        if s.reason:
            click.echo(f"  reason: {s.reason}")
        if r:
            click.echo(f"  tau_P {s.tau:.3g}   lambda_max(team LHS + tau D) {_num(r.get('lmi_max_eig'))}   "
                       f"lambda_max(sum Gamma) {_num(r.get('sum_gamma_max_eig'))}")
            click.echo(f"  min eig P {_num(r.get('min_eig_P'))}   min eig Q* {_num(r.get('min_eig_Qstar'))}   "
                       f"closed-loop abscissa {_num(r.get('spectral_abscissa'))}")
        click.echo(f"-> {out_path}")


def _num(v) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.6g}"


def _short(text: str, n: int = 70) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _betas(beta) -> str:
    b = np.unique(beta)
    return f"{b[0]:.3g}" if b.size == 1 else "[" + ", ".join(f"{x:.3g}" for x in beta) + "]"


def _finite(obj):
    """NaN -> None so that the JSON is standard."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
