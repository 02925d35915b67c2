"""Per-episode stages on Dask: a LocalCluster of processes (``--workers N``) or any running
cluster (``--scheduler ADDRESS``: ``dask scheduler`` + ``dask worker``, dask-jobqueue, Kubernetes).

Generic: a stage hands ``run_units`` its units and a per-unit task (one source
file for ingest, one episode for flow); this module knows no stage. A worker
writes only its own episode's arrays under ``.staging`` and commits them with
one atomic rename; the coordinator (this process) writes the store-level
records. A worker that dies mid-task loses nothing: Dask reruns the task
elsewhere and the rerun skips what was already committed. Nothing it wrote
outlives the run: every staging folder a task creates is owned by the run and
the task (``staging_owner``: a run id and a task id in the folder's name), so the
retry of a task first reclaims what its earlier attempt left, the run reclaims
everything its tasks left once they are all done, and a later run reclaims the
folders of a run that is no longer registered (its coordinator was killed) --
none of which asks whether a worker's pid is still alive. A task that fails on
bad input (a frame over the memory budget, say) fails its item, not the worker.
The store must be on a filesystem every worker sees.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError, SofdataError
from sofdata.store import layout

log = logging.getLogger(__name__)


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
    (a sample every 10 ms) is off too, and the monitoring cadences are slower: the event-loop
    tick (20 ms, only for "event loop blocked" warnings), the system monitor (0.5 s, dashboard
    figures) and the nannies' memory monitor (0.1 s; the memory limit then acts within 1 s).
    Measured with 2 workers on 2 cores, an idle cluster took 5% of a core in this process
    (scheduler, nannies) and 5% in the workers; 1% each with these. Clusters given with
    ``--scheduler`` keep their own settings.
    """
    import dask
    import distributed  # noqa: F401  (registers the distributed config)

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    return dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                            "distributed.worker.profile.enabled": False,
                            "distributed.admin.tick.interval": "1s",
                            "distributed.admin.system-monitor.interval": "5s",
                            "distributed.worker.memory.monitor-interval": "1s"})


def dashboard_line(client) -> str:
    try:
        return f"Dask dashboard: {client.dashboard_link}"
    except Exception:  # noqa: BLE001 - no dashboard (bokeh missing)
        return "Dask dashboard: none (install bokeh for one)"


def check_store_visible(client, root: Path) -> None:
    """Fail early when a worker cannot see the store (it must be on a shared filesystem)."""
    marker = str(layout.group_meta(Path(root)))
    seen = client.run(os.path.exists, marker)
    blind = [w for w, ok in seen.items() if not ok]
    if blind:
        raise ConfigError(f"{len(blind)} Dask worker(s) cannot see the store {root} (e.g. {blind[0]}): "
                          "put it on a filesystem shared by all workers")


def task_id(key: str) -> str:
    """A task's id in staging folder names: a short hash of its Dask key (keys may hold dots)."""
    return hashlib.sha256(key.encode()).hexdigest()[:10]


def run_owned(run: str, task_key: str, root: str, task: Callable[[Any], Any], unit: Any) -> Any:
    """On a worker: reclaim what an earlier attempt of this task left (a killed worker), then run the task
    with every staging folder it creates owned by ``run`` and this task."""
    from sofdata.store.writer import reclaim_staging, staging_owner

    tid = task_id(task_key)
    reclaim_staging(Path(root), run, tid)
    with staging_owner(run, tid):
        return task(unit)


@contextmanager
def registered_run(root: Path) -> Iterator[str]:
    """A new run id, registered in ``.writers`` while the block runs (``live_runs`` sees it); at the end the
    staging folders its tasks left are reclaimed."""
    from sofdata.store.writer import RUNS, reclaim_staging

    run = uuid.uuid4().hex[:12]
    wdir = Path(root) / RUNS
    wdir.mkdir(exist_ok=True)
    marker = wdir / f"run.{socket.gethostname().replace('.', '_')}.{os.getpid()}.{run}"
    marker.write_text(json.dumps({"stage": "dask run", "run": run, "pid": os.getpid(), "started_at": time.time()}))
    try:
        yield run
    finally:
        reclaim_staging(Path(root), run)
        marker.unlink(missing_ok=True)


