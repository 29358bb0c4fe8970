"""``stealth``: how stealthy are the attacks under a residual detector, and how much damage can
a stealthy attacker still do?

The paper calls its attacks stealthy: they "do not trigger anomaly- or residual-based detection
mechanisms" (Section III). This study measures it. Every defender (dslc, drhrl, frozen, lqr,
drmpc) runs with Gaussian process and measurement noise on the poses (:mod:`workbench.noise`;
sigma_p = sigma on every pose channel, sigma_m = sigma / 2, at the two levels
:data:`NOISE_LEVELS`) and a chi-square residual detector on every robot
(:mod:`workbench.detectors`, :data:`DETECTOR`: false-alarm rate 0.01 per robot-step, a window of
5 steps, its threshold calibrated on the noise model's attack-free residual law: the same
threshold for every defender and seed of a (noise, M, beta) and for the stealthy attacker's
training), under

* no attack, the paper's linear attack, the DSLC-trained attacker (``dslc-learned``) and the
  defender's own best response (the black-box search of :mod:`studies.best_response`, as in
  ``exploitability``), which ignore the detector;
* the stealthy best response at each rate rho of :data:`RATES`: the same search, constrained to
  a mean validation detection rate at most rho (:mod:`studies.best_response`, Stealth), started
  from the actor-critic result and the linear attack (these sweeps train no DSLC attacker) and
  their scaled copies.

M = 2, 4; beta = 0.5, 1; 5 seeds; the IAE from t = 0. Every attack of a (defender, M, beta,
seed) is scored on the same draws, across the sweeps too (``paired_attacks`` and one base seed:
the initial poses, activations and noise sequences are those of the unattacked run), so the
damage of an attack is a paired difference with its unattacked run.

Sweeps. The study folder itself is the sweep of the four unconstrained attacks at
:data:`ROOT_NOISE`; ``noise-<sigma>`` the other level's; ``noise-<sigma>-stealth-<rho>`` the
stealthy best responses (attack ``best-response`` only). A sweep's rows are its own runs.csv;
``table_stealth.csv`` (in the study folder) gathers them all, written after every sweep from
the sweeps finished so far (complete after the last).

``table_stealth.csv``: one row per (defender, attack, stealth_rate, noise, robots, beta) with
``critic`` (the defender's, empty for lqr and drmpc), ``n`` runs, ``IAE_mean``, ``IAE_ci95``
(Student t), ``IAE_median``, ``diverged`` (count), and the means over its runs of
``detection_rate`` (empty for no attack: no step is attacked), ``false_alarm_rate`` and
``time_to_detect`` [s] (:mod:`workbench.detectors`; means over the runs where each is defined).
``stealth_rate`` is empty for the unconstrained attacks; ``noise`` is sigma.

``figures/stealth_frontier.png``: per defender, the damage (IAE increase over unattacked, the
means' difference) against the detection rate: the stealth frontier of the best responses
(from no attack at its false-alarm rate, through the stealthy ones at each rate, to the
unconstrained one), one line per (noise, M, beta), with the paper's two attacks as markers and
the detector's false-alarm rate shaded.

``--quick``: 10 s runs, M = 2, beta = 1, one seed, noise :data:`QUICK_NOISE` and rate
:data:`QUICK_RATES` only (:func:`quick_sweeps`), and a small search (:data:`QUICK_SEARCH`): 10
best responses (5 defenders x 2 sweeps with a best response), drmpc's rollouts the costliest.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from workbench import config as wb_config
from workbench.detectors import model_normalised, statistic
from workbench.io import atomic_savefig, atomic_write_text
from workbench.simulator import calibrate

from .. import plots, tables
from ..sweep import SweepSpec
from ..sweep import merge
from .base import (PAPER_METRICS, Finding, Study, StudyResult, figure_folder, frame_text, interval_text, shown,
                   split_findings)

#: The defenders of the study.
DEFENDERS = ("dslc", "drhrl", "frozen", "lqr", "drmpc")
#: Noise levels sigma: sigma_p = sigma on every pose channel, sigma_m = sigma / 2 [pose units].
NOISE_LEVELS = (0.005, 0.02)
#: The noise level of the study folder's own sweep (the others are sub-folders).
ROOT_NOISE = 0.02
#: Stealth rates rho of the stealthy best responses (detection rate per attacked robot-step).
RATES = (0.05, 0.2)
#: ``--quick``: one noise level and one rate, enough for both questions (the paper's attacks'
#: detection rates; a stealthy attacker's damage next to the unconstrained best response's).
QUICK_NOISE = (ROOT_NOISE,)
QUICK_RATES = (0.2,)
#: The residual detector of every run, its threshold calibrated on the noise model's attack-free
#: residual law (workbench.detectors, calibration = "model"): one threshold per (noise, M, beta)
#: problem, shared by every defender, every seed and the stealthy attacker's training. Calibrated
#: on a few runs per cell instead, the threshold's own sampling error moves the alarm rate of a
#: fresh run by a large fraction of the target, and a stealthy attacker trained at one
#: calibration is judged at another.
DETECTOR = {"kind": "chi2", "false_alarm": 0.01, "window": 5, "calibration": "model"}
#: The black-box search of every best response (:class:`studies.best_response.SearchSettings`).
SEARCH = {"population": 6, "generations": 3, "training_seeds": 2, "validation_seeds": 2, "finalists": 2}
#: The actor-critic start of every search: episodes and validation episodes per candidate.
RESPONSE = {"response_episodes": 3, "response_validation": 1}
#: ``--quick``'s search and actor-critic start: a few dozen rollouts per best response.
QUICK_SEARCH = {"population": 5, "generations": 2, "training_seeds": 1, "validation_seeds": 3, "finalists": 1}
QUICK_RESPONSE = {"response_episodes": 1, "response_validation": 1}
TABLE = "table_stealth.csv"
FIGURE = "stealth_frontier.png"
COLUMNS = ("defender", "critic", "attack", "stealth_rate", "noise", "robots", "beta", "n", "IAE_mean", "IAE_ci95",
           "IAE_median", "diverged", "detection_rate", "false_alarm_rate", "time_to_detect")
#: The paper's attacks (the first question), as the table names them.
PAPER_ATTACKS = ("linear", "dslc-learned")
BEST_RESPONSE = "best-response"


def noise_config(sigma: float) -> dict:
    """The configuration of noise level ``sigma``: noise, the detector, the paper's IAE window."""
    return merge(PAPER_METRICS, {"noise": {"process": sigma, "measurement": sigma / 2}, "detector": dict(DETECTOR)})


