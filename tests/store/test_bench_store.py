"""`sofdata bench store` end to end at a tiny size: every figure is there and the data figures hold."""

import json

import pytest


@pytest.mark.slow
def test_bench_store_tiny_runs_every_stage_and_reports_reads_three_ways(cli, tmp_path):
    doc = json.loads(cli("bench", "store", "--cache-mb", "1", "--ratio", "1", "--frames", "12", "--steps", "75",
                         "--small-episodes", "2", "--small-steps", "75", "--read-frames", "12",
                         "--workdir", tmp_path / "w", "--json").output)
    assert doc["source_bytes"] >= 2**20 and doc["dataset_over_budget"] >= 1.0
    assert doc["frames"] == doc["trajectories"] * 12
    assert 1.0 <= doc["store_frames_over_source"] <= 1.01  # the JPEG files as they are, plus zarr.json
    assert doc["flow_pairs"] == doc["frames"] - doc["trajectories"]
    assert set(doc["stages"]) == {"generate", "ingest", "flow", "train_stream", "proxies", "train_stream_proxies"}
    assert all(s["seconds"] > 0 for s in doc["stages"].values())
    for key in ("reads", "reads_median", "reads_cpu"):
        assert set(doc[key]) == {"bare_imdecode", "store_source", "store_raw"}
        assert all(v > 0 for v in doc[key].values())
    assert {"read_source_over_bare", "read_source_over_bare_median", "read_source_over_bare_cpu"} <= set(doc)
    assert set(doc["small_train"]) == {"memory", "stream"} and doc["train_steps"] == 75
    assert doc["loader_alone_steps_per_s"] > 0 and doc["loader_alone_over_memory_training"] > 0
    assert doc["proxy_size"] == "32x32" and doc["proxy_store_bytes"] > 0
    assert doc["train_stream_proxies_steps_per_s"] > 0 and doc["loader_alone_proxies_steps_per_s"] > 0
    assert doc["store_with_proxies_over_source"] > doc["store_over_source"]
    assert not (tmp_path / "w" / "big.zarr").exists()  # removed without --keep
