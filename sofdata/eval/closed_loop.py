"""The full SOF chain as a bench policy: frame -> skill tokens -> decoded flow plan -> actions.

Every ``execute_steps`` actions (QueST: 8 of a 32-step chunk) the policy
replans from the current frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.eval.bench import Observation, task_seed
from sofdata.policy.train import load_bc, load_flow2action, load_policy
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer
from sofdata.store.frames import resize_frames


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
        img = resize_frames(image[None], size).transpose(0, 3, 1, 2)
        return torch.from_numpy(np.ascontiguousarray(img)).to(self.device).expand(copies, -1, -1, -1)

    @torch.no_grad()
    def tokens(self, image: np.ndarray, task: str) -> torch.Tensor:
        """-> tokens (samples, n) for one frame (its observation encoded once, shared by the samples)."""
        tid = self.policy.task.index([task]).to(self.device)
        ctx = self.policy.context(self._tensor(image, self.policy.cfg.image_size), tid)
        return self.policy.generate_from(ctx.expand(self.samples, -1, -1), mode=self.decoding,
                                         generator=self.generator)


class SOFPolicy(TokenPlanner):
    """frame -> skill tokens -> decoded flow plan -> Flow2Action -> actions."""

    def __init__(self, tokenizer, policy, flow2action, execute_steps: int = 8, decoding: str = "topk",
                 seed: int = 0, samples: int = 1) -> None:
        super().__init__(policy, execute_steps, decoding, seed, samples)
        self.tokenizer, self.f2a = tokenizer, flow2action

    @classmethod
    def from_runs(cls, tokenizer: Path, policy_run: Path, flow2action: Path, *, device: str = "cpu",
                  execute_steps: int | None = None, decoding: str = "topk", samples: int = 1) -> SOFPolicy:
        tok, _ = load_tokenizer(tokenizer, device)
        pol, _ = load_policy(policy_run, device)
        f2a, _ = load_flow2action(flow2action, device)
        return cls(tok, pol, f2a, execute_steps or 8, decoding, samples=samples)

    @torch.no_grad()
    def plans(self, image: np.ndarray, task: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (samples,n), flow plans (samples,H,R,R,2) px)."""
        tokens = self.tokens(image, task).cpu().numpy()
        return tokens, decode_plan(self.tokenizer, tokens, np.repeat(image[None], len(tokens), 0), self.device)

    def plan(self, image: np.ndarray, task: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (n,), flow plan (H,R,R,2) px) of the first sampled sequence."""
        tokens, plans = self.plans(image, task)
        return tokens[0], plans[0]

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        _, plans = self.plans(obs.image, obs.task)
        actions = self.f2a(torch.from_numpy(plans).to(self.device),
                           self._tensor(obs.image, self.f2a.image_size, len(plans))).mean(0)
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
        img = resize_frames(obs.image[None], self.net.cfg.image_size).transpose(0, 3, 1, 2)
        tid = self.net.task.index([obs.task]).to(self.device)
        return self.net(torch.from_numpy(np.ascontiguousarray(img)).to(self.device), tid)[0, : self.execute_steps].cpu().numpy()
