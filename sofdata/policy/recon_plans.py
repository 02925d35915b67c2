"""Flow2Action trained on the plans it reads at run time: the tokenizer's reconstruction of each segment.

Trained on the store's flow, Flow2Action meets in closed loop a different input: flow decoded from
skill tokens, smoother and weaker than the estimate (the offline decomposition measures the gap). With
``inputs="recon"`` every training segment is passed through the tokenizer (encode, quantise, decode with
the segment's first frame) once, before training, and Flow2Action learns from those plans.

Those plans take H x R x R x 2 float16 values per labeled step (32 KB at the tiny preset). When the
streaming loader's cache could not hold them all (a large labeled store), nothing is precomputed:
``ReconOnTheFly`` reconstructs each batch's segments as the batch is built (the prefetch workers do it
ahead of the step), the first frames read through the loader's cache at the tokenizer's image size.
The plans are the same function of the same segments, computed in batches of another composition
(float rounding differs in the last bits).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from sofdata.store.frames import resize_frames, take_padded

if TYPE_CHECKING:
    from sofdata.policy.train import ActionData


@torch.no_grad()
def reconstruct_segments(model, flow: np.ndarray, first_frames: np.ndarray, starts: np.ndarray,
                         batch: int = 128) -> np.ndarray:
    """(S,H,R,R,2) float16 reconstructions of the segments of ``flow`` (T',R,R,2 px at the tokenizer's
    resolution) starting at ``starts``; ``first_frames`` (S,h,w,3) are the frames where they start."""
    cfg = model.cfg
    images = resize_frames(first_frames, cfg.image_size)
    out = np.empty((len(starts), cfg.horizon, cfg.resolution, cfg.resolution, 2), np.float16)
    for s in range(0, len(starts), batch):
        seg = np.stack([take_padded(flow, int(t), cfg.horizon)[0] for t in starts[s : s + batch]])
        out[s : s + batch] = reconstruct_batch(model, seg, images[s : s + batch])
    return out


@torch.no_grad()
def reconstruct_batch(model, segments: np.ndarray, images: np.ndarray) -> np.ndarray:
    """(B,H,R,R,2) px segments + (B,S,S,3) uint8 first frames at the tokenizer's image size -> (B,H,R,R,2)
    float16 reconstructions (encode, quantise, decode)."""
    cfg = model.cfg
    dev = next(model.parameters()).device
    x = torch.from_numpy(np.ascontiguousarray(segments.transpose(0, 1, 4, 2, 3))).float().to(dev) / cfg.flow_scale
    img = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float().to(dev)
    recon, _ = model(x, img)
    return (recon * cfg.flow_scale).permute(0, 1, 3, 4, 2).cpu().numpy().astype(np.float16)


def plan_bytes(tokenizer_cfg: dict, samples: int) -> int:
    """Bytes the precomputed reconstructions of ``samples`` segments take (float16)."""
    return int(samples) * tokenizer_cfg["horizon"] * tokenizer_cfg["resolution"] ** 2 * 2 * 2


class ReconOnTheFly:
    """Reconstructions made per batch, for streamed data (``data.reader``) whose plans would not fit the cache."""

    def __init__(self, model, data: ActionData, episodes: list) -> None:
        self.model, self.reader = model, data.reader
        self.ids = [ep.id for ep in episodes]
        self.lock = threading.Lock()  # one batch at a time through the model (prefetch threads and the step)

    def plans(self, data: ActionData, rows: np.ndarray) -> np.ndarray:
        """(B,H,R,R,2) float32 plans of the segments ``rows`` of ``data``."""
        cfg = self.model.cfg
        segments, firsts = [], []
        for e, s in data.samples[rows]:
            segments.append(take_padded(data.flows[e], int(s), cfg.horizon)[0])
            firsts.append(self.reader.frame(self.ids[e], int(data.starts[e][s, 0]), cfg.image_size))
        with self.lock:
            return reconstruct_batch(self.model, np.stack(segments), np.stack(firsts)).astype(np.float32)


def attach_recon_on_the_fly(tokenizer: Path, data: ActionData, episodes: list, device: str = "cpu") -> None:
    """Set ``data.recon``: ``f2a_batch`` then reconstructs each batch's segments (nothing precomputed)."""
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    data.recon = ReconOnTheFly(model, data, episodes)


def attach_reconstructions(tokenizer: Path, data: ActionData, episodes: list, device: str = "cpu") -> None:
    """Fill ``data.plans``: per episode (``episodes`` in ``data``'s order), the reconstruction of the segment
    at every flow step, conditioned on the stored frame (as the closed loop conditions on the camera frame)."""
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    plans = []
    for ep, flow, index in zip(episodes, data.flows, data.starts):
        plans.append(reconstruct_segments(model, flow, ep.frames()[index[:, 0]], np.arange(len(flow))))
    data.plans = plans


@torch.no_grad()
def policy_segments(tokenizer_model, policy_model, first_frames: np.ndarray, task: str,
                    decoding: str = "greedy", batch: int = 128) -> np.ndarray:
    """(S,H,R,R,2) float16 plans decoded from the skill policy's tokens for ``first_frames`` (S,h,w,3): exactly
    what the closed loop feeds Flow2Action (frame -> policy tokens -> tokenizer decoder)."""
    from sofdata.skills.tokenize import decode_plan

    dev = next(policy_model.parameters()).device
    cfg = tokenizer_model.cfg
    out = np.empty((len(first_frames), cfg.horizon, cfg.resolution, cfg.resolution, 2), np.float16)
    images = resize_frames(first_frames, policy_model.cfg.image_size).transpose(0, 3, 1, 2)
    for s in range(0, len(first_frames), batch):
        img = torch.from_numpy(np.ascontiguousarray(images[s : s + batch])).float().to(dev)
        tid = policy_model.task.index([task] * len(img)).to(dev)
        tokens = policy_model.generate(img, tid, mode=decoding)
        out[s : s + batch] = decode_plan(tokenizer_model, tokens.cpu().numpy(), first_frames[s : s + batch], dev)
    return out


def attach_policy_plans(tokenizer: Path, policy_run: Path, data: ActionData, episodes: list,
                        device: str = "cpu") -> None:
    """Fill ``data.plans`` with the plans the skill policy proposes (greedy tokens, decoded) at every flow step."""
    from sofdata.policy.train import load_policy
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    policy, _ = load_policy(policy_run, device)
    data.plans = [policy_segments(model, policy, ep.frames()[index[:, 0]], ep.task or ep.language)
                  for ep, index in zip(episodes, data.starts)]