def run_batch_owned(run: str, task_key: str, root: str, task: Callable[[list[Any]], list[Any]],
                    units: list[Any]) -> list[Any]:
    """``run_owned`` for a batch of units (``run_units(batch=...)``): one outcome per unit, in order."""
    outcomes = run_owned(run, task_key, root, task, units)
    if not isinstance(outcomes, list) or len(outcomes) != len(units):
        raise SofdataError(f"task {task_key}: {len(units)} units but {type(outcomes).__name__} outcomes")
    return outcomes


def batches(units: Sequence[Any], group: Callable[[Any], Any], most: int) -> list[list[Any]]:
    """``units`` cut into runs of consecutive units of the same ``group``, each of at most ``most``."""
    out: list[list[Any]] = []
    last: Any = object()
    for unit in units:
        g = group(unit)
        if not out or g != last or len(out[-1]) >= most:
            out.append([])
        out[-1].append(unit)
        last = g
    return out


def batch_size(units: int, threads: int, per_thread: int = 4) -> int:
    """Units per task: an even share of ``per_thread`` tasks for each worker thread (at least 1)."""
    return max(1, -(-units // (max(1, threads) * per_thread)))


def run_units(store, units: Sequence[Any], task: Callable[[Any], Any], *, key: Callable[[Any], str],
              commit: Callable[[Any, Any], None], workers: int | None, scheduler: str | None,
              resources: dict[str, float] | None = None,
              on_error: Callable[[Any, Exception], None] | None = None,
              batch: Callable[[Any], Any] | None = None) -> None:
    """Run ``task(unit)`` for every unit on Dask workers and ``commit(unit, result)`` each result here.

    The stage supplies ``task`` (a picklable callable that writes the unit's own products under
    ``.staging`` and commits them) and ``commit`` (the coordinator's store-level bookkeeping). A task
    that raises goes to ``on_error(unit, err)``; without one it stops the run as a SofdataError.
    ``resources`` (e.g. ``{"GPU": 1}``) are asked per task and given to the workers of a local cluster.

    ``batch``: a unit's group (an RLDS record's shard, say). Consecutive units of one group then run as one
    Dask task of up to ``batch_size`` units (4 tasks per worker thread), and ``task`` takes that list and
    returns one outcome per unit, in order: its result, or the Exception it raised (that unit's
    ``on_error``). Each unit stays the item of the stage: committed (``commit``) and resumed on its own; a
    task rerun after a worker died redoes its batch, skipping what was committed. Measured with one task
    per 40-frame RLDS record on 2 workers, the tasks' own cost (scheduling, the store opened per task)
    was a quarter of the coordinator's and workers' CPU beyond one process's ingest.
    """
    from distributed import as_completed

    with dask_client(workers, scheduler, resources if not scheduler else None) as client, \
            registered_run(store.root) as run:
        check_store_visible(client, store.root)
        if batch is None:
            futures = {client.submit(partial(run_owned, run, key(unit), str(store.root), task), unit,
                                     key=key(unit), pure=False, retries=2, resources=resources): [unit]
                       for unit in units}
        else:
            most = batch_size(len(units), sum(client.nthreads().values()))
            futures = {}
            for group in batches(units, batch, most):
                k = key(group[0]) if len(group) == 1 else f"{key(group[0])}+{len(group) - 1}"
                futures[client.submit(partial(run_batch_owned, run, k, str(store.root), task), group, key=k,
                                      pure=False, retries=2, resources=resources)] = group
        for fut in as_completed(futures):
            group = futures[fut]
            try:
                outcomes = fut.result() if batch is not None else [fut.result()]
            except Exception as err:  # a worker-side failure of the task itself: each of its units fails
                if on_error is None:
                    raise SofdataError(f"task {fut.key} failed on the cluster: {err}") from err
                for unit in group:
                    on_error(unit, err)
                continue
            for unit, result in zip(group, outcomes, strict=True):
                if batch is not None and isinstance(result, Exception):
                    if on_error is None:
                        raise SofdataError(f"task {key(unit)} failed on the cluster: {result}") from result
                    on_error(unit, result)
                else:
                    commit(unit, result)
    store.clean_staging()
