"""Stage 1 of SOF: an FSQ-quantized autoencoder over optical-flow segments.

Paper: "Learning Skills from Action-Free Videos" (SOF), method section
"Learning skill abstractions with optical flow": the encoder maps a flow
segment delta[t:t+H] to n = H/downsample discrete tokens with FSQ
(Mentzer et al., 2024); the decoder reconstructs the segment conditioned on
the first RGB frame x_t (the positional inductive bias); L1 loss. The
encoder follows QueST (Mete et al., 2024): causal Conv1d stack (kernels 5,3,3,
strides 2,2,1 for downsample 4, GroupNorm + Mish), sinusoidal positions,
causal transformer encoder, ``vector_quantize_pytorch.FSQ``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from vector_quantize_pytorch import FSQ

from sofdata.errors import ConfigError
from sofdata.train.presets import from_preset


@dataclass(frozen=True)
class TokenizerConfig:
    """Hyperparameters; defaults are the paper's (appendix table) except where noted."""

    horizon: int = 32  # skill block size H (flow steps per segment)
    resolution: int = 32  # flow working resolution R (RxR); CPU-practical, configurable
    image_size: int = 64  # first-frame conditioning resolution
    downsample: int = 4
    enc_dim: int = 256
    dec_dim: int = 256
    enc_layers: int = 2
    enc_heads: int = 4
    dec_layers: int = 4
    dec_heads: int = 4
    dropout: float = 0.1
    fsq_levels: tuple[int, ...] = (8, 5, 5, 5)  # "codebook 1024" -> 1000 codes
    conv_width: int = 64  # channels of the per-frame flow encoder / decoder head
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 256
    grad_clip: float = 100.0
    flow_scale: float = 1.0  # flow is divided by this (set from the training data)
    # Reconstruction loss weight of a pixel: 1 + moving_weight * |flow| / mean |flow| of the training data
    # (0: plain L1). Raises the moving pixels (the arm, the objects) over a static background's estimator noise.
    moving_weight: float = 0.0
    flow_mean_abs: float = 0.0  # mean |flow| magnitude of the training data, px (set with moving_weight)
    # Decoder cross-attention causal in time: plan step t reads the frame and only the codes of its own and
    # earlier blocks, j <= t // downsample (code j covers steps j*downsample .. (j+1)*downsample-1; the encoder
    # is causal already). The first steps of a plan, executed before replanning, then do not depend on its last codes.
    causal_decode: bool = False

    def __post_init__(self) -> None:
        if self.horizon % self.downsample:
            raise ConfigError(f"horizon {self.horizon} must be a multiple of downsample {self.downsample}")
        if self.downsample not in (1, 2, 4, 8, 16):
            raise ConfigError(f"downsample must be a power of two <= 16, got {self.downsample}")
        if self.resolution % 8 or self.resolution < 8:
            raise ConfigError(f"resolution must be a multiple of 8, got {self.resolution}")
        if self.image_size % 16:
            raise ConfigError(f"image_size must be a multiple of 16, got {self.image_size}")
        if self.moving_weight < 0:
            raise ConfigError(f"moving_weight must be >= 0, got {self.moving_weight}")

    @property
    def num_tokens(self) -> int:
        return self.horizon // self.downsample

    @property
    def vocab_size(self) -> int:
        return math.prod(self.fsq_levels)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fsq_levels"] = list(self.fsq_levels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TokenizerConfig":
        d = dict(d)
        d["fsq_levels"] = tuple(d["fsq_levels"])
        return cls(**d)


# FSQ levels by nominal codebook size, as QueST publishes them (the vocabulary is their product).
CODEBOOK_LEVELS: dict[int, tuple[int, ...]] = {16: (5, 3), 64: (8, 8), 256: (8, 6, 5), 512: (8, 8, 8),
                                               1024: (8, 5, 5, 5), 2048: (8, 8, 6, 5), 4096: (7, 5, 5, 5, 5)}


def codebook_levels(size: int) -> tuple[int, ...]:
    """FSQ levels of a nominal codebook ``size`` (1024 -> (8, 5, 5, 5), 1000 codes)."""
    if size not in CODEBOOK_LEVELS:
        raise ConfigError(f"codebook {size}: expected one of {', '.join(map(str, CODEBOOK_LEVELS))}")
    return CODEBOOK_LEVELS[size]


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Half-width conv stem at R=32: the ~1 h CPU setting of MODELS.md.
    "cpu": {"resolution": 32, "conv_width": 32, "batch": 64},
    # Minutes on 2 CPU cores, for tests and the demo. A higher lr than the paper's
    # because it trains for hundreds of steps, not tens of thousands.
    "tiny": {"resolution": 16, "image_size": 32, "enc_dim": 128, "dec_dim": 128, "enc_layers": 1,
             "dec_layers": 2, "conv_width": 32, "batch": 64, "lr": 1e-3, "dropout": 0.0},
}


