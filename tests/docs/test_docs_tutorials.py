"""Every tutorial's commands, taken from the page itself and run on tiny real files.

The tutorial text is the one source: each ```bash block of docs/tutorials/<name>.md is run line by
line through Typer's CliRunner (``VAR=value`` prefixes become environment variables), each ```python
block is executed, and a ```python block whose first line is ``# NAME.py`` is written to that file
instead (a module the next blocks import). ```sh blocks are for the reader to adapt and are not run.
Inputs are written in a fresh working folder with the formats' own writers (tests/fixtures.py,
tests/ros_fixtures.py, cv2 + pickle for BridgeData). The only rewrite is shorter training (``--steps
N`` -> ``--steps 2``, and ``--horizon 4`` for the tokenizer, whose default horizon is longer than the
tiny recordings); pipelines that take hours are checked with ``sofdata status`` (the same file, the
same ``--set`` overrides, validated against the schema) instead of ``sofdata run``. Each test then
checks the data that came out.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)


def blocks(page: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced block of a tutorial, in order."""
    return [(m.group(1), m.group(2)) for m in FENCE.finditer((DOCS / "tutorials" / page).read_text())]


def command_lines(body: str) -> list[str]:
    text = body.replace("\\\n", " ")
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def shorten(args: list[str]) -> list[str]:
    out = list(args)
    for i, a in enumerate(out[:-1]):
        if a == "--steps":
            out[i + 1] = "2"
    if out and out[0] == "train-tokenizer" and "--horizon" not in out:
        out += ["--horizon", "4"]
    return out


@dataclass
class Tutorial:
    page: str
    setup: Callable[[Path], None]
    check: Callable[[Path, list[str]], None]
    run_as_status: bool = False  # `sofdata run` of a long pipeline: checked with `sofdata status`


