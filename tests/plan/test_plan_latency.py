"""layers_slower_than_bf16 / speed_ratio / load_speed_table: keep layers whose W4A4 kernels are slower than bf16;
action_step_calls / action_step_rows: the layers one denoising step runs, with their rows."""
from __future__ import annotations

import collections
import json
import runpy
import sys
from pathlib import Path

import pytest
from torch import nn

import qwam_hf
from qwam_hf import QWAMConfig, QWAMLinear
from qwam_hf.convert import select_targets
from qwam_hf.plan import (action_step_calls, action_step_rows, card_name, layers_slower_than_bf16, load_speed_table,
                          shipped_cards, speed_ratio)
from qwam_hf.plan import latency

wams = pytest.importorskip("qwam_hf.wams")

REPO = Path(__file__).resolve().parents[2]

# Tiny Fast-WAM shapes (in_features x out_features): video expert 192x192 (attention), 192x768 (ffn.0),
# 768x192 (ffn.2); action expert 64x192 (q/k/v), 192x64 (o), 64x256 (ffn.0), 256x64 (ffn.2).
# Measured here: 192x192, 192x768, 768x192, 64x192 at M = 16 and 256. Unmeasured: 192x64 (K*N = 12288,
# the same weight bytes as 64x192), 64x256 and 256x64 (K*N = 16384, nearest measured 12288).
SYNTH_ROWS = [
    (192, 192, 16, 1.5), (192, 192, 256, 0.8),
    (192, 768, 16, 0.9), (192, 768, 256, 1.2),
    (768, 192, 16, 1.3), (768, 192, 256, 1.3),
    (64, 192, 16, 0.5), (64, 192, 256, 2.0),
]
VIDEO_ATTN = [f"video_expert.blocks.{b}.{a}.{p}" for b in range(4) for a in ("self_attn", "cross_attn")
              for p in "qkvo"]
VIDEO_FFN0 = [f"video_expert.blocks.{b}.ffn.0" for b in range(4)]
VIDEO_FFN2 = [f"video_expert.blocks.{b}.ffn.2" for b in range(4)]
ACTION = [f"action_expert.blocks.{b}.{a}.{p}" for b in range(4) for a in ("self_attn", "cross_attn")
          for p in "qkvo"] + [f"action_expert.blocks.{b}.ffn.{i}" for b in range(4) for i in (0, 2)]


@pytest.fixture(scope="module")
def model():
    return wams.from_preset("fastwam", "tiny", seed=0)


@pytest.fixture
def synth(tmp_path):
    path = tmp_path / "speed_synth.json"
    path.write_text(json.dumps({"card": "synthetic", "rows": [
        {"k": k, "n": n, "m": m, "bf16_us": 10.0, "layer_us": 10.0 / r, "ratio": r} for k, n, m, r in SYNTH_ROWS]}))
    return path


def _order(model, names):
    """``names`` in named_modules order (the order layers_slower_than_bf16 returns)."""
    names = set(names)
    return [n for n, _ in model.named_modules() if n in names]


def test_tiny_fastwam_targets_are_the_shapes_the_synthetic_table_is_built_for(model):
    targets = select_targets(model, QWAMConfig())
    assert set(targets) == set(VIDEO_ATTN + VIDEO_FFN0 + VIDEO_FFN2 + ACTION)
    shapes = {(m.in_features, m.out_features) for m in targets.values()}
    assert shapes == {(192, 192), (192, 768), (768, 192), (64, 192), (192, 64), (64, 256), (256, 64)}


@pytest.mark.parametrize("tokens, expected", [
    # M = 16: video ffn.0 (0.9) and every action layer (64x192 measured 0.5; 192x64, 64x256, 256x64 take 64x192)
    (16, VIDEO_FFN0 + ACTION),
    (20, VIDEO_FFN0 + ACTION),  # nearest measured M is 16
    # M = 256: only the video attention (0.8); the unmeasured action shapes take 64x192's 2.0
    (256, VIDEO_ATTN),
    (100, VIDEO_ATTN),  # log2 distance: 100 is nearer 256 than 16
    (10_000, VIDEO_ATTN),  # beyond the largest M: flat from 256
    # M = 64 is equally far from 16 and 256: the slower row of each shape
    (64, VIDEO_ATTN + VIDEO_FFN0 + ACTION),
])
def test_exactly_the_slower_layers_are_returned(model, synth, tokens, expected):
    assert layers_slower_than_bf16(model, tokens=tokens, speed_table=synth) == _order(model, expected)


