r"""Table layouts of a sweep, built from its rows (one dict per run, in canonical order).

``table_performance.csv``: the paper's table of IAE, ITAE and J_c ("Criterion for the
assessment of the distributed control performance"): one row per (attack, beta, controller)
(and per ``attack_bound``, a column then, when the sweep has several),
for every team size M the columns ``IAE_mean_M{M}``, ``IAE_ci95_M{M}``, ``IAE_median_M{M}``,
the same for ``ITAE`` and ``Jc``, ``n_M{M}`` (runs averaged) and ``diverged_M{M}`` (diverged
runs among them); when the table shows DRMPC (a controller label starting with ``drmpc``, or any
run reporting it) also ``unconverged_fraction_mean_M{M}``, the mean over seeds of the fraction
of DRMPC's solves that did not converge (0..1; DRMPC's ``summary()``).  One diverged seed makes
a mean ``inf``: the median and the diverged count say how much of the row that is.

``table_learning_ablation.csv`` (:func:`ablation_table`): one row per (controller, init,
critic, attack, beta, robots) (``critic``: runs.csv's column, ``value`` or ``costate``, empty for
controllers without one), then mean, 95 % CI and median of IAE, ITAE, J_c and of each weight
drift (``drift_actor``, ``drift_critic``, ``drift_attacker``; over the runs with a finite drift,
empty where a controller has none), then ``n`` and ``diverged``.

The mean and the half-width of the 95 % confidence interval over the n seeds are

.. math::

    \bar y = \frac1n \sum_s y_s, \qquad
    h = t_{0.975,\,n-1}\, \frac{s_y}{\sqrt n}, \qquad
    s_y^2 = \frac{1}{n-1} \sum_s (y_s - \bar y)^2

(Student t interval, scipy.stats.t).  A group with a diverged run (metric ``inf``) has mean
``inf`` and no interval; a single seed has no interval either (empty cell).  Runs whose
status is ``error`` are left out of every statistic.

``compute_time.csv``: the paper's computation-time table: one row per (attack, robots, beta)
(and ``attack_bound`` when the sweep has several),
one column per controller holding the mean over seeds of the per-run median compute time per
controller call [ms]; a controller not run at that size (DRMPC at 100 robots) is empty.  A
DRMPC column is followed by ``<label>_unconverged_fraction`` (mean over seeds).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from workbench.io import atomic_write_text

METRICS = ("IAE", "ITAE", "Jc")
DRIFTS = ("drift_actor", "drift_critic", "drift_attacker")
#: Statistics of every metric column, in order.
STATS = ("mean", "ci95", "median")


def mean_ci(values, level: float = 0.95) -> tuple[float, float, int]:
    """Mean, half-width of the ``level`` Student-t confidence interval, and count.

    Non-finite values make the mean ``inf`` (``nan`` if any is ``nan``) and the interval
    ``nan``; fewer than two values give a ``nan`` interval.
    """
    from scipy import stats

    y = np.asarray([v for v in values], float)
    n = len(y)
    if n == 0:
        return math.nan, math.nan, 0
    if not np.isfinite(y).all():
        return (math.nan if np.isnan(y).any() else math.inf), math.nan, n
    mean = float(y.mean())
    if n < 2:
        return mean, math.nan, n
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * y.std(ddof=1) / math.sqrt(n))
    return mean, half, n


def median(values) -> float:
    """Median of the values (inf-aware; NaN when there are none)."""
    y = np.asarray([v for v in values], float)
    if len(y) == 0 or np.isnan(y).any():
        return math.nan
    return float(np.median(y))


def _number(v) -> float:
    """A runs.csv cell as a float: empty or missing -> NaN."""
    if v is None or (isinstance(v, str) and not v.strip()):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _stats(values) -> dict:
    """{"mean", "ci95", "median"} of the values (see :func:`mean_ci`)."""
    mean, half, _ = mean_ci(values)
    return {"mean": mean, "ci95": half, "median": median(values)}


def shows_drmpc(rows: list[dict]) -> bool:
    """Whether a table of these rows shows DRMPC (so it must show unconverged_fraction)."""
    return any(str(r["controller"]).startswith("drmpc") or np.isfinite(_number(r.get("unconverged_fraction")))
               for r in rows)


def _ordered(values):
    """Unique values in first-seen order."""
    out = []
    for v in values:
        if v not in out:
            out.append(v)
    return out


def performance_table(rows: list[dict]):
    """The IAE / ITAE / J_c table (see the module docstring) as a pandas DataFrame."""
    import pandas as pd

    attacks = _ordered(r["attack"] for r in rows)
    betas = _ordered(r["beta"] for r in rows)
    controllers = _ordered(r["controller"] for r in rows)
    robots = _ordered(r["robots"] for r in rows)
    bounds = _ordered(r.get("attack_bound") for r in rows)
    drmpc = shows_drmpc(rows)
    out = []
    for attack in attacks:
        for bound in bounds:
            for beta in betas:
                for ctrl in controllers:
                    sel = [r for r in rows if r["attack"] == attack and r.get("attack_bound") == bound
                           and r["beta"] == beta and r["controller"] == ctrl]
                    if sel:
                        out.append(_performance_line(sel, robots, drmpc, attack, bound if len(bounds) > 1 else None,
                                                     beta, ctrl))
    return pd.DataFrame(out)


def _performance_line(sel, robots, drmpc, attack, bound, beta, ctrl) -> dict:
    line = {"attack": attack, "beta": beta, "controller": ctrl}
    if bound is not None:  # a sweep over attack bounds: one row per bound
        line = {"attack": attack, "attack_bound": bound, "beta": beta, "controller": ctrl}
    for m in robots:
        ok = [r for r in sel if r["robots"] == m and r["status"] != "error"]
        for metric in METRICS:
            for stat, value in _stats([r[metric] for r in ok]).items():
                line[f"{metric}_{stat}_M{m}"] = value
        line[f"n_M{m}"] = len(ok)
        line[f"diverged_M{m}"] = sum(r["status"] == "diverged" for r in ok)
        if drmpc:
            vals = [_number(r.get("unconverged_fraction")) for r in ok]
            vals = [v for v in vals if np.isfinite(v)]
            line[f"unconverged_fraction_mean_M{m}"] = float(np.mean(vals)) if vals else math.nan
    return line


def ablation_table(rows: list[dict], labels: dict | None = None):
    """The learning-ablation table (module docstring) as a pandas DataFrame.

    ``labels`` maps a runs.csv controller label to its (controller, init) pair (the study's
    labels are ``<backend>-<init>``); a label not in it is split at its last ``-``, or kept
    whole with the init of its runs (runs.csv ``init`` column).  Rows are grouped by the runs'
    ``critic`` too (value and costate learners of one label never share a row).
    """
    import pandas as pd

    labels = labels or {}

    def split(row):
        lab = row["controller"]
        if lab in labels:
            return labels[lab]
        init = row.get("init") or ""
        return (lab[: -len(init) - 1], init) if init and lab.endswith("-" + init) else (lab, init)

    def critic(row):
        value = row.get("critic")
        return value if isinstance(value, str) else ""   # NaN / None: a controller without a critic

    keys = _ordered((*split(r), critic(r), r["attack"], r["beta"], r["robots"]) for r in rows)
    out = []
    for ctrl, init, crit, attack, beta, m in keys:
        sel = [r for r in rows if (*split(r), critic(r), r["attack"], r["beta"], r["robots"])
               == (ctrl, init, crit, attack, beta, m) and r["status"] != "error"]
        line = {"controller": ctrl, "init": init, "critic": crit, "attack": attack, "beta": beta, "robots": m}
        for metric in METRICS:
            for stat, value in _stats([r[metric] for r in sel]).items():
                line[f"{metric}_{stat}"] = value
        for metric in DRIFTS:
            # over the runs that report a finite drift (a weight that became NaN has none)
            vals = [v for v in (_number(r.get(metric)) for r in sel) if np.isfinite(v)]
            for stat, value in (_stats(vals) if vals else dict.fromkeys(STATS, math.nan)).items():
                line[f"{metric}_{stat}"] = value
        line["n"] = len(sel)
        line["diverged"] = sum(r["status"] == "diverged" for r in sel)
        out.append(line)
    return pd.DataFrame(out)


def compute_time_table(rows: list[dict]):
    """The computation-time table (see the module docstring) as a pandas DataFrame."""
    import pandas as pd

    controllers = _ordered(r["controller"] for r in rows)
    drmpc = {c for c in controllers if shows_drmpc([r for r in rows if r["controller"] == c])}
    keys = _ordered((r["attack"], r.get("attack_bound"), r["robots"], r["beta"]) for r in rows)
    several = len({k[1] for k in keys}) > 1
    out = []
    for attack, bound, m, beta in keys:
        line = {"attack": attack, "robots": m, "beta": beta}
        if several:
            line = {"attack": attack, "attack_bound": bound, "robots": m, "beta": beta}
        for ctrl in controllers:
            sel = [r for r in rows if (r["attack"], r.get("attack_bound"), r["robots"], r["beta"], r["controller"])
                   == (attack, bound, m, beta, ctrl) and r["status"] != "error"]
            line[ctrl] = float(np.mean([r["compute_ms_median"] for r in sel])) if sel else math.nan
            if ctrl in drmpc:
                vals = [v for v in (_number(r.get("unconverged_fraction")) for r in sel) if np.isfinite(v)]
                line[f"{ctrl}_unconverged_fraction"] = float(np.mean(vals)) if vals else math.nan
        out.append(line)
    return pd.DataFrame(out)


def to_csv_text(frame) -> str:
    """Deterministic CSV text: ``%.9g`` floats, empty cells for NaN."""
    return frame.to_csv(index=False, float_format="%.9g", na_rep="")


# ---------------------------------------------------------------------------- adversarial tables
#: Attack names of the adversarial tables: the sweep's ``learned`` is the attacker trained
#: alongside DSLC and transferred to every defender.
ATTACK_NAMES = {"learned": "dslc-learned"}
#: Attacks transferred from elsewhere (not trained against the defender they meet).
TRANSFERRED = ("linear", "dslc-learned")
BEST_RESPONSE = "best-response"
#: Breakdown: the median IAE exceeds this multiple of the unattacked median ...
BREAKDOWN_FACTOR = 10.0
#: ... or at least this fraction of the runs diverge.
BREAKDOWN_DIVERGED = 0.5


def _metric_lines(sel: list[dict], line: dict, drmpc: bool) -> dict:
    """``line`` with mean / CI / median of IAE and J_c over ``sel``, n, diverged and (DRMPC)
    the mean unconverged fraction."""
    for metric in ("IAE", "Jc"):
        for stat, value in _stats([r[metric] for r in sel]).items():
            line[f"{metric}_{stat}"] = value
    line["n"] = len(sel)
    line["diverged"] = sum(r["status"] == "diverged" for r in sel)
    if drmpc:
        vals = [v for v in (_number(r.get("unconverged_fraction")) for r in sel) if np.isfinite(v)]
        line["unconverged_fraction"] = float(np.mean(vals)) if vals else math.nan
    return line


def damage(line: dict) -> tuple:
    """Sort key of an attack's damage on a table line: the mean IAE (inf when a run diverged),
    then the diverged count, then the median IAE (which orders attacks whose means are inf)."""
    def num(v):
        v = _number(v)
        return -math.inf if math.isnan(v) else v

    return (num(line.get("IAE_mean")), int(line.get("diverged") or 0), num(line.get("IAE_median")))


def paired_difference(first: list[dict], second: list[dict]) -> dict:
    """IAE of ``first`` minus IAE of ``second``, paired by seed (common random numbers).

    The runs of the two attacks are matched by their ``seed`` (runs whose status is ``error``
    and seeds missing from either side are left out). Per seed d_s = IAE_1 - IAE_2, with a
    diverged run's IAE inf: two diverged runs tie (d_s = 0), one diverged run makes d_s = +-inf.
    Returns ``mean``, ``ci95`` (the Student t half-width of :func:`mean_ci` on the d_s; NaN with
    one seed or an infinite d_s), ``n`` and ``below``: the difference lies below 0, i.e. the
    upper end of its 95 % interval is below 0; with one seed, d_1 < 0; when some d_s is
    infinite (no interval), every d_s < 0.
    """
    def by_seed(rows):
        return {r["seed"]: _number(r["IAE"]) for r in rows if r.get("status") != "error"}

    a, b = by_seed(first), by_seed(second)
    d = []
    for seed in sorted(set(a) & set(b)):
        x, y = a[seed], b[seed]
        d.append(0.0 if math.isinf(x) and math.isinf(y) and x == y else x - y)
    d = np.asarray(d, float)
    if d.size == 0 or np.isnan(d).any():
        return {"mean": math.nan, "ci95": math.nan, "n": int(d.size), "below": False}
    if not np.isfinite(d).all():
        return {"mean": float(d.mean()) if not (np.isposinf(d).any() and np.isneginf(d).any()) else math.nan,
                "ci95": math.nan, "n": int(d.size), "below": bool((d < 0).all())}
    mean, half, n = mean_ci(d)
    below = bool(d[0] < 0) if n == 1 else bool(mean + half < 0)
    return {"mean": mean, "ci95": half, "n": n, "below": below}


def margin_column(attack: str) -> str:
    """The column of the best response's paired margin over a transferred ``attack``."""
    return "margin_" + attack.replace("-", "_")


