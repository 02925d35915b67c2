"""`sofdata bench metaworld`: episodes/s and frames/s of the built-in source, render and sim separated."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from sofdata.ingest.stage import ingest


@dataclass
class MetaWorldBenchResult:
    tasks: list[str]
    episodes: int
    frames: int
    seconds: float
    size: int

    @property
    def episodes_per_s(self) -> float:
        return self.episodes / self.seconds

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds


def bench_metaworld(tasks: list[str], episodes: int, size: int = 128, camera: str = "corner",
                    store: Path | None = None) -> MetaWorldBenchResult:
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        target = store or Path(tmp) / "mw.zarr"
        t0 = time.perf_counter()
        report = ingest("metaworld", [], target, source_options={
            "tasks": tasks, "episodes": episodes, "size": size, "camera": camera})
        seconds = time.perf_counter() - t0
    return MetaWorldBenchResult(tasks, len(report.written), report.frames, seconds, size)
