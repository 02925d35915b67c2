"""``Episode.frames(size=...)``: frames at a working size, JPEG decoded at a reduced scale."""

import cv2
import numpy as np
import pytest
from packed_frames import replace_frame

import sofdata
from sofdata.errors import DamagedDataError
from sofdata.store.frame_codec import decode_image_at, jpeg_reduction
from sofdata.store.frames import resize_frames


def _frames(t=6, h=96, w=128):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([np.stack([(xx * 2 + i * 9) % 256, (yy * 3) % 256, ((xx + yy) // 2 + i) % 256], -1)
                     for i in range(t)]).astype(np.uint8)


def _episode(tmp_path, codec):
    store = sofdata.create_store(tmp_path / f"{codec.replace(':', '')}.zarr")
    with store.episode_writer("ep0", {"task": "t"}, frame_codec=codec) as w:
        w.append_frames(_frames(), np.arange(6) / 10)
        w.commit()
    return store.episode("ep0")


def test_jpeg_reduction_is_the_largest_scale_that_keeps_the_size():
    assert jpeg_reduction((480, 640), (32, 32)) == 8
    assert jpeg_reduction((480, 640), (64, 64)) == 4  # 60x80 at 1/8 would be upsampled
    assert jpeg_reduction((480, 640), (128, 160)) == 2
    assert jpeg_reduction((480, 640), (480, 640)) == 1
    assert jpeg_reduction((481, 641), (61, 81)) == 8  # libjpeg rounds up: ceil(481 / 8) = 61
    assert jpeg_reduction((480, 640), None) == 1


@pytest.mark.parametrize("codec", ["raw", "png"])
def test_lossless_frames_at_a_size_equal_resize_frames(tmp_path, codec):
    ep = _episode(tmp_path, codec)
    full = ep.frames()
    np.testing.assert_array_equal(ep.frames(size=16), resize_frames(full, 16))
    np.testing.assert_array_equal(ep.frames(1, 4, size=(12, 20)), resize_frames(full[1:4], (12, 20)))
    np.testing.assert_array_equal(ep.frames(size=(96, 128)), full)  # the stored size: as stored


def test_jpeg_frames_at_a_size_decode_reduced_and_match_the_full_decode(tmp_path):
    ep = _episode(tmp_path, "jpeg:95")
    full = ep.frames()
    small = ep.frames(size=16)  # 96x128 -> decoded at 1/4 (24x32), then INTER_AREA
    assert small.shape == (6, 16, 16, 3) and small.dtype == np.uint8
    ref = resize_frames(full, 16).astype(np.int16)
    assert np.abs(small.astype(np.int16) - ref).mean() < 3.0  # the scaled IDCT is a box filter too
    assert ep.frames(2, 3, size=(16, 24)).shape == (1, 16, 24, 3)
    np.testing.assert_array_equal(ep.frames(2, 3, size=16)[0], small[2])  # a slice reads the same pixels


def test_a_damaged_jpeg_at_a_size_names_the_frame(tmp_path):
    ep = _episode(tmp_path, "jpeg:90")
    replace_frame(ep, 3, ep.frame_bytes(3)[:2] + b"\0" * 40)  # JPEG magic, garbage after it (a right crc32c)
    with pytest.raises(DamagedDataError, match="frame 3"):
        ep.frames(size=16)
    np.testing.assert_array_equal(ep.frames(0, 3, size=16).shape, (3, 16, 16, 3))  # the rest still reads


def test_decode_image_at_rejects_a_frame_of_another_size():
    ok, buf = cv2.imencode(".jpg", _frames(1, 64, 64)[0])
    assert ok
    with pytest.raises(DamagedDataError, match="expected"):
        decode_image_at(buf, (96, 128), (16, 16))
