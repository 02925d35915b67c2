"""What the per-episode product stages (flow, tokenize) share: their report and their episode loop."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from sofdata.store import Episode


@dataclass
class StageReport:
    version: str
    computed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0


def run_episodes(todo: Iterable[Episode], work: Callable[[Episode], int], report: StageReport,
                 catch: tuple[type[BaseException], ...],
                 on_episode: Callable[[str, str | None], None] | None = None) -> int:
    """``work`` each episode in turn; an error in ``catch`` becomes a one-line report entry and the rest
    go on. Returns the summed counts of the episodes that succeeded."""
    total = 0
    for ep in todo:
        try:
            total += work(ep)
        except catch as err:
            msg = f"episode {ep.id}: {err}"
            report.errors.append(msg)
            if on_episode:
                on_episode(ep.id, msg)
            continue
        report.computed.append(ep.id)
        if on_episode:
            on_episode(ep.id, None)
    return total
