"""The typer application object shared by every sub-command module, and ``main``."""

from __future__ import annotations

import sys

import typer
from rich.console import Console

from umereg.errors import UmeregError

app = typer.Typer(
    name="umereg",
    help="Robust global registration of 3-D point clouds (UMERegRobust).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err_console = Console(stderr=True)


def fail(message: str, code: int = 2) -> "typer.Exit":
    """Print a one-line error to stderr and return the Exit to raise."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def main() -> None:
    """Console-script entry point: run the app, turn UmeregError into a one-line error."""
    try:
        app()
    except UmeregError as exc:  # raised outside a command's own handler
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
