"""What every training stage shares around the loop: refusing to overwrite a run, config.json, the
loop itself, report.json (rank 0 writes the files)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from sofdata.errors import ConfigError
from sofdata.train.ddp import is_main_process
from sofdata.train.kernels import kernel_record, training_threads
from sofdata.train.runs import has_checkpoint, write_report
from sofdata.train.trainer import (
    Cadence,
    DataState,
    LoopConfig,
    LoopResult,
    deterministic_here,
    train_loop,
)

LogFn = Callable[[dict[str, Any]], None]


@dataclass
class RunResult:
    run_dir: Path
    report: dict[str, Any]


def check_fresh(out_dir: Path, resume: bool, what: str = "a run") -> None:
    """A finished or running run is never overwritten by accident."""
    if has_checkpoint(out_dir) and not resume:
        raise ConfigError(f"{out_dir} already holds {what}; pass --resume to continue it or choose another --out")


def loop_config(cfg: Any, steps: int, seed: int, precision: str, *, eval_every: int | None = None,
                grad_clip: float | None = None, checkpoint: Cadence | None = None) -> LoopConfig:
    """The loop settings a model config implies: its batch and optimiser, eval ~4x and a checkpoint ~10x a run
    (and at least every 10 minutes), unless ``checkpoint`` says otherwise."""
    extra: dict[str, Any] = {} if grad_clip is None else {"grad_clip": grad_clip}
    checkpoint = checkpoint or Cadence()
    if checkpoint.minutes is not None:
        extra["ckpt_seconds"] = checkpoint.minutes * 60.0
    return LoopConfig(steps=steps, batch=cfg.batch, lr=cfg.lr, weight_decay=cfg.weight_decay, seed=seed,
                      precision=precision, eval_every=eval_every or max(1, min(250, steps // 4)),
                      ckpt_every=checkpoint.steps or max(50, steps // 10), **extra)


def run_training_stage(
    kind: str, out_dir: Path, cfg: Any, model, loss, evaluate, num_samples: int, lineage: dict, *, steps: int,
    seed: int, precision: str, device: torch.device, resume: bool, on_log: LogFn | None, plot_groups: list,
    report_extra: dict | None = None, stop_after: int | None = None, loop: LoopConfig | None = None,
    extra_state: dict | None = None, samples_key: str = "train_samples",
    report_tail: Callable[[LoopResult], dict] | None = None, checkpoint: Cadence | None = None,
    data: DataState | None = None,
) -> RunResult:
    """config.json, the loop, report.json: ``{steps, seconds, <samples_key>, **report_extra, **val metrics,
    **report_tail(loop result)}``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    loop = loop or loop_config(cfg, steps, seed, precision, checkpoint=checkpoint)
    loop.threads = training_threads(loop.threads)
    if is_main_process():  # the kernels and threads decide the floats: a rerun elsewhere is compared on them
        kernels = {**kernel_record(), "threads": loop.threads, "deterministic_algorithms": deterministic_here(device)}
        (out_dir / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "data": lineage,
                                                         "kernels": kernels}, indent=2))
    res = train_loop(kind=kind, model=model, loss=loss, evaluate=evaluate, num_samples=num_samples,
                     loop=loop,
                     run_dir=out_dir, device=device, data=data,
                     resume=resume, extra_state=extra_state or {"config": cfg.to_dict(), "data": lineage},
                     on_log=on_log, stop_after=stop_after, plot_groups=plot_groups)
    report = {"steps": res.step, "seconds": res.seconds, samples_key: num_samples, **(report_extra or {}),
              **res.final, **(report_tail(res) if report_tail else {})}
    if is_main_process():
        write_report(out_dir, report)
    return RunResult(out_dir, report)
