"""``workbench lmi``: synthesise and check the terminal penalty by LMI.

One beta writes a JSON file with P_i, K_s, K_a, Gamma_i (continuous only), tau_P, the
recomputed residuals, the sampled-plant checks (``mean_square_radius``, ``mc_decay_rate`` and
its interval, ``closed_loop_*``), ``inequality_holds``, ``feasible`` and ``reason``; a range
``start:stop:step`` sweeps beta and writes a CSV with one row per beta (:data:`CSV_COLUMNS`).
``--formulation mean-square`` (default) certifies the sampled plant; ``continuous`` is the
paper's inequality.  The exit code is 0 whenever it ran (feasible or not) and 2 for bad input;
everything is validated before anything is written, files are written atomically, and the
JSON is strict (non-finite numbers are written as null).  A sweep has at most
:data:`studies.flags.MAX_LMI_POINTS` betas and shows a progress bar on stderr (not with
``--quiet``).  An existing ``--out`` is replaced only if an earlier ``workbench lmi`` wrote it
(a JSON file whose ``command`` is ``lmi``, or a CSV with :data:`CSV_COLUMNS` as its header),
or with ``--force``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import replace

import click
import numpy as np

from workbench import terminal_penalty as tp
from workbench import validation as V
from workbench.certificates.diagnosis import fmt
from workbench.errors import ConfigError
from workbench.io import atomic_write_text, dumps
from workbench.io import strict_json as strict  # noqa: F401  (the name this module exported before)
from workbench.terminal_penalty import MARGIN, P_MAX

from . import flags as O, outputs as Out

#: Columns of the sweep CSV, in order.
CSV_COLUMNS = ("beta", "formulation", "structure", "route", "feasible", "inequality_holds", "reason", "min_eig_P",
               "lmi_max_eig", "tau", "mean_square_radius", "mc_decay_rate", "mc_decay_low", "mc_decay_high",
               "closed_loop_ok", "closed_loop_rate", "solve_ms", "margin", "p_max")


#: Team size from which lmi prints a time and memory estimate (decomposed route).
ESTIMATE_FROM = 100
#: Cost of the decomposed route per robot, for the estimate only (docs/measurements.md section 4).
SECONDS_PER_ROBOT = 0.06
MIB_PER_ROBOT = 1.2


def parse_range(text: str, field: str) -> list[float]:
    """A float ``"0.1"`` or an inclusive range ``"start:stop:step"`` -> the list of values
    (see :func:`studies.flags.parse_values`; a comma list is accepted too)."""
    return list(O.parse_values(text, field, max_values=O.MAX_LMI_POINTS))


def _lmi_options(func):
    """The shared problem options, with --beta taking a float or a range."""
    holder = O.problem_options(lambda **kw: None)
    params = [p for p in holder.__click_params__ if p.name != "beta"]
    func.__click_params__ = getattr(func, "__click_params__", []) + params
    return click.option("--beta", "beta_text", default=None,
                        help="beta in [0, 1], or a sweep start:stop:step (inclusive), e.g. 0:1:0.1.")(func)


@click.command()
@_lmi_options
@click.option("--formulation", type=O.NameChoice(["mean-square", "continuous"]), default="mean-square",
              show_default=True,
              help="mean-square: the sampled plant (beta_t held over each step, worst-case attacker); "
                   "continuous: the paper's inequality (attack replaced by its mean).")
@click.option("--structure", type=O.NameChoice(["block", "full"]), default="block", show_default=True,
              help="block: distributed certificate (block-diagonal P, graph-structured K); full: centralised.")
@click.option("--attacker", type=O.NameChoice(["worst", "fixed"]), default="worst", show_default=True,
              help="worst: the worst case over every attack; fixed: the configured attack.gain (labelled, not worst case).")
@click.option("--route", type=O.NameChoice(["auto", "direct", "decomposed"]), default="auto", show_default=True,
              help="direct: one SDP; decomposed: chordal decomposition checked on the full team (block, mean-square, "
                   "worst case; large teams); auto: direct up to 20 robots.")
@click.option("--margin", type=float, default=None, help=f"tau used inside the SDP (default {MARGIN:g}).")
@click.option("--p-max", "p_max", type=float, default=None,
              help=f"Bound P_i <= p_max I of the SDP (default: [costs] terminal_bound of --config, {P_MAX:g}); "
                   "lambda_max(P) grows with the team, a 1000-robot ring needs 1.17e4.")
@click.option("--out", required=True, help="Output .json (one beta) or .csv (sweep).")
@click.option("--quiet", is_flag=True, help="No summary on stdout and no progress bar.")
def lmi(beta_text, formulation, structure, attacker, route, margin, p_max, out, quiet, config_path, **flags):
    """Synthesise P_i, K_s, K_a of the terminal-penalty condition (LMI, cvxpy + Clarabel) and check
    them without trusting the solver (recomputed inequality, mean-square radius of the sampled
    loop, Monte Carlo, a nonlinear closed-loop run)."""
    betas = None if beta_text is None else [V.probability("--beta", b) for b in parse_range(beta_text, "--beta")]
    if margin is not None and not (math.isfinite(margin) and margin > 0):
        raise ConfigError("--margin", f"must be > 0, got {margin}")
    if p_max is not None and not (math.isfinite(p_max) and p_max > 0):
        raise ConfigError("--p-max", f"must be a finite number > 0, got {p_max}")
    cfg = O.load_config(config_path, **flags)
    sweep = betas is not None and (len(betas) > 1 or ":" in beta_text)
    want = ".csv" if sweep else ".json"
    if not str(out).lower().endswith(want):
        raise ConfigError("--out", f"must end in {want} for {'a sweep' if sweep else 'one beta'}, got {O.clip(str(out))}")
    ours = Out.first_line_is(",".join(CSV_COLUMNS)) if sweep else Out.json_written_by("lmi")
    out_path = Out.check_out_file(out, want, "--out", ours=ours, inputs=O.input_files(cfg, config_path))
    base = cfg.problem
    route = tp.resolve_route(base.robots, structure=structure, formulation=formulation, attacker=attacker, route=route)
    problems = [base] if betas is None else [base.replace(attack=replace(base.attack, probability=b)) for b in betas]
    kw = {"formulation": formulation, "structure": structure, "attacker": attacker, "route": route,
          "margin": tp.MARGIN if margin is None else margin,
          "p_max": base.costs.terminal_bound if p_max is None else p_max}

    if route == "decomposed" and base.robots >= ESTIMATE_FROM and not quiet:
        # linear in M from the measurements in docs/measurements.md (chain / paper graph, 2 cores)
        per_point = base.robots * SECONDS_PER_ROBOT
        click.echo(f"note: {len(problems)} x {base.robots} robots on the decomposed route: about "
                   f"{len(problems) * per_point:.0f} s and {base.robots * MIB_PER_ROBOT / 1024:.1f} GB (chain or "
                   f"paper graph, on an idle machine; a ring about 1.3x the time)", err=True)
    if len(problems) > 1 and not quiet:
        from tqdm import tqdm

        points = tqdm(problems, desc=f"lmi M={base.robots}", unit="beta", dynamic_ncols=True, file=click.get_text_stream("stderr"))
    else:
        points = problems
    results = [(p, tp.synthesise_problem(p, **kw)) for p in points]
    if sweep:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        for b, (_, s) in zip(betas, results):
            w.writerow([_cell(v) for v in _row(b, s) + [kw["margin"], kw["p_max"]]])
        atomic_write_text(out_path, buf.getvalue())
        if not quiet:
            _echo_sweep(base, betas, results, out_path, formulation=formulation, structure=structure, route=route)
        return
    p, s = results[0]
    doc = {"command": "lmi", "robot": p.robot_kind, "task": p.task.kind, "robots": p.robots, "preset": p.costs.preset,
           "beta": p.beta, "formulation": formulation, "structure": structure, "route": route, "attacker": s.attacker,
           "margin": kw["margin"], "p_max": kw["p_max"], "step": p.timing.control_interval, "feasible": s.feasible,
           "inequality_holds": s.inequality_holds, "reason": s.reason, "status": s.status, "solve_ms": s.solve_ms,
           "tau": s.tau, "P": s.P, "K_s": s.K_s, "K_a": s.K_a, "Gamma": s.Gamma, "residuals": s.residuals,
           "checks": s.checks, "R_s": p.costs.R_s, "R_a": p.costs.R_a, "Q_block": p.costs.Q_block}
    if structure == "full" and s.P_global is not None:
        doc["P_global"] = s.P_global
        doc["K_s_global"] = s.K_s_global
    atomic_write_text(out_path, dumps(doc) + "\n")
    if not quiet:
        _echo_one(p, s, out_path, formulation=formulation, structure=structure, route=route)


def _echo_sweep(base, betas, results, out_path, *, formulation, structure, route) -> None:
    """The sweep's summary table on stdout."""
    click.echo(f"lmi sweep: task {base.task.kind}, M = {base.robots}, preset {base.costs.preset}, "
               f"{formulation} formulation, {structure} structure, {route} route, {results[0][1].attacker}")
    click.echo(f"{'beta':>6}  {'feasible':>8}  {'holds':>5}  {'rho_ms':>8}  {'min eig P':>10}  {'ms':>7}  reason")
    for b, (_, s) in zip(betas, results):
        click.echo(f"{b:6.3g}  {str(s.feasible):>8}  {str(s.inequality_holds):>5}  "
                   f"{_num(s.checks.get('mean_square_radius')):>8}  {_num(s.residuals.get('min_eig_P')):>10}  "
                   f"{s.solve_ms:7.0f}  {_short(s.reason)}")
    click.echo(f"-> {out_path}")


