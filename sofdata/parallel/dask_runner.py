"""Per-episode stages on Dask: a LocalCluster of processes (``--workers N``) or any running
cluster (``--scheduler ADDRESS``: ``dask scheduler`` + ``dask worker``, dask-jobqueue, Kubernetes).

The unit of work is one source file (ingest) or one episode (flow). A worker
writes only its own episode's arrays under ``.staging`` and commits them with
one atomic rename; the coordinator (this process) writes the store-level
records. A worker that dies mid-task loses nothing: Dask reruns the task
elsewhere, the rerun skips what was already committed, and the dead worker's
staging folder is removed at the end. The store must be on a filesystem every
worker sees.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError, SofdataError

log = logging.getLogger(__name__)
_ESTIMATORS: dict[str, Any] = {}  # per worker process: estimators are built once


@contextmanager
def dask_client(workers: int | None, scheduler: str | None, resources: dict[str, float] | None = None):
    from distributed import Client, LocalCluster

    quiet_dask_logs()
    if scheduler:
        client = Client(scheduler, timeout="20s")
        cluster = None
    else:
        if not workers or workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}")
        try:
            import bokeh  # noqa: F401

            # localhost only, unless the user asks otherwise (SOFDATA_DASHBOARD=0.0.0.0:8787, say)
            dashboard: str | None = os.environ.get("SOFDATA_DASHBOARD") or "127.0.0.1:0"
        except ImportError:
            dashboard = None
        with local_worker_config():
            cluster = LocalCluster(n_workers=workers, processes=True, threads_per_worker=1,
                                   dashboard_address=dashboard, resources=resources, silence_logs=logging.WARNING)
        client = Client(cluster)
    try:
        log.info(dashboard_line(client))
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def quiet_dask_logs() -> None:
    """Dask's INFO lines (scheduler/nanny start-up) are noise in a CLI run; SOFDATA_DEBUG=1 keeps them."""
    if not os.environ.get("SOFDATA_DEBUG"):
        logging.getLogger("distributed").setLevel(logging.WARNING)


def local_worker_config():
    """Dask settings for the workers of a LocalCluster this command starts and stops.

    Dask gives every worker ``MALLOC_TRIM_THRESHOLD_=65536``, which also turns off glibc's
    adaptive mmap threshold, so each large numpy temporary is a fresh mmap and page faults;
    that is right for week-long workers, not for a run-long one (measured: a DIS flow
    episode took ~10% longer in such a worker than in-process). The statistical profiler
    (a sample every 10 ms) is off too. Clusters given with ``--scheduler`` keep their own settings.
    """
    import dask
    import distributed  # noqa: F401  (registers the distributed config)

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    return dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                            "distributed.worker.profile.enabled": False})


def dashboard_line(client) -> str:
    try:
        return f"Dask dashboard: {client.dashboard_link}"
    except Exception:  # no dashboard (bokeh missing)
        return "Dask dashboard: none (install bokeh for one)"


def check_store_visible(client, root: Path) -> None:
    """Fail early when a worker cannot see the store (it must be on a shared filesystem)."""
    marker = str(Path(root) / "zarr.json")
    seen = client.run(os.path.exists, marker)
    blind = [w for w, ok in seen.items() if not ok]
    if blind:
        raise ConfigError(f"{len(blind)} Dask worker(s) cannot see the store {root} (e.g. {blind[0]}): "
                          "put it on a filesystem shared by all workers")


def _ingest_task(store_root: str, source_name: str, source_options: dict, unit, options):
    from sofdata.sources.base import get_source
    from sofdata.sources.ingest import ingest_unit
    from sofdata.store import open_store

    return ingest_unit(open_store(store_root), get_source(source_name, **source_options), unit, options)


def run_ingest_parallel(store, source_name: str, source_options: dict[str, Any], units, options, *,
                        workers: int | None, scheduler: str | None,
                        on_unit: Callable[[Any], None] | None = None):
    from distributed import as_completed

    from sofdata.sources.ingest import IngestReport, record_unit

    report = IngestReport()
    with dask_client(workers, scheduler) as client:
        check_store_visible(client, store.root)
        futures = [client.submit(_ingest_task, str(store.root), source_name, source_options, u, options,
                                 key=f"ingest-{u.key}", pure=False, retries=2) for u in units]
        for fut in as_completed(futures):
            try:
                res = fut.result()
            except Exception as err:  # a worker-side crash of the task itself: report it, go on
                raise SofdataError(f"ingest task failed on the cluster: {err}") from err
            record_unit(store, res, options)
            report.units.append(res)
            if on_unit:
                on_unit(res)
    store.clean_staging()
    report.units.sort(key=lambda r: units.index(r.unit))
    return report


def _flow_task(store_root: str, episode_id: str, version: str, config) -> int:
    from sofdata.flow.base import load_estimator
    from sofdata.flow.stage import compute_episode_flow, fit_batch
    from sofdata.store import open_store
    from sofdata.store.lineage import config_hash

    key = config_hash({"e": config.estimator, "o": config.options})
    if not _ESTIMATORS:  # first task in this worker: one core per worker, no nested thread pools
        import cv2

        cv2.setNumThreads(1)
    if key not in _ESTIMATORS:
        options = dict(config.options)
        if config.estimator in ("dis", "farneback"):
            options["threads"] = 1  # one core per worker process
        _ESTIMATORS[key] = load_estimator(config.estimator, **options)
    store = open_store(store_root)
    ep = store.episode(episode_id)
    fit_batch(_ESTIMATORS[key], config, ep)  # on this worker's own GPU
    return compute_episode_flow(store, ep, version, config, _ESTIMATORS[key])


def run_flow_parallel(store, episodes, version: str, config, report, *, workers: int | None,
                      scheduler: str | None, on_episode: Callable[[str, str | None], None] | None = None) -> None:
    from distributed import as_completed

    gpu = config.estimator == "neuflow" and str(config.options.get("device", "auto")) != "cpu"
    resources = {"GPU": 1} if gpu else None
    with dask_client(workers, scheduler, resources if not scheduler else None) as client:
        check_store_visible(client, store.root)
        futures = {client.submit(_flow_task, str(store.root), ep.id, version, config, key=f"flow-{version}-{ep.id}",
                                 pure=False, retries=2, resources=resources): ep.id for ep in episodes}
        for fut in as_completed(futures):
            eid = futures[fut]
            try:
                report.pairs += fut.result()
                report.computed.append(eid)
                err = None
            except (SofdataError, ValueError, OSError) as exc:
                err = f"episode {eid}: {exc}"
                report.errors.append(err)
            if on_episode:
                on_episode(eid, err)
    store.clean_staging()
