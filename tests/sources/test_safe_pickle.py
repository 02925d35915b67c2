"""The restricted unpickler: the allow-list is exactly what numpy/collections pickles need, and a corpus of
hand-assembled bypass attempts (tests/pickle_corpus.py) is refused, one line each, with no side effect."""

from __future__ import annotations

import collections
import io
import pickle
import subprocess
import sys
import warnings
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from pickle_corpus import write_corpus
from test_bridge import write_traj

import sofdata
from sofdata.errors import SofdataError, UnsafeInputError
from sofdata.sources.safe_pickle import ALLOWED_GLOBALS, safe_load, safe_loads

NUMPY1 = Path(__file__).resolve().parents[1] / "data" / "numpy1"


def fixture_objects() -> dict[str, object]:
    """What BridgeData (policy_out/obs_dict/agent_data.pkl, out.npy) and robomimic-style obs pickles hold."""
    t = 5
    return {
        "policy_out dicts": [{"actions": np.full(7, i, np.float32), "new_robot_transform": np.eye(4)} for i in range(t)],
        "policy_out arrays": [np.full(7, i, np.float32) for i in range(t)],
        "obs_dict": {"full_state": np.zeros((t + 1, 7)), "qpos": np.ones((t + 1, 6)),
                     "time_stamp": 1000.0 + 0.2 * np.arange(t + 1), "eef_transform": np.zeros((t + 1, 4, 4))},
        "agent_data": {"traj_ok": True, "term_t": t},
        "numpy scalars": [np.float32(1.5), np.int64(3), np.bool_(True), np.str_("x"), np.float64(2),
                          np.datetime64("2020-01-01")],
        "robomimic obs": collections.OrderedDict([("agentview_image", np.zeros((2, 4, 4, 3), np.uint8)),
                                                  ("robot0_eef_pos", np.zeros((2, 3))), ("flag", np.bool_(False))]),
        "fortran/strided/structured/str/object/datetime/big-endian arrays": [
            np.asfortranarray(np.arange(12.0).reshape(3, 4)), np.arange(16.0).reshape(4, 4)[:, ::2],
            np.zeros(3, dtype=[("a", "f4"), ("b", "i8")]), np.array(["ab", "c"]),
            np.array([{"x": 1}, None], dtype=object), np.arange(3).astype("M8[s]"), np.arange(3, dtype=">i4")],
    }


class _Recorder(pickle.Unpickler):
    seen: ClassVar[set[tuple[str, str]]] = set()

    def find_class(self, module, name):
        self.seen.add((module, name))
        return super().find_class(module, name)


def test_allow_list_is_exactly_what_the_fixtures_need():
    """Measured: the (module, name) pairs plain pickle resolves for the fixtures in protocols 0-5 and for
    np.save's object arrays (numpy 2 here), plus those of the committed numpy 1.26 files."""
    _Recorder.seen = set()
    for obj in fixture_objects().values():
        for proto in range(6):
            _Recorder(io.BytesIO(pickle.dumps(obj, protocol=proto)), encoding="latin1").load()
    arr = np.empty(1, dtype=object)
    arr[0] = {"observations": [{"images0": np.zeros((2, 2, 3), np.uint8)}]}
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    buf.seek(0)
    np.lib.format.read_magic(buf)
    np.lib.format.read_array_header_1_0(buf)
    _Recorder(buf, encoding="latin1").load()
    numpy2 = set(_Recorder.seen)
    _Recorder.seen = set()
    with warnings.catch_warnings():  # numpy 2 resolves numpy.core.* through a deprecated shim
        warnings.simplefilter("ignore", DeprecationWarning)
        for f in sorted(NUMPY1.glob("*.pkl")):
            _Recorder(io.BytesIO(f.read_bytes()), encoding="latin1").load()
    numpy1 = _Recorder.seen
    assert {m for m, _ in numpy1 if m.startswith("numpy.core")}, "the numpy 1.x files use numpy.core spellings"
    assert numpy1 == {(m.replace("numpy._core", "numpy.core"), n) for m, n in numpy2}
    assert ALLOWED_GLOBALS == numpy2 | numpy1


@pytest.mark.parametrize("proto", range(6))
def test_fixtures_load_as_plain_pickle_would(proto):
    for name, obj in fixture_objects().items():
        data = pickle.dumps(obj, protocol=proto)
        got = safe_loads(data, name)
        assert repr(got) == repr(pickle.loads(data)), name
        for a in (got if isinstance(got, list) else [got]):
            if isinstance(a, np.ndarray):
                assert a.flags.writeable


