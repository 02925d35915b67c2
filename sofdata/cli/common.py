"""Shared CLI pieces: option aliases, error mapping, Rich console and progress."""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from typer.core import TyperGroup

from sofdata.errors import SofdataError, reason

# Recent typer vendors click: its usage errors derive from typer.TyperException, not click's classes.
_CLICK_FLOW: tuple[type[BaseException], ...] = (typer.Exit, typer.Abort, SystemExit,
                                                 getattr(typer, "TyperException", typer.Exit))
try:  # older typer: click's own exceptions
    from click.exceptions import Abort as _ClickAbort
    from click.exceptions import ClickException as _ClickException

    _CLICK_FLOW += (_ClickException, _ClickAbort)
except ImportError:  # pragma: no cover
    pass

console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

StoreOpt = Annotated[Path, typer.Option("--store", "-s", help="Store directory (NAME.zarr).")]
StoreArg = Annotated[Path, typer.Argument(help="Store directory (NAME.zarr).")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Redo work that is already done.")]
DryRunOpt = Annotated[bool, typer.Option("--dry-run", help="List what would be done; change nothing.")]
SkillsVersionOpt = Annotated[
    str | None, typer.Option("--skills", help="Skill version (optional when the store holds one).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")]
WorkersOpt = Annotated[
    int | None, typer.Option("--workers", help="Run on a local Dask cluster with N worker processes.", min=1, max=1024)
]
SchedulerOpt = Annotated[
    str | None,
    typer.Option("--scheduler", help="Address of a running Dask scheduler (tcp://host:8786)."),
]
DeviceOpt = Annotated[str, typer.Option("--device", help="auto, cpu, cuda or cuda:N.")]

F = TypeVar("F", bound=Callable[..., Any])


DEBUG = False  # the global --debug flag (sofdata --debug COMMAND ...), set by the root callback


def debug_enabled() -> bool:
    return DEBUG or os.environ.get("SOFDATA_DEBUG", "") not in ("", "0")


def report_error(err: BaseException) -> int:
    """The one CLI error mapper: ``err`` as one ``ERROR:`` line; returns the exit code (130 for an
    interrupt, else 1). Sofdata's own errors print their message, any other error its type and first
    line (``sofdata.errors.reason``). Callers re-raise instead when ``debug_enabled()``."""
    if isinstance(err, KeyboardInterrupt):
        console.print("[yellow]interrupted: finished work is kept, rerun to resume[/]")
        return 130
    console.print(f"[bold red]ERROR:[/] {escape(reason(err))}", highlight=False, soft_wrap=True)
    if not isinstance(err, SofdataError):
        console.print("(rerun with --debug for the traceback)", style="dim", highlight=False)
    return 1


def _passes(err: BaseException) -> bool:
    """Click's own control flow (exit codes, usage errors, aborts) is never remapped."""
    return isinstance(err, _CLICK_FLOW)


def _exit_or_raise(err: BaseException) -> NoReturn:
    """The one mapping of a command's error: re-raised where it must pass (Typer's own exits, --debug,
    interpreter exits), else one line (``report_error``) and its exit code."""
    if _passes(err) or (debug_enabled() and not isinstance(err, KeyboardInterrupt)):
        raise err
    if not isinstance(err, Exception | KeyboardInterrupt):
        raise err
    raise typer.Exit(report_error(err)) from None


def handle_errors(fn: F) -> F:
    """Any error of a command -> one line (``report_error``) and exit 1; the traceback only with --debug."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except BaseException as err:
            _exit_or_raise(err)

    return wrapper  # type: ignore[return-value]


class ErrorMappingGroup(TyperGroup):
    """The root command group: whatever a command (or its option parsing/callbacks) lets through,
    including commands without ``handle_errors``, goes through the same mapper."""

    def invoke(self, ctx: typer.Context) -> Any:
        try:
            return super().invoke(ctx)
        except BaseException as err:
            _exit_or_raise(err)


def setup_logging() -> None:
    level = logging.DEBUG if debug_enabled() else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # Facts worth a plain line: the Dask dashboard address, the MuJoCo renderer in use.
    for name in ("sofdata.parallel", "sofdata.sim"):
        logger = logging.getLogger(name)
        logger.setLevel(logging.INFO)
        if not logger.handlers:
            handler = logging.StreamHandler()
            handler.setFormatter(logging.Formatter("%(message)s"))
            logger.addHandler(handler)
        logger.propagate = False


def progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
        disable=not console.is_terminal and not os.environ.get("SOFDATA_PROGRESS"),
    )


def print_errors(errors: list[str]) -> None:
    for line in errors:
        console.print(f"[bold red]ERROR:[/] {escape(line)}", highlight=False, soft_wrap=True)


def print_warnings(lines: list[str]) -> None:
    for line in lines:
        console.print(f"[bold yellow]WARNING:[/] {escape(line)}", highlight=False, soft_wrap=True)


def choose_product(store_path: Path, kind: str, name: str | None) -> str | None:
    """The version to use for ``--flow``/``--skills``: the given one, the only one, or, with several
    and a terminal to ask on, the user's choice (without a terminal the library's error lists them)."""
    import sys

    from sofdata.store import open_store

    if name is not None or not (sys.stdin.isatty() and console.is_terminal):
        return name
    try:
        versions = [v.name for v in open_store(store_path).product_versions(kind)]
    except SofdataError:
        return None
    if len(versions) < 2:
        return None
    for i, v in enumerate(versions, 1):
        console.print(f"  {i}. {v}")
    pick = typer.prompt(f"{len(versions)} {kind} versions in {store_path}; which one (number or name)?")
    return versions[int(pick) - 1] if pick.isdigit() and 1 <= int(pick) <= len(versions) else pick
