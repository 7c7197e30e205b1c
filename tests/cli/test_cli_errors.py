"""Bad input: one line saying what is wrong and what to run instead, a non-zero exit code, no traceback
unless --debug."""
from __future__ import annotations

import json
import os
import shutil

import pytest
from cli_helpers import run_qwam

NOT_A_WAM = '''
import torch
def build():
    return torch.nn.Sequential(torch.nn.Linear(64, 64), torch.nn.ReLU(), torch.nn.Linear(64, 8))
'''


@pytest.fixture
def cases(tmp_path, qwam_ckpt):
    """name -> (argv, words the one-line message must contain)."""
    (tmp_path / "user_model.py").write_text(NOT_A_WAM)
    unet = tmp_path / "unet"
    unet.mkdir()
    (unet / "config.json").write_text(json.dumps({"_class_name": "UNet2DModel", "_diffusers_version": "0.43.0"}))
    floatwam = tmp_path / "float_wam"
    floatwam.mkdir()
    (floatwam / "config.json").write_text(json.dumps({"_class_name": "FastWAM"}))
    bnb = tmp_path / "bnb"
    bnb.mkdir()
    (bnb / "config.json").write_text(json.dumps({"architectures": ["LlamaForCausalLM"],
                                                 "quantization_config": {"quant_method": "bitsandbytes"}}))
    newer = tmp_path / "newer"
    shutil.copytree(qwam_ckpt, newer)
    cfg = json.loads((newer / "config.json").read_text())
    cfg["quantization_config"]["format_version"] = 99
    (newer / "config.json").write_text(json.dumps(cfg))
    missing = tmp_path / "tampered"
    shutil.copytree(qwam_ckpt, missing)
    cfg = json.loads((missing / "config.json").read_text())
    name = next(iter(cfg["quantization_config"]["converted_modules"]))
    cfg["quantization_config"]["converted_modules"][name]["rank"] = 7  # the file holds no rank-7 branch
    (missing / "config.json").write_text(json.dumps(cfg))
    out = str(tmp_path / "out")
    return {
        "missing model folder": (["quantize", "--model", str(tmp_path / "nope"), "--out", out], ["no such folder"]),
        "not a WAM (factory)": (["demo", "--model", f"{tmp_path / 'user_model.py'}:build", "--samples", "synthetic:2",
                                 "--out", out], ["not a WAM", "no action function found", "register_adapter"]),
        "not a WAM (folder)": (["eval", "--model", str(unet)], ["UNet2DModel", "not a reference WAM", "pkg.module:factory"]),
        "bad model spec": (["quantize", "--model", "fastwam", "--out", out], ["family:preset"]),
        "bad preset": (["quantize", "--model", "fastwam:huge", "--out", out], ["unknown preset"]),
        "needs stats": (["quantize", "--model", "fastwam:tiny", "--out", out], ["needs calibration statistics",
                                                                                 "qwam calibrate"]),
        "missing calibration": (["quantize", "--model", "fastwam:tiny", "--calibration", str(tmp_path / "no.safetensors"),
                                 "--out", out], ["no such file", "qwam calibrate"]),
        "out exists": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--out", str(tmp_path)], ["exists",
                                                                                                            "--overwrite"]),
        "unknown method": (["eval", "--methods", "bf16,gptq"], ["unknown method", "gptq"]),
        "missing samples": (["calibrate", "--model", "fastwam:tiny", "--samples", str(tmp_path / "x.safetensors"),
                             "--out", str(tmp_path / "a.safetensors")], ["no such file"]),
        "quantized as model": (["quantize", "--model", str(qwam_ckpt), "--out", out], ["already quantized",
                                                                                        "qwam inspect"]),
        "inspect float": (["inspect", str(floatwam)], ["float checkpoint", "qwam quantize"]),
        "inspect other method": (["inspect", str(bnb)], ["bitsandbytes", "not Q-WAM"]),
        "inspect newer format": (["inspect", str(newer)], ["newer", "upgrade qwam_hf"]),
        "inspect tampered config": (["inspect", str(missing)], ["does not match its quantization_config", name]),
        "inspect not a folder": (["inspect", str(tmp_path / "user_model.py")], ["is a file"]),
        "push not Q-WAM": (["push", str(floatwam), "org/x"], ["float checkpoint"]),
        "push bad repo id": (["push", str(qwam_ckpt), "just-a-name"], ["owner/name"]),
        "bench bad shape": (["bench", "--shapes", "100x3"], ["multiple of the group size"]),
        "closed loop on a preset": (["eval", "--closed-loop", "--model", "fastwam:tiny"], ["trained WAM folder"]),
        "tokens without keep": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--tokens", "16", "--out", out],
                                ["--tokens only applies with --keep-slower-than-bf16"]),
        # the shipped H100 table: every tiny layer is estimated from the (slower) 1024-wide rows at M = 16
        "keep leaves nothing": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--keep-slower-than-bf16",
                                 "--tokens", "16", "--out", out],
                                ["every one of the 80 target layers is slower", "speed_h100.json", "drop the option"]),
        "card without keep": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--card", "h200", "--out", out],
                              ["--card only applies with --keep-slower-than-bf16"]),
        "speed table without keep": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--speed-table", "t.json",
                                      "--out", out], ["--speed-table only applies with --keep-slower-than-bf16"]),
        "card and speed table": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--keep-slower-than-bf16",
                                  "--card", "h200", "--speed-table", "t.json", "--out", out],
                                 ["--card (a shipped table) or --speed-table (your own), not both"]),
        "missing speed table": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--keep-slower-than-bf16",
                                 "--speed-table", "nope.json", "--out", out], ["speed table nope.json not found",
                                                                               "qwam bench"]),
        "card without table": (["quantize", "--model", "fastwam:tiny", "--method", "rtn", "--keep-slower-than-bf16",
                                "--card", "a100", "--out", out], ["no speed table ships for card 'a100'", "h100, h200"]),
        "keep on the h200 leaves nothing": (["quantize", "--model", "fastwam:tiny", "--method", "rtn",
                                             "--keep-slower-than-bf16", "--card", "h200", "--tokens", "16",
                                             "--out", out],
                                            ["every one of the 80 target layers is slower", "speed_h200.json"]),
    }