def exploitability_table(rows: list[dict], responses: dict | None = None):
    """``table_exploitability.csv`` as a pandas DataFrame.

    One row per (defender, attack, beta, robots), attacks named ``none``, ``linear``,
    ``dslc-learned`` (the sweep's ``learned``) and ``best-response``; columns ``IAE_*`` and
    ``Jc_*`` (mean, 95 % CI, median over the seeds), ``n``, ``diverged``, with DRMPC
    ``unconverged_fraction``; then, repeated on every row of the (defender, beta, robots) group:

    * ``worst_attack``: the attack doing most :func:`damage`;
    * ``exploitability``: IAE_mean under the worst attack minus IAE_mean unattacked, with
      ``exploitability_ci95`` = sqrt(h_worst^2 + h_none^2), the half-width of the difference's
      95 % interval when the two are treated as independent (the attacks' runs have their own
      draws); ``exploitability_median`` the same with medians, finite when a mean is inf;
    * ``margin_linear``, ``margin_dslc_learned`` (and their ``_ci95``): the best response's
      IAE minus that transferred attack's, paired by seed (:func:`paired_difference`: the
      attacks of a defender are scored on the same draws, a sweep with ``paired_attacks``);
      ``best_response_margin`` and ``best_response_margin_ci95``: the same against the most
      damaging transferred attack;
      ``best_response_weaker``: for some transferred attack the paired difference lies below 0
      (its 95 % interval; with one seed, the difference itself), i.e. the search or training
      did not find the defender's worst case, and its exploitability is a lower bound set by a
      transferred attack.  With unpaired runs (a sweep without ``paired_attacks``) the seeds
      still match by number but the draws differ, so the interval is wider than it should be;
    * ``best_response_kept``, ``best_response_prediction``: from ``responses`` ({(defender,
      beta, robots): record}, the sweep's best-response record): the candidate its selection
      kept (actor-critic: ``initial``, ``final`` or ``episode k``; black-box search: ``start:NAME``
      or ``search k``) and how it predicted the defence (``feedback``, ``hold``, ``fitted``,
      ``mixed``; a black-box search: ``closed-loop``, it predicts nothing).
    """
    import pandas as pd

    responses = responses or {}
    sel_rows = [r for r in rows if r["status"] != "error"]
    drmpc = shows_drmpc(rows)
    keys = _ordered((r["controller"], r["beta"], r["robots"]) for r in rows)
    attacks = _ordered(r["attack"] for r in rows)
    out = []
    for ctrl, beta, m in keys:
        group = {}
        for attack in attacks:
            sel = [r for r in sel_rows if (r["controller"], r["beta"], r["robots"], r["attack"]) == (ctrl, beta, m, attack)]
            if not sel and not any((r["controller"], r["beta"], r["robots"], r["attack"]) == (ctrl, beta, m, attack)
                                   for r in rows):
                continue
            name = ATTACK_NAMES.get(attack, attack)
            group[name] = _metric_lines(sel, {"defender": ctrl, "attack": name, "beta": beta, "robots": m}, drmpc)
        attacked = {k: v for k, v in group.items() if k != "none"}
        worst = max(attacked, key=lambda k: damage(attacked[k])) if attacked else ""
        none = group.get("none")
        extra = {"worst_attack": worst, "exploitability": math.nan, "exploitability_ci95": math.nan,
                 "exploitability_median": math.nan,
                 "best_response_margin": math.nan, "best_response_margin_ci95": math.nan, "best_response_weaker": "",
                 "best_response_kept": "",
                 "best_response_prediction": ""}
        if worst and none is not None:
            for col, stat in (("exploitability", "IAE_mean"), ("exploitability_median", "IAE_median")):
                a, b = _number(attacked[worst][stat]), _number(none[stat])
                extra[col] = a - b if not (math.isinf(a) and math.isinf(b)) else math.nan
            extra["exploitability_ci95"] = math.hypot(_number(attacked[worst]["IAE_ci95"]), _number(none["IAE_ci95"]))
        for name in TRANSFERRED:
            extra[margin_column(name)] = extra[margin_column(name) + "_ci95"] = math.nan
        transferred = [k for k in TRANSFERRED if k in group]
        if BEST_RESPONSE in group and transferred:
            runs = {name: [r for r in sel_rows if (r["controller"], r["beta"], r["robots"]) == (ctrl, beta, m)
                           and ATTACK_NAMES.get(r["attack"], r["attack"]) == name] for name in transferred + [BEST_RESPONSE]}
            diffs = {name: paired_difference(runs[BEST_RESPONSE], runs[name]) for name in transferred}
            for name, dif in diffs.items():
                extra[margin_column(name)], extra[margin_column(name) + "_ci95"] = dif["mean"], dif["ci95"]
            best_t = max(transferred, key=lambda k: damage(group[k]))
            extra["best_response_margin"] = diffs[best_t]["mean"]
            extra["best_response_margin_ci95"] = diffs[best_t]["ci95"]
            extra["best_response_weaker"] = any(dif["below"] for dif in diffs.values())
        record = responses.get((ctrl, beta, m))
        if record is not None:
            chosen = record.get("selection", {}).get("chosen")
            extra["best_response_kept"] = (chosen if isinstance(chosen, str) and chosen not in ("initial", "final")
                                           else "initial" if chosen == "initial" else "final" if chosen == "final"
                                           else f"episode {chosen}")
            extra["best_response_prediction"] = record.get("prediction", {}).get("used", "")
        for line in group.values():
            out.append({**line, **extra})
    return pd.DataFrame(out)


