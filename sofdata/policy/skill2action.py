"""The paper's Skill2Action ablation: skill tokens mapped straight to actions, with no flow in between.

Paper, "Why decode to flows for actions instead of decoding skills directly to actions?": two direct
mappings, (i) a fully-connected head and (ii) a transformer decoder conditioned on the input image,
against Flow2Action on the decoded flow (0.15 and 0.21 vs 0.49). Both are here (``head: fc`` /
``transformer``). Trained on the action-labeled episodes: the tokens of each segment (the store's skill
version: the frozen tokenizer's encoding of the segment, as Flow2Action's ``recon`` input is its decoding;
or, ``inputs: policy``, the skill policy's greedy tokens for the segment's first frame) -> the H actions
from the segment's first frame on. At run time it reads the skill policy's tokens.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sofdata.errors import ConfigError, ProductError
from sofdata.skills.model import ImageTokens, sinusoidal
from sofdata.skills.segments import split_episodes
from sofdata.store import Episode, open_store
from sofdata.store.frames import resize_frames, take_padded
from sofdata.train.presets import from_preset
from sofdata.train.runs import load_trained, resolve_device
from sofdata.train.stage import LogFn, RunResult, check_fresh, run_training_stage
from sofdata.train.trainer import Cadence

KIND = "skill2action"
HEADS = ("fc", "transformer")
INPUTS = ("tokens", "policy")


@dataclass(frozen=True)
class Skill2ActionConfig:
    head: str = "transformer"  # fc: an MLP over the token embeddings; transformer: decoder over image + tokens
    inputs: str = "tokens"  # tokens: the store's skill tokens of the segment; policy: the policy's greedy tokens
    vocab_size: int = 1000  # set from the skill version
    num_tokens: int = 8
    horizon: int = 32  # actions out (the skill block size)
    action_dim: int = 4
    dim: int = 256
    layers: int = 4
    heads: int = 4
    dropout: float = 0.1
    image_size: int = 64  # frame the transformer head is conditioned on
    conv_width: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 128

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ConfigError(f"Skill2Action head {self.head!r}: expected one of {', '.join(HEADS)}")
        if self.inputs not in INPUTS:
            raise ConfigError(f"Skill2Action inputs {self.inputs!r}: expected one of {', '.join(INPUTS)}")
        if self.image_size % 16:
            raise ConfigError(f"Skill2Action image_size must be a multiple of 16, got {self.image_size}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


S2A_PRESETS = {"paper": {}, "tiny": {"dim": 128, "layers": 2, "dropout": 0.0, "image_size": 32, "conv_width": 32,
                                     "batch": 64, "lr": 1e-3}}


def s2a_preset(name: str, **overrides: Any) -> Skill2ActionConfig:
    return from_preset(Skill2ActionConfig, S2A_PRESETS, name, **overrides)


class Skill2Action(nn.Module):
    """tokens (B,n) int + frame (B,3,S,S) uint8-range -> actions (B,H,A) in [-1, 1]."""

    def __init__(self, cfg: Skill2ActionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.tok = nn.Embedding(cfg.vocab_size, d)
        if cfg.head == "fc":
            self.mlp = nn.Sequential(nn.Linear(cfg.num_tokens * d, 2 * d), nn.ReLU(), nn.Linear(2 * d, 2 * d),
                                     nn.ReLU(), nn.Linear(2 * d, cfg.horizon * cfg.action_dim))
        else:
            self.image = ImageTokens(cfg.image_size, cfg.conv_width, d)
            self.tok_pos = nn.Parameter(torch.zeros(1, cfg.num_tokens, d))
            self.query = nn.Parameter(torch.zeros(1, cfg.horizon, d))
            self.decoder = nn.TransformerDecoder(
                nn.TransformerDecoderLayer(d, cfg.heads, 4 * d, cfg.dropout, "gelu", batch_first=True, norm_first=True),
                cfg.layers, norm=nn.LayerNorm(d))
            self.out = nn.Linear(d, cfg.action_dim)

    @property
    def image_size(self) -> int:
        return self.cfg.image_size

    def forward(self, tokens: torch.Tensor, frame: torch.Tensor | None = None) -> torch.Tensor:
        b, cfg = tokens.shape[0], self.cfg
        emb = self.tok(tokens.long())  # (B,n,d)
        if cfg.head == "fc":
            return torch.tanh(self.mlp(emb.flatten(1))).view(b, cfg.horizon, cfg.action_dim)
        if frame is None:
            raise ConfigError("the transformer Skill2Action head is conditioned on the frame: pass it")
        memory = torch.cat([self.image(frame.float()), emb + self.tok_pos], 1)
        q = self.query + sinusoidal(cfg.horizon, self.query.shape[-1], tokens.device)
        return torch.tanh(self.out(self.decoder(q.expand(b, -1, -1), memory)))


@dataclass
class TokenActionData:
    codes: list[np.ndarray]  # per episode (S,n)
    frames: list[np.ndarray]  # per episode (S,s,s,3): the frame each segment starts at
    actions: list[np.ndarray]  # per episode (S,H,A) and masks (S,H)
    masks: list[np.ndarray]
    samples: np.ndarray  # (N,2): (episode position, segment)

    def batch(self, rows: np.ndarray, device: torch.device):
        pick = lambda xs: torch.from_numpy(np.stack([xs[e][s] for e, s in self.samples[rows]])).to(device)
        return pick(self.codes).long(), pick(self.frames).permute(0, 3, 1, 2), pick(self.actions).float(), \
            pick(self.masks).float()


def segment_frames(ep: Episode, record: dict[str, Any], starts: np.ndarray) -> np.ndarray:
    """The frame numbers the segments of a skill version start at (pixel skills: ``starts`` themselves)."""
    return starts if record.get("flow") is None else ep.flow_index(record["flow"])[starts, 0]


def load_token_actions(eps: list[Episode], version: str, record: dict[str, Any], cfg: Skill2ActionConfig
                       ) -> TokenActionData:
    codes, frames, actions, masks, samples = [], [], [], [], []
    for pos, ep in enumerate(eps):
        c, starts = ep.skills(version)
        fidx = segment_frames(ep, record, starts)
        acts = ep.actions()
        keep = fidx < len(acts)  # a segment must start at a labeled step
        c, fidx = c[keep], fidx[keep]
        pairs = [take_padded(acts, int(t), cfg.horizon) for t in fidx]
        codes.append(c.astype(np.int64))
        frames.append(ep.frames(size=cfg.image_size)[fidx])
        actions.append(np.stack([a for a, _ in pairs]).astype(np.float32))
        masks.append(np.stack([m for _, m in pairs]))
        samples.append(np.stack([np.full(len(c), pos), np.arange(len(c))], 1))
    return TokenActionData(codes, frames, actions, masks, np.concatenate(samples))


def _policy_tokens(policy_run: Path, data: TokenActionData, eps: list[Episode], device: str) -> None:
    """Replace the store's tokens by the skill policy's greedy tokens for each segment's first frame."""
    from sofdata.policy.train import load_policy

    policy, _ = load_policy(policy_run, device)
    dev = next(policy.parameters()).device
    for i, ep in enumerate(eps):
        img = resize_frames(data.frames[i], policy.cfg.image_size).transpose(0, 3, 1, 2)
        out = []
        for s in range(0, len(img), 128):
            x = torch.from_numpy(np.ascontiguousarray(img[s : s + 128])).float().to(dev)
            tid = policy.task.index([ep.task or ep.language] * len(x)).to(dev)
            out.append(policy.generate(x, tid, mode="greedy").cpu().numpy())
        data.codes[i] = np.concatenate(out).astype(np.int64)


