"""The full SOF chain as a bench policy: frame -> skill tokens -> decoded flow plan -> actions.

Every ``execute_steps`` actions (QueST: 8 of a 32-step chunk) the policy
replans from the current frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sofdata.eval.bench import Observation, task_seed
from sofdata.policy.train import load_bc, load_flow2action, load_policy
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer
from sofdata.store.frames import resize_frames


class SOFPolicy:
    def __init__(self, tokenizer, policy, flow2action, execute_steps: int = 8, decoding: str = "topk",
                 seed: int = 0) -> None:
        self.tokenizer, self.policy, self.f2a = tokenizer, policy, flow2action
        self.execute_steps = execute_steps
        self.decoding = decoding
        self.device = next(policy.parameters()).device
        self.seed = seed
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def seed_task(self, task: str) -> None:
        """Top-k decoding restarts from a per-task seed (``bench.evaluate_policy``)."""
        self.generator.manual_seed(self.seed * 1_000_003 + task_seed(task))

    @classmethod
    def from_runs(cls, tokenizer: Path, policy_run: Path, flow2action: Path, *, device: str = "cpu",
                  execute_steps: int | None = None, decoding: str = "topk") -> "SOFPolicy":
        tok, _ = load_tokenizer(tokenizer, device)
        pol, _ = load_policy(policy_run, device)
        f2a, _ = load_flow2action(flow2action, device)
        return cls(tok, pol, f2a, execute_steps or 8, decoding)

    def reset(self, task: str) -> None:
        pass

    @torch.no_grad()
    def plan(self, image: np.ndarray, task: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (n,), flow plan (H,R,R,2) px)."""
        img = resize_frames(image[None], self.policy.cfg.image_size).transpose(0, 3, 1, 2)
        tid = self.policy.task.index([task]).to(self.device)
        tokens = self.policy.generate(torch.from_numpy(np.ascontiguousarray(img)).to(self.device), tid,
                                      mode=self.decoding, generator=self.generator)
        plan = decode_plan(self.tokenizer, tokens.cpu().numpy(), image[None], self.device)
        return tokens[0].cpu().numpy(), plan[0]

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        _, plan = self.plan(obs.image, obs.task)
        r = self.f2a.image_size
        frame = resize_frames(obs.image[None], r).transpose(0, 3, 1, 2)
        actions = self.f2a(torch.from_numpy(plan[None]).to(self.device),
                           torch.from_numpy(np.ascontiguousarray(frame)).to(self.device))[0]
        return actions[: self.execute_steps].cpu().numpy()


class BCPolicy:
    def __init__(self, net, execute_steps: int | None = None) -> None:
        self.net = net
        self.execute_steps = execute_steps or net.cfg.chunk
        self.device = next(net.parameters()).device

    @classmethod
    def from_run(cls, run: Path, *, device: str = "cpu", execute_steps: int | None = None) -> "BCPolicy":
        net, _ = load_bc(run, device)
        return cls(net, execute_steps)

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        img = resize_frames(obs.image[None], self.net.cfg.image_size).transpose(0, 3, 1, 2)
        tid = self.net.task.index([obs.task]).to(self.device)
        return self.net(torch.from_numpy(np.ascontiguousarray(img)).to(self.device), tid)[0, : self.execute_steps].cpu().numpy()