def authority_table(rows: list[dict], defence_bound):
    """``table_attack_authority.csv`` as a pandas DataFrame: one row per (controller, attack,
    beta, robots, attack bound), with ``ratio`` = attack bound / defence bound (the larger
    channel ratio where the channels differ) and the statistics of :func:`exploitability_table`'s
    rows.  Attack ``none`` rows are the unattacked runs at that bound (a defender that plans
    against the attack box, DSLC's learner and DRMPC, depends on it even when not attacked)."""
    import pandas as pd

    defence = np.broadcast_to(np.asarray(defence_bound, float), (2,))
    drmpc = shows_drmpc(rows)
    sel_rows = [r for r in rows if r["status"] != "error"]
    keys = _ordered((r["controller"], r["attack"], r["beta"], r["robots"], r["attack_bound"]) for r in rows)
    out = []
    for ctrl, attack, beta, m, bound in keys:
        sel = [r for r in sel_rows if (r["controller"], r["attack"], r["beta"], r["robots"], r["attack_bound"])
               == (ctrl, attack, beta, m, bound)]
        box = np.broadcast_to(np.asarray([float(v) for v in str(bound).split(";")], float), (2,))
        ratio = float(f"{float(np.max(box / defence)):.12g}")
        line = {"controller": ctrl, "attack": ATTACK_NAMES.get(attack, attack), "beta": beta, "robots": m,
                "attack_bound": bound, "ratio": ratio}
        out.append(_metric_lines(sel, line, drmpc))
    frame = pd.DataFrame(out)
    if len(frame):
        order = {k: i for i, k in enumerate(_ordered(frame.controller))}
        frame = frame.sort_values(["controller", "attack", "beta", "robots", "ratio"],
                                  key=lambda c: c.map(order) if c.name == "controller" else c, kind="stable")
    return frame.reset_index(drop=True)


