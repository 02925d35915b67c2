"""Where the chain loses once the closed loop drifts: the decomposition on the states rollouts visit (MetaWorld).

``policy.offline_eval`` scores the links of the SOF chain on held-out demonstrations: the states a
policy starts from. In closed loop it soon leaves them, and the offline figures no longer say which
link fails. With ``evaluate --visited K``, at every K-th replanning point of each rollout the scripted
expert is run from a copy of the visited state for the tokenizer's horizon, rendered like the rollout:
a twin simulator (same task, goal and reset seed) is put in the rollout's exact state
(``MetaWorldTask.copy_state_to``), so the rollout itself is unchanged. Each such future is an
action-labeled episode of ``visited.zarr`` beside the results: DAgger's relabelling, used to measure
only; nothing is trained on it.

After the rollouts that store gets the tokenizer's own flow version (its estimator and options, from the
tokenizer's lineage), and ``offline_eval.decompose`` scores it per recorded method and per window of
rollout steps: step 0 holds the evaluation's init states, later windows the states each policy
reached by itself. ``visited.md`` / ``visited.json`` hold the table.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import ConfigError
from sofdata.store import open_store

WINDOWS: tuple[tuple[int, int | None], ...] = ((0, 1), (1, 64), (64, 192), (192, None))  # rollout steps [lo, hi)
STORE_NAME = "visited.zarr"


def window_name(lo: int, hi: int | None) -> str:
    return "step 0" if (lo, hi) == (0, 1) else (f"steps {lo}-{hi - 1}" if hi is not None else f"steps >= {lo}")


@dataclass(frozen=True)
class VisitedSpec:
    """Record the expert's future every ``every`` replanning points, ``frames - 1`` steps long, into ``store``."""

    store: str
    every: int
    frames: int

    def recorder(self, env: Any, method: str) -> VisitedRecorder:
        return VisitedRecorder(self, env, method)


def prepare(out_dir: Path, every: int, tokenizer: Path | None) -> VisitedSpec:
    """A fresh visited store under ``out_dir`` (a rerun replaces the last one) and how long each future is:
    enough frames for one tokenizer segment of its flow version (horizon pairs at its stride and gap)."""
    from sofdata.skills.train import load_tokenizer

    if every < 1:
        raise ConfigError(f"--visited {every}: expected at least 1 (every k-th replanning point)")
    if tokenizer is None:
        raise ConfigError("--visited needs --tokenizer RUN (its horizon and flow version define the futures)")
    tok, ckpt = load_tokenizer(tokenizer, "cpu")
    cfg = (ckpt["data"].get("flow_record") or {}).get("config") or {}
    stride, gap = int(cfg.get("stride") or 1), int(cfg.get("gap") or cfg.get("stride") or 1)
    if cfg.get("gap_seconds"):
        raise ConfigError("--visited: the tokenizer's flow uses --gap-seconds; give the flow a frame gap instead")
    store = Path(out_dir) / STORE_NAME
    shutil.rmtree(store, ignore_errors=True)
    open_store(store, create=True)
    return VisitedSpec(str(store), every, (tok.cfg.horizon - 1) * stride + gap + 1)


class VisitedRecorder:
    """Writes the expert's future from one task's visited states (``bench.evaluate_policy`` calls ``visit``)."""

    def __init__(self, spec: VisitedSpec, env: Any, method: str) -> None:
        self.spec, self.env, self.method = spec, env, method
        self.store = open_store(spec.store)
        self.twin: Any = None

    def visit(self, obs: np.ndarray, episode: int, reset_seed: int, step: int, plan: int) -> None:
        if plan % self.spec.every:
            return
        from sofdata.sim.metaworld_env import MetaWorldTask, camera_transform, instruction

        env = self.env
        if self.twin is None:
            self.twin = MetaWorldTask(env.task, seed=env.seed, camera=env.camera, size=env.size, split=env.split)
        self.twin.reset(episode, reset_seed)
        env.copy_state_to(self.twin)
        frames, actions = self.twin.expert_future(obs, self.spec.frames - 1)
        eid = f"{self.method}.{env.task}.e{episode:03d}.t{step:03d}"
        meta = {"source": f"visited://{eid}", "source_kind": "visited", "source_fingerprint": eid, "source_key": eid,
                "language": instruction(env.task), "fps": 1.0 / env.dt, "camera": env.camera, "task": env.task,
                "transform": camera_transform(env.camera), "extra": {"method": self.method, "episode": episode, "step": step,
                                                 "reset_seed": reset_seed}}
        with self.store.episode_writer(eid, meta, frame_codec="raw") as writer:
            writer.append_frames(frames, np.arange(len(frames)) * env.dt)
            writer.set_actions(actions, heldout=False)
            writer.commit(overwrite=True)

    def close(self) -> None:
        if self.twin is not None:
            self.twin.close()
            self.twin = None


