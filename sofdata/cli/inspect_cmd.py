"""`sofdata inspect STORE`: what is in a store."""

from __future__ import annotations

import json

from rich.table import Table

from sofdata.cli.common import JsonOpt, StoreArg, handle_errors, out
from sofdata.store import open_store

VERIFY_HINT = "chunks were not read; run `sofdata verify {}` to check every chunk (--repair removes damaged items)"


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024:
            return f"{n:.0f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


@handle_errors
def inspect(store: StoreArg, as_json: JsonOpt = False) -> None:
    """List episodes (frames, size, language, robot, products) and the flow/skill versions.

    One line per episode (frames, size, fps, language, which products it has), then each flow and skill
    version with how many episodes it covers. `--json` prints the same as one document
    (schemas/inspect.schema.json), for scripts.

    Metadata only: no chunk is read or checked, so a missing or damaged chunk does not show here
    (`data_verified: false` in --json); `sofdata verify STORE` checks every chunk.

    Example:
        sofdata inspect data/ros.zarr
        sofdata inspect data/ros.zarr --json
    """
    st = open_store(store)
    summary = st.summary()
    if as_json:
        out.print_json(json.dumps({**summary, "data_verified": False, "verify_hint": VERIFY_HINT.format(st.root)},
                                  default=str))
        return
    table = Table(title=f"{st.root}  (schema v{summary['schema_version']}, {_size(st.disk_bytes())})")
    robots = any(ep.get("embodiment") for ep in summary["episodes"])  # a robot column where one is recorded
    cols = ("episode", "frames", "HxW", "stored as", "fps", "actions", *(("robot",) if robots else ()),
            "language", "flow", "skills")
    for col in cols:
        table.add_column(col, overflow="fold")
    for ep in summary["episodes"]:
        robot = ((ep.get("embodiment") or {}).get("robot") or "-",) if robots else ()
        table.add_row(
            ep["id"], str(ep["num_frames"]), f"{ep['height']}x{ep['width']}", ep.get("frame_codec", "raw"),
            f"{ep['fps']:.1f}" if ep["fps"] else "-", "yes" if ep["has_actions"] else "-", *robot,
            ep["language"][:40], ",".join(ep["flows"]) or "-", ",".join(ep["skills"]) or "-",
        )
    out.print(table)
    total = sum(e["num_frames"] for e in summary["episodes"])
    out.print(f"{len(summary['episodes'])} episodes, {total} frames")
    for kind, versions in summary["products"].items():
        for v in versions:
            done = sum(v["name"] in e[{"flow": "flows"}.get(kind, kind)] for e in summary["episodes"])
            out.print(f"{kind} version [bold]{v['name']}[/]: {done}/{len(summary['episodes'])} episodes")
    out.print(f"Metadata only, data not verified: {VERIFY_HINT.format(st.root)}", markup=False, highlight=False)
