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
    """Entry point: run the app, turning library errors into one clear line and exit code 1."""
    try:
        app()  # standalone mode: usage errors, --help and exit codes are handled by typer itself
    except SystemExit as exc:
        if exc.code == 130:  # typer's answer to Ctrl-C, otherwise silent
            typer.echo("saa: interrupted", err=True)
        raise
    except (SaaError, OSError) as exc:
        # OSError: a path that is a file where a folder is needed, a full disk, a port in use
        typer.echo(f"saa: error: {_os_error_text(exc) if isinstance(exc, OSError) else exc}", err=True)
        sys.exit(1)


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
