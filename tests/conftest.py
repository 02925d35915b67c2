import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

# MuJoCo reads MUJOCO_GL once, at import: choose the backend (egl, else osmesa) before any
# test module imports metaworld.
from sofdata.sim.metaworld_env import gl_backend  # noqa: E402

gl_backend()

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def runner():
    from typer.testing import CliRunner

    return CliRunner()


@pytest.fixture
def cli(runner):
    from sofdata.cli.app import app

    def invoke(*args: str, ok: bool = True):
        result = runner.invoke(app, [str(a) for a in args])
        if ok and result.exit_code != 0:
            raise AssertionError(f"sofdata {' '.join(map(str, args))} -> {result.exit_code}\n{result.output}")
        return result

    return invoke
