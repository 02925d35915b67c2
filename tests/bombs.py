"""Decompression bombs and huge claimed sizes, built here with the formats' own writers and then patched.

Each builder writes a small file whose header claims far more pixels (or frames, or array elements)
than it holds; decoded naively, it allocates gigabytes. ``peak_rss`` runs the CLI in a fresh
interpreter and reports its peak resident memory above the baseline after imports.
"""

from __future__ import annotations

import json
import pickle
import struct
import subprocess
import sys
import zlib
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

BOMB_SIDE = 30000  # 30000 x 30000 x 3 = 2.7 GB decoded


def _noise(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (5, 5), 0)


def patch_sof(jpeg: bytes, h: int, w: int) -> bytes:
    """The JPEG with the height and width of its frame header (SOF0-15) replaced."""
    buf = bytearray(jpeg)
    i = 2
    while i + 4 <= len(buf):
        marker = buf[i + 1]
        length = int.from_bytes(buf[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            buf[i + 5 : i + 9] = struct.pack(">HH", h, w)
            return bytes(buf)
        i += 2 + length
    raise ValueError("no SOF marker")


def jpeg_bomb(side: int = BOMB_SIDE) -> bytes:
    """A ~4 KB baseline JPEG whose SOF claims side x side pixels (the scan data is far too short for it)."""
    ok, buf = cv2.imencode(".jpg", _noise(48, 48), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return patch_sof(buf.tobytes(), side, side)


def _chunk(ctype: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + ctype + payload + struct.pack(">I", zlib.crc32(ctype + payload))


def png_bomb(side: int = BOMB_SIDE) -> bytes:
    """A complete, valid grey PNG of side x side zero pixels: a ~1 MB zlib stream (deflate of runs of zeros,
    one full-flush block repeated per row) that inflates to side*(side+1) bytes, every CRC and the
    Adler-32 right. Decoded as colour it is side*side*3 bytes."""
    row = bytes(side + 1)  # filter byte 0, then the row
    comp = zlib.compressobj(9)
    head = comp.compress(row) + comp.flush(zlib.Z_FULL_FLUSH)
    body = comp.compress(row) + comp.flush(zlib.Z_FULL_FLUSH)  # the same bytes for every further row
    adler = 1
    for _ in range(side):
        adler = zlib.adler32(row, adler)
    stream = head + body * (side - 1) + b"\x03\x00" + struct.pack(">I", adler)  # empty final block, Adler-32
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", stream) + _chunk(b"IEND", b"")


def write_bridge_bomb(root: Path, kind: str = "jpeg") -> Path:
    """A BridgeData raw root with three good trajectories and one whose frame 1 is a bomb; returns the bad traj."""
    from sources.test_bridge import write_traj

    raw = root / "lab" / "task" / "00" / "2022-05-01_10-00-00" / "raw"
    for g in range(3):
        write_traj(raw / f"traj_group{g}" / "traj0", t=3)
    bad = raw / "traj_group9" / "traj0"
    write_traj(bad, t=3)
    if kind == "jpeg":
        (bad / "images0" / "im_1.jpg").write_bytes(jpeg_bomb())
    else:
        (bad / "images0" / "im_1.jpg").unlink()
        (bad / "images0" / "im_1.png").write_bytes(png_bomb())
    return bad


def write_ros_bomb(path: Path, times: list[float], storage: str = "sqlite3") -> None:
    """A ROS 2 bag (sqlite3 or mcap storage) of CompressedImage messages; message 2 is the JPEG bomb."""
    from ros_fixtures import TS2, compressed_msg, smooth_rgb
    from rosbags.rosbag2 import StoragePlugin, Writer

    kind = "sensor_msgs/msg/CompressedImage"
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conn = w.add_connection("/cam", kind, typestore=TS2)
        for i, t in enumerate(times):
            msg = compressed_msg(TS2, smooth_rgb(i), t, "jpeg")
            if i == 2:
                msg.data = np.frombuffer(jpeg_bomb(), np.uint8)
            w.write(conn, int(t * 1e9), TS2.serialize_cdr(msg, kind))


def write_video_bomb(path: Path, side: int = 16000, frames: int = 40) -> None:
    """A QuickTime (.mov) video of PNG frames whose track claims side x side and whose every frame is a complete
    ``png_bomb(side)`` (~250 KB each): decoded naively, each frame is side*side*3 bytes (768 MB), and a reader
    that holds a chunk of 32 frames holds 24 GB. (16000 is about the largest side FFmpeg decodes at all.)"""
    import av

    frame = png_bomb(side)
    with av.open(str(path), "w", format="mov") as c:
        s = c.add_stream("png", rate=10)
        s.width, s.height, s.pix_fmt = side, side, "gray"
        s.time_base = Fraction(1, 10)
        for i in range(frames):
            p = av.Packet(frame)
            p.stream, p.pts, p.dts, p.time_base = s, i, i, s.time_base
            c.mux(p)


def write_hdf5_bomb(path: Path, shape: tuple[int, ...] = (8, BOMB_SIDE, BOMB_SIDE, 3)) -> None:
    """A LIBERO-layout HDF5 file whose demo_0 camera dataset claims ``shape`` (chunked, gzip, never written:
    h5py returns the fill value, zeros, for every chunk it reads)."""
    import h5py

    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "open the drawer"})
        g = data.create_group("demo_0")
        g.create_dataset("obs/agentview_rgb", shape=shape, dtype=np.uint8,
                         chunks=(1, min(256, shape[1]), min(256, shape[2]), 3), compression="gzip")
        g.create_dataset("actions", shape=(shape[0], 7), dtype=np.float64, chunks=(min(4096, shape[0]), 7),
                         compression="gzip")
        g.attrs["num_samples"] = shape[0]


def write_zarr_bomb_episode(store: Path, eid: str, side: int = BOMB_SIDE) -> None:
    """Rewrite an episode's frames array metadata (zarr.json) so that it claims side x side frames."""
    meta_path = next(p for p in (store / "episodes").rglob("zarr.json")
                     if p.parent.name == "frames" and eid in str(p))
    meta = json.loads(meta_path.read_text())
    meta["shape"] = [meta["shape"][0], side, side, 3]
    meta["chunk_grid"]["configuration"]["chunk_shape"] = [1, side, side, 3]
    meta_path.write_text(json.dumps(meta))


def pickle_bomb_npy(path: Path, n: int = 4000, side: int = 512) -> None:
    """A BridgeData out.npy (a pickled object array) of one trajectory whose n observations all refer to ONE
    side x side image: a few hundred KB on disk, n*side*side*3 bytes once stacked."""
    img = np.zeros((side, side, 3), np.uint8)
    obs = [{"images0": img, "state": np.zeros(7, np.float32)} for _ in range(n)]
    traj = {"observations": obs, "actions": np.zeros((n - 1, 7), np.float32), "language": ["bomb"]}
    arr = np.empty(1, dtype=object)
    arr[0] = traj
    with open(path, "wb") as f:
        pickle.dump(arr, f, protocol=4)


PROBE = r"""
import json, sys
from typer.testing import CliRunner
from sofdata.cli.app import app
import sofdata.ingest.stage, sofdata.sources, cv2, av, h5py, zarr  # noqa: F401  (what the ingest would import)

def hwm_kb():  # this process's own peak RSS (ru_maxrss would also count the parent's, folded in at exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])

base = hwm_kb()
r = CliRunner().invoke(app, sys.argv[1:])
peak = hwm_kb()
print("@@PROBE@@" + json.dumps({"exit_code": r.exit_code, "output": r.output, "base_kb": base, "peak_kb": peak,
                                 "exception": repr(r.exception) if r.exception and not isinstance(r.exception, SystemExit) else None}))
"""


def peak_rss(args: list[str], timeout: float = 300) -> dict:
    """Run ``sofdata <args>`` in a fresh interpreter: exit code, output and peak RSS (VmHWM) above its
    baseline after the imports (MB)."""
    proc = subprocess.run([sys.executable, "-c", PROBE, *map(str, args)], check=False, capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).parent)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("@@PROBE@@")), None)
    if line is None:
        return {"exit_code": proc.returncode, "output": proc.stdout + proc.stderr, "rise_mb": float("nan"),
                "crashed": True}
    out = json.loads(line.removeprefix("@@PROBE@@"))
    out["rise_mb"] = (out["peak_kb"] - out["base_kb"]) / 1024
    out["crashed"] = False
    return out


