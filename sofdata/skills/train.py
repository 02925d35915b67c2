"""`sofdata train-tokenizer`: fit the FSQ skill autoencoder on a store's flow version."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.skills.model import SkillTokenizer, TokenizerConfig
from sofdata.skills.sampler import prefetching, training_segments
from sofdata.skills.segments import SegmentData, split_episodes
from sofdata.store import open_store
from sofdata.train.embodiment import record as embodiment_record
from sofdata.train.embodiment import select_embodiment
from sofdata.train.runs import has_checkpoint, load_checkpoint, load_trained, resolve_device
from sofdata.train.stage import check_fresh, loop_config, run_training_stage
from sofdata.train.trainer import Cadence, codebook_warnings, perplexity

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
    return batch_tensors(data.batch(rows, cfg.horizon), cfg, device)


def batch_tensors(batch: tuple[np.ndarray, np.ndarray, np.ndarray], cfg: TokenizerConfig, device: torch.device):
    """A ``SegmentData.batch`` as model inputs: flow / flow_scale, valid, first frames as float."""
    flow, valid, images = batch
    return (torch.from_numpy(flow).to(device) / cfg.flow_scale, torch.from_numpy(valid).to(device),
            torch.from_numpy(images).to(device).float())


def masked_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over the valid (non-padded) steps. Shapes (B,H,2,R,R), valid (B,H)."""
    err = (pred - target).abs().mean(dim=(2, 3, 4))  # (B,H)
    return (err * valid).sum() / valid.sum().clamp(min=1)


