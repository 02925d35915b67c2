"""Training resume mid-run (issue 14, deliverable 7): SIGKILL a training subprocess after a checkpoint,
resume it, and the final weights equal an uninterrupted run's, bit for bit (CPU, fixed seeds, 1 thread)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import sofdata

ROOT = Path(__file__).resolve().parents[1]
STEPS, EVERY = 40, 4


def _store(root: Path) -> Path:
    """Action-labeled episodes of two tasks with a flow version 'syn' (frames 16x16, 40 frames)."""
    rng = np.random.default_rng(0)
    store = sofdata.create_store(root)
    store.register_product("flow", "syn", {"estimator": {"name": "synthetic"}, "config_hash": "x"})
    t, r = 40, 16
    for e in range(6):
        task = "a" if e % 2 else "b"
        vel = np.cumsum(rng.normal(0, 0.3, (t - 1, 2)), 0).clip(-1.5, 1.5).astype(np.float32)
        flow = np.broadcast_to(vel[:, None, None, :], (t - 1, r, r, 2)).copy()
        with store.episode_writer(f"ep{e}", {"task": task, "language": f"do {task}"}) as wr:
            wr.append_frames(rng.integers(0, 255, (t, r, r, 3), dtype=np.uint8), np.arange(t) / 10)
            wr.set_actions(np.tanh(vel @ rng.normal(0, 0.5, (2, 4))).astype(np.float32))
            wr.commit()
        with store.product_writer(f"ep{e}", "flow", "syn") as pw:
            pw.append("flow", flow.astype(np.float16))
            pw.write("index", np.stack([np.arange(t - 1), np.arange(1, t)], 1).astype(np.int32))
            pw.commit({"kind": "flow"})
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A store with flow and skills (a tiny tokenizer trained in-process, then tokenize)."""
    from sofdata.skills.model import preset
    from sofdata.skills.tokenize import run_tokenize
    from sofdata.skills.train import train_tokenizer

    base = tmp_path_factory.mktemp("resume")
    store = _store(base / "s.zarr")
    train_tokenizer(store, base / "tok0", preset("tiny", horizon=8), steps=5, seed=0, device="cpu")
    assert not run_tokenize(store, base / "tok0", device="cpu").errors
    return base


def _cmd(stage: str, base: Path, out: Path, resume: bool) -> list[str]:
    args = [sys.executable, "-m", "sofdata", stage, "--store", str(base / "s.zarr"), "--out", str(out),
            "--preset", "tiny", "--steps", str(STEPS), "--seed", "3", "--device", "cpu",
            "--checkpoint-every", str(EVERY)]
    if stage == "train-tokenizer":
        args += ["--horizon", "8"]
    if stage == "train-flow2action":
        args += ["--tokenizer", str(base / "tok0")]
    return args + (["--resume"] if resume else [])


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "SOFDATA_PROGRESS": ""}


def _ckpt_step(out: Path) -> int | None:
    try:
        return int(torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)["step"])
    except Exception:  # noqa: BLE001 (not there yet, or being replaced right now)
        return None


def _run_killed(stage: str, base: Path, out: Path, kills: int) -> int:
    """Start, SIGKILL after a new checkpoint, resume; ``kills`` times, then resume to the end.
    Returns how many kills hit a live run mid-way (the others found the run already finished)."""
    hit, last = 0, 0
    for k in range(kills):
        proc = subprocess.Popen(_cmd(stage, base, out, resume=k > 0), env=_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            step = _ckpt_step(out)
            if step is not None and step > last:
                break
            time.sleep(0.01)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            step = _ckpt_step(out)
            if step is not None and step < STEPS:
                hit += 1
                last = step
        else:
            assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]
            break
        proc.stderr.close()
    done = subprocess.run(_cmd(stage, base, out, resume=True), env=_env(), capture_output=True, text=True, check=False,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return hit


def _weights(out: Path) -> dict[str, torch.Tensor]:
    return torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)


STAGES = ["train-tokenizer", "train-policy", "train-flow2action", "train-bc"]


