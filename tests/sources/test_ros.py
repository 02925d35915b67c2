"""ROS 1/2 bags and MCAP files written with their own writers; pixels, colour order, time, actions."""

import numpy as np
import pytest
from ros_fixtures import (
    smooth_rgb,
    write_mcap_foxglove_json,
    write_mcap_foxglove_protobuf,
    write_mcap_ros2,
    write_ros1,
    write_ros2,
)

import sofdata

TIMES = [100.0 + 0.1 * i for i in range(8)]


def _eps(store):
    return sofdata.open_store(store).episodes()


@pytest.mark.parametrize("encoding, pad", [("bgr8", 0), ("bgr8", 7), ("rgb8", 3), ("rgba8", 0), ("mono8", 5)])
def test_ros1_raw_encodings_with_padded_rows(tmp_path, cli, encoding, pad):
    bag = tmp_path / "r.bag"
    write_ros1(bag, TIMES, encoding=encoding, pad=pad)
    cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr")
    (ep,) = _eps(tmp_path / "s.zarr")
    frames = ep.frames()
    assert frames.shape == (8, 24, 32, 3)
    want = smooth_rgb(3)
    if encoding == "mono8":
        want = np.repeat(want[..., :1], 3, 2)
    np.testing.assert_array_equal(frames[3], want)
    np.testing.assert_allclose(ep.timestamps(), np.arange(8) * 0.1, atol=1e-6)
    assert ep.meta["extra"]["time_source"] == "header" and ep.fps == pytest.approx(10)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_folders_both_storages_red_is_red(tmp_path, cli, storage):
    bag = tmp_path / f"b_{storage}"
    write_ros2(bag, TIMES, storage=storage, compressed=True, red=True)
    cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr")
    (ep,) = _eps(tmp_path / "s.zarr")
    assert tuple(ep.frames()[0, 5, 5]) == (255, 0, 0)  # png of pure red stays (255,0,0) in RGB


def test_mcap_ros2_padded_bgr_and_compressed(tmp_path, cli):
    f = tmp_path / "ros2.mcap"
    write_mcap_ros2(f, TIMES, encoding="bgr8", pad=5)
    cli("ingest", "mcap", f, "--store", tmp_path / "a.zarr", "--image-topic", "/raw")
    (ep,) = _eps(tmp_path / "a.zarr")
    np.testing.assert_array_equal(ep.frames()[2], smooth_rgb(2))
    cli("ingest", "mcap", f, "--store", tmp_path / "b.zarr", "--image-topic", "/compressed")
    (ep,) = _eps(tmp_path / "b.zarr")
    assert np.abs(ep.frames()[2].astype(int) - smooth_rgb(2)).mean() < 4  # jpeg, "rgb8; jpeg compressed bgr8"
    # the same file through rosbags' AnyReader
    cli("ingest", "rosbag", f, "--store", tmp_path / "c.zarr", "--image-topic", "/raw")
    np.testing.assert_array_equal(_eps(tmp_path / "c.zarr")[0].frames(), _eps(tmp_path / "a.zarr")[0].frames())


def test_mcap_png_red(tmp_path, cli):
    f = tmp_path / "red.mcap"
    write_mcap_ros2(f, TIMES[:3], png=True)
    cli("ingest", "mcap", f, "--store", tmp_path / "s.zarr", "--image-topic", "/compressed")
    assert tuple(_eps(tmp_path / "s.zarr")[0].frames()[0, 0, 0]) == (255, 0, 0)


@pytest.mark.parametrize("raw", [False, True])
def test_foxglove_json_channels(tmp_path, cli, raw):
    f = tmp_path / "fox.mcap"
    write_mcap_foxglove_json(f, TIMES, raw=raw)
    cli("ingest", "mcap", f, "--store", tmp_path / "s.zarr")  # the only image topic is used
    (ep,) = _eps(tmp_path / "s.zarr")
    np.testing.assert_array_equal(ep.frames()[4], smooth_rgb(4))
    np.testing.assert_allclose(ep.timestamps()[1], 0.1, atol=1e-6)


