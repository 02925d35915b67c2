"""The paper's pixel ablation: skills learned from next-frame pixels instead of optical flow.

Paper, "Why learn latent skills with optical flow instead of pixels?": in the skill-learning phase the
flow targets ``f_1 .. f_{T-1}`` are replaced by the future frames ``o_2 .. o_T``; everything else is
kept. Here that is the same FSQ autoencoder as ``skills.model`` (same presets, same encoder, decoder
and first-frame conditioning) with 3 colour channels in place of the 2 flow channels: a segment starting
at frame t encodes frames ``t+1 .. t+H`` at the working resolution R (scaled to [-1, 1]) into n tokens
and decodes them back, conditioned on frame t. It reads only the episodes' frames, so it applies to any
source, with or without flow.

``run_tokenize_pixels`` stores the tokens as an ordinary skill version (``target: pixels``, no flow;
its ``starts`` are frame numbers), so ``train-policy`` trains the same skill policy on them; at run time
``decode_frames`` turns predicted tokens into a plan of future frames for an inverse-dynamics model
(``policy.idm``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from sofdata.errors import ConfigError, DamagedDataError, ProductError
from sofdata.skills.model import FlowFrameDecoder, FlowFrameEncoder, SkillTokenizer, TokenizerConfig
from sofdata.skills.segments import SegmentData, split_episodes
from sofdata.skills.tokenize import TokenizeReport, decode_codes
from sofdata.skills.train import TokenizerRun, masked_l1, val_rows
from sofdata.store import Episode, Store, open_store
from sofdata.store.frames import resize_frames, take_padded
from sofdata.store.layout import CODES, SKILLS, STARTS
from sofdata.store.lineage import code_version, config_hash
from sofdata.store.stages import run_episodes
from sofdata.store.writers import writing
from sofdata.train.runs import checkpoint_hash, load_trained, resolve_device
from sofdata.train.stage import check_fresh, loop_config, run_training_stage
from sofdata.train.trainer import Cadence, codebook_warnings, perplexity

log = logging.getLogger(__name__)

KIND = "pixel-tokenizer"  # the checkpoint kind (`sofdata train-pixel-tokenizer`)
TARGET = "pixels"
LEVELS = 127.5  # [-1, 1] <-> 8-bit levels


ENCODER_INPUTS = ("frames", "delta")


class PixelSkillTokenizer(SkillTokenizer):
    """``SkillTokenizer`` over RGB frames: segment (B,H,3,R,R) in [-1, 1] + first frame -> tokens -> frames.

    The decoder's target is always the future frames. What the encoder reads: ``frames`` (default, the
    paper's wording), the future frames themselves; or ``delta``, the future frames minus the first frame
    (it sees both frames, as a latent-action encoder does: LAPA). Measured on the demo data (3 MetaWorld tasks, tiny preset,
    500 steps): with ``frames`` the codebook collapsed to one code (0.1% of the codes used on validation,
    perplexity 1.0): consecutive frames are nearly the same image, and so are their encodings.
    """

    def __init__(self, cfg: TokenizerConfig, encoder_input: str = "frames") -> None:
        super().__init__(cfg)
        if encoder_input not in ENCODER_INPUTS:
            raise ConfigError(f"pixel encoder input {encoder_input!r}: expected one of {', '.join(ENCODER_INPUTS)}")
        self.encoder_input = encoder_input
        self.frame_encoder = FlowFrameEncoder(cfg.resolution, cfg.conv_width, cfg.enc_dim, channels=3)
        self.frame_decoder = FlowFrameDecoder(cfg.resolution, cfg.conv_width, cfg.dec_dim, channels=3)

    def encoder_in(self, frames: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """What the encoder reads of a segment (B,H,3,R,R) with first frame ``image`` (B,3,S,S) uint8-range."""
        if self.encoder_input == "frames":
            return frames
        r = self.cfg.resolution
        first = F.interpolate(image.float() / LEVELS - 1.0, size=(r, r), mode="area")
        return frames - first[:, None]

    def encode_segment(self, frames: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode(self.encoder_in(frames, image))

    def forward(self, frames: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        codes, indices = self.encode_segment(frames, image)
        return self.decode(codes, image), indices


def to_unit(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8-range frames -> float in [-1, 1]."""
    x = torch.as_tensor(np.asarray(frames) if isinstance(frames, np.ndarray) else frames)
    return x.float() / LEVELS - 1.0


