"""`sofdata bench scale-episodes` at a small size: every stage runs on a real store and the counts hold."""

import json

from sofdata.store import index


def test_bench_scale_episodes_smoke_reports_every_stage(cli, tmp_path):
    n = 6
    doc = json.loads(cli("bench", "scale-episodes", "--episodes", n, "--frames", 3, "--size", 16,
                         "--workdir", tmp_path / "w", "--json").output)
    assert doc["episodes"] == n
    stages = doc["stages"]
    assert list(stages) == ["ingest", "ingest_rerun", "flow", "flow_rerun", "inspect", "status", "verify",
                            "loader_start"]
    for row in stages.values():
        assert row["seconds"] > 0 and row["ms_per_episode"] > 0
        assert sum(row["file_ops"].values()) > 0  # every stage reads the store
    # the writing stages commit by renames and leave files; ingest keeps each JPEG frame as a file of its own
    assert stages["ingest"]["file_ops"]["rename"] >= n
    assert stages["ingest"]["files_per_episode"] >= 4
    assert stages["flow"]["files_per_episode"] > stages["ingest"]["files_per_episode"]
    assert "rename" not in stages["ingest_rerun"]["file_ops"] and "rename" not in stages["flow_rerun"]["file_ops"]
    after_flow = round(stages["flow"]["files_per_episode"] * n)  # reading adds no file but the index's sections
    assert after_flow <= doc["store_files"] <= after_flow + 2 * len(index.SECTIONS)  # a snapshot and a log each
    assert doc["files_by_part"]["episodes"] >= n * 4
    assert not (tmp_path / "w" / "tiny.zarr").exists()  # removed without --keep


def test_bench_scale_episodes_compares_the_frame_layouts(cli, tmp_path):
    """--compare-layouts: the same episodes ingested with one file per frame and packed (one shard file per
    episode): packed stores hold frames - 1 fewer files per episode, and every stage ran on both."""
    n, frames = 4, 5
    doc = json.loads(cli("bench", "scale-episodes", "--episodes", n, "--frames", frames, "--size", 16,
                         "--compare-layouts", "--repeats", 1, "--workdir", tmp_path / "w", "--json").output)
    ab = doc["layout_ab"]
    assert list(ab) == ["ingest", "ingest_rerun", "inspect", "verify", "frames"]
    for row in ab.values():
        assert row["files"]["seconds"] > 0 and row["packed"]["seconds"] > 0 and row["files_over_packed"] > 0
    files, packed = ab["ingest"]["files"]["files_per_episode"], ab["ingest"]["packed"]["files_per_episode"]
    assert files - packed == frames - 1
    assert ab["frames"]["packed"]["file_ops"]["open"] < ab["frames"]["files"]["file_ops"]["open"]


def test_bench_scale_episodes_compares_the_index_modes(cli, tmp_path):
    """--compare-index: every stage on fresh stores with the episode index off, on (checked) and trusted; a
    flow rerun with the index reads a few files, not every episode's and product's zarr.json."""
    n = 8
    doc = json.loads(cli("bench", "scale-episodes", "--episodes", n, "--frames", 3, "--size", 16,
                         "--compare-index", "--repeats", 1, "--workdir", tmp_path / "w", "--json").output)
    ab = doc["index_ab"]
    assert list(ab) == ["ingest", "ingest_rerun", "flow", "flow_rerun", "inspect", "status", "loader_start"]
    for row in ab.values():
        assert all(row[m]["seconds"] > 0 for m in ("off", "on", "trust"))
    off, on, trust = (ab["flow_rerun"][m]["file_ops"] for m in ("off", "on", "trust"))
    assert trust["open"] <= on["open"] <= off["open"] - n and trust.get("stat", 0) < on["stat"]