def test_numpy1_files():
    """Files written by numpy 1.26 (tests/data/numpy1/make.py)."""
    expected = np.arange(42, dtype=np.float64).reshape(6, 7)
    for proto in (2, 4, 5):
        obs = safe_load(NUMPY1 / f"obs_dict_p{proto}.pkl")
        np.testing.assert_array_equal(obs["full_state"], expected)
        np.testing.assert_allclose(obs["time_stamp"], 1000.0 + 0.2 * np.arange(6))
    sc = safe_load(NUMPY1 / "scalars_p4.pkl")
    assert sc["vals"] == [np.float32(1.5), np.int64(3), np.bool_(True), np.str_("x")]
    assert type(sc["vals"][0]) is np.float32
    rm = safe_load(NUMPY1 / "robomimic_p2.pkl")
    assert isinstance(rm, collections.OrderedDict) and list(rm) == ["agentview_image", "flag"]
    np.testing.assert_array_equal(rm["agentview_image"], np.arange(24, dtype=np.uint8).reshape(2, 2, 2, 3))
    out = safe_load(NUMPY1 / "out.npy")
    assert out.dtype == object and out[0]["observations"][0]["images0"].sum() == 7 * 12


def test_corpus_is_potent_under_plain_pickle(tmp_path):
    """The corpus is real: plain pickle (np.load(allow_pickle=True) for .npy) runs every entry marked potent,
    and only those. Runs in a subprocess; the payloads only create files under tmp_path/markers."""
    markers = tmp_path / "markers"
    markers.mkdir()
    files = write_corpus(tmp_path / "corpus", markers)
    script = (
        "import pickle, sys, numpy as np\n"
        "for f in sys.argv[1:]:\n"
        "    try:\n"
        "        np.load(f, allow_pickle=True) if f.endswith('.npy') else pickle.loads(open(f, 'rb').read())\n"
        "    except BaseException:\n"
        "        pass\n"
    )
    subprocess.run([sys.executable, "-W", "ignore", "-c", script, *map(str, (f for _, f in files))],
                   check=True, timeout=120, cwd=tmp_path, capture_output=True)
    ran = {int(p.name.split(".")[0]) for p in markers.iterdir()}
    potent = {k for k, (e, _) in enumerate(files) if e.potent}
    assert len(potent) >= 30
    assert ran == potent


def test_corpus_refused_one_line_no_side_effect(tmp_path):
    markers = tmp_path / "markers"
    markers.mkdir()
    files = write_corpus(tmp_path / "corpus", markers)
    refused = 0
    for entry, f in files:
        with pytest.raises(SofdataError) as info:
            safe_load(f)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(f"{f}: "), (entry.name, msg)
        assert len(msg) < 400, (entry.name, msg)
        refused += isinstance(info.value, UnsafeInputError)
    assert list(markers.iterdir()) == [], "no payload may run"
    assert refused >= len(files) * 2 // 3  # the rest: malformed (not a type for NEWOBJ, truncated, ...)


def test_ingest_bridge_refuses_corpus_and_ingests_the_rest(tmp_path, cli):
    markers = tmp_path / "markers"
    markers.mkdir()
    files = write_corpus(tmp_path / "corpus", markers)
    raw = tmp_path / "bridge" / "raw"
    write_traj(raw / "traj_group0" / "traj0", t=2)
    evil = {}
    for k, (entry, f) in enumerate(files):
        if entry.suffix == ".npy":
            target = tmp_path / "npy" / f"g{k}" / "out.npy"
            target.parent.mkdir(parents=True)
        else:
            traj = raw / f"traj_group{k + 1}" / "traj0"
            write_traj(traj, t=2)
            target = traj / ("obs_dict.pkl" if k % 2 else "policy_out.pkl")
        target.write_bytes(f.read_bytes())
        evil[k] = target
    write_traj(raw / "traj_group999" / "traj0", t=2)
    r = cli("ingest", "bridge", tmp_path / "bridge", tmp_path / "npy", "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1
    assert "Traceback" not in r.output
    for k, target in evil.items():
        assert str(target) in r.output, files[k][0].name
    assert list(markers.iterdir()) == []
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert sorted(e.meta["source"].split("/")[-2] for e in eps) == ["traj_group0", "traj_group999"]
    assert f"{len(evil)} error(s)" in r.output
