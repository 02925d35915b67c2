"""NeuFlow v2 (Zhang et al., 2024), inference path, checkpoint-compatible with the official release.

Written from the clean-room specification in ``shared/reference/neuflow/NEUFLOW.md``
(section numbers below refer to it). The module tree and parameter names
match the official state_dict key for key (155 keys, 9,029,536 parameters);
the official quirks (ReLU on one context only, x-major correlation windows,
zero-padded convex upsampling, ...) are reproduced on purpose.

Input: two (B,3,H,W) float tensors with RGB values in 0..255, H and W
multiples of 16 and >= 32. Output: (B,2,H,W) flow in pixels, channel 0 = x.
Unlike the official forward, inputs are not modified in place.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FEATURE_DIM = 128
CONTEXT_DIM = 64
HIDDEN_DIM = 64
ATTN_DIM = FEATURE_DIM + CONTEXT_DIM  # 192
RADIUS = 4
WINDOW = 2 * RADIUS + 1  # 9
UPSAMPLE = 8


class ConvBNBlock(nn.Module):
    """conv1(k/s/p, no bias) -> BN -> LeakyReLU -> conv2(3/1/1, no bias) -> BN -> LeakyReLU (2.1)."""

    def __init__(self, in_ch: int, out_ch: int, k: int, s: int, p: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, k, s, p, bias=False)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.relu = nn.LeakyReLU(0.1)
        self.norm1 = nn.BatchNorm2d(out_ch)
        self.norm2 = nn.BatchNorm2d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.norm1(self.conv1(x)))
        return self.relu(self.norm2(self.conv2(x)))


class ConvAct(nn.Module):
    """3x3 conv without bias, then LeakyReLU(0.1) (2.2)."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3, 1, 1, bias=False)
        self.relu = nn.LeakyReLU(0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.conv(x))


class Backbone(nn.Module):
    """Multi-scale CNN encoder on the 2B batch -> (s16 (2B,192,H/16,W/16), s8 (2B,192,H/8,W/8)) (3.1, 6.1)."""

    def __init__(self) -> None:
        super().__init__()
        self.block_8_1 = ConvBNBlock(3, 256, 8, 4, 2)
        self.block_8_2 = ConvBNBlock(3, 128, 6, 2, 2)
        self.block_cat_8 = ConvBNBlock(384, 192, 3, 1, 1)
        self.block_16_1 = ConvBNBlock(3, 128, 6, 2, 2)
        self.block_8_16 = ConvBNBlock(192, 128, 6, 2, 2)
        self.block_cat_16 = ConvBNBlock(256, ATTN_DIM - 2, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p1 = F.avg_pool2d(x, 2)
        p2 = F.avg_pool2d(p1, 2)
        p3 = F.avg_pool2d(p2, 2)
        s8 = self.block_cat_8(torch.cat([self.block_8_1(p1), self.block_8_2(p2)], 1))
        v = self.block_cat_16(torch.cat([self.block_16_1(p3), self.block_8_16(s8)], 1))
        n, _, h, w = v.shape
        # Positional channels: (row - h/2, col - w/2), y first (section 5).
        rows = torch.arange(h, device=v.device, dtype=v.dtype) - h / 2
        cols = torch.arange(w, device=v.device, dtype=v.dtype) - w / 2
        pos = torch.stack(torch.meshgrid(rows, cols, indexing="ij"))  # (2,h,w)
        s16 = torch.cat([v, pos.unsqueeze(0).expand(n, -1, -1, -1)], 1)
        return s16, s8


class TransformerLayer(nn.Module):
    """Single-head cross-attention layer, post-LN, residual only around the FFN (2.3)."""

    def __init__(self, dim: int = ATTN_DIM) -> None:
        super().__init__()
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim, bias=False), nn.GELU(), nn.Linear(2 * dim, dim, bias=False)
        )
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        q, k, v = self.q_proj(source), self.k_proj(target), self.v_proj(target)  # (N,L,C)
        attn = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(q.shape[-1]), dim=-1)  # (N,L,L)
        message = self.norm1(self.merge(attn @ v))
        return source + self.norm2(self.mlp(torch.cat([source, message], -1)))