def attacked_name(authority) -> str | None:
    """The attack of an authority table: ``dslc-learned`` when present, else its first attack other than ``none``."""
    names = [a for a in dict.fromkeys(authority["attack"]) if a != "none"] if len(authority) else []
    return "dslc-learned" if "dslc-learned" in names else (names[0] if names else None)


def breakdown_table(authority, attack: str | None = None, factor: float = BREAKDOWN_FACTOR,
                    diverged: float = BREAKDOWN_DIVERGED):
    """Breakdown ratio per (controller, beta, robots) from :func:`authority_table`'s frame.

    The breakdown ratio is the smallest ratio at which, under ``attack`` (default
    :func:`attacked_name`), the median IAE exceeds ``factor`` times the unattacked median IAE
    *at the same ratio* (the same controller, configured for the same attack box, not
    attacked), or at least the fraction ``diverged`` of the runs diverge.  A controller that
    plans against the attack box (DRMPC, DSLC's learner) pays for a larger box even when no
    attack comes; ``breakdown_ratio_vs_smallest`` therefore repeats the test with the
    unattacked median at the *smallest* ratio of the grid as the reference (the two agree for
    controllers that ignore the box: lqr, frozen).

    Columns: ``controller, beta, robots, attack, breakdown_ratio`` (empty when no ratio of the
    grid breaks it), ``criterion`` (``median``, ``diverged``, both joined by ``+``, or ``not
    reached``), ``breakdown_ratio_vs_smallest``, ``criterion_vs_smallest``, ``largest_ratio``
    (of the grid), ``IAE_median_unattacked`` and ``IAE_median_attacked`` at the breakdown (at
    the largest ratio when not reached), ``IAE_median_unattacked_smallest`` (the second
    reference).
    """
    import pandas as pd

    out = []
    tab = authority
    attack = attack or attacked_name(tab)

    def first_break(hit, reference):
        for _, row in hit.iterrows():
            ref, med = reference(row.ratio), _number(row.IAE_median)
            why = []
            if np.isfinite(ref) and med > factor * ref:
                why.append("median")
            if row.n and row.diverged >= diverged * row.n:
                why.append("diverged")
            if why:
                return float(row.ratio), "+".join(why), ref, med
        return math.nan, "not reached", ref, med

    for (ctrl, beta, m), grp in (tab.groupby(["controller", "beta", "robots"], sort=False) if attack else ()):
        hit = grp[grp.attack == attack].sort_values("ratio")
        base = grp[grp.attack == "none"].sort_values("ratio").set_index("ratio")
        if hit.empty:
            continue
        smallest = _number(base.IAE_median.iloc[0]) if len(base) else math.nan
        same = first_break(hit, lambda r: _number(base.IAE_median.get(r, math.nan)) if len(base) else math.nan)
        least = first_break(hit, lambda r: smallest)
        out.append({"controller": ctrl, "beta": beta, "robots": m, "attack": attack, "breakdown_ratio": same[0],
                    "criterion": same[1], "breakdown_ratio_vs_smallest": least[0], "criterion_vs_smallest": least[1],
                    "largest_ratio": float(hit.ratio.max()), "IAE_median_unattacked": same[2],
                    "IAE_median_attacked": same[3], "IAE_median_unattacked_smallest": smallest})
    return pd.DataFrame(out, columns=["controller", "beta", "robots", "attack", "breakdown_ratio", "criterion",
                                      "breakdown_ratio_vs_smallest", "criterion_vs_smallest", "largest_ratio",
                                      "IAE_median_unattacked", "IAE_median_attacked", "IAE_median_unattacked_smallest"])


