"""The full SOF chain as a bench policy: frame -> skill tokens -> decoded flow plan -> actions.

Every ``execute_steps`` actions (QueST: 8 of a 32-step chunk) the policy
replans from the current frame.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.eval.bench import Observation, task_seed
from sofdata.policy.skill_gpt import plan_tokens
from sofdata.policy.train import load_bc, load_flow2action, load_policy
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer
from sofdata.store.frames import resize_frames

log = logging.getLogger(__name__)


def frame_tensor(image: np.ndarray, size: int, device: torch.device) -> torch.Tensor:
    """One (h,w,3) uint8 frame -> (1,3,size,size) uint8 tensor on ``device``, as the models read it."""
    img = resize_frames(image[None], size).transpose(0, 3, 1, 2)
    return torch.from_numpy(np.ascontiguousarray(img)).to(device)


class TokenPlanner:
    """Replans every ``execute_steps`` actions: the skill policy decodes tokens for the current frame.

    ``samples`` > 1 (``topk`` decoding only): decode that many token sequences for the frame and
    execute the mean of their actions, a Monte Carlo estimate of the action expected under the policy's
    token distribution (one greedy sequence commits to the arg-max code even where the policy is unsure).
    """

    def __init__(self, policy, execute_steps: int, decoding: str, seed: int = 0, samples: int = 1) -> None:
        if samples < 1:
            raise ConfigError(f"samples {samples}: expected at least 1")
        if samples > 1 and decoding != "topk":
            raise ConfigError(f"samples {samples} needs topk decoding (greedy and beam give one sequence), "
                              f"got {decoding!r}")
        self.policy, self.execute_steps, self.decoding, self.samples = policy, execute_steps, decoding, samples
        self.device = next(policy.parameters()).device
        self.seed = seed
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def seed_task(self, task: str) -> None:
        """Top-k decoding restarts from a per-task seed (``bench.evaluate_policy``)."""
        self.generator.manual_seed(self.seed * 1_000_003 + task_seed(task))

    def reset(self, task: str) -> None:
        pass

    def _tensor(self, image: np.ndarray, size: int, copies: int = 1) -> torch.Tensor:
        return frame_tensor(image, size, self.device).expand(copies, -1, -1, -1)

    @torch.no_grad()
    def tokens(self, image: np.ndarray, task: str, count: int | None = None) -> torch.Tensor:
        """-> tokens (samples, n) for one frame (its observation encoded once, shared by the samples);
        ``count`` (greedy): only the first ``count`` (see ``SkillGPT.generate_from``)."""
        mode = "greedy" if self.decoding == "expected" else self.decoding  # expected: its greedy sequence
        return self.policy.generate_from(self._context(image, task), mode=mode, generator=self.generator,
                                         count=count)

    def _context(self, image: np.ndarray, task: str) -> torch.Tensor:
        tid = self.policy.task.index([task]).to(self.device)
        ctx = self.policy.context(self._tensor(image, self.policy.cfg.image_size), tid)
        return ctx.expand(self.samples, -1, -1)

    @torch.no_grad()
    def codes(self, image: np.ndarray, task: str, count: int | None = None) -> np.ndarray:
        """What the tokenizer decodes for one frame: the tokens (samples, n) or, ``expected`` decoding, each
        token's code distribution along the greedy sequence (1, n, V); ``count``: only the first ``count``."""
        return self.policy.plan_codes(self._context(image, task), self.decoding, self.generator,
                                      count).cpu().numpy()


