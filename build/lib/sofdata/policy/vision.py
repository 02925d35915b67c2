"""A small ResNet (He et al., 2016) written here (no torchvision), and spatial-softmax pooling."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.GroupNorm(min(8, c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.GroupNorm(min(8, c_out), c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.GroupNorm(min(8, c_out), c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.down is None else self.down(x)))


class ResNet(nn.Module):
    """ResNet-18 layout (2 blocks per stage) with configurable width, stages and input channels.

    GroupNorm instead of BatchNorm: batches are small on CPU and rollouts run one image at a time.
    ``pool="avg"`` returns (B, C); ``pool="spatial_softmax"`` returns keypoints (B, 2C) as in QueST.
    """

    def __init__(self, in_channels: int = 3, width: int = 64, stages: int = 4, blocks: int = 2,
                 pool: str = "avg") -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, width, 3, 1, 1, bias=False),
                                  nn.GroupNorm(min(8, width), width), nn.ReLU())
        layers, c = [], width
        for s in range(stages):
            c_out = width * 2**s
            for b in range(blocks):
                layers.append(BasicBlock(c, c_out, 2 if b == 0 else 1))  # each stage halves the size
                c = c_out
        self.layers = nn.Sequential(*layers)
        self.out_channels = c * (2 if pool == "spatial_softmax" else 1)
        self.pool = pool

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layers(self.stem(x))  # (B,C,h,w)
        if self.pool == "avg":
            return x.mean(dim=(2, 3))
        return spatial_softmax(x)


def spatial_softmax(x: torch.Tensor) -> torch.Tensor:
    """(B,C,h,w) -> (B,2C) expected (x, y) in [-1, 1] of each channel's softmax (Levine et al., 2016)."""
    b, c, h, w = x.shape
    prob = torch.softmax(x.flatten(2), -1).view(b, c, h, w)
    ys = torch.linspace(-1, 1, h, device=x.device)
    xs = torch.linspace(-1, 1, w, device=x.device)
    ex = (prob.sum(2) * xs).sum(-1)
    ey = (prob.sum(3) * ys).sum(-1)
    return torch.cat([ex, ey], 1)


def image_to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8-range (B,3,H,W) -> [-1, 1]."""
    return images.float() / 127.5 - 1.0