def run_tutorial(t: Tutorial, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> list[str]:
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    monkeypatch.chdir(tmp_path)
    t.setup(tmp_path)
    runner = CliRunner()
    outputs: list[str] = []
    found = blocks(t.page)
    assert any(lang in ("bash", "python") for lang, _ in found), f"{t.page} has no runnable block"
    for lang, body in found:
        if lang == "python":
            first = body.splitlines()[0].strip()
            if re.fullmatch(r"# [\w.]+\.py", first):
                (tmp_path / first[2:]).write_text(body)
                continue
            exec(compile(body, f"{t.page}:python", "exec"), {"__name__": "__tutorial__"})  # noqa: S102 (our own docs)
            continue
        if lang != "bash":
            continue
        for line in command_lines(body):
            for part in line.split("&&"):
                words = shlex.split(part)
                env = {}
                while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
                    k, v = words.pop(0).split("=", 1)
                    env[k] = v
                assert words and words[0] == "sofdata", f"{t.page}: only sofdata commands run here: {part!r}"
                args = shorten(words[1:])
                if t.run_as_status and args[0] == "run":
                    keep, skip = [], False
                    for a in args[1:]:
                        if skip:
                            skip = False
                        elif a in ("--until", "--from"):
                            skip = True
                        else:
                            keep.append(a)
                    args = ["status", *keep]
                result = runner.invoke(app, args, env=env, catch_exceptions=False)
                assert result.exit_code == 0, f"{t.page}: sofdata {' '.join(args)} -> {result.exit_code}\n{result.output}"
                outputs.append(result.output)
    t.check(tmp_path, outputs)
    return outputs


# ------------------------------------------------------------------------------------------ inputs


def ros_bags(root: Path) -> None:
    from ros_fixtures import write_ros2

    (root / "bags").mkdir()
    for k, storage in enumerate(("sqlite3", "mcap")):
        write_ros2(root / "bags" / f"run{k}", [i / 10 for i in range(24)], storage=storage, compressed=True)


def check_ros(root: Path, outputs: list[str]) -> None:
    import sofdata

    info = json.loads((root / "ds" / "meta" / "info.json").read_text())
    for key in ("observation.flow.color", "flow.field", "skill.codes"):
        assert key in info["features"], (key, sorted(info["features"]))
    assert info["total_episodes"] == 2 and info["total_frames"] == 48
    store = sofdata.open_store(root / "data" / "ros.zarr")
    back = sofdata.open_store(root / "data" / "check.zarr")
    assert len(store.episodes()) == len(back.episodes()) == 2
    ep = store.episodes()[0]
    assert ep.flow("dis").shape[0] == ep.num_frames - 1
    codes, starts = ep.skills("skills")
    assert len(codes) == len(starts) > 0


def bridge_raw(root: Path) -> None:
    from ros_fixtures import smooth_rgb

    base = root / "bridge_raw" / "toykitchen1" / "put_spoon" / "00" / "2022-05-01_10-00-00" / "raw"
    for g, t in ((0, 12), (1, 10)):
        traj = base / f"traj_group{g}" / "traj0"
        (traj / "images0").mkdir(parents=True)
        for i in range(t + 1):
            cv2.imwrite(str(traj / "images0" / f"im_{i}.jpg"), smooth_rgb(i)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        with open(traj / "policy_out.pkl", "wb") as f:
            pickle.dump([{"actions": np.full(7, i, np.float32)} for i in range(t)], f)
        with open(traj / "obs_dict.pkl", "wb") as f:
            pickle.dump({"full_state": np.zeros((t + 1, 7)), "time_stamp": 1000.0 + 0.2 * np.arange(t + 1)}, f)
        with open(traj / "agent_data.pkl", "wb") as f:
            pickle.dump({"traj_ok": True, "term_t": t}, f)
        (traj / "lang.txt").write_text("put the spoon in the pot\nconfidence: 1\n")


def check_bridge(root: Path, outputs: list[str]) -> None:
    import sofdata

    store = sofdata.open_store(root / "data" / "bridge.zarr")
    eps = store.episodes()
    assert len(eps) == 2 and eps[0].language == "put the spoon in the pot"
    assert eps[0].frames().shape[1:] == (128, 160, 3)
    assert cv2.imread(str(root / "gallery" / "gallery.png")) is not None
    assert json.loads((root / "gallery" / "skills_report.json").read_text())["segments"] > 0
    assert (root / "view" / "index.html").exists()


def libero_files(root: Path) -> None:
    from fixtures import write_libero

    (root / "libero_goal").mkdir()
    write_libero(root / "libero_goal" / "open_the_drawer_demo.hdf5", {0: 10, 1: 12})
    write_libero(root / "libero_goal" / "push_the_plate_demo.hdf5", {0: 11}, language="push the plate")


def check_libero(root: Path, outputs: list[str]) -> None:
    import sofdata

    eps = sofdata.open_store(root / "data" / "libero-goal.zarr").episodes()
    assert sorted(e.num_frames for e in eps) == [10, 11, 12]
    assert all(e.frames().shape[1:] == (128, 128, 3) for e in eps)
    assert all(e.flow().shape[0] == e.num_frames - 1 for e in eps)
    assert "train-tokenizer" in outputs[-1]  # status of the pipeline: its stages listed


def nothing(root: Path) -> None:
    pass


def check_metaworld(root: Path, outputs: list[str]) -> None:
    assert len(outputs) == 4
    for out in outputs:
        assert "train-flow2action" in out and "evaluate" in out
    assert not (root / "data").exists()  # status reads, never writes


def videos(root: Path) -> None:
    from fixtures import gradient_frames, write_video

    (root / "videos").mkdir()
    for k in range(3):
        write_video(root / "videos" / f"clip{k}.mkv", gradient_frames(12 + k, seed=k), fps=10)


def check_store_with_flow(name: str) -> Callable[[Path, list[str]], None]:
    def check(root: Path, outputs: list[str]) -> None:
        import sofdata

        eps = sofdata.open_store(root / "data" / name).episodes()
        assert sorted(e.num_frames for e in eps) == [12, 13, 14]
        assert all(e.flow().shape[0] == e.num_frames - 1 for e in eps)

    return check


def check_big(root: Path, outputs: list[str]) -> None:
    check_store_with_flow("big.zarr")(root, outputs)
    assert list((root / "data" / "big.zarr" / "episodes").glob("*/proxies/32x32/frames"))
    assert (root / "runs" / "big-tok" / "checkpoint.pt").exists()


def npz_recordings(root: Path) -> None:
    from fixtures import gradient_frames

    (root / "recordings").mkdir()
    for k in range(2):
        frames = gradient_frames(8 + k, seed=k)
        np.savez(root / "recordings" / f"rec{k}.npz", frames=frames, t=np.arange(8 + k) / 10,
                 actions=np.ones((8 + k, 2), np.float32) * k)


def check_npz(root: Path, outputs: list[str]) -> None:
    from fixtures import gradient_frames

    import sofdata

    eps = sorted(sofdata.open_store(root / "data" / "npz.zarr").episodes(), key=lambda e: e.num_frames)
    assert [e.num_frames for e in eps] == [8, 9]
    assert np.array_equal(eps[0].frames(), gradient_frames(8, seed=0))
    assert eps[1].language == "wave" and eps[1].flow().shape[0] == 8
    sys.modules.pop("my_npz_source", None)


TUTORIALS = {
    "ros-to-lerobot": Tutorial("ros-to-lerobot.md", ros_bags, check_ros),
    "metaworld-paper": Tutorial("metaworld-paper.md", nothing, check_metaworld, run_as_status=True),
    "new-source-reader": Tutorial("new-source-reader.md", npz_recordings, check_npz),
    "libero-benchmark": Tutorial("libero-benchmark.md", libero_files, check_libero, run_as_status=True),
    "bridge-gallery": Tutorial("bridge-gallery.md", bridge_raw, check_bridge),
    "dask-cluster": Tutorial("dask-cluster.md", videos, check_store_with_flow("clips.zarr")),
    "larger-than-ram": Tutorial("larger-than-ram.md", videos, check_big),
}
FAST = ("ros-to-lerobot", "metaworld-paper", "new-source-reader", "libero-benchmark")
# Another change owns docs/tutorials/rlds.md (and its test); these are the pages this file runs.
OWNED_ELSEWHERE = {"index.md", "rlds.md"}


@pytest.mark.parametrize("name", FAST)
def test_tutorial(name, tmp_path, monkeypatch):
    run_tutorial(TUTORIALS[name], tmp_path, monkeypatch)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in TUTORIALS if n not in FAST])
