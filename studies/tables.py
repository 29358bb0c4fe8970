r"""Table layouts of a sweep, built from its rows (one dict per run, in canonical order).

``table_performance.csv``: the paper's table of IAE, ITAE and J_c ("Criterion for the
assessment of the distributed control performance"): one row per (attack, beta, controller),
for every team size M the columns ``IAE_mean_M{M}``, ``IAE_ci95_M{M}``, ``IAE_median_M{M}``,
the same for ``ITAE`` and ``Jc``, ``n_M{M}`` (runs averaged) and ``diverged_M{M}`` (diverged
runs among them); when the table shows DRMPC (a controller label starting with ``drmpc``, or any
run reporting it) also ``unconverged_fraction_mean_M{M}``, the mean over seeds of the fraction
of DRMPC's solves that did not converge (0..1; DRMPC's ``summary()``).  One diverged seed makes
a mean ``inf``: the median and the diverged count say how much of the row that is.

``table_learning_ablation.csv`` (:func:`ablation_table`): one row per (controller, init,
attack, beta, robots), then mean, 95 % CI and median of IAE, ITAE, J_c and of each weight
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

``compute_time.csv``: the paper's computation-time table: one row per (attack, robots, beta),
one column per controller holding the mean over seeds of the per-run median compute time per
controller call [ms]; a controller not run at that size (DRMPC at 100 robots) is empty.  A
DRMPC column is followed by ``<label>_unconverged_fraction`` (mean over seeds).
"""

from __future__ import annotations

import math

import numpy as np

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
    drmpc = shows_drmpc(rows)
    out = []
    for attack in attacks:
        for beta in betas:
            for ctrl in controllers:
                sel = [r for r in rows if r["attack"] == attack and r["beta"] == beta and r["controller"] == ctrl]
                if not sel:
                    continue
                line = {"attack": attack, "beta": beta, "controller": ctrl}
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
                out.append(line)
    return pd.DataFrame(out)


def ablation_table(rows: list[dict], labels: dict | None = None):
    """The learning-ablation table (module docstring) as a pandas DataFrame.

    ``labels`` maps a runs.csv controller label to its (controller, init) pair (the study's
    labels are ``<backend>-<init>``); a label not in it is split at its last ``-``, or kept
    whole with the init of its runs (runs.csv ``init`` column).
    """
    import pandas as pd

    labels = labels or {}

    def split(row):
        lab = row["controller"]
        if lab in labels:
            return labels[lab]
        init = row.get("init") or ""
        return (lab[: -len(init) - 1], init) if init and lab.endswith("-" + init) else (lab, init)

    keys = _ordered((*split(r), r["attack"], r["beta"], r["robots"]) for r in rows)
    out = []
    for ctrl, init, attack, beta, m in keys:
        sel = [r for r in rows if (*split(r), r["attack"], r["beta"], r["robots"]) == (ctrl, init, attack, beta, m)
               and r["status"] != "error"]
        line = {"controller": ctrl, "init": init, "attack": attack, "beta": beta, "robots": m}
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
    keys = _ordered((r["attack"], r["robots"], r["beta"]) for r in rows)
    out = []
    for attack, m, beta in keys:
        line = {"attack": attack, "robots": m, "beta": beta}
        for ctrl in controllers:
            sel = [r for r in rows if (r["attack"], r["robots"], r["beta"], r["controller"]) == (attack, m, beta, ctrl)
                   and r["status"] != "error"]
            line[ctrl] = float(np.mean([r["compute_ms_median"] for r in sel])) if sel else math.nan
            if ctrl in drmpc:
                vals = [v for v in (_number(r.get("unconverged_fraction")) for r in sel) if np.isfinite(v)]
                line[f"{ctrl}_unconverged_fraction"] = float(np.mean(vals)) if vals else math.nan
        out.append(line)
    return pd.DataFrame(out)


def to_csv_text(frame) -> str:
    """Deterministic CSV text: ``%.9g`` floats, empty cells for NaN."""
    return frame.to_csv(index=False, float_format="%.9g", na_rep="")
