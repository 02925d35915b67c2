"""Training of the skill policy, Flow2Action and the BC baseline from cached stores."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from sofdata.errors import ConfigError, ProductError
from sofdata.policy.augment import random_shift
from sofdata.policy.bc import BCConfig, BCPolicyNet
from sofdata.policy.flow2action import Flow2Action, Flow2ActionConfig, check_config
from sofdata.policy.pseudo_labels import join, label_episodes
from sofdata.policy.recon_plans import (
    attach_policy_plans,
    attach_recon_on_the_fly,
    attach_reconstructions,
    plan_bytes,
)
from sofdata.policy.skill_gpt import (
    PolicyConfig,
    SkillGPT,
    token_losses,
    token_nll,
    token_weights,
    weighted_mean,
)
from sofdata.policy.streaming import stream_actions, stream_tokens
from sofdata.skills.sampler import LoaderConfig, is_streamed, prefetching
from sofdata.skills.segments import resize_flow, split_episodes
from sofdata.store import Episode, open_store
from sofdata.store.frames import take_padded
from sofdata.train.embodiment import record as embodiment_record
from sofdata.train.embodiment import robot_of, select_embodiment
from sofdata.train.runs import has_checkpoint, load_checkpoint, load_trained, resolve_device
from sofdata.train.stage import LogFn, RunResult, check_fresh, run_training_stage
from sofdata.train.trainer import Cadence

log = logging.getLogger(__name__)


def task_names(eps: list[Episode]) -> tuple[list[str], list[str]]:
    """(the sorted task names of ``eps``, each one's instruction): what a task embedding's ids index."""
    tasks = sorted({ep.task or ep.language for ep in eps})
    return tasks, [next(e.language for e in eps if (e.task or e.language) == t) for t in tasks]


# --- skill policy ---------------------------------------------------------------------------

@dataclass
class TokenData:
    tasks: list[str]
    images: list[np.ndarray]  # per episode (S,s,s,3): the frame where each segment starts
    codes: list[np.ndarray]  # per episode (S,n)
    task_ids: list[int]
    samples: np.ndarray  # (N,2): (episode position, segment)

    def batch(self, rows: np.ndarray, device: torch.device):
        img = np.stack([self.images[e][s] for e, s in self.samples[rows]]).transpose(0, 3, 1, 2)
        tok = np.stack([self.codes[e][s] for e, s in self.samples[rows]]).astype(np.int64)
        tid = np.array([self.task_ids[e] for e, _ in self.samples[rows]])
        return (torch.from_numpy(img).to(device), torch.from_numpy(tid).to(device), torch.from_numpy(tok).to(device))


def load_tokens(eps: list[Episode], version: str, flow: str, image_size: int, tasks: list[str]) -> TokenData:
    images, codes, tids, samples = [], [], [], []
    for pos, ep in enumerate(eps):
        c, starts = ep.skills(version)
        frame_idx = starts if flow is None else ep.flow_index(flow)[starts, 0]  # pixel skills start at frames
        images.append(ep.frames(size=image_size)[frame_idx])
        codes.append(c)
        tids.append(tasks.index(ep.task or ep.language))
        samples.append(np.stack([np.full(len(c), pos), np.arange(len(c))], 1))
    return TokenData(tasks, images, codes, tids, np.concatenate(samples))


def train_policy(store_path: Any, out_dir: Path, cfg: PolicyConfig, *, skills: str | None = None, steps: int = 1000,
                 seed: int = 0, device: str = "auto", resume: bool = False, precision: str = "fp32",
                 on_log: LogFn | None = None, stop_after: int | None = None,
                 checkpoint: Cadence | None = None, embodiment: str | list[str] | None = None) -> RunResult:
    """The skill policy on the episodes with skill version ``skills`` (``embodiment``: those of these arms only;
    it reads no actions, so several arms mix freely)."""
    out_dir = Path(out_dir)
    check_fresh(out_dir, resume)
    store = open_store(store_path)
    version = store.resolve_product("skills", skills)
    record = store.product_version("skills", version).record
    cfg = replace(cfg, vocab_size=int(record["vocab_size"]), num_tokens=int(record["num_tokens"]))
    eps = [ep for ep in store.episodes() if ep.has_product("skills", version)]
    if not eps:
        raise ProductError(f"no episode has skill version {version!r}; run `sofdata tokenize`")
    eps = select_embodiment(eps, embodiment, what="the skill policy", actions=False, where=str(store.root))
    tasks, languages = task_names(eps)
    train_ids, val_ids = split_episodes(eps, 0.1, seed)
    by_id = {e.id: e for e in eps}
    load = stream_tokens if LoaderConfig.from_env().streaming else load_tokens
    train = load([by_id[i] for i in train_ids], version, record["flow"], cfg.image_size, tasks)
    val = load([by_id[i] for i in (val_ids or train_ids)], version, record["flow"], cfg.image_size, tasks)
    dev = resolve_device(device)
    torch.manual_seed(seed)
    model = SkillGPT(cfg, tasks, languages)
    vrows = np.arange(min(len(val.samples), 1024))

    batch = prefetching(lambda rows: train.batch(rows, torch.device("cpu")), train,
                        num_samples=len(train.samples), batch=cfg.batch, seed=seed, steps=steps)

    weights = token_weights(cfg)
    weights = None if weights is None else weights.to(dev)
    lead = cfg.lead_tokens if weights is not None else 0
    plan = PlanLoss(record["tokenizer"], cfg, dev) if cfg.plan_weight else None

    def loss(net, rows):
        images, task_ids, tokens = (t.to(dev) for t in batch(rows))
        (images,) = random_shift((images,), rows, cfg.shift, seed)
        logits = net(images, task_ids, tokens)  # through forward: DDP syncs gradients
        per, acc = token_losses(logits, tokens)  # one softmax for the weighted loss and the logged NLL
        value, logged = weighted_mean(per, weights), {"nll": per.mean().item(), "token_acc": acc.item()}
        if plan is not None:
            l1 = plan(logits, tokens, images)
            value, logged["plan_l1"] = value + cfg.plan_weight * l1, l1.item()
        return value, logged

    def evaluate(m):
        images, task_ids, tokens = val.batch(vrows, dev)
        logits = m(images, task_ids, tokens)
        nll, acc = token_nll(logits, tokens)
        out = {"nll": nll.item(), "token_acc": acc.item()}
        if lead:  # teacher-forced accuracy of the tokens the closed loop acts on
            out["lead_token_acc"] = (logits[:, :lead].argmax(-1) == tokens[:, :lead]).float().mean().item()
        if plan is not None:
            out["plan_l1"] = plan(logits, tokens, images).item()
        return out

    lineage = {"store": str(store.root), "skills": version, "flow": record["flow"], "tokenizer": record["tokenizer"],
               "embodiment": embodiment_record(eps), "tasks": tasks, "languages": languages, "train_episodes": train_ids, "val_episodes": val_ids}
    return run_training_stage(
        "policy", out_dir, cfg, model, loss, evaluate, len(train.samples), lineage, steps=steps,
        seed=seed, precision=precision, device=dev, resume=resume, on_log=on_log, checkpoint=checkpoint, stop_after=stop_after,
        plot_groups=[("NLL", ["train_nll", "val_nll"]),
                     ("token accuracy", ["train_token_acc", "val_token_acc"] + (["val_lead_token_acc"] if lead else []))]
        + ([("plan L1 (normalised flow)", ["train_plan_l1", "val_plan_l1"])] if plan is not None else []))


class PlanLoss:
    """``plan_weight``'s loss: L1 between the plan the frozen tokenizer decodes from the policy's expected codes
    (teacher-forced distributions) and the plan of the true tokens, over the first ``plan_steps`` steps."""

    def __init__(self, tokenizer: Any, cfg: PolicyConfig, device: torch.device) -> None:
        from sofdata.skills.pixels import is_pixel_tokenizer
        from sofdata.skills.train import load_tokenizer

        if cfg.plan_weight < 0:
            raise ConfigError(f"policy plan_weight {cfg.plan_weight} must be >= 0")
        path = Path(str(tokenizer)) if tokenizer else None
        if path is None or not (path / "config.json").is_file():
            raise ConfigError(f"policy plan_weight needs the tokenizer that made the skills; {path} is not a "
                              "tokenizer run")
        if is_pixel_tokenizer(path):
            raise ConfigError(f"policy plan_weight: {path} is not a flow tokenizer (pixel skills have no flow plan)")
        self.model, _ = load_tokenizer(path, str(device))
        self.model.eval().requires_grad_(False)
        horizon = self.model.cfg.horizon
        if not 0 <= cfg.plan_steps <= horizon:
            raise ConfigError(f"policy plan_steps {cfg.plan_steps} must be in 0..{horizon} (the tokenizer's horizon)")
        self.steps, self.size = cfg.plan_steps or horizon, self.model.cfg.image_size

    def __call__(self, logits: torch.Tensor, tokens: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        img = images.float()
        if img.shape[-1] != self.size:
            img = F.interpolate(img, size=(self.size, self.size), mode="area")
        soft = self.model.decode(self.model.codes_from_probs(torch.softmax(logits.float(), -1)), img, self.steps)
        with torch.no_grad():
            target = self.model.decode(self.model.codes_from_indices(tokens), img, self.steps)
        return (soft - target).abs().mean()


def load_policy(run_dir: Path, device: str = "cpu") -> tuple[SkillGPT, dict[str, Any]]:
    return load_trained(run_dir, "policy", lambda c: SkillGPT(PolicyConfig(**c["config"]), c["data"]["tasks"],
                                                             c["data"]["languages"]), device)


# --- Flow2Action and BC: action-labeled episodes --------------------------------------------

def labeled_episodes(store, flow: str | None) -> list[Episode]:
    eps = [ep for ep in store.episodes() if ep.has_actions and (flow is None or ep.has_product("flow", flow))]
    if not eps:
        raise ProductError(f"{store.root} has no action-labeled episodes"
                           + (f" with flow {flow!r}" if flow else "") + " (ingest with --labeled K)")
    return eps


@dataclass
class ActionData:
    flows: list[np.ndarray]  # (T',R,R,2) px
    frames: list[np.ndarray]  # (T,s,s,3)
    actions: list[np.ndarray]  # (T-1 or T, A)
    starts: list[np.ndarray]  # flow index (T',2)
    task_ids: list[int]
    samples: np.ndarray
    plans: list[np.ndarray] | None = None  # per episode (T',K,R,R,2) float16: a plan per start, its first K steps
    planner: Any = None  # recon_plans.PlansOnTheFly: plans made per batch instead (streamed, too many to precompute)


def action_data(eps: list[Episode], flow: str | None, tasks: list[str], *,
                flow_of: Callable[[Episode, int], Any], frames_of: Callable[[Episode], Any],
                actions: dict[str, np.ndarray] | None = None) -> ActionData:
    """The episodes as Flow2Action / BC data: a sample per flow start (per action without ``flow``), the flow
    and frames as ``flow_of(ep, length)`` and ``frames_of(ep)`` give them (arrays, or lazy views when streamed),
    the actions the store's or, per episode id, ``actions``."""
    flows, frames, acts, index, tids, samples = [], [], [], [], [], []
    for pos, ep in enumerate(eps):
        if flow is not None:
            idx = ep.flow_index(flow)
            if len(idx) > 1 and np.any(np.diff(idx[:, 0]) != 1):
                raise ConfigError(f"flow {flow!r} has a stride > 1: Flow2Action needs a flow field starting at every "
                                  "frame (a --gap is fine)")
            flows.append(flow_of(ep, len(idx)))
            index.append(idx)
            n = len(idx)
        frames.append(frames_of(ep))
        acts.append(ep.actions() if actions is None else actions[ep.id])
        if flow is None:
            n = len(acts[-1])
        tids.append(tasks.index(ep.task or ep.language) if tasks else 0)
        samples.append(np.stack([np.full(n, pos), np.arange(n)], 1))
    return ActionData(flows, frames, acts, index, tids,
                      np.concatenate(samples) if samples else np.zeros((0, 2), np.int64))


def load_actions(eps: list[Episode], flow: str | None, resolution: int, image_size: int, tasks: list[str],
                 actions: dict[str, np.ndarray] | None = None) -> ActionData:
    """The episodes' flow, frames and actions in memory (``actions``: per episode id, instead of the store's)."""
    return action_data(eps, flow, tasks, flow_of=lambda ep, _n: resize_flow(ep.flow(flow), resolution),
                       frames_of=lambda ep: ep.frames(size=image_size), actions=actions)


def split_actions(eps: list[Episode], flow: str | None, resolution: int, image_size: int, tasks: list[str],
                  seed: int) -> tuple[ActionData, ActionData, list[str], list[str]]:
    """Seeded 80/20 episode split of the labeled episodes, loaded: (train, val, train ids, val ids).
    With a single episode, validation uses the training episode."""
    train_ids, val_ids = split_episodes(eps, 0.2, seed)
    by_id = {e.id: e for e in eps}
    load = stream_actions if LoaderConfig.from_env().streaming else load_actions
    train = load([by_id[i] for i in train_ids], flow, resolution, image_size, tasks)
    val = load([by_id[i] for i in (val_ids or train_ids)], flow, resolution, image_size, tasks)
    return train, val, train_ids, val_ids


def f2a_batch(data: ActionData, rows: np.ndarray, horizon: int, device: torch.device):
    """-> (plans (B,H,R,R,2), frames (B,3,s,s), actions (B,H,A), action masks (B,H), task ids (B,))."""
    flows, frames, acts, masks, tids = [], [], [], [], []
    made = data.planner.plans(data, rows) if data.planner is not None else None
    for j, (e, s) in enumerate(data.samples[rows]):
        if made is not None:
            f = made[j]
        elif data.plans is not None:
            f = data.plans[e][s].astype(np.float32)
        else:
            f = take_padded(data.flows[e], s, horizon)[0]
        a, m = take_padded(data.actions[e], int(data.starts[e][s, 0]), horizon)
        flows.append(f)
        frames.append(data.frames[e][data.starts[e][s, 0]])
        acts.append(a)
        masks.append(m)
        tids.append(data.task_ids[e])
    to = lambda x: torch.from_numpy(np.stack(x)).to(device)  # noqa: E731
    return to(flows), to(frames).permute(0, 3, 1, 2), to(acts).float(), to(masks).float(), to(np.array(tids))


def shift_plan(flow: torch.Tensor, frame: torch.Tensor, rows: np.ndarray, pad: int,
               seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random-shift a batch of plans (B,H,R,R,2) and their frames (B,3,R,R) together (training only)."""
    if pad <= 0:
        return flow, frame
    b, h, r, _, c = flow.shape
    if frame.shape[-1] != r:
        raise ConfigError(f"Flow2Action shift needs the frame at the flow resolution ({r} px), not "
                          f"{frame.shape[-1]} px (frame_size 0)")
    planes = flow.permute(0, 1, 4, 2, 3).reshape(b, h * c, r, r)
    planes, frame = random_shift((planes, frame), rows, pad, seed)
    return planes.reshape(b, h, c, r, r).permute(0, 1, 3, 4, 2), frame


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    err = ((pred - target) ** 2).mean(-1)
    return (err * mask).sum() / mask.sum().clamp(min=1)


def train_flow2action(store_path: Any, out_dir: Path, cfg: Flow2ActionConfig, *, flow: str | None = None,
                      tokenizer: Path | None = None, steps: int = 1000, seed: int = 0, device: str = "auto",
                      resume: bool = False, precision: str = "fp32", on_log: LogFn | None = None,
                      checkpoint: Cadence | None = None, policy_run: Path | None = None,
                      embodiment: str | list[str] | None = None) -> RunResult:
    """Flow2Action on the labeled episodes with flow (``embodiment``: of these arms; needed where they come from
    several, see ``train.embodiment``)."""
    out_dir = Path(out_dir)
    check_config(cfg)  # before any data is read
    check_fresh(out_dir, resume)
    store = open_store(store_path)
    if tokenizer is not None:  # match the plans the tokenizer decodes: resolution, horizon, scale, flow
        tok = load_checkpoint(tokenizer, "tokenizer")
        tc = tok["config"]
        cfg = replace(cfg, horizon=tc["horizon"], resolution=tc["resolution"], flow_scale=tc["flow_scale"])
        flow = flow or tok["data"]["flow"]
    version = store.resolve_product("flow", flow)
    eps = select_embodiment(labeled_episodes(store, version), embodiment, what="Flow2Action", actions=True,
                            where=str(store.root))
    # the task ids of the samples, BC's way of naming them: only a task_embedding reads them (the paper's
    # Flow2Action is task-agnostic: it may pseudo-label tasks no labeled episode shows)
    tasks, languages = task_names(eps) if cfg.task_embedding != "none" else ([], [])
    train, val, train_ids, val_ids = split_actions(eps, version, cfg.resolution, cfg.frame_size or cfg.resolution,
                                                   tasks, seed)
    cfg = replace(cfg, action_dim=int(train.actions[0].shape[1]))
    if cfg.inputs not in ("flow", "recon", "policy"):
        raise ConfigError(f"Flow2Action inputs {cfg.inputs!r}: expected flow, recon or policy")
    extra: dict[str, Any] = {}
    unlabeled: list[Episode] = []
    if cfg.pseudo_label:
        labeler, extra = _pseudo_labeler(store_path, out_dir / "labeler", cfg, version, tokenizer, steps, seed,
                                         device, precision, val_ids, embodiment)
        unlabeled = same_arms(action_free(store, version), eps)
        if tasks:
            check_tasks_known(unlabeled, tasks)
        train = with_pseudo_labeled(train, unlabeled, labeler, version, version, cfg.resolution,
                                    cfg.frame_size or cfg.resolution, tasks)
        extra["pseudo_labeled_episodes"] = len(unlabeled)
        log.info("Flow2Action: %d action-free episodes pseudo-labeled (labeler val MSE %.4f)", len(unlabeled),
                 extra["labeler_val_mse"])
    plan_mode = None
    if cfg.inputs in ("recon", "policy"):
        if tokenizer is None:
            raise ConfigError(f"Flow2Action inputs {cfg.inputs!r} needs --tokenizer (the plans are decoded by it)")
        if cfg.inputs == "policy" and policy_run is None:
            raise ConfigError("Flow2Action inputs 'policy' needs --policy-run (the plans are the policy's decoded "
                              "tokens)")
        # Only the plan steps Flow2Action reads are made (the decoder is causal over steps: they equal the
        # whole plan's first steps): plan_steps 8 of 32 keeps a quarter of the plans' memory.
        plan_steps = cfg.plan_steps or None
        plan_mode = plans_mode(train, plan_bytes(tc, len(train.samples) + len(val.samples), plan_steps))
        by_id = {e.id: e for e in eps + unlabeled}
        for data, ids in ((train, train_ids + [e.id for e in unlabeled]), (val, val_ids or train_ids)):
            episodes = [by_id[i] for i in ids]
            if cfg.inputs == "policy":
                attach_policy_plans(tokenizer, policy_run, data, episodes, device, per_batch=plan_mode == "per_batch",
                                    steps=plan_steps, decoding=cfg.decoding)
            elif plan_mode == "per_batch":
                attach_recon_on_the_fly(tokenizer, data, episodes, device, steps=plan_steps)
            else:
                attach_reconstructions(tokenizer, data, episodes, device, steps=plan_steps)
    if tokenizer is None and cfg.flow_scale == 1.0:
        cfg = replace(cfg, flow_scale=float(max(np.concatenate([f.reshape(-1) for f in train.flows]).std(), 1e-3)))
    dev = resolve_device(device)
    torch.manual_seed(seed)
    model = Flow2Action(cfg, tasks or None, languages or None)
    vrows = np.arange(min(len(val.samples), 1024))

    batch = prefetching(lambda rows: f2a_batch(train, rows, cfg.horizon, torch.device("cpu")), train,
                        num_samples=len(train.samples), batch=cfg.batch, seed=seed, steps=steps)

    def loss(net, rows):
        flow_t, frame, act, mask, tid = (t.to(dev) for t in batch(rows))
        flow_t, frame = shift_plan(flow_t, frame, rows, cfg.shift, seed)
        pred = net(flow_t, frame, tid)
        value = masked_mse(pred, act[:, : pred.shape[1]], mask[:, : pred.shape[1]])
        return value, {"mse": value.item()}

    def evaluate(m):
        flow_t, frame, act, mask, tid = f2a_batch(val, vrows, cfg.horizon, dev)
        pred = m(flow_t, frame, tid)
        act, mask = act[:, : pred.shape[1]], mask[:, : pred.shape[1]]
        mae = ((pred - act).abs().mean(-1) * mask).sum() / mask.sum()
        zero = masked_mse(torch.zeros_like(act), act, mask)
        return {"mse": masked_mse(pred, act, mask).item(), "mae": mae.item(), "zero_mse": zero.item()}

    lineage = {"store": str(store.root), "flow": version, "tokenizer": str(tokenizer) if tokenizer else None,
               "embodiment": embodiment_record(eps),
               **({"policy": str(policy_run)} if cfg.inputs == "policy" else {}),
               **({"pseudo_labeler": str(out_dir / "labeler"), "pseudo_labeled_episodes": [e.id for e in unlabeled]}
                  if cfg.pseudo_label else {}),
               "tasks": tasks, "languages": languages, "train_episodes": train_ids, "val_episodes": val_ids}
    return run_training_stage(
        "flow2action", out_dir, cfg, model, loss, evaluate, len(train.samples), lineage, steps=steps,
        seed=seed, precision=precision, device=dev, resume=resume, on_log=on_log, checkpoint=checkpoint,
        plot_groups=[("action MSE", ["train_mse", "val_mse", "val_zero_mse"])],
        report_extra={"labeled_episodes": len(eps), **extra, **({"plans": plan_mode} if plan_mode else {})})


def action_free(store, flow: str) -> list[Episode]:
    """The episodes without actions that have ``flow``: what a pseudo-labeler can label."""
    return [ep for ep in store.episodes() if not ep.has_actions and ep.has_product("flow", flow)]


def same_arms(unlabeled: list[Episode], labeled: list[Episode]) -> list[Episode]:
    """The action-free episodes of the arms the labeled ones come from (a pseudo-labeler labels its own arm)."""
    arms = {robot_of(e) for e in labeled}
    return [e for e in unlabeled if robot_of(e) in arms]


def check_tasks_known(unlabeled: list[Episode], tasks: list[str]) -> None:
    """Pseudo-labeled episodes join a training set whose task ids name only the labeled episodes' tasks."""
    unknown = sorted({e.task or e.language for e in unlabeled} - set(tasks))
    if unknown:
        raise ConfigError(f"action-free episodes of tasks no labeled episode has: {', '.join(unknown)}")


def with_pseudo_labeled(train: ActionData, unlabeled: list[Episode], labeler: Flow2Action, label_flow: str,
                        flow: str | None, resolution: int, image_size: int, tasks: list[str]) -> ActionData:
    """``train`` joined by the ``unlabeled`` episodes, their actions from ``labeler`` on ``label_flow``, loaded as
    ``train`` is (streamed or in memory; ``flow``: the flow version the data carries, None for BC)."""
    load = stream_actions if is_streamed(train) else load_actions
    pseudo = load(unlabeled, flow, resolution, image_size, tasks, actions=label_episodes(labeler, unlabeled, label_flow))
    return join(train, pseudo)


def _pseudo_labeler(store_path: Any, out: Path, cfg: Flow2ActionConfig, flow: str, tokenizer: Path | None,
                    steps: int, seed: int, device: str, precision: str, val_ids: list[str],
                    embodiment: str | list[str] | None = None) -> tuple[Flow2Action, dict[str, Any]]:
    """The labeler of ``pseudo_label``: Flow2Action on the store's flow, same sizes, steps, seed and split (its
    validation episodes are Flow2Action's). A finished one in ``out`` is reused; an interrupted one resumed."""
    want = replace(cfg, inputs="flow", pseudo_label=False, task_embedding="none", decoding="greedy")
    if not (out / "report.json").is_file():
        train_flow2action(store_path, out, want, flow=flow, tokenizer=tokenizer, steps=steps, seed=seed,
                          device=device, precision=precision, resume=has_checkpoint(out), embodiment=embodiment)
    labeler, ckpt = load_flow2action(out, device)
    report = json.loads((out / "report.json").read_text())
    # a labeler left by an earlier run of other settings is not reused (flow_scale: set from the data without a
    # tokenizer)
    had = labeler.cfg.to_dict()  # a checkpoint from before an option was added: its default
    other = [k for k, v in want.to_dict().items() if k != "flow_scale" and had[k] != v]
    other += ["steps"] if report.get("steps") != steps else []
    other += ["split (seed)"] if ckpt["data"]["val_episodes"] != val_ids else []
    other += ["flow"] if ckpt["data"]["flow"] != flow else []
    if other:
        raise ConfigError(f"{out}: a pseudo-labeler trained with other {', '.join(other)}; delete it to retrain")
    return labeler, {"labeler_val_mse": report.get("val_mse")}


def plans_mode(train: ActionData, need: int) -> str:
    """``precomputed`` when every plan (``need`` bytes) fits the streaming loader's cache budget, or the data is in
    memory anyway; else ``per_batch``."""
    loader = LoaderConfig.from_env()
    mode = "per_batch" if is_streamed(train) and need > loader.cache_mb * 2**20 else "precomputed"
    log.info("Flow2Action plans: %s (%.0f MB for all, cache %.0f MB)", mode, need / 2**20, loader.cache_mb)
    return mode


def load_flow2action(run_dir: Path, device: str = "cpu") -> tuple[Flow2Action, dict[str, Any]]:
    return load_trained(run_dir, "flow2action", lambda c: Flow2Action(Flow2ActionConfig(**c["config"]),
                                                                       c["data"].get("tasks"),
                                                                       c["data"].get("languages")), device)


def bc_batch(data: ActionData, rows: np.ndarray, chunk: int, device: torch.device):
    imgs, tids, acts, masks = [], [], [], []
    for e, t in data.samples[rows]:
        a, m = take_padded(data.actions[e], int(t), chunk)
        imgs.append(data.frames[e][t])
        tids.append(data.task_ids[e])
        acts.append(a)
        masks.append(m)
    to = lambda x: torch.from_numpy(np.stack(x)).to(device)  # noqa: E731
    return to(imgs).permute(0, 3, 1, 2), to(np.array(tids)), to(acts).float(), to(masks).float()


def train_bc(store_path: Any, out_dir: Path, cfg: BCConfig, *, steps: int = 1000, seed: int = 0,
             device: str = "auto", resume: bool = False, precision: str = "fp32",
             on_log: LogFn | None = None, checkpoint: Cadence | None = None,
             pseudo_labeler: Path | None = None, embodiment: str | list[str] | None = None) -> RunResult:
    """BC on the action-labeled episodes; with ``pseudo_labeler`` (a Flow2Action run trained on the store's
    flow, such as a ``pseudo_label`` run's ``labeler``) also on the action-free episodes with that flow, their
    actions inferred by it (VPT's recipe; validation stays on held-out labeled episodes)."""
    out_dir = Path(out_dir)
    check_fresh(out_dir, resume)
    store = open_store(store_path)
    eps = select_embodiment(labeled_episodes(store, None), embodiment, what="BC", actions=True, where=str(store.root))
    tasks, languages = task_names(eps)
    train, val, train_ids, val_ids = split_actions(eps, None, 0, cfg.image_size, tasks, seed)
    cfg = replace(cfg, action_dim=int(train.actions[0].shape[1]))
    extra: dict[str, Any] = {}
    if pseudo_labeler is not None:
        labeler, ckpt = load_flow2action(pseudo_labeler, device)
        if ckpt["config"]["inputs"] != "flow":
            raise ConfigError(f"{pseudo_labeler}: a pseudo-labeler is a Flow2Action trained on the store's flow "
                              f"(inputs flow), not {ckpt['config']['inputs']!r}")
        if set(ckpt["data"]["train_episodes"]) & set(val_ids):
            raise ConfigError(f"{pseudo_labeler} was trained on BC's validation episodes (another seed's split)")
        flow = ckpt["data"]["flow"]
        unlabeled = same_arms(action_free(store, flow), eps)
        check_tasks_known(unlabeled, tasks)
        train = with_pseudo_labeled(train, unlabeled, labeler, flow, None, 0, cfg.image_size, tasks)
        extra = {"pseudo_labeled_episodes": len(unlabeled), "pseudo_labeler": str(pseudo_labeler)}
    dev = resolve_device(device)
    torch.manual_seed(seed)
    model = BCPolicyNet(cfg, tasks, languages)
    vrows = np.arange(min(len(val.samples), 1024))

    batch = prefetching(lambda rows: bc_batch(train, rows, cfg.chunk, torch.device("cpu")), train,
                        num_samples=len(train.samples), batch=cfg.batch, seed=seed, steps=steps)

    def loss(net, rows):
        img, tid, act, mask = (t.to(dev) for t in batch(rows))
        (img,) = random_shift((img,), rows, cfg.shift, seed)
        value = masked_mse(net(img, tid), act, mask)
        return value, {"mse": value.item()}

    def evaluate(m):
        img, tid, act, mask = bc_batch(val, vrows, cfg.chunk, dev)
        return {"mse": masked_mse(m(img, tid), act, mask).item()}

    lineage = {"store": str(store.root), "embodiment": embodiment_record(eps), "tasks": tasks, "languages": languages,
               "train_episodes": train_ids, "val_episodes": val_ids, **extra}
    return run_training_stage(
        "bc", out_dir, cfg, model, loss, evaluate, len(train.samples), lineage, steps=steps,
        seed=seed, precision=precision, device=dev, resume=resume, on_log=on_log, checkpoint=checkpoint,
        plot_groups=[("action MSE", ["train_mse", "val_mse"])], report_extra=extra)


def load_bc(run_dir: Path, device: str = "cpu") -> tuple[BCPolicyNet, dict[str, Any]]:
    return load_trained(run_dir, "bc", lambda c: BCPolicyNet(BCConfig(**c["config"]), c["data"]["tasks"],
                                                             c["data"]["languages"]), device)
