"""Each ``qwam`` command as a real subprocess on tiny models: calibrate -> quantize -> inspect -> eval, bench, push."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
from cli_helpers import qwam_env, run_qwam


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """``qwam calibrate`` then ``qwam quantize --calibration`` on fastwam:tiny (shared by the tests below)."""
    work = tmp_path_factory.mktemp("pipeline")
    cal = run_qwam("calibrate", "--model", "fastwam:tiny", "--samples", "synthetic:2", "--num-probes", "2",
                   "--out", str(work / "aog.safetensors"), "--no-progress", cwd=work)
    assert cal.returncode == 0, cal.stderr[-3000:]
    q = run_qwam("quantize", "--model", "fastwam:tiny", "--calibration", str(work / "aog.safetensors"),
                 "--rank", "16", "--out", str(work / "tiny-qwam"), cwd=work)
    assert q.returncode == 0, q.stderr[-3000:]
    return work, cal, q


def test_calibrate_writes_aog_stats_for_every_target(pipeline):
    from qwam_hf.calib import AOGStats
    from qwam_hf.wams import from_preset

    work, _, _ = pipeline
    stats = AOGStats.load(work / "aog.safetensors")
    model = from_preset("fastwam", "tiny", seed=0)
    assert set(stats.names) == set(model.qwam_adapter().resolve(model))
    assert stats.num_probes == 2


def test_quantize_saves_a_checkpoint_that_from_pretrained_loads(pipeline):
    import qwam_hf
    from qwam_hf import QWAMLinear
    from qwam_hf.wams import FastWAM

    work, _, q = pipeline
    assert "bits per weight" in q.stdout and "qwam inspect" in q.stdout
    qwam_hf.hf.register_quantizers(eager=True)
    model = FastWAM.from_pretrained(str(work / "tiny-qwam"))
    layers = [m for m in model.modules() if isinstance(m, QWAMLinear)]
    assert layers and {m.rank for m in layers} == {0, 16}  # the branch only on the protected (action) expert


def test_inspect_reports_exactly_what_the_loaded_model_stores(pipeline):
    import qwam_hf
    from qwam_hf import QWAMLinear
    from qwam_hf.wams import FastWAM

    work, _, _ = pipeline
    res = run_qwam("inspect", str(work / "tiny-qwam"), "--layers", "--json", str(work / "inspect.json"), cwd=work)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Q-WAM checkpoint, format version 1" in res.stdout and "method    qwam" in res.stdout
    info = json.loads((work / "inspect.json").read_text())
    qwam_hf.hf.register_quantizers(eager=True)
    model = FastWAM.from_pretrained(str(work / "tiny-qwam"))
    layers = {n: m for n, m in model.named_modules() if isinstance(m, QWAMLinear)}
    assert info["num_converted"] == len(layers)
    assert info["quantized_bytes"] == sum(m.storage_bytes() for m in layers.values())
    assert {r["name"]: r["rank"] for r in info["layers"]} == {n: m.rank for n, m in layers.items()}
    weights = sum(m.in_features * m.out_features for m in layers.values())
    bpw = sum(m.bits_per_weight() * m.in_features * m.out_features for m in layers.values()) / weights
    assert info["bpw"] == pytest.approx(bpw, rel=1e-12)
    for name in layers:  # --layers lists every converted layer
        assert name in res.stdout


def test_quantize_calibrates_inline_from_samples(tmp_path):
    res = run_qwam("quantize", "--model", "fastwam:tiny", "--samples", "synthetic:1", "--num-probes", "1",
                   "--out", str(tmp_path / "q"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((tmp_path / "q" / "config.json").read_text())["quantization_config"]["method"] == "qwam"


def test_quantize_keeps_the_layers_the_speed_table_finds_slower(tmp_path):
    # synthetic table: the tiny action expert's attention (64x192, and 192x64 by its K*N) 0.5x at M = 16, its FFN
    # (64x256, and 256x64) 1.2x; the video expert is not in the traced action step, so it is not judged
    table = tmp_path / "speed.json"
    table.write_text(json.dumps({"rows": [{"k": 64, "n": 192, "m": 16, "ratio": 0.5},
                                          {"k": 64, "n": 256, "m": 16, "ratio": 1.2}]}))
    res = run_qwam("quantize", "--model", "fastwam:tiny", "--method", "rtn", "--keep-slower-than-bf16",
                   "--speed-table", str(table), "--out", str(tmp_path / "mix"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "32 of 80 target layers are slower W4A4 than bf16 at the rows of one traced denoising step" in res.stderr + res.stdout
    kept = json.loads((tmp_path / "mix" / "config.json").read_text())["quantization_config"]["modules_to_not_convert"]
    assert sorted(kept) == sorted(f"action_expert.blocks.{b}.{a}.{p}" for b in range(4)
                                  for a in ("self_attn", "cross_attn") for p in "qkvo")
    assert "48 layers W4A4 (32 kept 16-bit)" in res.stdout


def test_eval_prints_one_table_and_writes_json(pipeline, tmp_path):
    work, _, _ = pipeline
    res = run_qwam("eval", "--model", "fastwam:tiny", "--methods", "bf16,rtn,qwam", "--calibration",
                   str(work / "aog.safetensors"), "--num-samples", "2", "--json", str(tmp_path / "t.json"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("method ") == 1 and "Q-WAM" in res.stdout
    rows = {r["method"]: r for r in json.loads((tmp_path / "t.json").read_text())["rows"]}
    assert list(rows) == ["bf16", "rtn", "qwam"]
    assert rows["bf16"]["nrmse"] == 0.0 and rows["rtn"]["bpw"] == pytest.approx(4.5)
    assert 0.0 < rows["qwam"]["nrmse"] < 0.5 and 0.0 < rows["rtn"]["nrmse"] < 0.5


def test_bench_on_cpu_says_it_times_the_reference(tmp_path):
    res = run_qwam("bench", "--shapes", "64x96,128x64", "--tokens", "3,17", "--rank", "8", "--repeats", "2",
                   "--json", str(tmp_path / "b.json"), cwd=tmp_path, env={**qwam_env(), "CUDA_VISIBLE_DEVICES": ""})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "NOT kernel numbers" in res.stdout
    data = json.loads((tmp_path / "b.json").read_text())
    assert data["kernel_numbers"] is False and data["backend"] == "reference"
    assert [(r["in"], r["out"], r["tokens"]) for r in data["rows"]] == [(64, 96, 3), (64, 96, 17), (128, 64, 3), (128, 64, 17)]
    assert all(r["qwam_us"] > 0 and r["float_us"] > 0 for r in data["rows"])


def test_bench_takes_shapes_and_ranks_from_a_checkpoint(pipeline, tmp_path):
    work, _, _ = pipeline
    res = run_qwam("bench", "--checkpoint", str(work / "tiny-qwam"), "--tokens", "2", "--repeats", "1",
                   "--json", str(tmp_path / "b.json"), cwd=tmp_path, env={**qwam_env(), "CUDA_VISIBLE_DEVICES": ""})
    assert res.returncode == 0, res.stderr[-3000:]
    info = json.loads((work / "inspect.json").read_text()) if (work / "inspect.json").exists() else None
    got = {(r["in"], r["out"], r["rank"]) for r in json.loads((tmp_path / "b.json").read_text())["rows"]}
    if info is not None:
        assert got == {(r["in"], r["out"], r["rank"]) for r in info["layers"]}
    assert {r for _, _, r in got} == {0, 16}


def test_push_uploads_a_checkpoint_that_loads_back_from_the_hub(pipeline, tmp_path):
    pytest.importorskip("olah", reason="the local Hub test needs olah (pip install olah)")
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "hf"))
    from hub_server import LocalHub

    work, _, _ = pipeline
    hub = LocalHub(str(tmp_path / "hub")).start()
    try:
        env = {**qwam_env(), "HF_HUB_OFFLINE": "0", "HF_ENDPOINT": hub.endpoint, "HF_TOKEN": "hf_local_test_token",
               "HF_HUB_CACHE": str(tmp_path / "cache"), "HF_HUB_DISABLE_PROGRESS_BARS": "1"}
        res = run_qwam("push", str(work / "tiny-qwam"), "org/tiny-qwam", cwd=tmp_path, env=env)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
        assert "pushed" in res.stdout and hub.endpoint in res.stdout
        code = ("import json, qwam_hf\nfrom qwam_hf.wams import FastWAM\nfrom qwam_hf import QWAMLinear\n"
                "m = FastWAM.from_pretrained('org/tiny-qwam')\n"
                "print(json.dumps(sum(isinstance(x, QWAMLinear) for x in m.modules())))")
        load = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=180)
        assert load.returncode == 0, load.stderr[-3000:]
        n = len(json.loads((work / "tiny-qwam" / "config.json").read_text())["quantization_config"]["converted_modules"])
        assert json.loads(load.stdout.strip().splitlines()[-1]) == n
    finally:
        hub.stop()


def test_console_script_is_installed(tmp_path):
    exe = shutil.which("qwam") or os.path.join(os.path.dirname(sys.executable), "qwam")
    assert os.path.exists(exe), "the `qwam` console script is not installed (pip install -e .)"
    res = subprocess.run([exe, "--help"], cwd=tmp_path, env=qwam_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0
    for cmd in ("demo", "calibrate", "quantize", "eval", "bench", "inspect", "push", "env"):
        assert cmd in res.stdout


@pytest.mark.parametrize("cmd", ["demo", "calibrate", "quantize", "eval", "bench", "inspect", "push"])
def test_every_command_has_help_with_examples(cmd):
    from qwam_hf.cli import build_parser

    parser, _ = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[cmd]
    text = sub.format_help()
    assert "Examples:" in text and f"qwam {cmd}" in text and "--debug" in text


def test_calibrate_under_accelerate_launch_starts_two_processes(tmp_path):
    """`accelerate launch --multi_gpu --num_processes 2 -m qwam_hf.cli calibrate` on CPU: two gloo processes,
    one file written by rank 0 (the `--cpu` flag would silently start one process)."""
    from qwam_hf.calib import AOGStats

    env = {k: v for k, v in qwam_env().items() if not k.startswith(("ACCELERATE_", "RANK", "WORLD_SIZE", "LOCAL_RANK"))}
    launcher = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
                "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "29531"]
    res = subprocess.run(launcher + ["-m", "qwam_hf.cli", "calibrate", "--model", "fastwam:tiny", "--samples",
                                     "synthetic:2", "--num-probes", "1", "--no-progress", "--out",
                                     str(tmp_path / "aog.safetensors")],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    stats = AOGStats.load(tmp_path / "aog.safetensors")
    assert stats.metadata["world_size"] == 2 and stats.num_inputs == 2
