"""The glibc heap settings of training loops."""

import ctypes.util
import subprocess
import sys

import pytest


def _run(env_value: str) -> str:
    code = "from sofdata.train.heap import keep_heap; print(keep_heap(), keep_heap())"
    env = {"SOFDATA_MALLOPT": env_value, "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout


@pytest.mark.skipif(not sys.platform.startswith("linux") or ctypes.util.find_library("c") is None,
                    reason="glibc mallopt is Linux-only")
def test_keep_heap_applies_once_and_can_be_turned_off():
    assert _run("1").split() == ["True", "True"]
    assert _run("0").split() == ["False", "False"]
