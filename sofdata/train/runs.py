"""Run directories shared by the training stages: checkpoints, metric logs, curve plots.

A run directory holds ``checkpoint.pt`` (``CHECKPOINT``) (latest state, written atomically),
``metrics.csv`` (one row per logged step), ``curves.png`` and ``report.json``
(final figures). Checkpoints carry their config so a run rebuilds itself, and
are read with ``torch.load(..., weights_only=True)``: they are plain data.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.store.lineage import sha256_file

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.csv"
CURVES = "curves.png"
REPORT = "report.json"


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise ConfigError(f"--device {device!r}: {err}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available here; use --device cpu")
    return dev


def save_checkpoint(run_dir: Path, payload: dict[str, Any]) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CHECKPOINT
    tmp = run_dir / f".{CHECKPOINT}.{os.getpid()}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def has_checkpoint(run_dir: Path) -> bool:
    return (Path(run_dir) / CHECKPOINT).exists()


def load_checkpoint(run_dir: Path, kind: str) -> dict[str, Any]:
    """Load ``RUN_DIR/checkpoint.pt`` (or a .pt file) and check it is a ``kind`` checkpoint."""
    run_dir = Path(run_dir)
    path = run_dir if run_dir.suffix == ".pt" else run_dir / CHECKPOINT
    if not path.is_file():
        raise ConfigError(f"no checkpoint at {path}; train it first (sofdata train-{kind} --out {run_dir})")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any failure means the file is not one of ours
        raise ConfigError(f"{path}: not a readable checkpoint ({str(err).splitlines()[0]})") from err
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        found = ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ConfigError(f"{path}: expected a {kind} checkpoint, found {found!r}")
    return ckpt


def load_trained(run_dir: Path, kind: str, build: Callable[[dict[str, Any]], torch.nn.Module],
                 device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """A trained ``kind`` model in eval mode on ``device`` and its checkpoint: ``build(ckpt)`` makes the
    model from the checkpoint's config and data, then its weights are restored (one-line errors)."""
    ckpt = load_checkpoint(run_dir, kind)
    model = build(ckpt)
    restore_weights(model, ckpt["model"], Path(run_dir))
    return model.to(resolve_device(device)).eval(), ckpt


def restore_weights(model: torch.nn.Module, state: Any, path: Path) -> None:
    """``model.load_state_dict(state)``, or one ConfigError naming the checkpoint and the first mismatch
    (a missing or extra tensor, a wrong shape) instead of torch's multi-line report."""
    path = Path(path)
    path = path if path.suffix == ".pt" else path / CHECKPOINT
    if not isinstance(state, dict):
        raise ConfigError(f"{path}: checkpoint holds no weights (model is {type(state).__name__})")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    bad = [k for k in own if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)]
    if missing or extra or bad:
        what = (f"tensor {bad[0]!r} has shape {tuple(getattr(state[bad[0]], 'shape', ()))}, the model expects "
                f"{tuple(own[bad[0]].shape)}" if bad else
                f"tensor {missing[0]!r} is missing" if missing else f"unexpected tensor {extra[0]!r}")
        n = len(missing) + len(extra) + len(bad)
        raise ConfigError(f"{path}: weights do not fit the model its config describes: {what}"
                          + (f" (and {n - 1} more)" if n > 1 else ""))
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise ConfigError(f"{path}: weights do not fit the model: {str(err).strip().splitlines()[-1]}") from err


def checkpoint_hash(run_dir: Path) -> str:
    run_dir = Path(run_dir)
    return sha256_file(run_dir if run_dir.suffix == ".pt" else run_dir / CHECKPOINT)


class MetricLog:
    """Append-only CSV of metric rows; survives resume (rows past the resume step are dropped)."""

    def __init__(self, run_dir: Path, resume_step: int | None = None) -> None:
        self.path = Path(run_dir) / METRICS
        self.rows: list[dict[str, Any]] = []
        if resume_step is not None and self.path.exists():
            with open(self.path) as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        elif self.path.exists():
            self.path.unlink()

    def log(self, row: dict[str, Any]) -> None:
        self.rows.append({k: v for k, v in row.items()})
        self._write()

    def _write(self) -> None:
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)

    def series(self, key: str) -> tuple[list[int], list[float]]:
        xs, ys = [], []
        for r in self.rows:
            v = r.get(key)
            if v not in (None, ""):
                xs.append(int(r["step"]))
                ys.append(float(v))
        return xs, ys


def plot_curves(log: MetricLog, groups: Iterable[tuple[str, list[str]]], out: Path) -> Path:
    """One subplot per (title, metric keys) group, against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(groups)
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.4), squeeze=False)
    for ax, (title, keys) in zip(axes[0], groups):
        for key in keys:
            xs, ys = log.series(key)
            if xs:
                ax.plot(xs, ys, label=key, marker="." if len(xs) < 30 else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_report(run_dir: Path, report: dict[str, Any]) -> Path:
    path = Path(run_dir) / REPORT
    path.write_text(json.dumps(report, indent=2, default=float))
    return path


def cosine_lr(step: int, total: int, warmup: int, floor: float = 0.1) -> float:
    """Multiplier: linear warm-up, then cosine from 1 down to ``floor``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The sampler RNG of one step: a resumed run draws exactly the batches of an uninterrupted one."""
    return np.random.default_rng([seed, step])
