"""The ``workbench`` command.

Every subcommand validates all of its input before it writes anything; bad input prints one
line naming the field and exits with code 2, without a traceback.  Every ``click.Choice`` of
every subcommand gets a did-you-mean and every ``click.Path`` the path checks
(:func:`studies.flags.upgrade_params`); an unknown subcommand gets a did-you-mean too.
"""

from __future__ import annotations

import errno
import os
import signal
import sys
import threading

import click

from solvers.registry import available
from workbench.errors import ConfigError
from workbench.io import WRITE_CAUSES, OutputError
from workbench.validation import choice_error

from .flags import upgrade_params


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
    "report": "studies.report.command:report",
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
    for name in available():
        click.echo(name)


def main(argv=None) -> int:
    """Entry point: ConfigError -> one line on stderr and exit code 2; a fault of the file
    system or the environment (full disk, file-size limit, stdout that cannot be written, a
    deleted working directory, a lost Dask scheduler) -> one line naming the path or the
    variable and exit code 1 (files are written atomically: nothing is left half-written)."""
    _standard_streams()
    _check_mpl_backend()
    try:
        os.getcwd()
    except OSError:
        _say("error: the working directory no longer exists (cd to an existing folder)")
        return 1
    args = sys.argv[1:] if argv is None else list(argv)
    _quiet_dask_client(args)
    # SIGTERM unwinds the command as Ctrl-C does (temporary files removed, one line, 143)
    # instead of killing it where it stands; a handler someone else installed is kept.
    own = (threading.current_thread() is threading.main_thread()
           and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)
    if own:
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        code = _dispatch(argv, args)
    finally:
        if own:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    return _flush_stdout(code)


class Terminated(BaseException):
    """SIGTERM received by the command (raised in the main thread by :func:`_on_sigterm`)."""


def _on_sigterm(signum, frame):
    raise Terminated


def _dispatch(argv, args) -> int:
    try:
        cli.main(args=argv, prog_name="workbench", standalone_mode=False)
    except ConfigError as exc:
        _say(f"error: {exc}")
        return 2
    except click.exceptions.Abort:
        _say("aborted")
        return 130
    except click.UsageError as exc:
        # One line, like every other bad input (click would print a usage header too).
        _say(f"error: {exc.format_message()}")
        return 2
    except click.ClickException as exc:
        try:
            exc.show()
        except (OSError, ValueError):
            pass
        return 2
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except KeyboardInterrupt:
        _say("interrupted")
        return 130
    except Terminated:
        _say("terminated (SIGTERM): stopped; files already written are whole")
        return 143
    except BaseException as exc:  # noqa: BLE001 - only the environment's faults become one line
        line = _fault_line(exc, args)
        if line is None:
            raise
        if line:
            _say(line)
        return 1
    return 0


#: Control characters written as escapes, so that a path holding a newline keeps the message one line.
_CONTROL = {**{c: f"\\x{c:02x}" for c in range(32)}, 9: "\\t", 10: "\\n", 13: "\\r", 127: "\\x7f"}


def _say(line: str) -> None:
    """``line`` on stderr, control characters escaped; nothing if stderr cannot be written (the
    exit code still says it)."""
    try:
        click.echo(line.translate(_CONTROL), err=True)
    except (OSError, ValueError):
        pass


def _standard_streams() -> None:
    """Put /dev/null on any of the standard descriptors 0-2 that is closed.

    With a descriptor closed, the next file the process opens would get its number, and what a
    library prints to stderr would land in an output file; Python also sets ``sys.stderr`` to
    None, which made ``run`` exit 1 with nothing said."""
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            null = os.open(os.devnull, os.O_RDWR)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
    if sys.stdout is None:
        sys.stdout = open(1, "w", closefd=False)
    if sys.stderr is None:
        sys.stderr = open(2, "w", closefd=False)


