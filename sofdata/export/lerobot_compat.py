"""The LeRobot compatibility check: sofdata's exports opened, checked and trained on by LeRobot's own tools.

``python scripts/lerobot_check.py [--venv DIR] [--out DIR] [--only NAME,...] [--diffusion]`` (the slow test
tests/export/test_lerobot_real.py runs it). Per store kind, built here with the formats' own writers and
sofdata's CLI:

- ``mw-plain``, ``mw-flow``, ``mw-flow-skills``: a MetaWorld store (2 tasks x 3 episodes, 1 labeled per task)
  exported plain, with a DIS flow version, and with flow and a skill version (tiny tokenizer);
- ``bridge``, ``bridge-flow``, ``bridge-444`` (``--pix-fmt yuv444p``): a BridgeData V2 raw trajectory (480x640 JPEGs, 108 frames at a nominal 5 Hz whose
  second frame comes 0.39 s after the first, 107 actions, the timing the real trajectory of issue 41 has);
- ``ros``: a ROS 1 bag (sensor_msgs/Image at about 10 Hz with jitter, geometry_msgs/Twist actions).

Each export (and its ``-action-free`` sibling) is opened with ``LeRobotDataset`` in a Python 3.12 venv holding
``lerobot[dataset,training,diffusion]==0.6.1`` (made on first use, about 2 GB, outside the repository): every frame decoded,
an episode subset loaded, an ACT-style action chunk batched (lerobot_probe.py); checked with ``lerobot-doctor
check``; trained on with ``lerobot-train --policy.type=act --steps=3`` on the CPU. For the Bridge trajectory the
round trip sofdata -> LeRobot -> sofdata is compared: frame count and order, actions bit for bit, PSNR of the
frames LeRobot decodes against the store's.

Options passed to ``lerobot-train`` beyond the dataset: ``--batch_size=2`` (ACT's default 8 at 480x640 takes
~2 min a step on two shared cores), ``--policy.device=cpu``, ``--num_workers=0``, ``--save_checkpoint=false``,
``--wandb.enable=false``, ``--policy.push_to_hub=false``, ``--dataset.video_backend=pyav`` (torchcodec finds no
FFmpeg libraries here) and ``--policy.pretrained_backbone_weights=null`` (ACT's default downloads ImageNet
ResNet-18 weights; this machine is offline). Nothing about the dataset is overridden.
"""

from __future__ import annotations

import glob
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

LEROBOT = "lerobot[dataset,training,diffusion]==0.6.1"
DEFAULT_VENV = Path(os.environ.get("SOFDATA_LEROBOT_VENV", "~/.cache/sofdata/lerobot-0.6.1-venv")).expanduser()
PROBE = Path(__file__).with_name("lerobot_probe.py")
BRIDGE_FRAMES, BRIDGE_SIZE = 108, (480, 640)


def find_python312() -> str:
    """A Python >= 3.12 interpreter (LeRobot 0.6 needs it): python3.12 on PATH, else pyenv's."""
    found = shutil.which("python3.12") or next(iter(sorted(glob.glob(os.path.expanduser(
        "~/.pyenv/versions/3.12*/bin/python")))), None)
    if not found:
        raise RuntimeError("no Python 3.12 found (python3.12 on PATH or ~/.pyenv/versions/3.12*): LeRobot 0.6 needs it")
    return found


def ensure_venv(venv: Path = DEFAULT_VENV) -> Path:
    """The venv's python, with lerobot 0.6.1 installed in it (created and installed on first use)."""
    py = venv / "bin" / "python"
    if not py.exists():
        subprocess.run([find_python312(), "-m", "venv", str(venv)], check=True)
    if subprocess.run([str(py), "-c", "import lerobot, accelerate, diffusers"], check=False, capture_output=True).returncode:
        subprocess.run([str(py), "-m", "pip", "install", "-q", LEROBOT], check=True)
    return py