def to_uint8(x: torch.Tensor) -> np.ndarray:
    return ((x.clamp(-1, 1) + 1.0) * LEVELS).round().to(torch.uint8).cpu().numpy()


def load_frame_segments(store: Store, resolution: int, image_size: int, *,
                        episodes: list[str] | None = None) -> SegmentData:
    """Every episode's future frames at RxR (``flows``: frames 1..T-1, uint8) and the frame each segment
    starts at, at ``image_size`` (``images``: frames 0..T-2); one sample per start frame."""
    ids, tasks, langs, futures, images, samples = [], [], [], [], [], []
    for ep in store.episodes(episodes):
        if ep.num_frames < 2:
            continue
        try:
            frames = ep.frames()
        except DamagedDataError as err:  # one line, and train on the others
            log.warning("%s: left out of training", err)
            continue
        pos = len(ids)
        ids.append(ep.id)
        tasks.append(ep.task or ep.language)
        langs.append(ep.language)
        futures.append(np.ascontiguousarray(resize_frames(frames, resolution)[1:]))
        images.append(np.ascontiguousarray(resize_frames(frames, image_size)[:-1]))
        samples.append(np.stack([np.full(len(frames) - 1, pos), np.arange(len(frames) - 1)], 1))
    if not ids:
        raise ProductError(f"{store.root} has no readable episode of two or more frames")
    return SegmentData(ids, tasks, langs, futures, images, np.concatenate(samples).astype(np.int64))


def to_tensors(data: SegmentData, rows: np.ndarray, cfg: TokenizerConfig, device: torch.device):
    frames, valid, images = data.batch(rows, cfg.horizon)  # frames (B,H,3,R,R) uint8
    return to_unit(frames).to(device), torch.from_numpy(valid).to(device), torch.from_numpy(images).to(device).float()


def evaluate_pixel_tokenizer(model: PixelSkillTokenizer, data: SegmentData, rows: np.ndarray, device: torch.device,
                             batch: int = 128) -> dict[str, float]:
    """Val L1 in 8-bit levels, against the copy-the-first-frame baseline; codebook usage."""
    cfg = model.cfg
    sums, count, codes = {"l1": 0.0, "copy_l1": 0.0}, 0.0, []
    for s in range(0, len(rows), batch):
        target, valid, images = to_tensors(data, rows[s : s + batch], cfg, device)
        recon, idx = model(target, images)
        v = valid.float()
        n = float(v.sum())
        first = F.interpolate(images / LEVELS - 1.0, size=(cfg.resolution, cfg.resolution), mode="area")
        sums["l1"] += float(masked_l1(recon, target, v)) * n
        sums["copy_l1"] += float(masked_l1(first[:, None].expand_as(target), target, v)) * n
        count += n
        codes.append(idx.cpu().numpy())
    out = {k: v / max(count, 1.0) * LEVELS for k, v in sums.items()}
    out.update(perplexity(np.concatenate(codes), cfg.vocab_size))
    return out


