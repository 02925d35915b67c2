"""Throughput of `sofdata verify` against reading the same arrays without checks (and through the
checked Episode accessors). Figures are MB of stored (compressed) chunk bytes per second, warm cache."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sofdata.store import layout
from sofdata.store.integrity import array_dirs
from sofdata.store.store import create_store, open_store
from sofdata.store.verify import verify_store


@dataclass
class VerifyBench:
    stored_mb: float
    verify_mb_s: float
    plain_read_mb_s: float
    checked_read_mb_s: float
    no_crc_read_mb_s: float  # plain zarr read of a twin store written without the crc32c codec

    @property
    def verify_over_plain(self) -> float:
        return self.verify_mb_s / self.plain_read_mb_s if self.plain_read_mb_s else 0.0


def synthetic_store(root: Path, episodes: int, frames: int, size: int, seed: int = 0,
                    checksums: bool = True) -> Path:
    """Episodes of textured moving frames with a float16 flow product each (realistic compression)."""
    if not checksums:
        from unittest import mock

        with mock.patch.object(layout, "checksummed", lambda *codecs: list(codecs)):
            return synthetic_store(root, episodes, frames, size, seed)
    rng = np.random.default_rng(seed)
    store = create_store(root)
    store.register_product("flow", "bench", {"estimator": {"name": "synthetic"}, "config_hash": "bench"})
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        eid = f"bench-{e:03d}"
        with store.episode_writer(eid, {"source": "synthetic"}) as w:
            for s in range(0, frames, 32):
                t = np.arange(s, min(frames, s + 32))[:, None, None]
                base = (np.sin((xx + 3 * t) / 7.0) * 60 + np.cos((yy - 2 * t) / 5.0) * 60 + 128)
                block = np.stack([base, base[:, ::-1], base.transpose(0, 2, 1)], -1)
                block = (block + rng.normal(0, 6, block.shape)).clip(0, 255).astype(np.uint8)
                w.append_frames(block, t[:, 0, 0] / 10.0)
            w.commit()
        with store.product_writer(eid, "flow", "bench") as pw:
            pw.create("flow", (frames - 1, size // 2, size // 2, 2), "float16")
            flow = rng.normal(0, 2, (frames - 1, size // 2, size // 2, 2)).astype(np.float16)
            pw.write_rows("flow", 0, flow)
            pw.write("index", np.stack([np.arange(frames - 1), np.arange(1, frames)], 1).astype(np.int32))
            pw.commit({"kind": "flow", "version": "bench"})
    return store.root


def _stored_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / layout.EPISODES).rglob("*") if p.is_file() and p.name != "zarr.json")


def bench_verify(store_path: str | Path | None = None, *, episodes: int = 8, frames: int = 256, size: int = 128,
                 repeats: int = 5) -> VerifyBench:
    import zarr

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(store_path) if store_path else synthetic_store(Path(tmp) / "bench.zarr", episodes, frames, size)
        store = open_store(root)
        mb = _stored_bytes(store.root) / 1e6

        def verify() -> None:
            assert verify_store(store.root).ok

        def plain(root: Path = store.root) -> None:
            for ep_dir in sorted((root / layout.EPISODES).iterdir()):
                for _name, d in list(array_dirs(ep_dir)) + [
                        a for k in layout.PRODUCT_KINDS if (ep_dir / k).is_dir()
                        for v in sorted((ep_dir / k).iterdir()) for a in array_dirs(v)]:
                    zarr.open_array(str(d), mode="r")[...]

        def checked() -> None:
            for ep in store.episodes():
                ep.frames()
                ep.timestamps()
                for kind in layout.PRODUCT_KINDS:
                    for v in ep.product_names(kind):
                        if kind == layout.FLOW:
                            ep.flow(v)
                            ep.flow_index(v)
                        else:
                            ep.skills(v)

        twin = synthetic_store(Path(tmp) / "twin.zarr", episodes, frames, size, checksums=False) \
            if not store_path else None
        plain()  # warm the page cache
        if twin is not None:
            plain(twin)
        runs: dict[str, list[float]] = {"verify": [], "plain": [], "checked": [], "twin": []}
        for _ in range(repeats):  # interleaved, best of each: a shared machine's load drifts
            for key, fn in (("verify", verify), ("plain", plain), ("checked", checked),
                            ("twin", (lambda: plain(twin)) if twin is not None else None)):
                if fn is not None:
                    t0 = time.perf_counter()
                    fn()
                    runs[key].append(time.perf_counter() - t0)
        t_verify, t_plain, t_checked = min(runs["verify"]), min(runs["plain"]), min(runs["checked"])
        no_crc = _stored_bytes(twin) / 1e6 / min(runs["twin"]) if twin is not None else 0.0
    return VerifyBench(mb, mb / t_verify, mb / t_plain, mb / t_checked, no_crc)
