"""SOF with the expert's skills: how far the chain after the skill policy gets with perfect skills (MetaWorld).

At each replanning point the scripted expert is run from a copy of the rollout's state in a twin
simulator (``MetaWorldTask.copy_state_to``, as ``--visited`` does) for one tokenizer segment, rendered
like the rollout; the tokenizer's own flow estimator (from its lineage) turns those frames into flow,
the tokenizer encodes it, and its tokens go through the same decoder and Flow2Action as SOF's. The
rollout differs from SOF's only in where the tokens come from. With a Flow2Action trained on the
tokenizer's reconstructions (``inputs: recon``), ``oracle`` minus ``sof`` is the success the skill policy
costs in closed loop, and 1 minus ``oracle`` what the tokenizer and Flow2Action cost. A Flow2Action
trained on the skill policy's own plans (``inputs: policy``) has learned to read those plans, and can
score lower on the expert's (measured on MT9-cpu: 0.54 vs SOF's 0.72), so it is no upper bound. The
expert sees privileged state; nothing here is a deployable policy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from sofdata.errors import ConfigError
from sofdata.eval.bench import Observation
from sofdata.eval.closed_loop import frame_tensor
from sofdata.policy.train import load_flow2action
from sofdata.skills.segments import resize_flow
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer
from sofdata.store.frames import resize_frames


class OracleSkillPolicy:
    """Flow2Action on the decoded tokens of the scripted expert's own future from the current state."""

    def __init__(self, tokenizer, tokenizer_ckpt: dict[str, Any], flow2action, execute_steps: int | None = None) -> None:
        from sofdata.flow.base import load_estimator
        from sofdata.flow.stage import FlowConfig

        record = tokenizer_ckpt["data"].get("flow_record") or {}
        self.flow_cfg = FlowConfig.from_record(record.get("config") or {})
        if self.flow_cfg.stride != 1:
            raise ConfigError(f"--policy oracle: the tokenizer's flow has stride {self.flow_cfg.stride}; "
                              "it needs one flow field per frame (stride 1)")
        name = (record.get("estimator") or {}).get("name") or self.flow_cfg.estimator
        self.estimator = load_estimator(name, **self.flow_cfg.options)
        self.tokenizer, self.f2a = tokenizer, flow2action
        self.execute_steps = execute_steps or flow2action.steps
        self.device = next(flow2action.parameters()).device
        self.env: Any = None
        self.twin: Any = None
        self.episode = self.reset_seed = 0

    @classmethod
    def from_runs(cls, tokenizer: Path, flow2action: Path, *, device: str = "cpu",
                  execute_steps: int | None = None) -> OracleSkillPolicy:
        tok, ckpt = load_tokenizer(tokenizer, device)
        f2a, _ = load_flow2action(flow2action, device)
        return cls(tok, ckpt, f2a, execute_steps)

    def bind(self, env: Any, episode: int, reset_seed: int) -> None:
        """The rollout's simulator and its episode (``bench.evaluate_policy`` calls this after each reset)."""
        from sofdata.sim.metaworld_env import MetaWorldTask

        if self.twin is None or self.twin.task != env.task:
            self.release()
            self.twin = MetaWorldTask(env.task, seed=env.seed, camera=env.camera, size=env.size, split=env.split)
        self.env, self.episode, self.reset_seed = env, episode, reset_seed

    @torch.no_grad()
    def expert_tokens(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """-> (tokens (n,), the expert's frames (horizon + gap, h, w, 3)) from the rollout's current state."""
        if self.env is None:
            raise ConfigError("--policy oracle runs only inside a MetaWorld evaluation (it needs the simulator)")
        tc, gap = self.tokenizer.cfg, self.flow_cfg.gap_at(1.0 / self.env.dt)
        self.twin.reset(self.episode, self.reset_seed)
        self.env.copy_state_to(self.twin)
        frames, _ = self.twin.expert_future(obs.state, tc.horizon + gap - 1)
        small = resize_frames(frames, self.flow_cfg.size_hw)  # the flow version's frame size (None: as rendered)
        flow = self.estimator(small[: tc.horizon], small[gap : gap + tc.horizon])  # (H,h,w,2) px
        flow = resize_flow(flow, tc.resolution) / tc.flow_scale
        x = torch.from_numpy(np.ascontiguousarray(flow.transpose(0, 3, 1, 2)[None])).float().to(self.device)
        _, idx = self.tokenizer.encode(x)
        return idx[0].cpu().numpy(), frames

    @torch.no_grad()
    def __call__(self, obs: Observation) -> np.ndarray:
        tokens, _ = self.expert_tokens(obs)
        plan = decode_plan(self.tokenizer, tokens[None], obs.image[None], self.device, steps=self.f2a.steps)
        image = frame_tensor(obs.image, self.f2a.image_size, self.device)
        actions = self.f2a(torch.from_numpy(plan).to(self.device), image,
                           self.f2a.task_ids([obs.task], self.device))[0]
        return actions[: self.execute_steps].cpu().numpy()

    def release(self) -> None:
        """Close the twin simulator (``bench.evaluate_policy`` calls this after each task)."""
        if self.twin is not None:
            self.twin.close()
            self.twin = None
        self.env = None
