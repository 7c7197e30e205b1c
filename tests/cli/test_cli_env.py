"""The `qwam` CLI entry point, run as a real subprocess."""
import json
import os
import subprocess
import sys


def _qwam(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qwam_hf.cli", *args], capture_output=True, text=True, timeout=120)


def test_env_json_reports_versions_and_backend():
    res = _qwam("env", "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["qwam_hf"] and info["torch"] and info["format_version"] >= 1
    assert info["kernel_backend"].startswith(("reference", "triton"))
    # the planner's speed table on this machine: the H100's without a GPU (or on a card with no table of its own)
    assert info["speed_tables_shipped"] == "h100, h200"
    if not info["cuda_available"] and "QWAM_SPEED_TABLE" not in os.environ:
        assert "speed_h100.json (NVIDIA H100" in info["speed_table"]


def test_no_command_prints_help_and_fails():
    res = _qwam()
    assert res.returncode == 2 and "usage: qwam" in res.stdout


def test_unknown_command_is_an_error():
    res = _qwam("frobnicate")
    assert res.returncode != 0 and "invalid choice" in res.stderr