# --- the corpus: each case is a folder of good inputs plus one bomb, and the command that ingests it ---------

def _good_bags(d: Path, n: int, storage: str = "sqlite3") -> None:
    from ros_fixtures import write_ros2

    for i in range(n):
        write_ros2(d / f"ok{i}", [100.0 + 0.1 * k for k in range(5)], storage=storage, compressed=True)


def build_case(name: str, base: Path) -> tuple[list[str], str, int]:
    """Write case ``name`` under ``base``; returns (sofdata arguments without --store, the bomb's name that
    its error line must contain, how many good episodes must land)."""
    from fixtures import gradient_frames, write_libero, write_video

    base.mkdir(parents=True, exist_ok=True)
    times = [100.0 + 0.1 * k for k in range(5)]
    if name in ("bridge-jpeg", "bridge-png"):
        root = base / "bridge"
        write_bridge_bomb(root, name.split("-")[1])
        return ["ingest", "bridge", str(root)], "traj_group9", 3
    if name == "bridge-pickle":
        from sources.test_bridge import write_traj

        write_traj(base / "raw" / "traj_group0" / "traj0", t=3)
        pickle_bomb_npy(base / "out.npy", n=6000)
        return ["ingest", "bridge", str(base / "raw"), str(base / "out.npy")], "out.npy", 1
    if name == "ros-compressed":
        d = base / "bags"
        d.mkdir()
        _good_bags(d, 2)
        write_ros_bomb(d / "bomb", times)
        return ["ingest", "rosbag", str(d)], "bomb", 2
    if name == "mcap-compressed":
        d = base / "mcap"
        d.mkdir()
        _good_bags(base / "ok", 2, storage="mcap")
        for i, f in enumerate(sorted((base / "ok").rglob("*.mcap"))):
            f.rename(d / f"ok{i}.mcap")
        write_ros_bomb(base / "bomb", times, storage="mcap")
        next((base / "bomb").rglob("*.mcap")).rename(d / "bomb.mcap")
        return ["ingest", "mcap", str(d)], "bomb.mcap", 2
    if name == "video":
        d = base / "videos"
        d.mkdir()
        write_video_bomb(d / "bomb.mov")
        for i in range(2):
            write_video(d / f"ok{i}.mkv", gradient_frames(6, 16, 16, seed=i))
        return ["ingest", "video", str(d)], "bomb.mov", 2
    if name == "lerobot-video":
        from test_interop import lerobot_v21

        lerobot_v21(base / "ds")
        bad = base / "ds" / "videos" / "chunk-000" / "observation.images.top" / "episode_000001.mp4"
        write_video_bomb(bad, frames=8)
        return ["ingest", "lerobot", str(base / "ds")], "episode_000001", 1
    if name in ("hdf5-pixels", "hdf5-frames"):
        d = base / "libero"
        d.mkdir()
        for i in range(2):
            write_libero(d / f"ok{i}_demo.hdf5", {0: 4}, h=16, w=16)
        shape = (8, BOMB_SIDE, BOMB_SIDE, 3) if name == "hdf5-pixels" else (10**7, 64, 64, 3)
        write_hdf5_bomb(d / "bomb_demo.hdf5", shape)
        return ["ingest", "libero", str(d)], "bomb_demo.hdf5", 2
    raise KeyError(name)