def acting_tokens(tokenizer_cfg, plan_steps: int, num_tokens: int) -> int | None:
    """How many leading tokens the first ``plan_steps`` decoded plan steps depend on: with a causal
    decoder (``causal_decode``) step t reads codes j <= t // (horizon / n); None (all) otherwise."""
    if not getattr(tokenizer_cfg, "causal_decode", False) or plan_steps >= tokenizer_cfg.horizon:
        return None
    ds = tokenizer_cfg.horizon // num_tokens
    return min(num_tokens, (plan_steps - 1) // ds + 1)


class SOFPolicy(TokenPlanner):
    """frame -> skill tokens -> decoded flow plan -> Flow2Action -> actions."""

    def __init__(self, tokenizer, policy, flow2action, execute_steps: int = 8, decoding: str = "topk",
                 seed: int = 0, samples: int = 1) -> None:
        super().__init__(policy, execute_steps, decoding, seed, samples)
        self.tokenizer, self.f2a = tokenizer, flow2action
        trained = getattr(flow2action.cfg, "decoding", "greedy")
        if getattr(flow2action.cfg, "inputs", "flow") == "policy" and decoding != trained:
            log.warning("Flow2Action was trained on the skill policy's %s plans; this closed loop decodes %s",
                        trained, decoding)
        self.acting_tokens = acting_tokens(tokenizer.cfg, flow2action.steps, policy.cfg.num_tokens) \
            if decoding in ("greedy", "expected") else None

    @classmethod
    def from_runs(cls, tokenizer: Path, policy_run: Path, flow2action: Path, *, device: str = "cpu",
                  execute_steps: int | None = None, decoding: str = "topk", samples: int = 1) -> SOFPolicy:
        tok, _ = load_tokenizer(tokenizer, device)
        pol, _ = load_policy(policy_run, device)
        f2a, _ = load_flow2action(flow2action, device)
        return cls(tok, pol, f2a, execute_steps or 8, decoding, samples=samples)

    @torch.no_grad()
    def plans(self, image: np.ndarray, task: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (samples,n), flow plans (samples,H,R,R,2) px); ``expected`` decoding: the greedy tokens
        beside the plan of their expected codes."""
        codes = self.codes(image, task)
        return plan_tokens(codes), decode_plan(self.tokenizer, codes, np.repeat(image[None], len(codes), 0), self.device)

    def plan(self, image: np.ndarray, task: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (n,), flow plan (H,R,R,2) px) of the first sampled sequence."""
        tokens, plans = self.plans(image, task)
        return tokens[0], plans[0]

    @torch.no_grad()
    def acting_plans(self, image: np.ndarray, task: str) -> np.ndarray:
        """The first ``f2a.steps`` steps of the flow plans (samples,steps,R,R,2), the only ones Flow2Action
        reads, decoded alone (the decoder is causal over steps). With greedy decoding and a causal tokenizer
        decoder, from the only tokens those steps depend on (the rest padded with the last decoded one, which
        the decoder's mask hides from them). They equal the first steps of ``plans``, so the actions are
        those of the whole plan (``plans`` gives the whole plan)."""
        if self.acting_tokens is None:
            codes = self.codes(image, task)
        else:
            head = self.codes(image, task, count=self.acting_tokens)
            n = self.policy.cfg.num_tokens
            codes = np.concatenate([head, np.repeat(head[:, -1:], n - head.shape[1], 1)], 1)
        return decode_plan(self.tokenizer, codes, np.repeat(image[None], len(codes), 0), self.device,
                           steps=self.f2a.steps)

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        plans = self.acting_plans(obs.image, obs.task)
        actions = self.f2a(torch.from_numpy(plans).to(self.device),
                           self._tensor(obs.image, self.f2a.image_size, len(plans)),
                           self.f2a.task_ids([obs.task] * len(plans), self.device)).mean(0)
        return actions[: self.execute_steps].cpu().numpy()


class BCPolicy:
    def __init__(self, net, execute_steps: int | None = None) -> None:
        self.net = net
        self.execute_steps = execute_steps or net.cfg.chunk
        self.device = next(net.parameters()).device

    @classmethod
    def from_run(cls, run: Path, *, device: str = "cpu", execute_steps: int | None = None) -> BCPolicy:
        net, _ = load_bc(run, device)
        return cls(net, execute_steps)

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        tid = self.net.task.index([obs.task]).to(self.device)
        img = frame_tensor(obs.image, self.net.cfg.image_size, self.device)
        return self.net(img, tid)[0, : self.execute_steps].cpu().numpy()


class TemporalEnsemble:
    """ACT's temporal ensembling for any chunking policy: replan every ``every`` steps, and execute for
    each step the weighted mean of every plan made so far that covers it, weight ``exp(-m * i)`` for the
    i-th oldest of them (older plans weigh more; ACT's m = 0.01). ``policy`` returns its whole plan
    (8 actions for SOF with ``plan_steps 8``, BC's chunk); with ``every`` 4, each executed action is then
    the mean of two plans made 4 steps apart, so one replanning step's wrong tokens move the robot half as
    far. The same wrapper serves every policy of an evaluation, BC included."""

    def __init__(self, policy, every: int, m: float = 0.01) -> None:
        if every < 1:
            raise ConfigError(f"temporal ensemble: replan every {every} steps, expected at least 1")
        self.policy, self.every, self.m = policy, int(every), float(m)
        self.plans: list[tuple[int, np.ndarray]] = []  # (step made at, (K,A) actions), oldest first

    def seed_task(self, task: str) -> None:
        if hasattr(self.policy, "seed_task"):
            self.policy.seed_task(task)

    def reset(self, task: str) -> None:
        self.plans = []
        if hasattr(self.policy, "reset"):
            self.policy.reset(task)

    def bind(self, env, episode: int, reset_seed: int) -> None:
        if hasattr(self.policy, "bind"):  # the wrapped policy reads the simulator (eval.oracle)
            self.policy.bind(env, episode, reset_seed)

    def release(self) -> None:
        if hasattr(self.policy, "release"):
            self.policy.release()

    def __call__(self, obs: Observation) -> np.ndarray:
        t = int(obs.step)
        if self.plans and t <= self.plans[-1][0]:  # a new episode without reset(): nothing carries over
            self.plans = []
        plan = np.atleast_2d(np.asarray(self.policy(obs), dtype=np.float32))
        self.plans = [(s, p) for s, p in self.plans if s + len(p) > t] + [(t, plan)]
        out = []
        for u in range(t, t + min(self.every, len(plan))):
            cover = [p[u - s] for s, p in self.plans if s <= u < s + len(p)]
            w = np.exp(-self.m * np.arange(len(cover), dtype=np.float32))
            out.append((w[:, None] * np.stack(cover)).sum(0) / w.sum())
        return np.stack(out)
