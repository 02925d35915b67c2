"""Test helpers for packed frames (one shard file per episode, see sofdata/store/frame_codec.py): where a
frame's bytes lie in its shard, and ways to damage a shard as a disk or a careless copy would."""

from __future__ import annotations

from pathlib import Path

import google_crc32c
import numpy as np

from sofdata.store.frame_codec import frame_layout, shard_path


def _crc(data: bytes) -> bytes:
    return int(google_crc32c.value(data)).to_bytes(4, "little")


def shard_t(ep) -> int:
    n = frame_layout(ep.path / "frames")
    assert n is not None, f"episode {ep.id}: frames are not packed"
    return n


def shard_of(ep, t: int) -> tuple[Path, int]:
    """(shard file, slot) of frame ``t``."""
    k, j = divmod(t, shard_t(ep))
    return shard_path(ep.path / "frames", k), j


def index_of(path: Path, slots: int) -> np.ndarray:
    data = path.read_bytes()
    return np.frombuffer(data[-(16 * slots + 4):-4], "<u8").reshape(slots, 2).astype(np.int64)


def frame_span(ep, t: int) -> tuple[Path, int, int]:
    """(shard, offset, nbytes) of frame ``t``'s inner chunk (image bytes + 4 crc32c bytes)."""
    path, j = shard_of(ep, t)
    off, n = index_of(path, shard_t(ep))[j]
    return path, int(off), int(n)


def flip_frame_byte(ep, t: int, at: int = 50) -> None:
    path, off, n = frame_span(ep, t)
    data = bytearray(path.read_bytes())
    data[off + min(at, n - 5)] ^= 0xFF
    path.write_bytes(bytes(data))


def replace_frame(ep, t: int, image: bytes) -> None:
    """Frame ``t``'s image replaced by ``image`` with a valid crc32c and index: damage only a decoder sees."""
    slots = shard_t(ep)
    path, j = shard_of(ep, t)
    data = path.read_bytes()
    index = index_of(path, slots)
    chunks = [data[o: o + n] if o >= 0 else None for o, n in index.tolist()]
    chunks[j] = image + _crc(image)
    body, entries = b"", []
    for c in chunks:
        entries.append((len(body), len(c)) if c is not None else (2**64 - 1, 2**64 - 1))
        body += c or b""
    raw = np.array(entries, "<u8").tobytes()
    path.write_bytes(body + raw + _crc(raw))


def flip_index_byte(ep, k: int = 0, back: int = 10) -> None:
    """Flip a byte ``back`` bytes before the end of shard ``k`` (inside its index)."""
    path = shard_path(ep.path / "frames", k)
    data = bytearray(path.read_bytes())
    data[-back] ^= 0x01
    path.write_bytes(bytes(data))


def truncate_shard(ep, keep: int, k: int = 0) -> None:
    path = shard_path(ep.path / "frames", k)
    path.write_bytes(path.read_bytes()[:keep])
