r"""``workbench bench``: every back-end's control step timed side by side on the same problems.

For each team size M one :class:`~workbench.Problem` is built (the paper graph, a formation,
attack probability :math:`\beta`, the paper's linear attack) and every selected back-end runs
on it through the registry and the common :class:`~workbench.controller.Controller`
interface, in one process.  The rows are the bench variants each registered back-end declares
(:class:`solvers.registry.BenchVariant`: its options, whether ``--iterations`` applies, whether
``--drmpc-max`` caps it, which row its ratio column divides by); the built-ins declare

``dslc``
    DSLC control step with online learning (``iterations`` = :math:`h_m` passes over
    :math:`t_p` per control call).
``dslc-deploy``
    DSLC deployment step: ``learn=False``, the actor only.
``dslc-costate``, ``dslc-costate-reference``
    DSLC with the costate critic (``critic="costate"``, the authors' form; solvers/dslc.py):
    the compiled kernel (ratio column: to ``dslc``, the value learner) and the numpy reference
    path (ratio: to ``dslc-costate``).
``drhrl``, ``drhrl-costate``
    DRHRL control step with learning (DSLC without the attacker), value and costate critic
    (ratio: to ``drhrl``).
``drmpc``
    DRMPC step (CasADi/IPOPT min-max per robot); only for M <= ``--drmpc-max`` (default 6),
    larger teams get a ``skipped`` row with the reason.

and the bench adds its own

``simulator``
    The bare simulator step without any controller: measurement :math:`x = h(q, q_r)`,
    the gather of :math:`x_{N_i}`, the model parameters, the attack, and the RK4 integration
    of the plant over :math:`t_c` (``u_s = 0``).

Timing.  A controller is timed inside a real closed loop (:func:`workbench.simulator.simulate`
on a problem of ``warmup + repeats`` control steps): the simulator times each ``act`` call
with :func:`time.perf_counter`, the first ``warmup`` samples are dropped (first-call costs:
CasADi/IPOPT set-up, caches), the rest are the samples.  So a back-end sees realistic,
changing states (DRMPC's warm start is not flattered by re-solving one state).  The state
between calls evolves as in any run; a run that diverges keeps the samples it produced and its
row says ``diverged``.

Memory.  ``peak_mib`` is the :mod:`tracemalloc` peak (Python and numpy allocations, which numpy
reports to tracemalloc) over a separate, untimed pass: ``reset`` plus two ``act`` calls on an
observation built like the simulator builds it, from ``problem.initial_state``.  It is the
controller's own working memory (CasADi/IPOPT's C++ allocations are not traced).
``maxrss_mib`` is the process's ``ru_maxrss`` after the row (monotone over the run: it
includes everything measured before).

Statistics per row: median, 10th and 90th percentiles of the per-step time [ms] and the same
per robot [us]; per back-end, the fitted log-log exponent :math:`a` of
:math:`\text{median} \propto M^a` over the sizes M >= 100 (``np.polyfit`` on
:math:`\log M`, NaN with fewer than two such sizes); in ``ratio_drmpc_dslc``, on the rows whose
variant names one (``ratio_to``), the ratio of its median to that row's at the same M (DRMPC
to DSLC, the costate learners to the value learners).  A learner's note names the kernel it
used (``kernel=c`` or ``kernel=reference``).

Threads.  The OpenBLAS pools that numpy and scipy loaded are pinned to one thread
in-process (``openblas_set_num_threads`` through ctypes; threadpoolctl is not a dependency),
and ``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS``/``MKL_NUM_THREADS`` are set to 1 for any
library loaded later.  The settings in force are recorded in ``bench.json``.
"""

from __future__ import annotations

import os

# Why here: a fresh `python -m studies.bench`-style process honours these before numpy loads;
# under the CLI numpy is already loaded, so the pools are also pinned via ctypes below.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv
import ctypes
import io
import math
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import click
import numpy as np

from solvers import registry
from workbench import AttackSpec, Graph, Problem, Timing
from workbench import validation as V
from workbench.attacks import draw_activation
from workbench.errors import ConfigError
from workbench.io import atomic_savefig, atomic_write_json, atomic_write_text
from workbench.simulator import Simulator, simulate
from workbench.tasks import Task

from .flags import parse_names, parse_values
from .outputs import check_out_writable, force_option, prepare_out_dir

#: The bench's own row: the bare simulator step, no controller.
SIMULATOR = "simulator"


def known_backends() -> tuple[str, ...]:
    """The row labels: every registered back-end's declared bench variants
    (:func:`solvers.registry.bench_variants`, in registration order), then ``simulator``."""
    return (*registry.bench_variants(), SIMULATOR)


