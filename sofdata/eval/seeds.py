"""Results over training seeds: per task and overall mean with the standard error across seeds.

A pipeline that lists ``seeds`` evaluates every seed's policies into ``eval/seed-<k>/results.json``;
this module reads those files and writes the combined table (``eval/results.json``, ``eval/results.md``)
with the paper's MetaWorld figures beside ours where the task is one of the paper's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import SofdataError
from sofdata.store.writer import write_json_atomic

# Table "Multi-Task Learning on MetaWorld" of the paper (50 videos + 10 labeled demos per task):
# success rate and its standard error per task.
PAPER_MT9: dict[str, dict[str, tuple[float, float]]] = {
    "sof": {"door-open": (0.98, 0.03), "door-close": (1.00, 0.00), "bin-picking": (0.24, 0.07),
            "box-close": (0.12, 0.07), "drawer-open": (0.78, 0.04), "faucet-close": (0.62, 0.06),
            "faucet-open": (0.99, 0.02), "handle-press": (0.69, 0.06), "assembly": (0.82, 0.07)},
    "bc": {"door-open": (0.64, 0.06), "door-close": (1.00, 0.00), "bin-picking": (0.00, 0.00),
           "box-close": (0.20, 0.07), "drawer-open": (0.63, 0.02), "faucet-close": (0.78, 0.04),
           "faucet-open": (1.00, 0.00), "handle-press": (0.87, 0.03), "assembly": (0.00, 0.00)},
}
PAPER_MT9_OVERALL = {"sof": (0.69, 0.02), "bc": (0.57, 0.01)}


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample standard deviation / sqrt(n)); SE 0 for one value."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    se = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else 0.0
    return float(arr.mean()), se


@dataclass
class SeededResult:
    method: str
    seeds: list[int]
    per_seed_overall: list[float]
    tasks: dict[str, list[float]]  # task -> success rate per seed
    stuck: list[tuple[int, int] | None] = field(default_factory=list)  # per seed: (ended stuck, failed) rollouts

    @property
    def stuck_total(self) -> tuple[int, int] | None:
        """(failed rollouts that ended stuck, failed rollouts) over all seeds; None unless every seed has them."""
        if not self.stuck or any(s is None for s in self.stuck):
            return None
        return sum(s[0] for s in self.stuck), sum(s[1] for s in self.stuck)

    @property
    def overall(self) -> tuple[float, float]:
        return mean_se(self.per_seed_overall)

    def task(self, name: str) -> tuple[float, float]:
        return mean_se(self.tasks[name])

    def to_dict(self) -> dict[str, Any]:
        mean, se = self.overall
        return {"method": self.method, "seeds": self.seeds, "overall": mean, "overall_se": se,
                "per_seed_overall": self.per_seed_overall,
                **({"stuck_failures": list(self.stuck_total)} if self.stuck_total else {}),
                "tasks": {t: {"success_rate": self.task(t)[0], "se": self.task(t)[1], "per_seed": v}
                          for t, v in self.tasks.items()}}


def aggregate(result_files: Sequence[Path], seeds: Sequence[int]) -> list[SeededResult]:
    """Combine one ``results.json`` per seed (same methods and tasks in each) into per-method results."""
    by_method: dict[str, SeededResult] = {}
    for path, seed in zip(result_files, seeds, strict=True):
        try:
            rows = json.loads(Path(path).read_text())
        except (OSError, ValueError) as err:
            raise SofdataError(f"{path}: cannot read the results of seed {seed} ({err})") from err
        for row in rows:
            res = by_method.setdefault(row["method"], SeededResult(row["method"], [], [], {}))
            res.seeds.append(seed)
            res.per_seed_overall.append(float(row["overall"]))
            for task, t in row["tasks"].items():
                res.tasks.setdefault(task, []).append(float(t["success_rate"]))
            stuck = [t.get("stuck_failures") for t in row["tasks"].values()]
            failed = sum(not ok for t in row["tasks"].values() for ok in t.get("successes", []))
            res.stuck.append(None if not stuck or None in stuck else (sum(stuck), failed))
    for res in by_method.values():
        uneven = [t for t, v in res.tasks.items() if len(v) != len(res.seeds)]
        if uneven:
            raise SofdataError(f"method {res.method!r}: task(s) {', '.join(uneven)} missing from some seeds' results")
    return list(by_method.values())


def to_markdown(results: Sequence[SeededResult], *, paper: bool = True) -> str:
    """Mean ± SE over seeds per task and overall, with the paper's rows for the tasks it reports."""
    if not results:
        return "(no results)\n"
    tasks = list(results[0].tasks)
    header = ["method", *tasks, "overall"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in results:
        cells = [f"{r.task(t)[0]:.2f} ± {r.task(t)[1]:.2f}" for t in tasks]
        mean, se = r.overall
        lines.append(f"| {r.method} ({len(r.seeds)} seeds) | " + " | ".join(cells) + f" | **{mean:.2f} ± {se:.2f}** |")
    paper_rows = 0
    if paper:
        for method in (r.method for r in results):
            ref = PAPER_MT9.get(method)
            if not ref or not any(t in ref for t in tasks):
                continue
            cells = [f"{ref[t][0]:.2f} ± {ref[t][1]:.2f}" if t in ref else "—" for t in tasks]
            overall = (f"{PAPER_MT9_OVERALL[method][0]:.2f} ± {PAPER_MT9_OVERALL[method][1]:.2f}"
                       if set(tasks) == set(ref) else "— (other tasks)")
            lines.append(f"| {method} (paper) | " + " | ".join(cells) + f" | {overall} |")
            paper_rows += 1
    lines += ["", f"± is the standard error over training seeds ({', '.join(map(str, results[0].seeds))}); "
              "per seed the overall was " + "; ".join(
                  f"{r.method} " + " / ".join(f"{v:.2f}" for v in r.per_seed_overall) for r in results) + "."]
    stuck = [f"{r.method} {r.stuck_total[0]} / {r.stuck_total[1]}" for r in results if r.stuck_total]
    if stuck:
        from sofdata.eval.bench import stuck_rule

        lines.append(f"Failed rollouts that ended stuck, all seeds ({stuck_rule()}): " + ", ".join(stuck) + ".")
    if paper_rows:
        lines.append("Paper rows: the paper's MetaWorld table (50 videos + 10 labeled demos per task, "
                     "its own seeds and image size).")
    return "\n".join(lines) + "\n"


def write_aggregate(eval_dirs: Sequence[Path], out_dir: Path, seeds: Sequence[int]) -> list[SeededResult]:
    """Read ``<eval_dir>/results.json`` per seed, write ``out_dir/results.{json,md}``."""
    results = aggregate([Path(d) / "results.json" for d in eval_dirs], seeds)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "results.json", [r.to_dict() for r in results])
    (out_dir / "results.md").write_text(to_markdown(results))
    return results


__all__ = ["PAPER_MT9", "PAPER_MT9_OVERALL", "SeededResult", "aggregate", "mean_se", "to_markdown",
           "write_aggregate"]
