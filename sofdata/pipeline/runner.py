"""Run a pipeline's stages in order, each skipped when its inputs are unchanged.

Each stage has a fingerprint: the hash of its options, the code version and
the fingerprints of the stages it reads (ingest: of its source files), so a
change upstream makes everything downstream stale, and only that: a stage
reads the stage before it, except those in ``PARENTS`` (BC reads only the
ingested episodes, so a new Flow2Action option leaves its runs valid; with
``pseudo_label`` it reads Flow2Action's labeler: ``PipelineRun.parents``). The state of every stage
(fingerprint, when it ran, what it produced) is kept in
``<runs>/pipeline-state.json``. Inside a stage the work is incremental anyway
(ingest and flow only touch new episodes).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError, SofdataError
from sofdata.pipeline.spec import STAGES
from sofdata.store.lineage import code_version, config_hash
from sofdata.store.writer import write_json_atomic
from sofdata.train.kernels import THREADS_ENV
from sofdata.train.runs import has_checkpoint

STATE_FILE = "pipeline-state.json"
# Stages that run once per training seed when the pipeline lists ``seeds`` (the tokenizer is shared).
SEEDED = ("train-policy", "train-flow2action", "train-bc", "train-skill2action", "train-idm", "evaluate")
Say = Callable[[str], None]
# Stages that do not read the stage before them: what they read instead (each of those that the pipeline has).
# BC learns from the ingested episodes alone; Skill2Action and the IDM from the skill chain, not from Flow2Action
# or BC; evaluate rolls out every trained model.
PARENTS: dict[str, tuple[str, ...]] = {"train-bc": ("ingest",), "train-skill2action": ("train-policy",),
                                       "train-idm": ("train-policy",), "evaluate": STAGES[:-1]}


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
        self._chain: dict[str, str] | None = None

    @property
    def seeds(self) -> list[int] | None:
        """The pipeline's training seeds, or None for one run per stage (with the stage's ``seed`` option)."""
        return self.spec.get("seeds")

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
        """A stage's options as they enter its fingerprint (``workers`` changes how, not what: left out)."""
        opts = dict(self.spec["stages"].get(stage, {}) or {})
        opts.pop("workers", None)
        return opts

    @property
    def workers(self) -> int:
        """Processes for ingest and evaluate (the pipeline's ``workers``, default 1)."""
        return int(self.spec.get("workers", 1))

    @contextlib.contextmanager
    def training_threads(self, stage: str) -> Iterator[None]:
        """While a training stage runs, its intra-op threads are the pipeline's ``threads`` (if set): the
        loop reads them from ``SOFDATA_TRAIN_THREADS`` and records them in each run's config.json."""
        threads = self.spec.get("threads")
        if threads is None or not stage.startswith("train-"):
            yield
            return
        before = os.environ.get(THREADS_ENV)
        os.environ[THREADS_ENV] = str(int(threads))
        try:
            yield
        finally:
            if before is None:
                os.environ.pop(THREADS_ENV, None)
            else:
                os.environ[THREADS_ENV] = before

    def parents(self, stage: str) -> tuple[str, ...]:
        """The stages whose products ``stage`` reads (default: the one before it)."""
        if stage == "train-bc" and self.options(stage).get("pseudo_label"):
            return ("train-flow2action",)  # BC with pseudo-labels reads Flow2Action's labeler
        if stage == "train-flow2action" and self.options(stage).get("inputs", "recon") != "policy":
            # on the store's flow or the tokenizer's reconstruction of it, Flow2Action reads no skill policy: a new
            # policy (another arm's, issue 44's topline) leaves its runs valid
            return ("tokenize",)
        return PARENTS.get(stage, ())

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

    def chain_fingerprints(self) -> dict[str, str]:
        """Each stage's hash of its options, the code and everything upstream, without the seed list."""
        out = {"ingest": self.ingest_fingerprint()}
        stages = self.stages()
        for before, stage in zip(stages, stages[1:]):
            parents = [p for p in self.parents(stage) if p in out] or [before]
            upstream = out[parents[0]] if len(parents) == 1 else [out[p] for p in parents]
            record = {"stage": stage, "options": self.options(stage), "upstream": upstream, "code": code_version()}
            if stage.startswith("train-") and self.spec.get("threads") is not None:
                record["threads"] = self.spec["threads"]  # the thread count changes a training run's floats
            out[stage] = config_hash(record)
        self._chain = out
        return out

    def fingerprints(self) -> dict[str, str]:
        out = dict(self.chain_fingerprints())
        if self.seeds is not None:
            for stage in SEEDED:
                if stage in out:
                    out[stage] = config_hash({"unseeded": out[stage], "seeds": self.seeds})
        return out

    def seed_fingerprint(self, stage: str, seed: int) -> str:
        """What one seed's run of a seeded stage depends on: adding a seed leaves the others' runs valid."""
        chain = self._chain if self._chain is not None else self.chain_fingerprints()
        return config_hash({"unseeded": chain[stage], "seed": seed})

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
                if forced:  # --from reruns the stage whole, every seed included
                    state.get(stage, {}).pop("seeds_done", None)
                # Until it finishes, the stage is not done, whatever its record said: a crash now (the run
                # folders are being replaced) must not leave an old "done" with a fingerprint that may match again.
                state[stage] = {"status": "running", "started_at": time.time(), **_seeds_done(state, stage)}
                self.save_state(state)
                t0 = time.time()
                try:
                    with self.training_threads(stage):
                        summary = STAGE_FUNCS[stage](self, self.options(stage), state)
                except SofdataError as err:
                    state[stage] = {"status": "failed", "error": str(err), "finished_at": time.time(),
                                    **_seeds_done(state, stage)}
                    self.save_state(state)
                    raise SofdataError(f"stage {stage!r} failed: {err} (fix it and rerun: done stages are kept)") from err
                state[stage] = {"status": "done", "fingerprint": prints[stage], "finished_at": time.time(),
                                "seconds": round(time.time() - t0, 1), "summary": summary,
                                **_seeds_done(state, stage)}
                self.save_state(state)
                self.say(f"[{stage}] done in {time.time() - t0:.0f} s")
            if stage == until:
                break
        if until is None and self.spec.get("ablations"):  # the paper's ablations: one variant run each, one table
            from sofdata.pipeline.ablations import run_ablations

            run_ablations(self)
        return state

    def run_dir(self, name: str, seed: int | None = None) -> Path:
        """``runs/<name>``; with a seed (pipelines that list ``seeds``) ``runs/<name>/seed-<k>``."""
        return self.runs / name if seed is None else self.runs / name / f"seed-{seed}"

    def per_seed(self, stage: str, name: str, state: dict[str, Any], work: Callable[[Path, int | None], dict[str, Any]],
                 done: Callable[[Path], bool] = has_checkpoint) -> dict[str, Any]:
        """Run ``work(run_dir, seed)`` once per seed, skipping seeds whose run is complete and current.

        Without ``seeds`` this is one call with seed None into ``runs/<name>``. With seeds, every finished
        seed is recorded in the state at once (``seeds_done``), so a crash or a new seed redoes only what
        is missing."""
        if self.seeds is None:
            return work(self.run_dir(name), None)
        record = state.setdefault(stage, {})
        finished: dict[str, Any] = dict(record.get("seeds_done", {}))
        summaries: dict[str, Any] = {}
        for seed in self.seeds:
            fingerprint, out = self.seed_fingerprint(stage, seed), self.run_dir(name, seed)
            prior = finished.get(str(seed), {})
            if prior.get("fingerprint") == fingerprint and done(out):
                self.say(f"[{stage}] seed {seed}: up to date, skipped")
                summaries[str(seed)] = prior.get("summary", {})
                continue
            self.say(f"[{stage}] seed {seed}")
            if finished.pop(str(seed), None) is not None:  # its folder is about to be replaced
                record["seeds_done"] = finished
                self.save_state(state)
            summaries[str(seed)] = work(out, seed)
            finished[str(seed)] = {"fingerprint": fingerprint, "summary": summaries[str(seed)]}
            record["seeds_done"] = finished
            self.save_state(state)
        return {"seeds": summaries}