# ---------------------------------------------------------------------------- paper tables
#: How a table's cells are read (the note under every .md and .tex table).
TABLE_NOTE = ("Each cell: mean over the seeds {pm} half-width of the 95 % Student-t interval, median in brackets. "
              "A diverged run counts with the metric inf: the mean of its group is then inf (shown as inf), "
              "the median shows the typical run, and div = diverged runs / runs counted (runs with status "
              "error are not counted). One seed: no interval.")


def stat_groups(columns) -> list[dict]:
    """The statistic groups of a table's columns: every ``<name>_ci95<suffix>`` with its mean
    (``<name>_mean<suffix>``, or ``<name><suffix>``), median (``<name>_median<suffix>``) and the
    ``n<suffix>`` / ``diverged<suffix>`` columns of that suffix, in column order.

    Returns dicts ``{"name", "suffix", "mean", "ci95", "median", "n", "diverged"}`` (column
    names, None where absent)."""
    import re

    cols = list(columns)
    out = []
    for c in cols:
        hit = re.fullmatch(r"(.+)_ci95(_M\d+)?", c)
        if not hit:
            continue
        name, suffix = hit.group(1), hit.group(2) or ""
        mean = next((m for m in (f"{name}_mean{suffix}", f"{name}{suffix}") if m in cols), None)
        if mean is None:
            continue
        med = f"{name}_median{suffix}"
        out.append({"name": name, "suffix": suffix, "mean": mean, "ci95": c, "median": med if med in cols else None,
                    "n": f"n{suffix}" if f"n{suffix}" in cols else None,
                    "diverged": f"diverged{suffix}" if f"diverged{suffix}" in cols else None})
    return out