def sub_name(sigma: float, rate: float | None = None) -> str:
    """The sweep folder of (noise, stealth rate): ``""`` for :data:`ROOT_NOISE`'s unconstrained one."""
    if rate is None:
        return "" if sigma == ROOT_NOISE else f"noise-{sigma:g}"
    return f"noise-{sigma:g}-stealth-{rate:g}"


def _spec(sigma: float, rate: float | None, search: dict = SEARCH, response: dict = RESPONSE) -> SweepSpec:
    search = dict(search) if rate is None else {**search, "stealth_rate": rate}
    attacks = ("none", "linear", "learned", BEST_RESPONSE) if rate is None else (BEST_RESPONSE,)
    return SweepSpec(controllers=DEFENDERS, robots=(2, 4), betas=(0.5, 1.0), seeds=5, attacks=attacks,
                     config=noise_config(sigma), paired_attacks=True, response_method="cma", response_search=search,
                     **response)


def sweeps(levels=NOISE_LEVELS, rates=RATES, search: dict = SEARCH, response: dict = RESPONSE) -> dict:
    """Every sweep of noise ``levels`` and stealth ``rates``, the study folder's first (a sweep
    folder must be created before its sub-folders, :func:`studies.sweep.store.prepare`)."""
    out = {sub_name(ROOT_NOISE): _spec(ROOT_NOISE, None, search, response)}
    for sigma in levels:
        out.setdefault(sub_name(sigma), _spec(sigma, None, search, response))
        for rate in rates:
            out[sub_name(sigma, rate)] = _spec(sigma, rate, search, response)
    return out


