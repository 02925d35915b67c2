"""`sofdata verify STORE [--repair]`: are all committed arrays really there and intact."""

from __future__ import annotations

from typing import Annotated

import typer

from sofdata.cli.common import StoreArg, console, handle_errors, out, print_errors, print_warnings
from sofdata.store.verify import verify_store


@handle_errors
def verify(
    store: StoreArg,
    repair: Annotated[bool, typer.Option(
        "--repair", help="Remove damaged products and episodes (and stale staging) so a rerun recomputes "
        "exactly them; the next ingest reads the sources of removed episodes again.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Also list what could not be fully checked.")]
    = False,
) -> None:
    """Check every episode and product: metadata readable, no chunk missing, every chunk's crc32c matches.

    Reads no pixels: it checks that every chunk recorded at commit is there and that its crc32c checksum
    matches, and names each damaged episode or product (exit code 1). `--repair` removes the damaged
    ones, the source records of removed episodes and stale staging folders, so the next `ingest` (where
    the source is still at hand), `flow` and `tokenize` recompute exactly what was removed.

    Example:
        sofdata verify data/ros.zarr
        sofdata verify data/ros.zarr --repair
    """
    report = verify_store(store, repair=repair)
    for d in report.damaged:
        what = f"{d.kind} {d.name}"
        extra = ""
        if d.kind == "episode" and repair:
            extra = (f" (removed; the next ingest of {d.source} writes it again)" if d.source_present
                     else f" (removed; its source {d.source or '?'} is not at hand)")
        elif repair:
            extra = " (removed)"
        print_errors([f"{what}: {d.reasons[0]}" + (f" (+{len(d.reasons) - 1} more)" if len(d.reasons) > 1 else "")
                      + extra])
    if report.unchecked:
        if verbose:
            print_warnings(report.unchecked)
        else:
            print_warnings([(f"{len(report.unchecked)} item(s) could only be partly checked (written by an older "
                             "sofdata: no chunk record or no checksums); --verbose lists them")])
    for line in report.staging:
        console.print(f"staging: {line}" + (" (removed)" if repair and "interrupted" in line else ""))
    mb = report.bytes_checked / 1e6
    rate = mb / report.seconds if report.seconds > 0 else 0.0
    out.print(f"{report.root}: {report.episodes} episode(s), {report.products} product(s) checked, "
              f"{mb:.1f} MB in {report.seconds:.2f} s ({rate:.0f} MB/s): "
              + (f"[red]{len(report.damaged)} damaged[/]" if report.damaged else "all intact"))
    if report.damaged and not repair:
        raise typer.Exit(1)
