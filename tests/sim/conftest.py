"""Fixtures shared by the robosuite tests (test_robosuite.py, test_robosuite_cross.py)."""

import pytest


@pytest.fixture(scope="session")
def arms_store(tmp_path_factory):
    """One scripted, labeled Lift episode per arm (Panda, Sawyer), through the CLI, 32x32. Read only: a test
    that adds products copies it first (``arms_copy``)."""
    pytest.importorskip("robosuite")
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    store = tmp_path_factory.mktemp("rs") / "rs.zarr"
    r = CliRunner().invoke(app, ["ingest", "robosuite-sim", "--store", str(store), "--robot", "Panda,Sawyer",
                                 "--tasks", "Lift", "--episodes", "1", "--labeled", "1", "--size", "32"])
    assert r.exit_code == 0, r.output
    assert "2 episode(s) written" in r.output
    return store
