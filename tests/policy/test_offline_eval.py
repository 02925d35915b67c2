"""The offline decomposition of the SOF chain and the flow signal figures."""

import json

import numpy as np
import pytest

import sofdata
from sofdata.flow.base import load_estimator
from sofdata.policy.offline_eval import (
    estimator_noise_floor,
    flow_signal,
    motion_masks,
    signal_figures,
)

SIZE = 32


def _textured(rng, h, w):
    base = rng.integers(0, 255, (h // 4, w // 4, 3), dtype=np.uint8)
    import cv2

    return cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)


def square_frames(t: int, speed: float, rng, size: int = SIZE, side: int = 10, start: float = 4.0):
    """A textured square translating right by ``speed`` px per frame over a static textured background;
    returns frames (t,size,size,3) and the square's boolean mask per frame."""
    import cv2

    background = _textured(rng, size, size) // 3  # darker, so the square's outline is visible
    patch = _textured(rng, side * 4, side * 4)
    frames, masks = [], []
    for i in range(t):
        x = start + speed * i
        m = np.float32([[0.25, 0, x], [0, 0.25, size / 2 - side / 2]])
        warped = cv2.warpAffine(patch, m, (size, size), flags=cv2.INTER_AREA)
        inside = cv2.warpAffine(np.ones((side * 4, side * 4), np.float32), m, (size, size)) > 0.5
        frame = background.copy()
        frame[inside] = warped[inside]
        frames.append(frame)
        masks.append(inside)
    return np.stack(frames), np.stack(masks)


def test_signal_figures_exact_on_known_translation():
    rng = np.random.default_rng(0)
    frames, masks = square_frames(6, 1.5, rng)
    flow = np.zeros((5, SIZE, SIZE, 2), np.float32)
    flow[masks[:-1], 0] = 1.5
    fig = signal_figures(flow, masks[:-1], ~masks[:-1], noise_floor=0.1)
    assert fig["moving_px"]["p50"] == pytest.approx(1.5) and fig["moving_px"]["p99"] == pytest.approx(1.5)
    assert fig["static_px"]["p90"] == 0.0
    assert fig["above_floor_moving"] == 1.0
    assert fig["above_floor_all"] == pytest.approx(masks[:-1].mean())


def test_motion_masks_and_dis_flow_on_synthetic_translation():
    rng = np.random.default_rng(1)
    frames, masks = square_frames(8, 1.0, rng)
    moving, static = motion_masks(frames[:-1], frames[1:])
    # moving pixels lie on (or next to) the square, static ones away from it
    near = np.stack([np.pad(m, 1)[:-2, :-2] | np.pad(m, 1)[2:, 2:] | m for m in masks[:-1] | masks[1:]])
    assert moving.sum() > 0 and (moving & ~near).sum() / moving.sum() < 0.05
    assert not (static & (masks[:-1] | masks[1:])).any()
    dis = load_estimator("dis", preset="medium", threads=1)
    flow = dis(frames[:-1], frames[1:])
    floor = estimator_noise_floor(dis, frames[:4], shift=0.5)
    assert 0.0 <= floor < 0.25
    fig = signal_figures(flow, moving, static, floor)
    assert fig["moving_px"]["p50"] == pytest.approx(1.0, abs=0.3)
    assert fig["static_px"]["p50"] < 0.2
    assert fig["above_floor_moving"] > 0.8


def _square_store(root, episodes=6, t=48, seed=0, unlabeled=0):
    """Labeled episodes of a square moving at a per-episode speed; the action is that speed (and its sign).
    The last ``unlabeled`` episodes have no actions."""
    rng = np.random.default_rng(seed)
    store = sofdata.create_store(root)
    for e in range(episodes):
        speed = float(rng.uniform(-0.4, 0.4)) or 0.2
        frames, _ = square_frames(t, speed, rng, start=SIZE / 2 - 5 - speed * t / 2)
        actions = np.tile(np.float32([speed, 0.0, -speed, 0.5]), (t - 1, 1))
        with store.episode_writer(f"ep{e}", {"task": "slide", "language": "slide the square"}) as wr:
            wr.append_frames(frames, np.arange(t) / 20)
            if e < episodes - unlabeled:
                wr.set_actions(actions)
            wr.commit()
    return store


def tokenized_square_store(tmp_path, cli, episodes=4, t=24, unlabeled=0):
    """A small square store with DIS flow, a 2-step tiny tokenizer (horizon 8) and its skill tokens:
    (store, runs) with the tokenizer in ``runs / "tok"``."""
    store, runs = tmp_path / "sq.zarr", tmp_path / "runs"
    _square_store(store, episodes=episodes, t=t, unlabeled=unlabeled)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store, "--out", runs / "tok", "--preset", "tiny", "--steps", "2", "--horizon", "8")
    cli("tokenize", "--store", store, "--tokenizer", runs / "tok")
    return store, runs