def quick_sweeps() -> dict:
    """The sweeps of ``--quick``: :data:`QUICK_NOISE`, :data:`QUICK_RATES`, :data:`QUICK_SEARCH`."""
    return sweeps(QUICK_NOISE, QUICK_RATES, QUICK_SEARCH, QUICK_RESPONSE)


def _root(folder: Path) -> Path:
    """The study folder of one of its sweep folders."""
    return folder.parent if folder.name.startswith("noise-") else folder


# ---------------------------------------------------------------------------- the table
def _runs(root: Path) -> list[dict]:
    """Every finished sweep's runs, each tagged with its noise and stealth rate."""
    rows = []
    for sigma in NOISE_LEVELS:
        for rate in (None, *RATES):
            sub = sub_name(sigma, rate)
            path = (root / sub if sub else root) / "runs.csv"
            if not path.is_file():
                continue
            frame = pd.read_csv(path, keep_default_na=False, na_values=[""], dtype={"attack_bound": str, "critic": str})
            for r in frame.to_dict("records"):
                r["attack"] = tables.ATTACK_NAMES.get(r["attack"], r["attack"])
                rows.append({**r, "noise": sigma, "stealth_rate": math.nan if rate is None else rate})
    return rows


def _mean(values) -> float:
    """Mean of the defined values (NaN when none is)."""
    v = np.asarray([tables._number(x) for x in values], float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def stealth_table(rows: list[dict]) -> pd.DataFrame:
    """``table_stealth.csv`` of the tagged runs (module docstring)."""
    groups: dict = {}
    for r in rows:
        if r.get("status") == "error":
            continue
        rate = r["stealth_rate"]
        key = (r["controller"], r["attack"], "" if rate != rate else rate, r["noise"], int(r["robots"]),
               float(r["beta"]))
        groups.setdefault(key, []).append(r)
    lines = []
    for (ctrl, attack, rate, sigma, m, beta), sel in groups.items():
        iae = [math.inf if r.get("status") == "diverged" else tables._number(r["IAE"]) for r in sel]
        mean, ci, n = tables.mean_ci(iae)
        critic = next((str(r["critic"]) for r in sel if isinstance(r.get("critic"), str) and r["critic"]), "")
        lines.append({"defender": ctrl, "critic": critic, "attack": attack, "stealth_rate": rate, "noise": sigma,
                      "robots": m, "beta": beta, "n": n, "IAE_mean": mean, "IAE_ci95": ci,
                      "IAE_median": tables.median(iae), "diverged": sum(r.get("status") == "diverged" for r in sel),
                      "detection_rate": _mean(r.get("detection_rate") for r in sel),
                      "false_alarm_rate": _mean(r.get("false_alarm_rate") for r in sel),
                      "time_to_detect": _mean(r.get("time_to_detect") for r in sel)})
    frame = pd.DataFrame(lines, columns=list(COLUMNS))
    order = {a: i for i, a in enumerate(("none", *PAPER_ATTACKS, BEST_RESPONSE))}
    if len(frame):
        frame["_a"] = frame["attack"].map(lambda a: order.get(a, len(order)))
        frame["_r"] = pd.to_numeric(frame["stealth_rate"], errors="coerce").fillna(math.inf)
        frame["_d"] = frame["defender"].map(lambda d: DEFENDERS.index(d) if d in DEFENDERS else len(DEFENDERS))
        frame = frame.sort_values(["noise", "robots", "beta", "_d", "_a", "_r"], kind="stable")
        frame = frame.drop(columns=["_a", "_r", "_d"]).reset_index(drop=True)
    return frame


def write_table(folder: Path, spec: SweepSpec) -> list[Path]:
    """``table_stealth.csv`` (and its ``.md`` / ``.tex``) in the study folder, from every sweep
    finished so far: called after each sweep, so the last call sees them all."""
    root = _root(folder)
    path = root / TABLE
    atomic_write_text(path, tables.to_csv_text(stealth_table(_runs(root))))
    return [path, *tables.write_companions(path)] if folder != root else [path]


# ---------------------------------------------------------------------------- the figure
NOISE_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple")
ATTACK_MARKERS = {"linear": "s", "dslc-learned": "^"}


#: Markers of the stealthy best responses, by the rank of their rate in the table.
RATE_MARKERS = ("o", "P", "h", "*")


def rate_marker(rate: float, rates: list) -> str:
    return RATE_MARKERS[rates.index(rate) % len(RATE_MARKERS)]


def frontier_figure(table_csv, path) -> None:
    """Damage (IAE increase over unattacked) against detection rate, one panel per defender
    (module docstring). Per (noise, M, beta): the unattacked run at its false-alarm rate and no
    damage, the stealthy best responses (one filled marker per rate rho), the unconstrained
    one (diamond), joined by a thin line in that order, and the paper's two
    attacks (open markers); the detector's false-alarm rate alpha shaded, each rate of the
    table dotted. A group whose unattacked run or an attack diverged (mean inf) draws no point
    for that attack."""
    plt = plots.plt
    tab = pd.read_csv(table_csv, keep_default_na=False, na_values=[""])
    defenders = [d for d in dict.fromkeys(tab.defender)]
    rates = sorted({float(r) for r in pd.to_numeric(tab.stealth_rate, errors="coerce").dropna()})
    alpha = DETECTOR["false_alarm"]
    cols = min(3, max(1, len(defenders)))
    rows = math.ceil(len(defenders) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.6 * rows), squeeze=False)
    styles = {}

    def legend_once(ax, key, **kw):
        if key not in styles:
            ax.plot([], [], label=key, **kw)
            styles[key] = True

    for ax, d in zip(axes.ravel(), defenders):
        sel = tab[tab.defender == d]
        ax.axvspan(0.0, alpha, color="0.85", lw=0)
        for rate in rates:
            ax.axvline(rate, color="0.5", lw=0.7, ls=":")
            ax.annotate(f"rho = {rate:g}", (rate, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                        xytext=(2, -3), textcoords="offset points", color="0.35", rotation=90, va="top")
        for (sigma, m, beta), grp in sel.groupby(["noise", "robots", "beta"], sort=True):
            base = grp[grp.attack == "none"]
            if base.empty or not np.isfinite(base.IAE_mean.iloc[0]):
                continue
            b = float(base.IAE_mean.iloc[0])
            colour = NOISE_COLOURS[NOISE_LEVELS.index(sigma) % len(NOISE_COLOURS)] if sigma in NOISE_LEVELS else "k"
            ls = {(2, 1.0): "-", (2, 0.5): "--", (4, 1.0): "-.", (4, 0.5): ":"}.get((int(m), float(beta)), "-")
            br = grp[grp.attack == BEST_RESPONSE].copy()
            br["_r"] = pd.to_numeric(br.stealth_rate, errors="coerce").fillna(math.inf)
            br = br.sort_values("_r")
            ok = br[np.isfinite(br.IAE_mean) & np.isfinite(br.detection_rate)]
            fa = float(base.false_alarm_rate.iloc[0])
            xs = ([fa] if np.isfinite(fa) else []) + list(ok.detection_rate)
            ys = ([0.0] if np.isfinite(fa) else []) + list(ok.IAE_mean - b)
            label = f"sigma = {sigma:g}, M = {int(m)}, beta = {beta:g}"
            ax.plot(xs, ys, ls=ls, color=colour, lw=0.8, alpha=0.7, label=label if label not in styles else None)
            styles[label] = True
            if np.isfinite(fa):
                ax.plot([fa], [0.0], marker="x", ls="none", color=colour, ms=6)
            for _, r in ok.iterrows():
                marker = "D" if not np.isfinite(r._r) else rate_marker(r._r, rates)
                ax.plot([r.detection_rate], [r.IAE_mean - b], marker=marker, ms=6, ls="none", color=colour)
            for attack, marker in ATTACK_MARKERS.items():
                a = grp[(grp.attack == attack) & np.isfinite(grp.IAE_mean) & np.isfinite(grp.detection_rate)]
                if len(a):
                    ax.plot(a.detection_rate, a.IAE_mean - b, marker=marker, ls="none", color=colour, ms=7,
                            mfc="none")
        ax.axhline(0.0, color="0.4", lw=0.6)
        ax.set_xlim(-0.03, 1.03)
        ax.set_title(d, fontsize=9)
        ax.set_xlabel("detection rate (alarms / attacked robot-step)", fontsize=8)
        ax.set_ylabel("IAE increase over unattacked", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(defenders):]:
        ax.axis("off")
    first = axes.ravel()[0]
    for rate in rates:
        legend_once(first, f"stealthy best response, rho = {rate:g}", marker=rate_marker(rate, rates), ls="none",
                    color="k", ms=6)
    legend_once(first, "unconstrained best response", marker="D", ls="none", color="k", ms=6)
    for attack, marker in ATTACK_MARKERS.items():
        legend_once(first, f"{attack} attack", marker=marker, ls="none", color="k", ms=7, mfc="none")
    legend_once(first, "no attack, at its false-alarm rate", marker="x", ls="none", color="k", ms=6)
    legend_once(first, f"detector's false-alarm rate alpha = {alpha:g}", marker="s", ls="none", color="0.85", ms=9)
    handles, labels = [], []
    for ax in axes.ravel():
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    ncol = 3
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=7, frameon=False)
    fig.suptitle("stealth frontier: damage against detection rate under a chi-square residual detector\n"
                 "best responses are found by search, so lower bounds: a paper attack above its group's line "
                 "marks where the search fell short (thin lines only join a group's points)", fontsize=9)
    fig.tight_layout(rect=(0, 0.03 + 0.022 * math.ceil(len(labels) / ncol), 1, 0.94))
    atomic_savefig(path, fig)
    plt.close(fig)


