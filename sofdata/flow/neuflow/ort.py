"""NeuFlow v2 on the CPU through ONNX Runtime: the same weights, exported once per padded frame size.

``torch.onnx.export`` (TorchScript tracing) turns the eager model into a static graph for one input
shape (batch, H, W); ONNX Runtime's CPU provider then fuses and schedules it. Batches smaller than the
session's (an episode's last) are padded with copies of their last pair and cropped back, so one
session serves a frame size (NeuFlow's pairs are independent of each other in a batch). Measured against
the eager model on ``shared/reference/neuflow``: see the bench and tests; differences are ~1e-4 px.
"""

from __future__ import annotations

import io
import logging
import warnings
from typing import Any

import numpy as np
import torch

from sofdata.errors import ConfigError

log = logging.getLogger(__name__)


class _Step(torch.nn.Module):
    def __init__(self, model: torch.nn.Module, iters: tuple[int, int]) -> None:
        super().__init__()
        self.model, self.iters = model, iters

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return self.model(a, b, *self.iters)


class OrtRunner:
    """Callable like the estimator: (B,H,W,3) uint8 pairs -> (B,H,W,2) float32 flow."""

    def __init__(self, model: torch.nn.Module, iters: tuple[int, int], threads: int | None = None) -> None:
        try:
            import onnxruntime  # noqa: F401
        except ImportError as err:
            raise ConfigError("neuflow backend onnxruntime needs the onnxruntime and onnx packages: "
                              "pip install 'sofdata[onnx]'") from err
        self.step = _Step(model.float().cpu().eval(), iters)
        self.threads = threads
        self.sessions: dict[tuple[int, int], tuple[int, Any]] = {}  # padded (H, W) -> (batch, session)

    def _session(self, n: int, a: torch.Tensor, b: torch.Tensor) -> tuple[int, Any]:
        key = tuple(a.shape[-2:])
        have = self.sessions.get(key)
        if have is not None and have[0] >= n:
            return have
        import onnxruntime as ort

        buf = io.BytesIO()
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(self.step, (a, b), buf, input_names=["a", "b"], output_names=["flow"],
                              opset_version=18, dynamo=False)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads or 0
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        session = ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])
        log.info("neuflow: ONNX Runtime session for batch %d at %dx%d", n, *key)
        self.sessions[key] = (n, session)
        return self.sessions[key]

    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        from sofdata.flow.neuflow import pad_to_multiple

        n, h, w = frames_a.shape[:3]

        def tensor(frames: np.ndarray) -> tuple[torch.Tensor, tuple[int, int, int, int]]:
            x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
            return pad_to_multiple(x)

        (a, pad), (b, _) = tensor(frames_a), tensor(frames_b)
        size = self.sessions.get(tuple(a.shape[-2:]), (n, None))[0]
        if n < size:  # an episode's last, short batch: pad with its last pair, crop after
            a = torch.cat([a, a[-1:].expand(size - n, -1, -1, -1)])
            b = torch.cat([b, b[-1:].expand(size - n, -1, -1, -1)])
        _, session = self._session(len(a), a.contiguous(), b.contiguous())
        flow = session.run(None, {"a": a.contiguous().numpy(), "b": b.contiguous().numpy()})[0][:n]
        left, _, top, _ = pad
        return np.ascontiguousarray(flow[:, :, top : top + h, left : left + w].transpose(0, 2, 3, 1))
