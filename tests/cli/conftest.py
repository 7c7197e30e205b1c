"""Fixtures of the CLI tests: a runner for real ``qwam`` subprocesses and one quick demo run per session."""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cli_helpers import run_qwam  # noqa: E402


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """``qwam demo --quick`` once: (completed process, output folder, demo.json). Its speed is not asserted here
    (no timed unit tests: the demo's own ``timings`` report it)."""
    work = tmp_path_factory.mktemp("demo_cwd")
    out = work / "out"
    res = run_qwam("demo", "--quick", "--out", str(out), cwd=work, timeout=300)
    assert res.returncode == 0, f"qwam demo --quick failed:\n{res.stdout[-3000:]}\n{res.stderr[-5000:]}"
    return res, out, json.loads((out / "demo.json").read_text())


@pytest.fixture(scope="session")
def qwam_ckpt(demo_run, tmp_path_factory) -> Path:
    """A copy of the demo's Q-WAM checkpoint folder (tests may damage their own copy)."""
    src = demo_run[1] / "qwam"
    dst = tmp_path_factory.mktemp("ckpt") / "qwam"
    shutil.copytree(src, dst)
    return dst
