"""Issue 41's bar with the real LeRobot 0.6.1 (slow: builds a Python 3.12 venv with lerobot[dataset,training] on
first use, about 2 GB, in ~/.cache/sofdata or $SOFDATA_LEROBOT_VENV; then some minutes of CPU)."""

import os
from pathlib import Path

import pytest

from sofdata.export import lerobot_compat as C

pytestmark = pytest.mark.slow


def _venv() -> Path:
    venv = C.DEFAULT_VENV
    if not (venv / "bin" / "python").exists():
        try:
            C.find_python312()
        except RuntimeError as err:
            pytest.skip(str(err))
        if os.environ.get("SOFDATA_NO_NETWORK"):
            pytest.skip("no lerobot venv and SOFDATA_NO_NETWORK set")
    return venv


def test_every_store_kind_opens_checks_and_trains_with_lerobot(tmp_path):
    results, bad = C.run(tmp_path, _venv())
    assert {r.case for r in results} == {"mw-plain", "mw-flow", "mw-flow-skills", "bridge", "bridge-flow",
                                         "bridge-444", "ros"}
    assert bad == []
    bridge = next(r for r in results if r.case == "bridge-444")
    rt = bridge.round_trip
    assert rt["source_frames"] == rt["round_trip_frames"] == C.BRIDGE_FRAMES and rt["actions_bit_exact"]
    assert rt["same_order"] and rt["timestamps_equal"] and rt["psnr_lerobot_db_min"] >= 35
    mw = next(r for r in results if r.case == "mw-flow-skills")
    assert set(mw.datasets) == {"mw-flow-skills-ds", "mw-flow-skills-ds-action-free"}
