"""The `orchnet` command line: a thin typer app; every command translates flags into one call."""

from __future__ import annotations

import sys
from importlib import import_module

import typer

from orchnet.errors import OrchnetError

app = typer.Typer(
    name="orchnet",
    help="3D-LiDAR place recognition and loop-closure detection in orchards.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

_state = {"verbose": False}

#: Modules that add commands; each defines `register(app)` and imports heavy libraries lazily.
COMMAND_MODULES = (
    "orchnet.commands.data",
    "orchnet.commands.sim",
    "orchnet.commands.models",
    "orchnet.commands.train",
    "orchnet.commands.localize",
    "orchnet.commands.evaluation",
)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Show full tracebacks on errors."),
) -> None:
    """orchnet: ORCHNet and baselines for LiDAR place recognition in orchards."""
    _state["verbose"] = verbose


for _name in COMMAND_MODULES:
    import_module(_name).register(app)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: known errors become one line on stderr and exit code 2."""
    args = sys.argv[1:] if argv is None else argv
    verbose = "--verbose" in args or "-v" in args
    try:
        app(args=args, prog_name="orchnet", standalone_mode=False)
    except OrchnetError as exc:
        if verbose:
            raise
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except SystemExit:
        raise
    except Exception as exc:  # click usage errors and the like
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, click.exceptions.Abort):
            sys.exit(1)
        raise
