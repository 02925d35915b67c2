import numpy as np
import pytest
from fixtures import gradient_frames, write_video

import sofdata


def test_video_folder_bit_exact_lossless(tmp_path, cli):
    vids = tmp_path / "vids"
    (vids / "sub").mkdir(parents=True)
    f1, f2 = gradient_frames(10, seed=1), gradient_frames(6, seed=2)
    write_video(vids / "a.mkv", f1, fps=10)
    write_video(vids / "sub" / "b.avi", f2, fps=5)
    (vids / "readme.txt").write_text("not a video")
    cli("ingest", "video", vids, "--store", tmp_path / "s.zarr", "--language", "wave hello")
    eps = {e.meta["source"].rsplit("/", 1)[-1]: e for e in sofdata.open_store(tmp_path / "s.zarr").episodes()}
    assert set(eps) == {"a.mkv", "b.avi"}
    np.testing.assert_array_equal(eps["a.mkv"].frames(), f1)
    np.testing.assert_array_equal(eps["b.avi"].frames(), f2)
    assert eps["a.mkv"].fps == pytest.approx(10)
    assert eps["b.avi"].timestamps()[1] == pytest.approx(0.2)
    assert eps["a.mkv"].language == "wave hello"


def test_mp4_lossy_and_fps_resampling(tmp_path, cli):
    frames = gradient_frames(20, h=32, w=48)
    write_video(tmp_path / "c.mp4", frames, fps=20, codec="libx264")
    cli("ingest", "video", tmp_path / "c.mp4", "--store", tmp_path / "s.zarr", "--fps", "10")
    ep = sofdata.open_store(tmp_path / "s.zarr").episodes()[0]
    assert ep.num_frames == 10
    np.testing.assert_allclose(np.diff(ep.timestamps()), 0.1, atol=1e-6)
    assert np.abs(ep.frames()[0].astype(int) - frames[0]).mean() < 6


def test_corrupt_video_reported(tmp_path, cli):
    (tmp_path / "bad.mp4").write_bytes(b"\x00" * 1000)
    write_video(tmp_path / "good.mkv", gradient_frames(4))
    r = cli("ingest", "video", tmp_path, "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1 and "bad.mp4" in r.output and "Traceback" not in r.output
    assert len(sofdata.open_store(tmp_path / "s.zarr")) == 1