def test_margin_config_targets_and_skips(model, synth):
    # margin 1.25 also keeps 192x768 at M = 256 (1.2x) but not 768x192 (1.3x) or the action layers (2.0x)
    got = layers_slower_than_bf16(model, tokens=256, speed_table=synth, margin=1.25)
    assert got == _order(model, VIDEO_ATTN + VIDEO_FFN0)
    # only the layers the config would convert: its targets, minus its modules_to_not_convert
    cfg = QWAMConfig(targets=["action_expert.blocks.*"], modules_to_not_convert=["action_expert.blocks.0"])
    got = layers_slower_than_bf16(model, cfg, tokens=16, speed_table=synth)
    assert got == _order(model, [n for n in ACTION if not n.startswith("action_expert.blocks.0.")])
    # a loaded table and a dict config work the same as a path and a QWAMConfig
    assert layers_slower_than_bf16(model, {"targets": ["video_expert.blocks.*"]}, tokens=16,
                                   speed_table=load_speed_table(synth)) == VIDEO_FFN0


def test_speed_ratio_lookup_rules(synth):
    assert speed_ratio(192, 192, 16, synth) == 1.5  # measured row
    assert speed_ratio(192, 192, 30, synth) == 1.5  # nearest measured M (log2): 16
    assert speed_ratio(192, 192, 64, synth) == 0.8  # 16 / 256 tie: the slower
    assert speed_ratio(192, 64, 256, synth) == 2.0  # unmeasured: same K*N as 64x192
    # unmeasured 4096x4096 at M = 16: nearest weight bytes is 192x768 / 768x192 (tie): the slower, 0.9
    assert speed_ratio(4096, 4096, 16, synth) == 0.9
    # 1024x3072 and 3072x1024 in the shipped table: a measured shape gives its own row
    shipped = {(r["k"], r["n"], r["m"]): r["ratio"] for r in load_speed_table()["rows"]}
    assert speed_ratio(3072, 1024, 16) == shipped[(3072, 1024, 16)]
    # unmeasured 2048x1536 (K*N = 3072*1024) at M = 16: the slower of 1024x3072 and 3072x1024
    assert speed_ratio(2048, 1536, 16) == min(shipped[(1024, 3072, 16)], shipped[(3072, 1024, 16)])


def test_shipped_h100_table_loads_and_only_the_widest_layers_at_few_tokens_beat_bf16(model):
    table = load_speed_table()
    assert Path(table["path"]) == REPO / "kernels" / "speed_h100.json"
    assert table["card"] == "h100" and table["device"].startswith("NVIDIA H100")
    assert table["torch"] and table["triton"] and table["copy_tbps"] > 0
    rows = table["rows"]
    assert len(rows) == 64  # 8 shapes x 8 M: the H100 bench runs of 2026-12-25 (M = 16-64, 128-512, 1024 / 8192)
    # the full WAMs' FFN up / down projections at 16 and 32 tokens
    faster = [(3072, 12288, 16), (3072, 12288, 32), (3072, 14336, 16), (3072, 14336, 32), (14336, 3072, 16),
              (14336, 3072, 32)]
    assert [(r["k"], r["n"], r["m"]) for r in rows if r["ratio"] >= 1] == faster
    # the table is the benchmark's results, compacted (ratio = bf16 / layer time = the bench's layer_x)
    for name, count in (("kernels_h100_big_20261225.json", 16), ("kernels_h100_mid_20261225f.json", 24),
                        ("kernels_h100_20261225d.json", 20), ("kernels_h100_m64_20261225d.json", 2),
                        ("kernels_h100_14336_20261225e.json", 2)):
        results = json.loads((REPO / "benchmarks" / "results" / name).read_text())
        bench = {(r["k"], r["n"], r["m"]): r["layer_x"] for r in results["rows"]}
        these = [r for r in rows if r.get("source", table["source"]) == f"benchmarks/results/{name}"]
        assert len(these) == count and {(r["k"], r["n"], r["m"]) for r in these} <= set(bench)
        for r in these:
            assert r["ratio"] == pytest.approx(bench[(r["k"], r["n"], r["m"])], abs=1e-4)
    # the planner follows the rows: the three faster shapes are quantized, every other measured shape is kept
    for r in rows:
        assert (speed_ratio(r["k"], r["n"], r["m"]) >= 1) == ((r["k"], r["n"], r["m"]) in faster)
    assert speed_ratio(14336, 3072, 64) < 1 and speed_ratio(3072, 14336, 64) < 1  # slower again at more tokens
    # every (unmeasured) tiny-WAM layer is estimated from the small shapes: kept at every M
    targets = list(select_targets(model, QWAMConfig()))
    for tokens in (1, 32, 1000, 100_000):
        assert layers_slower_than_bf16(model, tokens=tokens) == targets