CASE_NAMES = ["missing model folder", "not a WAM (factory)", "not a WAM (folder)", "bad model spec", "bad preset",
              "needs stats", "missing calibration", "out exists", "unknown method", "missing samples",
              "quantized as model", "inspect float", "inspect other method", "inspect newer format",
              "inspect tampered config", "inspect not a folder", "push not Q-WAM", "push bad repo id", "bench bad shape",
              "closed loop on a preset", "tokens without keep", "keep leaves nothing", "card without keep",
              "speed table without keep", "card and speed table", "missing speed table", "card without table", "keep on the h200 leaves nothing"]


@pytest.mark.parametrize("case", CASE_NAMES)
def test_user_error_is_one_line_with_exit_code_2(case, cases, capsys, monkeypatch, tmp_path):
    from qwam_hf.cli import main

    monkeypatch.chdir(tmp_path)
    argv, words = cases[case]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.startswith("qwam ")]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"
    assert "Traceback" not in err and "(run again with --debug for the traceback)" in err


@pytest.mark.parametrize("argv, words", [(["demo", "--model", "/definitely/not/here"], ["no such folder"])])
def test_real_subprocess_error_has_no_traceback(argv, words, tmp_path):
    res = run_qwam(*argv, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    first = res.stderr.strip().splitlines()[0]
    assert first.startswith(f"qwam {argv[0]}: error:") and all(w in first for w in words)
    assert not os.listdir(tmp_path)  # nothing written on failure


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_raises_the_original_exception(where):
    from qwam_hf.cli import main

    argv = ["inspect", "/definitely/not/here"]
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        main(["--debug", *argv] if where == "before" else [*argv, "--debug"])
