"""The ``heartpatch`` command-line program.

Each subcommand lives in :mod:`heartpatch.commands` (one module each, with ``register(app)``) and is listed in
:data:`COMMANDS` here; the commands import the compute modules (DOLFINx, MPI) inside their functions, so that
``heartpatch --help`` stays quick. User errors
(:class:`heartpatch.errors.HeartpatchError`, and files that cannot be read or written) are printed as one
``error: ...`` line on stderr with a non-zero exit code (2 bad input, 3 solver failure; see
:mod:`heartpatch.errors`); ``--debug`` shows the traceback as well. The handling lives in :func:`run`, the
program's entry point; under ``typer.testing.CliRunner`` the exception itself is the result
(``result.exception``), so tests can inspect it.
"""

from __future__ import annotations

import sys
import traceback
from types import ModuleType

import typer

from heartpatch import __version__
from heartpatch.commands import calibrate, check, circulation, design, inflate, mesh, report, show, study
from heartpatch.commands import run as run_command
from heartpatch.errors import HeartpatchError

#: exit code for files that cannot be read or written (as bad input)
EXIT_OS_ERROR = 2

_DEBUG = {"on": False}


def _user_message(exc: BaseException) -> tuple[str, int]:
    if isinstance(exc, HeartpatchError):
        return str(exc), exc.exit_code
    # OSError: a file that cannot be read or written (permissions, disk full, a directory in the way)
    where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
    return f"{exc.strerror or exc}{where}", EXIT_OS_ERROR


app = typer.Typer(
    name="heartpatch",
    help="In-silico evaluation of cardiac tissue-engineered patches on a biventricular heart.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool):
    if value:
        typer.echo(f"heartpatch {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks for errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
):
    """heartpatch: biventricular cardiac mechanics with infarcts and tissue-engineered patches."""
    _DEBUG["on"] = debug


#: every subcommand of the program and the module that registers it, in the order ``--help`` lists them
COMMANDS: dict[str, ModuleType] = {
    "calibrate": calibrate,
    "check": check,
    "circulation": circulation,
    "design": design,
    "inflate": inflate,
    "mesh": mesh,
    "report": report,
    "run": run_command,
    "show": show,
    "study": study,
}

for _module in COMMANDS.values():
    _module.register(app)


def _exit_all_ranks(code: int) -> None:
    """Exit with ``code``; under MPI with more than one rank, abort every rank: an error on one rank alone (a file
    it read before another rank wrote it) would otherwise leave the others waiting in their next collective."""
    from mpi4py import MPI

    if MPI.COMM_WORLD.size > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        MPI.COMM_WORLD.Abort(code)
    sys.exit(code)


def run() -> None:
    """Entry point of the ``heartpatch`` program: user errors become one line and an exit code."""
    try:
        rc = app(standalone_mode=False)
    except (HeartpatchError, OSError) as exc:
        message, code = _user_message(exc)
        if _DEBUG["on"] or "--debug" in sys.argv:
            traceback.print_exc(file=sys.stderr)
        typer.secho(f"error: {message}", fg="red", err=True)
        _exit_all_ranks(code)
    except Exception as exc:
        # usage errors of the command-line parser (typer vendors its own click)
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):
            exc.show()
            sys.exit(exc.exit_code)
        if type(exc).__name__ == "Abort":
            typer.secho("aborted", err=True)
            sys.exit(130)
        raise
    # without standalone mode, typer returns the code of a typer.Exit (130 for Ctrl-C) instead of exiting
    sys.exit(rc if isinstance(rc, int) and not isinstance(rc, bool) else 0)
