"""`sofdata skills report`: codebook usage, K-means groups of skills and a gallery of flow plans.

As in the paper's skill-space analysis: segments are embedded by their
quantized codes, clustered into 16 groups with K-means, and each group is shown
as sample first frames with the decoded flow plan drawn as arrows.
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


def skills_report(store_path: Any, out_dir: Path, *, skills: str | None = None, tokenizer: Path | None = None,
                  groups: int = 16, per_group: int = 4, seed: int = 0, device: str = "cpu") -> dict[str, Any]:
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
    summary = {"skills": version, "segments": len(rows), "codes_used": int((counts > 0).sum()), "vocab": vocab,
               "groups": int(labels.max() + 1), "group_sizes": np.bincount(labels).tolist(),
               "files": ["codebook_usage.png", "gallery.png"]}
    (out_dir / "skills_report.json").write_text(json.dumps(summary, indent=2))
    return summary