def test_speed_table_script_reproduces_the_shipped_table(tmp_path, monkeypatch, capsys):
    out = tmp_path / "speed.json"
    monkeypatch.chdir(REPO)
    # the shipped table's kept rows carry their source, so keeping from the table itself reproduces it
    # (the last run re-measured M = 128-512 after kernel 2's search with x̂ ready there, 2026-12-25)
    monkeypatch.setattr(sys, "argv", ["speed_table.py", "benchmarks/results/kernels_h100_mid_20261225f.json", str(out),
                                      "--keep-from", "kernels/speed_h100.json"])
    with pytest.raises(SystemExit) as e:
        runpy.run_path(str(REPO / "benchmarks" / "speed_table.py"), run_name="__main__")
    assert e.value.code == 0
    assert "64 rows (24 from benchmarks/results/kernels_h100_mid_20261225f.json, 40 kept" in capsys.readouterr().out
    assert out.read_text() == (REPO / "kernels" / "speed_h100.json").read_text()


def test_speed_table_script_refuses_to_keep_rows_of_another_card(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    other = json.loads((REPO / "kernels" / "speed_h100.json").read_text())
    other["device"] = "NVIDIA H200"
    (tmp_path / "h200.json").write_text(json.dumps(other))
    (tmp_path / "plain.json").write_text(json.dumps({"rows": []}))
    for name, msg in (("h200.json", "measured on 'NVIDIA H200'"), ("plain.json", "not a qwam_speed_table file")):
        monkeypatch.setattr(sys, "argv", ["speed_table.py", "benchmarks/results/kernels_h100.json",
                                          str(tmp_path / "out.json"), "--keep-from", str(tmp_path / name)])
        with pytest.raises(SystemExit) as e:
            runpy.run_path(str(REPO / "benchmarks" / "speed_table.py"), run_name="__main__")
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert name in err and msg in err
    assert not (tmp_path / "out.json").exists()


def test_card_names_are_those_of_the_result_and_table_files():
    assert card_name("NVIDIA H100 80GB HBM3") == "h100" and card_name("NVIDIA H100 PCIe") == "h100"
    assert card_name("NVIDIA H200") == "h200" and card_name("NVIDIA H200 NVL") == "h200"
    assert card_name("NVIDIA L40S") == "nvidial40s"
    assert card_name("NVIDIA GeForce RTX 4090 Laptop GPU") == "nvidiageforcertx"  # 16 letters and digits


def test_the_h200_table_ships_and_judges_the_same_layer_differently(tmp_path, monkeypatch, capsys):
    assert shipped_cards() == ["h100", "h200"]
    h100, h200 = load_speed_table(card="h100"), load_speed_table(card="H200")
    assert Path(h200["path"]) == REPO / "kernels" / "speed_h200.json"
    assert h200["card"] == "h200" and h200["device"] == "NVIDIA H200" and h200["copy_tbps"] > 4
    # the H200's faster HBM speeds bf16 up more than the launch-bound kernels: LingBot's FFN at 32 action tokens
    # is faster quantized on the H100 and slower on the H200
    for k, n in ((3072, 14336), (14336, 3072), (3072, 12288)):
        assert speed_ratio(k, n, 32, card="h100") > 1 > speed_ratio(k, n, 32, card="h200")
    assert speed_ratio(3072, 14336, 2, card="h200") > 1.1  # the 2 context rows
    assert speed_ratio(3072, 14336, 32, h200) == speed_ratio(3072, 14336, 32, card="h200")
    assert len(h100["rows"]) == 64 and len(h200["rows"]) == 77
    # it is the benchmark's results, compacted by the script: the bench of 2026-12-25 (M = 16-128, the 8 shapes),
    # the rest kept from that of 2026-12-24 (each kept row names it)
    for name, count in (("kernels_h200_20261225f.json", 32), ("kernels_h200_table_20261224.json", 45)):
        results = json.loads((REPO / "benchmarks" / "results" / name).read_text())
        bench = {(r["k"], r["n"], r["m"]): r["layer_x"] for r in results["rows"]}
        these = [r for r in h200["rows"] if r.get("source", h200["source"]) == f"benchmarks/results/{name}"]
        assert len(these) == count
        for r in these:
            assert r["ratio"] == pytest.approx(bench[(r["k"], r["n"], r["m"])], abs=1e-4)
    out = tmp_path / "speed_h200.json"
    monkeypatch.setattr(sys, "argv", ["speed_table.py", "benchmarks/results/kernels_h200_20261225f.json", str(out),
                                      "--keep-from", "kernels/speed_h200.json"])
    monkeypatch.chdir(REPO)
    with pytest.raises(SystemExit) as e:
        runpy.run_path(str(REPO / "benchmarks" / "speed_table.py"), run_name="__main__")
    assert e.value.code == 0 and "77 rows (32 from benchmarks/results/kernels_h200_20261225f.json" in capsys.readouterr().out
    assert out.read_text() == (REPO / "kernels" / "speed_h200.json").read_text()


def test_the_default_table_is_that_of_the_gpu_this_runs_on(model, synth, monkeypatch):
    monkeypatch.delenv("QWAM_SPEED_TABLE", raising=False)
    for current, card in (("h200", "h200"), ("h100", "h100"), ("nvidial40s", "h100"), (None, "h100")):
        monkeypatch.setattr(latency, "_current_card", lambda: current)
        assert load_speed_table()["card"] == card, current
        assert Path(load_speed_table()["path"]).name == f"speed_{card}.json"
    monkeypatch.setattr(latency, "_current_card", lambda: "h200")
    # LingBot-sized FFN at 32 rows: judged by the H200 table here
    assert speed_ratio(3072, 14336, 32) == speed_ratio(3072, 14336, 32, card="h200") < 1
    # an explicit card wins over $QWAM_SPEED_TABLE, which wins over the GPU
    monkeypatch.setenv("QWAM_SPEED_TABLE", str(synth))
    assert load_speed_table()["card"] == "synthetic"
    assert load_speed_table(card="h100")["card"] == "h100"
    assert layers_slower_than_bf16(model, tokens=256) == _order(model, VIDEO_ATTN)
    assert layers_slower_than_bf16(model, tokens=256, card="h200") == list(select_targets(model, QWAMConfig()))


def test_a_card_without_a_table_is_refused_naming_those_that_ship(model):
    with pytest.raises(FileNotFoundError, match=r"no speed table ships for card 'a100' \(shipped: h100, h200\).*"
                                                  r"qwam bench --model <your WAM> --speed-table FILE"):
        load_speed_table(card="A100")
    with pytest.raises(FileNotFoundError, match="'a100'"):
        layers_slower_than_bf16(model, tokens=16, card="a100")
    with pytest.raises(ValueError, match="card must be a card name such as 'h100', got ''"):
        load_speed_table(card="")


def test_env_var_overrides_the_shipped_table(model, synth, tmp_path, monkeypatch):
    monkeypatch.setenv("QWAM_SPEED_TABLE", str(synth))
    assert load_speed_table()["card"] == "synthetic"
    assert layers_slower_than_bf16(model, tokens=256) == _order(model, VIDEO_ATTN)
    missing = tmp_path / "nope.json"
    monkeypatch.setenv("QWAM_SPEED_TABLE", str(missing))
    with pytest.raises(FileNotFoundError, match=r"nope\.json.*QWAM_SPEED_TABLE"):
        load_speed_table()


def test_errors_name_the_file_and_the_problem(model, synth, tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(FileNotFoundError, match=r"speed table .*missing\.json.* not found"):
        load_speed_table(missing)
    with pytest.raises(FileNotFoundError, match=r"missing\.json"):
        layers_slower_than_bf16(model, tokens=16, speed_table=missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"speed table .*bad\.json is not valid JSON"):
        load_speed_table(bad)
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"card": "x", "rows": []}))
    with pytest.raises(ValueError, match=r"empty\.json has no rows"):
        load_speed_table(empty)
    cases = {
        "nok.json": ([{"n": 64, "m": 16, "ratio": 1.0}], r"row 0 needs a positive integer 'k', got None"),
        "noratio.json": ([{"k": 64, "n": 64, "m": 16}], r"row 0 \(64x64, M=16\) needs a positive 'ratio'"),
        "negative.json": ([{"k": 64, "n": 64, "m": 16, "ratio": -1}], r"needs a positive 'ratio'"),
        "inconsistent.json": ([{"k": 64, "n": 64, "m": 16, "bf16_us": 1.0, "layer_us": 2.0, "ratio": 2.0}],
                              r"ratio=2.0 but bf16_us / layer_us = 0.5000"),
        "dup.json": ([{"k": 64, "n": 64, "m": 16, "ratio": 1.0}] * 2, r"64x64 at M=16 appears twice"),
    }
    for fname, (rows, msg) in cases.items():
        p = tmp_path / fname
        p.write_text(json.dumps({"rows": rows}))
        with pytest.raises(ValueError, match=rf"{fname.replace('.', '[.]')}: .*{msg}"):
            load_speed_table(p)
    # ratio may be left out when both timings are given
    ok = tmp_path / "timings.json"
    ok.write_text(json.dumps({"rows": [{"k": 64, "n": 64, "m": 16, "bf16_us": 3.0, "layer_us": 2.0}]}))
    assert load_speed_table(ok)["rows"][0]["ratio"] == 1.5
    for tokens in (0, -3, 1.5, True):
        with pytest.raises(ValueError, match=r"tokens .* must be a positive integer"):
            layers_slower_than_bf16(model, tokens=tokens, speed_table=synth)
    with pytest.raises(ValueError, match="margin must be a positive number"):
        layers_slower_than_bf16(model, tokens=16, speed_table=synth, margin=0)
    with pytest.raises(ValueError, match="m must be a positive integer"):
        speed_ratio(64, 64, 0, synth)