def _fmt_number(v, spec: str = ".4g") -> str:
    v = _number(v)
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:{spec}}"


def stat_cell(mean, ci, med, pm: str = "+-") -> str:
    """``mean +- ci [median]``: ``-`` for an empty group, no interval where it is undefined,
    ``inf [median]`` where a run diverged."""
    mean, ci, med = _number(mean), _number(ci), _number(med)
    if math.isnan(mean):
        return "-"
    text = _fmt_number(mean)
    if math.isfinite(mean) and math.isfinite(ci):
        text += f" {pm} {_fmt_number(ci, '.2g')}"
    if not math.isnan(med):
        text += f" [{_fmt_number(med)}]"
    return text


def _layout(frame):
    """(key columns, stat groups, per-suffix diverged columns, other columns) of a table."""
    groups = stat_groups(frame.columns)
    used = set()
    for g in groups:
        used |= {g["mean"], g["ci95"], g["median"], g["n"], g["diverged"]} - {None}
    suffixes = list(dict.fromkeys(g["suffix"] for g in groups))
    first = min((list(frame.columns).index(g["mean"]) for g in groups), default=len(frame.columns))
    keys = [c for c in list(frame.columns)[:first] if c not in used]
    rest = [c for c in list(frame.columns)[first:] if c not in used]
    return keys, groups, suffixes, rest


