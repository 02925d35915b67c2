"""Stage 2 of SOF: the skill policy, a decoder-only transformer over skill tokens.

pi(c_1..c_n | x_t, e) = prod_i pi(c_i | c_<i, x_t, e) (paper, "Learning decision
making with skills"); as in QueST the context is [task embedding; observation
embedding], then [SOS, c_1 .. c_{n-1}], causally masked, trained with NLL.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sofdata.errors import ConfigError
from sofdata.policy.text import TaskEmbedding
from sofdata.policy.vision import ResNet, image_to_input
from sofdata.skills.model import causal_mask
from sofdata.train.presets import from_preset


@dataclass(frozen=True)
class PolicyConfig:
    vocab_size: int = 1000
    num_tokens: int = 8
    dim: int = 384  # paper: embedding 384, 6 layers, 6 heads, dropout 0.1
    layers: int = 6
    heads: int = 6
    dropout: float = 0.1
    image_size: int = 64
    vision_width: int = 32
    vision_stages: int = 2  # QueST: truncated ResNet-18 (stem + layer1-2) + spatial softmax
    task_embedding: str = "learned"
    shift: int = 0  # random-shift augmentation of training frames, pixels at image_size (0: none)
    # Loss weight of the tokens after the first ``lead_tokens`` (0: every token weighs the same). The closed
    # loop executes only each plan's first steps; with a causal tokenizer decoder and Flow2Action reading the
    # first plan_steps, those depend on the first codes alone (plan_steps 8 at 4 steps a code: 2).
    lead_tokens: int = 0
    tail_weight: float = 1.0
    # Weight of a plan loss beside the tokens' cross-entropy (0: none, the paper's policy): the L1 distance, in
    # the tokenizer's normalised flow, between the plan decoded from the policy's expected codes (``expected``
    # decoding) and the plan of the true tokens, over the plan's first ``plan_steps`` steps (0: all). A wrong
    # code that decodes to nearly the same motion then costs little, one that decodes to other motion much.
    plan_weight: float = 0.0
    plan_steps: int = 0
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 128

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise ConfigError(f"policy dim {self.dim} is not a multiple of its {self.heads} attention heads")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


POLICY_PRESETS = {
    "paper": {},
    "tiny": {"dim": 128, "layers": 2, "heads": 4, "dropout": 0.0, "image_size": 32, "vision_width": 16,
             "batch": 64, "lr": 1e-3},
}


def policy_preset(name: str, **overrides: Any) -> PolicyConfig:
    return from_preset(PolicyConfig, POLICY_PRESETS, name, **overrides)


DECODINGS = ("greedy", "topk", "beam", "expected")


def plan_tokens(codes):
    """The tokens of ``SkillGPT.plan_codes``'s output (array or tensor): its tokens (B,n), or the arg-max of each
    distribution (B,n,V), the greedy sequence ``expected`` decoding follows."""
    return codes.argmax(-1) if codes.ndim == 3 else codes


def token_nll(logits: torch.Tensor, tokens: torch.Tensor, weights: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean NLL, token accuracy) of logits (B,n,V) against tokens (B,n); ``weights`` (n,): each position's
    weight in the mean NLL (None: all equal). The accuracy is always unweighted."""
    nll, acc = token_losses(logits, tokens)
    return weighted_mean(nll, weights), acc