def test_quantize_model_keeps_exactly_the_returned_layers_in_16_bit(synth):
    model = wams.from_preset("fastwam", "tiny", seed=0)
    targets = list(select_targets(model, QWAMConfig()))
    keep = layers_slower_than_bf16(model, tokens=256, speed_table=synth)
    assert keep == _order(model, VIDEO_ATTN)
    config = QWAMConfig(method="rtn", modules_to_not_convert=keep)
    qwam_hf.quantize_model(model, config)
    for name in targets:
        mod = model.get_submodule(name)
        if name in keep:
            assert type(mod) is nn.Linear, name
        else:
            assert isinstance(mod, QWAMLinear), name
    assert set(config.converted_modules) == set(targets) - set(keep)


# ------------------------------------------------------------------------------------------ action_step_calls
CONTEXT_KV = {f"action_expert.blocks.{b}.cross_attn.{p}" for b in range(4) for p in "kv"}


def test_action_step_calls_are_the_action_experts_layers_at_their_rows(model):
    calls = action_step_calls(model)
    # every action-expert target once, in the order the step runs them (= module order here); no video layer
    assert [c.name for c in calls] == _order(model, ACTION)
    for c in calls:
        lin = model.get_submodule(c.name)
        assert (c.in_features, c.out_features) == (lin.in_features, lin.out_features)
        # 16 action tokens; the cross-attention keys / values see the 2 context tokens (instruction, proprio)
        assert c.rows == (2 if c.name in CONTEXT_KV else model.config.action_horizon)
    assert [c.rows for c in action_step_calls(model, batch_size=3)] == [3 * c.rows for c in calls]
    assert action_step_rows(model) == action_step_rows(model, calls=calls) == {c.name: c.rows for c in calls}
    assert all(not m._forward_hooks for m in model.modules())  # the trace leaves no hook behind
    # restricted like quantize_model: only the config's targets are recorded
    cfg = QWAMConfig(targets=["action_expert.blocks.*"], modules_to_not_convert=["action_expert.blocks.0"])
    assert [c.name for c in action_step_calls(model, cfg)] == [n for n in _order(model, ACTION)
                                                               if not n.startswith("action_expert.blocks.0.")]


