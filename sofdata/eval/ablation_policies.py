"""The paper's ablations as bench policies: Skill2Action (``s2a``) and pixel skills + inverse dynamics (``pixels``).

Both replan like SOF (``closed_loop.SOFPolicy``): every ``execute_steps`` actions the skill policy
predicts tokens for the current frame. ``s2a`` maps them straight to actions; ``pixels`` decodes them
with the pixel tokenizer into H future frames and reads the actions off consecutive pairs with the IDM.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sofdata.eval.bench import Observation, task_seed
from sofdata.policy.idm import load_idm
from sofdata.policy.skill2action import load_skill2action
from sofdata.policy.train import load_policy
from sofdata.skills.pixels import decode_frames, load_pixel_tokenizer
from sofdata.store.frames import resize_frames


class _TokenPlanner:
    def __init__(self, policy, execute_steps: int, decoding: str, seed: int = 0) -> None:
        self.policy, self.execute_steps, self.decoding = policy, execute_steps, decoding
        self.device = next(policy.parameters()).device
        self.seed = seed
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def seed_task(self, task: str) -> None:
        self.generator.manual_seed(self.seed * 1_000_003 + task_seed(task))

    def reset(self, task: str) -> None:
        pass

    def _tensor(self, image: np.ndarray, size: int) -> torch.Tensor:
        img = resize_frames(image[None], size).transpose(0, 3, 1, 2)
        return torch.from_numpy(np.ascontiguousarray(img)).to(self.device)

    @torch.no_grad()
    def tokens(self, image: np.ndarray, task: str) -> torch.Tensor:
        tid = self.policy.task.index([task]).to(self.device)
        return self.policy.generate(self._tensor(image, self.policy.cfg.image_size), tid, mode=self.decoding,
                                    generator=self.generator)


class Skill2ActionPolicy(_TokenPlanner):
    """frame -> skill tokens -> Skill2Action -> actions (no flow)."""

    def __init__(self, policy, s2a, execute_steps: int = 8, decoding: str = "greedy") -> None:
        super().__init__(policy, execute_steps, decoding)
        self.s2a = s2a

    @classmethod
    def from_runs(cls, policy_run: Path, skill2action: Path, *, device: str = "cpu", execute_steps: int | None = None,
                  decoding: str = "greedy") -> Skill2ActionPolicy:
        pol, _ = load_policy(policy_run, device)
        s2a, _ = load_skill2action(skill2action, device)
        return cls(pol, s2a, execute_steps or 8, decoding)

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        tokens = self.tokens(obs.image, obs.task)
        actions = self.s2a(tokens, self._tensor(obs.image, self.s2a.image_size))[0]
        return actions[: self.execute_steps].cpu().numpy()


class PixelSkillPolicy(_TokenPlanner):
    """frame -> pixel-skill tokens -> decoded future frames -> inverse dynamics on consecutive pairs -> actions."""

    def __init__(self, tokenizer, policy, idm, execute_steps: int = 8, decoding: str = "greedy") -> None:
        super().__init__(policy, execute_steps, decoding)
        self.tokenizer, self.idm = tokenizer, idm

    @classmethod
    def from_runs(cls, tokenizer: Path, policy_run: Path, idm: Path, *, device: str = "cpu",
                  execute_steps: int | None = None, decoding: str = "greedy") -> PixelSkillPolicy:
        tok, _ = load_pixel_tokenizer(tokenizer, device)
        pol, _ = load_policy(policy_run, device)
        net, _ = load_idm(idm, device)
        return cls(tok, pol, net, execute_steps or 8, decoding)

    @torch.no_grad()
    def plan(self, image: np.ndarray, task: str) -> np.ndarray:
        """-> predicted future frames (H,R,R,3) uint8."""
        return decode_frames(self.tokenizer, self.tokens(image, task).cpu().numpy(), image[None], self.device)[0]

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        plan = torch.from_numpy(self.plan(obs.image, obs.task)).to(self.device).permute(0, 3, 1, 2)[None]
        frame = self._tensor(obs.image, self.idm.cfg.resolution)
        return self.idm.plan_actions(frame, plan)[0, : self.execute_steps].cpu().numpy()
