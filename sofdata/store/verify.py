"""``sofdata verify``: check every committed episode and product of a store, and optionally repair.

Checks, per episode and per product: the group metadata is readable; every array it should hold
is there; every chunk the commit-time record lists is on disk and its stored bytes match their
crc32c (no decompression needed). Items committed before records or checksums existed are
checked as far as possible (undecodable chunks) and named as not fully checkable.

``repair`` removes what is damaged so a rerun recomputes exactly that: a damaged product is
deleted (the next flow/tokenize run computes it again); a damaged episode is deleted with its
products, and the source records that list it are dropped so the next ingest reads its source
again (where the source is still at hand). Stale staging folders are removed; damaged source
records and damaged store-level version records are dropped.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sofdata.errors import DamagedDataError
from sofdata.store import index as store_index
from sofdata.store import layout
from sofdata.store.integrity import ArrayCheck, check_array, read_json
from sofdata.store.store import Store, open_store
from sofdata.store.writer import _pid_alive, _staging_name, clean_stale_staging

log = logging.getLogger(__name__)


@dataclass
class Damage:
    kind: str  # "episode", "product", "source record", "version record"
    name: str  # episode id, "<episode>/<kind>/<version>", record key
    reasons: list[str]
    path: str
    source: str = ""  # an episode's source path
    source_present: bool = False
    repaired: bool = False


@dataclass
class VerifyReport:
    root: str
    episodes: int = 0
    products: int = 0
    damaged: list[Damage] = field(default_factory=list)
    unchecked: list[str] = field(default_factory=list)  # items verify could only partly check, and why
    staging: list[str] = field(default_factory=list)  # staging folders seen (stale or in progress)
    bytes_checked: int = 0
    seconds: float = 0.0
    repaired: bool = False

    @property
    def ok(self) -> bool:
        return not self.damaged


def _expected_arrays(meta: dict[str, Any]) -> list[str]:
    names = [layout.FRAMES, layout.TIMESTAMPS]
    if meta.get("has_actions"):
        names.append(layout.ACTIONS)
    if meta.get("has_heldout_actions"):
        names.append(layout.HELDOUT_ACTIONS)
    names += [f"{layout.STATES}/{k}" for k in meta.get("state_keys", []) if isinstance(k, str)]
    return names


_PRODUCT_ARRAYS = {layout.FLOW: [layout.FLOW, layout.FLOW_INDEX], layout.SKILLS: [layout.CODES, layout.STARTS],
                   layout.PROXIES: [layout.FRAMES]}


def _group_attrs(group_dir: Path) -> dict[str, Any]:
    doc = read_json(group_dir / "zarr.json")
    meta = doc.get("attributes", {}).get(layout.META_KEY) if isinstance(doc, dict) else None
    if not isinstance(meta, dict):
        raise DamagedDataError(f"{group_dir / 'zarr.json'}: no sofdata metadata")
    return meta


def _check_group(group_dir: Path, label: str, expected: list[str], report: VerifyReport) -> list[str]:
    """Problems of one committed group (episode or product); notes go to report.unchecked."""
    try:
        meta = _group_attrs(group_dir)
    except FileNotFoundError:
        return [f"{label}: zarr.json is missing"]
    except DamagedDataError as err:
        return [str(err)]
    problems: list[str] = []
    integrity = meta.get(layout.INTEGRITY_KEY)
    records = integrity.get("arrays", {}) if isinstance(integrity, dict) else None
    names = list(dict.fromkeys(expected + (sorted(records) if records else [])))
    if records is None:
        report.unchecked.append(f"{label}: committed before chunk records: a missing chunk cannot be told from "
                                "a fill-value one")
    notes: set[str] = set()
    for name in names:
        rec = records.get(name) if records is not None else None
        if records is not None and rec is None:
            problems.append(f"{label}: {name} is not in the commit record")
            continue
        check: ArrayCheck = check_array(group_dir / name, rec, f"{label}: {name}")
        problems += check.problems
        report.bytes_checked += check.bytes
        notes.update(n.split(": ", 2)[-1] for n in check.unchecked if records is not None or "no chunk" not in n)
    report.unchecked += [f"{label}: {n}" for n in sorted(notes)]
    return problems


def verify_store(path: str | Path, *, repair: bool = False,
                 on_item: Callable[[str, list[str]], None] | None = None) -> VerifyReport:
    """Check every episode and product of the store at ``path``; ``repair`` removes the damaged ones."""
    store: Store = open_store(path)
    root = store.root
    report = VerifyReport(str(root), repaired=repair)
    t0 = time.perf_counter()
    records = store.source_records()
    base = root / layout.EPISODES
    for ep_dir in sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []:
        eid = ep_dir.name
        label = f"episode {eid}"
        report.episodes += 1
        try:
            meta = _group_attrs(ep_dir)
        except (FileNotFoundError, DamagedDataError):
            meta = {}
        problems = _check_group(ep_dir, label, _expected_arrays(meta), report)
        if problems:
            src = str(meta.get("source", "")) or next(
                (str(r.get("path", "")) for r in records.values() if r and eid in r.get("episodes", [])), "")
            report.damaged.append(Damage("episode", eid, problems, str(ep_dir), src, bool(src) and Path(src).exists()))
        if on_item:
            on_item(label, problems)
        if problems:
            continue  # its products go with it
        for kind, arrays in _PRODUCT_ARRAYS.items():
            kind_dir = ep_dir / kind
            for pdir in sorted(p for p in kind_dir.iterdir() if p.is_dir()) if kind_dir.is_dir() else []:
                report.products += 1
                plabel = f"episode {eid}: {kind} {pdir.name}"
                pproblems = _check_group(pdir, plabel, arrays, report)
                if pproblems:
                    report.damaged.append(Damage("product", f"{eid}/{kind}/{pdir.name}", pproblems, str(pdir)))
                if on_item:
                    on_item(plabel, pproblems)
    for kind in layout.PRODUCT_KINDS:
        kdir = root / layout.PRODUCTS / kind
        for vdir in sorted(p for p in kdir.iterdir() if p.is_dir()) if kdir.is_dir() else []:
            try:
                _group_attrs(vdir)
            except (FileNotFoundError, DamagedDataError) as err:
                reason = f"{kind} version record {vdir.name}: {err}"
                report.damaged.append(Damage("version record", f"{kind}/{vdir.name}", [reason], str(vdir)))
                if on_item:
                    on_item(f"{kind} version {vdir.name}", [reason])
    for key, rec in records.items():
        if rec is None:
            f = root / layout.SOURCES / f"{key}.json"
            report.damaged.append(Damage("source record", key, [f"{f}: damaged source record"], str(f)))
    for sbase in (root / layout.STAGING, root / layout.TRASH):
        for entry in sorted(sbase.iterdir()) if sbase.is_dir() else []:
            parts = entry.name.rsplit(".", 3)
            live = len(parts) == 4 and parts[2].isdigit() and parts[1] == _staging_name("x").split(".")[1] \
                and _pid_alive(int(parts[2]))
            state = "in progress (its writer is running)" if live else "left by an interrupted writer, never read"
            report.staging.append(f"{entry.relative_to(root)}: {state}")
    report.seconds = time.perf_counter() - t0
    if repair:
        _repair(store, report, records)
    # the tree was read: in trust mode (no stat per entry) and after a repair, what the episode index says
    # of it is forgotten and rebuilt by the next listing (edits made behind sofdata's back are seen then)
    if repair or store_index.mode() == store_index.TRUST:
        store.drop_index()
    return report


def _remove(path: Path, root: Path) -> None:
    """Move aside with one rename (readers never see half a folder), then delete."""
    trash = root / layout.TRASH / _staging_name(path.name)
    trash.parent.mkdir(parents=True, exist_ok=True)
    path.rename(trash)
    shutil.rmtree(trash, ignore_errors=True)


def _repair(store: Store, report: VerifyReport, records: dict[str, dict[str, Any] | None]) -> None:
    root = store.root
    for d in report.damaged:
        path = Path(d.path)
        if d.kind == "source record":
            path.unlink(missing_ok=True)
        elif path.exists():
            _remove(path, root)
        if d.kind == "episode":
            for key, rec in records.items():
                if rec and d.name in rec.get("episodes", []):
                    store.forget_source(key)  # the next ingest reads this source again
        d.repaired = True
        log.info("removed %s %s", d.kind, d.name)
    clean_stale_staging(root)
