"""`sofdata bench rlds`: frames/s of `ingest rlds` against a bare loop over the same records.

A synthetic TFDS dataset (BridgeData-like: 256x256 JPEG camera, 7-d action, 7-d state, instruction)
is written with the reader's own protobuf schema and framing. Timed, interleaved ``repeats`` times:

- ``bare``: read every record (both CRCs checked), parse the Example, ``cv2.imdecode`` every JPEG of
  the camera fully, straight to RGB (``IMREAD_COLOR_RGB``; BGR + one conversion on an OpenCV without it):
  what any reader of these files must do, nothing else;
- ``reader``: the rlds source alone (list units, fingerprint, read, check and decode every frame into
  its chunks), no store: what the reader adds over the bare loop;
- ``ingest``: ``ingest rlds`` into a fresh store with ``--frame-codec source`` (the JPEG bytes are
  kept; each one is also structurally checked and decoded, as the ingest always does): what the
  store adds (the frames packed into one shard file per episode, the episode's arrays and commit, the
  unit's source record); with ``compare_layouts`` also with one chunk file per frame (the layout before);

each on one core (every thread pinned, OpenCV's pool off), then with 2 workers: the bare loop in 2
processes over the shards, the ingest on a local Dask cluster of 2 workers (started once, timed apart).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sofdata.bench.flow_bench import load_average, one_core
from sofdata.sources.rlds import tfrecord as tfr

CAMERA = "steps/observation/image_0"


def _features_json(size: int) -> dict:
    pkg = "tensorflow_datasets.core.features."

    def tensor(dtype, *dims):
        return {"pythonClassName": pkg + "tensor_feature.Tensor",
                "tensor": {"shape": {"dimensions": [str(d) for d in dims]} if dims else {}, "dtype": dtype,
                           "encoding": "none"}}

    def fdict(**f):
        return {"pythonClassName": pkg + "features_dict.FeaturesDict", "featuresDict": {"features": f}}

    img = {"pythonClassName": pkg + "image_feature.Image",
           "image": {"shape": {"dimensions": [str(size), str(size), "3"]}, "dtype": "uint8", "encodingFormat": "jpeg"}}
    steps = fdict(observation=fdict(image_0=img, state=tensor("float32", 7)), action=tensor("float32", 7),
                  language_instruction={"pythonClassName": pkg + "text_feature.Text", "text": {}},
                  is_first=tensor("bool"), is_last=tensor("bool"), is_terminal=tensor("bool"))
    return fdict(steps={"pythonClassName": pkg + "dataset_feature.Dataset",
                        "sequence": {"feature": steps, "length": "-1"}},
                 episode_metadata=fdict(file_path={"pythonClassName": pkg + "text_feature.Text", "text": {}}))


def write_bench_dataset(root: Path, episodes: int, steps: int, size: int, shards: int, blur: float = 3.0) -> Path:
    """A TFDS folder bench_dataset/1.0.0 of ``episodes`` records in ``shards`` shards; the frames are crops of
    noise blurred by ``blur`` (a Gaussian sigma in pixels: less blur, more detail, larger JPEGs)."""
    import json

    version = root / "bench_dataset" / "1.0.0"
    version.mkdir(parents=True)
    (version / "features.json").write_text(json.dumps(_features_json(size)))
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (size * 2, size * 2, 3), dtype=np.uint8), (0, 0), blur)
    lengths = [0] * shards
    with ExitStack() as stack:
        files = [stack.enter_context(open(version / f"bench_dataset-train.tfrecord-{i:05d}-of-{shards:05d}", "wb"))
                 for i in range(shards)]
        for e in range(episodes):
            jpegs = []
            for t in range(steps):
                y, x = (3 * t + 7 * e) % size, (5 * t + 11 * e) % size
                _, buf = cv2.imencode(".jpg", base[y : y + size, x : x + size], [cv2.IMWRITE_JPEG_QUALITY, 90])
                jpegs.append(buf.tobytes())
            flags = np.zeros(steps, np.int64)
            ex = {CAMERA: ("bytes", jpegs),
                  "steps/observation/state": ("float", rng.normal(size=steps * 7)),
                  "steps/action": ("float", rng.normal(size=steps * 7)),
                  "steps/language_instruction": ("bytes", [f"task {e % 5}".encode()] * steps),
                  "steps/is_first": ("int", np.r_[1, flags[1:]]), "steps/is_last": ("int", np.r_[flags[1:], 1]),
                  "steps/is_terminal": ("int", np.r_[flags[1:], 1]),
                  "episode_metadata/file_path": ("bytes", [f"ep{e}".encode()])}
            files[e % shards].write(tfr.frame_record(tfr.serialize_example(ex)))
            lengths[e % shards] += 1
    (version / "dataset_info.json").write_text(json.dumps({
        "name": "bench_dataset", "fileFormat": "tfrecord",
        "splits": [{"name": "train", "shardLengths": [str(n) for n in lengths]}]}))
    return version


# the cheapest way OpenCV has to RGB pixels: straight from the decoder (OpenCV >= 4.10), else BGR + one conversion
_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def _mean_jpeg_bytes(path: str) -> float:
    sizes = [len(j) for data in tfr.iter_records(Path(path)) for j in tfr.parse_example(data)[CAMERA][1]]
    return float(np.mean(sizes)) if sizes else 0.0


def bare_shard(path: str) -> int:
    """The bare loop over one shard: records (CRCs checked) -> Example -> every camera JPEG decoded to RGB."""
    frames = 0
    for data in tfr.iter_records(Path(path)):
        ex = tfr.parse_example(data)
        for jpeg in ex[CAMERA][1]:
            if _RGB is not None:
                img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), _RGB)
            else:
                img = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            if img is None:
                raise RuntimeError(f"bench bare loop: a JPEG of {path} does not decode")
            frames += 1
    return frames


def reader_pass(version: Path) -> int:
    """The rlds source without a store: every unit fingerprinted and read, every frame decoded."""
    from sofdata.sources import get_source
    from sofdata.sources.images import frame_budget

    src = get_source("rlds")
    frames = 0
    with frame_budget():  # as the ingest reads each unit (the budget is looked up once, not per frame)
        for unit in src.units([version]):
            src.fingerprint(unit)
            for rec in src.read(unit):
                for block, _ in rec.chunks:
                    frames += len(block)
    return frames


def _bare_worker(path: str) -> int:
    cv2.setNumThreads(1)
    return bare_shard(path)


@dataclass
class RLDSBenchResult:
    frames: int
    episodes: int
    size: int
    workers: int
    cluster_start_s: float
    times: dict[str, list[float]] = field(default_factory=dict)
    # one-core modes: this process's CPU seconds (user + system, every thread): on a shared machine the wall
    # time also holds the waits for a core, the CPU time does not
    cpu: dict[str, list[float]] = field(default_factory=dict)
    loads: list[float] = field(default_factory=list)  # the 1-minute load average after each repeat
    cpus: int = field(default_factory=lambda: os.cpu_count() or 0)
    jpeg_bytes: float = 0.0  # the mean size of the camera's JPEGs (decode time grows with it)

    def fps(self, mode: str) -> float:
        return self.frames / statistics.median(self.times[mode])

    def ratio(self, a: str, b: str) -> float:
        return self.fps(a) / self.fps(b)

    def cpu_ratio(self, a: str, b: str) -> float:
        """Frames per CPU second of ``a`` over ``b``."""
        return statistics.median(self.cpu[b]) / statistics.median(self.cpu[a])

    def as_dict(self) -> dict:
        return {"frames": self.frames, "episodes": self.episodes, "size": self.size, "workers": self.workers,
                "cluster_start_s": round(self.cluster_start_s, 2),
                "frames_per_s": {m: round(self.fps(m), 1) for m in self.times},
                "ingest_over_bare_one_core": round(self.ratio("ingest_one_core", "bare_one_core"), 3),
                "reader_over_bare_one_core": round(self.ratio("reader_one_core", "bare_one_core"), 3),
                f"ingest_over_bare_{self.workers}_workers": round(self.ratio("ingest_workers", "bare_workers"), 3),
                "ingest_over_bare_one_core_cpu": round(self.cpu_ratio("ingest_one_core", "bare_one_core"), 3),
                "reader_over_bare_one_core_cpu": round(self.cpu_ratio("reader_one_core", "bare_one_core"), 3),
                **({"packed_over_files_one_core": round(self.ratio("ingest_one_core", "ingest_one_core_files"), 3),
                    f"packed_over_files_{self.workers}_workers": round(self.ratio("ingest_workers",
                                                                                  "ingest_workers_files"), 3),
                    "ingest_files_over_bare_one_core": round(self.ratio("ingest_one_core_files", "bare_one_core"), 3),
                    f"ingest_files_over_bare_{self.workers}_workers": round(self.ratio("ingest_workers_files",
                                                                                       "bare_workers"), 3)}
                   if "ingest_one_core_files" in self.times else {}),
                "load_average": [round(x, 2) for x in self.loads], "cpus": self.cpus,
                "jpeg_bytes": round(self.jpeg_bytes),
                "runs_s": {m: [round(t, 3) for t in ts] for m, ts in self.times.items()},
                "cpu_s": {m: [round(t, 3) for t in ts] for m, ts in self.cpu.items()}}


def _set_frame_layout(value: str | None) -> None:
    """SOFDATA_FRAME_LAYOUT in this process (run on each Dask worker through ``client.run``)."""

    from sofdata.store import layout

    if value is None:
        os.environ.pop(layout.FRAME_LAYOUT_ENV, None)
    else:
        os.environ[layout.FRAME_LAYOUT_ENV] = value


def bench_rlds(episodes: int = 24, steps: int = 40, size: int = 256, shards: int = 4, workers: int = 2,
               repeats: int = 3, workdir: Path | None = None, compare_layouts: bool = False,
               blur: float = 3.0) -> RLDSBenchResult:
    """``workdir``: where the dataset and the stores are written (default the system's temp folder).

    ``compare_layouts``: each ingest also runs with one file per frame (``SOFDATA_FRAME_LAYOUT=files``, the
    layout before packing), interleaved with the packed one in every repeat (modes ``*_files``)."""
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.parallel.dask_runner import dask_client
    from sofdata.store import layout

    logging.getLogger("sofdata.parallel").setLevel(logging.WARNING)
    tmp = Path(tempfile.mkdtemp(prefix="sofdata-bench-rlds-", dir=workdir))
    try:
        version = write_bench_dataset(tmp / "tfds", episodes, steps, size, shards, blur)
        shard_paths = sorted(str(p) for p in version.glob("*.tfrecord-*"))
        jpeg_bytes = _mean_jpeg_bytes(shard_paths[0])
        options = IngestOptions(frame_codec="source")
        layouts = (layout.PACKED, layout.FILES) if compare_layouts else (layout.PACKED,)
        suffix = {layout.PACKED: "", layout.FILES: "_files"}
        modes = ["bare_one_core", "reader_one_core", "ingest_one_core", "bare_workers", "ingest_workers"]
        modes += [f"ingest_{w}{suffix[lay]}" for lay in layouts[1:] for w in ("one_core", "workers")]
        times: dict[str, list[float]] = {m: [] for m in modes}
        cpu: dict[str, list[float]] = {m: [] for m in ("bare_one_core", "reader_one_core", "ingest_one_core",
                                                       *(f"ingest_one_core{suffix[lay]}" for lay in layouts[1:]))}
        saved_layout = os.environ.get(layout.FRAME_LAYOUT_ENV)
        frames = 0
        loads: list[float] = []
        t0 = time.perf_counter()
        with dask_client(workers, None) as client, \
                ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            cluster_start = time.perf_counter() - t0
            list(pool.map(_bare_worker, shard_paths))  # the pool's processes are up before timing
            for r in range(repeats):
                with one_core():
                    t, c = time.perf_counter(), time.process_time()
                    frames = sum(bare_shard(p) for p in shard_paths)
                    times["bare_one_core"].append(time.perf_counter() - t)
                    cpu["bare_one_core"].append(time.process_time() - c)
                    t, c = time.perf_counter(), time.process_time()
                    if reader_pass(version) != frames:
                        raise RuntimeError("bench reader: frames differ from the bare loop's")
                    times["reader_one_core"].append(time.perf_counter() - t)
                    cpu["reader_one_core"].append(time.process_time() - c)
                    for lay in layouts[:: 1 if r % 2 == 0 else -1]:  # which layout goes first alternates
                        _set_frame_layout(lay)
                        store = tmp / f"one-{r}-{lay}.zarr"
                        t, c = time.perf_counter(), time.process_time()
                        report = ingest("rlds", [version], store, options=options)
                        times[f"ingest_one_core{suffix[lay]}"].append(time.perf_counter() - t)
                        cpu[f"ingest_one_core{suffix[lay]}"].append(time.process_time() - c)
                        if report.errors or report.frames != frames:
                            raise RuntimeError(f"bench ingest: {report.frames} of {frames} frames, {report.errors[:1]}")
                        shutil.rmtree(store, ignore_errors=True)
                t = time.perf_counter()
                assert sum(pool.map(_bare_worker, shard_paths)) == frames
                times["bare_workers"].append(time.perf_counter() - t)
                for lay in layouts[:: 1 if r % 2 == 0 else -1]:
                    _set_frame_layout(lay)
                    client.run(_set_frame_layout, lay)
                    store = tmp / f"many-{r}-{lay}.zarr"
                    t = time.perf_counter()
                    report = ingest("rlds", [version], store, options=options, scheduler=client.scheduler.address)
                    times[f"ingest_workers{suffix[lay]}"].append(time.perf_counter() - t)
                    if report.errors or report.frames != frames:
                        raise RuntimeError(f"bench ingest (cluster): {report.frames} of {frames} frames")
                    shutil.rmtree(store, ignore_errors=True)
                load = load_average()
                if load is not None:
                    loads.append(load)
        return RLDSBenchResult(frames, episodes, size, workers, cluster_start, times, cpu, loads,
                               jpeg_bytes=jpeg_bytes)
    finally:
        _set_frame_layout(saved_layout)
        shutil.rmtree(tmp, ignore_errors=True)