def _check(world: Path, stage: str, kills: int) -> int:
    full = world / f"{stage}-full"
    if not (full / "checkpoint.pt").exists():
        done = subprocess.run(_cmd(stage, world, full, resume=False), env=_env(), capture_output=True, check=False,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
    out = world / f"{stage}-killed{kills}"
    hit = _run_killed(stage, world, out, kills)
    a, b = _weights(full), _weights(out)
    assert a["step"] == b["step"] == STEPS
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), f"{stage}: {key} differs after {hit} kill(s)"
    for (ka, va), (kb, vb) in zip(a["optimizer"]["state"].items(), b["optimizer"]["state"].items()):
        assert ka == kb and all(torch.equal(va[n], vb[n]) for n in va)
    print(f"{stage}: {hit} kill(s) mid-run, resumed weights identical")
    return hit


@pytest.mark.parametrize("stage", STAGES)
def test_sigkill_and_resume_equals_uninterrupted(world, stage):
    assert _check(world, stage, kills=1) == 1  # the kill landed between checkpoints


@pytest.mark.slow
@pytest.mark.parametrize("stage", STAGES)
def test_eight_kills_per_stage(world, stage):
    assert _check(world, stage, kills=8) >= 8


def test_wall_time_checkpoint(tmp_path):
    """A checkpoint is written when ``ckpt_seconds`` passed, whatever the step cadence."""
    from sofdata.train.trainer import LoopConfig, train_loop

    model = torch.nn.Linear(2, 1)
    data = torch.randn(16, 2)
    steps_seen: list[int] = []

    def loss(net, rows):
        time.sleep(0.02)
        return net(data[torch.as_tensor(rows)]).pow(2).mean(), {}

    from sofdata.train import trainer

    real = trainer.save_checkpoint

    def spy(run_dir, payload):
        steps_seen.append(payload["step"])
        return real(run_dir, payload)

    trainer.save_checkpoint = spy
    try:
        train_loop(kind="t", model=model, loss=loss, evaluate=lambda m: {}, num_samples=16,
                   loop=LoopConfig(steps=20, batch=4, lr=1e-2, ckpt_every=1000, ckpt_seconds=0.05, eval_every=1000,
                                   log_every=1000),
                   run_dir=tmp_path, device=torch.device("cpu"), extra_state={})
    finally:
        trainer.save_checkpoint = real
    assert len(steps_seen) >= 3 and steps_seen[-1] == 20 and steps_seen[0] < 20


def test_data_iterator_state_is_resumed(tmp_path):
    """A stage's own sampler: its state_dict is checkpointed and restored, so the data order continues."""
    from sofdata.train.trainer import LoopConfig, train_loop

    class Sampler:
        def __init__(self, seed: int) -> None:
            self.rng = np.random.default_rng(seed)
            self.drawn: list[list[int]] = []

        def __iter__(self):
            return self

        def __next__(self) -> np.ndarray:
            rows = self.rng.integers(0, 16, 4)
            self.drawn.append(rows.tolist())
            return rows

        def state_dict(self) -> dict:
            return {"rng": self.rng.bit_generator.state["state"]["state"], "inc": self.rng.bit_generator.state["state"]["inc"]}

        def load_state_dict(self, state: dict) -> None:
            st = self.rng.bit_generator.state
            st["state"] = {"state": int(state["rng"]), "inc": int(state["inc"])}
            self.rng.bit_generator.state = st

    data = torch.randn(16, 2)

    def run(out, stop=None, resume=False):
        torch.manual_seed(0)
        model = torch.nn.Linear(2, 1)
        sampler = Sampler(5)
        train_loop(kind="t", model=model, loss=lambda net, rows: (net(data[torch.as_tensor(rows)]).pow(2).mean(), {}),
                   evaluate=lambda m: {}, num_samples=16, loop=LoopConfig(steps=12, batch=4, lr=1e-2, ckpt_every=3),
                   run_dir=out, device=torch.device("cpu"), extra_state={}, resume=resume, stop_after=stop,
                   data=sampler)
        return model, sampler

    full, s_full = run(tmp_path / "full")
    run(tmp_path / "part", stop=6)
    resumed, s_res = run(tmp_path / "part", resume=True)
    assert s_res.drawn == s_full.drawn[6:]
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), resumed.state_dict().values()))
