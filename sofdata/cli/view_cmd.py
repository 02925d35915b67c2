"""`sofdata view`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import StoreArg, console, handle_errors, print_warnings


@handle_errors
def view(
    store: StoreArg,
    port: Annotated[int, typer.Option(help="Serve on http://127.0.0.1:PORT (0 picks a free port).", min=0, max=65535)] = 8765,
    out: Annotated[Path | None, typer.Option(help="Write the viewer as static files here instead of serving.")] = None,
    episodes: Annotated[list[str] | None, typer.Option("--episodes", help="Only these episode ids (repeat or comma-separate).")] = None,
) -> None:
    """Browse a store: episodes, frames with a time slider, flow (colour wheel, arrows), skill tokens, actions.

    Serves the viewer on http://127.0.0.1:8765/ (`--port`); `--out DIR` writes it as static files that
    open offline from DIR/index.html. Nothing is fetched from the network. `--out` writes every frame
    and flow field as a JPEG, so for a large store serve it, or copy a few episodes with `--episodes`.

    Example:
        sofdata view data/ros.zarr
        sofdata view data/ros.zarr --out view/
    """
    from sofdata.view.server import make_server, write_static

    ids = [i for e in episodes for i in e.split(",") if i] if episodes else None
    if out is not None:
        n, errors = write_static(store, out, episodes=ids)
        print_warnings(errors[:20] + ([f"... and {len(errors) - 20} more"] if len(errors) > 20 else []))
        console.print(f"wrote {n} files -> {out / 'index.html'} (open it in a browser; works offline)")
        return
    server = make_server(store, port, episodes=ids)
    host, real_port = server.server_address[:2]
    console.print(f"serving {store} on http://{host}:{real_port}/  (Ctrl+C stops)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