# upstream shapes of one denoising step, traced on the meta device: (in, out, rows) -> calls
FULL_STEP = {
    "fastwam": {(1024, 3072, 32): 120, (3072, 1024, 32): 60, (1024, 3072, 2): 60, (1024, 4096, 32): 30,
                (4096, 1024, 32): 30},
    "imagewam": {(1024, 17408, 16): 20, (7168, 1024, 16): 20, (1024, 9216, 16): 5, (3072, 1024, 16): 5,
                 (1024, 8192, 16): 5, (4096, 1024, 16): 5},
    "lingbot": {(3072, 3072, 32): 180, (3072, 3072, 2): 60, (3072, 14336, 32): 30, (14336, 3072, 32): 30},
}


@pytest.mark.parametrize("family", sorted(FULL_STEP))
def test_action_step_of_the_full_presets_on_the_meta_device(family):
    full = wams.from_preset(family, "full")
    calls = action_step_calls(full)
    assert collections.Counter((c.in_features, c.out_features, c.rows) for c in calls) == FULL_STEP[family]
    assert len({c.name for c in calls}) == len(calls)  # each layer once per step
    assert all(p.is_meta for p in full.parameters())


def test_layers_slower_than_bf16_at_each_layers_own_rows(model, synth):
    # the action layers at 16 (and the context keys / values at 2, nearest measured 16) rows: 64x192 is 0.5x
    assert layers_slower_than_bf16(model, tokens=action_step_rows(model), speed_table=synth) == _order(model, ACTION)
    # layers missing from the mapping are not judged
    rows = {n: 256 for n in VIDEO_ATTN + VIDEO_FFN0}
    assert layers_slower_than_bf16(model, tokens=rows, speed_table=synth) == _order(model, VIDEO_ATTN)
    with pytest.raises(ValueError, match=r"tokens .* of layer 'video_expert.blocks.0.ffn.0' must be a positive "
                                         r"integer, got 0"):
        layers_slower_than_bf16(model, tokens={"video_expert.blocks.0.ffn.0": 0}, speed_table=synth)