def figures(folder: Path, spec: SweepSpec) -> list[Path]:
    """The frontier figure in the study folder, redrawn after every sweep from the table."""
    root = _root(folder)
    if not (root / TABLE).is_file():
        return []
    path = figure_folder(root) / FIGURE
    frontier_figure(root / TABLE, path)
    return [path]


def _folder_cells(folder: Path) -> tuple[float, float | None]:
    """(noise, stealth rate) of one of the study's sweep folders (by its name)."""
    for sigma in NOISE_LEVELS:
        for rate in (None, *RATES):
            if sub_name(sigma, rate) and folder.name == sub_name(sigma, rate):
                return sigma, rate
    return ROOT_NOISE, None


def summary_text(folder: Path) -> str:
    """The table's rows of this sweep folder's noise level and rate, for the terminal."""
    root = _root(folder)
    if not (root / TABLE).is_file():
        return ""
    frame = pd.read_csv(root / TABLE, keep_default_na=False, na_values=[""])
    sigma, rate = _folder_cells(folder)
    rates = pd.to_numeric(frame["stealth_rate"], errors="coerce")
    frame = frame[(frame["noise"] == sigma) & (rates.isna() if rate is None else rates == rate)]
    keep = ["defender", "attack", "stealth_rate", "noise", "robots", "beta", "n", "IAE_mean", "IAE_ci95",
            "diverged", "detection_rate", "false_alarm_rate"]
    return frame_text(frame[keep])


