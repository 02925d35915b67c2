"""The BC baseline of the paper's table: image + task embedding -> MLP -> an action chunk."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from sofdata.policy.text import TaskEmbedding
from sofdata.policy.vision import ResNet, image_to_input
from sofdata.train.presets import from_preset


@dataclass(frozen=True)
class BCConfig:
    chunk: int = 8  # actions predicted (and executed) per image
    action_dim: int = 4
    image_size: int = 64
    vision_width: int = 32
    vision_stages: int = 3
    dim: int = 256
    task_embedding: str = "learned"
    shift: int = 0  # random-shift augmentation of training frames, pixels at image_size (0: none)
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 128

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


BC_PRESETS = {"paper": {}, "tiny": {"image_size": 32, "vision_width": 16, "dim": 128, "batch": 64, "lr": 1e-3}}


def bc_preset(name: str, **overrides: Any) -> BCConfig:
    return from_preset(BCConfig, BC_PRESETS, name, **overrides)


class BCPolicyNet(nn.Module):
    def __init__(self, cfg: BCConfig, tasks: list[str], languages: list[str] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.vision = ResNet(3, cfg.vision_width, cfg.vision_stages, pool="spatial_softmax")
        self.task = TaskEmbedding(tasks, cfg.dim, cfg.task_embedding, languages)
        self.mlp = nn.Sequential(
            nn.Linear(self.vision.out_channels + cfg.dim, cfg.dim), nn.ReLU(),
            nn.Linear(cfg.dim, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, cfg.chunk * cfg.action_dim),
        )

    def forward(self, images: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        z = torch.cat([self.vision(image_to_input(images)), self.task(task_ids)], 1)
        return torch.tanh(self.mlp(z)).view(-1, self.cfg.chunk, self.cfg.action_dim)