def _check_mpl_backend() -> None:
    """``MPLBACKEND`` naming no backend made matplotlib's import fail: use Agg and say so."""
    name = os.environ.pop("MPLBACKEND", None)
    if name is None:
        return
    from matplotlib import rcsetup   # imported without the variable, so it cannot fail on it

    try:
        rcsetup.validate_backend(name)
    except ValueError:
        _say(f"warning: MPLBACKEND={name!r} is not a matplotlib backend; figures use Agg")
        name = "Agg"
    os.environ["MPLBACKEND"] = name   # for workers spawned later


def _stdout_fault() -> OSError | None:
    """The error of flushing stdout, if any (stdout then goes to /dev/null, so that Python's
    own flush at exit does not print a second error)."""
    try:
        sys.stdout.flush()
    except OSError as exc:
        _silence_stdout()
        return exc
    except (ValueError, AttributeError):
        return None
    return None


def _silence_stdout() -> None:
    """Point the descriptor of stdout at /dev/null (what is still buffered goes nowhere)."""
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, sys.stdout.fileno())
        os.close(null)
    except (OSError, ValueError, AttributeError):
        pass


def _raised_writing_stdout(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while writing to stdout (a frame holding sys.stdout, e.g.
    click.echo's ``file``): the workbench's own files fail as ``OutputError`` instead."""
    tb = exc.__traceback__
    streams = (sys.stdout, sys.__stdout__)
    while tb is not None:
        if any(v is s for v in tb.tb_frame.f_locals.values() for s in streams if s is not None):
            return True
        tb = tb.tb_next
    return False


def _flush_stdout(code: int) -> int:
    exc = _stdout_fault()
    if exc is None or exc.errno == errno.EPIPE:   # a closed pipe (| head) is the reader's choice
        return code
    _say(f"error: cannot write to standard output: {_words(exc)}")
    return code or 1


def _words(exc: OSError) -> str:
    return WRITE_CAUSES.get(exc.errno) or exc.strerror or str(exc)


def _fault_line(exc: BaseException, args) -> str | None:
    """One line for a fault of the environment ('' to say nothing), or None for anything else
    (a bug: traceback)."""
    if _dask_lost(exc, args):
        what = str(exc).replace("\n", " ").strip() or type(exc).__name__
        return (f"error: the Dask scheduler ({_option(args, '--scheduler')}) was lost during the sweep "
                f"({type(exc).__name__}: {what}); finished cells are kept: run the same command with --resume "
                "to finish it")
    if not isinstance(exc, OSError):
        return None
    if isinstance(exc, OutputError):
        return f"error: {exc}"
    stdout = _stdout_fault()
    if stdout is not None or _raised_writing_stdout(exc):
        _silence_stdout()
        fault = stdout or exc
        if fault.errno == errno.EPIPE:      # the reader closed the pipe (| head): its choice, said nothing
            return ""
        return f"error: cannot write to standard output: {_words(fault)}"
    try:
        os.getcwd()
    except OSError:
        return "error: the working directory was deleted during the command (cd to an existing folder)"
    if exc.filename is not None:
        return f"error: {exc.filename}: {_words(exc)}"
    return f"error: {_words(exc)}"


def _option(args, name: str) -> str:
    for i, a in enumerate(args):
        if a == name and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return "?"


def _quiet_dask_client(args) -> None:
    """With ``--scheduler``: the Dask client's own log of a lost scheduler is left out (the
    one line of :func:`_fault_line` says it, with what to do)."""
    if "--scheduler" not in args and not any(a.startswith("--scheduler=") for a in args):
        return
    try:
        import distributed  # noqa: F401  (configures its loggers on import: set the level after)
    except ImportError:
        return
    import logging

    logging.getLogger("distributed.client").setLevel(logging.CRITICAL)


def _dask_lost(exc: BaseException, args) -> bool:
    """Whether ``exc`` is a Dask client losing its scheduler (only with ``--scheduler``)."""
    if "--scheduler" not in args and not any(a.startswith("--scheduler=") for a in args):
        return False
    import asyncio
    import concurrent.futures

    module = type(exc).__module__ or ""
    return (module.split(".")[0] in ("distributed", "tornado")
            or isinstance(exc, (asyncio.CancelledError, concurrent.futures.CancelledError, TimeoutError,
                                ConnectionError, EOFError)))


if __name__ == "__main__":
    sys.exit(main())
