"""CPU tests of benchmarks/kernels_bench.py's Fig. 5 plan: which layer calls each ``full`` preset's block times."""
from __future__ import annotations

import pytest

from _kernel_cases import kernels_bench_module

pytest.importorskip("qwam_hf.wams")


@pytest.fixture(scope="module")
def kb():
    return kernels_bench_module()


def test_fig5_plan_fastwam_is_the_action_expert_at_its_rows(kb):
    plan = kb.fig5_plan("fastwam")
    calls = plan["calls"]
    assert plan["steps"] == 10 and len(calls) == 300  # 30 action-expert blocks x 10 linears, T = 10
    assert all(c.name.startswith("action_expert.blocks.") for c in calls)
    # the cross-attention keys / values see the 2 context tokens, everything else the 32 action tokens
    assert {c.rows for c in calls if c.name.endswith(("cross_attn.k", "cross_attn.v"))} == {2}
    assert {c.rows for c in calls if not c.name.endswith(("cross_attn.k", "cross_attn.v"))} == {32}
    # the shipped H100 table: every 1024-wide layer is slower quantized, so the planner keeps all of them
    assert plan["keep"] == {c.name for c in calls}
    assert all(plan["bias"].values())


def test_fig5_plan_lingbot_quantizes_only_the_ffn_layers_the_table_finds_faster(kb):
    plan = kb.fig5_plan("lingbot")
    calls = plan["calls"]
    assert plan["steps"] == 50 and len(calls) == 300  # the shared backbone's 30 blocks, 50 action steps
    square = {c.name for c in calls if (c.in_features, c.out_features) == (3072, 3072)}
    assert len(square) == 240 and plan["keep"] == square  # 3072x14336 / 14336x3072 at M = 32: > 1x on the H100


def test_fig5_plan_of_a_tiny_preset_with_a_given_speed_table(kb, tmp_path):
    import json

    table = tmp_path / "speed.json"
    table.write_text(json.dumps({"rows": [{"k": 64, "n": 576, "m": 16, "ratio": 1.2},
                                          {"k": 192, "n": 64, "m": 16, "ratio": 0.8}]}))
    plan = kb.fig5_plan("imagewam", "tiny", speed_table=table)
    calls = plan["calls"]
    assert len(calls) == 12 and {c.rows for c in calls} == {16}
    # measured 192x64 (0.8) kept, 64x576 (1.2) quantized; unmeasured shapes take the row with the nearest K*N:
    # 256x64 (16384) that of 192x64, 64x512, 448x64 and 64x1088 that of 64x576
    assert plan["keep"] == {c.name for c in calls if (c.in_features, c.out_features) in {(192, 64), (256, 64)}}


def test_fig5_plot_is_written_from_the_bench_results(kb, tmp_path):
    pytest.importorskip("matplotlib")
    res = {"device": "test card", "fig5": {
        "fastwam": dict(bf16_ms=17.9, qwam_ms=43.2, planner_ms=17.8, steps=10, paper_speedup_l40s=1.06),
        "lingbot": dict(bf16_ms=200.0, qwam_ms=300.0, planner_ms=190.0, steps=50, paper_speedup_l40s=1.41)}}
    path = tmp_path / "fig5.png"
    kb.plot_fig5(res, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
