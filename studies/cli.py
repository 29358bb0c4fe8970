"""The ``workbench`` command.

Every subcommand validates all of its input before it writes anything; bad input prints one
line naming the field and exits with code 2, without a traceback.
"""

from __future__ import annotations

import sys

import click

from workbench.errors import ConfigError

from . import options as O


#: Subcommands defined in their own modules, imported only when used.
LAZY_COMMANDS = {
    "lmi": "studies.lmi_command:lmi",
    "train": "studies.train_command:train",
    "train-attacker": "studies.attacker_command:train_attacker",
    "sweep": "studies.sweep:sweep",
    "study": "studies.named:study",
    "bench": "studies.bench:bench",
}


class LazyGroup(click.Group):
    """A click group whose heavier subcommands are imported on first use."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        if name in LAZY_COMMANDS:
            import importlib

            module, attr = LAZY_COMMANDS[name].split(":")
            try:
                return getattr(importlib.import_module(module), attr)
            except ModuleNotFoundError as exc:
                if exc.name != module:
                    raise
                return None
        return super().get_command(ctx, name)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="dslc-workbench")
def cli():
    """Comparison workbench for distributed secure control of multi-robot teams under
    stealthy actuator attacks: DSLC (attacker-actor-critic), DRHRL, DRMPC (CasADi/IPOPT min-max)
    and an LQR baseline on one common problem definition."""


@cli.command()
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


@cli.command()
def controllers():
    """List the registered back-ends."""
    from solvers.registry import available

    for name in available():
        click.echo(name)


def main(argv=None) -> int:
    """Entry point: ConfigError -> one line on stderr and exit code 2."""
    try:
        cli.main(args=argv, prog_name="workbench", standalone_mode=False)
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        return 2
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.UsageError as exc:
        # One line, like every other bad input (click would print a usage header too).
        click.echo(f"error: {exc.format_message()}", err=True)
        return 2
    except click.ClickException as exc:
        exc.show()
        return 2
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
