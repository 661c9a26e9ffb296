"""The ``saa`` command. Thin: every subcommand lives in an ``eval.cli_*`` module that registers itself here and
imports its heavy dependencies inside the command body, so ``saa --help`` stays fast.

Library errors (:class:`hw.errors.SaaError`, missing files) become one line on stderr and exit code 1; any other
exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import importlib
import sys

import typer

from hw.errors import SaaError

__version__ = "0.1.0"

app = typer.Typer(
    name="saa",
    help="GPS-independent localization and LIDAR sense-and-avoid for multirotor drones.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Each module defines ``register(app: typer.Typer) -> None``. Order = order in ``saa --help``.
COMMAND_MODULES = [
    "eval.cli_info",
    "eval.cli_sim",
    "eval.cli_bench",
    "eval.cli_saa",
    "eval.cli_eval",
    "eval.cli_perception",
    "eval.cli_track",
    "eval.cli_live",
    "eval.cli_nav",
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"saa {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """GPS-independent localization and LIDAR sense-and-avoid for multirotor drones."""


for _mod in COMMAND_MODULES:
    importlib.import_module(_mod).register(app)


def main() -> None:
    """Entry point: run the app, turning usage and library errors into one clear line (exit codes 2 and 1)."""
    try:
        # Not standalone: typer would print a usage error as a boxed panel after two usage lines.
        code = app(prog_name="saa", standalone_mode=False)
    except typer.TyperException as exc:  # usage errors: a missing argument, an unknown command, a bad value
        if type(exc).__name__ == "NoArgsIsHelpError":  # `saa` or a group alone: typer has printed the help
            sys.exit(exc.exit_code)
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "saa"
        text = " ".join(exc.format_message().split())
        typer.echo(f"saa: error: {text} (see '{where} --help')", err=True)
        sys.exit(exc.exit_code)
    except typer.Abort:  # end of input at a prompt
        typer.echo("saa: interrupted", err=True)
        sys.exit(130)
    except SystemExit as exc:
        if exc.code == 130:
            typer.echo("saa: interrupted", err=True)
        raise
    except (SaaError, OSError) as exc:
        # OSError: a path that is a file where a folder is needed, a full disk, a port in use
        typer.echo(f"saa: error: {_os_error_text(exc) if isinstance(exc, OSError) else exc}", err=True)
        sys.exit(1)
    code = code if isinstance(code, int) else 0  # typer.Exit(n) and Ctrl-C (130) come back as the return value
    if code == 130:
        typer.echo("saa: interrupted", err=True)
    sys.exit(code)


def _os_error_text(exc: OSError) -> str:
    """An OSError as "path: what" (Python's "[Errno 17] File exists: 'x'" names neither the option nor the cause)."""
    from pathlib import Path

    if exc.filename is None or exc.strerror is None:
        return str(exc)
    path = Path(exc.filename)
    if isinstance(exc, FileExistsError | NotADirectoryError) and path.exists() and not path.is_dir():
        return f"{path}: is a file where a folder is needed"
    if isinstance(exc, FileExistsError | NotADirectoryError):
        parent = next((q for q in path.parents if q.exists()), None)
        if parent is not None and not parent.is_dir():
            return f"{path}: {parent} is a file where a folder is needed"
    return f"{path}: {exc.strerror}" + (f" (and {exc.filename2})" if exc.filename2 else "")
