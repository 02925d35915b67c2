"""The shared decoder's check (sources.images.decode_checked): decoder warnings captured per frame from fd 2.

The capture keeps one temporary file for the process and reads only what a decode wrote past its offset:
these tests hold that a warning belongs to the frame that caused it (not to the next clean one), that
output which is not a decoder warning is passed on, and that the file is emptied once it has grown."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from sofdata.sources import images
from sofdata.sources.images import CorruptFrameError, decode_checked, jpeg_problem


def _jpeg(seed: int = 0, size: int = 64) -> bytes:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), (0, 0), 2)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _damaged_scan(jpg: bytes) -> bytes:
    """Scan data overwritten with bytes that keep the JPEG's structure (no 0xFF): only the decoder sees it."""
    rng = np.random.default_rng(3)
    sos = jpg.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(jpg[sos + 2 : sos + 4], "big")
    for _ in range(200):
        bad = bytearray(jpg)
        at = int(rng.integers(start + 8, len(jpg) - 40))
        bad[at : at + 24] = rng.integers(0, 0xFF, 24, dtype=np.uint8).tobytes()
        bad = bytes(bad)
        if jpeg_problem(bad) is None:
            try:
                decode_checked(bad, cv2.IMREAD_COLOR, "probe")
            except CorruptFrameError:
                return bad
    raise AssertionError("no structure-keeping damage the decoder reports")


def test_decoder_warning_belongs_to_its_frame():
    good = _jpeg()
    bad = _damaged_scan(good)
    ref = cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR)
    for _ in range(3):  # the offset moves on after each damaged frame: the next clean frame is clean
        with pytest.raises(CorruptFrameError, match=r"probe: damaged image data \(decoder: "):
            decode_checked(bad, cv2.IMREAD_COLOR, "probe")
        assert np.array_equal(decode_checked(good, cv2.IMREAD_COLOR, "probe"), ref)


def test_capture_file_is_emptied_when_grown(monkeypatch):
    good, bad = _jpeg(1), _damaged_scan(_jpeg(1))
    monkeypatch.setattr(images, "_CAPTURE_KEEP", 16)
    for _ in range(3):
        with pytest.raises(CorruptFrameError):
            decode_checked(bad, cv2.IMREAD_COLOR, "probe")
        assert os.fstat(images._capture_file.fileno()).st_size < 400  # emptied before each decode past 16 bytes
        decode_checked(good, cv2.IMREAD_COLOR, "probe")


def test_other_output_during_a_decode_is_passed_on(monkeypatch, capfd):
    good = _jpeg(2)
    real = cv2.imdecode

    def chatty(buf, flags):
        os.write(2, b"progress 50%\n")
        return real(buf, flags)

    monkeypatch.setattr(images.cv2, "imdecode", chatty)
    img = decode_checked(good, cv2.IMREAD_COLOR, "probe")
    assert img.shape == (64, 64, 3)
    assert "progress 50%" in capfd.readouterr().err