def _echo_one(p, s, out_path, *, formulation, structure, route) -> None:
    """The one-beta summary on stdout."""
    r, c = s.residuals, s.checks
    click.echo(f"lmi: task {p.task.kind}, M = {p.robots}, preset {p.costs.preset} (R_s = {fmt(p.costs.R_s)}, "
               f"R_a = {fmt(p.costs.R_a)}), beta = {_betas(p.beta)}, {formulation} formulation, "
               f"{structure} structure, {route} route, {s.attacker}")
    click.echo(f"  feasible: {s.feasible}   inequality holds: {s.inequality_holds}   status: {s.status}   "
               f"solve {s.solve_ms:.0f} ms")
    if s.reason:
        click.echo(f"  reason: {s.reason}")
    if r:
        click.echo(f"  tau_P {s.tau:.3g}   lambda_max(inequality) {_num(r.get('lmi_max_eig'))}   "
                   f"min eig P {_num(r.get('min_eig_P'))}")
    if c:
        click.echo(f"  sampled loop: mean-square radius {_num(c.get('mean_square_radius'))}   Monte Carlo "
                   f"{_num(c.get('mc_decay_rate'))} [{_num(c.get('mc_decay_low'))}, {_num(c.get('mc_decay_high'))}]"
                   f"   closed loop {_num(c.get('closed_loop_rate'))} per step (ok: {c.get('closed_loop_ok')})")
    click.echo(f"-> {out_path}")


def _row(beta, s) -> list:
    r, c = s.residuals, s.checks
    return [beta, s.formulation, s.structure, s.residuals.get("route", "direct"), s.feasible, s.inequality_holds, s.reason, r.get("min_eig_P"),
            r.get("lmi_max_eig"), s.tau, c.get("mean_square_radius"), c.get("mc_decay_rate"), c.get("mc_decay_low"),
            c.get("mc_decay_high"), c.get("closed_loop_ok"), c.get("closed_loop_rate"), s.solve_ms]


def _cell(v) -> str:
    """A CSV cell: booleans as True/False, floats to 12 significant digits, missing or non-finite empty."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating, int, np.integer)):
        v = float(v)
        return f"{v:.12g}" if math.isfinite(v) else ""
    return str(v)


def _num(v) -> str:
    return "" if v is None or isinstance(v, (bool, np.bool_)) or not np.isfinite(v) else f"{v:.6g}"


def _short(text: str, n: int = 70) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _betas(beta) -> str:
    b = np.unique(beta)
    return f"{b[0]:.3g}" if b.size == 1 else "[" + ", ".join(f"{x:.3g}" for x in beta) + "]"
