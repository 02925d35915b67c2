"""Run a pipeline's stages in order, each skipped when its inputs are unchanged.

Each stage has a fingerprint: the hash of its options, the code version and
the fingerprint of the stage before it (ingest: of its source files), so a
change upstream makes everything downstream stale. The state of every stage
(fingerprint, when it ran, what it produced) is kept in
``<runs>/pipeline-state.json``. Inside a stage the work is incremental anyway
(ingest and flow only touch new episodes).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError, SofdataError
from sofdata.pipeline.spec import STAGES
from sofdata.store.lineage import code_version, config_hash
from sofdata.store.writer import write_json_atomic
from sofdata.train.runs import has_checkpoint

STATE_FILE = "pipeline-state.json"
Say = Callable[[str], None]


@dataclass
class StageStatus:
    stage: str
    state: str  # done | stale | missing | skipped-by-config
    ran_at: float | None
    summary: dict[str, Any]


class PipelineRun:
    def __init__(self, spec: dict[str, Any], say: Say = lambda _m: None) -> None:
        self.spec = spec
        self.store = Path(spec["store"])
        self.runs = Path(spec["runs"])
        self.say = say

    # state --------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.runs / STATE_FILE

    def load_state(self) -> dict[str, Any]:
        try:
            return json.loads(self.state_path.read_text())
        except FileNotFoundError:
            return {}

    def save_state(self, state: dict[str, Any]) -> None:
        write_json_atomic(self.state_path, state)

    def stages(self) -> list[str]:
        configured = self.spec["stages"]
        return [s for s in STAGES if s == "ingest" or s in configured]

    def options(self, stage: str) -> dict[str, Any]:
        return dict(self.spec["stages"].get(stage, {}) or {})

    # fingerprints ----------------------------------------------------------
    def ingest_fingerprint(self) -> str:
        from sofdata.sources.base import get_source

        prints = []
        for src in self.spec["sources"]:
            source = get_source(src["kind"], **src.get("options", {}))
            for unit in source.units([Path(p) for p in src.get("paths", [])]):
                try:
                    prints.append((unit.key, source.fingerprint(unit)))
                except (OSError, SofdataError):
                    prints.append((unit.key, "unreadable"))
        return config_hash({"sources": self.spec["sources"], "prints": sorted(prints), "store": str(self.store)})

    def fingerprints(self) -> dict[str, str]:
        out, upstream = {}, self.ingest_fingerprint()
        out["ingest"] = upstream
        for stage in self.stages()[1:]:
            upstream = config_hash({"stage": stage, "options": self.options(stage), "upstream": upstream,
                                    "code": code_version()})
            out[stage] = upstream
        return out

    def status(self) -> list[StageStatus]:
        state, prints = self.load_state(), self.fingerprints()
        result = []
        for stage in self.stages():
            rec = state.get(stage)
            if rec is None or rec.get("status") != "done":
                s = "missing"
            elif rec.get("fingerprint") != prints[stage]:
                s = "stale"
            else:
                s = "done"
            result.append(StageStatus(stage, s, rec.get("finished_at") if rec else None,
                                      rec.get("summary", {}) if rec else {}))
        return result

    # running -------------------------------------------------------------
    def run(self, *, until: str | None = None, start: str | None = None) -> dict[str, Any]:
        stages = self.stages()
        for name, value in (("--until", until), ("--from", start)):
            if value is not None and value not in stages:
                raise ConfigError(f"{name} {value!r}: not a stage of this pipeline ({', '.join(stages)})")
        state, prints = self.load_state(), self.fingerprints()
        forced = False
        for stage in stages:
            if start is not None and stage == start:
                forced = True
            rec = state.get(stage, {})
            fresh = rec.get("status") == "done" and rec.get("fingerprint") == prints[stage]
            if start is not None and not forced:
                if not fresh:
                    raise ConfigError(f"--from {start}: stage {stage!r} before it is not done; run without --from")
                continue
            if fresh and not forced:
                self.say(f"[{stage}] up to date, skipped")
            else:
                self.say(f"[{stage}] running")
                t0 = time.time()
                try:
                    summary = STAGE_FUNCS[stage](self, self.options(stage), state)
                except SofdataError as err:
                    state[stage] = {"status": "failed", "error": str(err), "finished_at": time.time()}
                    self.save_state(state)
                    raise SofdataError(f"stage {stage!r} failed: {err} (fix it and rerun: done stages are kept)") from err
                state[stage] = {"status": "done", "fingerprint": prints[stage], "finished_at": time.time(),
                                "seconds": round(time.time() - t0, 1), "summary": summary}
                self.save_state(state)
                self.say(f"[{stage}] done in {time.time() - t0:.0f} s")
            if stage == until:
                break
        return state

    def run_dir(self, name: str) -> Path:
        return self.runs / name


def _fresh_dir(path: Path) -> Path:
    """A stale training run is replaced: its inputs changed, so resuming it would be wrong."""
    if path.exists():
        shutil.rmtree(path)
    return path


def _ingest(run: PipelineRun, _opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.store.frames import parse_hw

    written = skipped = 0
    errors: list[str] = []
    for src in run.spec["sources"]:
        report = ingest(src["kind"], [Path(p) for p in src.get("paths", [])], run.store,
                        source_options=src.get("options", {}),
                        options=IngestOptions(resize_hw=parse_hw(src.get("resize")),
                                              frame_codec=src.get("frame_codec", "source")))
        written += len(report.written)
        skipped += len(report.skipped)
        errors += report.errors
    for line in errors:
        run.say(f"ERROR: {line}")
    if errors:
        raise SofdataError(f"{len(errors)} input(s) could not be ingested (listed above)")
    return {"written": written, "already_present": skipped}


def _flow(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.store.frames import parse_hw

    config = FlowConfig.from_options(opts.get("estimator", "auto"), preset=opts.get("preset"),
                                     weights=opts.get("weights"), device=opts.get("device", "auto"),
                                     precision=opts.get("precision", "fp32"), size_hw=parse_hw(opts.get("size")),
                                     stride=opts.get("stride", 1), batch=opts.get("batch"), gap=opts.get("gap"),
                                     gap_seconds=opts.get("gap_seconds"), encoding=opts.get("encoding", "fixed16"))
    report = run_flow(run.store, config, name=opts.get("name"))
    if report.errors:
        raise SofdataError("; ".join(report.errors[:3]))
    return {"version": report.version, "computed": len(report.computed), "skipped": len(report.skipped),
            "pairs_per_s": round(report.pairs / report.seconds, 1) if report.seconds else None}


def _training_common(opts: dict[str, Any]) -> dict[str, Any]:
    return {"steps": opts.get("steps", 1000), "seed": opts.get("seed", 0), "device": opts.get("device", "auto"),
            "precision": opts.get("precision", "fp32")}


def _train_tokenizer(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.skills.model import preset
    from sofdata.skills.train import train_tokenizer

    overrides = {k: opts[k] for k in ("resolution", "horizon", "moving_weight") if k in opts}
    res = train_tokenizer(run.store, _fresh_dir(run.run_dir("tokenizer")), preset(opts.get("preset", "paper"), **overrides),
                          flow=state.get("flow", {}).get("summary", {}).get("version"), **_training_common(opts))
    return {k: res.report.get(k) for k in ("steps", "val_l1_px", "val_zero_l1_px", "val_mean_l1_px", "val_code_usage",
                                           "val_perplexity", "seconds")}


def _tokenize(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.skills.tokenize import run_tokenize

    report = run_tokenize(run.store, run.run_dir("tokenizer"), stride=opts.get("stride", 1))
    if report.errors:
        raise SofdataError("; ".join(report.errors[:3]))
    return {"version": report.version, "encoded": len(report.computed), "segments": report.segments}


def _train_policy(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.skill_gpt import policy_preset
    from sofdata.policy.train import train_policy

    res = train_policy(run.store, _fresh_dir(run.run_dir("policy")), policy_preset(opts.get("preset", "paper")),
                       skills=state.get("tokenize", {}).get("summary", {}).get("version"), **_training_common(opts))
    return {k: res.report.get(k) for k in ("steps", "val_nll", "val_token_acc", "seconds")}


def _train_flow2action(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.flow2action import f2a_preset
    from sofdata.policy.train import train_flow2action

    overrides = {"inputs": opts.get("inputs", "recon"),  # measured (issue 15): recon beats flow in closed loop
                 "frame_size": opts.get("frame_size", 0)}
    res = train_flow2action(run.store, _fresh_dir(run.run_dir("flow2action")),
                            f2a_preset(opts.get("preset", "paper"), **overrides),
                            tokenizer=run.run_dir("tokenizer"), **_training_common(opts),
                            policy_run=run.run_dir("policy") if overrides["inputs"] == "policy" else None)
    return {k: res.report.get(k) for k in ("steps", "val_mse", "val_zero_mse", "val_mae", "labeled_episodes", "seconds")}


def _train_bc(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.bc import bc_preset
    from sofdata.policy.train import train_bc

    res = train_bc(run.store, _fresh_dir(run.run_dir("bc")), bc_preset(opts.get("preset", "paper")),
                   **_training_common(opts))
    return {k: res.report.get(k) for k in ("steps", "val_mse", "seconds")}


def _evaluate(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.eval.bench import to_markdown
    from sofdata.eval.evaluate import evaluate
    from sofdata.sim.metaworld_env import PAPER_TASKS

    env = opts.get("env", "metaworld")
    libero = env == "libero"
    # Default: the tasks the pipeline's MetaWorld (or LIBERO-sim) sources were generated for.
    source_tasks = [t for src in run.spec["sources"] if src["kind"] == ("libero-sim" if libero else "metaworld")
                    for t in src.get("options", {}).get("tasks", [] if libero else PAPER_TASKS) or []]
    tasks = opts.get("tasks") or list(dict.fromkeys(source_tasks)) or (None if libero else list(PAPER_TASKS))
    episodes = opts.get("episodes", None if libero else 25)
    ev = evaluate(opts.get("policies", ["sof", "bc"]), run.run_dir("eval"), tasks=tasks, episodes=episodes,
                  tokenizer=run.run_dir("tokenizer"), policy_run=run.run_dir("policy"),
                  flow2action=run.run_dir("flow2action"), bc_run=run.run_dir("bc"), device="auto",
                  execute_steps=opts.get("execute_steps"), decoding=opts.get("decoding", "greedy"),
                  camera=opts.get("camera", "agentview" if libero else "corner"), size=opts.get("size", 128),
                  max_steps=opts.get("max_steps", None if libero else 500), videos=opts.get("videos", 1),
                  env=env, suite=opts.get("suite", "libero_goal"), init_states=opts.get("init_states", 50),
                  on_policy=lambda kind, ts: run.say(f"[evaluate] {kind}: {len(ts)} task(s) x "
                                                     f"{episodes or opts.get('init_states', 50)} rollouts"))
    run.say(to_markdown(ev.results))
    summary: dict[str, Any] = {r.method: {"overall": r.overall, "control_hz": r.control_hz} for r in ev.results}
    if opts.get("offline", True) and has_checkpoint(run.run_dir("flow2action")):
        from sofdata.policy.offline_eval import decompose, write_decomposition

        policy_run, bc_run = run.run_dir("policy"), run.run_dir("bc")
        dec = decompose(run.store, tokenizer=run.run_dir("tokenizer"), flow2action=run.run_dir("flow2action"),
                        policy_run=policy_run if has_checkpoint(policy_run) else None,
                        bc_run=bc_run if has_checkpoint(bc_run) else None,
                        execute_steps=opts.get("execute_steps") or 8)
        write_decomposition(dec, run.run_dir("eval"))
        run.say(dec.to_markdown())
        summary["offline"] = {r.link: r.exec_mse for r in dec.rows}
    return summary


STAGE_FUNCS: dict[str, Callable[[PipelineRun, dict[str, Any], dict[str, Any]], dict[str, Any]]] = {
    "ingest": _ingest, "flow": _flow, "train-tokenizer": _train_tokenizer, "tokenize": _tokenize,
    "train-policy": _train_policy, "train-flow2action": _train_flow2action, "train-bc": _train_bc,
    "evaluate": _evaluate,
}
