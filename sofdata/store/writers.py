"""Who else is writing to a store: an honest count without a lock.

Commits are lock-free by design (one atomic rename per episode or product; exactly one of two
processes committing the same item wins, see ``layout``). What a stage needs is to know, and
say, that another process writes at the same time: each running stage leaves a small file in
``.writers/`` for its lifetime; a stage starting sees the live ones (and in-progress staging
folders of other processes) and logs one line naming them. Items the other process commits
first are then reported as "already present", never as written.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from sofdata.store import layout
from sofdata.store.writer import STALE_FOREIGN_S, _pid_alive

if TYPE_CHECKING:
    from sofdata.store.store import Store

log = logging.getLogger(__name__)

WRITERS = ".writers"
_HOST = socket.gethostname().replace(".", "_")


def _alive(host: str, pid: int, path: Path) -> bool:
    if host == _HOST:
        return _pid_alive(pid)
    try:
        return time.time() - path.stat().st_mtime < STALE_FOREIGN_S
    except OSError:
        return False


def other_writers(root: Path) -> list[str]:
    """Running stages of other processes, and other processes' in-progress staging folders."""
    me = os.getpid()
    seen: dict[tuple[str, int], str] = {}
    wdir = root / WRITERS
    for f in sorted(wdir.iterdir()) if wdir.is_dir() else []:
        parts = f.name.split(".")
        if len(parts) != 4 or not parts[2].isdigit():
            continue
        stage, host, pid = parts[0], parts[1], int(parts[2])
        if (host, pid) == (_HOST, me):
            continue
        if not _alive(host, pid, f):
            f.unlink(missing_ok=True)  # left by a process that is gone
            continue
        try:
            since = time.strftime("%H:%M:%S", time.localtime(json.loads(f.read_text())["started_at"]))
        except (OSError, ValueError, KeyError, TypeError):
            since = "?"
        seen[(host, pid)] = f"{stage} (pid {pid}{'' if host == _HOST else ' on ' + host}, since {since})"
    sdir = root / layout.STAGING
    for entry in sorted(sdir.iterdir()) if sdir.is_dir() else []:
        parts = entry.name.rsplit(".", 3)
        if len(parts) != 4 or not parts[2].isdigit():
            continue
        host, pid = parts[1], int(parts[2])
        if (host, pid) != (_HOST, me) and (host, pid) not in seen and _alive(host, pid, entry):
            seen[(host, pid)] = f"a writer (pid {pid}{'' if host == _HOST else ' on ' + host}, writing {parts[0]})"
    return list(seen.values())


@contextmanager
def writing(store: Store, stage: str) -> Iterator[list[str]]:
    """Announce this process as a writer of ``store`` for the block; yields (and logs) the other writers."""
    wdir = store.root / WRITERS
    wdir.mkdir(exist_ok=True)
    others = other_writers(store.root)
    if others:
        log.warning("%s: another sofdata process is writing to this store: %s; what it commits first is "
                    "counted as already present here", store.root, "; ".join(others))
    me = wdir / f"{stage}.{_HOST}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    me.write_text(json.dumps({"stage": stage, "pid": os.getpid(), "host": socket.gethostname(),
                              "started_at": time.time()}))
    try:
        yield others
    finally:
        me.unlink(missing_ok=True)
        store.save_index()