def test_offline_decomposition_cli_end_to_end(tmp_path, cli):
    store, runs = tmp_path / "sq.zarr", tmp_path / "runs"
    _square_store(store)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store, "--out", runs / "tok", "--preset", "tiny", "--steps", "4",
        "--horizon", "8")
    cli("tokenize", "--store", store, "--tokenizer", runs / "tok")
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "4")
    cli("train-flow2action", "--store", store, "--out", runs / "f2a", "--tokenizer", runs / "tok",
        "--preset", "tiny", "--steps", "4")
    cli("train-bc", "--store", store, "--out", runs / "bc", "--preset", "tiny", "--steps", "4")
    out = tmp_path / "offline"
    r = cli("evaluate", "--offline", "--store", store, "--tokenizer", runs / "tok", "--policy-run", runs / "pol",
            "--flow2action", runs / "f2a", "--bc-run", runs / "bc", "--every", "4", "--out", out, "--samples", "3")
    doc = json.loads((out / "offline.json").read_text())
    links = [row["link"] for row in doc["rows"]]
    assert links == ["(a) Flow2Action on store flow", "(b) Flow2Action on tokenizer reconstruction",
                     "(c) Flow2Action on policy tokens (topk)", "(c) Flow2Action on policy tokens (greedy)",
                     "(c) Flow2Action on policy tokens (topk, mean action of 3 samples)",
                     "(d) Flow2Action on zero flow (its frame input only)", "BC", "zero action / zero flow"]
    f2a_val = json.loads((runs / "f2a" / "config.json").read_text())["data"]["val_episodes"]
    assert doc["episodes"] == f2a_val and all(row["samples"] > 0 for row in doc["rows"])
    for row in doc["rows"]:
        assert row["exec_mse"] is not None and row["exec_mse"] >= 0
        # the executed error split by action dimension averages back to the executed error
        assert len(row["exec_mse_per_dim"]) == 4
        assert float(np.mean(row["exec_mse_per_dim"])) == pytest.approx(row["exec_mse"], rel=1e-5)
    # the zero action's error is the mean square of the true actions
    acts = np.concatenate([sofdata.open_store(store).episode(e).actions() for e in f2a_val])
    zero = doc["rows"][-1]
    assert zero["action_mse"] == pytest.approx(float((acts**2).mean()), rel=0.05)
    assert zero["exec_mse_per_dim"][1] == 0.0 and zero["exec_mse_per_dim"][3] == pytest.approx(0.25)  # (s, 0, -s, 0.5)
    assert doc["rows"][0]["flow_l1_px"] == 0.0  # store flow against itself
    sig = doc["signal"]["resolutions"]
    assert len(sig) == 2 and all(f["moving_fraction"] > 0 for f in sig.values())
    assert "(a) Flow2Action on store flow" in (out / "offline.md").read_text() and "moving px" in r.output
    assert doc["notes"]["bc_trained_on_held_out"] == []  # same seed, same split
    # the default episodes are held out from the skill policy too (row (c) is not its training fit)
    pol_train = json.loads((runs / "pol" / "config.json").read_text())["data"]["train_episodes"]
    assert doc["notes"]["policy_trained_on_held_out"] == [] and not set(doc["episodes"]) & set(pol_train)
    # held-out episodes BC was trained on are named in its row
    from sofdata.policy.offline_eval import decompose

    bc_train = json.loads((runs / "bc" / "config.json").read_text())["data"]["train_episodes"]
    res = decompose(store, tokenizer=runs / "tok", policy_run=None, flow2action=runs / "f2a", bc_run=runs / "bc",
                    episodes=bc_train[:1], every=4, signal=False)
    assert [r.link for r in res.rows if r.link.startswith("BC")] == ["BC (trained on 1 of these episodes)"]
    assert res.notes["bc_trained_on_held_out"] == bc_train[:1]
    res = decompose(store, tokenizer=runs / "tok", policy_run=runs / "pol", flow2action=runs / "f2a",
                    episodes=pol_train[:1], every=4, signal=False, decodings=("greedy",))
    assert [r.link for r in res.rows if r.link.startswith("(c)")] == [
        "(c) Flow2Action on policy tokens (greedy) (policy trained on 1 of these episodes)"]


def test_held_out_episodes_leave_out_the_policys_training_split():
    from sofdata.policy.offline_eval import held_out_episodes

    f2a = {"data": {"train_episodes": ["a", "b"], "val_episodes": ["c", "d", "e"]}}
    assert held_out_episodes(f2a, None) == ["c", "d", "e"]
    assert held_out_episodes(f2a, {"data": {"train_episodes": ["a", "d"]}}) == ["c", "e"]
    # nothing left (e.g. runs with different seeds): all of Flow2Action's, and the rows name the overlap
    assert held_out_episodes(f2a, {"data": {"train_episodes": ["c", "d", "e"]}}) == ["c", "d", "e"]


def test_flow_signal_of_a_store_version(tmp_path, cli):
    store = tmp_path / "sq.zarr"
    _square_store(store, episodes=2, t=12)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "medium")
    sig = flow_signal(store, None, resolutions=[16])
    stored, small = sig["resolutions"]["32x32 (stored)"], sig["resolutions"]["16x16"]
    assert sig["noise_floor_from"].endswith("synthetic shift")
    # downsizing halves displacements (and the floor with them)
    assert small["noise_floor_px"] == pytest.approx(stored["noise_floor_px"] / 2)
    assert small["mean_abs_px"] == pytest.approx(stored["mean_abs_px"] / 2, rel=0.2)