def _plain(v) -> str:
    if isinstance(v, float) or isinstance(v, np.floating):
        return _fmt_number(v)
    if v is None:
        return "-"
    return str(v)


def table_cells(frame, pm: str = "+-") -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows, column suffixes) of the paper layout of a table frame: the key columns,
    then per suffix (team size) one ``mean +- CI [median]`` cell per metric and ``div`` (diverged
    / n), then the table's other columns."""
    keys, groups, suffixes, rest = _layout(frame)
    header, spans = list(keys), []
    for sfx in suffixes:
        names = [g for g in groups if g["suffix"] == sfx]
        header += [g["name"] for g in names]
        has_div = any(g["diverged"] for g in names)
        if has_div:
            header.append("div")
        spans.append(sfx)
    header += rest
    rows = []
    for _, r in frame.iterrows():
        line = [_plain(r[k]) for k in keys]
        for sfx in suffixes:
            names = [g for g in groups if g["suffix"] == sfx]
            line += [stat_cell(r[g["mean"]], r[g["ci95"]], r[g["median"]] if g["median"] else math.nan, pm)
                     for g in names]
            div = next((g for g in names if g["diverged"]), None)
            if div is not None:
                d, n = r[div["diverged"]], r[div["n"]] if div["n"] else math.nan
                line.append(f"{_fmt_number(d, '.0f')}/{_fmt_number(n, '.0f')}")
        line += [_plain(r[c]) for c in rest]
        rows.append(line)
    return header, rows, suffixes


