"""`sofdata tokenize`: encode every episode's flow into skill tokens, stored as a skill version.

Also the decoding side used by the policy stage: tokens (+ first frame) back
to a flow plan.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.skills.model import SkillTokenizer
from sofdata.skills.segments import resize_flow
from sofdata.skills.train import load_tokenizer
from sofdata.store import Episode, Store, open_store
from sofdata.store.frames import resize_frames
from sofdata.store.layout import CODES, FLOW, SKILLS, STARTS
from sofdata.store.lineage import code_version, config_hash, is_current, upstream
from sofdata.store.stages import StageReport, run_episodes
from sofdata.store.writers import writing
from sofdata.train.runs import checkpoint_hash


@dataclass
class TokenizeReport(StageReport):
    segments: int = 0


def segment_batch(flow: np.ndarray, images: np.ndarray, starts: np.ndarray, horizon: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Padded segments (B,H,2,R,R) starting at ``starts`` and their first frames (B,3,S,S)."""
    idx = np.minimum(starts[:, None] + np.arange(horizon)[None], len(flow) - 1)
    return flow[idx].transpose(0, 1, 4, 2, 3), images[starts].transpose(0, 3, 1, 2)


@torch.no_grad()
def encode_episode(model: SkillTokenizer, ep: Episode, flow_version: str, stride: int, device: torch.device,
                   batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(codes (S,n) int16, starts (S,) int32) for segments starting every ``stride`` flow steps."""
    cfg = model.cfg
    flow = resize_flow(ep.flow(flow_version), cfg.resolution) / cfg.flow_scale
    index = ep.flow_index(flow_version)
    images = ep.frames(size=cfg.image_size)[index[:, 0]]
    starts = np.arange(0, len(flow), stride, dtype=np.int32)
    codes = []
    for s in range(0, len(starts), batch):
        f, im = segment_batch(flow, images, starts[s : s + batch], cfg.horizon)
        _, idx = model.encode(torch.from_numpy(np.ascontiguousarray(f)).float().to(device))
        codes.append(idx.cpu().numpy().astype(np.int16))
    return np.concatenate(codes), starts


@torch.no_grad()
def decode_codes(model, codes: np.ndarray | torch.Tensor, first_frames: np.ndarray,
                 device: torch.device | None = None, steps: int | None = None) -> torch.Tensor:
    """A tokenizer's decoding of tokens (B,n) given the first frames (B,h,w,3) uint8, resized to its
    ``image_size``: its raw output (B,H,C,R,R). Shared by the flow and the pixel tokenizers. ``codes`` may
    instead be a distribution over the vocabulary per token (B,n,V) float (``expected`` decoding): the
    expected code of each is decoded. ``steps`` (flow tokenizer): only the first ``steps`` of the H, as they
    are in the whole plan."""
    device = device or next(model.parameters()).device
    images = resize_frames(np.asarray(first_frames), model.cfg.image_size).transpose(0, 3, 1, 2)
    images = torch.from_numpy(np.ascontiguousarray(images)).float().to(device)
    codes = torch.as_tensor(codes, device=device)
    emb = model.codes_from_probs(codes.float()) if codes.ndim == 3 else model.codes_from_indices(codes.long())
    return model.decode(emb, images, steps)


@torch.no_grad()
def decode_plan(model: SkillTokenizer, codes: np.ndarray | torch.Tensor, first_frames: np.ndarray,
                device: torch.device | None = None, steps: int | None = None) -> np.ndarray:
    """Tokens (B,n) (or per-token code distributions (B,n,V), see ``decode_codes``) + first frames (B,h,w,3)
    uint8 -> flow plan (B,H,R,R,2) in working-res pixels (``steps``: its first ``steps`` steps only,
    (B,steps,R,R,2), the same values as in the whole plan)."""
    flow = decode_codes(model, codes, first_frames, device, steps)
    return (flow * model.cfg.flow_scale).permute(0, 1, 3, 4, 2).cpu().numpy()


def default_version(ckpt_sha: str, stride: int) -> str:
    return f"fsq-{ckpt_sha[:8]}" + (f"-s{stride}" if stride != 1 else "")


def run_tokenize(
    store_path: Any, tokenizer_dir: Path, *, stride: int = 1, name: str | None = None, device: str = "auto",
    episodes: list[str] | None = None, overwrite: bool = False, dry_run: bool = False,
    on_plan: Callable[[str, int, int], None] | None = None, on_episode: Callable[[str, str | None], None] | None = None,
) -> TokenizeReport:
    if stride < 1:
        raise ConfigError(f"--stride must be >= 1, got {stride}")
    from sofdata.skills.pixels import is_pixel_tokenizer, run_tokenize_pixels

    if is_pixel_tokenizer(tokenizer_dir):  # the pixel ablation: tokens of next-frame pixels, no flow
        return run_tokenize_pixels(store_path, tokenizer_dir, stride=stride, name=name, device=device,
                                   episodes=episodes, overwrite=overwrite, dry_run=dry_run, on_plan=on_plan,
                                   on_episode=on_episode)
    store: Store = open_store(store_path)
    model, ckpt = load_tokenizer(tokenizer_dir, device)
    dev = next(model.parameters()).device
    flow_version = ckpt["data"]["flow"]
    store.resolve_product(FLOW, flow_version)
    sha = checkpoint_hash(tokenizer_dir)
    version = name or default_version(sha, stride)
    identity = {"tokenizer_sha256": sha, "flow": flow_version, "stride": stride}
    chash = config_hash(identity)
    unreadable: list[str] = []
    eps = [ep for ep in store.episodes(episodes, errors=unreadable) if ep.has_product(FLOW, flow_version)]
    todo = [ep for ep in eps if overwrite or not is_current(ep, SKILLS, version, chash)]
    report = TokenizeReport(version, skipped=[e.id for e in eps if e not in todo], errors=unreadable)
    if on_plan:
        on_plan(version, len(todo), len(eps))
    for msg in unreadable if on_episode else []:  # episodes whose metadata cannot be read: one line each
        on_episode(msg.split(":", 1)[0].removeprefix("episode "), msg)
    if dry_run:
        report.computed = [e.id for e in todo]
        return report
    existed = any(v.name == version for v in store.product_versions(SKILLS))
    store.register_product(SKILLS, version, {
        **identity, "config_hash": chash, "tokenizer": str(Path(tokenizer_dir).resolve()),
        "tokenizer_config": ckpt["config"], "num_tokens": model.cfg.num_tokens,
        "vocab_size": model.cfg.vocab_size, "horizon": model.cfg.horizon, "created_at": time.time(),
        "code_version": code_version(),
    })
    store.clean_staging()
    t0 = time.perf_counter()

    def encode(ep: Episode) -> int:
        codes, starts = encode_episode(model, ep, flow_version, stride, dev)
        with store.product_writer(ep.id, SKILLS, version) as w:
            w.write(CODES, codes)
            w.write(STARTS, starts)
            w.commit({"kind": SKILLS, "version": version, "config_hash": chash, **identity,
                      **upstream(ep, SKILLS, flow_version),
                      "code_version": code_version()}, overwrite=True)
        return len(codes)

    with writing(store, "tokenize"):  # says so when another process writes to the store too
        report.segments += run_episodes(todo, encode, report, on_episode)
    report.seconds = time.perf_counter() - t0
    if not existed and not report.computed and not report.skipped:
        store.unregister_product(SKILLS, version)  # a run that committed nothing registers no version
    return report
