"""`sofdata skills report` on a two-arm store (issue 44, item 4): the paper's figure of skill-token progress
across arms (token_progress.png) and its data in skills_report.json; a one-arm store gets no figure and the
reason."""

import json
import shutil

import numpy as np
import pytest

import sofdata

pytest.importorskip("robosuite")

HORIZON = 8


@pytest.fixture(scope="module")
def tokens_store(arms_store, tmp_path_factory):
    """A copy of the two-arm store (one Lift episode per arm) with flow, a tokenizer (2 steps, H = 8) and
    its skills, through the CLI."""
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    root = tmp_path_factory.mktemp("tp")
    store = root / "rs.zarr"
    shutil.copytree(arms_store, store)
    for args in (["flow", "--store", store, "--estimator", "dis"],
                 ["train-tokenizer", "--store", store, "--out", root / "tok", "--preset", "tiny", "--steps", "2",
                  "--horizon", HORIZON],
                 ["tokenize", "--store", store, "--tokenizer", root / "tok"]):
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, r.output
    return root


def in_force(tokens, times, bins):
    """The token at the centre of each time bin, read the slow way."""
    out = []
    for b in range(bins):
        centre = (b + 0.5) / bins
        out.append([tok for tok, t in zip(tokens, times) if t <= centre][-1])
    return np.array(out)


def test_two_arms_get_the_token_progress_of_their_shared_task(tokens_store, cli):
    store_path = tokens_store / "rs.zarr"
    out = tokens_store / "report"
    r = cli("skills", "report", "--store", store_path, "--out", out, "--groups", "4", "--bins", "10")
    assert "token progress: Lift on Panda, Sawyer: agreement" in r.output
    summary = json.loads((out / "skills_report.json").read_text())
    tp = summary["token_progress"]
    assert tp["figure"] == "token_progress.png" and tp["reason"] is None and "token_progress.png" in summary["files"]
    assert tp["embodiments"] == {"Panda": 1, "Sawyer": 1} and tp["bins"] == 10
    assert sorted(tp["tasks"]) == ["Lift"] and tp["tasks_of_one_arm"] == []
    lift = tp["tasks"]["Lift"]
    assert sorted(lift["arms"]) == ["Panda", "Sawyer"]

    store = sofdata.open_store(store_path)
    version = summary["skills"]
    flow = store.product_version("skills", version).record["flow"]
    binned = {}
    for arm, seqs in lift["arms"].items():
        (seq,) = seqs
        ep = store.episode(seq["episode"])
        assert ep.embodiment["robot"] == arm and ep.task == "Lift"
        codes, starts = ep.skills(version)
        steps = len(ep.flow_index(flow))
        assert seq["flow_steps"] == steps
        # non-overlapping segments every H flow steps (stride 1 stores one at every step), their tokens in
        # order, those starting past the last flow step dropped
        assert seq["segment_starts"] == list(range(0, steps, HORIZON))
        n = codes.shape[1]
        rows = [int(np.flatnonzero(starts == s)[0]) for s in seq["segment_starts"]]
        expected = [int(c) for c in codes[rows].reshape(-1)]
        token_start = [s + j * (HORIZON // n) for s in seq["segment_starts"] for j in range(n)]
        kept = [t < steps for t in token_start]
        assert seq["tokens"] == [c for c, k in zip(expected, kept) if k]
        assert np.allclose(seq["time"], [t / steps for t, k in zip(token_start, kept) if k], atol=1e-6)
        assert seq["time"][0] == 0.0 and max(seq["time"]) < 1.0
        binned[arm] = in_force(seq["tokens"], seq["time"], 10)
    (pair,) = lift["pairs"]
    assert pair["arms"] == ["Panda", "Sawyer"] and pair["episode_pairs"] == 1
    assert pair["agreement"] == pytest.approx(np.mean(binned["Panda"] == binned["Sawyer"]))
    assert lift["agreement"] == pytest.approx(pair["agreement"])
    chance = sum(np.mean(binned["Panda"] == c) * np.mean(binned["Sawyer"] == c) for c in set(binned["Panda"]))
    assert pair["chance"] == pytest.approx(chance) and lift["chance"] == pytest.approx(chance)
    png = (out / "token_progress.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_one_arm_gets_no_figure_and_the_reason(tokens_store, cli):
    one = tokens_store / "panda.zarr"
    shutil.copytree(tokens_store / "rs.zarr", one)
    sofdata.open_store(one).delete_episode("rs-sawyer-lift-s0.000")
    out = tokens_store / "report-panda"
    out.mkdir()
    (out / "token_progress.png").write_bytes(b"an earlier report's figure")
    r = cli("skills", "report", "--store", one, "--out", out, "--groups", "4")
    assert "token progress: no figure: " in r.output
    summary = json.loads((out / "skills_report.json").read_text())
    tp = summary["token_progress"]
    assert tp["figure"] is None and tp["tasks"] == {} and tp["embodiments"] == {"Panda": 1}
    assert "come from one embodiment (Panda)" in tp["reason"]
    assert "token_progress.png" not in summary["files"] and not (out / "token_progress.png").exists()
    assert (out / "gallery.png").exists()  # the rest of the report as before


def test_the_token_sequence_tiles_segments_at_any_stride():
    """Segments stored every 3 flow steps, H = 8, 2 tokens each: the chain takes the first start at or after
    each previous one + H (0, 9, 18), tokens at their own flow step, the padded ones past the end dropped."""
    from sofdata.skills.report import token_sequence

    starts = np.arange(0, 20, 3)[::-1]  # 0, 3, ..., 18, in any order
    codes = np.stack([starts * 10, starts * 10 + 1], 1)
    tokens, times, chosen = token_sequence(codes, starts, 20, 8)
    assert chosen == [0, 9, 18]
    assert tokens == [0, 1, 90, 91, 180]  # 18 + 4 = 22 is past the 20 steps
    assert times == [0.0, 4 / 20, 9 / 20, 13 / 20, 18 / 20]
