"""The paper's ablations as bench policies: Skill2Action (``s2a``) and pixel skills + inverse dynamics (``pixels``).

Both replan like SOF (``closed_loop.SOFPolicy``): every ``execute_steps`` actions the skill policy
predicts tokens for the current frame. ``s2a`` maps them straight to actions; ``pixels`` decodes them
with the pixel tokenizer into H future frames and reads the actions off consecutive pairs with the IDM.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sofdata.eval.bench import Observation
from sofdata.eval.closed_loop import TokenPlanner
from sofdata.policy.idm import load_idm
from sofdata.policy.skill2action import load_skill2action
from sofdata.policy.train import load_policy
from sofdata.skills.pixels import decode_frames, load_pixel_tokenizer


class Skill2ActionPolicy(TokenPlanner):
    """frame -> skill tokens -> Skill2Action -> actions (no flow)."""

    def __init__(self, policy, s2a, execute_steps: int = 8, decoding: str = "greedy", samples: int = 1) -> None:
        super().__init__(policy, execute_steps, decoding, samples=samples)
        self.s2a = s2a

    @classmethod
    def from_runs(cls, policy_run: Path, skill2action: Path, *, device: str = "cpu", execute_steps: int | None = None,
                  decoding: str = "greedy", samples: int = 1) -> Skill2ActionPolicy:
        pol, _ = load_policy(policy_run, device)
        s2a, _ = load_skill2action(skill2action, device)
        return cls(pol, s2a, execute_steps or 8, decoding, samples)

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        tokens = self.tokens(obs.image, obs.task)
        actions = self.s2a(tokens, self._tensor(obs.image, self.s2a.image_size, len(tokens))).mean(0)
        return actions[: self.execute_steps].cpu().numpy()


class PixelSkillPolicy(TokenPlanner):
    """frame -> pixel-skill tokens -> decoded future frames -> inverse dynamics on consecutive pairs -> actions."""

    def __init__(self, tokenizer, policy, idm, execute_steps: int = 8, decoding: str = "greedy",
                 samples: int = 1) -> None:
        super().__init__(policy, execute_steps, decoding, samples=samples)
        self.tokenizer, self.idm = tokenizer, idm

    @classmethod
    def from_runs(cls, tokenizer: Path, policy_run: Path, idm: Path, *, device: str = "cpu",
                  execute_steps: int | None = None, decoding: str = "greedy", samples: int = 1) -> PixelSkillPolicy:
        tok, _ = load_pixel_tokenizer(tokenizer, device)
        pol, _ = load_policy(policy_run, device)
        net, _ = load_idm(idm, device)
        return cls(tok, pol, net, execute_steps or 8, decoding, samples)

    @torch.no_grad()
    def plans(self, image: np.ndarray, task: str) -> np.ndarray:
        """-> predicted future frames (samples,H,R,R,3) uint8."""
        codes = self.codes(image, task)
        return decode_frames(self.tokenizer, codes, np.repeat(image[None], len(codes), 0), self.device)

    def plan(self, image: np.ndarray, task: str) -> np.ndarray:
        """-> predicted future frames (H,R,R,3) uint8 of the first sampled sequence."""
        return self.plans(image, task)[0]

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        plans = torch.from_numpy(self.plans(obs.image, obs.task)).to(self.device).permute(0, 1, 4, 2, 3)
        frame = self._tensor(obs.image, self.idm.cfg.resolution, len(plans))
        return self.idm.plan_actions(frame, plans).mean(0)[: self.execute_steps].cpu().numpy()
