"""`sofdata run`, `sofdata status`, `sofdata demo`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from sofdata.cli.common import JsonOpt, console, handle_errors, out

SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override a key: flow.estimator=dis, store=x.zarr.")]


def _say(msg: str) -> None:
    console.print(msg, highlight=False, markup=False)


@handle_errors
def run_cmd(
    pipeline: Annotated[str, typer.Argument(help="Pipeline file or shipped name (metaworld-mt9, libero-goal, ...).")],
    until: Annotated[str | None, typer.Option(help="Stop after this stage.")] = None,
    start: Annotated[str | None, typer.Option("--from", help="Rerun from this stage on (earlier ones must be done).")] = None,
    overrides: SetOpt = None,
) -> None:
    """Run a pipeline's stages in order; stages whose inputs are unchanged are skipped.

    PIPELINE is a YAML file or the name of a shipped one (pipelines/*.yaml), checked against
    schemas/pipeline.schema.json. Each stage's fingerprint (its options and its inputs) decides whether
    it runs again. `--set key=value` overrides a key, `--from` / `--until` run a range of stages.

    Example:
        sofdata run pipelines/rosbag.yaml --set sources.0.paths=[/data/bags]
        sofdata run metaworld-mt9-cpu --until flow
    """
    from sofdata.pipeline.runner import PipelineRun
    from sofdata.pipeline.spec import load_pipeline

    run = PipelineRun(load_pipeline(pipeline, overrides), _say)
    t0 = time.perf_counter()
    run.run(until=until, start=start)
    console.print(f"pipeline {run.spec['name']}: finished in {time.perf_counter() - t0:.0f} s (state in {run.state_path})")


def _status_table(rows, title: str) -> None:
    table = Table(title=title)
    for col in ("stage", "state", "ran", "summary"):
        table.add_column(col, overflow="fold")
    colour = {"done": "green", "stale": "yellow", "missing": "red"}
    for r in rows:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(r["ran_at"])) if r["ran_at"] else "-"
        summ = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in r["summary"].items()
                         if not isinstance(v, dict))
        table.add_row(r["stage"], f"[{colour.get(r['state'], 'white')}]{r['state']}[/]", when, summ)
    out.print(table)


@handle_errors
def status_cmd(
    target: Annotated[str, typer.Argument(help="A pipeline (file or shipped name) or a store directory.")],
    as_json: JsonOpt = False,
    overrides: SetOpt = None,
) -> None:
    """Stages (pipeline) or products (store) with done / stale / missing, counts and when each ran.

    For a pipeline, each stage is done, stale (its inputs or options changed) or missing; for a store,
    each product version with the episodes it covers.

    Example:
        sofdata status pipelines/demo.yaml
        sofdata status data/ros.zarr --json
    """
    from sofdata.store import is_store
    from sofdata.store.status import store_status

    path = Path(target)
    if is_store(path):
        rows = store_status(path)
        title = f"store {path}"
    else:
        from sofdata.pipeline.runner import PipelineRun
        from sofdata.pipeline.spec import load_pipeline

        run = PipelineRun(load_pipeline(target, overrides))
        rows = [{"stage": s.stage, "state": s.state, "ran_at": s.ran_at, "summary": s.summary} for s in run.status()]
        if run.spec.get("ablations"):  # each variant's stages, as NAME/STAGE
            from sofdata.pipeline.ablations import ablation_status

            rows += [{"stage": s.stage, "state": s.state, "ran_at": s.ran_at, "summary": s.summary}
                     for s in ablation_status(run)]
        title = f"pipeline {run.spec['name']} (store {run.store})"
    if as_json:
        out.print_json(json.dumps(rows, default=str))
    else:
        _status_table(rows, title)


@handle_errors
def demo_cmd(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the store, runs and REPORT.md.")] = Path("sofdata-demo"),
    overrides: SetOpt = None,
) -> None:
    """The main job: a small, real end-to-end SOF run on built-in MetaWorld data, with a report.

    Ingest, optical flow, skill tokenizer, tokenize, skill policy, Flow2Action, a BC baseline and
    closed-loop evaluation (pipelines/demo.yaml, tiny presets) end in OUT/REPORT.md: results table, flow
    pictures, training curves, skill gallery. About 6 minutes on 2 CPU cores; a rerun reuses everything
    already done.

    Example:
        sofdata demo --out sofdata-demo
    """
    from sofdata.pipeline.demo import TARGET_S, run_demo

    t0 = time.perf_counter()
    report = run_demo(out_dir, say=_say, overrides=overrides)
    seconds = time.perf_counter() - t0
    verdict = "within" if seconds <= TARGET_S else "over"
    console.print(f"demo finished in {seconds:.0f} s ({verdict} the {TARGET_S} s target); report: {report}")
