"""The training loop shared by every stage: AdamW + cosine, seeded batches, resumable, DDP-ready.

A stage supplies its model, a ``loss(model, rows) -> (loss, metrics)`` over
sample rows, and an ``evaluate(model) -> metrics`` on its validation set; the
loop owns optimisation, logging, checkpoints and resume. Batches are drawn
from a per-step RNG (or from the stage's own ``data`` iterator, whose
``state_dict()`` is checkpointed), and the torch, numpy and Python RNG states
are checkpointed, so a resumed run ends with exactly the weights of an
uninterrupted one. Checkpoints are written every ``ckpt_every`` steps and at
least every ``ckpt_seconds`` of wall time (default 10 minutes), and at the end.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from sofdata.errors import ConfigError
from sofdata.train import ddp
from sofdata.train.heap import keep_heap
from sofdata.train.kernels import training_threads
from sofdata.train.runs import (
    MetricLog,
    cosine_lr,
    has_checkpoint,
    load_checkpoint,
    plot_curves,
    restore_weights,
    save_checkpoint,
    step_rng,
)

log = logging.getLogger(__name__)

LossFn = Callable[[nn.Module, np.ndarray], tuple[torch.Tensor, dict[str, float]]]
EvalFn = Callable[[nn.Module], dict[str, float]]

CKPT_SECONDS = 600.0  # a checkpoint at least every 10 minutes of training


@runtime_checkable
class DataState(Protocol):
    """A stage's data iterator/sampler whose position survives a resume: the trainer saves its
    ``state_dict()`` in every checkpoint and gives it back with ``load_state_dict`` on resume. If it
    is also an iterator, the trainer draws each step's sample rows from it (``next(data)``)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def rng_state() -> dict[str, Any]:
    """torch (CPU and CUDA), numpy-global and Python ``random`` states, as checkpointable data."""
    np_state = np.random.get_state(legacy=False)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"bit_generator": np_state["bit_generator"],
                  "key": torch.from_numpy(np.asarray(np_state["state"]["key"]).astype(np.int64)),
                  "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                  "gauss": float(np_state["gauss"])},
        "python": _plain(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state({"bit_generator": n["bit_generator"],
                         "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
                         "has_gauss": n["has_gauss"], "gauss": n["gauss"]})
    random.setstate(_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _plain(x: Any) -> Any:
    return [_plain(v) for v in x] if isinstance(x, tuple | list) else x


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


@dataclass(frozen=True)
class Cadence:
    """When to checkpoint: every ``steps`` optimizer steps (None: the stage's default, ~10 per run) and
    at least every ``minutes`` of wall time (None: ``CKPT_SECONDS``)."""

    steps: int | None = None
    minutes: float | None = None

    def __post_init__(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"--checkpoint-every must be >= 1 step, got {self.steps}")
        if self.minutes is not None and not self.minutes > 0:
            raise ConfigError(f"--checkpoint-minutes must be > 0, got {self.minutes}")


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
    ckpt_seconds: float = CKPT_SECONDS  # also checkpoint when this much wall time passed since the last one
    precision: str = "fp32"  # or bf16 (autocast)
    threads: int | None = None  # intra-op threads while training (None: SOFDATA_TRAIN_THREADS or torch's default)

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"training threads must be >= 1, got {self.threads}")
        if self.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {self.steps}")
        if self.batch < 1:
            raise ConfigError(f"batch must be >= 1, got {self.batch}")
        if self.ckpt_every < 1:
            raise ConfigError(f"--checkpoint-every must be >= 1 step, got {self.ckpt_every}")
        if not self.ckpt_seconds > 0:
            raise ConfigError(f"--checkpoint-minutes must be > 0, got {self.ckpt_seconds / 60:g}")
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError(f"--precision {self.precision!r}: expected fp32 or bf16")


@dataclass
class LoopResult:
    step: int
    seconds: float
    final: dict[str, float] = field(default_factory=dict)
    resumed_from: int | None = None


def train_loop(**kwargs: Any) -> LoopResult:
    """Train ``model`` for ``loop.steps`` steps (see ``_train_loop``) on a fixed number of intra-op threads
    (``loop.threads``, resolved by ``kernels.training_threads`` and written back into ``loop``, so the
    checkpoint records it) with torch's deterministic algorithms on where they were measured cheap (on the
    CPU: 1.02x; on a GPU they need cuBLAS settings and cost unmeasured, so they stay off); both are
    restored afterwards."""
    loop: LoopConfig = kwargs["loop"]
    loop.threads = training_threads(loop.threads)
    before_threads, before_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    before_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(loop.threads)
    if deterministic_here(kwargs["device"]):
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        return _train_loop(**kwargs)
    finally:
        torch.set_num_threads(before_threads)
        torch.use_deterministic_algorithms(before_det, warn_only=before_warn)


def deterministic_here(device: torch.device) -> bool:
    """Whether training on ``device`` runs torch's deterministic algorithms (the CPU only)."""
    return torch.device(device).type == "cpu"


def _train_loop(
    *, kind: str, model: nn.Module, loss: LossFn, evaluate: EvalFn, num_samples: int, loop: LoopConfig,
    run_dir: Path, device: torch.device, extra_state: dict[str, Any], resume: bool = False,
    plot_groups: list[tuple[str, list[str]]] | None = None,
    on_log: Callable[[dict[str, Any]], None] | None = None, stop_after: int | None = None,
    data: DataState | None = None,
) -> LoopResult:
    """Train ``model`` for ``loop.steps`` steps; ``stop_after`` ends early (used to test resume).
    ``data``: the stage's resumable sample iterator (see ``DataState``); without one, step ``s`` draws
    ``step_rng(seed, s)`` rows, which needs no state."""
    if num_samples == 0:
        raise ConfigError(f"{kind}: no training samples")
    keep_heap()
    world = ddp.setup(device)
    torch.manual_seed(loop.seed)
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=loop.lr, weight_decay=loop.weight_decay)
    warmup = max(1, min(100, loop.steps // 20))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_lr(s, loop.steps, warmup))
    start, resumed_from = 0, None
    if resume and has_checkpoint(run_dir):
        ckpt = load_checkpoint(run_dir, kind)
        restore_weights(model, ckpt["model"], run_dir)
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        if "rng" in ckpt:
            set_rng_state(ckpt["rng"])
        else:  # checkpoints written before the full RNG state was kept
            torch.set_rng_state(ckpt["torch_rng"])
        if data is not None and ckpt.get("data_state") is not None:
            data.load_state_dict(ckpt["data_state"])
        start = resumed_from = int(ckpt["step"])
        log.info("resuming %s from step %d", run_dir, start)
    net = ddp.wrap(model, world, device)
    metrics = MetricLog(run_dir, resume_step=start if resumed_from is not None else None) if world.is_main else None

    last_save = time.monotonic()

    def checkpoint(step: int) -> None:
        nonlocal last_save
        if world.is_main:
            save_checkpoint(run_dir, {
                "kind": kind, "model": ddp.unwrap(net).state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "torch_rng": torch.get_rng_state(), "rng": rng_state(),
                "data_state": data.state_dict() if data is not None else None, "step": step,
                "loop": loop.__dict__, **extra_state,
            })
        last_save = time.monotonic()

    draw: Iterator[np.ndarray] | None = data if isinstance(data, Iterator) else None

    t0 = time.perf_counter()
    running: dict[str, list[float]] = {}
    step = start
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=loop.precision == "bf16")
    end = min(loop.steps, stop_after) if stop_after else loop.steps
    for step in range(start, end):
        net.train()
        rows = next(draw) if draw is not None else step_rng(loop.seed, step).integers(0, num_samples, loop.batch)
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
        due = time.monotonic() - last_save >= loop.ckpt_seconds  # only rank 0 writes: no collective here
        if done % loop.ckpt_every == 0 or done == end or due:
            checkpoint(done)
    if world.is_main and plot_groups:
        plot_curves(metrics, plot_groups, run_dir / "curves.png")
    final = {}
    if metrics is not None and metrics.rows:
        final = {k: float(v) for k, v in metrics.rows[-1].items() if k.startswith("val_") and v not in ("", None)}
    ddp.barrier(world)
    return LoopResult(step=end, seconds=time.perf_counter() - t0, final=final, resumed_from=resumed_from)


def codebook_warnings(final: dict, loss: str, baseline: str, baseline_name: str, units: str) -> list[str]:
    """What a tokenizer's final validation says is wrong with its tokens, one line each (empty: nothing):
    a codebook that collapsed (the perplexity of whole token sequences below 2: about one skill for every
    segment), or reconstructions no better than the trivial ``baseline`` (zero flow, the copied first frame):
    tokens that carry no information."""
    out = []
    ppl = final.get("val_skill_perplexity")
    if ppl is not None and ppl < 2.0:
        out.append(f"the codebook collapsed: skill perplexity {ppl:.2f} on validation (code perplexity "
                   f"{final.get('val_perplexity', 0):.2f}, {final.get('val_code_usage', 0):.1%} of the codes used), "
                   "so the tokens tell segments apart hardly at all; try another --seed, --codebook or more --steps")
    rec, base = final.get(f"val_{loss}"), final.get(f"val_{baseline}")
    if rec is not None and base is not None and rec >= 0.98 * base:
        out.append(f"the reconstructions are no better than {baseline_name} (val {loss} {rec:.4g} vs {base:.4g} "
                   f"{units}): the tokens carry no motion")
    return out


def perplexity(indices: np.ndarray, vocab: int) -> dict[str, float]:
    """Codebook figures of ``indices`` (segments x tokens): ``code_usage`` (fraction of the codes used),
    ``perplexity`` of the code histogram, and ``skill_perplexity``, the perplexity of whole token sequences
    (1.0: every segment got the same skill, whatever the code histogram says)."""
    counts = np.bincount(indices.reshape(-1), minlength=vocab).astype(np.float64)
    rows = indices.reshape(len(indices), -1)
    seqs = np.unique(rows, axis=0, return_counts=True)[1].astype(np.float64) if len(rows) else np.ones(1)
    return {"code_usage": float((counts > 0).mean()), "perplexity": _perplexity(counts),
            "skill_perplexity": _perplexity(seqs)}


def _perplexity(counts: np.ndarray) -> float:
    p = counts / max(1.0, counts.sum())
    nz = p[p > 0]
    return float(math.exp(-(nz * np.log(nz)).sum()))
