"""The paper's ablations as pipeline variants: one run each after the pipeline, one results table.

A pipeline file's top-level ``ablations:`` is a list of variants (or ``paper``: the paper's own, see
``paper_ablations``). A variant has a name, the policy it evaluates (its row: ``sof``, ``s2a``,
``pixels`` or ``bc``) and ``--set``-style overrides of stage options. After the pipeline's own stages,
each variant runs as a pipeline of its own in ``<runs>/ablations/<name>/`` on the same store, with only
the stages its policy needs (``POLICY_STAGES``) and the pipeline's evaluate options (same tasks, seeds,
rollouts). A stage whose fingerprint equals the pipeline's (same options, same upstream) is not rerun: the
variant reads the pipeline's product (its run folder, its store version). Every variant is validated by
the pipeline schema when the file is loaded. The table (``<runs>/ablations.md`` and ``.json``) has the
pipeline's own evaluated rows, then one row per variant, with the paper's figure beside it.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError, SofdataError
from sofdata.pipeline.runner import PipelineRun, Say, StageStatus
from sofdata.pipeline.spec import apply_override, validate
from sofdata.store.writer import write_json_atomic

TABLE = "ablations"  # <runs>/ablations.md, .json
PROTECTED = ("name", "description", "store", "runs", "sources", "ablations")  # shared with the pipeline: not set
POLICY_STAGES = {  # besides ingest and evaluate
    "sof": ("flow", "train-tokenizer", "tokenize", "train-policy", "train-flow2action"),
    "s2a": ("flow", "train-tokenizer", "tokenize", "train-policy", "train-skill2action"),
    "pixels": ("train-tokenizer", "tokenize", "train-policy", "train-idm"),  # no flow at all
    "bc": ("train-bc",),
}
RUN_DIR_STAGE = {"tokenizer": "train-tokenizer", "policy": "train-policy", "flow2action": "train-flow2action",
                 "bc": "train-bc", "skill2action": "train-skill2action", "idm": "train-idm", "eval": "evaluate"}
PAPER = {"sof": "0.69 on MT9 (0.49 in the Skill2Action figure)", "bc": "0.57 on MT9"}
BUDGET_KEYS = ("preset", "steps", "seed", "device", "precision")
FLOW_CANDIDATES = (("flow-dis-medium", {"estimator": "dis", "preset": "medium"}),
                   ("flow-dis-ultrafast", {"estimator": "dis", "preset": "ultrafast"}),
                   ("flow-farneback", {"estimator": "farneback"}))


def _value(v: Any) -> str:
    return json.dumps(v)  # a YAML scalar for apply_override


def _budget(spec: dict[str, Any], stage: str, like: str, presets: tuple[str, ...] = ("paper", "tiny")) -> list[str]:
    """Overrides giving ``stage`` the training budget of ``like`` (preset, steps, seed, ...) where it has none."""
    own = spec["stages"].get(stage) or {}
    src = spec["stages"].get(like) or {}
    sets = []
    for k in BUDGET_KEYS:
        if k in src and k not in own and (k != "preset" or src[k] in presets):
            sets.append(f"{stage}.{k}={_value(src[k])}")
    return sets


def paper_ablations(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The paper's ablations for this pipeline: pixel skills + IDM, Skill2Action (FC and transformer heads),
    and each weaker flow estimator of the registry that the pipeline does not already use. New stages get
    the training budget of the stage they replace (train-idm and train-skill2action: Flow2Action's)."""
    out = [
        {"name": "pixels", "policy": "pixels", "paper": "13 points below SOF",
         "description": "skills from next-frame pixels; an inverse-dynamics model instead of Flow2Action",
         "set": ["train-tokenizer.target=pixels", *_budget(spec, "train-idm", "train-flow2action")]},
        {"name": "pixels-delta", "policy": "pixels", "paper": "(not in the paper)",
         "description": "as pixels, the encoder reading the future frames minus the first (as LAPA's sees both)",
         "set": ["train-tokenizer.target=pixels", "train-tokenizer.pixel_input=delta",
                 *_budget(spec, "train-idm", "train-flow2action")]},
        {"name": "s2a-fc", "policy": "s2a", "paper": "0.15 (Flow2Action 0.49)",
         "description": "Skill2Action, fully-connected head: skill tokens straight to actions",
         "set": ["train-skill2action.head=fc", *_budget(spec, "train-skill2action", "train-flow2action")]},
        {"name": "s2a-transformer", "policy": "s2a", "paper": "0.21 (Flow2Action 0.49)",
         "description": "Skill2Action, transformer decoder conditioned on the frame",
         "set": ["train-skill2action.head=transformer", *_budget(spec, "train-skill2action", "train-flow2action")]},
    ]
    flow = spec["stages"].get("flow") or {}
    base = (flow.get("estimator", "auto"), flow.get("preset", "medium") if flow.get("estimator") == "dis" else None)
    for name, opts in FLOW_CANDIDATES:
        if (opts["estimator"], opts.get("preset")) == base:
            continue
        sets = [f"flow.{k}={_value(v)}" for k, v in opts.items()]
        if flow.get("name"):  # a named flow version would be shared with the pipeline's: a name of its own
            sets.append(f"flow.name={_value(flow['name'] + '-' + name)}")
        out.append({"name": name, "policy": "sof", "set": sets,
                    "paper": "RAFT-small < GMFlow ~ NeuFlow-v2: degrades gracefully",
                    "description": f"SOF on flow from {opts['estimator']} {opts.get('preset', '')}".strip()})
    return out


