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


def _scan_end_stepwise(buf: bytes, j: int, end: int) -> int | None:
    """Where a scan's entropy-coded data ends, found one 0xFF at a time (the reference for jpeg_problem's
    search): the first 0xFF followed by a byte other than 00, D0-D7 or FF; None when the data runs out."""
    while True:
        k = buf.find(b"\xff", j, end)
        if k < 0 or k + 1 >= end:
            return None
        nxt = buf[k + 1]
        if nxt == 0x00 or 0xD0 <= nxt <= 0xD7 or nxt == 0xFF:
            j = k + 1 if nxt == 0xFF else k + 2
            continue
        return k


def test_scan_end_search_agrees_with_a_stepwise_scan():
    """jpeg_problem finds the end of each scan with one regex search; on damaged JPEGs (cut, bytes set to
    FF / 00 / D9 / D0 / random, FF sequences inserted, zeroed ranges) it finds what a byte-by-byte scan finds."""
    rng = np.random.default_rng(11)
    for q, flags in ((40, []), (95, []), (90, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), (90, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])):
        jpg = cv2.imencode(".jpg", rng.integers(0, 256, (40, 48, 3), dtype=np.uint8),
                           [cv2.IMWRITE_JPEG_QUALITY, q, *flags])[1].tobytes()
        assert jpeg_problem(jpg) is None
        for _ in range(400):
            x = bytearray(jpg)
            how = rng.integers(4)
            at = int(rng.integers(2, len(x) - 2))
            if how == 0:
                x = x[:at]
            elif how == 1:
                x[at] = int(rng.choice([0xFF, 0x00, 0xD9, 0xD0, 0xDA, int(rng.integers(256))]))
            elif how == 2:
                x[at:at] = [b"\xff", b"\xff\xff", b"\xff\xd9", b"\xff\x00"][int(rng.integers(4))]
            else:
                x[at : at + int(rng.integers(1, 40))] = bytes(min(40, len(x) - at))
            x = bytes(x)
            sos = x.find(b"\xff\xda")
            if sos >= 0 and sos + 4 <= len(x):
                start = sos + 2 + int.from_bytes(x[sos + 2 : sos + 4], "big")
                m = images._SCAN_END.search(x, start, len(x))
                assert (m.start() if m else None) == _scan_end_stepwise(x, start, len(x))
            jpeg_problem(x)  # never raises