class CrossAttention(nn.Module):
    """Two layers where img0 tokens attend to img1 tokens and vice versa, then BN (3.2, 6.2)."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList([TransformerLayer(), TransformerLayer()])
        self.norm = nn.BatchNorm2d(ATTN_DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        half = n // 2
        tokens = x.flatten(2).transpose(1, 2)  # (2B,L,C), row-major
        for layer in self.layers:
            partner = torch.cat([tokens[half:], tokens[:half]])
            tokens = layer(tokens, partner)
        return self.norm(tokens.transpose(1, 2).reshape(n, c, h, w))


class Refine(nn.Module):
    """Recurrent refinement: 212 -> ... -> 66 = (delta flow 2, hidden 64) (3.4, 6.7)."""

    def __init__(self, inter_dim: int) -> None:
        super().__init__()
        in_ch = WINDOW * WINDOW + CONTEXT_DIM + HIDDEN_DIM + 2 + 1
        self.conv1 = ConvAct(in_ch, 128)
        self.conv2 = ConvAct(128, inter_dim)
        self.conv_layers = nn.ModuleList([ConvAct(inter_dim, inter_dim) for _ in range(5)])
        self.conv3 = nn.Conv2d(inter_dim, 2 + HIDDEN_DIM, 3, 1, 1)

    def forward(
        self, corr: torch.Tensor, context: torch.Tensor, hidden: torch.Tensor, flow: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        radius = torch.full_like(flow[:, :1], float(RADIUS))
        z = self.conv2(self.conv1(torch.cat([corr, context, hidden, flow, radius], 1)))
        for layer in self.conv_layers:
            z = layer(z)
        out = self.conv3(z)
        return torch.clamp(out[:, 2:], -4.0, 4.0), out[:, :2]


class ConvexUpsampler(nn.Module):
    """Mask head for x8 convex upsampling (3.6, 6.11)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(2 + FEATURE_DIM, 256, 3, 1, 1)
        self.conv2 = nn.Conv2d(256, 512, 3, 1, 1)
        self.conv3 = nn.Conv2d(512, 9 * UPSAMPLE * UPSAMPLE, 1, 1, 0)

    def forward(self, flow: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        b, _, h, w = flow.shape
        logits = self.conv3(F.relu(self.conv2(F.relu(self.conv1(torch.cat([flow, features], 1))))))
        mask = torch.softmax(logits.view(b, 9, UPSAMPLE, UPSAMPLE, h, w), dim=1)  # (B,k,a,c,h,w)
        neighbours = F.unfold(flow, 3, padding=1).view(b, 2, 9, 1, 1, h, w)  # zero outside the map
        up = UPSAMPLE * (mask.unsqueeze(1) * neighbours).sum(2)  # (B,2,a,c,h,w)
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, UPSAMPLE * h, UPSAMPLE * w)


