"""benchmarks/materialize_bound.py: the byte floor of the many-token (materialize) design against measured bf16."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("materialize_bound", REPO / "benchmarks" / "materialize_bound.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bound_of_one_row_by_hand():
    mb = _module()
    row = dict(k=3072, n=12288, m=8192, bf16_us=876.3, layer_us=1138.7, layer_x=0.7696)
    got = mb.bound_row(row, copy_tbps=3.0, rank=32)
    act = 8192 * 3072 * 2 + 8192 * 3104 * 2  # x read, x̂ (K + r columns, bf16) written
    weight = 12288 * 3072 // 2 + 12288 * 96 * 2 + 12288 * 3104 * 2  # codes + fp16 scales read, ŵ written
    assert (got["activation_bytes"], got["weight_bytes"]) == (act, weight) == (101_187_584, 97_517_568)
    passes = (act + weight) / 3.0e12 * 1e6
    assert got["passes_floor_us"] == pytest.approx(passes, abs=0.01) == pytest.approx(66.24, abs=0.01)
    assert got["layer_floor_us"] == pytest.approx(876.3 * 3104 / 3072 + passes, abs=0.01)
    assert got["best_ratio"] == pytest.approx(0.9208, abs=1e-4)


def test_committed_h100_bound_is_the_scripts_output(tmp_path, capsys):
    """The shipped numbers (docs/kernels_design.md, "The materialize design's floor") come from the script run on
    the committed H100 bench."""
    mb = _module()
    out = tmp_path / "bound.json"
    assert mb.main([str(REPO / "benchmarks/results/kernels_h100_big_20261225.json"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| 4096×1024 | 8192 | 90.2 | 342.3 | 0.26× | 48.5 | 0.65× |" in text
    rows = json.loads(out.read_text())["rows"]
    shipped = json.loads((REPO / "benchmarks/results/materialize_bound_h100_20261225.json").read_text())["rows"]
    assert rows == shipped and len(rows) == 16
    # at 1024 tokens no shape can reach 0.9x (the weights' bf16 copy is written every call); at 8192 two can
    assert max(r["best_ratio"] for r in rows if r["m"] == 1024) < 0.75
    assert sorted((r["k"], r["n"]) for r in rows if r["m"] == 8192 and r["best_ratio"] >= 0.9) == [(3072, 12288),
                                                                                                    (3072, 14336)]


def test_refuses_what_is_not_bench_results(tmp_path, capsys):
    mb = _module()
    assert mb.main([str(REPO / "kernels" / "speed_h100.json")]) == 2
    assert "row 0 has no 'layer_x'" in capsys.readouterr().err
    (tmp_path / "x.json").write_text("{}")
    assert mb.main([str(tmp_path / "x.json")]) == 2
    assert "not a kernels_bench.py results file: no 'rows'" in capsys.readouterr().err
    assert mb.main([str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err
    assert mb.main([str(REPO / "benchmarks/results/kernels_h100_big_20261225.json"), "--ms", "5"]) == 2
    assert "no rows at M in 5" in capsys.readouterr().err
