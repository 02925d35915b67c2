"""The training loop shared by every stage: AdamW + cosine, seeded batches, resumable, DDP-ready.

A stage supplies its model, a ``loss(model, rows) -> (loss, metrics)`` over
sample rows, and an ``evaluate(model) -> metrics`` on its validation set; the
loop owns optimisation, logging, checkpoints and resume. Batches are drawn
from a per-step RNG and the torch RNG state is checkpointed, so a resumed run
ends with exactly the weights of an uninterrupted one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sofdata.errors import ConfigError
from sofdata.train import ddp
from sofdata.train.runs import (
    MetricLog,
    cosine_lr,
    has_checkpoint,
    load_checkpoint,
    plot_curves,
    save_checkpoint,
    step_rng,
)

log = logging.getLogger(__name__)

LossFn = Callable[[nn.Module, np.ndarray], tuple[torch.Tensor, dict[str, float]]]
EvalFn = Callable[[nn.Module], dict[str, float]]


@dataclass
class LoopConfig:
    steps: int
    batch: int
    lr: float
    weight_decay: float = 1e-4
    grad_clip: float = 100.0
    seed: int = 0
    log_every: int = 25
    eval_every: int = 100
    ckpt_every: int = 200
    precision: str = "fp32"  # or bf16 (autocast)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {self.steps}")
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError(f"--precision {self.precision!r}: expected fp32 or bf16")


@dataclass
class LoopResult:
    step: int
    seconds: float
    final: dict[str, float] = field(default_factory=dict)
    resumed_from: int | None = None


def train_loop(
    *, kind: str, model: nn.Module, loss: LossFn, evaluate: EvalFn, num_samples: int, loop: LoopConfig,
    run_dir: Path, device: torch.device, extra_state: dict[str, Any], resume: bool = False,
    plot_groups: list[tuple[str, list[str]]] | None = None,
    on_log: Callable[[dict[str, Any]], None] | None = None, stop_after: int | None = None,
) -> LoopResult:
    """Train ``model`` for ``loop.steps`` steps; ``stop_after`` ends early (used to test resume)."""
    if num_samples == 0:
        raise ConfigError(f"{kind}: no training samples")
    world = ddp.setup(device)
    torch.manual_seed(loop.seed)
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=loop.lr, weight_decay=loop.weight_decay)
    warmup = max(1, min(100, loop.steps // 20))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_lr(s, loop.steps, warmup))
    start, resumed_from = 0, None
    if resume and has_checkpoint(run_dir):
        ckpt = load_checkpoint(run_dir, kind)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["torch_rng"])
        start = resumed_from = int(ckpt["step"])
        log.info("resuming %s from step %d", run_dir, start)
    net = ddp.wrap(model, world, device)
    metrics = MetricLog(run_dir, resume_step=start if resumed_from is not None else None) if world.is_main else None

    def checkpoint(step: int) -> None:
        if world.is_main:
            save_checkpoint(run_dir, {
                "kind": kind, "model": ddp.unwrap(net).state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "torch_rng": torch.get_rng_state(), "step": step,
                "loop": loop.__dict__, **extra_state,
            })

    t0 = time.perf_counter()
    running: dict[str, list[float]] = {}
    step = start
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=loop.precision == "bf16")
    end = min(loop.steps, stop_after) if stop_after else loop.steps
    for step in range(start, end):
        net.train()
        rows = step_rng(loop.seed, step).integers(0, num_samples, loop.batch)
        with autocast:
            value, parts = loss(net, ddp.shard(rows, world))
        opt.zero_grad(set_to_none=True)
        value.backward()
        grad_norm = nn.utils.clip_grad_norm_(net.parameters(), loop.grad_clip)
        if not torch.isfinite(grad_norm):
            log.warning("%s step %d: non-finite gradient, step skipped", kind, step)
        else:
            opt.step()
        sched.step()
        for k, v in {"loss": value.item(), **parts}.items():
            running.setdefault(k, []).append(v)
        done = step + 1
        if world.is_main and (done % loop.log_every == 0 or done % loop.eval_every == 0 or done == loop.steps):
            row: dict[str, Any] = {"step": done, "lr": sched.get_last_lr()[0],
                                   "seconds": round(time.perf_counter() - t0, 2)}
            row.update({f"train_{k}": float(np.mean(v)) for k, v in running.items()})
            running = {}
            if done % loop.eval_every == 0 or done == loop.steps:
                model.eval()
                with torch.no_grad(), autocast:
                    row.update({f"val_{k}": v for k, v in evaluate(ddp.unwrap(net)).items()})
            metrics.log(row)
            if on_log:
                on_log(row)
        if done % loop.ckpt_every == 0 or done == end:
            checkpoint(done)
    if world.is_main and plot_groups:
        plot_curves(metrics, plot_groups, run_dir / "curves.png")
    final = {}
    if metrics is not None and metrics.rows:
        final = {k: float(v) for k, v in metrics.rows[-1].items() if k.startswith("val_") and v not in ("", None)}
    ddp.barrier(world)
    return LoopResult(step=end, seconds=time.perf_counter() - t0, final=final, resumed_from=resumed_from)


def perplexity(indices: np.ndarray, vocab: int) -> tuple[float, float]:
    """(fraction of codes used, perplexity of the code histogram)."""
    counts = np.bincount(indices.reshape(-1), minlength=vocab).astype(np.float64)
    p = counts / max(1.0, counts.sum())
    nz = p[p > 0]
    return float((counts > 0).mean()), float(math.exp(-(nz * np.log(nz)).sum()))