def token_losses(logits: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(per-position NLL (B,n), token accuracy) of logits (B,n,V) against tokens (B,n)."""
    nll = F.cross_entropy(logits.transpose(1, 2), tokens, reduction="none")
    return nll, (logits.argmax(-1) == tokens).float().mean()


def weighted_mean(nll: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-position losses (B,n), each position weighted by ``weights`` (n,) (None: all equal)."""
    return nll.mean() if weights is None else (nll * weights).sum(1).mean() / weights.sum()


def token_weights(cfg: PolicyConfig) -> torch.Tensor | None:
    """Per-position loss weights (n,) of ``cfg`` (its lead tokens 1, the rest tail_weight); None: all equal."""
    if not 0 <= cfg.lead_tokens <= cfg.num_tokens:
        raise ConfigError(f"policy lead_tokens {cfg.lead_tokens} must be in 0..{cfg.num_tokens} (the tokens per plan)")
    if cfg.tail_weight < 0:
        raise ConfigError(f"policy tail_weight {cfg.tail_weight} must be >= 0")
    if cfg.lead_tokens == 0 or cfg.tail_weight == 1:
        return None
    w = torch.full((cfg.num_tokens,), float(cfg.tail_weight))
    w[: cfg.lead_tokens] = 1.0
    return w


class SkillGPT(nn.Module):
    """(image (B,3,S,S), task ids (B,), tokens (B,n)) -> next-token logits (B,n,V)."""

    def __init__(self, cfg: PolicyConfig, tasks: list[str], languages: list[str] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.vision = ResNet(3, cfg.vision_width, cfg.vision_stages, pool="spatial_softmax")
        self.obs_proj = nn.Linear(self.vision.out_channels, d)
        self.task = TaskEmbedding(tasks, d, cfg.task_embedding, languages)
        self.tok = nn.Embedding(cfg.vocab_size + 1, d)  # index vocab_size = SOS
        self.pos = nn.Parameter(torch.zeros(1, 2 + cfg.num_tokens, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, cfg.heads, 4 * d, cfg.dropout, "gelu", batch_first=True, norm_first=True),
            cfg.layers, norm=nn.LayerNorm(d), enable_nested_tensor=False,
        )
        self.head = nn.Linear(d, cfg.vocab_size)

    @property
    def sos(self) -> int:
        return self.cfg.vocab_size

    def context(self, images: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        obs = self.obs_proj(self.vision(image_to_input(images)))  # (B,d)
        return torch.stack([self.task(task_ids), obs], 1)  # (B,2,d)

    def logits(self, ctx: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """ctx (B,2,d), prefix tokens (B,k) starting with SOS -> logits (B,k,V) for the next tokens."""
        x = torch.cat([ctx, self.tok(prefix)], 1)
        x = self.drop(x + self.pos[:, : x.shape[1]])
        n = x.shape[1]
        h = self.blocks(x, mask=causal_mask(n, x.device), is_causal=True)
        # The output at prefix position j (SOS, c_1, ...) predicts token j + 1.
        return self.head(h[:, 2 : 2 + prefix.shape[1]])

    def forward(self, images: torch.Tensor, task_ids: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: logits (B,n,V) where position i predicts tokens[:, i]."""
        sos = torch.full_like(tokens[:, :1], self.sos)
        return self.logits(self.context(images, task_ids), torch.cat([sos, tokens[:, :-1]], 1))

    @torch.no_grad()
    def generate(self, images: torch.Tensor, task_ids: torch.Tensor, mode: str = "topk", k: int = 5,
                 temperature: float = 1.0, beams: int = 5, generator: torch.Generator | None = None) -> torch.Tensor:
        """Decode n tokens: ``greedy``, ``topk`` (QueST's "beam size 5": top-k sampling) or true ``beam`` search."""
        return self.generate_from(self.context(images, task_ids), mode, k, temperature, beams, generator)

    @torch.no_grad()
    def generate_from(self, ctx: torch.Tensor, mode: str = "topk", k: int = 5, temperature: float = 1.0,
                      beams: int = 5, generator: torch.Generator | None = None, count: int | None = None
                      ) -> torch.Tensor:
        """``generate`` from a context (B,2,d) of ``context``: several decodings of one observation share it.
        ``count`` (greedy only): decode just the first ``count`` tokens, the same ones a full decoding starts
        with (each token depends only on those before it)."""
        b, n = ctx.shape[0], self.cfg.num_tokens
        if count is not None:
            if mode != "greedy":
                raise ConfigError(f"decoding the first {count} tokens only is exact for greedy decoding, not {mode!r}")
            n = max(1, min(int(count), n))
        if mode == "beam":
            return self._beam(ctx, beams)
        seq = torch.full((b, 1), self.sos, dtype=torch.long, device=ctx.device)
        for _ in range(n):
            logits = self.logits(ctx, seq)[:, -1] / max(temperature, 1e-6)
            if mode == "greedy":
                nxt = logits.argmax(-1)
            elif mode == "topk":
                top, idx = logits.topk(min(k, logits.shape[-1]), -1)
                choice = torch.multinomial(torch.softmax(top, -1), 1, generator=generator)
                nxt = idx.gather(1, choice).squeeze(1)
            else:
                raise ConfigError(f"decoding {mode!r}: expected greedy, topk or beam")
            seq = torch.cat([seq, nxt[:, None]], 1)
        return seq[:, 1:]

    @torch.no_grad()
    def expected_from(self, ctx: torch.Tensor, count: int | None = None) -> torch.Tensor:
        """The policy's distribution over each token's code (B,n,V), token by token along its greedy sequence
        (token j's distribution given the arg-max tokens before it): ``expected`` decoding feeds the tokenizer
        the expected code of each, where greedy commits to the arg-max. ``count``: the first ``count`` only."""
        b, n = ctx.shape[0], self.cfg.num_tokens
        n = n if count is None else max(1, min(int(count), n))
        seq = torch.full((b, 1), self.sos, dtype=torch.long, device=ctx.device)
        probs = []
        for _ in range(n):
            p = torch.softmax(self.logits(ctx, seq)[:, -1].float(), -1)
            probs.append(p)
            seq = torch.cat([seq, p.argmax(-1)[:, None]], 1)
        return torch.stack(probs, 1)

    def plan_codes(self, ctx: torch.Tensor, mode: str, generator: torch.Generator | None = None,
                   count: int | None = None) -> torch.Tensor:
        """What the tokenizer decodes into a plan under decoding ``mode``: the tokens (B,n) of ``generate_from``
        (greedy, topk, beam) or, ``expected``, each token's distribution (B,n,V) of ``expected_from``.
        ``count`` (greedy and expected): the first ``count`` only. ``plan_tokens`` gives the tokens of either."""
        if mode not in DECODINGS:
            raise ConfigError(f"decoding {mode!r}: expected {', '.join(DECODINGS[:-1])} or {DECODINGS[-1]}")
        if mode == "expected":
            return self.expected_from(ctx, count)
        return self.generate_from(ctx, mode=mode, generator=generator, count=count)

    def _beam(self, ctx: torch.Tensor, beams: int) -> torch.Tensor:
        b, n, v = ctx.shape[0], self.cfg.num_tokens, self.cfg.vocab_size
        seq = torch.full((b, 1, 1), self.sos, dtype=torch.long, device=ctx.device)  # (B,beams,len)
        score = torch.zeros(b, 1, device=ctx.device)
        for _ in range(n):
            nb = seq.shape[1]
            logp = torch.log_softmax(self.logits(ctx.repeat_interleave(nb, 0), seq.flatten(0, 1))[:, -1], -1)
            total = (score[:, :, None] + logp.view(b, nb, v)).view(b, -1)  # (B, nb*V)
            score, flat = total.topk(min(beams, total.shape[1]), -1)
            parent, token = flat // v, flat % v
            seq = torch.cat([seq.gather(1, parent[:, :, None].expand(-1, -1, seq.shape[2])), token[:, :, None]], 2)
        return seq[:, 0, 1:]