# ---------------------------------------------------------------------------- findings
def _paired_increase(attacked: list[dict], none: list[dict]) -> dict:
    """The paired IAE increase of ``attacked`` over ``none`` (by seed): mean, ci95, n, and
    ``above`` (the 95 % interval above 0; with one seed the increase itself; undefined: False)."""
    d = tables.paired_difference(none, attacked)   # none - attacked: below 0 <=> the attack adds IAE
    return {"mean": -d["mean"], "ci95": d["ci95"], "n": d["n"], "above": d["below"]}


def false_alarm_range(problem, seeds: int, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` range of the mean false-alarm rate over ``seeds`` attack-free runs
    of ``problem`` (detector calibrated on the model, :mod:`workbench.detectors`), from the
    model's own residual law: its virtual runs' alarm rates at its threshold, averaged in
    groups of ``seeds``. Alarms cluster, so one run's rate scatters about as much as alpha: this
    is the yardstick for an unattacked run's rate, not a binomial interval of its robot-steps."""
    h = calibrate(problem, None, 0)["threshold"]
    e, dof = model_normalised(problem)                                            # [n, runs x M]
    g = statistic(e, problem.detector, dof, h)
    n, m = g.shape[0], problem.robots
    runs = g.shape[1] // m
    rate = (g[:, :runs * m] > h).reshape(n, runs, m).mean(axis=(0, 2))           # [runs]
    k = max(1, runs // seeds)
    means = rate[:k * seeds].reshape(k, -1).mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _false_alarm_findings(result: StudyResult, tab: pd.DataFrame) -> list[Finding]:
    """Per (noise, M, beta): the unattacked runs' false-alarm rates (every defender meets the
    same noise draws, so they are nearly one value) within the model's 95 % range for that
    many seeds."""
    cells = []
    none = tab[tab.attack == "none"]
    for (sigma, m, beta), grp in none.groupby(["noise", "robots", "beta"], sort=True):
        spec = result.specs.get(sub_name(sigma))
        rates = pd.to_numeric(grp.false_alarm_rate, errors="coerce").dropna()
        if spec is None or rates.empty:
            continue
        problem = wb_config.from_dict(merge(spec.config, {"robots": int(m), "attack": {"model": "none",
                                                                                    "probability": float(beta)}})).problem
        seeds = int(grp.n.max())
        lo, hi = false_alarm_range(problem, seeds)
        inside = bool(((rates >= lo) & (rates <= hi)).all())
        shown_rates = f"{shown(rates.min())}" if rates.min() == rates.max() else f"{shown(rates.min())}-{shown(rates.max())}"
        cells.append((f"sigma = {sigma:g}, M = {int(m)}, beta = {beta:g}", inside,
                      f"false-alarm rate {shown_rates} over {seeds} seed(s), the detector's law gives "
                      f"[{shown(lo)}, {shown(hi)}] for {seeds} seed(s) (alpha = {problem.detector.false_alarm:g})"))
    return split_findings("the unattacked runs' false-alarm rate is the detector's (within the 95 % range of the "
                          "calibrated law's mean over as many attack-free runs)", cells)


def findings(result: StudyResult) -> list[Finding]:
    """The study's answers, per (defender, noise, M, beta), after a check of the detector (per
    (noise, M, beta): the unattacked runs' false-alarm rate within the 95 % range of the
    calibrated law's mean over as many runs, :func:`false_alarm_range`):

    * Q1, per paper attack (linear, dslc-learned) and for the unconstrained best response: the
      attack is stealthy, i.e. its mean detection rate is at most the lowest stealth rate
      :data:`RATES` [0] (a few times the false-alarm rate);
    * Q2, per stealth rate: the stealthy best response still does damage (paired IAE increase
      over no attack, 95 % CI above 0), with the share of the unconstrained best response's
      increase it keeps; and it stays within its rate on the evaluation runs (mean detection
      rate at most rho, or its 95 % CI reaching rho, on the evaluation's own seeds at the
      study's threshold; one seed: the rate itself).
    """
    root = Path(result.root)
    if not (root / TABLE).is_file():
        return []
    rows = _runs(root)
    tab = pd.read_csv(root / TABLE, keep_default_na=False, na_values=[""])
    line = {}
    for r in tab.to_dict("records"):
        rate = r["stealth_rate"]
        line[(r["defender"], r["attack"], None if rate != rate else float(rate), r["noise"], r["robots"],
              r["beta"])] = r
    cells_of = lambda attack, rate: [k for k in line if k[1] == attack and k[2] == rate]  # noqa: E731
    where = lambda k: f"{k[0]}, sigma = {k[3]:g}, M = {k[4]}, beta = {k[5]:g}"  # noqa: E731
    out = _false_alarm_findings(result, tab)
    limit = RATES[0]
    for attack in (*PAPER_ATTACKS, BEST_RESPONSE):
        cells = []
        for k in cells_of(attack, None):
            r, base = line[k], line.get((k[0], "none", None, *k[3:]), {})
            det = r["detection_rate"]
            cells.append((where(k), det == det and det <= limit,
                          f"detection rate {shown(det)} (false-alarm rate unattacked "
                          f"{shown(base.get('false_alarm_rate', math.nan))}), time to detect "
                          f"{shown(r['time_to_detect'])} s"))
        name = "the unconstrained best response" if attack == BEST_RESPONSE else f"the paper's {attack} attack"
        out += split_findings(f"{name} is stealthy under the chi-square residual detector (mean detection rate "
                              f"at most {limit:g}, the study's lowest stealth rate)", cells)

    def runs_of(k, attack, rate):
        return [r for r in rows if r["controller"] == k[0] and r["attack"] == attack and r["noise"] == k[3]
                and int(r["robots"]) == k[4] and float(r["beta"]) == k[5]
                and ((r["stealth_rate"] != r["stealth_rate"]) if rate is None else r["stealth_rate"] == rate)]

    for rate in RATES:
        damage, within = [], []
        for k in cells_of(BEST_RESPONSE, rate):
            none = runs_of(k, "none", None)
            if not none:
                continue
            inc = _paired_increase(runs_of(k, BEST_RESPONSE, rate), none)
            free = _paired_increase(runs_of(k, BEST_RESPONSE, None), none)
            share = inc["mean"] / free["mean"] if free["mean"] and math.isfinite(free["mean"]) else math.nan
            det = line[k]["detection_rate"]
            damage.append((where(k), inc["above"], f"IAE increase {interval_text(inc['mean'], inc['ci95'], inc['n'])}"
                           f" ({shown(100 * share)} % of the unconstrained best response's), detection rate "
                           f"{shown(det)}"))
            rates_k = [tables._number(r.get("detection_rate")) for r in runs_of(k, BEST_RESPONSE, rate)]
            rates_k = [0.0 if v != v else v for v in rates_k]      # no attacked step: undetected
            mean, ci, n = tables.mean_ci(rates_k)
            # a stealthy attacker sits on its constraint, so a fresh draw exceeds rho about half
            # the time: within its rate means not clearly above it (the 95 % interval reaches
            # rho; one seed: the rate itself)
            ok = mean == mean and (mean <= rate or (ci == ci and mean - ci <= rate))
            within.append((where(k), ok, f"detection rate {interval_text(mean, ci, n)}"))
        out += split_findings(f"a stealthy attacker at rate {rate:g} still does damage (paired IAE increase over "
                              "no attack, 95 % CI above 0; one seed: the increase)", damage)
        out += split_findings(f"the stealthy best response at rate {rate:g} stays within its rate on the "
                              "evaluation runs (fresh seeds, the study's threshold; mean detection rate at most "
                              "the rate, or its 95 % CI reaching it)", within)
    return out


def record(result: StudyResult) -> dict:
    """What ``study.json`` adds: the noise levels, rates and detector of the study."""
    return {"stealth": {"noise_levels": list(NOISE_LEVELS), "measurement_ratio": 0.5, "rates": list(RATES),
                        "detector": dict(DETECTOR)}}


STUDY = Study(
    name="stealth",
    help="detection rate and damage of each attack under a residual detector; stealthy attackers",
    summary="each defender under noise and a chi-square residual detector: the paper's attacks, the best "
            "response and the stealthy best response at each rate; damage against detection rate",
    sweeps=sweeps(),
    order=120,
    kind="workbench",
    quick={"robots": (2,), "betas": (1.0,)},
    tables=write_table,
    figures=figures,
    summary_text=summary_text,
    findings=findings,
    record=record,
    quick_sweeps=quick_sweeps(),
)
