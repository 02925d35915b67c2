"""NeuFlow v2 as a sofdata estimator (``load_estimator("neuflow", weights=PATH)``)."""

from __future__ import annotations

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
    """NeuFlow v2 on CPU or CUDA; ``precision`` fp32 | fp16 | bf16 (autocast on CUDA)."""

    name = "neuflow"
    default_batch = 8

    def __init__(
        self, weights: str | Path | None = None, device: str = "auto",
        precision: Literal["fp32", "fp16", "bf16"] = "fp32", channels_last: bool = False,
        iters_s16: int = 1, iters_s8: int = 8, threads: int | None = None,
    ) -> None:
        if precision not in ("fp32", "fp16", "bf16"):
            raise ConfigError(f"precision {precision!r}: expected fp32, fp16 or bf16")
        self.weights = Path(weights).expanduser() if weights else default_weights_path()
        self.device = resolve_device(device)
        self.precision = precision
        self.channels_last = channels_last
        self.iters = (iters_s16, iters_s8)
        self.model = load_model(self.weights).to(self.device)
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.weights_sha256 = sha256_file(self.weights)

    def probe_batch(self, height: int, width: int, limit: int = 128, headroom: float = 0.8) -> int:
        """Largest batch (powers of two up to ``limit``) whose forward fits in GPU memory, times ``headroom``.

        On the CPU there is nothing to probe: the default batch is returned.
        """
        if self.device.type != "cuda":
            return self.default_batch
        frames = np.zeros((1, height, width, 3), np.uint8)
        best, batch = 1, 1
        while batch <= limit:
            try:
                self(np.repeat(frames, batch, 0), np.repeat(frames, batch, 0))
                best = batch
                batch *= 2
            except torch.cuda.OutOfMemoryError:
                break
            finally:
                torch.cuda.empty_cache()
        return max(1, int(best * headroom)) if best < limit else best

    def record(self) -> dict[str, Any]:
        return {
            "name": self.name, "version": "neuflow_v2-sofdata-1",
            "params": {"weights": self.weights.name, "iters_s16": self.iters[0], "iters_s8": self.iters[1],
                       "precision": self.precision},
            "weights_sha256": self.weights_sha256,
        }

    def _tensor(self, frames: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device, non_blocking=True)
        x = x.permute(0, 3, 1, 2).float()
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    @torch.inference_mode()
    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        check_pair(frames_a, frames_b)
        h, w = frames_a.shape[1:3]
        a, pad = pad_to_multiple(self._tensor(frames_a))
        b, _ = pad_to_multiple(self._tensor(frames_b))
        dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(self.precision)
        enabled = dtype is not None and (self.device.type == "cuda" or self.precision == "bf16")
        with torch.autocast(self.device.type, dtype=dtype or torch.float32, enabled=enabled):
            flow = self.model(a, b, *self.iters).float()
        left, _, top, _ = pad
        flow = flow[:, :, top : top + h, left : left + w]
        return flow.permute(0, 2, 3, 1).cpu().numpy()
