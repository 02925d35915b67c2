"""Random-shift augmentation of the training frames (skill policy, BC) and of Flow2Action's frame + plan."""

import json

import numpy as np
import pytest
import torch

from sofdata.errors import ConfigError
from sofdata.policy.augment import random_shift, shift_offsets
from sofdata.policy.train import shift_plan


def test_offsets_are_a_function_of_rows_and_seed():
    rows = np.array([5, 9, 2, 40])
    a = shift_offsets(rows, 2, seed=0)
    assert a.shape == (4, 2) and a.min() >= 0 and a.max() <= 4
    np.testing.assert_array_equal(a, shift_offsets(rows.copy(), 2, seed=0))  # a resumed run draws the same
    assert not np.array_equal(shift_offsets(rows, 2, seed=1), a) or not np.array_equal(
        shift_offsets(rows + 1, 2, seed=0), a)


def test_shift_moves_the_image_by_its_offset_with_edge_padding():
    img = torch.arange(2 * 3 * 8 * 8, dtype=torch.uint8).view(2, 3, 8, 8)
    rows = np.array([1, 2])
    (out,) = random_shift((img,), rows, 2, seed=0)
    assert out.dtype == torch.uint8 and out.shape == img.shape
    padded = torch.nn.functional.pad(img.float(), (2, 2, 2, 2), mode="replicate")
    for i, (dy, dx) in enumerate(shift_offsets(rows, 2, 0)):
        assert torch.equal(out[i].float(), padded[i, :, dy:dy + 8, dx:dx + 8])
    assert random_shift((img,), rows, 0, seed=0)[0] is img  # pad 0: untouched
    with pytest.raises(ValueError, match="different"):
        random_shift((img, img[:, :, :4, :4]), rows, 1, seed=0)


def test_plan_and_frame_move_together():
    b, h, r = 3, 4, 8
    flow = torch.zeros(b, h, r, r, 2)
    frame = torch.zeros(b, 3, r, r, dtype=torch.uint8)
    flow[:, :, 3, 5, 0] = 1.5  # a moving pixel in every step of the plan ...
    frame[:, :, 3, 5] = 200  # ... where the frame has a bright spot
    f2, fr2 = shift_plan(flow, frame, np.arange(b), 2, seed=4)
    assert f2.shape == flow.shape and fr2.shape == frame.shape
    for i in range(b):
        spot = torch.nonzero(fr2[i, 0] == 200)
        for t in range(h):
            assert torch.equal(torch.nonzero(f2[i, t, :, :, 0] == 1.5), spot)
        assert f2[i, :, :, :, 1].abs().max() == 0  # vectors unchanged by a translation
    moved = [tuple(torch.nonzero(fr2[i, 0] == 200)[0].tolist()) for i in range(b)]
    assert any(m != (3, 5) for m in moved)
    with pytest.raises(ConfigError, match="frame_size 0"):
        shift_plan(flow, torch.zeros(b, 3, 16, 16), np.arange(b), 1, seed=0)


def test_shift_option_trains_records_and_changes_the_run(tmp_path, cli):
    from tests.policy.test_offline_eval import tokenized_square_store

    store, runs = tokenized_square_store(tmp_path, cli)
    losses = {}
    for stage, extra in (("train-policy", []), ("train-bc", []),
                         ("train-flow2action", ["--tokenizer", runs / "tok"])):
        for shift in (0, 1):
            out = runs / f"{stage}-{shift}"
            cli(stage, "--store", store, "--out", out, "--preset", "tiny", "--steps", "3", "--shift", str(shift), *extra)
            assert json.loads((out / "config.json").read_text())["config"]["shift"] == shift
            losses[stage, shift] = (out / "metrics.csv").read_text()
        assert losses[stage, 0] != losses[stage, 1]  # the augmentation reaches the loss
