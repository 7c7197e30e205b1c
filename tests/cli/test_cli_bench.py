"""``qwam bench --model`` (the traced layer calls of one denoising step) and ``--speed-table`` (a planner table of
this card): what is timed, the refusals on a CPU, and on a GPU the table itself."""
from __future__ import annotations

import json

import pytest
import torch

from qwam_hf.cli import main
from qwam_hf.plan import action_step_calls, build_speed_table, load_speed_table, speed_ratio
from qwam_hf.plan.speed_table import dumps_speed_table

wams = pytest.importorskip("qwam_hf.wams")


def _timed(out: str) -> list[tuple[int, int, int]]:
    """(in, out, M) of the table rows ``qwam bench`` printed."""
    rows = []
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 6 and "x" in parts[0] and parts[0].replace("x", "").isdigit():
            k, n = (int(v) for v in parts[0].split("x"))
            rows.append((k, n, int(parts[2])))
    return rows


def test_bench_model_times_each_traced_shape_at_its_own_rows(capsys, tmp_path):
    model = wams.from_preset("fastwam", "tiny", seed=0)
    want = sorted({(c.in_features, c.out_features, c.rows) for c in action_step_calls(model)})
    assert len({m for _, _, m in want}) > 1  # the 2 context rows and the action tokens
    assert main(["bench", "--model", "fastwam:tiny", "--repeats", "1", "--json", str(tmp_path / "b.json")]) == 0
    got = _timed(capsys.readouterr().out)
    assert sorted(got) == want
    rows = json.loads((tmp_path / "b.json").read_text())["rows"]
    assert sorted((r["in"], r["out"], r["tokens"]) for r in rows) == want and not any(r["graph"] for r in rows)
    # --tokens adds rows to every traced shape
    assert main(["bench", "--model", "fastwam:tiny", "--tokens", "5", "--repeats", "1"]) == 0
    got = _timed(capsys.readouterr().out)
    assert sorted(got) == sorted(set(want) | {(k, n, 5) for k, n, _ in want})


def test_bench_model_full_preset_is_traced_without_weights():
    from qwam_hf.cli.bench import _model_calls

    calls = _model_calls("lingbot:full")
    assert calls == {(3072, 3072): [2, 32], (3072, 14336): [32], (14336, 3072): [32]}


@pytest.mark.skipif(torch.cuda.is_available(), reason="the CPU refusals")
@pytest.mark.parametrize("argv, words", [
    (["bench", "--shapes", "64x96", "--speed-table", "t.json"], ["--speed-table times the kernels on a CUDA GPU"]),
    (["bench", "--shapes", "64x96", "--graph"], ["--graph times the kernels on a CUDA GPU"]),
    (["bench", "--model", "fastwam:tiny", "--checkpoint", "x"], ["--model or --checkpoint, not both"]),
])
def test_bench_refuses_what_it_cannot_time_in_one_line(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (tmp_path / "t.json").exists()


def test_a_bench_table_is_what_the_planner_reads(tmp_path):
    # the rows qwam bench writes (k, n, m, both timings, rank), through the writer, back through the reader
    rows = [{"k": 1024, "n": 3072, "m": 16, "bf16_us": 5.6, "layer_us": 11.2, "rank": 32},
            {"k": 3072, "n": 14336, "m": 2, "bf16_us": 24.0, "layer_us": 20.0, "rank": 32}]
    table = build_speed_table({"card": "l40s", "device": "NVIDIA L40S", "rank": 32, "rows": rows}, source="qwam bench")
    path = tmp_path / "l40s.json"
    path.write_text(dumps_speed_table(table))
    back = load_speed_table(path)
    assert back["card"] == "l40s" and back["source"] == "qwam bench" and back["rank"] == 32
    assert speed_ratio(1024, 3072, 16, path) == 0.5 and speed_ratio(3072, 14336, 2, path) == 1.2


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_bench_writes_a_speed_table_of_this_gpu(capsys, tmp_path):
    pytest.importorskip("triton")
    from qwam_hf.eval.timing import cold_copies, graph_time_us
    from qwam_hf.plan import card_name

    assert 2 <= cold_copies(6e6) <= 64 and cold_copies(1e12) == 2
    x = torch.randn(16, 1024, device="cuda", dtype=torch.bfloat16)
    ws = [torch.randn(3072, 1024, device="cuda", dtype=torch.bfloat16) for _ in range(3)]
    assert graph_time_us(lambda i: torch.nn.functional.linear(x, ws[i]), 3, rep_ms=5) > 0
    out = tmp_path / "mine.json"
    assert main(["bench", "--shapes", "1024x3072", "--tokens", "16,32", "--speed-table", str(out)]) == 0
    text = capsys.readouterr().out
    assert "CUDA-graph replays over cold weight copies" in text and "wrote the speed table" in text
    table = load_speed_table(out)
    assert table["card"] == card_name(torch.cuda.get_device_name()) and table["device"] == torch.cuda.get_device_name()
    assert sorted((r["k"], r["n"], r["m"]) for r in table["rows"]) == [(1024, 3072, 16), (1024, 3072, 32)]
    for r in table["rows"]:
        assert r["bf16_us"] > 0 and r["layer_us"] > 0 and r["ratio"] == pytest.approx(r["bf16_us"] / r["layer_us"], 1e-3)
    assert not (tmp_path / "mine.json.tmp").exists()
