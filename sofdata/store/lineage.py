"""Fingerprints of inputs and configurations, and the lineage record products keep."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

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
    """
    path = Path(path)
    if path.is_dir():
        h = hashlib.sha256()
        for child in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(child.relative_to(path)).encode())
            h.update(file_fingerprint(child).encode())
        return "dir:" + h.hexdigest()[:24]
    st = path.stat()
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
    from sofdata import __version__

    return __version__
