"""Flow2Action trained on the plans it reads at run time: the tokenizer's reconstruction of each segment.

Trained on the store's flow, Flow2Action meets in closed loop a different input: flow decoded from
skill tokens, smoother and weaker than the estimate (the offline decomposition measures the gap). With
``inputs="recon"`` every training segment is passed through the tokenizer (encode, quantise, decode with
the segment's first frame) once, before training, and Flow2Action learns from those plans.

``inputs="policy"`` (the ablation) trains it on the plans decoded from the skill policy's greedy tokens.

Those plans take K x R x R x 2 float16 values per labeled step, K the plan steps Flow2Action reads
(``plan_steps``, else the horizon H: 8 KB with 8 steps at the tiny preset, 32 KB with all 32). Only those
K steps are decoded: the tokenizer's decoder is causal over its steps, so they equal the whole plan's first
K (``SkillTokenizer.decode``). When the
streaming loader's cache could not hold them all (a large labeled store), nothing is precomputed:
``ReconOnTheFly`` / ``PolicyPlansOnTheFly`` make each batch's plans as the batch is built (the prefetch
workers do it ahead of the step), the frames read through the loader's cache at the models' image sizes.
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
                         batch: int = 128, steps: int | None = None) -> np.ndarray:
    """(S,K,R,R,2) float16 reconstructions of the segments of ``flow`` (T',R,R,2 px at the tokenizer's
    resolution) starting at ``starts``; ``first_frames`` (S,h,w,3) are the frames where they start.
    K: their first ``steps`` steps (default all H; each segment is encoded whole either way)."""
    cfg = model.cfg
    images = resize_frames(first_frames, cfg.image_size)
    out = np.empty((len(starts), steps or cfg.horizon, cfg.resolution, cfg.resolution, 2), np.float16)
    for s in range(0, len(starts), batch):
        seg = np.stack([take_padded(flow, int(t), cfg.horizon)[0] for t in starts[s : s + batch]])
        out[s : s + batch] = reconstruct_batch(model, seg, images[s : s + batch], steps)
    return out


@torch.no_grad()
def reconstruct_batch(model, segments: np.ndarray, images: np.ndarray, steps: int | None = None) -> np.ndarray:
    """(B,H,R,R,2) px segments + (B,S,S,3) uint8 first frames at the tokenizer's image size -> (B,K,R,R,2)
    float16 reconstructions (encode, quantise, decode the first K = ``steps`` steps; default all H)."""
    cfg = model.cfg
    dev = next(model.parameters()).device
    x = torch.from_numpy(np.ascontiguousarray(segments.transpose(0, 1, 4, 2, 3))).float().to(dev) / cfg.flow_scale
    img = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float().to(dev)
    codes, _ = model.encode(x)
    recon = model.decode(codes, img, steps)
    return (recon * cfg.flow_scale).permute(0, 1, 3, 4, 2).cpu().numpy().astype(np.float16)


def plan_bytes(tokenizer_cfg: dict, samples: int, steps: int | None = None) -> int:
    """Bytes the precomputed plans of ``samples`` segments take (float16), ``steps`` steps each (default the
    tokenizer's horizon)."""
    return int(samples) * (steps or tokenizer_cfg["horizon"]) * tokenizer_cfg["resolution"] ** 2 * 2 * 2


class PlansOnTheFly:
    """Plans made per batch, for streamed data (``data.reader``) whose plans would not fit the cache.

    ``inputs`` reads what a batch's plans are made of (through the loader's cache, outside the lock: the
    prefetch threads read in parallel); ``make`` runs the models on them, one batch at a time."""

    def __init__(self, data: ActionData, episodes: list, steps: int | None = None) -> None:
        self.reader = data.reader
        self.ids = [ep.id for ep in episodes]
        self.steps = steps  # plan steps made (None: the tokenizer's horizon)
        self.lock = threading.Lock()  # one batch at a time through the model (prefetch threads and the step)

    def frame(self, data: ActionData, e: int, s: int, size: int) -> np.ndarray:
        """The frame where segment ``s`` of episode ``e`` starts, at ``size``."""
        return self.reader.frame(self.ids[e], int(data.starts[e][s, 0]), size)

    def plans(self, data: ActionData, rows: np.ndarray) -> np.ndarray:
        """(B,K,R,R,2) float32 plans (K = ``steps``) of the segments ``rows`` of ``data`` (float16 values, as
        precomputed)."""
        inputs = self.inputs(data, rows)
        with self.lock:
            return self.make(*inputs).astype(np.float16).astype(np.float32)

    def inputs(self, data: ActionData, rows: np.ndarray) -> tuple:
        raise NotImplementedError

    def make(self, *inputs) -> np.ndarray:
        raise NotImplementedError


class ReconOnTheFly(PlansOnTheFly):
    """The tokenizer's reconstruction of each segment (``inputs: recon``)."""

    def __init__(self, model, data: ActionData, episodes: list, steps: int | None = None) -> None:
        super().__init__(data, episodes, steps)
        self.model = model

    def inputs(self, data: ActionData, rows: np.ndarray) -> tuple:
        cfg = self.model.cfg
        segments = [take_padded(data.flows[e], int(s), cfg.horizon)[0] for e, s in data.samples[rows]]
        firsts = [self.frame(data, e, s, cfg.image_size) for e, s in data.samples[rows]]
        return np.stack(segments), np.stack(firsts)

    def make(self, segments: np.ndarray, firsts: np.ndarray) -> np.ndarray:
        return reconstruct_batch(self.model, segments, firsts, self.steps)


class PolicyPlansOnTheFly(PlansOnTheFly):
    """The plan decoded from the skill policy's tokens at each segment's first frame (``inputs: policy``)."""

    def __init__(self, tokenizer_model, policy_model, data: ActionData, episodes: list,
                 decoding: str = "greedy", steps: int | None = None) -> None:
        super().__init__(data, episodes, steps)
        self.tokenizer, self.policy, self.decoding = tokenizer_model, policy_model, decoding
        self.tasks = [ep.task or ep.language for ep in episodes]

    def inputs(self, data: ActionData, rows: np.ndarray) -> tuple:
        sizes = self.policy.cfg.image_size, self.tokenizer.cfg.image_size
        seen = np.stack([self.frame(data, e, s, sizes[0]) for e, s in data.samples[rows]])
        firsts = seen if sizes[1] == sizes[0] else np.stack([self.frame(data, e, s, sizes[1])
                                                             for e, s in data.samples[rows]])
        return seen, firsts, [self.tasks[e] for e, _ in data.samples[rows]]

    def make(self, seen: np.ndarray, firsts: np.ndarray, tasks: list[str]) -> np.ndarray:
        return policy_plan_batch(self.tokenizer, self.policy, seen, firsts, tasks, self.decoding, self.steps)


def attach_recon_on_the_fly(tokenizer: Path, data: ActionData, episodes: list, device: str = "cpu",
                            steps: int | None = None) -> None:
    """Set ``data.planner``: ``f2a_batch`` then reconstructs each batch's segments (nothing precomputed),
    their first ``steps`` steps (default all)."""
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    data.planner = ReconOnTheFly(model, data, episodes, steps)


def attach_reconstructions(tokenizer: Path, data: ActionData, episodes: list, device: str = "cpu",
                           steps: int | None = None) -> None:
    """Fill ``data.plans``: per episode (``episodes`` in ``data``'s order), the reconstruction of the segment
    at every flow step (its first ``steps`` steps, default all), conditioned on the stored frame (as the closed
    loop conditions on the camera frame)."""
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    plans = []
    for ep, flow, index in zip(episodes, data.flows, data.starts):
        plans.append(reconstruct_segments(model, flow, ep.frames()[index[:, 0]], np.arange(len(flow)), steps=steps))
    data.plans = plans


@torch.no_grad()
def policy_plan_batch(tokenizer_model, policy_model, seen: np.ndarray, first_frames: np.ndarray, tasks: list[str],
                      decoding: str = "greedy", steps: int | None = None) -> np.ndarray:
    """(B,K,R,R,2) float32 plans the closed loop feeds Flow2Action: the policy's tokens for the frames it sees
    (``seen``, (B,s,s,3) at its image size) and ``tasks``, decoded with the first frames (B,h,w,3); K: the
    plan's first ``steps`` steps (default all H)."""
    from sofdata.skills.tokenize import decode_plan

    dev = next(policy_model.parameters()).device
    images = resize_frames(seen, policy_model.cfg.image_size).transpose(0, 3, 1, 2)
    img = torch.from_numpy(np.ascontiguousarray(images)).float().to(dev)
    ctx = policy_model.context(img, policy_model.task.index(list(tasks)).to(dev))
    codes = policy_model.plan_codes(ctx, decoding)
    return decode_plan(tokenizer_model, codes.cpu().numpy(), first_frames, dev, steps=steps)


def policy_segments(tokenizer_model, policy_model, first_frames: np.ndarray, task: str,
                    decoding: str = "greedy", batch: int = 128, steps: int | None = None) -> np.ndarray:
    """(S,K,R,R,2) float16 plans decoded from the skill policy's tokens for ``first_frames`` (S,h,w,3): exactly
    what the closed loop feeds Flow2Action (frame -> policy tokens -> tokenizer decoder); K: their first
    ``steps`` steps (default all H)."""
    cfg = tokenizer_model.cfg
    out = np.empty((len(first_frames), steps or cfg.horizon, cfg.resolution, cfg.resolution, 2), np.float16)
    for s in range(0, len(first_frames), batch):
        frames = first_frames[s : s + batch]
        out[s : s + batch] = policy_plan_batch(tokenizer_model, policy_model, frames, frames, [task] * len(frames),
                                               decoding, steps)
    return out


def attach_policy_plans(tokenizer: Path, policy_run: Path, data: ActionData, episodes: list,
                        device: str = "cpu", per_batch: bool = False, steps: int | None = None,
                        decoding: str = "greedy") -> None:
    """Fill ``data.plans`` with the plans the skill policy proposes (its tokens by ``decoding``, decoded: their
    first ``steps`` steps, default all) at every flow step, or with ``per_batch`` set ``data.planner`` to make
    them per batch instead (nothing precomputed)."""
    from sofdata.policy.train import load_policy
    from sofdata.skills.train import load_tokenizer

    model, _ = load_tokenizer(tokenizer, device)
    policy, _ = load_policy(policy_run, device)
    if per_batch:
        data.planner = PolicyPlansOnTheFly(model, policy, data, episodes, decoding=decoding, steps=steps)
        return
    data.plans = [policy_segments(model, policy, ep.frames()[index[:, 0]], ep.task or ep.language,
                                  decoding=decoding, steps=steps)
                  for ep, index in zip(episodes, data.starts)]
