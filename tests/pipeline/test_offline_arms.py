"""The evaluate stage's offline decomposition with one Flow2Action per arm (issue 44, train-flow2action ``arms``):
one decomposition per arm on that arm's held-out labeled episodes, ``offline-<arm>.md/json`` in the eval folder
and the summary's ``offline`` keyed by arm. No simulator: a synthetic two-arm store and no closed-loop policy."""

import json

import numpy as np

import sofdata
from sofdata.pipeline.runner import PipelineRun, _evaluate

ARMS = ("Panda", "Sawyer")
SIZE, T = 32, 24


def two_arm_store(root, per_arm=4, seed=0):
    """Labeled episodes of a textured square sliding at a per-episode speed (the action), ``per_arm`` for each
    arm, each recording its arm in ``extra.embodiment`` as robosuite-sim does (7-D actions)."""
    rng = np.random.default_rng(seed)
    store = sofdata.create_store(root)
    for arm in ARMS:
        for e in range(per_arm):
            speed = int(rng.integers(1, 3)) * (1 if e % 2 else -1)
            background = rng.integers(0, 80, (SIZE, SIZE, 3), dtype=np.uint8)
            patch = rng.integers(120, 255, (10, 10, 3), dtype=np.uint8)
            frames = np.repeat(background[None], T, 0)
            for t in range(T):
                x = (SIZE // 2 - 5 + speed * (t - T // 2) // 2) % (SIZE - 10)
                frames[t, 11:21, x:x + 10] = patch
            actions = np.tile(np.float32([speed, 0, 0, 0, 0, 0, -speed]), (T - 1, 1))
            emb = {"robot": arm, "action_space": "osc_pose_delta", "action_dim": 7, "control_hz": 20.0}
            with store.episode_writer(f"{arm.lower()}-{e}", {"task": "slide", "language": "slide the square",
                                                            "extra": {"robot": arm, "embodiment": emb}}) as wr:
                wr.append_frames(frames, np.arange(T) / 20)
                wr.set_actions(actions)
                wr.commit()
    return store


def test_evaluate_decomposes_offline_once_per_arm_on_its_episodes(tmp_path, cli):
    store, runs = tmp_path / "arms.zarr", tmp_path / "runs"
    two_arm_store(store)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store, "--out", runs / "tokenizer", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("tokenize", "--store", store, "--tokenizer", runs / "tokenizer")
    cli("train-policy", "--store", store, "--out", runs / "policy", "--preset", "tiny", "--steps", "1",
        "--embodiment", "Panda")
    cli("train-bc", "--store", store, "--out", runs / "bc", "--preset", "tiny", "--steps", "1", "--embodiment", "Panda")
    for arm in ARMS:  # the runs train-flow2action's arms makes: runs/flow2action/<arm>
        cli("train-flow2action", "--store", store, "--tokenizer", runs / "tokenizer", "--out",
            runs / "flow2action" / arm.lower(), "--preset", "tiny", "--steps", "1", "--embodiment", arm)
    spec = {"store": str(store), "runs": str(runs), "sources": [],
            "stages": {"train-flow2action": {"arms": list(ARMS)}, "evaluate": {}}}
    said: list[str] = []
    summary = _evaluate(PipelineRun(spec, say=said.append),
                        {"env": "robosuite", "robots": list(ARMS), "tasks": ["Lift"], "policies": [], "videos": 0},
                        {})
    ev = runs / "eval"
    assert not (ev / "offline.json").exists()  # the one-run file names are the single Flow2Action's
    assert sorted(summary["offline"]) == list(ARMS)
    for arm in ARMS:
        doc = json.loads((ev / f"offline-{arm.lower()}.json").read_text())
        f2a = runs / "flow2action" / arm.lower()
        data = json.loads((f2a / "config.json").read_text())["data"]
        # each arm's decomposition: its own Flow2Action, on its held-out episodes (all of that arm)
        assert doc["notes"]["flow2action"] == str(f2a)
        assert doc["episodes"] and set(doc["episodes"]) <= set(data["val_episodes"] or data["train_episodes"])
        assert all(e.startswith(f"{arm.lower()}-") for e in doc["episodes"])
        links = [row["link"] for row in doc["rows"]]
        assert links[0] == "(a) Flow2Action on store flow" and "BC" in links and "zero action / zero flow" in links
        for row in doc["rows"]:
            assert row["samples"] > 0 and np.isfinite(row["exec_mse"]) and row["exec_mse"] >= 0
        assert summary["offline"][arm] == {row["link"]: row["exec_mse"] for row in doc["rows"]}
        assert "(a) Flow2Action on store flow" in (ev / f"offline-{arm.lower()}.md").read_text()
        assert any(line.startswith(f"[evaluate] offline decomposition, {arm} ") for line in said)
    # the Sawyer's Flow2Action is not the Panda's: the two decompositions score different models and episodes
    panda, sawyer = (json.loads((ev / f"offline-{a}.json").read_text()) for a in ("panda", "sawyer"))
    assert not set(panda["episodes"]) & set(sawyer["episodes"])
