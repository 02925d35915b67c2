"""The ingest stage: read units from a source and commit their episodes to a store.

Incremental: a unit whose source record matches its fingerprint (and whose
episodes are all present) is skipped without being opened; inside a unit, an
episode already in the store is skipped without being decoded. Bad input is
reported per unit or per episode, and the rest of the batch goes on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

from sofdata.errors import (
    DamagedDataError,
    SofdataError,
    SourceError,
    StoreError,
    isolate,
    item_label,
    item_line,
)
from sofdata.errors import reason as _reason
from sofdata.sources.base import EpisodeFailure, EpisodeRecord, Source, Unit, get_source
from sofdata.store import Store, is_store, open_store
from sofdata.store.frame_codec import VIDEO_FALLBACK, parse_frame_codec
from sofdata.store.frames import parse_hw, resize_frames  # noqa: F401  (parse_hw: re-exported)
from sofdata.store.lineage import config_hash
from sofdata.store.writers import writing

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IngestOptions:
    resize_hw: tuple[int, int] | None = None
    overwrite: bool = False
    frame_codec: str = "source"  # raw | png | jpeg[:Q] | source (see sofdata.store.frame_codec)
    # the memory budget of every reader (sofdata.sources.images.frame_budget); None: the defaults
    max_frame_pixels: int | None = None
    max_episode_bytes: int | None = None

    def __post_init__(self) -> None:
        parse_frame_codec(self.frame_codec)
        if self.resize_hw is not None and (min(self.resize_hw) < 8 or max(self.resize_hw) > 4096):
            raise SofdataError(f"--resize {self.resize_hw}: height and width must be in 8..4096")


@dataclass
class UnitResult:
    unit: Unit
    fingerprint: str = ""
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # already present (also: committed first by another process)
    raced: list[str] = field(default_factory=list)  # of skipped: read here, but another process committed it first
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    frames: int = 0
    unit_skipped: bool = False


@dataclass
class IngestReport:
    units: list[UnitResult] = field(default_factory=list)
    others: list[str] = field(default_factory=list)  # other processes seen writing to the store at the start

    @property
    def raced(self) -> list[str]:
        return [e for u in self.units for e in u.raced]

    @property
    def written(self) -> list[str]:
        return [e for u in self.units for e in u.written]

    @property
    def skipped(self) -> list[str]:
        return [e for u in self.units for e in u.skipped]

    @property
    def errors(self) -> list[str]:
        return [e for u in self.units for e in u.errors]

    @property
    def warnings(self) -> list[str]:
        return [w for u in self.units for w in u.warnings]

    @property
    def frames(self) -> int:
        return sum(u.frames for u in self.units)

    @property
    def ok(self) -> bool:
        return not self.errors


def episode_id(unit: Unit, record: EpisodeRecord) -> str:
    return f"{unit.name}.{record.key}" if record.key else unit.name


def _write_record(
    store: Store, unit: Unit, fingerprint: str, record: EpisodeRecord, options: IngestOptions,
    on_frames: Callable[[int], None] | None,
) -> tuple[int, bool]:
    """Write one episode; (frames, committed). committed is False when another process committed the same
    episode first (lock-free commits: exactly one rename wins)."""
    eid = episode_id(unit, record)
    transform = record.transform
    if options.resize_hw is not None:
        transform = f"{transform}+resize{options.resize_hw[0]}x{options.resize_hw[1]}"
    meta: dict[str, Any] = {
        "source": unit.path,
        "source_kind": unit.source,
        "source_fingerprint": record.fingerprint or fingerprint,
        "source_key": record.key,
        "language": record.language,
        "fps": record.fps,
        "camera": record.camera,
        "task": record.task,
        "transform": transform,
        "extra": record.extra,
    }
    fallback = VIDEO_FALLBACK if record.lossy_source else None
    with store.episode_writer(eid, meta, frame_codec=options.frame_codec, lossy_fallback=fallback) as writer:
        for frames, timestamps in record.chunks:
            frames = resize_frames(frames, options.resize_hw)
            writer.append_frames(frames, timestamps)
            if on_frames:
                on_frames(len(frames))
        if record.finish is not None:
            record.finish(record, writer.timestamps)
            writer.meta["extra"] = record.extra
        if record.actions is not None:
            writer.set_actions(record.actions, heldout=record.actions_heldout)
        for key, values in record.states.items():
            writer.set_state(key, values)
        committed = writer.commit(overwrite=options.overwrite)
        return writer.num_frames, committed


def _present(store: Store, episode_id: str) -> bool:
    """Committed with readable metadata (an episode whose zarr.json is damaged is written again)."""
    try:
        return bool(store.episodes([episode_id]))
    except SofdataError:
        return False


def ingest_unit(
    store: Store, source: Source, unit: Unit, options: IngestOptions,
    on_frames: Callable[[int], None] | None = None,
) -> UnitResult:
    """Ingest one unit; never raises for bad input (errors are collected, one line each). Reading and
    writing run inside the options' memory budget (``frame_budget``): a frame or array over it fails its
    episode (or the unit), in this process or on the Dask worker running the unit."""
    from sofdata.sources.images import frame_budget

    with frame_budget(options.max_frame_pixels, options.max_episode_bytes):
        return _ingest_unit(store, source, unit, options, on_frames)


def _ingest_unit(store: Store, source: Source, unit: Unit, options: IngestOptions,
                 on_frames: Callable[[int], None] | None) -> UnitResult:
    result = UnitResult(unit)
    with isolate(result.errors, unit.path) as guard:
        result.fingerprint = source.fingerprint(unit)
    if guard.error is not None:
        return result
    try:
        record = store.source_record(unit.key)
    except StoreError as err:  # only a cache of what was ingested: read the unit again
        result.warnings.append(f"{err}; {unit.path} is read again")
        record = None
    if (
        not options.overwrite
        and record is not None
        and record.get("fingerprint") == result.fingerprint
        and all(_present(store, e) for e in record.get("episodes", []))
    ):
        result.unit_skipped = True
        result.skipped.extend(record.get("episodes", []))
        return result
    with isolate(result.errors, unit.path):  # the reader itself failed: the episodes before it are kept
        for item in source.read(unit):
            if isinstance(item, EpisodeFailure):
                result.errors.append(item_line(item_label(unit.path, item.key), item.reason))
                continue
            eid = episode_id(unit, item)
            if not options.overwrite and store.has_episode(eid):
                try:
                    existing = store.episode(eid).meta.get("source_fingerprint")
                except DamagedDataError as err:  # its metadata is damaged: written again from the source
                    log.warning("%s: re-ingesting %s", err, eid)
                    existing = None
                if existing == (item.fingerprint or result.fingerprint):
                    result.skipped.append(eid)
                    continue
                log.info("%s changed since it was ingested: re-ingesting %s", unit.path, eid)
                item_options = replace(options, overwrite=True)
            else:
                item_options = options
            with isolate(result.errors, item_label(unit.path, item.key)) as guard:
                frames, committed = _write_record(store, unit, result.fingerprint, item, item_options, on_frames)
            if guard.error is None:
                if not committed:  # another process committed it while we read it: present, not written by us
                    result.skipped.append(eid)
                    result.raced.append(eid)
                    continue
                result.frames += frames
                result.written.append(eid)
                result.warnings += [item_line(item_label(unit.path, eid), w) for w in item.warnings]
    return result


def record_unit(store: Store, result: UnitResult, options: IngestOptions) -> None:
    """Coordinator side: remember a fully ingested unit so the next run skips it unopened."""
    if result.errors or result.unit_skipped:
        return
    store.write_source_record(
        result.unit.key,
        {
            "source": result.unit.source,
            "path": result.unit.path,
            "fingerprint": result.fingerprint,
            "episodes": sorted(result.written + result.skipped),
            "options": _options_hash(None if options.resize_hw is None else tuple(options.resize_hw),
                                     options.frame_codec),
        },
    )


@lru_cache(maxsize=16)
def _options_hash(resize_hw: tuple[int, int] | None, frame_codec: str) -> str:
    """The options a source record names (made once per options, not per unit)."""
    return config_hash({"resize": resize_hw} | ({"frame_codec": frame_codec} if frame_codec != "source" else {}))


def ingest_batch_task(store_root: str, source_name: str, source_options: dict, options: IngestOptions,
                      units: list[Unit]) -> list[UnitResult | Exception]:
    """Units of one group (an RLDS shard's records), on a Dask worker: the store and the source opened once,
    then ``ingest_unit`` of each; one outcome per unit (the exception of one that raised)."""
    store = open_store(store_root)
    source = get_source(source_name, **source_options)
    out: list[UnitResult | Exception] = []
    for unit in units:
        try:
            out.append(ingest_unit(store, source, unit, options))
        except Exception as err:  # noqa: BLE001 - that unit's failure, reported for it by the coordinator
            out.append(_picklable(err))
    return out


def _picklable(err: Exception) -> Exception:
    import pickle

    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - an exception that does not travel: its type and message do
        return SofdataError(f"{type(err).__name__}: {err}")


def unit_group(unit: Unit) -> str:
    """The batch of a unit on a cluster: the file it reads (an RLDS record's shard; other sources: itself)."""
    return str(getattr(unit, "shard_file", unit.path))


def _ingest_parallel(store: Store, source_name: str, source_options: dict[str, Any], units: list[Unit],
                     options: IngestOptions, *, workers: int | None, scheduler: str | None,
                     on_unit: Callable[[UnitResult], None] | None = None) -> IngestReport:
    from sofdata.parallel.dask_runner import run_units

    report = IngestReport()

    def commit(_unit: Unit, res: UnitResult) -> None:
        record_unit(store, res, options)
        report.units.append(res)
        if on_unit:
            on_unit(res)

    def failed(unit: Unit, err: Exception) -> None:  # a worker-side crash of the task itself: that unit fails
        res = UnitResult(unit, errors=[f"{unit.path}: ingest task failed on the cluster: {_reason(err)}"])
        report.units.append(res)
        if on_unit:
            on_unit(res)

    run_units(store, units, partial(ingest_batch_task, str(store.root), source_name, source_options, options),
              key=lambda u: f"ingest-{u.key}", commit=commit, on_error=failed, workers=workers, scheduler=scheduler,
              batch=unit_group)
    order = {u.key: i for i, u in enumerate(units)}  # results carry the workers' copies of the units
    report.units.sort(key=lambda r: order[r.unit.key])
    return report


def ingest(
    source_name: str,
    paths: list[Path],
    store_path: str | Path,
    *,
    source_options: dict[str, Any] | None = None,
    options: IngestOptions = IngestOptions(),
    dry_run: bool = False,
    on_unit: Callable[[UnitResult], None] | None = None,
    on_frames: Callable[[int], None] | None = None,
    on_units: Callable[[list[Unit]], None] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> IngestReport:
    """Ingest ``paths`` with the named source into the store (created if missing)."""
    source = get_source(source_name, **(source_options or {}))
    units = source.units([Path(p) for p in paths])
    if not units:
        raise SourceError(f"no {source_name} inputs found in {', '.join(map(str, paths)) or '(nothing)'}")
    if on_units:
        on_units(units)
    report = IngestReport()
    if dry_run:
        store = open_store(store_path) if is_store(store_path) else None
        for unit in units:
            res = UnitResult(unit)
            with isolate(res.errors, unit.path):
                rec = store.source_record(unit.key) if store else None
                res.unit_skipped = rec is not None and rec.get("fingerprint") == source.fingerprint(unit)
            report.units.append(res)
        return report
    store = open_store(store_path, create=True)
    store.clean_staging()
    with writing(store, "ingest") as others:
        report.others = others
        if workers or scheduler:
            parallel = _ingest_parallel(store, source_name, source_options or {}, units, options,
                                        workers=workers, scheduler=scheduler, on_unit=on_unit)
            parallel.others = others
            return parallel
        for unit in units:
            res = ingest_unit(store, source, unit, options, on_frames)
            record_unit(store, res, options)
            report.units.append(res)
            if on_unit:
                on_unit(res)
    return report
