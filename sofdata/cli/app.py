"""The `sofdata` command: one Typer app assembled from one module per command group."""

from __future__ import annotations

from typing import Annotated

import typer

from sofdata.cli import bench_cmd, common, export_cmd
from sofdata.cli import ingest as ingest_cli
from sofdata.cli.ablation_cmd import (
    train_idm_cmd,
    train_pixel_tokenizer_cmd,
    train_skill2action_cmd,
)
from sofdata.cli.common import setup_logging
from sofdata.cli.evaluate_cmd import evaluate
from sofdata.cli.flow_cmd import flow, viz_app
from sofdata.cli.help_text import ProseGroup
from sofdata.cli.inspect_cmd import inspect
from sofdata.cli.pipeline_cmd import demo_cmd, run_cmd, status_cmd
from sofdata.cli.policy_cmd import train_bc_cmd, train_flow2action_cmd, train_policy_cmd
from sofdata.cli.proxies_cmd import proxies_cmd
from sofdata.cli.skills_cmd import skills_app, tokenize_cmd, train_tokenizer_cmd
from sofdata.cli.verify_cmd import verify
from sofdata.cli.view_cmd import view

app = typer.Typer(
    name="sofdata",
    help="Optical-flow and skill-token datasets from action-free robot videos.\n\n"
    "Stages: ingest -> flow (-> proxies) -> train-tokenizer -> tokenize -> train-policy / "
    "train-flow2action -> evaluate. Every stage is incremental: rerunning does only missing work.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    # Help is prose: ProseGroup joins each docstring paragraph's line breaks (so --help rewraps it to the
    # terminal), keeps "Example:" paragraphs line by line, and escapes brackets Rich would take for markup.
    rich_markup_mode="rich",
    cls=ProseGroup,
)
app.add_typer(ingest_cli.app, name="ingest")
app.command("inspect")(inspect)
app.command("verify")(verify)
app.command("flow")(flow)
app.command("proxies")(proxies_cmd)
app.command("train-tokenizer")(train_tokenizer_cmd)
app.command("tokenize")(tokenize_cmd)
app.add_typer(skills_app, name="skills")
app.command("train-policy")(train_policy_cmd)
app.command("train-flow2action")(train_flow2action_cmd)
app.command("train-bc")(train_bc_cmd)
app.command("train-pixel-tokenizer")(train_pixel_tokenizer_cmd)
app.command("train-skill2action")(train_skill2action_cmd)
app.command("train-idm")(train_idm_cmd)
app.add_typer(viz_app, name="viz")
app.command("view")(view)
app.command("evaluate")(evaluate)
app.add_typer(bench_cmd.app, name="bench")
app.add_typer(export_cmd.app, name="export")
app.command("run")(run_cmd)
app.command("status")(status_cmd)
app.command("demo")(demo_cmd)


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logs (also SOFDATA_DEBUG=1).")] = False,
) -> None:
    common.DEBUG = debug
    setup_logging()


def main() -> None:
    app()