def train_pixel_tokenizer(
    store_path: Any, out_dir: Path, cfg: TokenizerConfig, *, steps: int = 1000, seed: int = 0, device: str = "auto",
    resume: bool = False, val_fraction: float = 0.1, precision: str = "fp32", encoder_input: str = "frames",
    on_log: Callable[[dict[str, Any]], None] | None = None, checkpoint: Cadence | None = None,
) -> TokenizerRun:
    """Fit the FSQ autoencoder on next-frame pixel segments of every episode of a store (no flow needed)."""
    out_dir = Path(out_dir)
    check_fresh(out_dir, resume, "a pixel tokenizer run")
    store = open_store(store_path)
    dev = resolve_device(device)
    data = load_frame_segments(store, cfg.resolution, cfg.image_size)
    train_ids, val_ids = split_episodes(store.episodes(data.episode_ids), val_fraction, seed)
    train, val = data.subset(set(train_ids)), data.subset(set(val_ids or train_ids))
    torch.manual_seed(seed)
    model = PixelSkillTokenizer(cfg, encoder_input)
    vrows = val_rows(val, seed)

    def loss(net, rows):
        target, valid, images = to_tensors(train, rows, cfg, dev)
        recon, _ = net(target, images)
        value = masked_l1(recon, target, valid.float())
        return value, {"l1": value.item() * LEVELS}

    lineage = {"store": str(store.root), "target": TARGET, "encoder_input": encoder_input, "train_episodes": train_ids, "val_episodes": val_ids}
    run = run_training_stage(
        KIND, out_dir, cfg, model, loss, lambda m: evaluate_pixel_tokenizer(m, val, vrows, dev), len(train), lineage,
        steps=steps, seed=seed, precision=precision, device=dev, resume=resume, on_log=on_log,
        loop=loop_config(cfg, steps, seed, precision, grad_clip=cfg.grad_clip, checkpoint=checkpoint),
        extra_state={"config": cfg.to_dict(), "data": lineage, "seed": seed}, samples_key="train_segments",
        report_extra={"val_segments": len(vrows), "vocab_size": cfg.vocab_size, "target": TARGET,
                      "encoder_input": encoder_input},
        report_tail=lambda res: {"warnings": codebook_warnings(
            res.final, "l1", "copy_l1", "the copied first frame", "levels")},
        plot_groups=[("L1 (8-bit levels at working resolution)", ["train_l1", "val_l1", "val_copy_l1"]),
                     ("codebook", ["val_code_usage"]), ("perplexity", ["val_perplexity"])],
    )
    return TokenizerRun(out_dir, run.report["steps"], run.report, model)


def is_pixel_tokenizer(run_dir: Path) -> bool:
    """Does ``run_dir`` hold a pixel tokenizer (rather than a flow one)? False when it holds no checkpoint."""
    from sofdata.train.runs import CHECKPOINT

    path = Path(run_dir)
    path = path if path.suffix == ".pt" else path / CHECKPOINT
    if not path.is_file():
        return False
    try:
        return torch.load(path, map_location="cpu", weights_only=True).get("kind") == KIND
    except Exception:  # noqa: BLE001 -- not readable: the caller's own loader reports it
        return False


def load_pixel_tokenizer(run_dir: Path, device: str = "cpu") -> tuple[PixelSkillTokenizer, dict[str, Any]]:
    return load_trained(run_dir, KIND, lambda c: PixelSkillTokenizer(TokenizerConfig.from_dict(c["config"]),
                                                                  c["data"].get("encoder_input", "frames")), device)


@torch.no_grad()
def reconstruct_frames(model: PixelSkillTokenizer, frames: np.ndarray, starts: np.ndarray,
                       batch: int = 128) -> np.ndarray:
    """(S,H,R,R,3) uint8: the tokenizer's reconstruction of the future frames of the segments of one
    episode's ``frames`` (T,h,w,3) starting at ``starts``, each conditioned on its start frame."""
    cfg = model.cfg
    dev = next(model.parameters()).device
    small = resize_frames(frames, cfg.resolution)
    cond = resize_frames(frames, cfg.image_size)
    out = np.empty((len(starts), cfg.horizon, cfg.resolution, cfg.resolution, 3), np.uint8)
    for s in range(0, len(starts), batch):
        chunk = starts[s : s + batch]
        seg = np.stack([take_padded(small[1:], int(t), cfg.horizon)[0] for t in chunk]).transpose(0, 1, 4, 2, 3)
        img = torch.from_numpy(np.ascontiguousarray(cond[chunk].transpose(0, 3, 1, 2))).float().to(dev)
        recon, _ = model(to_unit(np.ascontiguousarray(seg)).to(dev), img)
        out[s : s + batch] = to_uint8(recon.permute(0, 1, 3, 4, 2))
    return out


@torch.no_grad()
def decode_frames(model: PixelSkillTokenizer, codes: np.ndarray | torch.Tensor, first_frames: np.ndarray,
                  device: torch.device | None = None) -> np.ndarray:
    """Tokens (B,n) + first frames (B,h,w,3) uint8 -> predicted future frames (B,H,R,R,3) uint8."""
    return to_uint8(decode_codes(model, codes, first_frames, device).permute(0, 1, 3, 4, 2))


