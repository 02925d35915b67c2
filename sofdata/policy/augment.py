"""Random-shift augmentation of training images (Kostrikov et al., 2020, DrQ; Diffusion Policy's random crop).

Each image of a batch is padded by ``pad`` pixels on every side (edge pixels repeated) and cropped back to its
size at a random offset, so the model sees the scene moved by up to ``pad`` pixels. Tensors passed together
(a frame and the flow plan drawn on it) move by the same offset. Flow vectors are not changed by a translation.

The offsets are drawn from the batch's sample rows and the seed, not from a running generator: a resumed run
draws the same offsets as an uninterrupted one, and evaluation never augments.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def shift_offsets(rows: np.ndarray, pad: int, seed: int) -> np.ndarray:
    """(B,2) integer (dy, dx) crop offsets in [0, 2*pad], a function of the batch's rows and the seed."""
    rng = np.random.default_rng([seed, 0x5EED, *np.asarray(rows, dtype=np.int64).ravel().tolist()])
    return rng.integers(0, 2 * pad + 1, size=(len(rows), 2))


def random_shift(tensors: tuple[torch.Tensor, ...], rows: np.ndarray, pad: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Shift every (B,C,H,W) tensor of ``tensors`` (same B, H, W) by the same per-sample offsets; ``pad`` 0: as is."""
    if pad <= 0:
        return tensors
    shape = tensors[0].shape
    if any(t.shape[0] != shape[0] or t.shape[2:] != shape[2:] for t in tensors):
        raise ValueError(f"random_shift: tensors of different batch or spatial sizes {[tuple(t.shape) for t in tensors]}")
    h, w = shape[2], shape[3]
    offsets = shift_offsets(rows, pad, seed)
    out = []
    for t in tensors:
        dtype = t.dtype
        padded = F.pad(t.float(), (pad, pad, pad, pad), mode="replicate")
        crops = [padded[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(offsets)]
        out.append(torch.stack(crops).to(dtype))
    return tuple(out)