def ablation_list(spec: dict[str, Any]) -> list[dict[str, Any]]:
    abl = spec.get("ablations") or []
    return paper_ablations(spec) if abl == "paper" else list(abl)


def variant_spec(spec: dict[str, Any], abl: dict[str, Any]) -> dict[str, Any]:
    """The pipeline of one variant: the pipeline's own with the variant's overrides, validated."""
    name, policy = abl["name"], abl["policy"]
    where = f"{spec.get('_path', spec['name'])}: ablation {name!r}"
    doc = {k: copy.deepcopy(v) for k, v in spec.items() if k not in ("ablations", "_path")}
    for assignment in abl.get("set", []):
        head = assignment.split("=", 1)[0].strip().split(".")[0]
        if head in PROTECTED:
            raise ConfigError(f"{where}: --set {assignment!r}: a variant shares the pipeline's {head}; "
                              "it may set stage options only")
        try:
            apply_override(doc, assignment)
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from err
    stages = doc["stages"]
    if "evaluate" not in stages:
        raise ConfigError(f"{where}: ablations need an evaluate stage in the pipeline (their rows are its results)")
    stages["evaluate"] = {**(stages["evaluate"] or {}), "policies": [policy]}
    validate(doc, where)
    missing = [s for s in POLICY_STAGES[policy] if s not in stages]
    if missing:
        raise ConfigError(f"{where}: policy {policy!r} needs the stage(s) {', '.join(missing)}; add them with "
                          f"set: [{missing[0]}.preset=tiny, ...]")
    target = (stages.get("train-tokenizer") or {}).get("target", "flow")
    if policy == "pixels" and target != "pixels":
        raise ConfigError(f"{where}: policy 'pixels' needs train-tokenizer.target=pixels")
    if policy in ("sof", "s2a") and target == "pixels":
        raise ConfigError(f"{where}: policy {policy!r} reads flow skills; train-tokenizer.target=pixels is for 'pixels'")
    own_flow, base_flow = stages.get("flow") or {}, spec["stages"].get("flow") or {}
    if own_flow != base_flow and own_flow.get("name") and own_flow.get("name") == base_flow.get("name"):
        raise ConfigError(f"{where}: its flow options differ from the pipeline's but name the same flow version "
                          f"{own_flow['name']!r}; set flow.name to a name of its own")
    doc["name"] = f"{spec['name']}.{name}"
    doc["runs"] = str(Path(spec["runs"]) / "ablations" / name)
    return doc