#: The labels at import (the CLI's default and help); :func:`known_backends` sees later registrations.
BACKENDS = known_backends()
#: The CSV columns, in order (documented in the module docstring and BASELINE.md).
COLUMNS = ("backend", "robots", "repeats", "median_ms", "p10_ms", "p90_ms", "median_us_per_robot",
           "p10_us_per_robot", "p90_us_per_robot", "peak_mib", "maxrss_mib", "exponent_m100",
           "ratio_drmpc_dslc", "status", "note")
DEFAULT_ROBOTS = (2, 6, 100, 1000, 10000)


# --------------------------------------------------------------------------- threads, machine
def _openblas_libraries() -> list[str]:
    try:
        with open("/proc/self/maps") as fh:
            return sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []


def pin_threads(n: int = 1) -> dict:
    """Pin every loaded OpenBLAS pool to ``n`` threads; return the settings in force.

    Returns a dictionary with the thread environment variables and, per OpenBLAS library
    found in the process, its thread count after pinning (``-1`` if it exposes no getter).
    """
    import scipy.linalg  # noqa: F401  (load scipy's own OpenBLAS so it is pinned as well)

    pools = {}
    for path in _openblas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        got = -1
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                setter = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                getter = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                if setter is not None and getter is not None:
                    setter(ctypes.c_int(n))
                    got = int(getter())
                    break
            if got != -1:
                break
        pools[Path(path).name] = got
    env = {k: os.environ.get(k, "") for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    return {"environment": env, "openblas_pools": pools}


def machine() -> dict:
    """A short description of the machine and the software versions."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as fh:
            mem = f"{int(fh.readline().split()[1]) / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    versions = {"python": platform.python_version(), "numpy": np.__version__}
    for mod in ("scipy", "casadi"):
        try:
            versions[mod] = __import__(mod).__version__
        except ImportError:
            versions[mod] = "missing"
    return {"cpu": cpu, "cores": os.cpu_count(), "memory": mem, "platform": platform.platform(), **versions}


# --------------------------------------------------------------------------- problem, loops
def bench_problem(robots: int, *, beta: float = 0.5, steps: int = 10):
    """The benchmark problem: paper graph, formation, linear attack, ``steps`` control steps."""
    t = Timing()
    return Problem(robots=robots, task=Task(kind="formation"), graph=Graph(preset="paper"),
                   timing=Timing(duration=steps * t.control_interval),
                   attack=AttackSpec(model="linear", probability=beta))


def observation(problem, q: np.ndarray, t: float, step: int = 0):
    """The Observation the simulator would build at time t from poses q [M, NQ]
    (:meth:`workbench.simulator.Simulator.observe`)."""
    return Simulator(problem, None).observe(q, t, step)


def _time_simulator(problem, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Per-step times [s] of the simulator's own work at u_s = 0 (see the module docstring)."""
    p, timing = problem, problem.timing
    n = timing.n_control
    q = p.initial_state(rng)
    act = draw_activation(rng, p.beta, n)
    sim = Simulator(p, None)
    sim.attack.reset(p, np.random.default_rng(rng.integers(2**63)))
    box_a = p.limits.attack_box
    us = np.zeros((p.robots, p.robot.NU))
    times = np.zeros(n)
    for k in range(n):
        t = k * timing.control_interval
        start = time.perf_counter()
        obs = sim.observe(q, t, k)
        ua = np.clip(sim.attack(t, obs.x, obs.x_n), -box_a, box_a)
        q = sim.advance(q, us + act[k][:, None] * ua, t)
        times[k] = time.perf_counter() - start
        if not np.isfinite(q).all():
            return times[:k + 1], "diverged"
    return times, "ok"


def _peak_mib(problem, factory, seed: int) -> float:
    """tracemalloc peak [MiB] of reset + two act calls of a fresh controller."""
    rng = np.random.default_rng(seed)
    obs = observation(problem, problem.initial_state(rng), 0.0)
    controller = factory()
    tracemalloc.start()
    try:
        controller.reset(problem, np.random.default_rng(seed + 1))
        controller.act(obs)
        controller.act(obs)
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def _maxrss_mib() -> float:
    # Linux reports ru_maxrss in KiB (macOS in bytes).
    scale = 1.0 if sys.platform == "darwin" else 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**20


def _row(backend, robots, samples=None, peak=float("nan"), status="ok", note=""):
    row = dict.fromkeys(COLUMNS, float("nan"))
    row.update(backend=backend, robots=int(robots), repeats=0, status=status, note=note, maxrss_mib=_maxrss_mib(),
               peak_mib=peak)
    if samples is not None and len(samples):
        ms = 1e3 * np.asarray(samples)
        p10, med, p90 = np.percentile(ms, [10, 50, 90])
        row.update(repeats=len(ms), median_ms=med, p10_ms=p10, p90_ms=p90, median_us_per_robot=1e3 * med / robots,
                   p10_us_per_robot=1e3 * p10 / robots, p90_us_per_robot=1e3 * p90 / robots)
    return row


def loglog_exponent(robots, median_ms, min_robots: int = 100) -> float:
    """Slope a of log(median) = a log(M) + b over the sizes M >= ``min_robots`` (NaN if < 2)."""
    m, t = np.asarray(robots, float), np.asarray(median_ms, float)
    keep = (m >= min_robots) & np.isfinite(t) & (t > 0)
    if len(np.unique(m[keep])) < 2:
        return float("nan")
    return float(np.polyfit(np.log(m[keep]), np.log(t[keep]), 1)[0])


def local_exponents(rows) -> dict:
    """Per back-end, the slope between consecutive measured sizes: {"100->1000": a, ...}."""
    out = {}
    for backend in dict.fromkeys(r["backend"] for r in rows):
        mine = sorted((r for r in rows if r["backend"] == backend and r["repeats"] > 0), key=lambda r: r["robots"])
        out[backend] = {f"{a['robots']}->{b['robots']}": math.log(b["median_ms"] / a["median_ms"])
                        / math.log(b["robots"] / a["robots"]) for a, b in zip(mine, mine[1:])}
    return out


def sources() -> dict:
    """git HEAD and short sha256 of the back-end sources, so a later run knows what it compares."""
    import hashlib
    import subprocess

    root = Path(__file__).resolve().parent.parent
    out = {}
    try:
        out["git_head"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                         timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out["git_head"] = ""
    for path in sorted((root / "solvers").rglob("*.py")):  # back-ends may be packages (solvers/drmpc/)
        out[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return out


# --------------------------------------------------------------------------- the benchmark
#: Most timed (``--repeats``) or untimed (``--warmup``) control steps per (back-end, M).
MAX_BENCH_STEPS = 10_000


def check_inputs(robots, repeats, backends, drmpc_max, warmup, beta, iterations, seed: int = 0) -> tuple:
    """Validate the options; raise ConfigError naming the field.  ``seed`` is a Generator's
    seed as every command takes it (:func:`workbench.validation.seed`); the team sizes and beta
    follow the problem's and the attack's rules."""
    V.seed("--seed", seed)
    robots = tuple(robots)
    if not robots or any(isinstance(m, bool) or not isinstance(m, (int, np.integer)) for m in robots):
        raise ConfigError("--robots", f"must be a comma list of integers, got {robots!r}")
    for m in robots:
        V.team_size("--robots", m)
    if len(set(robots)) != len(robots):
        raise ConfigError("--robots", f"sizes must be distinct, got {robots!r}")
    # the upper ends: MAX_BENCH_STEPS timed or warm-up steps per (back-end, M) is hours at the
    # slowest back-end; h_m and the team sizes as the controllers and the problem allow them
    for name, value, low, high in (("--repeats", repeats, 1, MAX_BENCH_STEPS), ("--warmup", warmup, 0, MAX_BENCH_STEPS),
                                   ("--drmpc-max", drmpc_max, 0, V.MAX_ROBOTS), ("--iterations", iterations, 1, 1000)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
            raise ConfigError(name, f"must be an integer in [{low}, {high}], got {value!r}")
    backends, known = tuple(backends), known_backends()
    bad = [b for b in backends if b not in known]
    if not backends or bad or len(set(backends)) != len(backends):
        raise ConfigError("--backends", f"must be distinct names among {', '.join(known)}; got {','.join(backends)!r}")
    if np.ndim(beta) != 0:
        raise ConfigError("--beta", f"must be one number in [0, 1] (every robot's), got {beta!r}")
    V.probability("--beta", beta)
    return tuple(int(m) for m in robots), backends


def run_bench(robots=DEFAULT_ROBOTS, *, repeats: int = 20, backends=None, drmpc_max: int = 6, warmup: int = 3,
              beta: float = 0.5, iterations: int = 1, seed: int = 0, progress=None) -> list[dict]:
    """Time every back-end at every team size; return one row (dict over :data:`COLUMNS`) each.

    Parameters
    ----------
    robots : sequence of int
        Team sizes M.
    repeats : int
        Timed control steps per (back-end, M), after ``warmup`` untimed ones.
    backends : sequence of str, optional
        Subset of :func:`known_backends` (default: all).
    drmpc_max : int
        Largest M at which a ``capped`` back-end (DRMPC) runs (larger: a ``skipped`` row).
    beta : float
        Attack probability of every robot.
    iterations : int
        h_m of the back-ends whose bench variant declares ``iterations`` (DSLC, DRHRL).
    seed : int
        Seed of every run's Generator (the same initial state and activations for every back-end).
    progress : callable, optional
        Called with a one-line message before each measurement.
    """
    backends = known_backends() if backends is None else backends
    robots, backends = check_inputs(robots, repeats, backends, drmpc_max, warmup, beta, iterations, seed)
    variants = registry.bench_variants()
    say = progress or (lambda msg: None)
    rows = []
    for m in robots:
        problem = bench_problem(m, beta=beta, steps=warmup + repeats)
        for label in backends:
            say(f"{label} M={m}")
            if label == SIMULATOR:
                times, status = _time_simulator(problem, np.random.default_rng(seed))
                rows.append(_row(label, m, times[warmup:], status=status,
                                 note="measure + gather + params + attack + RK4 over t_c; no controller"))
            else:
                name, variant = variants[label]
                rows.append(_controller_row(problem, label, name, variant, warmup=warmup, drmpc_max=drmpc_max,
                                            iterations=iterations, seed=seed))
    _annotate(rows, {label: v.ratio_to for label, (_, v) in variants.items() if v.ratio_to})
    return rows


def _controller_row(problem, label: str, name: str, variant, *, warmup: int, drmpc_max: int, iterations: int,
                    seed: int) -> dict:
    """The row of one declared bench variant at one team size (skipped, error or timed)."""
    m = problem.robots
    if variant.capped and m > drmpc_max:
        return _row(label, m, status="skipped", note=f"M = {m} > --drmpc-max {drmpc_max}")
    opts = {**variant.options, **({"iterations": iterations} if variant.iterations else {})}
    try:
        factory = (lambda: registry.make_controller(name, **opts))
        factory()  # import and option check before any timing
    except (ImportError, ConfigError, TypeError) as exc:
        return _row(label, m, status="skipped", note=f"unavailable: {type(exc).__name__}: {exc}")
    try:
        return _timed_row(problem, label, factory, warmup=warmup, seed=seed,
                          note=f"iterations={iterations}" if variant.iterations else "")
    except Exception as exc:  # a failing back-end is a row, not a lost benchmark
        return _row(label, m, status="error", note=f"{type(exc).__name__}: {exc}")


def _timed_row(problem, label: str, factory, *, warmup: int, seed: int, note: str) -> dict:
    """A closed loop of a fresh controller (its act times after ``warmup``) and its memory pass."""
    ctrl = factory()
    traj = simulate(problem, ctrl, np.random.default_rng(seed))
    used = getattr(ctrl, "kernel_used", None)
    if used is not None:
        note = f"{note}; kernel={used}".lstrip("; ")
    if traj.status != "ok":
        note = f"{note}; {traj.status}: {traj.reason}".lstrip("; ")
    peak = _peak_mib(problem, factory, seed)
    return _row(label, problem.robots, traj.compute_s[warmup:], peak, status=traj.status, note=note)


def _annotate(rows: list[dict], ratio_to: dict | None = None) -> None:
    """Fill the per-back-end exponent and the ratio column in place: a row whose label has an
    entry in ``ratio_to`` (default: the registry's declared ``ratio_to``) gets its median over
    that label's median at the same M."""
    if ratio_to is None:
        ratio_to = {label: v.ratio_to for label, (_, v) in registry.bench_variants().items() if v.ratio_to}
    for backend in {r["backend"] for r in rows}:
        mine = [r for r in rows if r["backend"] == backend and r["repeats"] > 0]
        a = loglog_exponent([r["robots"] for r in mine], [r["median_ms"] for r in mine])
        for r in rows:
            if r["backend"] == backend:
                r["exponent_m100"] = a
    medians = {(r["backend"], r["robots"]): r["median_ms"] for r in rows if r["repeats"] > 0}
    for r in rows:
        base = medians.get((ratio_to.get(r["backend"]), r["robots"]))
        if r["repeats"] > 0 and base is not None:
            r["ratio_drmpc_dslc"] = r["median_ms"] / base


# --------------------------------------------------------------------------- output
def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def to_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in COLUMNS])
    return buf.getvalue()


def table(rows) -> str:
    """A fixed-width text table of the rows."""
    head = ("backend", "M", "n", "median ms", "p10 ms", "p90 ms", "us/robot", "peak MiB", "exp", "MPC/DSLC", "status")
    lines = ["  ".join(f"{h:>11}" for h in head)]
    for r in rows:
        vals = (r["backend"], r["robots"], r["repeats"], r["median_ms"], r["p10_ms"], r["p90_ms"],
                r["median_us_per_robot"], r["peak_mib"], r["exponent_m100"], r["ratio_drmpc_dslc"], r["status"])
        lines.append("  ".join(f"{(_fmt(v) if isinstance(v, float) else str(v)):>11}" for v in vals))
    return "\n".join(lines)


def plot(rows, path) -> None:
    """Median time per step against M, log-log, with p10-p90 bars; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for backend in dict.fromkeys(r["backend"] for r in rows):
        mine = sorted((r for r in rows if r["backend"] == backend and r["repeats"] > 0), key=lambda r: r["robots"])
        if not mine:
            continue
        m = np.array([r["robots"] for r in mine])
        med = np.array([r["median_ms"] for r in mine])
        err = np.array([[r["median_ms"] - r["p10_ms"] for r in mine], [r["p90_ms"] - r["median_ms"] for r in mine]])
        a = mine[0]["exponent_m100"]
        label = backend + ("" if math.isnan(a) else f" (M^{a:.2f})")
        ax.errorbar(m, med, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("robots M")
    ax.set_ylabel("time per control step [ms] (median, p10-p90)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # every row skipped (e.g. --drmpc-max 0): nothing to name
        ax.legend(fontsize=8)
    try:
        atomic_savefig(path, fig)
    finally:
        plt.close(fig)


@click.command()
@click.option("--robots", "robots_text", default=",".join(map(str, DEFAULT_ROBOTS)), show_default=True,
              help="Comma list of team sizes M.")
@click.option("--repeats", type=int, default=20, show_default=True, help="Timed control steps per back-end and M.")
@click.option("--warmup", type=int, default=3, show_default=True, help="Untimed control steps before them.")
@click.option("--backends", "backends_text", default=None, show_default=",".join(BACKENDS),
              help=f"Comma list among {', '.join(BACKENDS)} (the registered back-ends' bench variants).")
@click.option("--drmpc-max", type=int, default=6, show_default=True, help="Largest M at which DRMPC runs.")
@click.option("--iterations", type=int, default=1, show_default=True, help="h_m of DSLC and DRHRL.")
@click.option("--beta", type=float, default=0.5, show_default=True, help="Attack probability of every robot.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every run.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Output folder (bench.csv, bench.png, bench.json).")
@click.option("--quiet", is_flag=True, help="No table on stdout.")
@force_option
def bench(robots_text, repeats, warmup, backends_text, drmpc_max, iterations, beta, seed, out, quiet):
    """Time DSLC (learning and deployment), DRHRL, DRMPC and the bare simulator step on the
    same problems, for each team size; write bench.csv, bench.png and bench.json."""
    robots = parse_values(robots_text, "--robots", integer=True)  # bounded and deduplicated like every list
    known = known_backends()
    backends = parse_names(",".join(known) if backends_text is None else backends_text, "--backends", known)
    check_inputs(robots, repeats, backends, drmpc_max, warmup, beta, iterations, seed)
    check_out_writable(out)
    threads = pin_threads(1)
    say = None if quiet else (lambda msg: click.echo(f"  timing {msg}", err=True))
    rows = run_bench(robots, repeats=repeats, backends=backends, drmpc_max=drmpc_max, warmup=warmup, beta=beta,
                     iterations=iterations, seed=seed, progress=say)
    path = prepare_out_dir(out)
    atomic_write_text(path / "bench.csv", to_csv(rows))
    plot(rows, path / "bench.png")
    meta = {"command": "workbench bench " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "workbench bench",
            "argv": sys.argv, "machine": machine(), "threads": threads, "columns": list(COLUMNS),
            "options": {"robots": list(robots), "repeats": repeats, "warmup": warmup, "backends": list(backends),
                        "drmpc_max": drmpc_max, "iterations": iterations, "beta": beta, "seed": seed},
            "exponents_m100": {b: next((r["exponent_m100"] for r in rows if r["backend"] == b), None) for b in backends},
            "local_exponents": local_exponents(rows), "sources": sources(),
            "peak_mib": "tracemalloc peak of reset + 2 act calls (Python + numpy allocations)",
            "maxrss_mib": "process ru_maxrss after the row (monotone)"}
    atomic_write_json(path / "bench.json", meta)
    if not quiet:
        mach = meta["machine"]
        click.echo(f"machine: {mach['cpu']}, {mach['cores']} cores, {mach['memory']}; threads: {threads}")
        click.echo(table(rows))
        click.echo(f"wrote {path / 'bench.csv'}, {path / 'bench.png'}, {path / 'bench.json'}")
