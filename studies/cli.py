"""The ``workbench`` command.

Every subcommand validates all of its input before it writes anything; bad input prints one
line naming the field and exits with code 2, without a traceback.  Every ``click.Choice`` of
every subcommand gets a did-you-mean and every ``click.Path`` the path checks
(:func:`studies.options.upgrade_params`); an unknown subcommand gets a did-you-mean too.
"""

from __future__ import annotations

import sys

import click

from workbench.errors import ConfigError



#: Subcommands defined in their own modules, imported only when used.
LAZY_COMMANDS = {
    "run": "studies.run_command:run",
    "lmi": "studies.lmi_command:lmi",
    "train": "studies.train_command:train",
    "train-attacker": "studies.attacker_command:train_attacker",
    "sweep": "studies.sweep:sweep",
    "study": "studies.named:study",
    "bench": "studies.bench:bench",
    "plot": "studies.plot_command:plot",
    "reproduce": "studies.reproduce:reproduce",
}


class LazyGroup(click.Group):
    """A click group whose heavier subcommands are imported on first use."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        from .options import upgrade_params

        if name in LAZY_COMMANDS:
            import importlib

            module, attr = LAZY_COMMANDS[name].split(":")
            try:
                return upgrade_params(getattr(importlib.import_module(module), attr))
            except ModuleNotFoundError as exc:
                if exc.name != module:
                    raise
                return None
        cmd = super().get_command(ctx, name)
        return None if cmd is None else upgrade_params(cmd)

    def resolve_command(self, ctx, args):
        name = args[0] if args else None
        if name is not None and not name.startswith("-") and self.get_command(ctx, name) is None:
            from workbench.validation import choice_error

            raise choice_error("command", name, self.list_commands(ctx))
        return super().resolve_command(ctx, args)

    def format_commands(self, ctx, formatter):
        """Each command's first sentence whole (click cuts it at 45 characters)."""
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(limit=300)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="dslc-workbench")
def cli():
    """Comparison workbench for distributed secure control of multi-robot teams under
    stealthy actuator attacks: DSLC (attacker-actor-critic), DRHRL, DRMPC (CasADi min-max MPC:
    exact-Hessian SQP, IPOPT as fallback)
    and an LQR baseline on one common problem definition."""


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
