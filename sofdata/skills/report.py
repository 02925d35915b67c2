"""`sofdata skills report`: codebook usage, K-means groups of skills, a gallery of flow plans and, for a
store of several arms, the skill-token progress of each task across the arms.

As in the paper's skill-space analysis: segments are embedded by their
quantized codes, clustered into 16 groups with K-means, and each group is shown
as sample first frames with the decoded flow plan drawn as arrows.

Token progress (the paper's cross-embodiment figure, "skill token index progress across embodiments"):
where the episodes holding the skill version come from two or more embodiments (the robot an episode
records; episodes recording none count as one unnamed embodiment), every task shared by at least two
arms gets a panel of token_progress.png with each episode's token sequence (code index) over normalised
time 0..1, one colour per arm; skills_report.json holds the same sequences and an agreement figure
(see ``token_progress``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from sofdata.flow.viz import flow_plan
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer
from sofdata.store import open_store
from sofdata.train.embodiment import UNNAMED, robot_of


def kmeans(x: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Labels of scipy's k-means++ (kmeans2) on the rows of ``x``."""
    from scipy.cluster.vq import kmeans2

    k = max(1, min(k, len(np.unique(x, axis=0))))
    _, labels = kmeans2(x.astype(np.float64), k, minit="++", seed=seed)
    return labels


def code_embeddings(model, codes: np.ndarray) -> np.ndarray:
    """(S,n) token indices -> (S, n*dim) quantized code vectors, the space skills are clustered in."""
    with torch.no_grad():
        return model.codes_from_indices(torch.from_numpy(np.asarray(codes, dtype=np.int64))).flatten(1).numpy()


def purity(labels: np.ndarray, truth: np.ndarray) -> float:
    total = 0
    for c in np.unique(labels):
        _, counts = np.unique(truth[labels == c], return_counts=True)
        total += counts.max()
    return total / len(labels)


