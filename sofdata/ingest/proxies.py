"""`sofdata proxies`: working-size copies of an episode's frames, read in place of the stored frames.

Training stages read frames at a working size (the tokenizer's ``image_size``, the policies'),
through ``Episode.frames(size=...)``: for camera-size JPEG frames each read is a JPEG decode
(at a reduced scale where it can) and a resize, about 1.5 ms per 480x640 frame on one core, and
a streaming loader over a store many times its cache pays it again for every frame it has not
kept. A proxy is that result computed once and stored: ``proxies/<h>x<w>/frames`` of the
episode, Blosc-compressed uint8, chunks of ``layout.proxy_chunk_t`` frames. ``Episode.frames``
then returns the proxy's pixels for that exact size, which are the pixels it would have
decoded (the same function wrote them), so products and trained weights do not change.

Proxies live inside the episode group: a re-ingested episode comes without them, and a proxy
whose lineage does not match its episode (``episode_committed_at``, ``num_frames``) is ignored.
They are optional; ``sofdata verify`` checks them like any product.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sofdata.errors import SofdataError
from sofdata.store import Episode, Store, layout, open_store
from sofdata.store.lineage import code_version, config_hash, is_current, upstream
from sofdata.store.stages import StageReport, run_episodes
from sofdata.store.writers import writing

INTERPOLATION = "area"  # cv2.INTER_AREA after a reduced-scale JPEG decode: Episode.frames(size=...)


@dataclass
class ProxyReport(StageReport):
    frames: int = 0  # frames written, all sizes together


def proxy_config(hw: tuple[int, int]) -> dict[str, Any]:
    return {"size": [int(hw[0]), int(hw[1])], "interpolation": INTERPOLATION, "chunk_t": layout.proxy_chunk_t(hw)}


def _check_sizes(sizes: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    out = []
    for h, w in sizes:
        if not (4 <= int(h) <= 4096 and 4 <= int(w) <= 4096):
            raise SofdataError(f"proxy size {h}x{w}: height and width must be in 4..4096")
        if (int(h), int(w)) not in out:
            out.append((int(h), int(w)))
    if not out:
        raise SofdataError("proxies: give at least one --size")
    return out


def write_proxy(store: Store, ep: Episode, hw: tuple[int, int]) -> int:
    """Write (and commit) the proxies of ``ep`` at ``hw``; returns the frames written."""
    name, chunk = layout.proxy_name(hw), layout.proxy_chunk_t(hw)
    cfg = proxy_config(hw)
    with store.product_writer(ep.id, layout.PROXIES, name) as writer:
        for lo in range(0, ep.num_frames, chunk):
            writer.append(layout.FRAMES, ep.decoded_frames(lo, lo + chunk, hw), chunk, codec=layout.IMAGE_CODEC)
        writer.commit({**cfg, "config_hash": config_hash(cfg), "num_frames": ep.num_frames,
                       "frame_codec": ep.frame_codec, **upstream(ep, layout.PROXIES)}, overwrite=True)
    ep.forget_proxies()
    return ep.num_frames


def needs_proxy(ep: Episode, hw: tuple[int, int]) -> bool:
    """A proxy at ``hw`` is missing or stale (never for the episode's own size: that needs no resizing)."""
    if (ep.height, ep.width) == tuple(hw):
        return False
    return (not is_current(ep, layout.PROXIES, layout.proxy_name(hw), config_hash(proxy_config(hw)))
            or ep.proxy(hw) is None)  # the checks frames(size=...) makes before it reads one


def make_proxies(store_path: str | Path, sizes: Iterable[tuple[int, int]], *, episodes: list[str] | None = None,
                 on_episode: Callable[[str, str | None], None] | None = None) -> ProxyReport:
    """Proxies at every size in ``sizes`` for every episode that lacks a current one (incremental; an
    episode that fails is one report line and the rest go on)."""
    t0 = time.perf_counter()
    hws = _check_sizes(sizes)
    store = open_store(store_path)
    store.clean_staging()  # what a killed run left half-written
    report = ProxyReport(version=",".join(layout.proxy_name(hw) for hw in hws))
    eps = store.episodes(episodes, errors=report.errors)
    missing = {ep.id: [hw for hw in hws if needs_proxy(ep, hw)] for ep in eps}  # looked up once per episode
    todo = [ep for ep in eps if missing[ep.id]]
    report.skipped = [ep.id for ep in eps if not missing[ep.id]]

    def work(ep: Episode) -> int:
        return sum(write_proxy(store, ep, hw) for hw in missing[ep.id])

    with writing(store, "proxies"):
        for hw in hws:
            cfg = proxy_config(hw)
            store.register_product(layout.PROXIES, layout.proxy_name(hw),
                                   {"config": cfg, "config_hash": config_hash(cfg), "created_at": time.time(),
                                    "code_version": code_version()})
        report.frames = run_episodes(todo, work, report, on_episode)
    report.seconds = time.perf_counter() - t0
    return report
