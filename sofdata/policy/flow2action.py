"""Stage 3 of SOF: Flow2Action, a ResNet-18-style regressor from a flow plan to an action chunk.

Input: the plan (H flow fields at the tokenizer's working resolution,
normalised by its flow scale) stacked as 2H channels, plus the current frame
(3 channels, same size), and with ``task_embedding`` the task (as BC and the skill policy see it). Output: H
actions (or the first ``plan_steps`` of the plan in, as many actions out). Trained on ground-truth flow of the
action-labeled episodes; at run time it reads flow decoded from predicted tokens.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sofdata.errors import ConfigError
from sofdata.policy.text import TaskEmbedding
from sofdata.policy.vision import ResNet
from sofdata.train.presets import from_preset


@dataclass(frozen=True)
class Flow2ActionConfig:
    horizon: int = 32  # flow steps in, actions out
    resolution: int = 16
    action_dim: int = 4
    flow_scale: float = 1.0
    width: int = 64  # ResNet-18 stage widths width, 2w, 4w, 8w
    stages: int = 4
    use_frame: bool = True
    # What the plans it is trained on are: "flow" (the store's flow) or "recon" (that flow passed through
    # the tokenizer, encode + decode: the kind of plan it reads in closed loop) or "policy" (the plan decoded
    # from the skill policy's greedy tokens for the segment's first frame: exactly what closed loop reads).
    inputs: str = "flow"
    # Side of the frame it sees (0: the flow resolution). Larger: the plan is upsampled (bilinear) to it and
    # fused with the sharper frame, as BC sees its image at its own size.
    frame_size: int = 0
    # Random-shift augmentation in training: the frame and the plan move together by up to this many pixels
    # of the flow resolution (0: none).
    shift: int = 0
    # Plan steps it reads and actions it predicts (0: the whole horizon). The closed loop executes the first
    # actions of each plan and replans; reading only the plan's first steps keeps those actions from depending
    # on the far end of the plan, which the skill policy predicts worst.
    plan_steps: int = 0
    # How the backbone's feature map becomes a vector: "avg" (global average) or "spatial_softmax" (each
    # channel's expected x, y: where things are, as BC's encoder reads its image; Levine et al., 2016).
    pool: str = "avg"
    # Train on the action-free episodes too, their actions inferred by a labeler: a Flow2Action trained first on
    # the store's flow of the labeled training episodes (policy/pseudo_labels.py).
    pseudo_label: bool = False
    # The task beside the plan: "none" (the paper's Flow2Action: flow and frame only), "learned" (a per-task
    # embedding, as BC's) or "text" (the instruction's sentence embedding). Not the paper's; the pseudo-labeler
    # never sees it (it labels from the flow an episode shows).
    task_embedding: str = "none"
    # ``inputs: policy``: how the policy's tokens become the plan, as the closed loop's ``decoding`` does:
    # "greedy" (the arg-max code of each token) or "expected" (each token's probability-weighted code).
    decoding: str = "greedy"
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 128

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


POOLS = ("avg", "spatial_softmax")
TASK_EMBEDDINGS = ("none", "learned", "text")
PLAN_DECODINGS = ("greedy", "expected")
TASK_DIM = 64  # width of the task vector joined to the backbone's features


def check_pool(pool: str) -> None:
    if pool not in POOLS:
        raise ConfigError(f"Flow2Action pool {pool!r}: allowed: {', '.join(POOLS)}")


def check_config(cfg: Flow2ActionConfig) -> None:
    """The choices ``Flow2Action`` checks, before any data is read."""
    check_pool(cfg.pool)
    if cfg.task_embedding not in TASK_EMBEDDINGS:
        raise ConfigError(f"Flow2Action task_embedding {cfg.task_embedding!r}: allowed: {', '.join(TASK_EMBEDDINGS)}")
    if cfg.decoding not in PLAN_DECODINGS:
        raise ConfigError(f"Flow2Action decoding {cfg.decoding!r}: allowed: {', '.join(PLAN_DECODINGS)}")


F2A_PRESETS = {"paper": {}, "tiny": {"width": 16, "stages": 3, "batch": 64, "lr": 1e-3}}


def f2a_preset(name: str, **overrides: Any) -> Flow2ActionConfig:
    return from_preset(Flow2ActionConfig, F2A_PRESETS, name, **overrides)


class Flow2Action(nn.Module):
    """flow (B,H,R,R,2) in pixels + frame (B,3,R,R) uint8-range (+ task ids) -> actions (B,H,A).

    ``tasks`` (and their ``languages``) name the task ids; only a ``task_embedding`` other than "none" needs them.
    """

    def __init__(self, cfg: Flow2ActionConfig, tasks: list[str] | None = None,
                 languages: list[str] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        if not 0 <= cfg.plan_steps <= cfg.horizon:
            raise ConfigError(f"Flow2Action plan_steps {cfg.plan_steps} must be in 0..horizon ({cfg.horizon})")
        check_config(cfg)
        in_ch = 2 * self.steps + (3 if cfg.use_frame else 0)
        self.backbone = ResNet(in_ch, cfg.width, cfg.stages, pool=cfg.pool)
        self.task = None
        features = self.backbone.out_channels
        if cfg.task_embedding != "none":
            if not tasks:
                raise ConfigError(f"Flow2Action task_embedding {cfg.task_embedding!r} needs the task names")
            self.task = TaskEmbedding(tasks, TASK_DIM, cfg.task_embedding, languages)
            features += TASK_DIM
        self.head = nn.Sequential(nn.Linear(features, 256), nn.ReLU(),
                                  nn.Linear(256, self.steps * cfg.action_dim))

    def task_ids(self, names: list[str], device: torch.device | str = "cpu") -> torch.Tensor | None:
        """The ids ``forward`` takes for these task names (None when it reads no task)."""
        return None if self.task is None else self.task.index(names).to(device)

    @property
    def steps(self) -> int:
        """Plan steps read and actions predicted: the first ``plan_steps`` of the horizon (0: all of it)."""
        return self.cfg.plan_steps or self.cfg.horizon

    @property
    def image_size(self) -> int:
        """Side of the frame ``forward`` takes."""
        return self.cfg.frame_size or self.cfg.resolution

    def forward(self, flow: torch.Tensor, frame: torch.Tensor | None = None,
                task_ids: torch.Tensor | None = None) -> torch.Tensor:
        """(B,H,R,R,2) plan (only its first ``steps`` are read) -> (B,steps,A) actions."""
        b = flow.shape[0]
        flow = flow[:, : self.steps]
        x = (flow / self.cfg.flow_scale).permute(0, 1, 4, 2, 3).reshape(b, -1, *flow.shape[2:4])
        if self.image_size != x.shape[-1]:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        if self.cfg.use_frame:
            x = torch.cat([x, frame.float() / 127.5 - 1.0], 1)
        z = self.backbone(x)
        if self.task is not None:
            if task_ids is None:
                raise ConfigError("this Flow2Action reads the task (task_embedding "
                                  f"{self.cfg.task_embedding!r}): pass its task ids")
            z = torch.cat([z, self.task(task_ids)], 1)
        return torch.tanh(self.head(z)).view(b, self.steps, self.cfg.action_dim)