def pixel_weights(target: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor | None:
    """(B,H,1,R,R) loss weights 1 + w |flow| / mean|flow| (None when ``cfg.moving_weight`` is 0);
    ``target`` is normalised flow (B,H,2,R,R)."""
    if cfg.moving_weight <= 0 or cfg.flow_mean_abs <= 0:
        return None
    mag = target.norm(dim=2, keepdim=True) * cfg.flow_scale
    return 1.0 + cfg.moving_weight * mag / cfg.flow_mean_abs


def weighted_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """The training loss: masked L1, with the moving-pixel weights of ``cfg`` (normalised to mean 1 per batch)."""
    w = pixel_weights(target, cfg)
    if w is None:
        return masked_l1(pred, target, valid)
    err = ((pred - target).abs() * w).mean(dim=(2, 3, 4)) / w.mean()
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
    out.update(perplexity(np.concatenate(codes), cfg.vocab_size))
    return out


def check_horizon(store: Any, flow_version: str, horizon: int) -> None:
    """Refuse, before loading anything, a skill block longer than every episode's flow."""
    lengths = [len(ep.flow_index(flow_version)) for ep in store.episodes() if ep.has_product("flow", flow_version)]
    if lengths and horizon > max(lengths):
        raise ConfigError(f"--horizon {horizon} is longer than every episode's flow (the longest has {max(lengths)} "
                          f"flow steps in {flow_version!r}); choose --horizon <= {max(lengths)}")


def train_tokenizer(
    store_path: Any, out_dir: Path, cfg: TokenizerConfig, *, flow: str | None = None, steps: int = 1000,
    epochs: float | None = None, seed: int = 0, device: str = "auto", resume: bool = False,
    val_fraction: float = 0.1, precision: str = "fp32", eval_every: int | None = None,
    on_log: Callable[[dict[str, Any]], None] | None = None, stop_after: int | None = None,
    checkpoint: Cadence | None = None, embodiment: str | list[str] | None = None,
) -> TokenizerRun:
    """The FSQ skill autoencoder on the store's flow segments (``embodiment``: of these arms' episodes only; by
    default every arm's, the one skill space of several embodiments, see ``train.embodiment``)."""
    out_dir = Path(out_dir)
    check_fresh(out_dir, resume, "a tokenizer run")
    store = open_store(store_path)
    flow_version = store.resolve_product("flow", flow)
    dev = resolve_device(device)
    check_horizon(store, flow_version, cfg.horizon)
    data = training_segments(store, flow_version, cfg.resolution, cfg.image_size)  # streamed unless SOFDATA_LOADER=memory
    eps = store.episodes(data.episode_ids)
    if embodiment is not None:
        eps = select_embodiment(eps, embodiment, what="the tokenizer", actions=False, where=str(store.root))
        data = data.subset({ep.id for ep in eps})
    train_ids, val_ids = split_episodes(eps, val_fraction, seed)
    train, val = data.subset(set(train_ids)), data.subset(set(val_ids or train_ids))
    if cfg.flow_scale == 1.0:
        # Normalise flow to unit scale: the std of training flow, fixed in the config.
        sample = np.concatenate([f.reshape(-1, 2)[:: max(1, f.size // 20000)] for f in train.flows])
        cfg = replace(cfg, flow_scale=float(max(sample.std(), 1e-3)))
    if cfg.moving_weight > 0 and cfg.flow_mean_abs <= 0:
        sample = np.concatenate([f.reshape(-1, 2)[:: max(1, f.size // 20000)] for f in train.flows])
        cfg = replace(cfg, flow_mean_abs=float(max(np.linalg.norm(sample, axis=1).mean(), 1e-6)))
    if resume and has_checkpoint(out_dir):
        cfg = TokenizerConfig.from_dict(load_checkpoint(out_dir, "tokenizer")["config"])
    if epochs is not None:
        steps = max(1, int(round(epochs * len(train) / cfg.batch)))
    torch.manual_seed(seed)
    model = SkillTokenizer(cfg)
    vrows = val_rows(val, seed)

    batch = prefetching(lambda rows: train.batch(rows, cfg.horizon), train, num_samples=len(train),
                        batch=cfg.batch, seed=seed, steps=steps)

    def loss(net, rows):
        flow_t, valid, images = batch_tensors(batch(rows), cfg, dev)
        recon, _ = net(flow_t, images)
        value = weighted_l1(recon, flow_t, valid.float(), cfg)
        return value, {"l1_px": masked_l1(recon.detach(), flow_t, valid.float()).item() * cfg.flow_scale}

    lineage = {"store": str(store.root), "flow": flow_version,
               "flow_record": store.product_version("flow", flow_version).record,
               "embodiment": embodiment_record(eps), "train_episodes": train_ids, "val_episodes": val_ids}
    run = run_training_stage(
        "tokenizer", out_dir, cfg, model, loss, lambda m: evaluate_tokenizer(m, val, vrows, dev), len(train), lineage,
        steps=steps, seed=seed, precision=precision, device=dev, resume=resume, on_log=on_log, stop_after=stop_after,
        loop=loop_config(cfg, steps, seed, precision, eval_every=eval_every, grad_clip=cfg.grad_clip,
                         checkpoint=checkpoint),
        extra_state={"config": cfg.to_dict(), "data": lineage, "seed": seed}, samples_key="train_segments",
        report_extra={"val_segments": int(len(vrows)), "vocab_size": cfg.vocab_size},
        report_tail=lambda res: {"flow": flow_version, "resumed_from": res.resumed_from,
                                 "warnings": codebook_warnings(res.final, "l1_px", "zero_l1_px", "zero flow", "px")},
        plot_groups=[("L1 (px at working resolution)", ["train_l1_px", "val_l1_px", "val_zero_l1_px",
                                                        "val_mean_l1_px"]),
                     ("codebook", ["val_code_usage"]), ("perplexity", ["val_perplexity"])],
    )
    return TokenizerRun(out_dir, run.report["steps"], run.report, model)


def load_tokenizer(run_dir: Path, device: str = "cpu") -> tuple[SkillTokenizer, dict[str, Any]]:
    """A trained tokenizer in eval mode and its checkpoint metadata (config, data lineage)."""
    return load_trained(run_dir, "tokenizer", lambda c: SkillTokenizer(TokenizerConfig.from_dict(c["config"])), device)
