"""``qwam demo --quick`` end to end in a real subprocess: calibrate, quantize with every method, save_pretrained,
from_pretrained, fidelity table, JSON and plots."""
from __future__ import annotations

import json
import math

import pytest

METHODS = ("rtn", "smoothquant", "smooth_rotate", "vidit_q", "svdquant", "qwam")
PNG = b"\x89PNG\r\n\x1a\n"


def test_demo_quick_prints_one_table(demo_run):
    res, out, summary = demo_run
    lines = res.stdout.splitlines()
    header = [i for i, line in enumerate(lines) if line.startswith("method ")]
    assert len(header) == 1, res.stdout  # exactly one table on stdout
    body = lines[header[0] + 2: header[0] + 2 + 1 + len(METHODS)]
    assert [line.split()[0] for line in body] == ["bf16", "per-group", "SmoothQuant", "+", "ViDiT-Q", "SVDQuant", "Q-WAM"]
    assert "Traceback" not in res.stderr
    assert "calibrating the AOG" in res.stderr and "AOG calibration" in res.stderr  # progress bar
    assert str(out) in res.stdout  # says where the results are


def test_demo_json_rows_measure_every_reloaded_checkpoint(demo_run):
    _, out, summary = demo_run
    rows = {r["method"]: r for r in summary["rows"]}
    assert list(rows) == ["bf16", *METHODS]
    assert rows["bf16"]["bpw"] == 16.0 and rows["bf16"]["nrmse"] == 0.0
    for m in METHODS:
        r = rows[m]
        assert math.isfinite(r["nrmse"]) and 0.0 < r["nrmse"] < 0.5, r
        assert r["memory_bytes"] < rows["bf16"]["memory_bytes"]
        cfg = json.loads((out / m / "config.json").read_text())
        assert cfg["quantization_config"]["quant_method"] == "qwam"
        assert cfg["quantization_config"]["method"] == m
    # plain W4A4 is exactly 4.5 bits per weight (4-bit codes + a 16-bit scale per 32); branches cost more
    assert rows["rtn"]["bpw"] == pytest.approx(4.5)
    assert rows["qwam"]["bpw"] > 4.5 and rows["svdquant"]["bpw"] > rows["qwam"]["bpw"]
    assert summary["quick"] is True and summary["timings"]["total_s"] > 0


def test_demo_writes_the_three_plots(demo_run):
    _, out, summary = demo_run
    assert set(summary["plots"]) == {"spectrum", "mass", "damage"}
    for path in summary["plots"].values():
        with open(path, "rb") as f:
            assert f.read(8) == PNG


def test_demo_checkpoint_loads_in_a_fresh_process_like_a_user_would(demo_run, tmp_path):
    import subprocess
    import sys

    from cli_helpers import qwam_env

    _, out, summary = demo_run
    cls = json.loads((out / "qwam" / "config.json").read_text())["_class_name"]
    code = (f"import qwam_hf, json\nfrom qwam_hf.wams import {cls}\nfrom qwam_hf import QWAMLinear\n"
            f"m = {cls}.from_pretrained({str(out / 'qwam')!r})\n"
            "print(json.dumps(sum(isinstance(x, QWAMLinear) for x in m.modules())))")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=qwam_env(), capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    cfg = json.loads((out / "qwam" / "config.json").read_text())
    assert json.loads(res.stdout.strip().splitlines()[-1]) == len(cfg["quantization_config"]["converted_modules"])


USER_WAM = '''
import torch
from torch import nn
from qwam_hf.wams import WAMAdapter, register_adapter

class MiniWAM(nn.Module):
    """An observation encoder ("world") + a 3-step flow-matching action head ("action"), not one of ours."""
    def __init__(self):
        super().__init__()
        self.enc = nn.Linear(32, 56)
        self.head1 = nn.Linear(64, 64)
        self.head2 = nn.Linear(64, 8)

def action_fn(model, sample, noise):
    z = torch.tanh(model.enc(sample["obs"]))
    a = noise
    for _ in range(3):
        v = model.head2(torch.relu(model.head1(torch.cat([z, a.flatten(1)], -1)))).view_as(a)
        a = a - v / 3
    return a

register_adapter(MiniWAM, WAMAdapter(targets=["enc", "head1", "head2"], experts={"world": ["enc"],
                 "action": ["head1", "head2"]}, action_fn=action_fn, noise_shape=lambda s: (s["obs"].shape[0], 4, 2)))

def build():
    torch.manual_seed(0)
    return MiniWAM()
'''


def test_demo_on_your_own_model_and_samples_file(tmp_path):
    """--model file.py:factory (a plain nn.Module with a registered WAMAdapter) + --samples a .safetensors file."""
    import torch
    from cli_helpers import run_qwam
    from safetensors.torch import save_file

    (tmp_path / "mini_wam.py").write_text(USER_WAM)
    save_file({"obs": torch.randn(12, 32, generator=torch.Generator().manual_seed(0))}, str(tmp_path / "obs.safetensors"))
    res = run_qwam("demo", "--model", f"{tmp_path / 'mini_wam.py'}:build", "--samples", str(tmp_path / "obs.safetensors"),
                   "--num-calib", "3", "--num-eval", "3", "--methods", "rtn,qwam", "--rank", "4", "--quick",
                   "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-4000:]
    assert "plain nn.Module" in res.stderr
    rows = {r["method"]: r for r in json.loads((tmp_path / "out" / "demo.json").read_text())["rows"]}
    assert list(rows) == ["bf16", "rtn", "qwam"]
    assert rows["rtn"]["bpw"] == pytest.approx(4.5) and rows["qwam"]["bpw"] > 4.5
    assert 0.0 < rows["qwam"]["nrmse"] < 1.0
