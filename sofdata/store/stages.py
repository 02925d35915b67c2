"""What the per-episode product stages (flow, tokenize) share: their report and their episode loop."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from sofdata.errors import isolate
from sofdata.store import Episode


@dataclass
class StageReport:
    version: str
    computed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0


def run_episodes(todo: Iterable[Episode], work: Callable[[Episode], int], report: StageReport,
                 on_episode: Callable[[str, str | None], None] | None = None) -> int:
    """``work`` each episode in turn; any error of one episode (see ``sofdata.errors.isolate``) becomes a
    one-line report entry and the rest go on. Returns the summed counts of the episodes that succeeded."""
    total = 0
    for ep in todo:
        with isolate(report.errors, f"episode {ep.id}") as guard:
            total += work(ep)
        if guard.error is not None:
            if on_episode:
                on_episode(ep.id, guard.error)
            continue
        report.computed.append(ep.id)
        if on_episode:
            on_episode(ep.id, None)
    return total
