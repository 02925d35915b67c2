"""NeuFlow v2 as a sofdata estimator (``load_estimator("neuflow", weights=PATH)``).

The eager torch model is the reference. On CUDA the stage uses ``submit``: decoded frames are copied into
pinned host memory (uint8, a quarter of the float bytes), moved to the GPU on a side stream without
blocking, run under fp16/bf16 autocast (optionally channels-last), and the flow is copied back into
pinned memory asynchronously, so the CPU prepares the next batch and writes the previous one while the
GPU works. ``probe_batch`` sizes the batch from the measured memory per pair and the free memory.
On the CPU, ``backend="onnxruntime"`` runs the same weights exported to ONNX (``sofdata.flow.neuflow.ort``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from sofdata.errors import ConfigError
from sofdata.flow.base import check_pair, register
from sofdata.flow.neuflow.checkpoint import default_weights_path, load_model
from sofdata.store.lineage import sha256_file
from sofdata.train.runs import resolve_device

log = logging.getLogger(__name__)
BACKENDS = ("torch", "onnxruntime")


def pad_to_multiple(x: torch.Tensor, multiple: int = 16, minimum: int = 32) -> tuple[torch.Tensor, tuple[int, int, int, int]]:
    """Replicate-pad (B,C,H,W) to multiples of 16 (at least 32), split as the official 'sintel' mode."""
    h, w = x.shape[-2:]
    ph = max(-h % multiple, minimum - h)
    pw = max(-w % multiple, minimum - w)
    pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)  # left, right, top, bottom
    if any(pad):
        x = F.pad(x, pad, mode="replicate")
    return x, pad


@register("neuflow")
class NeuFlowEstimator:
    """NeuFlow v2 on CPU or CUDA; ``precision`` fp32 | fp16 | bf16 (autocast on CUDA);
    ``backend`` torch (eager, the reference) | onnxruntime (CPU only)."""

    name = "neuflow"
    default_batch = 8

    def __init__(
        self, weights: str | Path | None = None, device: str = "auto",
        precision: Literal["fp32", "fp16", "bf16"] = "fp32", channels_last: bool = False,
        iters_s16: int = 1, iters_s8: int = 8, threads: int | None = None,
        backend: Literal["torch", "onnxruntime"] = "torch",
    ) -> None:
        if precision not in ("fp32", "fp16", "bf16"):
            raise ConfigError(f"precision {precision!r}: expected fp32, fp16 or bf16")
        if backend not in BACKENDS:
            raise ConfigError(f"neuflow backend {backend!r}: expected one of {', '.join(BACKENDS)}")
        self.weights = Path(weights).expanduser() if weights else default_weights_path()
        self.device = resolve_device(device)
        self.precision = precision
        self.channels_last = channels_last
        self.iters = (iters_s16, iters_s8)
        self.threads = threads
        self.backend = backend
        self.model = load_model(self.weights).to(self.device)
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.weights_sha256 = sha256_file(self.weights)
        self._ort = None
        if backend == "onnxruntime":
            if self.device.type != "cpu" or precision != "fp32":
                raise ConfigError("neuflow backend onnxruntime runs on the CPU in fp32 (use torch on a GPU)")
            from sofdata.flow.neuflow.ort import OrtRunner

            self._ort = OrtRunner(self.model, self.iters, threads)
        self._stream = torch.cuda.Stream(self.device) if self.device.type == "cuda" else None
        self._slots: dict[tuple, list[tuple[torch.Tensor, torch.Tensor]]] = {}
        self._turn = 0

    # -- batch size ---------------------------------------------------------------------------------
    def probe_batch(self, height: int, width: int, limit: int = 128, headroom: float = 0.8) -> int:
        """The batch for (height, width) on this GPU: the peak memory of batches of 1 and 2 gives the memory
        per pair and the fixed part; ``headroom`` of the free memory is shared out, capped at ``limit``,
        and confirmed by one run (halved on an out-of-memory error). On the CPU: the default batch."""
        if self.device.type != "cuda":
            return self.default_batch
        dev = self.device
        frames = np.zeros((2, height, width, 3), np.uint8)
        torch.cuda.synchronize(dev)
        torch.cuda.empty_cache()
        free, _ = torch.cuda.mem_get_info(dev)
        peaks = []
        for n in (1, 2):
            base = torch.cuda.memory_allocated(dev)
            torch.cuda.reset_peak_memory_stats(dev)
            self(frames[:n], frames[:n])
            torch.cuda.synchronize(dev)
            peaks.append(torch.cuda.max_memory_allocated(dev) - base)
        per_pair = max(peaks[1] - peaks[0], 1)
        fixed = max(peaks[0] - per_pair, 0)
        batch = int(max(1, min(limit, (free * headroom - fixed) // per_pair)))
        while batch > 1:
            try:
                big = np.zeros((batch, height, width, 3), np.uint8)
                self(big, big)
                torch.cuda.synchronize(dev)
                break
            except torch.cuda.OutOfMemoryError:
                batch //= 2
            finally:
                torch.cuda.empty_cache()
        log.info("neuflow batch %d at %dx%d (%.1f MB per pair, %.0f MB free)", batch, height, width,
                 per_pair / 2**20, free / 2**20)
        return batch

    def record(self) -> dict[str, Any]:
        params = {"weights": self.weights.name, "iters_s16": self.iters[0], "iters_s8": self.iters[1],
                  "precision": self.precision}
        if self.backend != "torch":
            params["backend"] = self.backend
        return {"name": self.name, "version": "neuflow_v2-sofdata-1", "params": params,
                "weights_sha256": self.weights_sha256}

    # -- the eager reference ------------------------------------------------------------------------
    def _tensor(self, frames: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device, non_blocking=True)
        x = x.permute(0, 3, 1, 2).float()
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def _autocast(self):
        dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(self.precision)
        enabled = dtype is not None and (self.device.type == "cuda" or self.precision == "bf16")
        return torch.autocast(self.device.type, dtype=dtype or torch.float32, enabled=enabled)

    def _forward(self, a: torch.Tensor, b: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """(B,3,H,W) float 0..255 -> (B,h,w,2) float32 flow, cropped back to the frame size."""
        a, pad = pad_to_multiple(a)
        b, _ = pad_to_multiple(b)
        with self._autocast():
            flow = self.model(a, b, *self.iters).float()
        left, _, top, _ = pad
        return flow[:, :, top : top + h, left : left + w].permute(0, 2, 3, 1)

    @torch.inference_mode()
    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        check_pair(frames_a, frames_b)
        if self._ort is not None:
            return self._ort(frames_a, frames_b)
        h, w = frames_a.shape[1:3]
        return self._forward(self._tensor(frames_a), self._tensor(frames_b), h, w).cpu().numpy()

    # -- the asynchronous GPU path ------------------------------------------------------------------
    def _pinned(self, n: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Two alternating pairs of pinned host buffers (frames in, flow out) per batch shape: the one
        being filled is never the one the GPU is still copying from or into."""
        key = (n, h, w)
        if key not in self._slots:
            self._slots[key] = [(torch.empty((2, n, h, w, 3), dtype=torch.uint8, pin_memory=True),
                                 torch.empty((n, h, w, 2), dtype=torch.float32, pin_memory=True)) for _ in range(2)]
        self._turn ^= 1
        return self._slots[key][self._turn]

    @torch.inference_mode()
    def submit(self, frames_a: np.ndarray, frames_b: np.ndarray) -> Callable[[], np.ndarray]:
        """Start a batch; the returned function waits for it and gives its flow. Call it before the
        submit after next (two batches in flight at most). On the CPU this computes at once."""
        if self._stream is None:
            flow = self(frames_a, frames_b)
            return lambda: flow
        check_pair(frames_a, frames_b)
        n, h, w = frames_a.shape[:3]
        host_in, host_out = self._pinned(n, h, w)
        staged = host_in.numpy()
        staged[0], staged[1] = frames_a, frames_b  # the only host copy: decoded frames -> pinned memory
        stream = self._stream
        stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(stream):
            x = host_in.to(self.device, non_blocking=True).permute(0, 1, 4, 2, 3).float()  # (2,n,3,h,w)
            a, b = x[0], x[1]
            if self.channels_last:
                a, b = a.contiguous(memory_format=torch.channels_last), b.contiguous(memory_format=torch.channels_last)
            flow = self._forward(a, b, h, w)
            host_out.copy_(flow, non_blocking=True)
            done = torch.cuda.Event()
            done.record(stream)

        def result() -> np.ndarray:
            done.synchronize()
            return host_out.numpy().copy()  # the pinned buffer is reused two batches later

        return result

    def __getstate__(self) -> dict[str, Any]:  # picklable for Dask workers (rebuilt there)
        state = dict(self.__dict__)
        state["_stream"], state["_slots"], state["_ort"] = None, {}, None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.backend == "onnxruntime":
            from sofdata.flow.neuflow.ort import OrtRunner

            self._ort = OrtRunner(self.model, self.iters, self.threads)
        if self.device.type == "cuda":
            self._stream = torch.cuda.Stream(self.device)
