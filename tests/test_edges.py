"""Arguments checked at the edge, one-line store/config errors, --debug (issue 14, deliverables 3 and 4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml
from synthetic_store import frames_store

import sofdata
from sofdata.errors import isolate


def _one_line(result, *needles: str) -> None:
    out = result.output
    assert "Traceback" not in out, out
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    errors = [ln for ln in out.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1, out
    for n in needles:
        assert n in errors[0], out


@pytest.mark.parametrize("args, option", [
    (["train-tokenizer", "--store", "x.zarr", "--out", "r", "--horizon", "0"], "--horizon"),
    (["train-tokenizer", "--store", "x.zarr", "--out", "r", "--steps", "0"], "--steps"),
    (["train-policy", "--store", "x.zarr", "--out", "r", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["train-bc", "--store", "x.zarr", "--out", "r", "--checkpoint-minutes", "0"], "--checkpoint-minutes"),
    (["evaluate", "--episodes", "0"], "--episodes"),
    (["evaluate", "--episodes", "-3"], "--episodes"),
    (["evaluate", "--max-steps", "0"], "--max-steps"),
    (["flow", "--store", "x.zarr", "--workers", "0"], "--workers"),
    (["flow", "--store", "x.zarr", "--stride", "0"], "--stride"),
    (["tokenize", "--store", "x.zarr", "--tokenizer", "t", "--stride", "-1"], "--stride"),
    (["ingest", "video", "v.mkv", "--store", "x.zarr", "--fps", "0"], "--fps"),
    (["ingest", "metaworld", "--store", "x.zarr", "--episodes", "0"], "--episodes"),
    (["export", "hf", "--store", "x.zarr", "--out", "o", "--flow-size", "0"], "--flow-size"),
])
def test_numeric_options_refused_before_any_work(tmp_path, runner, monkeypatch, args, option):
    from sofdata.cli.app import app

    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output  # a usage error: nothing ran
    assert option in result.output and ("greater than" in result.output or "range" in result.output), result.output
    assert list(tmp_path.iterdir()) == []  # nothing created


def test_every_numeric_option_has_a_range():
    """Every int/float option of every command carries a min (and so a range) -- none slips through."""
    import typer

    from sofdata.cli.app import app

    missing: list[str] = []
    seen: list[str] = []

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, [*path, name])
            return
        for p in cmd.params:
            desc = getattr(p, "type_descriptor", None)  # typer >= 0.25; older: click's param type
            kind = desc.annotation if desc is not None else getattr(p, "type", None)
            numeric = kind in (int, float) or getattr(kind, "name", "") in ("integer", "float")
            low = getattr(p, "min", None)
            if low is None and hasattr(p, "type"):
                low = getattr(p.type, "min", None)
            if numeric and low is None:
                missing.append(f"{' '.join(path)} {p.opts[0]}")
            if numeric:
                seen.append(p.opts[0])

    walk(typer.main.get_command(app), ["sofdata"])
    assert len(seen) > 30 and missing == []


def test_horizon_longer_than_every_episode_is_refused(tmp_path, cli):
    store = frames_store(tmp_path / "s.zarr", episodes=2, t=10)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast")
    r = cli("train-tokenizer", "--store", store, "--out", tmp_path / "run", "--preset", "tiny", "--horizon", "16",
            "--steps", "2", ok=False)
    assert r.exit_code == 1
    _one_line(r, "--horizon 16", "9 flow steps")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_failed_flow_run_registers_no_version(tmp_path, cli):
    store = frames_store(tmp_path / "s.zarr", episodes=2, t=6)
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast", "--stride", "9", ok=False)
    assert r.exit_code == 1 and r.output.count("ERROR") == 2 and "Traceback" not in r.output
    assert sofdata.open_store(store).product_versions("flow") == []
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast")
    assert len(sofdata.open_store(store).product_versions("flow")) == 1
    r = cli("train-tokenizer", "--store", store, "--out", tmp_path / "run", "--preset", "tiny", "--horizon", "4",
            "--steps", "2")  # no --flow: the store holds exactly one version
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def test_store_level_damage_is_one_line(tmp_path, runner):
    from sofdata.cli.app import app

    store = frames_store(tmp_path / "s.zarr", episodes=2, t=4)
    meta = store / "zarr.json"
    good = meta.read_bytes()
    for bad in (b"\xff\xfe\x00binary", b"{not json", b"[1, 2]", json.dumps({"attributes": {"sofdata": 3}}).encode()):
        meta.write_bytes(bad)
        for args in (["inspect", str(store)], ["flow", "--store", str(store)], ["status", str(store)]):
            r = runner.invoke(app, args)
            assert r.exit_code == 1, (bad, args, r.output)
            _one_line(r, "zarr.json")
    meta.write_bytes(good)
    (store / "episodes" / "ep0" / "zarr.json").write_bytes(b"\x00\x01")
    r = runner.invoke(app, ["flow", "--store", str(store), "--estimator", "dis", "--preset", "ultrafast"])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert "ep0" in r.output and "1 episode(s) computed" in r.output
    f = tmp_path / "plain.txt"
    f.write_text("x")
    _one_line(runner.invoke(app, ["inspect", str(f)]), "is a file")
    src = tmp_path / "v"
    src.mkdir()
    r = runner.invoke(app, ["ingest", "video", str(src), "--store", str(f)])
    assert r.exit_code == 1 and "Traceback" not in r.output


def test_corrupt_source_record_is_read_again(tmp_path, cli):
    from fixtures import gradient_frames, write_video

    write_video(tmp_path / "a.mkv", gradient_frames(4, 16, 16))
    cli("ingest", "video", tmp_path / "a.mkv", "--store", tmp_path / "s.zarr")
    (rec,) = (tmp_path / "s.zarr" / "sources").rglob("*.json")
    rec.write_bytes(b"\x89garbage")
    r = cli("ingest", "video", tmp_path / "a.mkv", "--store", tmp_path / "s.zarr")
    assert "corrupt source record" in r.output and "1 already present" in r.output


def test_bad_set_and_bad_pipeline_file_are_one_line(tmp_path, runner):
    from sofdata.cli.app import app

    spec = {"name": "t", "store": str(tmp_path / "s.zarr"), "sources": [{"kind": "video", "paths": ["x"]}],
            "stages": {"flow": {"estimator": "dis"}}}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(spec))
    for assignment, needle in (("sources.5.paths=[a]", "not an index"), ("sources.x.kind=video", "not an index"),
                               ("name.sub=1", "is a value"), ("flow.estimator.x=1", "is a value"),
                               ("flow.stride=0", "stride")):
        r = runner.invoke(app, ["run", str(path), "--set", assignment])
        assert r.exit_code == 1, (assignment, r.output)
        _one_line(r, needle)
    path.write_bytes(b"\xff\xfe\x00\x00 not yaml \t: [")
    r = runner.invoke(app, ["run", str(path)])
    assert r.exit_code == 1
    _one_line(r, "p.yaml")


def test_checkpoint_with_wrong_shaped_tensor_is_one_line(tmp_path, cli, runner):
    from sofdata.cli.app import app

    store = frames_store(tmp_path / "s.zarr", episodes=2, t=10)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast")
    cli("train-tokenizer", "--store", store, "--out", tmp_path / "tok", "--preset", "tiny", "--horizon", "4",
        "--steps", "2")
    path = tmp_path / "tok" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    key = next(iter(ckpt["model"]))
    ckpt["model"][key] = torch.zeros(3, 1, 7)
    torch.save(ckpt, path)
    r = runner.invoke(app, ["tokenize", "--store", str(store), "--tokenizer", str(tmp_path / "tok")])
    assert r.exit_code == 1
    _one_line(r, "checkpoint.pt", key, "(3, 1, 7)")
    r = runner.invoke(app, ["train-tokenizer", "--store", str(store), "--out", str(tmp_path / "tok"), "--preset",
                            "tiny", "--horizon", "4", "--steps", "4", "--resume"])
    assert r.exit_code == 1
    _one_line(r, key)


def test_debug_flag_and_env_show_the_traceback(tmp_path, runner):
    from sofdata.cli.app import app

    store = frames_store(tmp_path / "s.zarr", episodes=1, t=3)
    (store / "zarr.json").write_bytes(b"\xff")
    r = runner.invoke(app, ["inspect", str(store)])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    r = runner.invoke(app, ["--debug", "inspect", str(store)])
    assert isinstance(r.exception, sofdata.SofdataError)  # re-raised: Python prints the traceback
    r = runner.invoke(app, ["inspect", str(store)], env={"SOFDATA_DEBUG": "1"})
    assert isinstance(r.exception, sofdata.SofdataError)
    r = runner.invoke(app, ["inspect", str(store)])  # --debug does not stick to the next command
    assert isinstance(r.exception, SystemExit)


def test_unexpected_error_of_a_command_is_one_line(tmp_path, runner, monkeypatch):
    from sofdata.cli.app import app
    from sofdata.store import store as store_mod

    store = frames_store(tmp_path / "s.zarr", episodes=1, t=3)

    def boom(*a, **k):
        raise KeyError("attributes")

    monkeypatch.setattr(store_mod.Store, "summary", boom)
    r = runner.invoke(app, ["inspect", str(store)])
    assert r.exit_code == 1
    _one_line(r, "KeyError: 'attributes'")


def test_isolate_is_item_level_only():
    errors: list[str] = []
    for i, exc in enumerate([OSError("disk"), KeyError("obs"), ValueError("bad\nsecond line"), None]):
        with isolate(errors, f"item {i}"):
            if exc is not None:
                raise exc
    assert errors == ["item 0: OSError: disk", "item 1: KeyError: 'obs'", "item 2: ValueError: bad"]
    with pytest.raises(KeyboardInterrupt), isolate(errors, "x"):
        raise KeyboardInterrupt
    with pytest.raises(MemoryError), isolate(errors, "x"):
        raise MemoryError
    assert len(errors) == 3
    assert np.all([len(e.splitlines()) == 1 for e in errors])
    from sofdata.errors import StoreError

    with isolate(errors, "episode e1"):  # a message that names the item already is not prefixed twice
        raise StoreError("episode e1: no frames")
    with isolate(errors, "episode e1"):
        raise StoreError("episode e10: no frames")
    assert errors[3:] == ["episode e1: no frames", "episode e1: episode e10: no frames"]


def test_export_leaves_out_a_damaged_episode_with_one_line(tmp_path, cli, runner):
    pytest.importorskip("datasets")
    from sofdata.cli.app import app

    store = frames_store(tmp_path / "s.zarr", episodes=3, t=10)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast")
    cli("train-tokenizer", "--store", store, "--out", tmp_path / "tok", "--preset", "tiny", "--horizon", "4",
        "--steps", "2")
    cli("tokenize", "--store", store, "--tokenizer", tmp_path / "tok")
    chunks = sorted(p for p in (store / "episodes" / "ep0").rglob("*") if p.is_file() and "frames" in p.parts
                    and p.name != "zarr.json")
    assert chunks
    chunks[0].write_bytes(chunks[0].read_bytes()[:7])  # a truncated frames chunk
    r = runner.invoke(app, ["export", "hf", "--store", str(store), "--out", str(tmp_path / "hf"), "--with-frames"])
    assert r.exit_code == 1, r.output
    _one_line(r, "episode ep0")
    import datasets

    ds = datasets.load_from_disk(str(tmp_path / "hf"))
    ids = {e for split in ds.values() for e in split["episode_id"]}
    assert ids == {"ep1", "ep2"}
