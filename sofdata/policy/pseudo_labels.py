"""Actions for the action-free videos, from an inverse-dynamics model, so Flow2Action learns from them too.

SOF's skill policy learns from every video; Flow2Action, which turns its plans into actions, learns from the
few action-labeled episodes alone (10 per task in the paper). With ``pseudo_label`` set, a labeler is trained
first: a Flow2Action on the store's own flow of the labeled training episodes (the true motion that follows a
frame, which pins its actions down far better than a plan does: on MetaWorld MT9-cpu its validation MSE is
0.020 against 0.043 for the policy-plan Flow2Action). It then labels every unlabeled episode with flow, each
step's action the mean of the labeler's predictions that cover it (a start t predicts the actions of frames
t .. t+K-1), and Flow2Action trains on the labeled and the pseudo-labeled episodes together. Validation stays on
the held-out labeled episodes and their true actions. This is the inverse-dynamics labeling of VPT (Baker et
al., 2022), applied to Flow2Action's training set; the skill policy is unchanged. ``train_bc(pseudo_labeler=...)``
applies the same labels to BC (VPT's recipe proper), to measure SOF against.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from sofdata.skills.segments import resize_flow
from sofdata.store.frames import take_padded

if TYPE_CHECKING:
    from sofdata.policy.flow2action import Flow2Action
    from sofdata.policy.train import ActionData
    from sofdata.store import Episode


@torch.no_grad()
def label_episode(labeler: Flow2Action, flow: np.ndarray, index: np.ndarray, frames: np.ndarray,
                  num_frames: int, batch: int = 256, task: str | None = None) -> np.ndarray:
    """(num_frames - 1, A) actions for one episode from its flow (T',R,R,2 px at the labeler's resolution, the
    field starting at frame ``index[t, 0]``) and its frames (T,s,s,3 at the labeler's image size): each frame's
    action is the mean of the predictions that cover it. Frames no prediction covers copy the nearest one
    before them. ``task``: the episode's, for a labeler that reads the task."""
    cfg = labeler.cfg
    k = labeler.steps
    dev = next(labeler.parameters()).device
    sums = np.zeros((num_frames - 1, cfg.action_dim), np.float64)
    counts = np.zeros(num_frames - 1, np.int64)
    for s in range(0, len(index), batch):
        starts = np.arange(s, min(s + batch, len(index)))
        padded = [take_padded(flow, int(t), k) for t in starts]
        plans, valid = np.stack([p for p, _ in padded]), np.stack([v for _, v in padded])
        first = index[starts, 0]
        pred = labeler(torch.from_numpy(plans).float().to(dev),
                       torch.from_numpy(np.ascontiguousarray(frames[first].transpose(0, 3, 1, 2))).to(dev),
                       labeler.task_ids([task] * len(starts), dev))
        pred = pred.cpu().numpy()
        for j, f0 in enumerate(first):
            frames_j = f0 + np.arange(k)
            keep = valid[j] & (frames_j < num_frames - 1)
            np.add.at(sums, frames_j[keep], pred[j][keep])
            np.add.at(counts, frames_j[keep], 1)
    if not counts.any():
        return sums.astype(np.float32)
    covered = np.nonzero(counts)[0]
    out = sums[covered] / counts[covered, None]
    # nearest covered frame at or before each frame (after the last one: the last)
    pos = np.clip(np.searchsorted(covered, np.arange(num_frames - 1), side="right") - 1, 0, None)
    return out[pos].astype(np.float32)


def label_episodes(labeler: Flow2Action, episodes: list[Episode], flow: str) -> dict[str, np.ndarray]:
    """Episode id -> (T-1, A) pseudo-actions, from the store's ``flow`` version, one episode in memory at a time."""
    out = {}
    for ep in episodes:
        f = resize_flow(ep.flow(flow), labeler.cfg.resolution)
        out[ep.id] = label_episode(labeler, f, ep.flow_index(flow), ep.frames(size=labeler.image_size),
                                   ep.num_frames, task=ep.task or ep.language)
    return out


def join(a: ActionData, b: ActionData) -> ActionData:
    """One training set of two, before any plans are attached: ``b``'s episodes after ``a``'s (streamed sets
    share the store reader)."""
    from sofdata.policy.train import ActionData

    if a.plans is not None or b.plans is not None or a.planner is not None or b.planner is not None:
        raise ValueError("join the sets before attaching plans")
    shifted = b.samples.copy()
    shifted[:, 0] += len(a.actions)  # one per episode (flows are empty without flow)
    out = ActionData(a.flows + b.flows, a.frames + b.frames, a.actions + b.actions, a.starts + b.starts,
                     a.task_ids + b.task_ids, np.concatenate([a.samples, shifted]))
    reader = getattr(a, "reader", None)
    if reader is not None:
        reader._episodes.update(b.reader._episodes)
        out.reader = reader  # type: ignore[attr-defined]
    return out
