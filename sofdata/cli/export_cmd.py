"""`sofdata export hf`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import SkillsVersionOpt, StoreOpt, choose_product, console, handle_errors, print_errors

app = typer.Typer(help="Share datasets (Hugging Face datasets).", no_args_is_help=True)


@app.command("hf")
@handle_errors
def export_hf_cmd(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Output folder (datasets.load_from_disk reads it).")],
    skills: SkillsVersionOpt = None,
    flow: Annotated[str | None, typer.Option(help="Also export this flow version's segments.")] = None,
    flow_size: Annotated[int, typer.Option(help="Resolution RxR of exported flow segments.", min=4, max=1024)] = 32,
    with_frames: Annotated[bool, typer.Option("--with-frames", help="Include each segment's first frame.")] = False,
) -> None:
    """One row per skill segment (codes, language, task; optionally frame, flow, actions), with a dataset card."""
    from sofdata.export.hf import export_hf

    errors: list[str] = []
    counts = export_hf(store, out, skills=choose_product(store, "skills", skills), flow=flow, with_frames=with_frames,
                       flow_size=flow_size, errors=errors)
    print_errors(errors)
    console.print(f"exported {', '.join(f'{k}: {v} rows' for k, v in counts.items())} -> {out}"
                  + (f", [red]{len(errors)} episode(s) left out[/]" if errors else ""))
    if errors:
        raise typer.Exit(1)