def test_foxglove_protobuf_channel(tmp_path, cli):
    f = tmp_path / "pb.mcap"
    write_mcap_foxglove_protobuf(f, TIMES)
    cli("ingest", "mcap", f, "--store", tmp_path / "s.zarr")
    (ep,) = _eps(tmp_path / "s.zarr")
    np.testing.assert_array_equal(ep.frames()[5], smooth_rgb(5))
    assert ep.meta["extra"]["time_source"] == "header"


def test_topic_listing_and_missing_topic(tmp_path, cli):
    bag = tmp_path / "two"
    write_ros2(bag, TIMES, extra_image_topic=True)
    r = cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1 and "several image topics" in r.output and "/cam2" in r.output
    assert "--image-topic" in r.output and "24x32" in r.output
    r = cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", "--image-topic", "/nope", ok=False)
    assert "no image topic '/nope'" in r.output


def test_actions_aligned_by_nearest_stamp_and_split_at_gaps(tmp_path, cli):
    times = [10.0 + 0.1 * i for i in range(6)] + [20.0 + 0.1 * i for i in range(4)]
    bag = tmp_path / "act.bag"
    write_ros1(bag, times, action_times=[t + 0.02 for t in times])
    cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", "--action-topic", "/cmd_vel", "--split-gap-s", "1.0",
        "--language", "drive")
    eps = _eps(tmp_path / "s.zarr")
    assert [e.num_frames for e in eps] == [6, 4] and eps[0].language == "drive"
    acts = eps[1].actions()
    assert acts.shape == (4, 6)
    np.testing.assert_allclose(acts[:, 0], [6, 7, 8, 9])  # Twist linear.x = message index
    assert eps[1].meta["extra"]["action_max_dt_s"] == pytest.approx(0.02, abs=1e-6)


def test_fps_resampling(tmp_path, cli):
    times = [1.0 + 0.05 * i for i in range(20)]
    bag = tmp_path / "fast.bag"
    write_ros1(bag, times)
    cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", "--fps", "5")
    (ep,) = _eps(tmp_path / "s.zarr")
    assert ep.num_frames == 5 and ep.fps == 5
    np.testing.assert_allclose(np.diff(ep.timestamps()), 0.2, atol=1e-6)


def test_corrupt_jpeg_fails_episode_or_is_skipped(tmp_path, cli):
    bag = tmp_path / "c"
    write_ros2(bag, TIMES, compressed=True, corrupt_index=3)
    r = cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", ok=False)  # default: --on-corrupt-frame fail
    assert r.exit_code == 1 and "message 3" in r.output and "--on-corrupt-frame skip" in r.output
    assert len(_eps(tmp_path / "s.zarr")) == 0
    r = cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr", "--on-corrupt-frame", "skip")
    assert "WARNING" in r.output and "message 3" in r.output and "frame skipped" in r.output
    (ep,) = _eps(tmp_path / "s.zarr")
    assert ep.num_frames == 7 and ep.meta["extra"]["skipped_frames"] == [3]


def test_bad_recordings_reported_batch_goes_on(tmp_path, cli):
    good = tmp_path / "good.bag"
    write_ros1(good, TIMES)
    trunc = tmp_path / "trunc.mcap"
    write_mcap_ros2(trunc, TIMES)
    trunc.write_bytes(trunc.read_bytes()[: len(trunc.read_bytes()) // 2])
    empty = tmp_path / "empty.bag"
    write_ros1(empty, [])
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    r = cli("ingest", "rosbag", good, trunc, empty, junk, "--store", tmp_path / "s.zarr", "--image-topic",
            "/cam/image", ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    errors = [line for line in r.output.splitlines() if line.startswith("ERROR")]
    assert len(errors) == 3, r.output
    assert any("trunc.mcap" in e for e in errors) and any("empty.bag" in e for e in errors)
    assert any("junk.bag" in e for e in errors)
    assert len(_eps(tmp_path / "s.zarr")) == 1
    r = cli("ingest", "mcap", trunc, "--store", tmp_path / "m.zarr", "--image-topic", "/raw", ok=False)
    assert "trunc.mcap" in r.output and "ERROR" in r.output


def test_rerun_is_noop(tmp_path, cli):
    bag = tmp_path / "r.bag"
    write_ros1(bag, TIMES)
    cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr")
    r = cli("ingest", "rosbag", bag, "--store", tmp_path / "s.zarr")
    assert "0 episode(s) written" in r.output
