"""The typer application object shared by every sub-command module, and ``main``.

Start-up cost matters here (``umereg --help`` should answer in well under a second):
this module and every ``*_cmd.py`` import only the standard library, typer and
``umereg.errors`` at module level; numpy, rich, pydantic, torch, numba and the pipeline
are imported inside the command functions that use them.
"""

from __future__ import annotations

import gc
import os
import sys
import traceback

from functools import lru_cache
from typing import TYPE_CHECKING

import typer

from umereg.errors import UmeregError

if TYPE_CHECKING:
    from rich.console import Console

# the preset names, for help texts (umereg.config.PRESETS pulls in pydantic; a test keeps the two equal)
PRESET_NAMES: tuple[str, ...] = ("outdoor", "indoor", "object")

app = typer.Typer(
    name="umereg",
    help="Robust global registration of 3-D point clouds (UMERegRobust).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # plain (click-style) help and usage errors: rendering them with rich costs about as
    # much CPU as everything else ``umereg --help`` does (docs/timings.md, "Start-up")
    rich_markup_mode=None,
)


@lru_cache(maxsize=None)
def err_console() -> "Console":
    """The stderr rich console, created (and rich imported) on first use."""
    from rich.console import Console

    return Console(stderr=True)


def fail(message: str, code: int = 2) -> "typer.Exit":
    """Print a one-line error to stderr and return the Exit to raise."""
    from rich.markup import escape

    # escaped: messages quote file names and commands such as pip install 'umereg[torch]'
    err_console().print(f"[bold red]error:[/] {escape(str(message))}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def main() -> None:
    """Console-script entry point: run the app, turn UmeregError into a one-line error."""
    try:
        _run()
    finally:
        # the interpreter's last collection would walk every object numpy / numba / the
        # pipeline left behind (0.2-0.3 s after the answer; umereg.cli.startup): freeze them
        gc.freeze()


def _run() -> None:
    try:
        app(standalone_mode=True)
    except UmeregError as exc:  # raised outside a command's own handler
        from rich.markup import escape

        err_console().print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        err_console().print("[bold red]error:[/] interrupted")
        sys.exit(130)
    except Exception as exc:  # a bug: still one line unless asked for the traceback
        if os.environ.get("UMEREG_DEBUG"):
            traceback.print_exc()
        err_console().print(
            f"[bold red]error:[/] internal error ({type(exc).__name__}: {exc}); "
            "please report it, with UMEREG_DEBUG=1 for the traceback",
            highlight=False,
            soft_wrap=True,
        )
        sys.exit(3)


def parse_overrides(items: list[str] | None) -> dict:
    """``["selection.sigma=1.0", "sem.method=voxel"]`` -> dict, values parsed as JSON when they parse."""
    import json

    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise UmeregError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out