CASES = ("bridge-jpeg", "bridge-png", "bridge-pickle", "ros-compressed", "mcap-compressed", "video", "lerobot-video",
         "hdf5-pixels", "hdf5-frames")


def patch_record_length(name: str, path: Path) -> None:
    """A container record whose length field claims far more than the file holds: ROS 1 bag chunk data length
    0xFFFFFFF0 (4 GB), MCAP chunk record length and uncompressed size 2**62 / 2**40."""
    data = bytearray(path.read_bytes())
    if name == "ros1-record-length":
        i = 13  # after "#ROSBAG V2.0\n": records of (header_len u32, header, data_len u32, data)
        while i + 4 <= len(data):
            hl = struct.unpack("<I", data[i : i + 4])[0]
            hdr, j = bytes(data[i + 4 : i + 4 + hl]), i + 4 + hl
            if b"op=\x05" in hdr:  # a chunk
                data[j : j + 4] = struct.pack("<I", 0xFFFFFFF0)
                break
            i = j + 4 + struct.unpack("<I", data[j : j + 4])[0]
    else:
        i = 8  # after the MCAP magic: records of (opcode u8, length u64, body)
        while i + 9 <= len(data):
            op, length = data[i], struct.unpack("<Q", data[i + 1 : i + 9])[0]
            if op == 0x06:  # a chunk: its record length, then its uncompressed size
                data[i + 1 : i + 9] = struct.pack("<Q", 2**62)
                data[i + 25 : i + 33] = struct.pack("<Q", 2**40)
                break
            i += 9 + length
    path.write_bytes(bytes(data))


def build_length_case(name: str, base: Path) -> tuple[list[str], str, int]:
    """``ros1-record-length`` / ``mcap-chunk-length``: two good recordings and one whose record length
    claims gigabytes (``build_case``'s contract)."""
    from ros_fixtures import write_mcap_ros2, write_ros1

    d = base / "rec"
    d.mkdir(parents=True)
    times = [100.0 + 0.1 * k for k in range(5)]
    write = write_ros1 if name == "ros1-record-length" else write_mcap_ros2
    ext = ".bag" if name == "ros1-record-length" else ".mcap"
    for i in range(3):
        write(d / f"{'bad' if i == 2 else f'ok{i}'}{ext}", times)
    patch_record_length(name, d / f"bad{ext}")
    cmd = "rosbag" if ext == ".bag" else "mcap"
    return ["ingest", cmd, str(d), *(["--image-topic", "/raw"] if cmd == "mcap" else [])], f"bad{ext}", 2


LENGTH_CASES = ("ros1-record-length", "mcap-chunk-length")