@torch.no_grad()
def encode_frames(model: PixelSkillTokenizer, ep: Episode, stride: int, device: torch.device,
                  batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(codes (S,n) int16, starts (S,) int32 frame numbers) for segments starting every ``stride`` frames."""
    cfg = model.cfg
    frames = ep.frames()
    small = resize_frames(frames, cfg.resolution)[1:]
    cond = resize_frames(frames, cfg.image_size)
    starts = np.arange(0, len(small), stride, dtype=np.int32)
    codes = []
    for s in range(0, len(starts), batch):
        chunk = starts[s : s + batch]
        seg = np.stack([take_padded(small, int(t), cfg.horizon)[0] for t in chunk])
        img = torch.from_numpy(np.ascontiguousarray(cond[chunk].transpose(0, 3, 1, 2))).float().to(device)
        _, idx = model.encode_segment(to_unit(np.ascontiguousarray(seg.transpose(0, 1, 4, 2, 3))).to(device), img)
        codes.append(idx.cpu().numpy().astype(np.int16))
    return (np.concatenate(codes) if codes else np.zeros((0, cfg.num_tokens), np.int16)), starts


def _current(ep: Episode, version: str, chash: str) -> bool:
    lineage = ep.product_lineage(SKILLS, version)
    return (lineage is not None and lineage.get("config_hash") == chash
            and lineage.get("episode_committed_at") == ep.meta.get("committed_at"))


def run_tokenize_pixels(
    store_path: Any, tokenizer_dir: Path, *, stride: int = 1, name: str | None = None, device: str = "auto",
    episodes: list[str] | None = None, overwrite: bool = False, dry_run: bool = False,
    on_plan: Callable[[str, int, int], None] | None = None, on_episode: Callable[[str, str | None], None] | None = None,
) -> TokenizeReport:
    """``sofdata tokenize`` for a pixel tokenizer: a skill version ``px-<checkpoint hash>`` over every
    episode of two or more frames, incremental (an episode is redone when it or the tokenizer changed)."""
    store = open_store(store_path)
    model, ckpt = load_pixel_tokenizer(tokenizer_dir, device)
    dev = next(model.parameters()).device
    sha = checkpoint_hash(tokenizer_dir)
    version = name or f"px-{sha[:8]}" + (f"-s{stride}" if stride != 1 else "")
    identity = {"tokenizer_sha256": sha, "target": TARGET, "stride": stride}
    chash = config_hash(identity)
    unreadable: list[str] = []
    eps = [ep for ep in store.episodes(episodes, errors=unreadable) if ep.num_frames >= 2]
    todo = [ep for ep in eps if overwrite or not _current(ep, version, chash)]
    report = TokenizeReport(version, skipped=[e.id for e in eps if e not in todo], errors=unreadable)
    if on_plan:
        on_plan(version, len(todo), len(eps))
    if dry_run:
        report.computed = [e.id for e in todo]
        return report
    existed = any(v.name == version for v in store.product_versions(SKILLS))
    store.register_product(SKILLS, version, {
        **identity, "flow": None, "config_hash": chash, "tokenizer": str(Path(tokenizer_dir).resolve()),
        "tokenizer_config": ckpt["config"], "num_tokens": model.cfg.num_tokens, "vocab_size": model.cfg.vocab_size,
        "horizon": model.cfg.horizon, "created_at": time.time(), "code_version": code_version(),
    })
    store.clean_staging()
    t0 = time.perf_counter()

    def encode(ep: Episode) -> int:
        codes, starts = encode_frames(model, ep, stride, dev)
        with store.product_writer(ep.id, SKILLS, version) as w:
            w.write(CODES, codes)
            w.write(STARTS, starts)
            w.commit({"kind": SKILLS, "version": version, "config_hash": chash, **identity, "flow": None,
                      "flow_committed_at": None, "episode_committed_at": ep.meta.get("committed_at"),
                      "code_version": code_version()}, overwrite=True)
        return len(codes)

    with writing(store, "tokenize"):
        report.segments += run_episodes(todo, encode, report, on_episode)
    report.seconds = time.perf_counter() - t0
    if not existed and not report.computed and not report.skipped:
        store.unregister_product(SKILLS, version)
    return report