def preset(name: str, **overrides: Any) -> TokenizerConfig:
    return from_preset(TokenizerConfig, PRESETS, name, **overrides)


def sinusoidal(length: int, dim: int, device: torch.device) -> torch.Tensor:
    """(length, dim) sinusoidal position table."""
    pos = torch.arange(length, device=device, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim, device=device)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq)
    return table


def causal_mask(n: int, device: torch.device) -> torch.Tensor:
    return torch.triu(torch.full((n, n), float("-inf"), device=device), diagonal=1)


def code_mask(horizon: int, image_tokens: int, codes: int, device: torch.device) -> torch.Tensor:
    """(horizon, image_tokens + codes) additive mask: step t sees every image token and codes j <= t // ds."""
    ds = horizon // codes
    step = torch.arange(horizon, device=device)[:, None]
    code = torch.arange(codes, device=device)[None, :]
    blocked = torch.cat([torch.zeros(horizon, image_tokens, dtype=torch.bool, device=device), code > step // ds], 1)
    return torch.zeros(blocked.shape, device=device).masked_fill(blocked, float("-inf"))


class FlowFrameEncoder(nn.Module):
    """(N,2,R,R) flow field -> (N,dim): three stride-2 convs and a linear layer.

    Bias-free convs with He init keep the output proportional to the flow: with
    PyTorch's default init the biases dominate, every segment looks alike to FSQ
    and the codebook collapses to a single code.
    """

    def __init__(self, resolution: int, width: int, dim: int, channels: int = 2) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(channels, width, 3, 2, 1, bias=False), nn.GELU(),
            nn.Conv2d(width, width, 3, 2, 1, bias=False), nn.GELU(),
            nn.Conv2d(width, width, 3, 2, 1, bias=False), nn.GELU(),
        )
        for m in self.convs:
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        self.proj = nn.Linear(width * (resolution // 8) ** 2, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.convs(x).flatten(1))


class FlowFrameDecoder(nn.Module):
    """(N,dim) -> (N,2,R,R): linear to an R/8 grid, then three x2 transposed convs."""

    def __init__(self, resolution: int, width: int, dim: int, channels: int = 2) -> None:
        super().__init__()
        self.width, self.side = width, resolution // 8
        self.proj = nn.Linear(dim, width * self.side**2)
        self.deconvs = nn.Sequential(
            nn.GELU(), nn.ConvTranspose2d(width, width, 4, 2, 1),
            nn.GELU(), nn.ConvTranspose2d(width, width, 4, 2, 1),
            nn.GELU(), nn.ConvTranspose2d(width, channels, 4, 2, 1),
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconvs(self.proj(z).view(-1, self.width, self.side, self.side))


class ImageTokens(nn.Module):
    """First RGB frame (B,3,S,S) uint8-range -> (B, (S/16)^2, dim) tokens with 2-D positions."""

    def __init__(self, image_size: int, width: int, dim: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(3, width, 5, 2, 2), nn.GELU(),
            nn.Conv2d(width, width, 3, 2, 1), nn.GELU(),
            nn.Conv2d(width, width, 3, 2, 1), nn.GELU(),
            nn.Conv2d(width, dim, 3, 2, 1),
        )
        self.pos = nn.Parameter(torch.randn(1, (image_size // 16) ** 2, dim) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.convs(image / 127.5 - 1.0)  # (B,dim,S/16,S/16)
        return x.flatten(2).transpose(1, 2) + self.pos


class CausalConvStack(nn.Module):
    """QueST's temporal downsampler: log2(ds) stride-2 layers, then one stride-1, causal padding."""

    def __init__(self, dim: int, downsample: int) -> None:
        super().__init__()
        n_down = int(math.log2(downsample))
        kernels = [5] + [3] * n_down
        strides = [2] * n_down + [1]
        self.layers = nn.ModuleList()
        for k, s in zip(kernels, strides):
            self.layers.append(nn.ModuleDict({
                "conv": nn.Conv1d(dim, dim, k, s), "norm": nn.GroupNorm(8, dim)}))
        self.pads = [k - 1 for k in kernels]

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B,T,dim) -> (B,T/ds,dim)
        x = x.transpose(1, 2)
        for layer, pad in zip(self.layers, self.pads):
            x = F.mish(layer["norm"](layer["conv"](F.pad(x, (pad, 0)))))
        return x.transpose(1, 2)


class SkillTokenizer(nn.Module):
    """Flow segment (B,H,2,R,R) + first frame (B,3,S,S) -> tokens (B,n) -> reconstruction (B,H,2,R,R)."""

    def __init__(self, cfg: TokenizerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, dd = cfg.enc_dim, cfg.dec_dim
        self.frame_encoder = FlowFrameEncoder(cfg.resolution, cfg.conv_width, d)
        self.temporal = CausalConvStack(d, cfg.downsample)
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, cfg.enc_heads, 4 * d, cfg.dropout, "gelu", batch_first=True,
                                       norm_first=True),
            cfg.enc_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False,
        )
        self.fsq = FSQ(levels=list(cfg.fsq_levels), dim=d)
        self.code_proj = nn.Linear(d, dd) if d != dd else nn.Identity()
        self.image = ImageTokens(cfg.image_size, cfg.conv_width, dd)
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(dd, cfg.dec_heads, 4 * dd, cfg.dropout, "gelu", batch_first=True,
                                       norm_first=True),
            cfg.dec_layers, norm=nn.LayerNorm(dd),
        )
        self.query = nn.Parameter(torch.zeros(1, cfg.horizon, dd))
        self.frame_decoder = FlowFrameDecoder(cfg.resolution, cfg.conv_width, dd)

    def encode(self, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,H,2,R,R) normalised flow -> (codes (B,n,dim), indices (B,n) int64)."""
        b, h = flow.shape[:2]
        z = self.frame_encoder(flow.flatten(0, 1)).view(b, h, -1)  # (B,H,d)
        z = self.temporal(z)  # (B,n,d)
        n = z.shape[1]
        z = z + sinusoidal(n, z.shape[-1], z.device)
        z = self.encoder(z, mask=causal_mask(n, z.device), is_causal=True)
        codes, indices = self.fsq(z)
        return codes, indices.long()

    def codes_from_indices(self, indices: torch.Tensor) -> torch.Tensor:
        return self.fsq.indices_to_codes(indices)

    def codes_from_probs(self, probs: torch.Tensor) -> torch.Tensor:
        """A distribution over the vocabulary per token (B,n,V) -> its expected code (B,n,dim): the
        probability-weighted mean of the FSQ grid points, projected as ``codes_from_indices`` projects one
        (the projection is linear, so a one-hot distribution gives exactly that token's code)."""
        grid = self.fsq.implicit_codebook.to(probs.dtype)  # (V, len(levels)), the FSQ grid points
        return self.fsq.project_out(probs @ grid)

    def decode(self, codes: torch.Tensor, image: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """(B,n,dim) codes + (B,3,S,S) first frame -> (B,H,2,R,R) normalised flow. ``steps``: only the
        plan's first ``steps`` steps (B,steps,2,R,R), exactly as in the whole plan: the decoder's queries
        attend causally to each other, so the later queries are never read by the earlier ones."""
        b, horizon = codes.shape[0], self.cfg.horizon
        steps = horizon if steps is None else steps
        if not 1 <= steps <= horizon:
            raise ValueError(f"decode steps {steps} must be in 1..{horizon}")
        img = self.image(image)
        memory = torch.cat([img, self.code_proj(codes)], 1)
        q = (self.query + sinusoidal(horizon, self.query.shape[-1], codes.device))[:, :steps]
        mem_mask = code_mask(horizon, img.shape[1], codes.shape[1], codes.device)[:steps] \
            if self.cfg.causal_decode else None
        h = self.decoder(q.expand(b, -1, -1), memory, tgt_mask=causal_mask(steps, codes.device),
                         tgt_is_causal=True, memory_mask=mem_mask)
        r = self.cfg.resolution
        return self.frame_decoder(h.flatten(0, 1)).view(b, steps, -1, r, r)

    def decode_indices(self, indices: torch.Tensor, image: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        return self.decode(self.codes_from_indices(indices), image, steps)

    def forward(self, flow: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        codes, indices = self.encode(flow)
        return self.decode(codes, image), indices


__all__ = ["PRESETS", "SkillTokenizer", "TokenizerConfig", "preset"]
