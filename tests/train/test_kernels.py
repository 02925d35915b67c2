"""Reproducible training: pinned CPU kernels, a fixed and recorded thread count, identical reruns."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import sofdata
from sofdata.errors import ConfigError
from sofdata.train.kernels import MODES, PINNED, apply_pins, kernel_record, training_threads
from sofdata.train.trainer import LoopConfig, deterministic_here, train_loop

PROBE = ("import os, sofdata, torch; from sofdata.train.kernels import kernel_record; "
         "import json; print(json.dumps(kernel_record()))")


def _probe(**env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in PINNED and k != "SOFDATA_KERNELS"}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True,
                         check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_kernels_are_pinned_before_torch_loads():
    rec = _probe()
    assert rec["pinned"] and rec["mode"] == "portable" and rec["env"] == {**dict.fromkeys(PINNED), **MODES["portable"]}
    if rec["machine"] in ("x86_64", "AMD64") and "avx2" in Path("/proc/cpuinfo").read_text():
        assert rec["cpu_capability"] == "AVX2"  # ATen's AVX2 kernels even where AVX-512 exists
    strict = _probe(SOFDATA_KERNELS="strict")
    assert strict["pinned"] and strict["env"] == PINNED


def test_a_users_own_kernel_choice_wins_and_pins_after_torch_are_reported_as_not_acting():
    env = {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE", "SOFDATA_KERNELS": "strict"}
    done = apply_pins(env, torch_loaded=False)
    assert env == {**PINNED, "ONEDNN_MAX_CPU_ISA": "AVX512_CORE", "SOFDATA_KERNELS": "strict"} and done["pinned"]
    env = {}
    assert apply_pins(env, torch_loaded=True)["pinned"] is False and env == MODES["portable"]
    env = {"SOFDATA_KERNELS": "Native"}
    assert apply_pins(env, torch_loaded=False) == {"mode": "native", "torch_loaded_first": False, "pinned": False,
                                                    "env": dict.fromkeys(PINNED)} and len(env) == 1


def test_the_recorded_thread_count_is_the_one_used(tmp_path):
    seen: list[int] = []
    data = torch.randn(16, 2)

    def loss(net, rows):
        seen.append(torch.get_num_threads())
        return net(data[torch.as_tensor(rows)]).pow(2).mean(), {}

    before = torch.get_num_threads()
    loop = LoopConfig(steps=4, batch=4, lr=1e-2, threads=1)
    train_loop(kind="t", model=torch.nn.Linear(2, 1), loss=loss, evaluate=lambda m: {}, num_samples=16, loop=loop,
               run_dir=tmp_path, device=torch.device("cpu"), extra_state={})
    assert seen == [1] * 4
    assert torch.get_num_threads() == before and not torch.are_deterministic_algorithms_enabled()
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["loop"]["threads"] == 1
    modes: list[bool] = []

    def loss_det(net, rows):
        modes.append(torch.are_deterministic_algorithms_enabled())
        return loss(net, rows)

    (tmp_path / "det").mkdir()
    train_loop(kind="t", model=torch.nn.Linear(2, 1), loss=loss_det, evaluate=lambda m: {}, num_samples=16,
               loop=LoopConfig(steps=2, batch=4, lr=1e-2), run_dir=tmp_path / "det", device=torch.device("cpu"),
               extra_state={})
    assert modes == [True, True] and not torch.are_deterministic_algorithms_enabled()
    assert not deterministic_here(torch.device("meta"))  # off the CPU they stay off (cost unmeasured)
    with pytest.raises(ConfigError, match="threads must be >= 1"):
        LoopConfig(steps=4, batch=4, lr=1e-2, threads=0)


def test_threads_from_the_environment_reach_the_run_record(tmp_path, cli, monkeypatch):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "skills"))
    from synthetic import pattern_store

    pattern_store(tmp_path / "s.zarr", episodes_per_pattern=1, t=20)
    monkeypatch.setenv("SOFDATA_TRAIN_THREADS", "1")
    cli("train-tokenizer", "--store", tmp_path / "s.zarr", "--out", tmp_path / "tok", "--preset", "tiny",
        "--horizon", "8", "--steps", "2")
    kernels = json.loads((tmp_path / "tok" / "config.json").read_text())["kernels"]
    assert kernels["threads"] == 1 and kernels["deterministic_algorithms"] is True
    assert kernels["cpu_capability"] == kernel_record()["cpu_capability"] and kernels["torch"] == torch.__version__
    monkeypatch.setenv("SOFDATA_TRAIN_THREADS", "two")
    r = cli("train-tokenizer", "--store", tmp_path / "s.zarr", "--out", tmp_path / "tok2", "--preset", "tiny",
            "--horizon", "8", "--steps", "2", ok=False)
    assert r.exit_code != 0 and "SOFDATA_TRAIN_THREADS='two'" in r.output and "Traceback" not in r.output
    monkeypatch.delenv("SOFDATA_TRAIN_THREADS")
    assert training_threads() == torch.get_num_threads()
    from sofdata.train import kernels

    monkeypatch.setitem(kernels._state, "mode", "fastest")  # as if SOFDATA_KERNELS=fastest at import
    r = cli("train-tokenizer", "--store", tmp_path / "s.zarr", "--out", tmp_path / "tok3", "--preset", "tiny",
            "--horizon", "8", "--steps", "2", ok=False)
    assert r.exit_code != 0 and "SOFDATA_KERNELS='fastest'" in r.output and "Traceback" not in r.output


def _pipeline(root: Path, threads: int | None) -> Path:
    from fixtures import write_libero

    data = root / "data"
    data.mkdir(parents=True)
    write_libero(data / "open_the_drawer_demo.hdf5", {i: 12 for i in range(4)}, h=32, w=32)
    spec = {"name": "tiny", "store": str(root / "s.zarr"), "runs": str(root / "runs"),
            "sources": [{"kind": "libero", "paths": [str(data)]}],
            "stages": {"flow": {"estimator": "dis", "preset": "fast"},
                       "train-tokenizer": {"preset": "tiny", "steps": 6, "horizon": 8},
                       "tokenize": {"stride": 2}}}
    if threads is not None:
        spec["threads"] = threads
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _weights(run: Path) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in torch.load(run / "checkpoint.pt", weights_only=True)["model"].items()}


def test_a_pipeline_run_twice_gives_identical_weights_and_codes(tmp_path, cli):
    """Two fresh runs of one file from an empty folder, as a user reruns a shipped pipeline: the same weights and
    codes bit for bit, and the pipeline's ``threads`` is what each run recorded. (The same folder both times:
    episode ids of file sources carry a hash of the file's path, and the train/val split follows the ids.)"""
    results = []
    root = tmp_path / "run"
    for _ in range(2):
        if root.exists():
            shutil.rmtree(root)
        pipe = _pipeline(root, threads=1)
        cli("run", pipe)
        run = root / "runs" / "tokenizer"
        kernels = json.loads((run / "config.json").read_text())["kernels"]
        assert kernels["threads"] == 1
        store = sofdata.open_store(root / "s.zarr")
        codes = {ep.id: ep.skills()[0] for ep in store.episodes()}
        report = json.loads((run / "report.json").read_text())
        results.append((_weights(run), codes, {k: v for k, v in report.items() if k != "seconds"}))
    (wa, ca, ra), (wb, cb, rb) = results
    assert wa.keys() == wb.keys() and all(np.array_equal(wa[k], wb[k]) for k in wa)
    assert ca.keys() == cb.keys() and all(np.array_equal(ca[k], cb[k]) for k in ca)
    assert ra == rb


def test_threads_enter_only_the_training_fingerprints(tmp_path):
    from sofdata.pipeline.runner import PipelineRun
    from sofdata.pipeline.spec import load_pipeline

    pipe = _pipeline(tmp_path, threads=None)
    base = PipelineRun(load_pipeline(pipe, [])).fingerprints()
    same = PipelineRun(load_pipeline(pipe, [])).fingerprints()
    assert base == same
    changed = {s for s, v in PipelineRun(load_pipeline(pipe, ["threads=1"])).fingerprints().items() if v != base[s]}
    assert changed == {"train-tokenizer", "tokenize"}  # tokenize reads the tokenizer; ingest and flow do not
    with pytest.raises(ConfigError, match="threads"):
        load_pipeline(pipe, ["threads=0"])
