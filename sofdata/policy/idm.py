"""The inverse-dynamics model of the paper's pixel ablation: (frame, next frame) -> the action between them.

Paper: with skills learned from next-frame pixels, "we substitute the Flow2Action model with an inverse
dynamics model that predicts actions based on the current and next frames". At run time the pixel
tokenizer decodes the skill policy's tokens into H future frames; the IDM reads the H consecutive pairs
(current frame, plan 1), (plan 1, plan 2), ... and returns H actions.

Trained on the action-labeled episodes at the pixel tokenizer's working resolution. ``inputs: frames``
pairs the episodes' own consecutive frames (the classic IDM); ``inputs: recon`` pairs the frames of the
tokenizer's reconstruction of each segment (encode, quantise, decode with the segment's first frame), the
kind of plan it reads in closed loop: the same treatment as Flow2Action's default ``recon`` input.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sofdata.errors import ConfigError
from sofdata.policy.vision import ResNet
from sofdata.skills.segments import split_episodes
from sofdata.store import Episode, open_store
from sofdata.store.frames import resize_frames
from sofdata.train.presets import from_preset
from sofdata.train.runs import load_trained, resolve_device
from sofdata.train.stage import LogFn, RunResult, check_fresh, run_training_stage
from sofdata.train.trainer import Cadence

KIND = "idm"
INPUTS = ("frames", "recon")


@dataclass(frozen=True)
class IDMConfig:
    inputs: str = "recon"
    resolution: int = 16  # set from the pixel tokenizer
    horizon: int = 32  # the plan length (from the tokenizer)
    action_dim: int = 4
    width: int = 64
    stages: int = 4
    lr: float = 1e-4
    weight_decay: float = 1e-4
    batch: int = 128

    def __post_init__(self) -> None:
        if self.inputs not in INPUTS:
            raise ConfigError(f"IDM inputs {self.inputs!r}: expected one of {', '.join(INPUTS)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


IDM_PRESETS = {"paper": {}, "tiny": {"width": 16, "stages": 3, "batch": 64, "lr": 1e-3}}


def idm_preset(name: str, **overrides: Any) -> IDMConfig:
    return from_preset(IDMConfig, IDM_PRESETS, name, **overrides)


class InverseDynamics(nn.Module):
    """frames a, b (B,3,R,R) uint8-range -> action (B,A) in [-1, 1]; sees a, b and b - a."""

    def __init__(self, cfg: IDMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = ResNet(9, cfg.width, cfg.stages, pool="avg")
        self.head = nn.Sequential(nn.Linear(self.backbone.out_channels, 256), nn.ReLU(), nn.Linear(256, cfg.action_dim))

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        a, b = a.float() / 127.5 - 1.0, b.float() / 127.5 - 1.0
        return torch.tanh(self.head(self.backbone(torch.cat([a, b, b - a], 1))))

    def plan_actions(self, frame: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """frame (B,3,R,R) + plan (B,H,3,R,R) -> actions (B,H,A) of the pairs (frame, p1), (p1, p2), ..."""
        b, h = plan.shape[:2]
        prev = torch.cat([frame[:, None], plan[:, :-1]], 1)
        return self(prev.flatten(0, 1), plan.flatten(0, 1)).view(b, h, -1)


@dataclass
class PairData:
    frames: list[np.ndarray]  # per episode (T,R,R,3) uint8
    actions: list[np.ndarray]  # per episode (T-1,A)
    plans: list[np.ndarray] | None  # per episode (S,H,R,R,3) uint8 reconstructions (inputs recon)
    samples: np.ndarray  # (N,3): (episode, start, k): pair k of the segment at ``start`` -> action start + k

    def batch(self, rows: np.ndarray, device: torch.device):
        a, b, act = [], [], []
        for e, s, k in self.samples[rows]:
            if self.plans is None:
                a.append(self.frames[e][s + k])
                b.append(self.frames[e][s + k + 1])
            else:
                a.append(self.frames[e][s] if k == 0 else self.plans[e][s][k - 1])
                b.append(self.plans[e][s][k])
            act.append(self.actions[e][s + k])
        to = lambda x: torch.from_numpy(np.stack(x)).to(device)
        return to(a).permute(0, 3, 1, 2), to(b).permute(0, 3, 1, 2), to(act).float()


def load_pairs(eps: list[Episode], cfg: IDMConfig, tokenizer_model=None) -> PairData:
    frames, actions, plans, samples = [], [], [], []
    for pos, ep in enumerate(eps):
        full = ep.frames()
        acts = ep.actions()[: len(full) - 1]
        frames.append(np.ascontiguousarray(resize_frames(full, cfg.resolution)))
        actions.append(acts.astype(np.float32))
        n = len(acts)
        if tokenizer_model is None:
            samples.append(np.stack([np.full(n, pos), np.arange(n), np.zeros(n, np.int64)], 1))
        else:
            from sofdata.skills.pixels import reconstruct_frames

            plans.append(reconstruct_frames(tokenizer_model, full, np.arange(n)))
            s, k = np.meshgrid(np.arange(n), np.arange(cfg.horizon), indexing="ij")
            ok = (s + k) < n
            samples.append(np.stack([np.full(int(ok.sum()), pos), s[ok], k[ok]], 1))
    return PairData(frames, actions, plans if tokenizer_model is not None else None,
                    np.concatenate(samples).astype(np.int64))


def train_idm(store_path: Any, out_dir: Path, cfg: IDMConfig, *, tokenizer: Path, steps: int = 1000, seed: int = 0,
              device: str = "auto", resume: bool = False, precision: str = "fp32", on_log: LogFn | None = None,
              checkpoint: Cadence | None = None) -> RunResult:
    """Train the IDM on the action-labeled episodes, at the resolution of the pixel tokenizer ``tokenizer``."""
    from sofdata.policy.train import labeled_episodes
    from sofdata.skills.pixels import load_pixel_tokenizer

    out_dir = Path(out_dir)
    check_fresh(out_dir, resume)
    store = open_store(store_path)
    tok, _ = load_pixel_tokenizer(tokenizer, device)
    cfg = replace(cfg, resolution=tok.cfg.resolution, horizon=tok.cfg.horizon)
    eps = [ep for ep in labeled_episodes(store, None) if ep.num_frames >= 2]
    cfg = replace(cfg, action_dim=int(eps[0].actions().shape[1]))
    train_ids, val_ids = split_episodes(eps, 0.2, seed)
    by_id = {e.id: e for e in eps}
    model_for_plans = tok if cfg.inputs == "recon" else None
    train = load_pairs([by_id[i] for i in train_ids], cfg, model_for_plans)
    val = load_pairs([by_id[i] for i in (val_ids or train_ids)], cfg, model_for_plans)
    del tok
    dev = resolve_device(device)
    torch.manual_seed(seed)
    model = InverseDynamics(cfg)
    vrows = np.sort(np.random.default_rng(seed).permutation(len(val.samples))[:1024])

    def mse(pred, act):
        return ((pred - act) ** 2).mean()

    def loss(net, rows):
        a, b, act = train.batch(rows, dev)
        value = mse(net(a, b), act)
        return value, {"mse": value.item()}

    def evaluate(m):
        a, b, act = val.batch(vrows, dev)
        pred = m(a, b)
        return {"mse": mse(pred, act).item(), "mae": (pred - act).abs().mean().item(),
                "zero_mse": mse(torch.zeros_like(act), act).item()}

    lineage = {"store": str(store.root), "tokenizer": str(tokenizer), "train_episodes": train_ids,
               "val_episodes": val_ids}
    return run_training_stage(
        KIND, out_dir, cfg, model, loss, evaluate, len(train.samples), lineage, steps=steps, seed=seed,
        precision=precision, device=dev, resume=resume, on_log=on_log, checkpoint=checkpoint,
        plot_groups=[("action MSE", ["train_mse", "val_mse", "val_zero_mse"])],
        report_extra={"labeled_episodes": len(eps)})


def load_idm(run_dir: Path, device: str = "cpu") -> tuple[InverseDynamics, dict[str, Any]]:
    return load_trained(run_dir, KIND, lambda c: InverseDynamics(IDMConfig(**c["config"])), device)
