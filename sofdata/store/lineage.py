"""Fingerprints of inputs and configurations, the lineage record products keep, and staleness.

A product is current when it was made with the same configuration (``config_hash``) from the
upstream data that is in the store now: flow from the episode's committed frames, skills from the
committed flow version they encode. ``upstream`` gives those stamps (written into the lineage by the
producing stage) and ``is_current`` compares them; flow, tokenize and ``status`` all use these two.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Any

from sofdata.store import layout

_EDGE_BYTES = 1 << 20


def config_hash(config: Any) -> str:
    """Stable short hash of a JSON-serialisable configuration (key order does not matter)."""
    text = json.dumps(config, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_fingerprint(path: Path) -> str:
    """Cheap content fingerprint of a source file or folder.

    Size + mtime + the sha256 of the first and last MiB: reading whole
    multi-GB recordings on every rerun would make incremental ingest slow.
    A folder (ROS 2 bag, BridgeData trajectory) hashes the fingerprints of
    its files in sorted order.

    A folder is walked with ``os.scandir`` and each file stat'ed once (``pathlib``'s ``rglob``, ``is_file``,
    ``is_dir`` and ``stat`` made 3 stats and most of the CPU of an ingest rerun): the same digest as that
    walk, byte for byte -- the same files (regular files, symlinks to them included, symlinked folders not
    entered), in the same order (``Path`` order: by path components), the same relative names.
    """
    path = Path(path)
    top = os.fspath(path)
    st = os.stat(top)
    if not stat.S_ISDIR(st.st_mode):
        return _file_print(top, st)
    files: list[tuple[tuple[str, ...], str, os.stat_result]] = []
    stack: list[tuple[str, tuple[str, ...]]] = [(top, ())]
    while stack:
        folder, rel = stack.pop()
        try:
            it = os.scandir(folder)
        except OSError:
            continue
        with it:
            for entry in it:
                parts = (*rel, entry.name)
                try:
                    if entry.is_dir(follow_symlinks=False):
                        stack.append((entry.path, parts))
                        continue
                    est = os.stat(entry.path)  # follows a symlink, as Path.is_file did
                except OSError:
                    continue
                if stat.S_ISREG(est.st_mode):
                    files.append((parts, entry.path, est))
    h = hashlib.sha256()
    for parts, full, est in sorted(files, key=lambda f: f[0]):
        h.update("/".join(parts).encode())
        h.update(_file_print(full, est).encode())
    return "dir:" + h.hexdigest()[:24]


def _file_print(path: str, st: os.stat_result) -> str:
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}".encode())
    with open(path, "rb") as f:
        h.update(f.read(_EDGE_BYTES))
        if st.st_size > 2 * _EDGE_BYTES:
            f.seek(-_EDGE_BYTES, os.SEEK_END)
            h.update(f.read(_EDGE_BYTES))
    return h.hexdigest()[:24]


def sha256_file(path: Path) -> str:
    """Full sha256 of a file (weights, checkpoints): these must be exact."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def code_version() -> str:
    from sofdata._version import __version__

    return __version__


def upstream(ep: Any, kind: str, flow: str | None = None) -> dict[str, Any]:
    """The stamps of what a ``kind`` product of ``ep`` is made from (skills: from flow version ``flow``)."""
    if kind in (layout.FLOW, layout.PROXIES):
        return {"episode_committed_at": ep.meta["committed_at"]}
    if kind == layout.SKILLS:
        flow_lineage = ep.product_lineage(layout.FLOW, flow) if flow else None
        return {"flow_committed_at": flow_lineage.get("committed_at") if flow_lineage else None}
    raise ValueError(f"unknown product kind {kind!r}")


def is_current(ep: Any, kind: str, version: str, chash: str | None = None) -> bool:
    """Is ``ep``'s ``kind`` product ``version`` complete, made from the current upstream data and (when
    ``chash`` is given) with that configuration hash?"""
    lineage = ep.product_lineage(kind, version)
    if lineage is None or (chash is not None and lineage.get("config_hash") != chash):
        return False
    stamps = upstream(ep, kind, lineage.get("flow"))
    return all(v is not None and lineage.get(k) == v for k, v in stamps.items())
