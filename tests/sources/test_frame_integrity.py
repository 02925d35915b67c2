"""Frames that are really there: truncated or damaged JPEG/PNG frames are detected before they become
partly invented images, and handled by the one --on-corrupt-frame policy (bridge here; ROS in test_ros)."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image
from test_bridge import write_traj

import sofdata
from sofdata.sources.images import CorruptFrameError, decode_image_bytes, jpeg_problem, png_problem


def _image(h, w, seed=0):
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(yy * 3 + seed) % 256, (xx * 2) % 256, (xx + yy) % 256], -1).astype(np.uint8)
    return (img + np.random.default_rng(seed).integers(0, 30, img.shape)).astype(np.uint8)


def _encodings(img):
    out = []
    for q in (30, 95):
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes())
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_RST_INTERVAL, 2])[1]
                   .tobytes())
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1]
                   .tobytes())
        out.append(cv2.imencode(".jpg", img[..., 0], [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes())
        for kw in ({}, {"progressive": True}, {"optimize": True}, {"subsampling": 0}):
            b = io.BytesIO()
            Image.fromarray(img).save(b, "JPEG", quality=q, **kw)
            out.append(b.getvalue())
    out.append(cv2.imencode(".jpg", img)[1].tobytes() + b"\x00" * 16)  # zero padding after EOI
    for lvl in (0, 9):
        out.append(cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, lvl])[1].tobytes())
    b = io.BytesIO()
    Image.fromarray(img).save(b, "PNG")
    out.append(b.getvalue())
    return out


@pytest.mark.parametrize("hw", [(17, 33), (120, 160)])
def test_valid_frames_pass(hw):
    img = _image(*hw)
    for data in _encodings(img):
        out = decode_image_bytes(data)
        assert out.shape[:2] == hw


def test_truncation_and_damage_are_detected():
    rng = np.random.default_rng(1)
    cut = noise = noise_caught = 0
    for trial in range(40):
        img = _image(120, 160, seed=trial)
        jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        png = cv2.imencode(".png", img)[1].tobytes()
        for data in (jpg, png):
            with pytest.raises(CorruptFrameError):
                decode_image_bytes(data[: int(rng.integers(8, len(data) - 1))])
            cut += 1
        assert jpeg_problem(jpg[: len(jpg) // 2]) == "truncated JPEG (no end-of-image marker)"
        bad_png = bytearray(png)
        bad_png[len(png) // 2] ^= 0xFF
        assert "fails its CRC" in png_problem(bytes(bad_png))
        with pytest.raises(CorruptFrameError, match="CRC"):
            decode_image_bytes(bytes(bad_png))
        bad = bytearray(jpg)
        m = int(rng.integers(700, len(jpg) - 100))
        bad[m : m + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        noise += 1
        try:
            decode_image_bytes(bytes(bad))
        except CorruptFrameError:
            noise_caught += 1
    assert cut == 80
    # JPEG has no checksum: noise inside the entropy-coded data is caught where it breaks the structure or the
    # decoder warns (measured: ~83% of 64-byte overwrites); the rest is undetectable by any reader
    assert noise_caught >= noise * 0.6


def test_bridge_corrupt_jpeg_fails_episode_or_is_skipped(tmp_path, cli):
    raw = tmp_path / "raw"
    write_traj(raw / "traj_group0" / "traj0", t=5)
    write_traj(raw / "traj_group0" / "traj1", t=5)
    jpg = raw / "traj_group0" / "traj1" / "images0" / "im_2.jpg"
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 2])  # a JPEG cut in half
    r = cli("ingest", "bridge", raw, "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if str(jpg) in ln]
    assert len(lines) == 1 and "truncated JPEG" in lines[0] and "(frame 2)" in lines[0]
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert [e.meta["source"].endswith("traj0") for e in eps] == [True]
    r = cli("ingest", "bridge", raw, "--store", tmp_path / "s.zarr", "--on-corrupt-frame", "skip")
    assert "frame skipped" in r.output and "1 episode(s) written" in r.output
    ep = next(e for e in sofdata.open_store(tmp_path / "s.zarr").episodes() if e.meta["source"].endswith("traj1"))
    assert ep.num_frames == 5 and ep.meta["extra"]["skipped_frames"] == [2]
    np.testing.assert_allclose(ep.timestamps(), [0.0, 0.2, 0.6, 0.8, 1.0])  # the gap is kept
    assert ep.actions()[:, 0].tolist() == [0, 1, 3, 4]  # the action leaving the dropped frame goes with it
    assert ep.states()["qpos"].shape == (5, 6)