def _seeds_done(state: dict[str, Any], stage: str) -> dict[str, Any]:
    done = state.get(stage, {}).get("seeds_done")
    return {"seeds_done": done} if done else {}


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
                                              frame_codec=src.get("frame_codec", "source")),
                        workers=run.workers if run.workers > 1 else None)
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


def _training_common(opts: dict[str, Any], seed: int | None = None) -> dict[str, Any]:
    return {"steps": opts.get("steps", 1000), "seed": opts.get("seed", 0) if seed is None else seed,
            "device": opts.get("device", "auto"), "precision": opts.get("precision", "fp32")}


def _given(opts: dict[str, Any], *keys: str) -> dict[str, Any]:
    """The stage options among ``keys`` that the pipeline sets (the rest stay the preset's)."""
    return {k: opts[k] for k in keys if k in opts}


def _shift(opts: dict[str, Any]) -> dict[str, Any]:
    """The random-shift augmentation override of a policy-training stage, where the pipeline sets one."""
    return {"shift": int(opts["shift"])} if "shift" in opts else {}


def _train_tokenizer(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.skills.model import codebook_levels, preset
    from sofdata.skills.train import train_tokenizer

    if opts.get("target", "flow") == "pixels":  # the pixel ablation: skills of next-frame pixels
        return _train_pixel_tokenizer(run, opts, state)
    overrides = {k: opts[k] for k in ("resolution", "horizon", "downsample", "moving_weight", "causal_decode")
                 if k in opts}
    if "codebook" in opts:
        overrides["fsq_levels"] = codebook_levels(opts["codebook"])
    res = train_tokenizer(run.store, _fresh_dir(run.run_dir("tokenizer")), preset(opts.get("preset", "paper"), **overrides),
                          flow=state.get("flow", {}).get("summary", {}).get("version"), **_training_common(opts),
                          **_embodiment(opts))
    return _tokenizer_summary(run, res.report, ("steps", "val_l1_px", "val_zero_l1_px", "val_mean_l1_px",
                                                "val_code_usage", "val_perplexity", "seconds"))


def _train_pixel_tokenizer(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.skills.model import codebook_levels, preset
    from sofdata.skills.pixels import train_pixel_tokenizer

    overrides = {k: opts[k] for k in ("resolution", "horizon") if k in opts}
    if "codebook" in opts:
        overrides["fsq_levels"] = codebook_levels(opts["codebook"])
    res = train_pixel_tokenizer(run.store, _fresh_dir(run.run_dir("tokenizer")),
                                preset(opts.get("preset", "paper"), **overrides),
                                encoder_input=opts.get("pixel_input", "frames"), **_training_common(opts))
    return _tokenizer_summary(run, res.report, ("steps", "target", "val_l1", "val_copy_l1", "val_code_usage",
                                                "val_perplexity", "seconds"))


def _tokenizer_summary(run: PipelineRun, report: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    """The stage summary of a tokenizer run; its warnings (a collapsed codebook) said as the stage ends."""
    for line in report.get("warnings", []):
        run.say(f"[train-tokenizer] WARNING: {line}")
    return {k: report.get(k) for k in keys} | ({"warnings": report["warnings"]} if report.get("warnings") else {})


def _tokenize(run: PipelineRun, opts: dict[str, Any], _state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.skills.tokenize import run_tokenize

    report = run_tokenize(run.store, run.run_dir("tokenizer"), stride=opts.get("stride", 1))
    if report.errors:
        raise SofdataError("; ".join(report.errors[:3]))
    return {"version": report.version, "encoded": len(report.computed), "segments": report.segments}


def _embodiment(opts: dict[str, Any]) -> dict[str, Any]:
    """A training stage's arm selection (``embodiment``: a robot, or a list of robots trained on as one mix)."""
    return {"embodiment": opts["embodiment"]} if opts.get("embodiment") else {}


def f2a_arms(spec: dict[str, Any]) -> list[str] | None:
    """The arms train-flow2action trains one run each for (its ``arms``), else None (one run)."""
    arms = ((spec.get("stages") or {}).get("train-flow2action") or {}).get("arms")
    return list(arms) if arms else None


def flow2action_runs(run: PipelineRun, seed: int | None) -> Path | dict[str, Path]:
    """The Flow2Action run(s) of a seed: ``runs/flow2action[/seed-k]``, or with ``arms`` one folder per arm in it."""
    base = run.run_dir("flow2action", seed)
    arms = f2a_arms(run.spec)
    return {a: base / a.lower() for a in arms} if arms else base


def _train_policy(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.skill_gpt import policy_preset
    from sofdata.policy.train import train_policy

    def work(out: Path, seed: int | None) -> dict[str, Any]:
        overrides = {**_shift(opts), **_given(opts, "lead_tokens", "tail_weight", "dim", "layers", "vision_width",
                                                     "plan_weight", "plan_steps")}
        res = train_policy(run.store, _fresh_dir(out), policy_preset(opts.get("preset", "paper"), **overrides),
                           skills=state.get("tokenize", {}).get("summary", {}).get("version"),
                           **_training_common(opts, seed), **_embodiment(opts))
        return {k: res.report[k] for k in ("steps", "val_nll", "val_token_acc", "val_lead_token_acc", "val_plan_l1",
                                           "seconds")
                if k in res.report}

    return run.per_seed("train-policy", "policy", state, work)


def _train_flow2action(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.flow2action import f2a_preset
    from sofdata.policy.train import train_flow2action

    overrides = {"inputs": opts.get("inputs", "recon"),  # measured (issue 15): recon beats flow in closed loop
                 "frame_size": opts.get("frame_size", 0), "plan_steps": opts.get("plan_steps", 0),
                 "pool": opts.get("pool", "avg"), "use_frame": opts.get("use_frame", True),
                 "pseudo_label": opts.get("pseudo_label", False),
                 "task_embedding": opts.get("task_embedding", "none"), **_shift(opts), **_given(opts, "decoding")}

    arms = f2a_arms(run.spec)
    if arms and opts.get("embodiment"):
        raise ConfigError("train-flow2action: set arms (one run per arm) or embodiment (one run), not both")

    def train(out: Path, seed: int | None, embodiment: Any) -> dict[str, Any]:
        res = train_flow2action(run.store, _fresh_dir(out), f2a_preset(opts.get("preset", "paper"), **overrides),
                                tokenizer=run.run_dir("tokenizer"), **_training_common(opts, seed),
                                policy_run=run.run_dir("policy", seed) if overrides["inputs"] == "policy" else None,
                                embodiment=embodiment)
        return {k: res.report.get(k) for k in ("steps", "val_mse", "val_zero_mse", "val_mae", "labeled_episodes",
                                               "seconds")}

    if not arms:
        return run.per_seed("train-flow2action", "flow2action", state,
                            lambda out, seed: train(out, seed, opts.get("embodiment")))

    def per_arm(out: Path, seed: int | None) -> dict[str, Any]:
        summary = {}
        for arm in arms:
            run.say(f"[train-flow2action] {arm}")
            summary[arm] = train(out / arm.lower(), seed, arm)
        return summary

    return run.per_seed("train-flow2action", "flow2action", state, per_arm,
                        done=lambda out: all(has_checkpoint(out / a.lower()) for a in arms))


def _train_bc(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.bc import bc_preset
    from sofdata.policy.train import train_bc

    def work(out: Path, seed: int | None) -> dict[str, Any]:
        overrides = {**_shift(opts), **_given(opts, "dim", "vision_width")}
        # pseudo_label (VPT's recipe): the labeler that train-flow2action's pseudo_label trained for this seed
        if opts.get("pseudo_label") and f2a_arms(run.spec):
            raise ConfigError("train-bc pseudo_label reads one Flow2Action labeler; train-flow2action has arms "
                              "(one per arm): set train-flow2action.embodiment instead")
        labeler = run.run_dir("flow2action", seed) / "labeler" if opts.get("pseudo_label") else None
        if labeler is not None and not (labeler / "report.json").is_file():
            raise ConfigError(f"train-bc pseudo_label: no finished labeler in {labeler} (train-flow2action with "
                              "pseudo_label: true trains it)")
        res = train_bc(run.store, _fresh_dir(out), bc_preset(opts.get("preset", "paper"), **overrides),
                       pseudo_labeler=labeler, **_training_common(opts, seed), **_embodiment(opts))
        return {k: res.report[k] for k in ("steps", "val_mse", "pseudo_labeled_episodes", "seconds") if k in res.report}

    return run.per_seed("train-bc", "bc", state, work)


def _train_skill2action(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.skill2action import s2a_preset, train_skill2action

    cfg = s2a_preset(opts.get("preset", "paper"), head=opts.get("head", "transformer"),
                     inputs=opts.get("inputs", "tokens"))

    def work(out: Path, seed: int | None) -> dict[str, Any]:
        res = train_skill2action(run.store, _fresh_dir(out), cfg,
                                 skills=state.get("tokenize", {}).get("summary", {}).get("version"),
                                 policy_run=run.run_dir("policy", seed) if cfg.inputs == "policy" else None,
                                 **_training_common(opts, seed))
        return {k: res.report.get(k) for k in ("steps", "val_mse", "val_zero_mse", "val_mae", "labeled_episodes",
                                               "seconds")}

    return run.per_seed("train-skill2action", "skill2action", state, work)


def _train_idm(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.policy.idm import idm_preset, train_idm

    def work(out: Path, seed: int | None) -> dict[str, Any]:
        res = train_idm(run.store, _fresh_dir(out),
                        idm_preset(opts.get("preset", "paper"), inputs=opts.get("inputs", "recon")),
                        tokenizer=run.run_dir("tokenizer"), **_training_common(opts, seed))
        return {k: res.report.get(k) for k in ("steps", "val_mse", "val_zero_mse", "val_mae", "labeled_episodes",
                                               "seconds")}

    return run.per_seed("train-idm", "idm", state, work)


def _evaluate(run: PipelineRun, opts: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    from sofdata.eval.bench import to_markdown
    from sofdata.eval.evaluate import evaluate, task_line
    from sofdata.sim.metaworld_env import PAPER_TASKS

    env = opts.get("env", "metaworld")
    libero, robosuite = env == "libero", env == "robosuite"
    # Default: the tasks the pipeline's MetaWorld (or LIBERO-sim, robosuite-sim) sources were generated for.
    kind = {"libero": "libero-sim", "robosuite": "robosuite-sim"}.get(env, "metaworld")
    sim_sources = [src.get("options", {}) for src in run.spec["sources"] if src["kind"] == kind]
    source_tasks = [t for o in sim_sources for t in o.get("tasks", [] if libero or robosuite else PAPER_TASKS) or []]
    tasks = opts.get("tasks") or list(dict.fromkeys(source_tasks)) or (None if libero or robosuite
                                                                        else list(PAPER_TASKS))
    episodes = opts.get("episodes", None if libero else 10 if robosuite else 25)
    robots = None
    if robosuite:  # default: every arm of the sources, at their frame size and camera
        def listed(value: Any) -> list[str]:
            return [r for r in (value.split(",") if isinstance(value, str) else value or []) if r]

        robots = opts.get("robots") or list(dict.fromkeys(r for o in sim_sources for r in listed(o.get("robots"))
                                                          or ["Panda"]))
        opts = {"size": next((o["size"] for o in sim_sources if "size" in o), 64),
                "camera": next((o["camera"] for o in sim_sources if "camera" in o), "agentview"), **opts}
    assets = opts.get("assets") or next((src.get("options", {}).get("assets") for src in run.spec["sources"]
                                         if src["kind"] == "libero-sim" and src.get("options", {}).get("assets")), None)
    libero_assets = Path(assets) if assets else None
    render = opts.get("render") or next((src.get("options", {}).get("render") for src in run.spec["sources"]
                                         if src["kind"] == "libero-sim" and src.get("options", {}).get("render")),
                                        "official")
    workers = int((run.spec["stages"].get("evaluate") or {}).get("workers", run.workers))

    def work(out: Path, seed: int | None) -> dict[str, Any]:
        ev = evaluate(opts.get("policies", ["sof", "bc"]), out if seed is None else _fresh_dir(out), tasks=tasks,
                      episodes=episodes, tokenizer=run.run_dir("tokenizer"), policy_run=run.run_dir("policy", seed),
                      flow2action=flow2action_runs(run, seed), bc_run=run.run_dir("bc", seed), device="auto",
                      execute_steps=opts.get("execute_steps"), decoding=opts.get("decoding", "greedy"),
                      camera=opts.get("camera", "agentview" if libero else "corner"), size=opts.get("size", 128),
                      max_steps=opts.get("max_steps", None if libero or robosuite else 500),
                      videos=opts.get("videos", 1), robots=robots,
                      skill2action=run.run_dir("skill2action", seed), idm=run.run_dir("idm", seed),
                      env=env, suite=opts.get("suite", "libero_goal"), init_states=opts.get("init_states", 50),
                      libero_assets=libero_assets, workers=workers, libero_render=render,
                      samples=opts.get("samples", 1), visited=opts.get("visited", 0),
                      temporal_ensemble=opts.get("temporal_ensemble", False),
                      on_policy=lambda kind, ts: run.say(f"[evaluate] {kind}: {len(ts)} task(s) x "
                                                         f"{episodes or opts.get('init_states', 50)} rollouts"),
                      on_task=lambda res: run.say(f"[evaluate] {task_line(res)}"))
        run.say(to_markdown(ev.results))
        return {r.method: {"overall": r.overall, "control_hz": r.control_hz} for r in ev.results}

    summary = run.per_seed("evaluate", "eval", state, work, done=lambda d: (d / "results.json").is_file())
    if run.seeds is not None:
        from sofdata.eval.seeds import to_markdown as seeds_markdown
        from sofdata.eval.seeds import write_aggregate

        combined = write_aggregate([run.run_dir("eval", k) for k in run.seeds], run.run_dir("eval"), run.seeds)
        run.say(seeds_markdown(combined))
        for res in combined:
            mean, se = res.overall
            summary[res.method] = {"overall": mean, "overall_se": se, "per_seed": res.per_seed_overall}
    first = run.seeds[0] if run.seeds else None  # the decomposition is of the first seed's runs
    if opts.get("offline", True):
        summary.update(_offline(run, opts, first))
    return summary


def _offline(run: PipelineRun, opts: dict[str, Any], first: int | None) -> dict[str, Any]:
    """The offline decomposition of the first seed's runs in ``runs/eval``: ``offline.md/json`` for one
    Flow2Action; with train-flow2action's ``arms``, one per arm (``offline-<arm>.md/json``, each on its
    Flow2Action's held-out episodes, which are that arm's) and the summary's ``offline`` keyed by arm."""
    f2a = flow2action_runs(run, first)
    per_arm = f2a if isinstance(f2a, dict) else None
    if per_arm is None and not has_checkpoint(f2a):
        return {}
    if per_arm is not None:
        per_arm = {arm: path for arm, path in per_arm.items() if has_checkpoint(path)}
        if not per_arm:
            return {}
    from sofdata.policy.offline_eval import decompose, offline_decodings, write_decomposition

    policy_run, bc_run = run.run_dir("policy", first), run.run_dir("bc", first)

    def one(flow2action: Path, bc: Path | None):
        return decompose(run.store, tokenizer=run.run_dir("tokenizer"), flow2action=flow2action,
                         policy_run=policy_run if has_checkpoint(policy_run) else None,
                         bc_run=bc if bc is not None and has_checkpoint(bc) else None,
                         execute_steps=opts.get("execute_steps") or 8, samples=opts.get("samples", 1),
                         decodings=offline_decodings(opts.get("decoding", "greedy")))

    out: dict[str, Any] = {}
    if per_arm is None:
        dec = one(f2a, bc_run)
        write_decomposition(dec, run.run_dir("eval"))
        run.say(dec.to_markdown())
        out["offline"] = {r.link: r.exec_mse for r in dec.rows}
    else:
        from sofdata.train.embodiment import run_embodiment

        out["offline"] = {}
        for arm, path in per_arm.items():
            # BC (of one arm) is scored on another arm's episodes only where its actions are the same size
            same_dim = not has_checkpoint(bc_run) or (run_embodiment(bc_run)[1].get("action_dim")
                                                       == run_embodiment(path)[1].get("action_dim"))
            dec = one(path, bc_run if same_dim else None)
            _js, md = write_decomposition(dec, run.run_dir("eval"), name=f"offline-{arm.lower()}")
            run.say(f"[evaluate] offline decomposition, {arm} (Flow2Action {path}, {len(dec.episodes)} held-out "
                    f"episodes{'' if same_dim else '; BC left out: its actions are of another size'}): {md}")
            run.say(dec.to_markdown())
            out["offline"][arm] = {r.link: r.exec_mse for r in dec.rows}
    if first is not None:
        out["offline_seed"] = first
    return out


STAGE_FUNCS: dict[str, Callable[[PipelineRun, dict[str, Any], dict[str, Any]], dict[str, Any]]] = {
    "ingest": _ingest, "flow": _flow, "train-tokenizer": _train_tokenizer, "tokenize": _tokenize,
    "train-policy": _train_policy, "train-flow2action": _train_flow2action, "train-bc": _train_bc,
    "train-skill2action": _train_skill2action, "train-idm": _train_idm, "evaluate": _evaluate,
}
