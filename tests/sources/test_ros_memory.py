"""Streaming: peak RSS of an ingest does not grow with the recording's length."""

import subprocess
import sys

import numpy as np
from ros_fixtures import TS2, image_msg

PROBE = """
import resource, sys
from sofdata.ingest.stage import ingest
r = ingest("rosbag", [sys.argv[1]], sys.argv[2])
assert r.ok, r.errors
print(r.frames, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""


def _bag(path, n, h=240, w=320):
    from rosbags.rosbag2 import StoragePlugin, Writer

    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        conn = wr.add_connection("/cam", "sensor_msgs/msg/Image", typestore=TS2)
        for i in range(n):
            img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            wr.write(conn, int((1 + i * 0.05) * 1e9), TS2.serialize_cdr(image_msg(TS2, img, 1 + i * 0.05),
                                                                        "sensor_msgs/msg/Image"))


def test_peak_rss_flat_in_recording_length(tmp_path):
    peaks = {}
    for n in (100, 500):
        _bag(tmp_path / f"b{n}", n)
        out = subprocess.run([sys.executable, "-c", PROBE, tmp_path / f"b{n}", tmp_path / f"s{n}.zarr"],
                             check=True, capture_output=True, text=True).stdout.split()
        assert int(out[0]) == n
        peaks[n] = int(out[1])
    frame_mb = 240 * 320 * 3 / 2**20
    grown = peaks[500] - peaks[100]
    # 400 more frames are 88 MB of pixels; a streamed reader holds a chunk (32 frames, 7 MB) at a time.
    assert grown < 0.25 * 400 * frame_mb, peaks
