"""``workbench reproduce``: replay recorded runs of other implementations step by step.

``workbench reproduce authors-dlpc RECORD.npz --out DIR`` runs the paper authors' public DRHRL
learner (:mod:`studies.reproduce.port`, ported index for index) from a record's initial poses,
weights, terminal matrices and seed, and compares every step with the record
(:mod:`studies.reproduce.record` reads it).  docs/reproduce.md describes the setting.
"""

from __future__ import annotations

import hashlib

import click
import numpy as np

from workbench.io import OutputSet, atomic_savefig, atomic_write_json
from workbench.trajectory import Trajectory

from .. import flags as O, outputs as Out, provenance
from ..plots import plt, robot_colours
from . import port
from .compiled import build
from .record import MAX_RECORD_BYTES, load_record

#: Poses that differ from the record by more than this fail the reproduction (exit code 1).
POSE_TOL = 1e-6
#: The files the command writes into its folder.
FILES = ("trajectory.csv", "manifest.json", "comparison.json", "poses.png")
#: The paths: the numpy port, or the same pass generated as C by CasADi.
PATHS = ("reference", "compiled")


@click.group()
def reproduce():
    """Replay recorded runs of other implementations step by step (authors-dlpc: the paper
    authors' public DRHRL script)."""


def _diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| with a non-finite difference (a NaN or overflow on one side only) as +inf."""
    d = np.abs(np.asarray(a, float) - np.asarray(b, float))
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    return np.where(np.isfinite(d), d, np.where(same, 0.0, np.inf))


def _max(d: np.ndarray) -> float:
    return float(d.max()) if d.size else 0.0


def compare(rec, res) -> dict:
    """The reproduction ``res`` against the record ``rec`` (comparison.json).

    Poses and errors are compared at every step start and after the last step, inputs at
    every step, weights after the last step (not for a stuck record, whose final weights are
    where the recorder stopped) and through each step's weight norms (``wnorm``)."""
    n = min(rec.steps_done, res.steps_done)
    rows_rec = np.concatenate([rec.q[:n], rec.q_end[None]]) if n == rec.steps_done else rec.q[:n + 1]
    err_rec = np.concatenate([rec.e[:n], rec.e_end[None]]) if n == rec.steps_done else rec.e[:n + 1]
    dq = _diff(res.q[:n + 1], rows_rec).reshape(n + 1, -1).max(axis=1)  # [n + 1]
    de = _diff(res.e[:n + 1], err_rec)
    du = _diff(res.u[:n], rec.u[:n])
    dwn = _diff(res.wnorm[:n], rec.wnorm[:n])
    final = rec.k_stuck < 0 and n == rec.steps_done
    dw = 0.0
    if final:
        dw = max(_max(_diff(getattr(res.weights, k), getattr(rec.weights, k))) for k in ("Wa", "ba", "Wc", "bc"))
    above = np.nonzero(dq > POSE_TOL)[0]
    first = int(above[0]) if above.size else (n if res.steps_done < rec.steps_done else None)
    return {"max_pose_diff": _max(dq), "max_input_diff": _max(du), "max_weight_diff": max(dw, _max(dwn)),
            "first_step_above_1e-6": first, "steps": int(res.steps_done),
            "steps_recorded": int(rec.steps_done), "max_error_diff": _max(de),
            "max_final_weight_diff": dw if final else None, "max_wnorm_diff": _max(dwn),
            "weights_compared": "final weights and per-step norms" if final else "per-step norms (stuck record)",
            "passes_match": bool(np.array_equal(res.passes[:n], rec.passes[:n])),
            "redraws_match": bool(np.array_equal(res.reinit[:n], rec.reinit[:n])),
            "passes": int(res.passes.sum()), "redraws": int(res.reinit.sum()),
            "stuck_at": None if res.stuck_at < 0 else int(res.stuck_at),
            "pose_diff_per_step": dq.tolist()}


def stream_check(rec) -> bool:
    """Whether the record's initial weights and poses are the draws of its seed (the legacy
    stream the redraws continue)."""
    _, w0, q0 = port.seeded_stream(rec.seed, rec.M)
    return bool(all(np.array_equal(getattr(w0, k), getattr(rec.weights0, k)) for k in ("Wa", "ba", "Wc", "bc"))
                and np.array_equal(q0, rec.q0))


def trajectory(res, rec):
    """The reproduced run as a :class:`~workbench.trajectory.Trajectory` (``run``'s columns):
    inputs in the workbench's convention u = [omega_r - omega, a_r - a] = [-omega, -a] (the
    reference's omega_r = a_r = 0), x1..x4 the script's errors, r its stage cost
    z' Q z + u' R u at each step start."""
    lay = port.layout(rec.M)
    n = res.steps_done
    z = res.e[:, lay.nb].reshape(n + 1, rec.M, 12)  # [n + 1, M, 12]
    u_s = -res.u[:, :, ::-1]  # [n, M, 2]: [a, omega] -> [-omega, -a]
    stage = port.Q_DIAG * (z[:n] ** 2).sum(axis=2) + port.R_DIAG * (res.u ** 2).sum(axis=2)
    zeros = np.zeros_like(u_s)
    return Trajectory(t=port.TAU * np.arange(n + 1), q=res.q, x=res.e, x_n=z, q_ref=res.r, u_s=u_s, u_a=zeros,
                      beta_t=np.zeros((n, rec.M)), r=stage, compute_s=res.step_time,
                      status="ok" if res.stuck_at < 0 else "stuck",
                      reason="" if res.stuck_at < 0 else f"retries never ended at step {res.stuck_at}")


