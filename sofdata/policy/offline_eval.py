"""Offline decomposition of the SOF chain: which link loses the action information, and by how much.

Flow2Action is fed, on held-out action-labeled episodes (those held out from
Flow2Action and from the skill policy unless told otherwise), three kinds of flow plan and scored against
the true actions:

(a) the estimated flow stored in the store (the ceiling of the chain),
(b) the tokenizer's reconstruction of that flow (what quantisation keeps),
(c) the flow decoded from the skill policy's predicted tokens (what runs in closed loop),

beside the BC baseline and the zero action on the same frames. The flow
signal figures say whether the flow itself carries the motion: magnitude
percentiles on moving vs static pixels and the fraction of pixels above the
estimator's noise floor, at the stored and at the tokenizer's resolution.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from sofdata.errors import ConfigError, ProductError
from sofdata.policy.skill_gpt import plan_tokens
from sofdata.skills.segments import resize_flow
from sofdata.store import Episode, Store, open_store
from sofdata.store.frames import resize_frames, take_padded

log = logging.getLogger(__name__)

PERCENTILES = (50, 90, 99)
MOVING_DIFF = 6.0  # grey levels: a pixel whose brightness changes by more is "moving"
STATIC_DIFF = 0.5  # at most this change: "static"
FLOOR_SHIFT = 0.5  # px: the known sub-pixel translation used to measure the estimator's error


# --- flow signal -------------------------------------------------------------------------------

def _grey(frames: np.ndarray) -> np.ndarray:
    return np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]).astype(np.float32)


def motion_masks(frames_a: np.ndarray, frames_b: np.ndarray, moving_diff: float = MOVING_DIFF,
                 static_diff: float = STATIC_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """(moving, static) boolean masks (B,H,W) from the brightness change between the two frames of each pair.

    A moving pixel changes by more than ``moving_diff`` grey levels; a static one by at most
    ``static_diff`` and has no moving pixel within 2 px (estimators spread flow over a patch).
    """
    diff = np.abs(_grey(frames_b) - _grey(frames_a))
    moving = diff > moving_diff
    kernel = np.ones((5, 5), np.uint8)
    near = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in moving]) if len(moving) else moving
    return moving, (diff <= static_diff) & ~near


def _pct(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {f"p{p}": None for p in PERCENTILES}
    return {f"p{p}": float(v) for p, v in zip(PERCENTILES, np.percentile(values, PERCENTILES))}


def signal_figures(flow: np.ndarray, moving: np.ndarray, static: np.ndarray, noise_floor: float) -> dict[str, Any]:
    """Figures of (B,H,W,2) px flow given its moving/static masks (B,H,W) and a noise floor in the same px."""
    mag = np.linalg.norm(flow.astype(np.float32), axis=-1)
    return {
        "mean_abs_px": float(np.abs(flow).mean()),
        "moving_fraction": float(moving.mean()),
        "moving_px": _pct(mag[moving]),
        "static_px": _pct(mag[static]),
        "noise_floor_px": float(noise_floor),
        "above_floor_moving": float((mag[moving] > noise_floor).mean()) if moving.any() else None,
        "above_floor_all": float((mag > noise_floor).mean()),
    }


def estimator_noise_floor(estimator, frames: np.ndarray, shift: float = FLOOR_SHIFT) -> float:
    """Median end-point error of ``estimator`` on the frames translated by a known (shift, shift) px.

    The frames are the data's own (its texture and size); border pixels are left out.
    """
    h, w = frames.shape[1:3]
    m = np.float32([[1, 0, shift], [0, 1, shift]])
    moved = np.stack([cv2.warpAffine(f, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                      for f in frames])
    est = estimator(frames, moved)
    # forward flow of a pixel of frame a: it moves by (+shift, +shift)
    err = np.linalg.norm(est - np.float32([shift, shift]), axis=-1)
    b = max(2, int(round(shift)) + 2)
    return float(np.median(err[:, b:-b, b:-b]))


def _version_estimator(store: Store, version: str):
    from sofdata.flow.base import load_estimator

    record = store.product_version("flow", version).record
    est = record.get("estimator", {})
    options = dict(record.get("config", {}).get("options", {}))
    try:
        return load_estimator(est.get("name", ""), **options)
    except Exception as err:  # noqa: BLE001 - e.g. weights that are not on this machine
        log.info("flow %s: estimator not loadable here (%s); noise floor from static pixels", version, err)
        return None


def flow_signal(store_path: Any, version: str | None = None, *, resolutions: list[int] | None = None,
                episodes: int = 8, pairs: int = 64, seed: int = 0) -> dict[str, Any]:
    """Signal figures of a flow version, at its stored size and at each of ``resolutions`` (px of that size).

    ``episodes`` episodes (seeded pick) and up to ``pairs`` evenly spaced pairs from each.
    """
    store = store_path if isinstance(store_path, Store) else open_store(store_path)
    version = store.resolve_product("flow", version)
    eps = [ep for ep in store.episodes() if ep.has_product("flow", version)]
    if not eps:
        raise ProductError(f"no episode has flow version {version!r}")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(eps), min(episodes, len(eps)), replace=False))
    flows, fa, fb = [], [], []
    for i in pick:
        ep = eps[i]
        index = ep.flow_index(version)
        rows = np.unique(np.linspace(0, len(index) - 1, min(pairs, len(index))).astype(int))
        flow = ep.flow(version)[rows].astype(np.float32)
        frames = ep.frames(size=flow.shape[1:3])
        flows.append(flow)
        fa.append(frames[index[rows, 0]])
        fb.append(frames[index[rows, 1]])
    flow, frames_a, frames_b = np.concatenate(flows), np.concatenate(fa), np.concatenate(fb)
    moving, static = motion_masks(frames_a, frames_b)
    est = _version_estimator(store, version)
    if est is not None:
        floor, floor_from = estimator_noise_floor(est, frames_a[:: max(1, len(frames_a) // 16)]), \
            f"{FLOOR_SHIFT} px synthetic shift"
    else:
        mag = np.linalg.norm(flow, axis=-1)[static]
        floor, floor_from = (float(np.percentile(mag, 95)) if mag.size else 0.0), "static-pixel p95"
    h, w = flow.shape[1:3]
    out: dict[str, Any] = {"version": version, "pairs": int(len(flow)), "size": [int(h), int(w)],
                           "noise_floor_from": floor_from, "resolutions": {}}
    out["resolutions"][f"{h}x{w} (stored)"] = signal_figures(flow, moving, static, floor)
    for r in resolutions or []:
        if (r, r) == (h, w):
            continue
        small = resize_flow(flow, r)
        mv = np.stack([cv2.resize(m.astype(np.float32), (r, r), interpolation=cv2.INTER_AREA) > 0.5 for m in moving])
        st = np.stack([cv2.resize(m.astype(np.float32), (r, r), interpolation=cv2.INTER_AREA) > 0.999 for m in static])
        out["resolutions"][f"{r}x{r}"] = signal_figures(small, mv, st, floor * r / max(h, w))
    return out


# --- action decomposition -------------------------------------------------------------------

@dataclass
class LinkRow:
    link: str
    action_mse: float | None  # all valid steps of the plan horizon (BC: its chunk)
    exec_mse: float | None  # the first ``execute_steps`` actions: what runs before replanning
    exec_mae: float | None
    flow_l1_px: float | None = None  # vs the stored flow, px at the tokenizer's working resolution
    flow_l1_moving_px: float | None = None  # the same on pixels whose stored flow is above the noise floor
    samples: int = 0
    exec_mse_per_dim: list[float] | None = None  # exec_mse of each action dimension (MetaWorld: x, y, z, gripper)


@dataclass
class Decomposition:
    episodes: list[str]
    execute_steps: int
    horizon: int
    rows: list[LinkRow]
    notes: dict[str, Any] = field(default_factory=dict)
    signal: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "execute_steps": self.execute_steps, "horizon": self.horizon,
                "rows": [asdict(r) for r in self.rows], "notes": self.notes, "signal": self.signal}

    def to_markdown(self) -> str:
        fmt = lambda v: "—" if v is None else f"{v:.4f}"  # noqa: E731
        lines = [f"Held-out labeled episodes: {len(self.episodes)}; plan horizon {self.horizon}, "
                 f"first {self.execute_steps} actions executed.", "",
                 "| link | action MSE (horizon) | action MSE (executed) | executed MSE per action dim | "
                 "action MAE (executed) | flow L1 px | flow L1 px (moving) | samples |",
                 "|---|---|---|---|---|---|---|---|"]
        for r in self.rows:
            dims = "—" if not r.exec_mse_per_dim else " / ".join(f"{v:.4f}" for v in r.exec_mse_per_dim)
            lines.append(f"| {r.link} | {fmt(r.action_mse)} | {fmt(r.exec_mse)} | {dims} | {fmt(r.exec_mae)} | "
                         f"{fmt(r.flow_l1_px)} | {fmt(r.flow_l1_moving_px)} | {r.samples} |")
        if self.signal:
            lines += ["", f"Flow signal of `{self.signal['version']}` ({self.signal['pairs']} pairs; noise floor from "
                      f"{self.signal['noise_floor_from']}):", "",
                      "| resolution | mean abs px | moving px p50/p90/p99 | static px p50/p90/p99 | noise floor px | "
                      "moving > floor | all > floor | moving pixels |", "|---|---|---|---|---|---|---|---|"]
            for res, f in self.signal["resolutions"].items():
                trip = lambda d: "/".join("—" if v is None else f"{v:.3f}" for v in d.values())  # noqa: E731
                lines.append(f"| {res} | {f['mean_abs_px']:.4f} | {trip(f['moving_px'])} | {trip(f['static_px'])} | "
                             f"{f['noise_floor_px']:.4f} | {fmt(f['above_floor_moving'])} | {f['above_floor_all']:.4f} | "
                             f"{f['moving_fraction']:.4f} |")
        return "\n".join(lines) + "\n"


class _Acc:
    def __init__(self) -> None:
        self.sse = self.sse_exec = self.sae_exec = self.n = self.n_exec = 0.0
        self.sse_exec_dim: np.ndarray | None = None
        self.fl1 = self.fl1_mov = self.f_n = self.f_n_mov = 0.0
        self.samples = 0

    def add_actions(self, pred: np.ndarray, true: np.ndarray, valid: np.ndarray, execute: int) -> None:
        sq = (pred - true) ** 2  # (B,K,A)
        err = sq.mean(-1)
        self.sse += float((err * valid).sum())
        self.n += float(valid.sum())
        ve = valid[:, :execute]
        self.sse_exec += float((err[:, :execute] * ve).sum())
        self.sae_exec += float((np.abs(pred - true).mean(-1)[:, :execute] * ve).sum())
        self.n_exec += float(ve.sum())
        per_dim = (sq[:, :execute] * ve[..., None]).sum((0, 1))
        self.sse_exec_dim = per_dim if self.sse_exec_dim is None else self.sse_exec_dim + per_dim
        self.samples += len(pred)

    def add_flow(self, plan: np.ndarray, true: np.ndarray, valid: np.ndarray, floor: float) -> None:
        err = np.abs(plan - true).mean(-1)  # (B,H,R,R)
        v = valid[:, :, None, None].astype(np.float32)
        self.fl1 += float((err * v).sum())
        self.f_n += float(v.sum() * err.shape[2] * err.shape[3])
        mov = (np.linalg.norm(true, axis=-1) > floor) * v
        self.fl1_mov += float((err * mov).sum())
        self.f_n_mov += float(mov.sum())

    def row(self, name: str) -> LinkRow:
        div = lambda a, b: a / b if b else None  # noqa: E731
        per_dim = ([float(v) / self.n_exec for v in self.sse_exec_dim]
                   if self.sse_exec_dim is not None and self.n_exec else None)
        return LinkRow(name, div(self.sse, self.n), div(self.sse_exec, self.n_exec), div(self.sae_exec, self.n_exec),
                       div(self.fl1, self.f_n), div(self.fl1_mov, self.f_n_mov), self.samples, per_dim)


def _to(x: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).to(device)


def held_out_episodes(f2a_ckpt: dict[str, Any], policy_ckpt: dict[str, Any] | None) -> list[str]:
    """Flow2Action's validation episodes that the skill policy was not trained on either (all of them when
    none is left, e.g. runs with different seeds: the rows then say how many each model saw)."""
    data = f2a_ckpt["data"]
    ids = data.get("val_episodes") or data.get("train_episodes") or []
    if policy_ckpt is None:
        return ids
    seen = set(policy_ckpt["data"].get("train_episodes") or [])
    return [i for i in ids if i not in seen] or ids


def _trained_on(ckpt: dict[str, Any], eps: list[Episode]) -> list[str]:
    """The ids of ``eps`` that the run of ``ckpt`` was trained on."""
    return sorted(set(ckpt["data"].get("train_episodes") or []) & {ep.id for ep in eps})


def offline_decodings(decoding: str) -> tuple[str, ...]:
    """The decodings of row (c) for a closed loop that decodes with ``decoding``: topk and greedy, and it."""
    return ("topk", "greedy") + ((decoding,) if decoding not in ("topk", "greedy") else ())


@torch.no_grad()
def decompose(
    store_path: Any, *, tokenizer: Path, policy_run: Path | None, flow2action: Path, bc_run: Path | None = None,
    episodes: list[str] | None = None, every: int = 8, execute_steps: int = 8, decodings: tuple[str, ...] = ("topk", "greedy"),
    seed: int = 0, device: str = "cpu", batch: int = 64, signal: bool = True, samples: int = 1,
) -> Decomposition:
    """Action error of Flow2Action fed (a) store flow, (b) its tokenizer reconstruction, (c) the flow decoded from
    the skill policy's tokens, beside BC and the zero action (and (a'), for a ``pseudo_label`` run, its labeler on
    the store flow: the flow link scored by a model trained on flow), on held-out labeled episodes (segments every ``every``
    steps). ``episodes`` default to the labeled episodes held out from Flow2Action and the skill policy
    (``held_out_episodes``). ``samples`` > 1 adds the closed loop's ``--samples`` rule as a row: the mean of the
    actions (and plans) of that many top-k token sequences."""
    from sofdata.policy.train import load_bc, load_flow2action, load_policy
    from sofdata.skills.tokenize import decode_plan
    from sofdata.skills.train import load_tokenizer

    if every < 1 or execute_steps < 1 or samples < 1:
        raise ConfigError("--every, --execute-steps and --samples must be >= 1")
    store = open_store(store_path)
    tok, tok_ckpt = load_tokenizer(tokenizer, device)
    f2a, f2a_ckpt = load_flow2action(flow2action, device)
    # a pseudo_label run's labeler: a Flow2Action trained on the store's flow itself, so row (a') scores the flow
    # link with a model made for it (Flow2Action proper is trained on plans and reads true flow off its inputs)
    labeler = None
    if (Path(flow2action) / "labeler" / "report.json").is_file():
        labeler, _ = load_flow2action(Path(flow2action) / "labeler", device)
    dev = next(tok.parameters()).device
    pol, pol_ckpt = load_policy(policy_run, device) if policy_run else (None, None)
    bc, bc_ckpt = load_bc(bc_run, device) if bc_run else (None, None)
    version = tok_ckpt["data"]["flow"]
    tc, fc = tok.cfg, f2a.cfg
    if (fc.horizon, fc.resolution) != (tc.horizon, tc.resolution):
        raise ConfigError(f"Flow2Action (horizon {fc.horizon}, resolution {fc.resolution}) does not match the tokenizer "
                          f"(horizon {tc.horizon}, resolution {tc.resolution})")
    ids = episodes or held_out_episodes(f2a_ckpt, pol_ckpt)
    eps: list[Episode] = [ep for ep in store.episodes(ids) if ep.has_actions and ep.has_product("flow", version)]
    if not eps:
        raise ProductError(f"no held-out action-labeled episode with flow {version!r} in {store.root}")
    # Row (c) measures the policy's generalisation only on episodes it was not trained on
    pol_seen = _trained_on(pol_ckpt, eps) if pol else []
    if pol_seen:
        log.warning("the skill policy was trained on %d of the %d episodes scored (%s): row (c) is optimistic",
                    len(pol_seen), len(eps), ", ".join(pol_seen))
    sig = flow_signal(store, version, resolutions=[tc.resolution], seed=seed) if signal else None
    floor = 0.0
    if sig:
        floor = next(f["noise_floor_px"] for k, f in sig["resolutions"].items() if k == f"{tc.resolution}x{tc.resolution}"
                     or (k.endswith("(stored)") and sig["size"] == [tc.resolution, tc.resolution]))
    gen = torch.Generator(device=dev).manual_seed(seed)
    h = tc.horizon
    accs = {"flow": _Acc(), **({"labeler": _Acc()} if labeler is not None else {}), "recon": _Acc(),
            **{f"policy-{d}": _Acc() for d in decodings},
            **({"policy-mean": _Acc()} if samples > 1 else {}), "f2a-zero": _Acc(),
            "bc": _Acc(), "zero": _Acc()}
    token_hits = {d: [0, 0] for d in decodings}
    for ep in eps:
        flow = resize_flow(ep.flow(version), tc.resolution)
        index = ep.flow_index(version)
        frames = ep.frames()
        actions = ep.actions().astype(np.float32)
        f2a_frames = resize_frames(frames, f2a.image_size)
        labeler_frames = resize_frames(frames, labeler.image_size) if labeler is not None else None
        tok_frames = resize_frames(frames, tc.image_size)
        starts = np.arange(0, len(flow), every)
        for s0 in range(0, len(starts), batch):
            st = starts[s0 : s0 + batch]
            seg = np.stack([take_padded(flow, int(s), h)[0] for s in st])  # (B,H,R,R,2)
            valid = np.stack([take_padded(flow, int(s), h)[1] for s in st])
            f0 = index[st, 0]
            act = np.stack([take_padded(actions, int(t), h)[0] for t in f0])
            aval = np.stack([take_padded(actions, int(t), h)[1] for t in f0]) & valid
            frame_t = _to(f2a_frames[f0].transpose(0, 3, 1, 2), dev)
            segment_tasks = [ep.task or ep.language] * len(st)
            task_t = f2a.task_ids(segment_tasks, dev)

            def f2a_act(plan: np.ndarray) -> np.ndarray:
                return f2a(_to(plan.astype(np.float32), dev), frame_t, task_t).cpu().numpy()

            def f2a_err(plan: np.ndarray, key: str, pred: np.ndarray | None = None) -> None:
                pred = f2a_act(plan) if pred is None else pred
                k = pred.shape[1]  # Flow2Action's plan_steps: fewer actions than the horizon
                accs[key].add_actions(pred, act[:, :k], aval[:, :k], execute_steps)
                accs[key].add_flow(plan, seg, valid, floor)

            f2a_err(seg, "flow")
            if labeler is not None:
                f2a_err(seg, "labeler", labeler(_to(seg.astype(np.float32), dev),
                                                _to(labeler_frames[f0].transpose(0, 3, 1, 2), dev),
                                                labeler.task_ids(segment_tasks, dev)
                                                ).cpu().numpy())
            f2a_err(np.zeros_like(seg), "f2a-zero")
            norm = _to(seg.transpose(0, 1, 4, 2, 3), dev).float() / tc.flow_scale
            recon, true_idx = tok(norm, _to(tok_frames[f0].transpose(0, 3, 1, 2), dev).float())
            f2a_err((recon * tc.flow_scale).permute(0, 1, 3, 4, 2).cpu().numpy(), "recon")
            if pol is not None:
                img = _to(resize_frames(frames[f0], pol.cfg.image_size).transpose(0, 3, 1, 2), dev)
                tid = pol.task.index([ep.task or ep.language] * len(st)).to(dev)
                ctx = pol.context(img, tid)  # encoded once for every decoding and sample below
                for d in decodings:
                    codes = pol.plan_codes(ctx, d, generator=gen)
                    tokens = plan_tokens(codes)
                    token_hits[d][0] += int((tokens == true_idx).sum())
                    token_hits[d][1] += int(tokens.numel())
                    f2a_err(decode_plan(tok, codes.cpu().numpy(), frames[f0], dev), f"policy-{d}")
                if samples > 1:  # the closed loop's --samples: the mean action of N sampled sequences
                    plans = [decode_plan(tok, pol.generate_from(ctx, mode="topk", generator=gen).cpu().numpy(),
                                         frames[f0], dev) for _ in range(samples)]
                    f2a_err(np.mean(plans, 0), "policy-mean", np.mean([f2a_act(p) for p in plans], 0))
            if bc is not None:
                img = _to(resize_frames(frames[f0], bc.cfg.image_size).transpose(0, 3, 1, 2), dev)
                tid = bc.task.index([ep.task or ep.language] * len(st)).to(dev)
                pred = bc(img, tid).cpu().numpy()
                k = pred.shape[1]
                accs["bc"].add_actions(pred, act[:, :k], aval[:, :k], execute_steps)
            accs["zero"].add_actions(np.zeros_like(act), act, aval, execute_steps)
            accs["zero"].add_flow(np.zeros_like(seg), seg, valid, floor)
    # BC's own split is seeded by its seed: episodes held out here may be ones it was trained on
    bc_seen = _trained_on(bc_ckpt, eps) if bc is not None else []
    if bc_seen:
        log.warning("BC was trained on %d of the %d held-out episodes (%s): its row is optimistic; train BC with "
                    "Flow2Action's seed for a clean comparison", len(bc_seen), len(eps), ", ".join(bc_seen))
    names = {"flow": "(a) Flow2Action on store flow",
             "labeler": "(a') its pseudo-labeler (trained on store flow) on store flow",
             "recon": "(b) Flow2Action on tokenizer reconstruction",
             **{f"policy-{d}": f"(c) Flow2Action on policy tokens ({d})"
                + (f" (policy trained on {len(pol_seen)} of these episodes)" if pol_seen else "") for d in decodings},
             "policy-mean": f"(c) Flow2Action on policy tokens (topk, mean action of {samples} samples)"
                + (f" (policy trained on {len(pol_seen)} of these episodes)" if pol_seen else ""),
             "f2a-zero": "(d) Flow2Action on zero flow (its frame " + ("and task inputs only)" if f2a.task is not None
                                                                         else "input only)"),
             "bc": f"BC (trained on {len(bc_seen)} of these episodes)" if bc_seen else "BC",
             "zero": "zero action / zero flow"}
    rows = [accs[k].row(names[k]) for k in accs if accs[k].samples and (k != "bc" or bc is not None)]
    notes = {"flow_version": version, "noise_floor_px_working_res": floor,
             "token_accuracy": {d: (hit / tot if tot else None) for d, (hit, tot) in token_hits.items()} if pol else {},
             "tokenizer": str(tokenizer), "flow2action": str(flow2action), "policy": str(policy_run) if policy_run else None,
             "bc": str(bc_run) if bc_run else None, "bc_trained_on_held_out": bc_seen,
             "policy_trained_on_held_out": pol_seen}
    return Decomposition([ep.id for ep in eps], execute_steps, h, rows, notes, sig)


def write_decomposition(result: Decomposition, out_dir: Path, name: str = "offline") -> tuple[Path, Path]:
    """``<name>.json`` and ``<name>.md`` in ``out_dir`` (``offline-<arm>`` for one Flow2Action per arm)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / f"{name}.json", out_dir / f"{name}.md"
    js.write_text(json.dumps(result.to_dict(), indent=2))
    md.write_text(result.to_markdown())
    return js, md


__all__ = ["Decomposition", "LinkRow", "decompose", "estimator_noise_floor", "flow_signal", "held_out_episodes",
           "motion_masks", "signal_figures", "write_decomposition"]
