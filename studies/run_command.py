"""``workbench run``: one closed-loop run written to a folder (trajectory, metrics, manifest, figure)."""

from __future__ import annotations

import click

from . import options as O


@click.command()
@O.problem_options
@click.option("--controller", default="lqr", show_default=True, help="Back-end name (see `workbench controllers`).")
@click.option("--policy", type=click.Path(dir_okay=False), default=None, help="Saved policy .npz to deploy (learners).")
@click.option("--no-learn", is_flag=True, help="Deploy the policy without online learning (learners).")
@click.option("--init", "init", default=None,
              help="Initial weights of a learner (dslc, drhrl, frozen): certificate (default), nominal, random, zeros.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--no-plot", is_flag=True, help="Skip trajectory.png.")
@click.option("--quiet", is_flag=True, help="No summary on stdout.")
def run(controller, policy, no_learn, init, out, no_plot, quiet, config_path, **flags):
    """Simulate one closed-loop run and write trajectory.csv, metrics.csv, manifest.json and
    trajectory.png to OUT."""
    from workbench import config as wb_config
    from workbench.io import atomic_write_json, atomic_write_text

    from . import plots, provenance, runner

    cfg = O.load_config(config_path, **flags)
    opts = {}
    if policy is not None:
        opts["policy"] = policy
    if no_learn:
        opts["learn"] = False
    if init is not None:
        opts["init"] = init
    O.check_out_writable(out)
    built = runner.build(cfg, controller, opts)
    started = provenance.now()
    result = runner.run(cfg, controller, opts, built=built)
    path = O.prepare_out_dir(out)
    result.trajectory.to_csv(path / "trajectory.csv")
    frame = result.metrics.to_pandas()
    frame.insert(0, "controller", controller)
    atomic_write_text(path / "metrics.csv", frame.to_csv(index=False, float_format="%.9g"))
    manifest = {"command": "run", "controller": controller, "controller_options": opts,
                "controller_manifest": result.controller.manifest(), "config": wb_config.to_dict(cfg),
                "seed": cfg.seed, "status": result.trajectory.status, "reason": result.trajectory.reason,
                "started": started, "finished": provenance.now(), **provenance.provenance()}
    atomic_write_json(path / "manifest.json", manifest)
    if not no_plot:
        plots.trajectory_figure(result.trajectory, path / "trajectory.png",
                                title=f"{controller}, {cfg.problem.task.kind}, M={cfg.problem.robots}, beta={cfg.problem.attack.probability}")
    if not quiet:
        m = result.metrics
        click.echo(f"{controller}: status {m.status}  IAE {m.iae:.4g}  ITAE {m.itae:.4g}  Jc {m.jc:.4g}  "
                   f"completion {m.completion_time:.3g} s  compute median {m.compute_ms_median:.3g} ms  -> {path}")