def train_skill2action(store_path: Any, out_dir: Path, cfg: Skill2ActionConfig, *, skills: str | None = None,
                       policy_run: Path | None = None, steps: int = 1000, seed: int = 0, device: str = "auto",
                       resume: bool = False, precision: str = "fp32", on_log: LogFn | None = None,
                       checkpoint: Cadence | None = None) -> RunResult:
    """Train Skill2Action on the action-labeled episodes of a skill version (80/20 episode split by seed)."""
    from sofdata.policy.train import masked_mse

    out_dir = Path(out_dir)
    check_fresh(out_dir, resume)
    store = open_store(store_path)
    version = store.resolve_product("skills", skills)
    record = store.product_version("skills", version).record
    cfg = replace(cfg, vocab_size=int(record["vocab_size"]), num_tokens=int(record["num_tokens"]),
                  horizon=int(record["horizon"]))
    eps = [ep for ep in store.episodes() if ep.has_actions and ep.has_product("skills", version)]
    if not eps:
        raise ProductError(f"{store.root} has no action-labeled episodes with skill version {version!r} "
                           "(ingest with --labeled K, then tokenize)")
    cfg = replace(cfg, action_dim=int(eps[0].actions().shape[1]))
    if cfg.inputs == "policy" and policy_run is None:
        raise ConfigError("Skill2Action inputs 'policy' needs --policy-run (the tokens are the policy's)")
    train_ids, val_ids = split_episodes(eps, 0.2, seed)
    by_id = {e.id: e for e in eps}
    train_eps, val_eps = [by_id[i] for i in train_ids], [by_id[i] for i in (val_ids or train_ids)]
    train, val = load_token_actions(train_eps, version, record, cfg), load_token_actions(val_eps, version, record, cfg)
    if cfg.inputs == "policy":
        _policy_tokens(policy_run, train, train_eps, device)
        _policy_tokens(policy_run, val, val_eps, device)
    dev = resolve_device(device)
    torch.manual_seed(seed)
    model = Skill2Action(cfg)
    vrows = np.arange(min(len(val.samples), 1024))

    def loss(net, rows):
        tokens, frame, act, mask = train.batch(rows, dev)
        value = masked_mse(net(tokens, frame), act, mask)
        return value, {"mse": value.item()}

    def evaluate(m):
        tokens, frame, act, mask = val.batch(vrows, dev)
        pred = m(tokens, frame)
        return {"mse": masked_mse(pred, act, mask).item(),
                "mae": (((pred - act).abs().mean(-1) * mask).sum() / mask.sum()).item(),
                "zero_mse": masked_mse(torch.zeros_like(act), act, mask).item()}

    lineage = {"store": str(store.root), "skills": version, "flow": record.get("flow"),
               "tokenizer": record.get("tokenizer"), **({"policy": str(policy_run)} if cfg.inputs == "policy" else {}),
               "train_episodes": train_ids, "val_episodes": val_ids}
    return run_training_stage(
        KIND, out_dir, cfg, model, loss, evaluate, len(train.samples), lineage, steps=steps, seed=seed,
        precision=precision, device=dev, resume=resume, on_log=on_log, checkpoint=checkpoint,
        plot_groups=[("action MSE", ["train_mse", "val_mse", "val_zero_mse"])],
        report_extra={"labeled_episodes": len(eps)})


def load_skill2action(run_dir: Path, device: str = "cpu") -> tuple[Skill2Action, dict[str, Any]]:
    return load_trained(run_dir, KIND, lambda c: Skill2Action(Skill2ActionConfig(**c["config"])), device)
