"""`sofdata demo`: the README's main job, a small real SOF run on built-in MetaWorld data.

ingest -> flow (dis) -> train-tokenizer -> tokenize -> train-policy ->
train-flow2action (+ the BC baseline) -> evaluate, then a report
(REPORT.md + pictures) in the output folder. Rerunning reuses what is done.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from sofdata.pipeline.runner import PipelineRun, Say
from sofdata.pipeline.spec import load_pipeline

TARGET_S = 600


def demo_spec(out: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    spec = load_pipeline("demo", overrides)
    spec["store"] = str(out / spec["store"])
    spec["runs"] = str(out / spec["runs"])
    return spec


def run_demo(out: Path, *, say: Say = lambda _m: None, overrides: list[str] | None = None) -> Path:
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = PipelineRun(demo_spec(out, overrides), say)
    state = run.run()
    seconds = time.perf_counter() - t0
    return write_report(out, run, state, seconds)


def write_report(out: Path, run: PipelineRun, state: dict[str, Any], seconds: float) -> Path:
    from sofdata.flow.viz import write_episode_viz
    from sofdata.skills.report import skills_report
    from sofdata.store import open_store

    pics = out / "report"
    pics.mkdir(exist_ok=True)
    store = open_store(run.store)
    ep = store.episodes()[0]
    flow_version = state["flow"]["summary"]["version"]
    write_episode_viz(ep.frames(), ep.flow(flow_version), ep.flow_index(flow_version), pics / "flow.png")
    skills = skills_report(run.store, pics / "skills", skills=state["tokenize"]["summary"]["version"],
                           tokenizer=run.run_dir("tokenizer"), groups=8)
    first = run.seeds[0] if run.seeds else None
    for name in ("tokenizer", "policy", "flow2action", "bc"):
        src = run.run_dir(name, None if name == "tokenizer" else first) / "curves.png"
        if src.exists():
            shutil.copy(src, pics / f"curves-{name}.png")
    results_md = (run.run_dir("eval") / "results.md").read_text() if (run.run_dir("eval") / "results.md").exists() else ""
    offline_md = run.run_dir("eval") / "offline.md"
    offline_md = offline_md.read_text() if offline_md.exists() else "(not computed)\n"
    stage_lines = [f"| {s} | {state[s].get('seconds', 0):.0f} s | {_short(state[s].get('summary', {}))} |"
                   for s in run.stages() if s in state]
    tok = state["train-tokenizer"]["summary"]
    lines = [
        "# sofdata demo report", "",
        f"End-to-end SOF on built-in MetaWorld data. This invocation took **{seconds:.0f} s**; the stages "
        f"took {sum(state[s].get('seconds', 0) for s in run.stages() if s in state):.0f} s when they ran "
        f"(target {TARGET_S} s on 2 CPU cores; up-to-date stages are skipped on a rerun).", "",
        "| stage | time | result |", "|---|---|---|", *stage_lines, "",
        "## Closed-loop success", "", results_md,
        "## Where the chain loses (offline decomposition)", "",
        "Flow2Action's action error on held-out labeled episodes when fed the store's flow, the tokenizer's "
        "reconstruction of it and the flow decoded from the skill policy's tokens, beside BC:", "", offline_md,
        "## Optical flow", "", "Frame, colour-wheel flow and arrows:", "", "![flow](report/flow.png)", "",
        "## Skill tokenizer", "",
        f"Val L1 {tok.get('val_l1_px', 0):.4f} px at the working resolution (zero-flow baseline "
        f"{tok.get('val_zero_l1_px', 0):.4f}, per-segment mean-flow baseline {tok.get('val_mean_l1_px', 0):.4f}); "
        f"{skills['codes_used']}/{skills['vocab']} codes used over {skills['segments']} segments.", "",
        "![tokenizer curves](report/curves-tokenizer.png)", "",
        "Skill groups (K-means over code embeddings), each row a group: first frame + decoded flow plan:", "",
        "![gallery](report/skills/gallery.png)", "",
        "## Policy, Flow2Action and BC training", "",
        "![policy](report/curves-policy.png)", "", "![flow2action](report/curves-flow2action.png)", "",
        "![bc](report/curves-bc.png)", "",
    ]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    (out / "demo.json").write_text(json.dumps({"seconds": seconds, "state": state}, indent=2, default=str))
    return path


def _short(summary: dict[str, Any]) -> str:
    parts = []
    for k, v in summary.items():
        if isinstance(v, float):
            parts.append(f"{k} {v:.3g}")
        elif isinstance(v, (int, str)):
            parts.append(f"{k} {v}")
    return ", ".join(parts[:5])
