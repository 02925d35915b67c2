"""`sofdata view`: the viewer served from the store on 127.0.0.1, or written out as static files."""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

from sofdata.errors import ConfigError, SofdataError
from sofdata.store import open_store
from sofdata.view.render import NotFound, StoreRenderer

log = logging.getLogger(__name__)

HOST = "127.0.0.1"  # the store is read, never exposed beyond this machine
# What rendering from a damaged store array can raise (zarr, numcodecs, numpy share no error root).
RENDER_ERRORS = (SofdataError, OSError, ValueError, RuntimeError, KeyError, IndexError)


def write_static(store_path: Any, out_dir: Any, *, episodes: list[str] | None = None,
                 on_file: Callable[[str], None] | None = None) -> tuple[int, list[str]]:
    """Write every viewer path under ``out_dir`` (open ``index.html``; works from file://).

    Built beside ``out_dir`` and renamed into place. Returns the number of files and one line per
    path that could not be rendered (a damaged array): the page shows those as missing."""
    renderer = StoreRenderer(open_store(store_path), episodes)
    out = Path(out_dir).expanduser().resolve()
    if out.exists() and not (out / "index.html").exists() and any(out.iterdir()):
        raise ConfigError(f"{out} exists and is not a viewer folder; choose an empty or new --out")
    tmp = out.with_name(f".{out.name}.partial.{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    count, errors = 0, []
    for rel in renderer.paths():
        try:
            body, _ = renderer.get(rel)
        except RENDER_ERRORS as err:
            errors.append(f"{rel}: {' '.join(str(err).split()) or type(err).__name__}")
            continue
        path = tmp / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(body)
        count += 1
        if on_file:
            on_file(rel)
    shutil.rmtree(out, ignore_errors=True)
    os.rename(tmp, out)
    return count, errors


def make_server(store_path: Any, port: int = 8765, *, episodes: list[str] | None = None) -> ThreadingHTTPServer:
    """A server answering viewer paths from the store (port 0 picks a free one); call ``serve_forever``."""
    renderer = StoreRenderer(open_store(store_path), episodes)

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            path = unquote(urlsplit(self.path).path)
            try:
                body, ctype = renderer.get(path)
                status = 200
            except NotFound as err:
                body, ctype, status = f"not found: {err}".encode(), "text/plain; charset=utf-8", 404
            except RENDER_ERRORS as err:
                log.warning("%s: %s", path, err)
                body, ctype, status = f"cannot render: {err}".encode(), "text/plain; charset=utf-8", 500
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("%s " + fmt, self.address_string(), *args)

    try:
        return ThreadingHTTPServer((HOST, port), Handler)
    except OSError as err:
        raise ConfigError(f"cannot listen on {HOST}:{port} ({err}); pass another --port") from err
