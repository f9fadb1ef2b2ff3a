"""Command-line entry point: ``cdpr`` (``python -m cdpr_cli``).

Each command lives in its own module, builds a frozen config from its options and calls one job
function that returns a result object; nothing below the CLI sees click. Errors of the
:class:`~cdpr_cli.errors.CdprError` family are caught once, here, and printed as one line.
"""

from __future__ import annotations

import atexit
import errno
import importlib
import os
import sys
import threading
import warnings

import click

from cdpr_cli import __version__, interrupts
from cdpr_cli.errors import CdprError, CdprWarning, InputError
from cdpr_cli.limits import given_max_memory


class CdprClickError(click.ClickException):
    """A CdprError shown the click way (one line on stderr) with its exit code."""

    def __init__(self, err: CdprError) -> None:
        super().__init__(err.message)
        self.exit_code = err.exit_code

    def format_message(self) -> str:
        return self.message

    def show(self, file=None) -> None:  # noqa: ANN001 - click's signature
        click.echo(f"cdpr: error: {one_line(self.message)}", err=True)


# every character str.splitlines() breaks at, as its escape sequence
_LINE_BREAKS = {ord(c): repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"}


def one_line(text: str) -> str:
    """``text`` with line breaks escaped (a file name may hold a newline): the message stays one line."""
    return text.translate(_LINE_BREAKS)


class CdprUsageError(click.ClickException):
    """A command-line usage error (unknown option, bad value, missing argument) as one line, exit code 2.

    Click would print the usage line, a "Try ... --help" line, a blank line and the error: four lines,
    where cdpr promises one.
    """

    exit_code = 2

    def __init__(self, err: click.UsageError, command: str) -> None:
        super().__init__(" ".join(_usage_text(err).split()))
        # the subcommand's own context when click gives it; else (parser errors carry the group's) ours
        own = err.ctx is not None and not isinstance(err.ctx.command, click.Group)
        self.command = err.ctx.command_path if own else command

    def show(self, file=None) -> None:  # noqa: ANN001 - click's signature
        click.echo(f"cdpr: error: {one_line(self.message)} (hint: {self.command} --help)", err=True)


def _usage_text(err: click.UsageError) -> str:
    """click's message, in one wording whatever click's version (8.2-8.3 say "No such option: --x")."""
    text = err.format_message()
    if isinstance(err, click.exceptions.NoSuchOption):
        text = text.replace(f"No such option: {err.option_name}", f"No such option {err.option_name!r}.")
    return text


Terminated = interrupts.Terminated  # SIGTERM as a KeyboardInterrupt (cdpr_cli.interrupts)


def _interrupted(exc: KeyboardInterrupt) -> click.exceptions.Exit:
    """One line for Ctrl-C or SIGTERM; the exit code of a shell's killed job (128 + the signal)."""
    global _INTERRUPTED
    code = interrupts.exit_code(exc)
    if not _INTERRUPTED:
        click.echo(interrupts.interrupted_line(code - 128).rstrip("\n"), err=True)
    interrupts.reported()
    _INTERRUPTED = True
    return click.exceptions.Exit(code)


_INTERRUPTED = False  # set once an interrupt has been cleaned up and reported


def _used_multiprocessing() -> bool:
    tracker = sys.modules.get("multiprocessing.resource_tracker")
    return tracker is not None and getattr(tracker._resource_tracker, "_pid", None) is not None


def _one_line(err: click.UsageError, command: str) -> click.ClickException:
    return err if isinstance(err, click.exceptions.NoArgsIsHelpError) else CdprUsageError(err, command)


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
    text = one_line(str(message).replace("\n", " "))
    if issubclass(category, CdprWarning):
        click.echo(f"cdpr: warning: {text}", err=True)
    else:  # a library's warning: still one line, never a source excerpt
        click.echo(f"cdpr: warning: {category.__name__}: {text}", err=True)


class CdprGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in COMMANDS and cmd_name not in self.commands:
            importlib.import_module(f"cdpr_cli.cli.{COMMANDS[cmd_name]}")  # registers the command on `cli`
        return super().get_command(ctx, cmd_name)

    def make_context(self, info_name, args, parent=None, **extra):  # noqa: ANN001, ANN003 - click's signature
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as err:  # the group's own options, e.g. `cdpr --nonesuch`
            raise _one_line(err, info_name or "cdpr") from None

    def invoke(self, ctx: click.Context):
        words = [*getattr(ctx, "_protected_args", []), *ctx.args][:1]  # before click consumes them
        sub = words[0] if words and words[0] in COMMANDS else None
        old = warnings.showwarning
        warnings.showwarning = _show_warning
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("default")
                # A library's deprecation notice is for cdpr's developers (pytest shows them), not its users:
                # a newer click deprecating an API must not add a warning line to every run.
                warnings.simplefilter("ignore", DeprecationWarning)
                warnings.simplefilter("ignore", PendingDeprecationWarning)
                # a file closed by the garbage collector is a note for cdpr's developers too (and an
                # interrupted run unwinds through them: it must still say one line)
                warnings.simplefilter("ignore", ResourceWarning)
                warnings.showwarning = _show_warning
                with interrupts.allowed():  # (held back while click parses: see main)
                    return super().invoke(ctx)
        except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated): the outputs were cleaned up on the way
            raise _interrupted(exc) from None
        except CdprError as err:
            if isinstance(err, interrupts.Interrupted):  # a command's own words for its interrupt
                global _INTERRUPTED
                _INTERRUPTED = True
                interrupts.reported()
            raise CdprClickError(err) from None
        except OSError as exc:  # a path the system cannot even look up: the user's, not a bug of cdpr
            if exc.errno not in (errno.ENAMETOOLONG, errno.ELOOP) or exc.filename is None:
                raise
            raise CdprClickError(InputError(f"cannot open: {exc.strerror}", path=os.fsdecode(exc.filename))) from None
        except click.UsageError as err:  # unknown command, or a command's options and arguments
            raise _one_line(err, f"{ctx.command_path} {sub}" if sub else ctx.command_path) from None
        finally:
            warnings.showwarning = old


