"""The streamed loader's start reads each episode's frame pairs from its flow lineage (stride, gap and the
episode's frames), not from the product's index array; the same pairs as the array holds."""

import numpy as np
import pytest

import sofdata
from sofdata.skills.sampler import LoaderConfig, flow_pairs, stream_segments
from sofdata.store import Episode, index, layout


@pytest.mark.parametrize("mode", ["0", "1"])
def test_loader_start_takes_the_pairs_from_the_lineage(cli, tmp_path, monkeypatch, mode):
    from sofdata.bench.scale_episodes import write_tiny_trajectory

    monkeypatch.setenv(index.ENV, mode)
    raw = tmp_path / "raw"
    for i, frames in enumerate((9, 12, 7)):
        write_tiny_trajectory(raw / "traj_group0" / f"traj{i}", i, frames, 16)
    root = tmp_path / "s.zarr"
    cli("ingest", "bridge", raw, "--store", root)
    cli("flow", "--store", root, "--estimator", "dis", "--preset", "ultrafast", "--stride", 2, "--gap", 3)
    st = sofdata.open_store(root)
    version = st.resolve_product(layout.FLOW, None)
    stored = {ep.id: ep.flow_index(version) for ep in st.episodes()}
    assert {len(v) for v in stored.values()} == {2, 3, 5}  # (T - 3) / 2 pairs, rounded up

    def opened(self, name=None):
        raise AssertionError("the loader's start opened a flow index array")

    monkeypatch.setattr(Episode, "flow_index", opened)
    data = stream_segments(sofdata.open_store(root), version, 8, 16, loader=LoaderConfig(mode="stream"))
    for eid, frames in zip(data.episode_ids, data.images, strict=True):
        np.testing.assert_array_equal(frames.index, stored[eid][:, 0])
    assert len(data.samples) == sum(len(v) for v in stored.values())


def test_pairs_without_a_lineage_that_says_them_come_from_the_index_array(tmp_path):
    """A flow product written by another writer (no stride or gap in its lineage), or one computed on an
    episode since replaced: its index array is read."""
    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e0", {"language": "x"}) as wr:
        wr.append_frames(np.zeros((5, 6, 6, 3), np.uint8), np.arange(5) / 10.0)
        wr.commit()
    pairs = np.array([[0, 2], [1, 4], [3, 4]], np.int32)  # not frame_pairs of any stride and gap
    for version, lineage in (("other", {}), ("replaced", {"stride": 1, "gap": 1, "kind": "flow",
                                                           "episode_committed_at": 0.0})):
        store.register_product(layout.FLOW, version, {"config_hash": version})
        with store.product_writer("e0", layout.FLOW, version) as pw:
            pw.write(layout.FLOW, np.zeros((3, 2, 2, 2), np.float32))
            pw.write(layout.FLOW_INDEX, pairs)
            pw.commit(lineage)
        np.testing.assert_array_equal(flow_pairs(store.episode("e0"), version), pairs)