def test_action_step_calls_refuses_a_model_without_the_inference_contract():
    with pytest.raises(TypeError, match=r"Sequential has no encode_conditioning\(\)"):
        action_step_calls(nn.Sequential(nn.Linear(4, 4)))
    with pytest.raises(ValueError, match=r"batch_size must be a positive integer, got 0"):
        action_step_calls(wams.from_preset("fastwam", "tiny", seed=0), batch_size=0)


def test_grid_markdown_lays_out_shapes_by_token_count():
    from qwam_hf.plan.speed_table import grid_markdown

    table = {"rows": [dict(k=3072, n=12288, m=16, ratio=1.314), dict(k=3072, n=12288, m=64, ratio=0.8684),
                      dict(k=1024, n=3072, m=32, ratio=0.4)]}
    assert grid_markdown(table).splitlines() == [
        "| K×N | M = 16 | M = 32 | M = 64 |", "|---|---:|---:|---:|",
        "| 3072×12288 | **1.31×** | -- | 0.87× |", "| 1024×3072 | -- | 0.40× | -- |"]
    with pytest.raises(ValueError, match="a speed table with rows is needed"):
        grid_markdown({"rows": []})


def test_the_docs_grid_is_the_shipped_h100_table(monkeypatch, capsys):
    """docs/kernels.md "Speeds at a glance" prints kernels/speed_h100.json as it ships (re-run the script after a
    new table: `python benchmarks/speed_table.py --grid kernels/speed_h100.json`)."""
    from qwam_hf.plan.speed_table import grid_markdown

    grid = grid_markdown(json.loads((REPO / "kernels" / "speed_h100.json").read_text()))
    assert grid in (REPO / "docs" / "kernels.md").read_text()
    monkeypatch.chdir(REPO)
    for argv, code in ((["--grid", "kernels/speed_h100.json"], 0), (["--grid", "no/such.json"], 2)):
        monkeypatch.setattr(sys, "argv", ["speed_table.py", *argv])
        with pytest.raises(SystemExit) as e:
            runpy.run_path(str(REPO / "benchmarks" / "speed_table.py"), run_name="__main__")
        assert e.value.code == code
    out, err = capsys.readouterr()
    assert grid in out and "error: --grid no/such.json" in err