def _coords(b: int, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """(B,2,h,w) pixel-centre coordinates, channel 0 = x = column, channel 1 = y = row."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=like.device, dtype=like.dtype),
        torch.arange(w, device=like.device, dtype=like.dtype),
        indexing="ij",
    )
    return torch.stack([xs, ys]).unsqueeze(0).expand(b, -1, -1, -1)


def global_matching(f0: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """Initial 1/16 flow as the softmax-expected target coordinate minus the source one (6.4)."""
    b, c, h, w = f0.shape
    grid = _coords(b, h, w, f0)
    q = f0.flatten(2).transpose(1, 2)  # (B,L,C)
    k = f1.flatten(2).transpose(1, 2)
    prob = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c), dim=-1)  # (B,L,L)
    target = prob @ grid.flatten(2).transpose(1, 2)  # (B,L,2)
    return target.transpose(1, 2).reshape(b, 2, h, w) - grid


class CorrelationVolume:
    """All-pairs correlation at one scale, looked up in a 9x9 window around the flow (6.5, 6.6)."""

    def __init__(self, f0: torch.Tensor, f1: torch.Tensor) -> None:
        b, c, h, w = f0.shape
        corr = f0.flatten(2).transpose(1, 2) @ f1.flatten(2) / math.sqrt(c)  # (B,L,L)
        self.maps = corr.reshape(b * h * w, 1, h, w)
        self.shape = (b, h, w)
        offsets = torch.arange(-RADIUS, RADIUS + 1, device=f0.device, dtype=f0.dtype)
        # offsets[a, c] = (a - 4, c - 4) added to (x, y): x offset is the outer index.
        self.offsets = torch.stack(torch.meshgrid(offsets, offsets, indexing="ij"), -1)  # (9,9,2)

    def lookup(self, flow: torch.Tensor) -> torch.Tensor:
        b, h, w = self.shape
        centre = (_coords(b, h, w, flow) + flow).permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 2)
        pts = centre + self.offsets.view(1, WINDOW, WINDOW, 2)  # (N,9,9,2) in pixels (x, y)
        scale = torch.tensor([2.0 / (w - 1), 2.0 / (h - 1)], device=flow.device, dtype=flow.dtype)
        sampled = F.grid_sample(self.maps, pts * scale - 1, mode="bilinear",
                                padding_mode="zeros", align_corners=True)  # (N,1,9,9)
        return sampled.view(b, h, w, WINDOW * WINDOW).permute(0, 3, 1, 2)


class NeuFlowV2(nn.Module):
    """The full network; ``forward(img0, img1)`` returns the (B,2,H,W) flow."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = Backbone()
        self.cross_attn_s16 = CrossAttention()
        self.merge_s8 = nn.Sequential(
            nn.Conv2d(2 * FEATURE_DIM, FEATURE_DIM, 3, 1, 1, bias=False), nn.GELU(),
            nn.Conv2d(FEATURE_DIM, FEATURE_DIM, 3, 1, 1, bias=False), nn.BatchNorm2d(FEATURE_DIM),
        )
        self.context_merge_s8 = nn.Sequential(
            nn.Conv2d(2 * CONTEXT_DIM, CONTEXT_DIM, 3, 1, 1, bias=False), nn.GELU(),
            nn.Conv2d(CONTEXT_DIM, CONTEXT_DIM, 3, 1, 1, bias=False), nn.BatchNorm2d(CONTEXT_DIM),
        )
        self.refine_s16 = Refine(128)
        self.refine_s8 = Refine(96)
        self.conv_s8 = ConvBNBlock(3, FEATURE_DIM, 8, 8, 0)
        self.upsample_s8 = ConvexUpsampler()

    @staticmethod
    def check_size(h: int, w: int) -> None:
        if h % 16 or w % 16 or h < 32 or w < 32:
            raise ValueError(f"NeuFlow v2 needs H and W multiples of 16 and >= 32, got {h}x{w} (pad first)")

    def forward(
        self, img0: torch.Tensor, img1: torch.Tensor, iters_s16: int = 1, iters_s8: int = 8
    ) -> torch.Tensor:
        b, _, h, w = img0.shape
        self.check_size(h, w)
        img0, img1 = img0 / 255.0, img1 / 255.0
        s16, s8 = self.backbone(torch.cat([img0, img1]))
        s16 = self.cross_attn_s16(s16)

        ctx16 = F.relu(s16[:b, :CONTEXT_DIM])
        feat16 = s16[:, CONTEXT_DIM:]
        ctx8 = F.relu(s8[:b, :CONTEXT_DIM])
        feat8 = s8[:, CONTEXT_DIM:]

        flow = global_matching(feat16[:b], feat16[b:])
        corr16 = CorrelationVolume(feat16[:b], feat16[b:])
        hidden = torch.zeros_like(ctx16)
        for _ in range(iters_s16):
            hidden, delta = self.refine_s16(corr16.lookup(flow), ctx16, hidden, flow)
            flow = flow + delta

        flow = F.interpolate(flow, scale_factor=2, mode="nearest") * 2
        feat8 = self.merge_s8(torch.cat([feat8, F.interpolate(feat16, scale_factor=2, mode="nearest")], 1))
        ctx8 = self.context_merge_s8(torch.cat([ctx8, F.interpolate(ctx16, scale_factor=2, mode="nearest")], 1))
        corr8 = CorrelationVolume(feat8[:b], feat8[b:])
        hidden = torch.zeros_like(ctx8)
        for _ in range(iters_s8):
            hidden, delta = self.refine_s8(corr8.lookup(flow), ctx8, hidden, flow)
            flow = flow + delta
        return self.upsample_s8(flow, self.conv_s8(img0))
