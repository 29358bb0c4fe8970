r"""Table layouts of a sweep, built from its rows (one dict per run, in canonical order).

``table_performance.csv``: the paper's table of IAE, ITAE and J_c ("Criterion for the
assessment of the distributed control performance"): one row per (attack, beta, controller),
for every team size M the columns ``IAE_mean_M{M}``, ``IAE_ci95_M{M}``, ``ITAE_mean_M{M}``,
``ITAE_ci95_M{M}``, ``Jc_mean_M{M}``, ``Jc_ci95_M{M}``, ``n_M{M}`` (runs averaged) and
``diverged_M{M}`` (diverged runs among them).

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
controller call [ms]; a controller not run at that size (DRMPC at 100 robots) is empty.
"""

from __future__ import annotations

import math

import numpy as np

METRICS = ("IAE", "ITAE", "Jc")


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
                        mean, half, n = mean_ci([r[metric] for r in ok])
                        line[f"{metric}_mean_M{m}"] = mean
                        line[f"{metric}_ci95_M{m}"] = half
                    line[f"n_M{m}"] = len(ok)
                    line[f"diverged_M{m}"] = sum(r["status"] == "diverged" for r in ok)
                out.append(line)
    return pd.DataFrame(out)


def compute_time_table(rows: list[dict]):
    """The computation-time table (see the module docstring) as a pandas DataFrame."""
    import pandas as pd

    controllers = _ordered(r["controller"] for r in rows)
    keys = _ordered((r["attack"], r["robots"], r["beta"]) for r in rows)
    out = []
    for attack, m, beta in keys:
        line = {"attack": attack, "robots": m, "beta": beta}
        for ctrl in controllers:
            vals = [r["compute_ms_median"] for r in rows
                    if (r["attack"], r["robots"], r["beta"], r["controller"]) == (attack, m, beta, ctrl)
                    and r["status"] != "error"]
            line[ctrl] = float(np.mean(vals)) if vals else math.nan
        out.append(line)
    return pd.DataFrame(out)


def to_csv_text(frame) -> str:
    """Deterministic CSV text: ``%.9g`` floats, empty cells for NaN."""
    return frame.to_csv(index=False, float_format="%.9g", na_rep="")