def figure(res, rec, cmp: dict, path, title: str) -> None:
    """Recorded (wide, light) and reproduced (thin, dark) paths, and the largest pose
    difference per step against the 1e-6 tolerance."""
    n = res.steps_done
    k = min(rec.steps_done, n)
    recorded = np.concatenate([rec.q[:k], rec.q_end[None]]) if k == rec.steps_done else rec.q[:k + 1]
    colours = robot_colours(rec.M)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.4), gridspec_kw={"width_ratios": (1.6, 1)})
    for i in range(rec.M):
        ax.plot(recorded[:, i, 0], recorded[:, i, 1], color=colours[i], lw=5, alpha=0.35,
                label="recorded" if i == 0 else None)
        ax.plot(res.q[:, i, 0], res.q[:, i, 1], color=colours[i], lw=1.1, ls="--",
                label="reproduced" if i == 0 else None)
        ax.plot(*res.q[0, i, :2], "o", color=colours[i], ms=4)
    ax.plot(res.r[:, 0], res.r[:, 1], "k:", lw=1, label="reference")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_title("paths (o: start)")
    ax.legend(fontsize=8, loc="best")
    diff = np.maximum(np.asarray(cmp["pose_diff_per_step"], float), 1e-18)
    bx.semilogy(port_t(len(diff)), diff, "k-", lw=1)
    bx.axhline(POSE_TOL, color="r", ls="--", lw=1, label="tolerance 1e-6")
    bx.set_xlabel("t [s]")
    bx.set_ylabel("max |pose reproduced - recorded|")
    bx.set_title("pose difference (floor 1e-18)")
    bx.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    atomic_savefig(path, fig)
    plt.close(fig)


def port_t(k: int) -> np.ndarray:
    return port.TAU * np.arange(k)


@reproduce.command("authors-dlpc")
@click.argument("record", metavar="RECORD", type=O.InputFile(max_bytes=MAX_RECORD_BYTES))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--path", "path_", type=click.Choice(PATHS), default="reference", show_default=True,
              help="reference: the numpy port; compiled: the same pass as C generated by CasADi.")
@click.option("--quiet", is_flag=True, help="No summary on stdout.")
@Out.force_option
def authors_dlpc(record, out, path_, quiet):
    """Replay a record of the authors' DRHRL script (dlpc_online_train_scales_to_10000.py) step
    by step from its initial poses, weights, P_terminal and seed, and write trajectory.csv
    (run's columns), comparison.json, manifest.json and poses.png to OUT; exit code 1 when a
    pose differs from the record by more than 1e-6."""
    rec = load_record(record)
    Out.check_out_dir(out, files=FILES, command="reproduce")
    started = provenance.now()
    path_info = {"requested": path_, "used": "reference", "note": ""}
    stepper = None
    if path_ == "compiled":
        stepper, path_info["used"], path_info["note"] = build(rec.desired_f, rec.P)
        if path_info["note"]:
            click.echo(f"note: {path_info['note']}", err=True)
    res = port.reproduce(rec.setting(), stepper)
    cmp = compare(rec, res)
    cmp["initial_draws_match_seed"] = stream_check(rec)
    per_pred = res.step_time / (np.maximum(res.predictions, 1) * rec.M)
    rec_per_pred = rec.step_time[:rec.steps_done] / (rec.passes[:rec.steps_done] * port.HORIZON * rec.M)
    cmp["us_per_robot_per_prediction"] = {"this_port": float(np.median(per_pred) * 1e6) if per_pred.size else None,
                                          "recorded_script": float(np.median(rec_per_pred) * 1e6)
                                          if rec_per_pred.size else None}
    failed = cmp["first_step_above_1e-6"] is not None
    path = Out.prepare_out_dir(out, files=FILES, command="reproduce")
    outputs = OutputSet(path, "reproduce")
    outputs.begin(FILES, old=(outputs.files() or FILES) if outputs.owner() == "reproduce" else ())
    trajectory(res, rec).to_csv(path / "trajectory.csv")
    atomic_write_json(path / "comparison.json", cmp)
    with open(record, "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    manifest = {"command": "reproduce authors-dlpc", "record": str(record), "record_sha256": digest,
                "path": path_info, "robots": rec.M, "steps": res.steps_done, "steps_done": rec.steps_done,
                "k_stuck": rec.k_stuck, "seed": rec.seed, "pose_tolerance": POSE_TOL,
                "status": "mismatch" if failed else "reproduced",
                "random_stream": "numpy legacy MT19937 (np.random.RandomState(seed)), as the script draws",
                "files": sorted(FILES), "started": started, "finished": provenance.now(), **provenance.provenance()}
    title = (f"authors-dlpc {rec.path.rsplit('/', 1)[-1]}: {rec.M} robots, seed {rec.seed}, "
             f"{res.steps_done} steps, {path_info['used']} path")
    figure(res, rec, cmp, path / "poses.png", title)
    outputs.commit(lambda staged: atomic_write_json(staged, manifest))
    if not quiet:
        def g(v):
            return "-" if v is None else f"{v:.3g}"
        click.echo(f"{'mismatch' if failed else 'reproduced'}: {res.steps_done} steps, max pose diff "
                   f"{g(cmp['max_pose_diff'])}, input {g(cmp['max_input_diff'])}, weights "
                   f"{g(cmp['max_weight_diff'])}, first step above 1e-6: {g(cmp['first_step_above_1e-6'])} -> {path}")
    if failed:
        # SystemExit, not click's Exit: studies.cli.main drops the return code of a command
        raise SystemExit(1)
