"""CPU estimators from OpenCV that need no weights: DIS (Kroeger et al., 2016) and Farneback.

Pairs of a batch are spread over a thread pool (OpenCV releases the GIL), one
estimator instance per thread since the OpenCV objects are not thread-safe.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal

import cv2
import numpy as np

from sofdata.errors import ConfigError
from sofdata.flow.base import check_pair, register

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _threads(n: int | None) -> int:
    return max(1, n or len(os.sched_getaffinity(0)))


class _ThreadedCV:
    default_batch = 32

    def __init__(self, threads: int | None) -> None:
        self.threads = _threads(threads)
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def _pair(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        check_pair(frames_a, frames_b)
        grey_a = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames_a]
        grey_b = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames_b]
        out = np.empty((len(grey_a), *grey_a[0].shape, 2), np.float32)

        def pair(i: int) -> None:
            out[i] = self._pair(grey_a[i], grey_b[i])

        if self._pool is None or len(grey_a) == 1:
            for i in range(len(grey_a)):
                pair(i)
        else:
            # Our pool is the parallelism: OpenCV's own threads inside each call only oversubscribe the
            # cores (measured on 2 cores, DIS medium: 1075 -> 1219 pairs/s at 128 px, 56 -> 67 at 480x640;
            # the flow is the same bit for bit with any thread count).
            before = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                list(self._pool.map(pair, range(len(grey_a))))
            finally:
                cv2.setNumThreads(before)
        return out

    def __getstate__(self) -> dict[str, Any]:  # picklable for Dask workers
        state = dict(self.__dict__)
        state.pop("_local"), state.pop("_pool")
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None


@register("dis")
class DISEstimator(_ThreadedCV):
    """OpenCV DIS optical flow; ``preset`` in ultrafast | fast | medium."""

    name = "dis"

    def __init__(self, preset: Literal["ultrafast", "fast", "medium"] = "medium", threads: int | None = None,
                 device: str | None = None) -> None:
        if preset not in _DIS_PRESETS:
            raise ConfigError(f"dis preset {preset!r}: expected one of {', '.join(_DIS_PRESETS)}")
        super().__init__(threads)
        self.preset = preset

    def _pair(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # OpenCV's DIS picks its pyramid depth from the FIRST image it sees and keeps it, and
        # that first result differs from later ones: one instance per thread and frame size,
        # warmed on a blank image of that size, gives every caller the same numbers (measured:
        # a 16x16 warm-up left 128x128 flow 1 px off and 13x slower).
        cache = getattr(self._local, "dis", None)
        if cache is None:
            cache = self._local.dis = {}
        dis = cache.get(a.shape)
        if dis is None:
            dis = cache[a.shape] = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.preset])
            blank = np.zeros_like(a)
            dis.calc(blank, blank, None)
        return dis.calc(a, b, None)

    def record(self) -> dict[str, Any]:
        return {"name": self.name, "version": f"opencv-{cv2.__version__}", "params": {"preset": self.preset},
                "weights_sha256": None}


@register("farneback")
class FarnebackEstimator(_ThreadedCV):
    """OpenCV Farneback dense flow with the commonly used parameters."""

    name = "farneback"
    params = {"pyr_scale": 0.5, "levels": 3, "winsize": 15, "iterations": 3, "poly_n": 5,
              "poly_sigma": 1.2, "flags": 0}

    def __init__(self, threads: int | None = None, device: str | None = None) -> None:
        super().__init__(threads)

    def _pair(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return cv2.calcOpticalFlowFarneback(a, b, None, **self.params)

    def record(self) -> dict[str, Any]:
        return {"name": self.name, "version": f"opencv-{cv2.__version__}", "params": dict(self.params),
                "weights_sha256": None}