def token_sequence(codes: np.ndarray, starts: np.ndarray, flow_steps: int, horizon: int
                   ) -> tuple[list[int], list[float], list[int]]:
    """An episode's skill-token sequence as a skill policy executes it: non-overlapping segments tiled from
    the first stored start (each next one the first stored start at or after the previous start + H),
    their n tokens in order; token j of the segment at flow step s covers flow steps
    [s + j*H/n, s + (j+1)*H/n). Tokens starting past the episode's last flow step (the encoder pads the
    last segment) are dropped. Returns (tokens, normalised start time of each in [0, 1), segment starts).
    """
    codes = np.asarray(codes)
    starts = np.asarray(starts, dtype=np.int64)
    order = np.argsort(starts, kind="stable")
    n = codes.shape[1]
    step = max(1, horizon // n)  # flow steps per token
    tokens: list[int] = []
    times: list[float] = []
    chosen: list[int] = []
    nxt = None
    for i in order:
        s = int(starts[i])
        if nxt is not None and s < nxt:
            continue
        chosen.append(s)
        nxt = s + horizon
        for j in range(n):
            t = s + j * step
            if t < flow_steps:
                tokens.append(int(codes[i, j]))
                times.append(t / flow_steps)
    return tokens, times, chosen


def _binned(tokens: list[int], times: list[float], bins: int) -> np.ndarray:
    """The token in force at the centre of each of ``bins`` equal bins of normalised time."""
    centres = (np.arange(bins) + 0.5) / bins
    idx = np.searchsorted(np.asarray(times), centres, side="right") - 1
    return np.asarray(tokens)[np.clip(idx, 0, len(tokens) - 1)]


def _agreement(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(fraction of bins where two binned sequences hold the same token, that fraction expected by chance:
    sum over codes of the product of their bin frequencies in either sequence, i.e. the mean agreement
    when each sequence's bins are shuffled in time independently)."""
    same = float(np.mean(a == b))
    ca, na = np.unique(a, return_counts=True)
    cb, nb = np.unique(b, return_counts=True)
    fb = dict(zip(cb.tolist(), (nb / len(b)).tolist()))
    chance = float(sum(f * fb.get(c, 0.0) for c, f in zip(ca.tolist(), (na / len(a)).tolist())))
    return same, chance


def token_progress(eps: list[Any], version: str, horizon: int, *, flow: str | None, bins: int = 20) -> dict[str, Any]:
    """Per task shared by two or more arms, per arm: each episode's token sequence (``token_sequence``),
    and the cross-arm agreement.

    Agreement measures whether the arms go through the same tokens at the same point of the task: each
    sequence is read at the centres of ``bins`` equal bins of normalised time; for a pair of arms it is
    the mean, over every pair of one episode from each arm, of the fraction of bins whose token is the
    same code index (exact match; nearby FSQ codes count as different). ``chance`` beside it is the same
    pair mean of the agreement expected if each episode's bins were shuffled in time (from the token
    frequencies alone): agreement well above chance says the order of skills is shared, not just the
    vocabulary; a collapsed codebook gives agreement and chance both near 1. A task's ``agreement`` and
    ``chance`` are the means over its arm pairs. ``figure`` is None with a ``reason`` where there is no
    cross-arm comparison to draw. Time is normalised by the episode's steps: its flow fields (``flow``,
    the skill version's flow version) or, for a pixel tokenizer's skills (no flow), its frames - 1.
    """
    by_arm: dict[str, int] = {}
    groups: dict[str, dict[str, list[Any]]] = {}
    for ep in eps:
        arm = robot_of(ep) or UNNAMED
        by_arm[arm] = by_arm.get(arm, 0) + 1
        groups.setdefault(ep.task or "(no task)", {}).setdefault(arm, []).append(ep)
    out: dict[str, Any] = {"figure": None, "reason": None, "embodiments": dict(sorted(by_arm.items())),
                           "bins": bins, "tasks": {}, "tasks_of_one_arm": []}
    if len(by_arm) < 2:
        out["reason"] = (f"the episodes with skills {version} come from one embodiment "
                         f"({next(iter(by_arm), 'none')}): no cross-arm token progress to compare")
        return out
    for task in sorted(groups):
        arms = groups[task]
        if len(arms) < 2:
            out["tasks_of_one_arm"].append(task)
            continue
        seqs: dict[str, list[dict[str, Any]]] = {}
        binned: dict[str, list[np.ndarray]] = {}
        for arm in sorted(arms):
            for ep in sorted(arms[arm], key=lambda e: e.id):
                codes, starts = ep.skills(version)
                flow_steps = len(ep.flow_index(flow)) if flow else ep.num_frames - 1
                tokens, times, chosen = token_sequence(codes, starts, flow_steps, horizon)
                if not tokens:
                    continue
                seqs.setdefault(arm, []).append({"episode": ep.id, "flow_steps": flow_steps,
                                                 "segment_starts": chosen, "tokens": tokens,
                                                 "time": [round(t, 6) for t in times]})
                binned.setdefault(arm, []).append(_binned(tokens, times, bins))
        if len(seqs) < 2:
            out["tasks_of_one_arm"].append(task)
            continue
        pairs = []
        names = sorted(seqs)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                vals = [_agreement(x, y) for x in binned[a] for y in binned[b]]
                pairs.append({"arms": [a, b], "episode_pairs": len(vals),
                              "agreement": float(np.mean([v[0] for v in vals])),
                              "chance": float(np.mean([v[1] for v in vals]))})
        out["tasks"][task] = {"arms": seqs, "pairs": pairs,
                              "agreement": float(np.mean([p["agreement"] for p in pairs])),
                              "chance": float(np.mean([p["chance"] for p in pairs]))}
    if not out["tasks"]:
        out["reason"] = (f"no task is shared by two embodiments ({', '.join(sorted(by_arm))}): "
                         "no cross-arm token progress to compare")
    return out


def plot_token_progress(progress: dict[str, Any], path: Path, plt: Any) -> None:
    """token_progress.png: one panel per task, each episode's code index over normalised time as steps
    (a token holds until the next one starts; the last one until time 1), one colour per arm."""
    tasks = sorted(progress["tasks"])
    arms = sorted({a for t in tasks for a in progress["tasks"][t]["arms"]})
    colour = {a: plt.get_cmap("tab10")(i % 10) for i, a in enumerate(arms)}
    ncols = min(3, len(tasks))
    nrows = -(-len(tasks) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        entry = progress["tasks"][task]
        for arm, seqs in entry["arms"].items():
            alpha = max(0.25, 1.0 / len(seqs) ** 0.5)
            for k, seq in enumerate(seqs):
                x = list(seq["time"]) + [1.0]
                y = list(seq["tokens"]) + [seq["tokens"][-1]]
                ax.step(x, y, where="post", color=colour[arm], alpha=alpha, lw=1.2,
                        label=f"{arm} ({len(seqs)})" if k == 0 else None)
                ax.plot(seq["time"], seq["tokens"], ".", color=colour[arm], alpha=alpha, ms=3)
        ax.set_title(f"{task}: agreement {entry['agreement']:.2f} (chance {entry['chance']:.2f})", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_xlabel("normalised time")
        ax.set_ylabel("skill token (code index)")
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def skills_report(store_path: Any, out_dir: Path, *, skills: str | None = None, tokenizer: Path | None = None,
                  groups: int = 16, per_group: int = 4, seed: int = 0, device: str = "cpu",
                  progress_bins: int = 20) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    store = open_store(store_path)
    version = store.resolve_product("skills", skills)
    record = store.product_version("skills", version).record
    model, _ = load_tokenizer(Path(tokenizer or record["tokenizer"]), device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []  # (episode, start, codes)
    eps = {ep.id: ep for ep in store.episodes() if ep.has_product("skills", version)}
    for ep in eps.values():
        codes, starts = ep.skills(version)
        rows += [(ep.id, int(s), c) for s, c in zip(starts, codes)]
    all_codes = np.stack([r[2] for r in rows]).astype(np.int64)
    vocab = int(record["vocab_size"])
    counts = np.bincount(all_codes.reshape(-1), minlength=vocab)
    emb = code_embeddings(model, all_codes)
    labels = kmeans(emb, groups, seed)

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.bar(np.arange(vocab), counts, width=1.0)
    ax.set_title(f"{version}: {int((counts > 0).sum())}/{vocab} codes used")
    ax.set_xlabel("code index")
    ax.set_ylabel("count")
    fig.tight_layout()
    fig.savefig(out_dir / "codebook_usage.png", dpi=110)
    plt.close(fig)

    rng = np.random.default_rng(seed)
    tiles = []
    flow_version = record["flow"]
    for g in range(labels.max() + 1):
        members = np.flatnonzero(labels == g)
        pick = rng.choice(members, min(per_group, len(members)), replace=False) if len(members) else []
        row_tiles = []
        for i in pick:
            eid, start, codes = rows[i]
            ep = eps[eid]
            t = int(ep.flow_index(flow_version)[start, 0])
            frame = ep.frames(t, t + 1)
            plan = decode_plan(model, codes[None], frame)[0]  # (H,R,R,2)
            big = cv2.resize(frame[0], (128, 128), interpolation=cv2.INTER_NEAREST)
            row_tiles.append(flow_plan(big, plan))  # arrows: the segment's total displacement
        while len(row_tiles) < per_group:
            row_tiles.append(np.full((128, 128, 3), 255, np.uint8))
        tiles.append(np.concatenate(row_tiles, 1))
    gallery = np.concatenate(tiles, 0)
    cv2.imwrite(str(out_dir / "gallery.png"), cv2.cvtColor(gallery, cv2.COLOR_RGB2BGR))
    files = ["codebook_usage.png", "gallery.png"]
    progress = token_progress(list(eps.values()), version, int(record["horizon"]),
                              flow=record.get("flow"), bins=progress_bins)
    if progress["tasks"]:
        plot_token_progress(progress, out_dir / "token_progress.png", plt)
        progress["figure"] = "token_progress.png"
        files.append("token_progress.png")
    else:
        (out_dir / "token_progress.png").unlink(missing_ok=True)  # a figure of an earlier report is not this one
    summary = {"skills": version, "segments": len(rows), "codes_used": int((counts > 0).sum()), "vocab": vocab,
               "groups": int(labels.max() + 1), "group_sizes": np.bincount(labels).tolist(),
               "files": files, "token_progress": progress}
    (out_dir / "skills_report.json").write_text(json.dumps(summary, indent=2))
    return summary