def score_visited(spec: VisitedSpec, out_dir: Path, *, tokenizer: Path, policy_run: Path | None, flow2action: Path,
                  bc_run: Path | None, execute_steps: int | None, decoding: str, device: str = "cpu") -> dict[str, Any]:
    """The tokenizer's flow on the visited store, then the decomposition per method and window of steps;
    writes ``visited.json`` and ``visited.md`` to ``out_dir``."""
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.policy.offline_eval import decompose
    from sofdata.skills.train import load_tokenizer

    _, ckpt = load_tokenizer(tokenizer, "cpu")
    record = ckpt["data"].get("flow_record") or {}
    version = ckpt["data"]["flow"]
    rep = run_flow(spec.store, FlowConfig.from_record(record.get("config") or {}), name=version)
    if rep.errors:
        raise ConfigError(f"--visited: flow on the visited states failed: {rep.errors[0]}")
    store = open_store(spec.store)
    eps = store.episodes()
    decodings = ("greedy",) if decoding == "greedy" else (decoding, "greedy")
    table: dict[str, Any] = {"windows": [window_name(*w) for w in WINDOWS], "every": spec.every,
                             "flow_version": version, "methods": {}}
    for method in sorted({ep.meta["extra"]["method"] for ep in eps}):
        rows: dict[str, Any] = {}
        for lo, hi in WINDOWS:
            ids = [ep.id for ep in eps if ep.meta["extra"]["method"] == method
                   and lo <= ep.meta["extra"]["step"] and (hi is None or ep.meta["extra"]["step"] < hi)]
            if not ids:
                continue
            d = decompose(spec.store, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action,
                          bc_run=bc_run, episodes=ids, every=10**9, execute_steps=execute_steps or 8,
                          decodings=decodings, device=device, signal=False)
            rows[window_name(lo, hi)] = {"states": len(ids), "token_accuracy": d.notes.get("token_accuracy", {}),
                                         "links": [asdict(r) for r in d.rows]}
        table["methods"][method] = rows
    out_dir = Path(out_dir)
    (out_dir / "visited.json").write_text(json.dumps(table, indent=1))
    (out_dir / "visited.md").write_text(visited_markdown(table))
    return table


def visited_markdown(table: dict[str, Any]) -> str:
    lines = ["# The decomposition on the states the closed loop visits",
             "",
             (f"Executed-action MSE against the scripted expert's actions from each visited state (every "
              f"{table['every']}th replanning point; flow {table['flow_version']}). Step 0: the evaluation's init "
              "states; later windows: states the method's own rollouts reached."), ""]
    for method, rows in table["methods"].items():
        if not rows:
            continue
        windows = list(rows)
        links = [link["link"] for link in next(iter(rows.values()))["links"]]
        lines += [f"## states visited by {method}", "",
                  "| link | " + " | ".join(f"{w} ({rows[w]['states']})" for w in windows) + " |",
                  "|---|" + "---|" * len(windows)]
        for name in links:
            cells = []
            for w in windows:
                hit = next((link for link in rows[w]["links"] if link["link"] == name), None)
                cells.append("" if hit is None or hit["exec_mse"] is None else f"{hit['exec_mse']:.3f}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        acc = [f"{w}: " + ", ".join(f"{d} {a:.2f}" for d, a in rows[w]["token_accuracy"].items() if a is not None)
               for w in windows if rows[w]["token_accuracy"]]
        if acc:
            lines += ["", "Skill-policy token accuracy against the tokens of the expert's future: " + "; ".join(acc) + "."]
        lines.append("")
    return "\n".join(lines)