# store builders -------------------------------------------------------------
def _scene(i: int, h: int, w: int, rng: np.random.Generator, base: np.ndarray) -> np.ndarray:
    """A textured tabletop with a moving block: detail a codec has to work for, but natural-image smooth."""
    import cv2

    img = np.roll(base, i * 2, axis=1).copy()
    x, y = int(w * 0.2 + i * w * 0.005), int(h * 0.5 + 40 * np.sin(i / 9))
    cv2.rectangle(img, (x, y), (x + w // 10, y + h // 10), (200, 60 + i % 100, 40), -1)
    cv2.circle(img, (w - x, h - y), h // 14, (40, 90, 210), -1)
    return img


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (h // 8, w // 8, 3)).astype(np.float32)
    smooth = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = 110 + 35 * smooth + np.stack([xx / w * 40, yy / h * 30, (xx + yy) / (w + h) * 20], -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def bridge_times(n: int = BRIDGE_FRAMES, seed: int = 0) -> np.ndarray:
    """Time stamps as BridgeData records them: a 5 Hz control loop whose second frame comes 0.39 s after the
    first, then every 0.2 s with up to 20 ms of jitter around the loop's clock (no drift)."""
    rng = np.random.default_rng(seed)
    late = 0.39 + 0.2 * np.arange(n - 1) + np.clip(rng.normal(0, 0.008, n - 1), -0.02, 0.02)
    return 1.65e9 + np.concatenate([[0.0], late])


def write_bridge_trajectory(root: Path, n: int = BRIDGE_FRAMES, size: tuple[int, int] = BRIDGE_SIZE,
                            seed: int = 0) -> Path:
    """One BridgeData V2 raw trajectory (n JPEGs in images0, n-1 actions, obs_dict with time stamps)."""
    import cv2

    traj = root / "datacol2_toykitchen7" / "put_spoon" / "00" / "2022-05-01_10-00-00" / "raw" / "traj_group0" / "traj0"
    (traj / "images0").mkdir(parents=True, exist_ok=True)
    h, w = size
    rng = np.random.default_rng(seed)
    base = _texture(h, w, seed)
    for i in range(n):
        cv2.imwrite(str(traj / "images0" / f"im_{i}.jpg"), _scene(i, h, w, rng, base)[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    actions = rng.normal(0, 0.02, (n - 1, 7)).astype(np.float32)
    actions[:, 6] = (np.arange(n - 1) > n // 2).astype(np.float32)
    with open(traj / "policy_out.pkl", "wb") as f:
        pickle.dump([{"actions": a, "new_robot_transform": np.eye(4)} for a in actions], f)
    state = np.cumsum(rng.normal(0, 0.01, (n, 7)), 0)
    with open(traj / "obs_dict.pkl", "wb") as f:
        pickle.dump({"full_state": state, "state": state, "qpos": np.zeros((n, 6)), "time_stamp": bridge_times(n, seed),
                     "eef_transform": np.zeros((n, 4, 4))}, f)
    with open(traj / "agent_data.pkl", "wb") as f:
        pickle.dump({"traj_ok": True, "term_t": n - 1}, f)
    (traj / "lang.txt").write_text("put the spoon in the pot\nconfidence: 1\n")
    return root


def write_ros1_bag(path: Path, n: int = 60, size: tuple[int, int] = (96, 128), seed: int = 0) -> Path:
    """A ROS 1 bag: /cam/image (sensor_msgs/Image rgb8) at ~10 Hz with 5 ms jitter, /cmd_vel Twist 20 ms later."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Image, Header, Time = (ts.types[k] for k in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                  "builtin_interfaces/msg/Time"))
    Twist, Vector3 = ts.types["geometry_msgs/msg/Twist"], ts.types["geometry_msgs/msg/Vector3"]
    rng = np.random.default_rng(seed)
    times = 100.0 + np.arange(n) * 0.1 + rng.normal(0, 0.005, n)
    h, w = size
    base = _texture(h, w, seed)
    with Writer(path) as wr:
        cam = wr.add_connection("/cam/image", "sensor_msgs/msg/Image", typestore=ts)
        cmd = wr.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts)
        for i, t in enumerate(times):
            stamp = Time(sec=int(t), nanosec=round((t - int(t)) * 1e9))
            img = _scene(i, h, w, rng, base)
            msg = Image(header=Header(seq=i, stamp=stamp, frame_id="cam"), height=h, width=w, encoding="rgb8",
                        is_bigendian=0, step=w * 3, data=img.reshape(-1))
            wr.write(cam, int(t * 1e9), ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
            v = float(np.sin(i / 7))
            tw = Twist(linear=Vector3(x=v, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=-v / 2))
            wr.write(cmd, int((t + 0.02) * 1e9), ts.serialize_ros1(tw, "geometry_msgs/msg/Twist"))
    return path


def sofdata_cli(*args: Any) -> str:
    """Runs ``sofdata ARGS`` as a user would (this interpreter's sofdata); returns its output."""
    r = subprocess.run([sys.executable, "-m", "sofdata", *map(str, args)], check=False, capture_output=True, text=True,
                       env={**os.environ, "COLUMNS": "200"})
    if r.returncode:
        raise RuntimeError(f"sofdata {' '.join(map(str, args))} -> {r.returncode}\n{r.stdout[-2000:]}{r.stderr[-2000:]}")
    return r.stdout + r.stderr  # the CLI's console writes its summary to stderr when not on a terminal


@dataclass
class Case:
    name: str
    store: Path
    export_args: list[str]
    bridge: bool = False


def build_cases(base: Path, only: set[str] | None = None) -> list[Case]:
    """The stores, each built once, and the exports to make of them."""
    def want(*names: str) -> bool:
        return only is None or any(n in only for n in names)

    cases: list[Case] = []
    if want("mw-plain", "mw-flow", "mw-flow-skills"):
        mw = base / "mw.zarr"
        if not mw.exists():
            sofdata_cli("ingest", "metaworld", "--store", mw, "--tasks", "handle-press,door-open", "--episodes", 3,
                        "--size", 64, "--labeled", 1)
            sofdata_cli("flow", "--store", mw, "--estimator", "dis", "--preset", "ultrafast", "--name", "dis")
            sofdata_cli("train-tokenizer", "--store", mw, "--out", base / "tok", "--preset", "tiny", "--horizon", 4,
                        "--steps", 2, "--flow", "dis")
            sofdata_cli("tokenize", "--store", mw, "--tokenizer", base / "tok", "--name", "toks")
        cases += [Case("mw-plain", mw, []), Case("mw-flow", mw, ["--flow", "dis"]),
                  Case("mw-flow-skills", mw, ["--flow", "dis", "--skills", "toks"])]
    if want("bridge", "bridge-flow", "bridge-444"):
        br = base / "bridge.zarr"
        if not br.exists():
            write_bridge_trajectory(base / "bridge_raw")
            sofdata_cli("ingest", "bridge", base / "bridge_raw", "--store", br)
            sofdata_cli("flow", "--store", br, "--estimator", "dis", "--preset", "ultrafast", "--name", "dis")
        cases += [Case("bridge", br, [], bridge=True), Case("bridge-flow", br, ["--flow", "dis"], bridge=True),
                  Case("bridge-444", br, ["--pix-fmt", "yuv444p"], bridge=True)]
    if want("ros"):
        ros = base / "ros.zarr"
        if not ros.exists():
            write_ros1_bag(base / "rec.bag")
            sofdata_cli("ingest", "rosbag", base / "rec.bag", "--store", ros, "--image-topic", "/cam/image",
                        "--action-topic", "/cmd_vel")
        cases.append(Case("ros", ros, []))
    return [c for c in cases if only is None or c.name in only]


# the checks -----------------------------------------------------------------
def _run(cmd: list[str], log: Path, timeout: float = 1800) -> tuple[int, float]:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, check=False, stdout=f, stderr=subprocess.STDOUT, timeout=timeout,
                            env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}).returncode
    return rc, time.perf_counter() - t0


def doctor(ds: Path) -> dict[str, Any]:
    """``lerobot-doctor check --json`` (the copy beside sofdata): its summary and the FAIL/WARN lines."""
    exe = Path(sys.executable).with_name("lerobot-doctor")
    r = subprocess.run([str(exe if exe.exists() else "lerobot-doctor"), "check", str(ds), "--json"],
                       check=False, capture_output=True, text=True)
    try:
        doc = json.loads(r.stdout)
    except json.JSONDecodeError:
        return {"error": (r.stdout + r.stderr)[-800:]}
    msgs = [f"{c['name']}: {m['message']}" for c in doc["checks"] for m in c["messages"]
            if m["severity"] in ("FAIL", "WARN")]
    return {"summary": doc["summary"], "fail": [m for m in msgs if m], "fails": doc["summary"].get("FAIL", 0),
            "messages": msgs[:12]}


def train(py: Path, ds: Path, out: Path, policy: str = "act") -> dict[str, Any]:
    """``lerobot-train --policy.type=POLICY --steps=3`` on the CPU; rc, seconds, and the last error line."""
    shutil.rmtree(out, ignore_errors=True)
    args = [str(py.with_name("lerobot-train")), f"--policy.type={policy}", "--dataset.repo_id=local/sofdata",
            f"--dataset.root={ds}", "--dataset.video_backend=pyav", "--steps=3", "--batch_size=2", "--policy.device=cpu",
            "--policy.push_to_hub=false", f"--output_dir={out}", "--wandb.enable=false", "--num_workers=0",
            "--save_checkpoint=false"]
    if policy in ("act", "diffusion"):  # both default to ImageNet ResNet-18 weights from the network
        args.append("--policy.pretrained_backbone_weights=null")
    log = out.with_suffix(".log")
    rc, secs = _run(args, log)
    text = log.read_text(errors="replace")
    err = [ln for ln in text.splitlines() if "Error" in ln and "libtorchcodec" not in ln and "libav" not in ln]
    return {"rc": rc, "seconds": round(secs, 1), "finished": "End of training" in text,
            "error": err[-1][:300] if rc and err else ""}


def probe(py: Path, ds: Path, subset: list[int], frames_out: Path | None = None) -> dict[str, Any]:
    cmd = [str(py), str(PROBE), str(ds), "--subset", ",".join(map(str, subset))]
    if frames_out:
        cmd += ["--frames-out", str(frames_out)]
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode or not lines:
        return {"error": (r.stdout + r.stderr)[-1500:]}
    return json.loads(lines[-1])


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def bridge_round_trip(store: Path, ds: Path, frames: Path | None, work: Path) -> dict[str, Any]:
    """sofdata -> LeRobot -> sofdata for the Bridge trajectory, and the PSNR of what LeRobot decodes."""
    import sofdata

    back = work / "back.zarr"
    shutil.rmtree(back, ignore_errors=True)
    sofdata_cli("ingest", "lerobot", ds, "--store", back)
    a = sofdata.open_store(store).episodes()[0]
    b = sofdata.open_store(back).episodes()[0]
    fa, fb = a.frames(), b.frames()
    out: dict[str, Any] = {
        "source_frames": a.num_frames, "round_trip_frames": b.num_frames,
        "actions_bit_exact": bool(a.actions() is not None and b.actions() is not None
                                  and a.actions().tobytes() == b.actions().tobytes()),
        "actions": [None if a.actions() is None else len(a.actions()), None if b.actions() is None else len(b.actions())],
        "timestamps_equal": bool(np.array_equal(a.timestamps() - a.timestamps()[0], b.timestamps())),
        "language": [a.language, b.language],
    }
    if len(fa) == len(fb):
        per = [psnr(x, y) for x, y in zip(fa, fb)]
        # order: each round-trip frame is nearest (in PSNR) to the source frame at its own index
        nearest = [int(np.argmax([psnr(fb[k], fa[j]) for j in range(max(0, k - 2), min(len(fa), k + 3))]))
                   + max(0, k - 2) for k in range(len(fb))]
        out.update(psnr_round_trip_db_min=round(min(per), 2), psnr_round_trip_db_mean=round(float(np.mean(per)), 2),
                   same_order=nearest == list(range(len(fb))))
    if frames and frames.exists():
        with np.load(frames) as z:
            lr = z[next(k for k in sorted(z.files) if "images" in k)]
        if len(lr) == len(fa):
            per = [psnr(x, y) for x, y in zip(fa, lr)]
            out.update(psnr_lerobot_db_min=round(min(per), 2), psnr_lerobot_db_mean=round(float(np.mean(per)), 2))
    return out


@dataclass
class Result:
    case: str
    export: str = ""
    datasets: dict[str, Any] = field(default_factory=dict)
    round_trip: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


def check_case(py: Path, case: Case, work: Path, diffusion: bool = False) -> Result:
    t0 = time.perf_counter()
    res = Result(case.name)
    out = work / f"{case.name}-ds"
    for d in (out, out.with_name(out.name + "-action-free")):
        shutil.rmtree(d, ignore_errors=True)
    res.export = sofdata_cli("export", "lerobot", "--store", case.store, "--out", out, *case.export_args).strip()
    for ds in (out, out.with_name(out.name + "-action-free")):
        if not ds.exists():
            continue
        info = json.loads((ds / "meta" / "info.json").read_text())
        n = info["total_episodes"]
        frames = work / f"{ds.name}-frames.npz" if case.bridge else None
        entry: dict[str, Any] = {"episodes": n, "frames": info["total_frames"], "robot_type": info.get("robot_type"),
                                 "probe": probe(py, ds, sorted({0, n // 2, n - 1}), frames), "doctor": doctor(ds)}
        has_actions = ds == out and "action" in info["features"]
        if has_actions:
            entry["train_act"] = train(py, ds, work / f"{ds.name}-act")
            if diffusion:
                entry["train_diffusion"] = train(py, ds, work / f"{ds.name}-diffusion", "diffusion")
        if case.bridge and ds == out:
            res.round_trip = bridge_round_trip(case.store, ds, frames, work)
        res.datasets[ds.name] = entry
    res.seconds = round(time.perf_counter() - t0, 1)
    return res


def problems(results: list[Result]) -> list[str]:
    """What falls short of issue 41's bar, one line each (empty: everything passed)."""
    bad = []
    for r in results:
        for name, d in r.datasets.items():
            p = d["probe"]
            if "error" in p:
                bad.append(f"{name}: LeRobotDataset failed: {p['error'][-300:]}")
            else:
                if p["nan_values"] or any(v != p["frames"] for v in p["decoded"].values()):
                    bad.append(f"{name}: {p['nan_values']} NaN, decoded {p['decoded']} of {p['frames']}")
                if p.get("stats_missing"):
                    bad.append(f"{name}: no stats for {p['stats_missing']}")
                if "chunk" in p and (p["chunk"]["nan"] or not p["chunk"]["action_is_pad_matches_episode_ends"]):
                    bad.append(f"{name}: action chunks {p['chunk']}")
            doc = d["doctor"]
            if doc.get("fails", 1):
                bad.append(f"{name}: lerobot-doctor {doc}")
            for key in ("train_act", "train_diffusion"):
                if key in d and not d[key]["finished"]:
                    bad.append(f"{name}: {key} {d[key]}")
        rt = r.round_trip
        if rt:
            if not (rt["source_frames"] == rt["round_trip_frames"] and rt["actions_bit_exact"]
                    and rt.get("same_order")):
                bad.append(f"{r.case}: round trip {rt}")
            # yuv420p: PyAV 15 (LeRobot's decoder) upsamples chroma coarsely, ~35 dB on these sharp-edged frames
            floor = 35 if r.case == "bridge-444" else 34
            if rt.get("psnr_lerobot_db_min", 0) < floor:
                bad.append(f"{r.case}: PSNR of LeRobot's frames {rt.get('psnr_lerobot_db_min')} dB < {floor}")
    return bad


def run(work: Path, venv: Path = DEFAULT_VENV, only: set[str] | None = None,
        diffusion: bool = False) -> tuple[list[Result], list[str]]:
    work.mkdir(parents=True, exist_ok=True)
    py = ensure_venv(venv)
    results = [check_case(py, c, work, diffusion) for c in build_cases(work, only)]
    return results, problems(results)
