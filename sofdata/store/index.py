"""The episode index: what a store holds, in a few files, so that listing it costs a few file operations.

Listing a store (``Store.episodes``, ``inspect``, ``status``, the stages' "what is missing" plans, an
ingest rerun's source records) used to open and parse every episode's ``zarr.json``, every product's
and every source record: a few file operations per episode and product. The index keeps all of them in
``.index/``::

    .index/catalog-episodes.json    {episode id: [inode of its folder, its attrs, stamp of its zarr.json]}
    .index/catalog-<kind>.json      {episode id: [inode of its folder, {version: [lineage, stamp]}]}
                                    (kinds: flow, skills, proxies)
    .index/catalog-sources.json     {source key: [record, stamp]} (source records: no intent record, see
                                    ``Store.write_source_record``)
    .index/catalog-<section>.<gen>.log   the entries changed since that snapshot (its ``gen``), one
                                    ``[key, entry]`` JSON line each (``[key, null]``: removed), appended;
                                    created (empty) before its snapshot: a snapshot without its log is
                                    taken as lost and rebuilt
    .index/pending/<token>.json     one intent record per commit (or removal) not folded in yet
    .index/lock                     held (O_EXCL create) by the one process folding records in

(a stamp: mtime in ns, size and inode of the document; a rename keeps all three.)

It is derived, never the truth; the commit stays the one rename of the episode or product folder:

- **Before** each rename a writer writes an intent record (write-then-rename): the path it commits, the
  attrs it commits and the stamp of the staged document. A reader applies every pending record: a
  target document with that stamp is the commit (no read); anything else (the writer crashed before
  its rename, lost a race, is still writing) is read from the tree. So a crash at any point leaves the
  index behind, never wrong.
- Every listing makes one ``scandir`` of ``episodes/``: episodes added or removed by anyone, and an
  episode folder replaced (re-ingested, or a store copied or restored: new inodes), are seen there and
  read from the tree, their products listed again.
- Checked mode (the default): an entry is taken after one ``stat`` of its document shows the same
  stamp, so a ``zarr.json`` damaged or edited in place, or a product folder removed by hand, is seen
  by the next listing as before; what it saves is the open, read and parse of every document. Trust
  mode (``SOFDATA_STORE_INDEX=trust``): no ``stat``, a listing costs O(1) file operations; such edits
  are then seen only after ``sofdata verify`` (which walks the tree and drops the index) -- meant for
  stores only sofdata writes, on filesystems where a ``stat`` is a network round trip.
- A missing, damaged or foreign catalog file is rebuilt from the tree by the next listing; a document
  read from the tree is indexed only once it is older than ``RACY_S`` (git's "racy" rule).
- Records are folded into the catalog (and deleted) by one process at a time (``lock``), at the end
  of each stage and of a listing that found the index behind: the entries they changed are appended to
  the section's log (one ``write``; a torn last line, from a writer killed in it, is skipped by readers
  and cut off by the next writer) before its records are deleted, so a reader that lists records first
  and reads the catalog after sees every commit in one or the other. So a save writes what changed, not
  the whole section: committing episode N costs the same at N = 100 and N = 100,000. Once a log holds
  more bytes than its snapshot (at least ``COMPACT_MIN``), the section is compacted: a new snapshot of
  a new ``gen`` by write-then-rename, then the old log removed (a reader that finds its log gone reads
  the new snapshot); the bytes written stay O(1) per change, amortised. A reader that has a section
  reads only the log's new lines.
- Version 4 catalogs (one JSON per section, no log) are read, and written as version 5 at the next save.

Not seen in trust mode: edits in place behind sofdata's back, products written by a sofdata without
this index, an episode folder replaced by hand with one that got the same inode number.
``SOFDATA_STORE_INDEX=0`` reads the tree on every listing, as before; its writers drop the catalog,
so that it is rebuilt when the index is on again.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import socket
import time
import uuid
import weakref
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

INDEX_DIR = ".index"
PENDING = "pending"
LOCK = "lock"
INDEX_VERSION = 5
READ_VERSIONS = (4, 5)  # 4: a snapshot without a log (no gen), rewritten as 5 at the next save
COMPACT_MIN = 256 * 1024  # a log is folded into a new snapshot once larger than both this and the snapshot
RACY_S = 1.0
EPISODES_SECTION = "episodes"
SOURCES_SECTION = "sources"
PRODUCT_SECTIONS = ("flow", "skills", "proxies")  # layout.PRODUCT_KINDS
SECTIONS = (EPISODES_SECTION, *PRODUCT_SECTIONS, SOURCES_SECTION)
STALE_LOCK_S = 120.0
ENV = "SOFDATA_STORE_INDEX"
DEFAULT_ON = False

_HOST = socket.gethostname().replace(".", "_")


CHECKED, TRUST, OFF = "checked", "trust", "off"


def mode() -> str:
    """``SOFDATA_STORE_INDEX``: ``1`` (checked: each entry is taken after one ``stat`` of its document shows
    it unchanged), ``trust`` (no ``stat``: a listing costs O(1) file operations, edits made in place
    behind sofdata's back are seen after ``sofdata verify``), ``0`` (off: the tree is read, as before)."""
    value = os.environ.get(ENV, "").strip().lower()
    if not value:
        return CHECKED if DEFAULT_ON else OFF
    if value == TRUST:
        return TRUST
    return CHECKED if value in ("1", "on", "true", "yes", CHECKED) else OFF


def enabled() -> bool:
    """Is the index kept and read (``mode`` other than off)?"""
    return mode() != OFF


def section_file(root: Path, name: str) -> Path:
    """The snapshot of a section."""
    return Path(root) / INDEX_DIR / f"catalog-{name}.json"


def log_file(root: Path, name: str, gen: str) -> str:
    """The log of the entries of section ``name`` changed since its snapshot ``gen``."""
    return os.path.join(str(root), INDEX_DIR, f"catalog-{name}.{gen}.log")


def drop(root: Path) -> None:
    """Remove the catalog files, snapshots and logs (the next listing rebuilds them from the tree); pending
    records stay."""
    folder = os.path.join(str(root), INDEX_DIR)
    try:
        names = [n for n in os.listdir(folder) if n.startswith("catalog-")]
    except OSError:
        return
    for n in sorted(names, key=lambda n: not n.endswith(".json")):  # snapshots first: their logs are not read
        try:
            os.unlink(os.path.join(folder, n))
        except FileNotFoundError:
            pass
        except OSError as err:  # a store that cannot be written has no index written either
            log.debug("%s: index not dropped (%s)", root, err)
            return


def _write_atomic(path: Path, payload: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def note(root: Path, record: dict[str, Any] | None) -> None:
    """Write the intent record of a commit or removal (before its rename; see the module docstring).

    ``record``: ``what`` (episode | product | source), ``episode``, ``kind``, ``version``, ``key``, ``stamp``
    (``_file_stamp`` of the committed document in staging, None for a removal), ``value`` (the attrs or record committed)
    and ``busy`` (the path, relative to the store, of what exists until the commit's rename: its staging
    folder, a temp file; None). Off (``SOFDATA_STORE_INDEX=0``): the catalog is dropped instead.
    """
    if record is None or not enabled():
        if os.path.isdir(Path(root) / INDEX_DIR):  # an index kept by runs with it on: rebuilt by the next one
            drop(root)
        return
    pdir = Path(root) / INDEX_DIR / PENDING
    record["at"] = time.time()
    payload = json.dumps(record, separators=(",", ":"), allow_nan=True, default=str).encode()
    record["value"] = json.loads(payload)["value"]  # as a reader of the record gets it (lists, not tuples)
    path = pdir / f"{uuid.uuid4().hex}.json"
    try:
        _write_atomic(path, payload)
    except FileNotFoundError:
        pdir.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, payload)
    record[_TOKEN] = path.name  # in memory only: ``committed`` applies it under the name of its file
    if len(_OWN) < _OWN_MAX:  # this process's own records: folded in without reading them back
        _OWN[path.name] = record


def prepare(record: dict[str, Any]) -> None:
    """An episode commit's record for this process's catalogs only (``committed``), no intent record: an
    episode folder is seen by the listing's ``scandir`` whoever committed it, and read from the tree when
    the catalog has not got it (a writer killed before its stage's end)."""
    record["at"] = time.time()
    record["value"] = json.loads(json.dumps(record["value"], allow_nan=True, default=str))


_OWN: dict[str, dict[str, Any]] = {}
_TOKEN = "_token"
_OWN_MAX = 50_000


_LIVE: dict[str, weakref.WeakSet] = {}  # store root -> the catalogs of this process (see ``committed``)
_REAL: dict[str, str] = {}


def _key(root: Path) -> str:
    text = str(root)
    real = _REAL.get(text)
    if real is None:
        real = _REAL[text] = os.path.realpath(text)
    return real


def committed(root: Path, record: dict[str, Any]) -> None:
    """After the rename (or removal) of ``note``'s record: every catalog of this store in this process takes
    it at once (other processes see it at their next listing)."""
    for catalog in list(_LIVE.get(_key(root), ())):
        catalog.noted(record)


def _doc_path(root: Path, rec: dict[str, Any]) -> str | None:
    what = rec.get("what")
    if what == "episode":
        return f"{root}/episodes/{rec['episode']}/zarr.json"
    if what == "product":
        return f"{root}/episodes/{rec['episode']}/{rec['kind']}/{rec['version']}/zarr.json"
    if what == "source":
        return f"{root}/sources/{rec['key']}.json"
    return None


def _valid_record(rec: Any) -> bool:
    if not isinstance(rec, dict) or rec.get("what") not in ("episode", "product", "source"):
        return False
    if rec["what"] == "source":
        return isinstance(rec.get("key"), str)
    if not isinstance(rec.get("episode"), str):
        return False
    return rec["what"] == "episode" or (rec.get("kind") in PRODUCT_SECTIONS and isinstance(rec.get("version"), str))


Reader = Callable[[Path], Any]  # a group folder -> its attrs (None: no zarr.json), DamagedDataError when damaged


class Catalog:
    """The index of one store, as one process sees it (see the module docstring).

    ``read_group(group_dir)``: the attrs of a group from the tree (None when it has no zarr.json; raises
    DamagedDataError when damaged); ``read_source(path)``: a source record from the tree (None when absent).
    """

    def __init__(self, root: Path, read_group: Reader, read_source: Reader) -> None:
        self.root = Path(root)
        self.dir = self.root / INDEX_DIR
        self._eps = os.path.join(str(self.root), "episodes")  # paths as strings: pathlib cost 0.4 ms an episode
        self._read_group, self._read_source = read_group, read_source
        self.trust = mode() == TRUST  # no stat per entry: O(1) file operations per listing
        self._data: dict[str, dict[str, Any]] = {}  # section -> its entries
        self._stamps: dict[str, tuple[int, int, int] | None] = {}  # section -> stamp of the snapshot read
        self._gen: dict[str, str | None] = {}  # section -> gen of that snapshot (None: none, or version 4)
        self._log_at: dict[str, int] = {}  # section -> bytes of its log read (up to the last whole line)
        self._dirty: set[str] = set()  # sections to write as a new snapshot
        self._changed: dict[str, set[str]] = {}  # section -> keys changed since read: appended to its log
        self._records: dict[str, dict[str, Any]] = {}  # pending record file name -> record
        self._resolved: set[str] = set()  # records whose commit (or failure) is known: deleted when folded in
        self._listing: dict[str, int] | None = None  # episode id -> inode of its folder (this refresh)
        _LIVE.setdefault(_key(self.root), weakref.WeakSet()).add(self)

    def _touch(self, name: str, key: str) -> None:
        self._changed.setdefault(name, set()).add(key)

    # -- files ---------------------------------------------------------
    def _stamp(self, name: str) -> tuple[int, int, int] | None:
        try:
            st = os.stat(section_file(self.root, name))
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def _load(self, name: str) -> dict[str, Any]:
        """A section from its snapshot and log (empty when missing, damaged or of another version); records
        applied."""
        for _ in range(3):
            stamp = self._stamp(name)
            entries: dict[str, Any] = {}
            gen = None
            if stamp is not None:
                try:
                    doc = _parse(section_file(self.root, name).read_bytes())
                    if (isinstance(doc, dict) and doc.get("version") in READ_VERSIONS
                            and isinstance(doc.get("entries"), dict)):
                        entries = doc["entries"]
                        gen = doc.get("gen") if doc.get("version") == INDEX_VERSION else None
                        gen = gen if isinstance(gen, str) and gen.isalnum() else None
                    else:
                        stamp = None
                except (OSError, ValueError):
                    stamp = None
            self._data[name], self._stamps[name], self._gen[name], self._log_at[name] = entries, stamp, gen, 0
            if gen is None or self._read_log(name) is not None:
                break
            # the log of this snapshot is gone: compacted since it was read (the new snapshot holds it all),
            # else lost: rebuilt from the tree
            self._data[name], self._stamps[name], self._gen[name] = {}, None, None
        if self._gen[name] is None:
            self._dirty.add(name)  # rebuilt from the tree (or a version 4 snapshot): a snapshot at the next save
        for token, rec in sorted(self._records.items(), key=_when):
            self._apply(token, rec, only=name)
        return self._data[name]

    def _read_log(self, name: str) -> bool | None:
        """Apply the log lines of section ``name`` not read yet: True if there were any, False if none,
        None when the log is gone (compacted meanwhile; a snapshot is written with its empty log)."""
        gen = self._gen.get(name)
        if gen is None:
            return False
        at = self._log_at.get(name, 0)
        try:
            with open(log_file(self.root, name, gen), "rb") as f:
                if at:
                    f.seek(at)
                data = f.read()
        except FileNotFoundError:
            return None
        except OSError:
            return False
        end = data.rfind(b"\n")
        if end < 0:
            return False
        entries = self._data[name]
        for line in data[:end].split(b"\n"):
            try:
                key, value = json.loads(line)
            except (ValueError, TypeError):
                continue  # a torn line (its writer killed in its write), cut off by the next writer
            if not isinstance(key, str):
                continue
            if value is None:
                entries.pop(key, None)
            else:
                entries[key] = value
        self._log_at[name] = at + end + 1
        return True

    def _sync(self, name: str, force: bool = False) -> bool:
        """Take what other processes folded into section ``name`` since it was read: its log's new lines, or
        the whole section again when its snapshot changed; then every record again. False if unchanged."""
        if force or self._stamp(name) != self._stamps.get(name):
            self._load(name)
            return True
        got = self._read_log(name)
        if got is None:
            self._load(name)
            return True
        if got:
            for token, rec in sorted(self._records.items(), key=_when):
                self._apply(token, rec, only=name)
        return got

    def _section(self, name: str) -> dict[str, Any]:
        if name not in self._data:
            if self._listing is None:
                self.refresh()
            return self._load(name) if name not in self._data else self._data[name]
        return self._data[name]

    def refresh(self) -> None:
        """See new commits: list the pending records (before any catalog file is read), read what was
        folded into the sections since, list ``episodes/``."""
        pdir = self.dir / PENDING
        gone = False
        try:
            names = [n for n in os.listdir(pdir) if n.endswith(".json") and not n.startswith(".")]
        except OSError:
            names = []
        fresh = {}
        for n in names:
            if n in self._records:
                continue
            own = _OWN.get(n)
            if own is not None:
                fresh[n] = own
                continue
            try:
                rec = json.loads((pdir / n).read_bytes())
            except FileNotFoundError:  # folded in meanwhile: the catalog was written first
                gone = True
                continue
            except (OSError, ValueError):
                rec = None
            if _valid_record(rec):
                fresh[n] = rec
            else:  # not a record of ours: the catalog is rebuilt from the tree, the file removed
                log.debug("%s: unreadable index record %s", self.root, n)
                fresh[n] = {"what": "unknown"}
                self._resolved.add(n)
        self._records.update(fresh)
        listing: dict[str, int] = {}
        try:
            with os.scandir(self._eps) as it:
                for entry in it:
                    if entry.is_dir(follow_symlinks=False) and not entry.name.startswith("."):
                        listing[entry.name] = entry.inode()
        except FileNotFoundError:
            pass
        self._listing = listing
        for name in list(self._data):
            if not self._sync(name, force=gone):  # unchanged: only the new records
                for token, rec in sorted(fresh.items(), key=_when):
                    self._apply(token, rec, only=name)
        if any(r.get("what") == "unknown" for r in fresh.values()):
            for name in list(self._data):
                self._data[name] = {}
                self._dirty.add(name)

    def _apply(self, token: str, rec: dict[str, Any], only: str) -> None:
        """Fold one intent record into section ``only`` (if it concerns it)."""
        what = rec.get("what")
        section = {"episode": EPISODES_SECTION, "source": SOURCES_SECTION}.get(what, rec.get("kind"))
        if what == "episode" and only in PRODUCT_SECTIONS:  # a new episode folder holds no products yet
            self._new_episode(rec, only)
            return
        if section != only:
            return
        entries = self._data[only]
        doc = _doc_path(self.root, rec)
        stamp = _file_stamp(doc) if doc is not None else None
        confirmed = stamp is not None and stamp == rec.get("stamp") and rec.get("value") is not None
        busy = rec.get("busy")  # what exists while the commit is in flight (its staging folder, a temp file)
        in_flight = bool(busy) and os.path.lexists(f"{self.root}/{busy}")
        if not in_flight:
            self._resolved.add(token)
        if what == "source":
            key = rec["key"]
            self._touch(only, key)
            entries.pop(key, None)  # read from the tree when asked, unless:
            if confirmed:
                entries[key] = [rec["value"], stamp]
            return
        eid = rec["episode"]
        self._touch(only, eid)
        if what == "episode":
            entries.pop(eid, None)  # the listing reads it again, unless:
            if confirmed and self._listing is not None and eid in self._listing:
                entries[eid] = [self._listing[eid], rec["value"], stamp]
            return
        entry = entries.get(eid)
        if entry is None:
            return  # listed from the tree when asked
        if confirmed:
            entry[1][rec["version"]] = [rec["value"], stamp]
        else:
            entries.pop(eid, None)  # listed again from the tree

    def _new_episode(self, rec: dict[str, Any], kind: str) -> None:
        eid, entries = rec["episode"], self._data[kind]
        doc = _doc_path(self.root, rec)
        stamp = _file_stamp(doc) if doc is not None else None
        ino = self._listing.get(eid) if self._listing is not None else None
        if stamp is not None and stamp == rec.get("stamp") and ino is not None:
            if entries.get(eid, [None])[0] != ino:
                entries[eid] = [ino, {}]
                self._touch(kind, eid)
        elif entries.pop(eid, None) is not None:
            self._touch(kind, eid)

    def _fresh(self, path: str, stamp: Any) -> bool:
        """Does the entry of the document at ``path`` (recorded with ``stamp``) still hold? Checked mode:
        one ``stat``; trust mode: yes."""
        return self.trust or (stamp is not None and _file_stamp(path) == stamp)

    # -- lookups -------------------------------------------------------
    def listing(self) -> dict[str, int]:
        if self._listing is None:
            self.refresh()
        return self._listing  # type: ignore[return-value]

    def episode(self, eid: str) -> Any:
        """The attrs of episode ``eid`` (None: not committed); DamagedDataError when its zarr.json is damaged."""
        entries = self._section(EPISODES_SECTION)
        listing = self.listing()
        ino = listing.get(eid)
        entry = entries.get(eid)
        doc = f"{self._eps}/{eid}/zarr.json"
        if ino is not None and entry is not None and entry[0] == ino and self._fresh(doc, entry[2]):
            return entry[1]
        if ino is None:  # not in this process's listing: committed since? the tree says
            ino = _dir_inode(self._eps, eid)
            if ino is None:
                if entries.pop(eid, None) is not None:
                    self._touch(EPISODES_SECTION, eid)
                return None
            listing[eid] = ino
        stamp = _settled_stamp(doc)
        if entries.pop(eid, None) is not None:
            self._touch(EPISODES_SECTION, eid)
        meta = self._read_group(Path(self._eps, eid))  # damage is raised and nothing is kept
        if meta is not None and stamp is not None:
            entries[eid] = [ino, meta, stamp]
            self._touch(EPISODES_SECTION, eid)
        return meta

    def forget_missing(self) -> None:
        """Drop the entries of episodes no longer listed (after a whole listing)."""
        listing = self.listing()
        for name in (EPISODES_SECTION, *PRODUCT_SECTIONS):
            entries = self._data.get(name)
            if entries is None:
                continue
            gone = [k for k in entries if k not in listing]
            for k in gone:
                del entries[k]
                self._touch(name, k)

    def products(self, eid: str, kind: str) -> dict[str, Any]:
        """{version: lineage} of the committed ``kind`` products of ``eid`` (damaged ones left out, with a
        warning naming them, as the tree listing did)."""
        entries = self._section(kind)
        ino = self.listing().get(eid)
        entry = entries.get(eid)
        if entry is not None and ino is not None and entry[0] == ino:
            if not entry[1]:
                return {}
            if self.trust or all(self._fresh(f"{self._eps}/{eid}/{kind}/{v}/zarr.json", e[1])
                                 for v, e in entry[1].items()):
                return {v: e[0] for v, e in entry[1].items()}
        if ino is None:
            ino = _dir_inode(self._eps, eid)
            if ino is None:
                return {}
        base = f"{self._eps}/{eid}/{kind}"
        versions: dict[str, Any] = {}
        stamps: dict[str, Any] = {}
        keep = True
        try:
            names = sorted(e.name for e in os.scandir(base) if e.is_dir(follow_symlinks=False))
        except (FileNotFoundError, NotADirectoryError):
            names = []
        from sofdata.errors import DamagedDataError

        for v in names:
            doc = f"{base}/{v}/zarr.json"
            stamps[v] = _settled_stamp(doc)
            try:
                lineage = self._read_group(Path(base, v))
            except DamagedDataError as err:
                log.warning("%s: the %s product is treated as absent (run `sofdata verify`)", err, kind)
                keep = False  # a damaged product is looked at again next time (as before)
                continue
            if lineage is not None:
                versions[v] = lineage
                keep = keep and stamps[v] is not None
        if entries.pop(eid, None) is not None or keep:
            self._touch(kind, eid)
        if keep:
            entries[eid] = [ino, {v: [lineage, stamps[v]] for v, lineage in versions.items()}]
        return versions

    def disk_bytes(self) -> int:
        """Bytes of the committed episodes and their products: from the index, walking only the folders it
        has no figure for yet (once: the figure is kept in the entry)."""
        from sofdata.errors import DamagedDataError

        total = 0
        for eid in sorted(self.listing()):
            try:
                if self.episode(eid) is None:
                    continue
            except DamagedDataError as err:  # a damaged episode: its files are counted all the same
                log.debug("%s", err)
            folder = f"{self._eps}/{eid}"
            entry = self._data[EPISODES_SECTION].get(eid)
            total += self._size(entry, 3, folder, EPISODES_SECTION, eid, skip=PRODUCT_SECTIONS)
            for kind in PRODUCT_SECTIONS:
                versions = self.products(eid, kind)
                if not versions:
                    continue
                kdir = f"{folder}/{kind}"
                pentry = self._data[kind].get(eid)
                known = pentry[1] if pentry is not None else {}
                doc = _file_stamp(f"{kdir}/zarr.json")
                total += doc[1] if doc else 0  # the kind's group document
                for v in versions:
                    total += self._size(known.get(v), 2, f"{kdir}/{v}", kind, eid)
        return total

    def _size(self, entry: list[Any] | None, at: int, folder: str, section: str, key: str,
              skip: tuple[str, ...] = ()) -> int:
        """The bytes of an indexed folder: the entry's figure, else walked once and kept in the entry (a
        committed folder does not change; checked mode drops the entry when its document's stamp does)."""
        size = entry[at] if entry is not None and len(entry) > at else None
        if isinstance(size, int):
            return size
        size = tree_bytes(folder, skip=skip)
        if entry is not None:
            del entry[at:]
            entry.extend([None] * (at - len(entry)))
            entry.append(size)
            self._touch(section, key)
        return size

    def source(self, key: str) -> Any:
        """The record of source ``key`` (None when absent); StoreError when damaged."""
        entries = self._section(SOURCES_SECTION)
        path = f"{self.root}/sources/{key}.json"
        entry = entries.get(key)
        if entry is not None and self._fresh(path, entry[1]):
            return entry[0]
        stamp = _settled_stamp(path)
        if entries.pop(key, None) is not None:
            self._touch(SOURCES_SECTION, key)
        rec = self._read_source(Path(path))  # not indexed, or changed: the tree says
        if rec is not None and stamp is not None:
            entries[key] = [rec, stamp]
            self._touch(SOURCES_SECTION, key)
        return rec

    # -- writing -------------------------------------------------------
    def save(self) -> None:
        """Fold the records in: append the entries changed to each section's log (or write a new snapshot
        where the section was rebuilt, or its log outgrew it), then delete the records resolved whose
        section was written. Skipped when another process holds the lock or the store cannot be written."""
        if not self._dirty and not self._resolved and not any(self._changed.values()):
            return
        if not self._lock():
            return
        try:
            for rec in list(self._records.values()):  # the sections the records go to, to fold them in (a
                what = rec.get("what")                   # new episode: it has no products, in every kind)
                section = {"episode": EPISODES_SECTION, "source": SOURCES_SECTION}.get(what, rec.get("kind"))
                for name in ((section, *PRODUCT_SECTIONS) if what == "episode" else (section,)):
                    if name in SECTIONS and name not in self._data:
                        self._load(name)
            for name in list(self._data):  # another process folded records in since: theirs, ours again
                self._sync(name)
            self.dir.mkdir(exist_ok=True)
            written = set()
            todo = self._dirty | {n for n, keys in self._changed.items() if keys}
            for name in sorted(todo & set(self._data)):
                if name in self._dirty or self._gen.get(name) is None:
                    self._write_snapshot(name)
                else:
                    self._append(name)
                written.add(name)
            for token in sorted(self._resolved):
                rec = self._records.get(token, {})
                what = rec.get("what")
                section = {"episode": EPISODES_SECTION, "source": SOURCES_SECTION}.get(what, rec.get("kind"))
                if section not in written and what != "unknown":
                    continue  # its section was not written here: still to be folded into it
                if not token.startswith("noted-"):  # no file behind a noted token
                    try:
                        os.unlink(self.dir / PENDING / token)
                    except FileNotFoundError:
                        pass
                _OWN.pop(token, None)
                self._records.pop(token, None)
                self._resolved.discard(token)
        except OSError as err:
            log.debug("%s: index not written (%s)", self.root, err)
        finally:
            self._unlock()

    def _write_snapshot(self, name: str) -> None:
        """The whole section as a new snapshot (a new gen, by write-then-rename), then the logs of the
        snapshots before it removed."""
        gen = uuid.uuid4().hex[:12]
        payload = json.dumps({"version": INDEX_VERSION, "gen": gen, "entries": self._data[name]},
                             separators=(",", ":"), default=str).encode()
        with open(log_file(self.root, name, gen), "wb"):  # its log first: a snapshot without one is lost
            pass
        _write_atomic(section_file(self.root, name), payload)
        self._stamps[name], self._gen[name], self._log_at[name] = self._stamp(name), gen, 0
        self._dirty.discard(name)
        self._changed.pop(name, None)
        prefix, keep = f"catalog-{name}.", f"catalog-{name}.{gen}.log"
        try:
            stale = [n for n in os.listdir(self.dir) if n.startswith(prefix) and n.endswith(".log") and n != keep]
        except OSError:
            stale = []
        for n in stale:
            try:
                os.unlink(self.dir / n)
            except OSError:
                pass

    def _append(self, name: str) -> None:
        """The changed entries of section ``name`` appended to its log in one write (the lock is held);
        compacted into a new snapshot once the log outgrows the snapshot."""
        entries = self._data[name]
        keys = sorted(self._changed.pop(name, ()))
        payload = b"".join(json.dumps([k, entries.get(k)], separators=(",", ":"), default=str).encode() + b"\n"
                           for k in keys)
        path = log_file(self.root, name, self._gen[name])  # type: ignore[arg-type]
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size
            if size != self._log_at.get(name, 0):  # a torn line (a writer killed in its write): ended here
                payload = b"\n" + payload
            os.write(fd, payload)
        finally:
            os.close(fd)
        end = size + len(payload)
        self._log_at[name] = end
        snap = self._stamps.get(name)
        if end > max(COMPACT_MIN, snap[1] if snap else 0):
            self._write_snapshot(name)

    def noted(self, rec: dict[str, Any]) -> None:
        """This process committed (or removed) what ``rec`` says: the loaded sections and the listing take it
        at once; the record is kept for the sections loaded later (``save`` folds it in)."""
        what = rec.get("what")
        if what == "episode" and self._listing is not None:
            ino = _dir_inode(self._eps, str(rec["episode"]))
            if ino is None:
                self._listing.pop(str(rec["episode"]), None)
            else:
                self._listing[str(rec["episode"])] = ino
        # the name of its intent record (``note``), so that a refresh listing that file takes it as known;
        # none (an episode, a source record): a token with no file behind it
        token = rec.get(_TOKEN) or f"noted-{uuid.uuid4().hex}"
        if token in self._records:
            return
        self._records[token] = rec
        section = {"episode": EPISODES_SECTION, "source": SOURCES_SECTION}.get(what, rec.get("kind"))
        for name in ((section, *PRODUCT_SECTIONS) if what == "episode" else (section,)):
            if name in self._data:
                self._apply(token, rec, only=name)

    def _lock(self) -> bool:
        path = self.dir / LOCK
        for _ in range(2):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if not self._stale_lock(path):
                    return False
                try:
                    os.unlink(path)
                except FileNotFoundError:
                    pass
                continue
            except FileNotFoundError:
                try:
                    self.dir.mkdir(parents=True, exist_ok=True)
                except OSError:
                    return False
                continue
            except OSError:
                return False
            with os.fdopen(fd, "w") as f:
                f.write(f"{_HOST} {os.getpid()} {time.time()}")
            return True
        return False

    def _unlock(self) -> None:
        try:
            os.unlink(self.dir / LOCK)
        except OSError:
            pass

    @staticmethod
    def _stale_lock(path: Path) -> bool:
        try:
            host, pid, _ = path.read_text().split()
            age = time.time() - path.stat().st_mtime
        except (OSError, ValueError):
            return True
        if host == _HOST:
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                return True
            except (PermissionError, ValueError):
                pass
        return age > STALE_LOCK_S


def tree_bytes(top: str, skip: Collection[str] = ()) -> int:
    """Bytes of every file under ``top`` (one scandir per folder, one lstat per file), leaving out the
    folders named in ``skip`` directly under it."""
    total, stack, first = 0, [top], True
    while stack:
        try:
            with os.scandir(stack.pop()) as it:
                for entry in it:
                    try:
                        if entry.is_dir(follow_symlinks=False):
                            if not (first and entry.name in skip):
                                stack.append(entry.path)
                        elif entry.is_file(follow_symlinks=False):
                            total += entry.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
        except OSError:
            pass
        first = False
    return total


def _parse(payload: bytes) -> Any:
    """``json.loads`` with the cyclic garbage collector paused: a snapshot is a million small objects at
    10,000 episodes, and the collections its parse triggers walk every object made so far, so parsing
    cost 5.5, 10.5 and 15 us an entry at 1k, 10k and 30k entries with it on, 4.7, 6.2 and 7.0 off (JSON
    makes no reference cycles)."""
    was = gc.isenabled()
    gc.disable()
    try:
        return json.loads(payload)
    finally:
        if was:
            gc.enable()


def _when(item: tuple[str, dict[str, Any]]) -> float:
    at = item[1].get("at")
    return float(at) if isinstance(at, (int, float)) else 0.0


def _file_stamp(path: str | Path) -> list[int] | None:
    """[mtime in ns, size, inode] of a file (a rename keeps all three), None when it is not there."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_mtime_ns, st.st_size, st.st_ino]


def _settled_stamp(path: str | Path) -> list[int] | None:
    """The stamp of a file about to be read from the tree, None (do not index what is read) while it is
    younger than ``RACY_S``: a file changed twice within one timestamp tick could keep its stamp."""
    stamp = _file_stamp(path)
    if stamp is None or time.time_ns() - stamp[0] < RACY_S * 1e9:
        return None
    return stamp


def _dir_inode(base: str, name: str) -> int | None:
    """The inode of the committed episode folder ``base/name`` (None when it is not one), for an episode
    committed after this process listed the store. ``stat``'s inode; where a filesystem's ``scandir``
    reports another (overlay filesystems), the next listing reads that episode again: slower, not wrong."""
    try:
        os.stat(f"{base}/{name}/zarr.json")
        return os.stat(f"{base}/{name}").st_ino
    except OSError:
        return None