def _spans(frame) -> list[tuple[str, int]]:
    """(suffix label, number of columns) of each suffix block, after the key columns."""
    keys, groups, suffixes, _ = _layout(frame)
    out = []
    for sfx in suffixes:
        names = [g for g in groups if g["suffix"] == sfx]
        out.append((sfx, len(names) + any(g["diverged"] for g in names)))
    return out


def markdown_table(frame, note: str = TABLE_NOTE) -> str:
    """The table as GitHub markdown: one header row (``IAE M=2`` ...), a note under it."""
    header, rows, _ = table_cells(frame, pm="±")
    keys = _layout(frame)[0]
    labels = list(header)
    col = len(keys)
    for sfx, width in _spans(frame):
        for k in range(col, col + width):
            if sfx:
                labels[k] = f"{labels[k]} M={sfx[2:]}"
        col += width
    lines = ["| " + " | ".join(labels) + " |", "| " + " | ".join("---" for _ in labels) + " |"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines) + f"\n\n{note.format(pm='±')}\n"


def _tex(text: str) -> str:
    out = str(text)
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"),
                 ("$", r"\$"), ("{", r"\{"), ("}", r"\}")):
        out = out.replace(a, b)
    return out


def _tex_cell(text: str) -> str:
    out = _tex(text).replace("+-", r"$\pm$")
    return "$\\infty$" if out == "inf" else out.replace("inf [", r"$\infty$ [")


def latex_table(frame, caption: str = "", label: str = "", note: str = TABLE_NOTE) -> str:
    """The table as a booktabs ``table`` environment (needs ``\\usepackage{booktabs}``): a
    spanning ``M = ..`` header with ``\\cmidrule`` per team size, ``$\\pm$`` and ``$\\infty$``,
    the note in the caption."""
    header, rows, _ = table_cells(frame)
    keys = _layout(frame)[0]
    spans = _spans(frame)
    align = "l" * len(keys) + "r" * (len(header) - len(keys))
    lines = ["% generated by the DSLC workbench (studies/tables.py); needs \\usepackage{booktabs}",
             "\\begin{table}[t]", "\\centering", "\\small", f"\\begin{{tabular}}{{{align}}}", "\\toprule"]
    if any(sfx for sfx, _ in spans):
        top, rules, col = [""] * len(keys), [], len(keys) + 1
        for sfx, width in spans:
            top.append(f"\\multicolumn{{{width}}}{{c}}{{$M = {sfx[2:]}$}}" if sfx else
                       f"\\multicolumn{{{width}}}{{c}}{{}}")
            if sfx:
                rules.append(f"\\cmidrule(lr){{{col}-{col + width - 1}}}")
            col += width
        top += [""] * (len(header) - col + 1)
        lines.append(" & ".join(top) + " \\\\")
        lines.append(" ".join(rules))
    lines.append(" & ".join(_tex(h) for h in header) + " \\\\")
    lines.append("\\midrule")
    lines += [" & ".join(_tex_cell(c) for c in row) + " \\\\" for row in rows]
    text = _tex((caption + " " if caption else "") + note.format(pm="+-")).replace("+-", r"$\pm$")
    lines += ["\\bottomrule", "\\end{tabular}", f"\\caption{{{text}}}"]
    if label:
        lines.append(f"\\label{{{label}}}")
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def write_companions(csv_path) -> list:
    """``<table>.md`` and ``<table>.tex`` next to ``<table>.csv`` (atomically); returns their paths."""
    import pandas as pd

    path = Path(csv_path)
    frame = pd.read_csv(path, keep_default_na=False, na_values=[""])
    if frame.empty:
        return []
    name = path.stem
    md, tex = path.with_suffix(".md"), path.with_suffix(".tex")
    atomic_write_text(md, f"# {name}\n\n" + markdown_table(frame))
    atomic_write_text(tex, latex_table(frame, caption=f"{name.replace('_', ' ')}.", label=f"tab:{name}"))
    return [md, tex]


def write_table(frame, csv_path) -> list:
    """``csv_path`` (:func:`to_csv_text`) with its ``.md`` and ``.tex`` (:func:`write_companions`)."""
    atomic_write_text(csv_path, to_csv_text(frame))
    return [csv_path, *write_companions(csv_path)]
