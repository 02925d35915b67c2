"""`sofdata train-tokenizer`: fit the FSQ skill autoencoder on a store's flow version."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.parallel.ddp import is_main_process
from sofdata.runs import resolve_device, write_report
from sofdata.skills.model import SkillTokenizer, TokenizerConfig
from sofdata.skills.sampler import prefetching, training_segments
from sofdata.skills.segments import SegmentData, split_episodes
from sofdata.store import open_store
from sofdata.trainer import LoopConfig, perplexity, train_loop

VAL_SEGMENTS = 1024


@dataclass
class TokenizerRun:
    run_dir: Path
    step: int
    report: dict[str, Any]
    model: SkillTokenizer | None = None


def val_rows(data: SegmentData, seed: int, limit: int = VAL_SEGMENTS) -> np.ndarray:
    rows = np.arange(len(data))
    if len(rows) > limit:
        rows = np.sort(np.random.default_rng(seed).choice(rows, limit, replace=False))
    return rows


def to_tensors(data: SegmentData, rows: np.ndarray, cfg: TokenizerConfig, device: torch.device):
    flow, valid, images = data.batch(rows, cfg.horizon)
    return (torch.from_numpy(flow).to(device) / cfg.flow_scale, torch.from_numpy(valid).to(device),
            torch.from_numpy(images).to(device).float())


def masked_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over the valid (non-padded) steps. Shapes (B,H,2,R,R), valid (B,H)."""
    err = (pred - target).abs().mean(dim=(2, 3, 4))  # (B,H)
    return (err * valid).sum() / valid.sum().clamp(min=1)


def evaluate_tokenizer(model: SkillTokenizer, data: SegmentData, rows: np.ndarray, device: torch.device,
                       batch: int = 128) -> dict[str, float]:
    """Val L1 in working-resolution pixels, the zero/mean-flow baselines, codebook usage."""
    cfg = model.cfg
    sums = {"l1_px": 0.0, "zero_l1_px": 0.0, "mean_l1_px": 0.0}
    count = 0.0
    codes = []
    for s in range(0, len(rows), batch):
        flow, valid, images = to_tensors(data, rows[s : s + batch], cfg, device)
        recon, idx = model(flow, images)
        v = valid.float()
        n = float(v.sum())
        mean = (flow * v[:, :, None, None, None]).sum(1, keepdim=True) / v.sum(1).clamp(min=1)[:, None, None, None, None]
        sums["l1_px"] += float(masked_l1(recon, flow, v)) * n
        sums["zero_l1_px"] += float(masked_l1(torch.zeros_like(flow), flow, v)) * n
        sums["mean_l1_px"] += float(masked_l1(mean.expand_as(flow), flow, v)) * n
        count += n
        codes.append(idx.cpu().numpy())
    out = {k: v / max(count, 1.0) * cfg.flow_scale for k, v in sums.items()}
    used, ppl = perplexity(np.concatenate(codes), cfg.vocab_size)
    out.update({"code_usage": used, "perplexity": ppl})
    return out


def train_tokenizer(
    store_path: Any, out_dir: Path, cfg: TokenizerConfig, *, flow: str | None = None, steps: int = 1000,
    epochs: float | None = None, seed: int = 0, device: str = "auto", resume: bool = False,
    val_fraction: float = 0.1, precision: str = "fp32", eval_every: int | None = None,
    on_log: Callable[[dict[str, Any]], None] | None = None, stop_after: int | None = None,
) -> TokenizerRun:
    out_dir = Path(out_dir)
    if out_dir.exists() and (out_dir / "checkpoint.pt").exists() and not resume:
        raise ConfigError(f"{out_dir} already holds a tokenizer run; pass --resume to continue it or choose --out")
    store = open_store(store_path)
    flow_version = store.resolve_product("flow", flow)
    dev = resolve_device(device)
    data = training_segments(store, flow_version, cfg.resolution, cfg.image_size)  # streamed unless SOFDATA_LOADER=memory
    eps = store.episodes(data.episode_ids)
    train_ids, val_ids = split_episodes(eps, val_fraction, seed)
    train, val = data.subset(set(train_ids)), data.subset(set(val_ids or train_ids))
    if cfg.flow_scale == 1.0:
        # Normalise flow to unit scale: the std of training flow, fixed in the config.
        sample = np.concatenate([f.reshape(-1, 2)[:: max(1, f.size // 20000)] for f in train.flows])
        cfg = replace(cfg, flow_scale=float(max(sample.std(), 1e-3)))
    if resume and (out_dir / "checkpoint.pt").exists():
        from sofdata.runs import load_checkpoint

        cfg = TokenizerConfig.from_dict(load_checkpoint(out_dir, "tokenizer")["config"])
    if epochs is not None:
        steps = max(1, int(round(epochs * len(train) / cfg.batch)))
    torch.manual_seed(seed)
    model = SkillTokenizer(cfg)
    vrows = val_rows(val, seed)

    def loss(net, rows):
        flow_t, valid, images = to_tensors(train, rows, cfg, dev)
        recon, _ = net(flow_t, images)
        value = masked_l1(recon, flow_t, valid.float())
        return value, {"l1_px": value.item() * cfg.flow_scale}

    loss = prefetching(loss, train, lambda rows: train.batch(rows, cfg.horizon), num_samples=len(train),
                       batch=cfg.batch, seed=seed, steps=steps)

    out_dir.mkdir(parents=True, exist_ok=True)
    lineage = {"store": str(store.root), "flow": flow_version,
               "flow_record": store.product_version("flow", flow_version).record,
               "train_episodes": train_ids, "val_episodes": val_ids}
    if is_main_process():
        (out_dir / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "data": lineage}, indent=2))
    loop = LoopConfig(steps=steps, batch=cfg.batch, lr=cfg.lr, weight_decay=cfg.weight_decay,
                      grad_clip=cfg.grad_clip, seed=seed, precision=precision,
                      eval_every=eval_every or max(1, min(250, steps // 4)), ckpt_every=max(50, steps // 10))
    result = train_loop(
        kind="tokenizer", model=model, loss=loss,
        evaluate=lambda m: evaluate_tokenizer(m, val, vrows, dev), num_samples=len(train), loop=loop,
        run_dir=out_dir, device=dev, resume=resume, on_log=on_log, stop_after=stop_after,
        extra_state={"config": cfg.to_dict(), "data": lineage, "seed": seed},
        plot_groups=[("L1 (px at working resolution)", ["train_l1_px", "val_l1_px", "val_zero_l1_px",
                                                        "val_mean_l1_px"]),
                     ("codebook", ["val_code_usage"]), ("perplexity", ["val_perplexity"])],
    )
    report = {"steps": result.step, "seconds": result.seconds, "train_segments": len(train),
              "val_segments": int(len(vrows)), "vocab_size": cfg.vocab_size, **result.final,
              "flow": flow_version, "resumed_from": result.resumed_from}
    if is_main_process():
        write_report(out_dir, report)
    return TokenizerRun(out_dir, result.step, report, model)


def load_tokenizer(run_dir: Path, device: str = "cpu") -> tuple[SkillTokenizer, dict[str, Any]]:
    """A trained tokenizer in eval mode and its checkpoint metadata (config, data lineage)."""
    from sofdata.runs import load_checkpoint

    ckpt = load_checkpoint(run_dir, "tokenizer")
    model = SkillTokenizer(TokenizerConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.to(resolve_device(device)).eval(), ckpt
