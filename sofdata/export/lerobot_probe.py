"""Opens a LeRobot dataset with LeRobot itself and prints one JSON line of what it found (run by
sofdata.export.lerobot_compat with the Python of a venv holding lerobot[dataset]; it does not import sofdata).

    python lerobot_probe.py DATASET_DIR [--subset 0,2] [--chunk 10]

Checks: ``LeRobotDataset`` opens; every frame of every episode decodes (and the camera frames' mean level);
an episode subset loads (``episodes=[...]``); a DataLoader batch with an ACT-style action chunk
(``delta_timestamps``) holds no NaN and ``action_is_pad`` marks exactly the frames past each episode's end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# Run as a file, this folder heads sys.path, and its lerobot.py would shadow the lerobot package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("root", type=Path)
    ap.add_argument("--subset", default="")
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--frames-out", type=Path, default=None, help="save every decoded camera frame (.npz) here")
    a = ap.parse_args()

    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out: dict = {"root": str(a.root)}
    t0 = time.perf_counter()
    ds = LeRobotDataset("local/probe", root=a.root, video_backend="pyav")
    out.update(episodes=ds.meta.total_episodes, frames=len(ds), fps=ds.fps, robot_type=ds.meta.robot_type,
               cameras=list(ds.meta.camera_keys), features=sorted(ds.meta.features),
               stats_missing=sorted(k for k in ds.meta.features if k not in (ds.meta.stats or {})))
    nan, cams = 0, {k: [] for k in ds.meta.camera_keys}
    for i in range(len(ds)):
        item = ds[i]
        for k, v in item.items():
            if isinstance(v, torch.Tensor) and v.is_floating_point():
                nan += int(torch.isnan(v).sum())
        for k, seen in cams.items():
            seen.append((item[k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    out["nan_values"] = nan
    out["decoded"] = {k: len(v) for k, v in cams.items()}
    if a.frames_out:
        np.savez_compressed(a.frames_out, **{k.replace("/", "_"): np.stack(v) for k, v in cams.items()})
    out["iterate_s"] = round(time.perf_counter() - t0, 2)
    if a.subset:
        eps = [int(x) for x in a.subset.split(",")]
        sub = LeRobotDataset("local/probe", root=a.root, episodes=eps, video_backend="pyav")
        for i in range(len(sub)):
            sub[i]
        out["subset"] = {"episodes": eps, "frames": len(sub)}
    if "action" in ds.meta.features:
        deltas = {"action": [k / ds.fps for k in range(a.chunk)]}
        chunked = LeRobotDataset("local/probe", root=a.root, delta_timestamps=deltas, video_backend="pyav")
        loader = torch.utils.data.DataLoader(chunked, batch_size=8, shuffle=False)
        bad_nan, pad_ok, batches = 0, True, 0
        for batch in loader:
            bad_nan += int(torch.isnan(batch["action"]).sum())
            fi = batch["frame_index"]
            ep = batch["episode_index"]
            for j in range(len(fi)):
                length = int(chunked.meta.episodes[int(ep[j])]["length"])
                want = torch.arange(a.chunk) + int(fi[j]) >= length
                pad_ok &= bool((batch["action_is_pad"][j] == want).all())
            batches += 1
        out["chunk"] = {"batches": batches, "nan": bad_nan, "action_is_pad_matches_episode_ends": pad_ok}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
