"""Recomputed flow makes the skills made from it stale: tokenize re-encodes them and `status` says so."""

import numpy as np
from synthetic import pattern_store

import sofdata
from sofdata.skills.model import preset
from sofdata.skills.tokenize import run_tokenize
from sofdata.skills.train import train_tokenizer
from sofdata.store.lineage import is_current
from sofdata.store.status import store_status


def _recompute_flow(store, eid: str) -> None:
    """Commit the episode's flow again (same numbers, a new commit), as a rerun with --overwrite does."""
    ep = store.episode(eid)
    flow, index = ep.flow("synthetic"), ep.flow_index("synthetic")
    with store.product_writer(eid, "flow", "synthetic") as pw:
        pw.append("flow", flow.astype(np.float16))
        pw.write("index", index)
        pw.commit({"kind": "flow", "version": "synthetic"}, overwrite=True)


def _skills_row(path):
    return next(r for r in store_status(path) if r["stage"].startswith("skills:"))


def test_recomputed_flow_marks_skills_stale(tmp_path):
    store = pattern_store(tmp_path / "s.zarr", episodes_per_pattern=1, t=24)
    train_tokenizer(tmp_path / "s.zarr", tmp_path / "tok", preset("tiny", horizon=8, batch=16), steps=4,
                    device="cpu")
    first = run_tokenize(tmp_path / "s.zarr", tmp_path / "tok", device="cpu")
    ids = sorted(first.computed)
    assert ids == store.episode_ids() and first.errors == []
    assert all(is_current(ep, "skills", first.version) for ep in store.episodes())
    assert _skills_row(tmp_path / "s.zarr")["state"] == "done"

    _recompute_flow(store, ids[0])
    ep = sofdata.open_store(tmp_path / "s.zarr").episode(ids[0])
    assert not is_current(ep, "skills", first.version)
    row = _skills_row(tmp_path / "s.zarr")
    assert row["state"] == "stale" and row["summary"]["stale"] == 1

    again = run_tokenize(tmp_path / "s.zarr", tmp_path / "tok", device="cpu")
    assert again.computed == [ids[0]] and sorted(again.skipped) == ids[1:]
    assert _skills_row(tmp_path / "s.zarr")["state"] == "done"


def _commit_flow(store, eid: str, episode_committed_at: float) -> None:
    ep = store.episode(eid)
    flow, index = ep.flow("synthetic"), ep.flow_index("synthetic")
    with store.product_writer(eid, "flow", "synthetic") as pw:
        pw.append("flow", flow.astype(np.float16))
        pw.write("index", index)
        pw.commit({"kind": "flow", "version": "synthetic", "config_hash": "x",
                   "episode_committed_at": episode_committed_at}, overwrite=True)


def test_flow_is_current_only_for_the_frames_and_config_it_was_made_from(tmp_path):
    store = pattern_store(tmp_path / "s.zarr", episodes_per_pattern=1, t=8)
    eid = store.episode_ids()[0]
    # the synthetic flow carries no episode stamp: a product without its upstream stamp is never current
    assert not is_current(store.episode(eid), "flow", "synthetic")
    committed_at = store.episode(eid).meta["committed_at"]
    _commit_flow(store, eid, committed_at)
    assert is_current(store.episode(eid), "flow", "synthetic", "x")
    assert not is_current(store.episode(eid), "flow", "synthetic", "other-config")
    _commit_flow(store, eid, committed_at - 1.0)  # made from frames committed earlier than the ones there now
    assert not is_current(store.episode(eid), "flow", "synthetic", "x")
