"""`sofdata proxies`: working-size copies of the frames for the training loaders."""

from __future__ import annotations

from typing import Annotated

import typer

from sofdata.cli.common import StoreOpt, console, handle_errors, print_errors, progress
from sofdata.store.frames import parse_hw


@handle_errors
def proxies_cmd(
    store: StoreOpt,
    size: Annotated[list[str], typer.Option("--size", help="HxW (or one number for a square) at which training "
                                                             "stages read frames: the tokenizer's and the "
                                                             "policies' image_size. Repeat for several.")],
    episodes: Annotated[str | None, typer.Option(help="Comma-separated episode ids (default: all).")] = None,
) -> None:
    """Store each episode's frames at the sizes training reads them at.

    Training stages ask for frames at a working size (the tiny tokenizer: 32x32).
    For camera-size JPEG frames each such read decodes a JPEG, and a streaming
    loader over a store larger than its cache pays that again for every frame
    it has not kept. A proxy holds exactly the pixels that read gives (same
    decode, same INTER_AREA resize) and is read in its place: nothing trained
    changes, only the time spent reading. Incremental; a re-ingested episode
    drops its proxies; `sofdata verify` checks them.

    Example:
        sofdata proxies --store data/bridge.zarr --size 32 --size 128x128
    """
    from sofdata.ingest.proxies import make_proxies
    from sofdata.store import open_store

    sizes = [parse_hw(s) for s in size]
    ids = [e for e in episodes.split(",") if e] if episodes else None
    total = len(ids) if ids is not None else len(open_store(store).episode_ids())
    with progress() as bar:
        task = bar.add_task("episodes", total=total)

        def on_episode(eid: str, error: str | None) -> None:
            bar.advance(task)
            if error:
                print_errors([error])

        report = make_proxies(store, sizes, episodes=ids, on_episode=on_episode)
    console.print(f"proxies {report.version}: {len(report.computed)} episode(s) written ({report.frames} frames, "
                  f"{report.seconds:.1f} s), {len(report.skipped)} already done"
                  + (f", [red]{len(report.errors)} error(s)[/]" if report.errors else ""))
    if report.errors:
        raise typer.Exit(1)