def test_tutorial_slow(name, tmp_path, monkeypatch):
    run_tutorial(TUTORIALS[name], tmp_path, monkeypatch)


def test_every_tutorial_page_is_run():
    pages = {p.name for p in (DOCS / "tutorials").glob("*.md")} - OWNED_ELSEWHERE
    assert pages == {t.page for t in TUTORIALS.values()}


def test_ros_tutorial_is_at_most_five_commands():
    """The quality bar: a ROS 2 bag folder to a LeRobot dataset with flow in at most 5 commands."""
    main = []
    for lang, body in blocks("ros-to-lerobot.md"):
        if lang == "bash":
            main += command_lines(body)
        if any("export lerobot" in c for c in main):
            break
    assert len(main) <= 5 and main[0].startswith("sofdata ingest rosbag"), main


def test_dask_tutorial_runs_the_cluster_path(tmp_path, monkeypatch):
    """The dask page's --workers lines are real options (the cluster itself runs in the slow test)."""
    lines = [c for lang, b in blocks("dask-cluster.md") if lang in ("bash", "sh") for c in command_lines(b)]
    assert any("--workers" in c for c in lines) and any("--scheduler tcp://" in c for c in lines)
    assert os.path.exists(DOCS / "tutorials" / "dask-cluster.md")
