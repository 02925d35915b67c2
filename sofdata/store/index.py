"""The metadata index: every episode's and product's committed attributes, read without parsing them.

Listing a store (``Store.episodes``, ``inspect``, ``status``, the stages' "what is missing" plans, the
training loaders) used to open and parse every episode's ``zarr.json`` and every product's, about a
hundred microseconds to milliseconds each. The index keeps, per group, the attributes last read
together with the ``stat`` of the file they came from (mtime in ns, size, inode), and per product-kind
a lookup costs one ``stat`` and re-reads the file when that ``stat`` differs. It is a cache of the tree, never the truth:

- the commit protocol is unchanged (one rename per episode or product, see ``layout``); nothing is
  written to the index at commit, so a crash can never leave it claiming what is not there;
- a missing, damaged or foreign index is ignored and rebuilt by the next listing; an entry whose
  file changed (a new commit renames a new file in place, damage edits it) fails its ``stat`` and the
  file is read as before -- the same errors, the same warnings;
- an entry is stored only when its file is older than ``RACY_S`` (the "racy" rule of git's index: a
  file changed twice within one timestamp tick could keep its ``stat``), so a fresh entry is read again
  until it is old enough to trust;
- the index is split in ``SHARDS`` files by a hash of the episode id, written only when changed, each
  by write-then-rename; two processes writing the same shard lose one's additions, never correctness.

Off unless ``SOFDATA_STORE_INDEX=1`` (see ``enabled``): without it every lookup reads the file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

INDEX_DIR = ".index"
INDEX_VERSION = 1
SHARDS = 16
RACY_S = 2.0

Stamp = list[int]


def enabled() -> bool:
    """Opt-in (``SOFDATA_STORE_INDEX=1``): measured on a local disk at 1k episodes, interleaved in one run,
    it made ``status`` 1.8x and an ingest rerun 1.16x faster but a flow rerun 0.88x (the shards' JSON is the
    same JSON as the files', so it saves only the open and read calls). Meant for filesystems where opening
    a file costs far more than a ``stat`` (network mounts; not measured here)."""
    return os.environ.get("SOFDATA_STORE_INDEX", "0").strip().lower() in ("1", "on", "true", "yes")


def _stamp(path: str) -> Stamp | None:
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    return [st.st_mtime_ns, st.st_size, st.st_ino]


def _shard(episode_id: str) -> int:
    return hashlib.blake2s(episode_id.encode(), digest_size=2).digest()[0] % SHARDS


class MetadataIndex:
    """The index of one store (see the module docstring). Keys are episode ids; per episode, entries by the
    path of the group relative to the episode (``""``: the episode, ``flow/v1``: a product)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.dir = self.root / INDEX_DIR
        self._shards: dict[int, dict[str, dict[str, Any]]] = {}
        self._dirty: set[int] = set()

    def _entries(self, episode_id: str) -> dict[str, Any]:
        s = _shard(episode_id)
        shard = self._shards.get(s)
        if shard is None:
            shard = self._shards[s] = self._load(s)
        return shard.setdefault(episode_id, {})

    def _load(self, s: int) -> dict[str, dict[str, Any]]:
        try:
            doc = json.loads((self.dir / f"episodes-{s:02d}.json").read_bytes())
        except (OSError, ValueError):
            return {}
        if not isinstance(doc, dict) or doc.get("version") != INDEX_VERSION or not isinstance(doc.get("episodes"), dict):
            return {}
        return {k: v for k, v in doc["episodes"].items() if isinstance(v, dict)}

    def _trusted(self, stamp: Stamp) -> bool:
        return time.time_ns() - stamp[0] > RACY_S * 1e9

    def attrs(self, episode_id: str, rel: str, group_dir: Path, read: Callable[[Path], Any]) -> Any:
        """``read(group_dir)`` (the group's attrs, None when it has no zarr.json), from the index while the
        zarr.json keeps its stat. ``read`` raising (damage) is passed on and nothing is cached."""
        stamp = _stamp(os.path.join(group_dir, "zarr.json"))
        entries = self._entries(episode_id)
        key = f"a:{rel}"
        cached = entries.get(key)
        if stamp is None:
            if cached is not None:
                del entries[key]
                self._dirty.add(_shard(episode_id))
            return None
        if isinstance(cached, list) and len(cached) == 2 and cached[0] == stamp:
            return cached[1]
        if cached is not None:
            del entries[key]
            self._dirty.add(_shard(episode_id))
        value = read(group_dir)
        if value is not None and self._trusted(stamp):
            entries[key] = [stamp, value]
            self._dirty.add(_shard(episode_id))
        return value

    def forget(self, episode_ids: set[str]) -> None:
        """Drop the entries of episodes no longer in the store (from the shards loaded)."""
        for s, shard in self._shards.items():
            gone = [k for k in shard if k not in episode_ids]
            for k in gone:
                del shard[k]
            if gone:
                self._dirty.add(s)

    def load_all(self) -> None:
        for s in range(SHARDS):
            if s not in self._shards:
                self._shards[s] = self._load(s)

    def save(self) -> None:
        """Write the shards that changed (write-then-rename); a store that cannot be written is left as it is."""
        if not self._dirty:
            return
        import uuid

        tmp = None
        try:
            self.dir.mkdir(exist_ok=True)
            for s in sorted(self._dirty):
                path = self.dir / f"episodes-{s:02d}.json"
                tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}.tmp")
                tmp.write_text(json.dumps({"version": INDEX_VERSION, "episodes": self._shards.get(s, {})},
                                          separators=(",", ":"), default=str))
                os.replace(tmp, path)
                tmp = None
        except OSError as err:
            log.debug("%s: metadata index not written (%s)", self.root, err)
            if tmp is not None:
                try:
                    tmp.unlink()
                except OSError:
                    pass
        self._dirty.clear()