@click.group(cls=CdprGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cdpr")
def cli() -> None:
    """State estimation, forward kinematics and simulation for cable-driven parallel robots."""
    given_max_memory()  # a $CDPR_MAX_MEMORY that is not a size: refused before any command starts


# Command modules register themselves on `cli` when imported; each is imported when its command is asked for (a
# run of `estimate` does not import calibrate's scipy.optimize). `cdpr --help` lists them all, so imports them all.
COMMANDS = {"simulate": "simulate", "fk-band": "fk_band", "estimate": "estimate", "sweep": "sweep", "tune": "tune",
            "report": "report", "reproduce-paper": "reproduce", "inspect": "inspect", "calibrate": "calibrate"}


def all_commands() -> dict[str, click.Command]:
    """Every command by name, all modules imported (for tests and docs that walk the whole CLI)."""
    return {name: cli.get_command(click.Context(cli), name) for name in cli.list_commands(click.Context(cli))}


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point; an unexpected exception becomes one line, not a traceback.

    A signal is held back while click parses the command line and after the command (click's own handling of
    a KeyboardInterrupt there would print "Aborted!" and exit 1); the command itself runs with signals raised
    (:meth:`CdprGroup.invoke`). One received but swallowed on the way still ends the run with its code."""
    interrupts.install()
    code: int | str | None = 0
    try:
        with interrupts.critical():
            cli.main(args=argv, prog_name="cdpr", standalone_mode=True)
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt as exc:  # held back outside the command, raised as the parsing ended
        code = _interrupted(exc).exit_code
    except Exception as exc:  # noqa: BLE001 - last line of defence for users
        if os.environ.get("CDPR_DEBUG"):
            raise
        click.echo(f"cdpr: internal error: {type(exc).__name__}: {exc} "
                   "(please report it; CDPR_DEBUG=1 shows the traceback)", err=True)
        code = 70
    _exit(code)


def _exit(code: int | str | None) -> None:
    """End the process: after an interrupt at once (its outputs were cleaned up and it was said), else the
    usual way; from here a signal ends the process on the spot (:func:`cdpr_cli.interrupts.teardown`)."""
    interrupts.teardown()
    interrupts.phase("teardown")
    if interrupts.pending():  # raised where Python swallowed it (a finaliser): the run still ends with it
        code = _interrupted(KeyboardInterrupt()).exit_code
    if not _INTERRUPTED:
        _finish(code)
    # cleaned up and said: skip the interpreter's teardown (numba/LLVM's, with a compile or a filter part still
    # running in a daemon thread, takes 1-2 s more, and seconds on a loaded machine). After a batch's worker
    # pool, only multiprocessing's own exit step runs first: it unlinks the pool's semaphores (else its
    # resource tracker warns of leaks) and reaps the stopped workers.
    if _used_multiprocessing():
        from multiprocessing import util

        util._exit_function()
    _flush()
    os._exit(code if isinstance(code, int) else 1)


def _finish(code: int | str | None) -> None:
    """The interpreter's own exit steps, with cdpr's signal handlers still in place: the threads joined and the
    exit functions run, then the process ends. The interpreter's finalisation is skipped: it puts the default
    handlers back first, so a SIGTERM during it (seconds after a sweep's pool, on a loaded machine) killed the
    process with no line (-15, not 143)."""
    if isinstance(code, str):  # (as sys.exit prints a message)
        sys.stderr.write(code + "\n")
    status = 0 if code is None else code if isinstance(code, int) else 1
    try:
        threading._shutdown()  # non-daemon threads joined, as at the interpreter's exit
    except AttributeError:  # pragma: no cover - an interpreter without it: its own way
        sys.exit(code)
    atexit._run_exitfuncs()
    interrupts.phase("exit")
    _flush()
    os._exit(status)


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said there
            pass
