"""`sofdata export hf`: a store's skill segments as a Hugging Face ``datasets`` DatasetDict.

One row per skill segment: episode id, start, language, task, the skill codes
and, on request, the first frame (``datasets.Image``), the flow segment at a
stated resolution (float16, working-resolution pixels) and the action chunk of
labeled episodes. Rows come from a generator, so the export streams through
Arrow files whatever the store's size. A dataset card (README.md) is written
from the store's lineage.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import ConfigError, isolate
from sofdata.skills.segments import resize_flow, split_episodes
from sofdata.store import Episode, open_store
from sofdata.store.frames import take_padded


def _features(with_frames: bool, with_flow: bool, horizon: int, res: int):
    import datasets as hf

    feats = {
        "episode_id": hf.Value("string"), "start": hf.Value("int32"), "language": hf.Value("string"),
        "task": hf.Value("string"), "codes": hf.Sequence(hf.Value("int16")),
        "has_actions": hf.Value("bool"), "actions": hf.Sequence(hf.Sequence(hf.Value("float32"))),
    }
    if with_frames:
        feats["first_frame"] = hf.Image()
    if with_flow:
        feats["flow"] = hf.Array4D(shape=(horizon, res, res, 2), dtype="float16")
    return hf.Features(feats)


_FAILED: dict[str, list[str]] = {}  # export token -> one line per episode left out (filled by _rows)


def _rows(store_root: str, ids: list[str], skills: str, index_flow: str, flow: str | None, with_frames: bool,
          horizon: int, res: int, token: str = "") -> Iterator[dict[str, Any]]:
    store = open_store(store_root)
    for eid in ids:
        with isolate(_FAILED.setdefault(token, []), f"episode {eid}") as guard:  # a damaged episode is left out
            ep = store.episode(eid)
            codes, starts = ep.skills(skills)
            index = ep.flow_index(index_flow)  # flow step -> frame of the skill version's flow
            flows = resize_flow(ep.flow(flow), res).astype(np.float16) if flow else None
            actions = ep.actions()
            frames = ep.frames() if with_frames else None
        if guard.error is not None:
            continue
        for c, s in zip(codes, starts):
            row: dict[str, Any] = {"episode_id": ep.id, "start": int(s), "language": ep.language, "task": ep.task,
                                   "codes": c.astype(np.int16).tolist(), "has_actions": actions is not None,
                                   "actions": []}
            frame_t = int(index[s, 0])
            if actions is not None:
                row["actions"] = actions[frame_t : frame_t + horizon].tolist()
            if with_frames:
                row["first_frame"] = frames[frame_t]
            if flows is not None:
                row["flow"] = take_padded(flows, int(s), horizon)[0]
            yield row


def dataset_card(store, skills: str, flow: str | None, counts: dict[str, int], res: int, with_frames: bool) -> str:
    rec = store.product_version("skills", skills).record
    flow_name = rec["flow"]
    frec = store.product_version("flow", flow_name).record
    est = frec.get("estimator", {})
    sources = sorted({e.meta.get("source_kind", "?") for e in store.episodes()})
    lines = [
        "---", "license: other", "tags: [robotics, optical-flow, skills, sofdata]", "---", "",
        f"# Skill tokens from {store.root.name}", "",
        "Exported by `sofdata export hf`: one row per skill segment (SOF, *Learning Skills from Action-Free Videos*).",
        "", "## Lineage", "",
        f"- sources: {', '.join(sources)}; {sum(1 for _ in store.episode_ids())} episodes",
        f"- flow version `{flow_name}`: estimator {est.get('name')} {est.get('version')}, parameters "
        f"{json.dumps(est.get('params', {}))}, weights sha256 {est.get('weights_sha256') or 'none (no weights)'}",
        f"- skill version `{skills}`: tokenizer checkpoint sha256 {rec.get('tokenizer_sha256')}, "
        f"{rec.get('num_tokens')} tokens per segment of {rec.get('horizon')} flow steps, vocabulary {rec.get('vocab_size')}",
        "", "## Splits", "", *(f"- {k}: {v} segments" for k, v in counts.items()), "",
        "## Columns", "",
        "- `episode_id`, `start` (flow step where the segment starts), `language`, `task`",
        "- `codes`: FSQ skill token indices (int16)",
        "- `has_actions`, `actions`: the action chunk of action-labeled episodes (empty otherwise)",
    ]
    if with_frames:
        lines.append("- `first_frame`: the RGB frame at the segment's start (Image)")
    if flow:
        lines.append(f"- `flow`: the flow segment, ({rec.get('horizon')}, {res}, {res}, 2) float16, pixels at {res}x{res}, "
                     "channel 0 = x; segments running past an episode's end repeat its last field")
    return "\n".join(lines) + "\n"


def export_hf(store_path: Any, out_dir: Path, *, skills: str | None = None, flow: str | None = None,
              with_frames: bool = False, flow_size: int = 32, seed: int = 0, val_fraction: float = 0.1,
              errors: list[str] | None = None) -> dict[str, int]:
    """Rows per split; an episode that cannot be read is left out with one line in ``errors``."""
    import datasets as hf

    store = open_store(store_path)
    version = store.resolve_product("skills", skills)
    rec = store.product_version("skills", version).record
    if flow is not None:
        store.resolve_product("flow", flow)
    eps: list[Episode] = [e for e in store.episodes() if e.has_product("skills", version)]
    if not eps:
        raise ConfigError(f"no episode has skill version {version!r}")
    train, val = split_episodes(eps, val_fraction, seed)
    out_dir = Path(out_dir)
    feats = _features(with_frames, flow is not None, int(rec["horizon"]), flow_size)
    splits, counts = {}, {}
    token = f"{os.getpid()}-{id(splits)}"
    with tempfile.TemporaryDirectory(prefix="sofdata-hf-") as cache:
        for name, ids in (("train", train), ("validation", val)):
            if not ids:
                continue
            try:
                ds = hf.Dataset.from_generator(
                    _rows, features=feats, cache_dir=cache, keep_in_memory=False,
                    gen_kwargs={"store_root": str(store.root), "ids": ids, "skills": version,
                                "index_flow": rec["flow"], "flow": flow, "with_frames": with_frames,
                                "horizon": int(rec["horizon"]), "res": flow_size, "token": token},
                )
            except ValueError as err:  # datasets refuses a split with no rows: every episode in it was left out
                if "corresponds to no data" not in str(err) or not _FAILED.get(token):
                    raise
                continue
            splits[name] = ds
            counts[name] = len(ds)
        tmp_out = out_dir.with_name(out_dir.name + ".partial")
        shutil.rmtree(tmp_out, ignore_errors=True)
        hf.DatasetDict(splits).save_to_disk(str(tmp_out))
    if errors is not None:
        errors.extend(_FAILED.pop(token, []))
    (tmp_out / "README.md").write_text(dataset_card(store, version, flow, counts, flow_size, with_frames))
    shutil.rmtree(out_dir, ignore_errors=True)
    tmp_out.rename(out_dir)
    return counts