def variant_specs(spec: dict[str, Any]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(ablation, its validated pipeline) for every variant; ConfigError for the first bad one."""
    ablations = ablation_list(spec)
    names = [a["name"] for a in ablations]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{spec.get('_path', spec['name'])}: ablation name(s) used twice: {', '.join(dup)}")
    return [(a, variant_spec(spec, a)) for a in ablations]


def _owner(run_dir_name: str) -> str | None:
    """The stage that writes a run folder (``policy``, ``policy-seed1``, ``policy/1`` -> train-policy)."""
    head = run_dir_name.split("/")[0]
    for prefix in sorted(RUN_DIR_STAGE, key=len, reverse=True):
        if head == prefix or head.startswith((prefix + "-", prefix + "_")):
            return RUN_DIR_STAGE[prefix]
    return None


class AblationRun(PipelineRun):
    """A variant's pipeline: only its policy's stages; the stages it shares read the pipeline's products."""

    def __init__(self, spec: dict[str, Any], base: PipelineRun, policy: str, ingest_print: str,
                 say: Say = lambda _m: None) -> None:
        super().__init__(spec, say)
        self.base, self.policy, self._ingest_print = base, policy, ingest_print
        self.shared: set[str] = set()

    def ingest_fingerprint(self) -> str:
        return self._ingest_print  # the same sources and store as the pipeline's (PROTECTED)

    def stages(self) -> list[str]:
        need = {"ingest", "evaluate", *POLICY_STAGES[self.policy]}
        if "train-flow2action" in self.parents("train-bc"):  # BC with pseudo-labels: Flow2Action's labeler
            need |= set(POLICY_STAGES["sof"])
        return [s for s in super().stages() if s in need]

    def run_dir(self, name: str, seed: int | None = None) -> Path:
        return self.base.run_dir(name, seed) if _owner(name) in self.shared else super().run_dir(name, seed)

    def share(self, base_state: dict[str, Any], base_prints: dict[str, str]) -> list[str]:
        """Mark done every stage the pipeline ran with this very fingerprint; forget stale marks."""
        prints, state = self.fingerprints(), self.load_state()
        self.shared = set()
        for stage in self.stages():
            rec = base_state.get(stage) or {}
            if (stage != "evaluate" and rec.get("status") == "done"
                    and rec.get("fingerprint") == base_prints.get(stage) == prints[stage]):
                self.shared.add(stage)
                state[stage] = {**rec, "shared_from": str(self.base.runs)}
            elif (state.get(stage) or {}).get("shared_from"):
                del state[stage]
        self.save_state(state)
        return [s for s in self.stages() if s in self.shared]


def ablation_status(base: PipelineRun) -> list[StageStatus]:
    """Every variant's stages (``NAME/STAGE``): done (its own or shared with the pipeline), stale or missing."""
    base_state, base_prints = base.load_state(), base.fingerprints()
    out = []
    for abl, doc in variant_specs(base.spec):
        run = AblationRun(doc, base, abl["policy"], base_prints["ingest"])
        prints, state = run.fingerprints(), run.load_state()
        for stage in run.stages():
            rec = base_state.get(stage) or {}
            if (stage != "evaluate" and rec.get("status") == "done"
                    and rec.get("fingerprint") == base_prints.get(stage) == prints[stage]):
                out.append(StageStatus(f"{abl['name']}/{stage}", "done", rec.get("finished_at"),
                                       {"shared": "with the pipeline"}))
                continue
            rec = state.get(stage) or {}
            if rec.get("shared_from") or rec.get("status") != "done":
                s = "missing"
            else:
                s = "done" if rec.get("fingerprint") == prints[stage] else "stale"
            out.append(StageStatus(f"{abl['name']}/{stage}", s, rec.get("finished_at") if s != "missing" else None,
                                   rec.get("summary", {}) if s != "missing" else {}))
    return out


@dataclass
class AblationRow:
    variant: str
    policy: str
    description: str = ""
    changes: list[str] = field(default_factory=list)
    overall: float | None = None
    overall_stderr: float | None = None
    tasks: dict[str, float] = field(default_factory=dict)
    paper: str = ""
    shared: list[str] = field(default_factory=list)
    trained: list[str] = field(default_factory=list)
    seconds: float = 0.0  # wall time of the stages this row ran itself
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _results(eval_dir: Path) -> dict[str, dict[str, Any]]:
    try:
        return {r["method"]: r for r in json.loads((eval_dir / "results.json").read_text())}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _fill(row: AblationRow, result: dict[str, Any] | None) -> AblationRow:
    if result:
        # one seed: results.json of `evaluate`; several (`seeds:`): the mean and SE over seeds (eval/seeds.py)
        row.overall = result.get("overall")
        row.overall_stderr = result.get("overall_se", result.get("overall_stderr"))
        row.tasks = {t: v.get("success_rate") for t, v in (result.get("tasks") or {}).items()}
    return row


def to_markdown(rows: list[AblationRow], title: str) -> str:
    tasks = list(dict.fromkeys(t for r in rows for t in r.tasks))
    sof = next((r.overall for r in rows if r.variant == "pipeline" and r.policy == "sof" and r.overall is not None), None)
    header = ["variant", "policy", *tasks, "overall", "vs SOF", "paper", "own stages (s)"]
    lines = [f"# {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        fmt = lambda v: "-" if v is None else f"{v:.2f}"
        overall = "failed" if r.error else ("-" if r.overall is None else f"{r.overall:.2f} ± {r.overall_stderr or 0:.2f}")
        delta = "" if sof is None or r.overall is None else f"{r.overall - sof:+.2f}"
        lines.append("| " + " | ".join([r.variant, r.policy, *(fmt(r.tasks.get(t)) for t in tasks), overall, delta,
                                        r.paper, f"{r.seconds:.0f}"]) + " |")
    lines += ["", "Variants (overrides of the pipeline; the stages they share are not rerun):", ""]
    for r in rows:
        if r.variant == "pipeline":
            continue
        lines.append(f"- **{r.variant}**: {r.description or r.policy}; set {', '.join(r.changes) or '(nothing)'}; "
                     f"shared: {', '.join(r.shared) or 'none'}; ran: {', '.join(r.trained) or 'none'}"
                     + (f"; ERROR: {r.error}" if r.error else ""))
    return "\n".join(lines) + "\n"


@dataclass
class AblationTable:
    rows: list[AblationRow]
    json_path: Path
    markdown_path: Path


def run_ablations(base: PipelineRun) -> AblationTable:
    """Run every variant of ``base.spec['ablations']`` (``base`` has run), then write the table."""
    base_state, base_prints = base.load_state(), base.fingerprints()
    rows = []
    env = (base.spec["stages"].get("evaluate") or {}).get("env", "metaworld")
    paper = PAPER if env == "metaworld" else {}  # the paper's figures are MetaWorld's
    for method, result in _results(base.run_dir("eval")).items():
        rows.append(_fill(AblationRow("pipeline", method, description="the pipeline itself", paper=paper.get(method, ""),
                                      seconds=sum((base_state.get(s) or {}).get("seconds", 0) for s in base.stages())),
                          result))
    failures = []
    for abl, doc in variant_specs(base.spec):
        name = abl["name"]
        prefix = f"[ablation {name}]"
        run = AblationRun(doc, base, abl["policy"], base_prints["ingest"], say=lambda m, p=prefix: base.say(f"{p} {m}"))
        shared = run.share(base_state, base_prints)
        base.say(f"{prefix} {abl.get('description', abl['policy'])}: set {', '.join(abl.get('set', [])) or '(nothing)'}"
                 f"; shares {', '.join(shared) or 'nothing'}")
        row = AblationRow(name, abl["policy"], abl.get("description", ""), list(abl.get("set", [])),
                          paper=abl.get("paper", ""), shared=shared,
                          trained=[s for s in run.stages() if s not in run.shared])
        t0 = time.time()
        try:
            run.run()
        except SofdataError as err:
            row.error = str(err)
            failures.append(f"{name}: {err}")
            base.say(f"{prefix} FAILED: {err}")
        state = run.load_state()
        row.seconds = sum((state.get(s) or {}).get("seconds", 0) for s in row.trained) or time.time() - t0
        rows.append(_fill(row, None if row.error else _results(run.run_dir("eval")).get(abl["policy"])))
    title = f"Ablations of {base.spec['name']}"
    md = to_markdown(rows, title)
    base.runs.mkdir(parents=True, exist_ok=True)
    js_path, md_path = base.runs / f"{TABLE}.json", base.runs / f"{TABLE}.md"
    write_json_atomic(js_path, {"pipeline": base.spec["name"], "rows": [r.to_dict() for r in rows]})
    tmp = md_path.with_suffix(".md.tmp")
    tmp.write_text(md)
    tmp.replace(md_path)
    base.say(md)
    base.say(f"ablation table: {md_path}")
    if failures:
        raise SofdataError(f"{len(failures)} ablation(s) failed ({'; '.join(failures)}); the table has the others")
    return AblationTable(rows, js_path, md_path)
