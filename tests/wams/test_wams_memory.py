"""Full presets on the meta device reproduce the upstream counts and the paper's Table 1 memory column."""

import pytest

import qwam_hf.wams as W
from qwam_hf.wams.memory import PAPER_BF16_GB, implied_paper_split


@pytest.fixture(scope="module")
def reports():
    return {r["family"]: r for r in W.memory_table()}


@pytest.mark.parametrize("family", ["fastwam", "imagewam", "lingbot"])
def test_full_preset_is_never_allocated(family):
    model = W.from_preset(family, "full")
    assert all(p.is_meta for p in model.parameters())
    assert model.config.hidden_dim == 3072 and model.config.attention_head_dim == 128


def test_fastwam_counts(reports):
    r = reports["fastwam"]
    assert r["num_block_linears"] == 600
    assert r["expert_linears"] == {"video": 300, "action": 300}
    assert r["block_weights"] == 5_913_968_640  # 5.91 B
    assert r["expert_share"]["action"] == pytest.approx(0.17, abs=0.005)
    assert abs(r["rel_diff"]) < 0.01  # 11.83 GB vs 11.85 GB


def test_lingbot_counts(reports):
    r = reports["lingbot"]
    assert r["num_block_linears"] == 300
    assert r["block_weights"] == 4_907_335_680  # 4.91 B
    # Blocks alone are 3.4 % under Table 1; the paper's figure also holds the two condition embedders.
    assert -0.04 < r["rel_diff"] < -0.03
    assert r["with_condition_embedders_gb"] / PAPER_BF16_GB["lingbot"] - 1 == pytest.approx(0.0, abs=0.005)


def test_imagewam_counts(reports):
    r = reports["imagewam"]
    # 5 double blocks x 8 + 20 single x 2 (editing expert), 5 x 4 + 20 x 2 (action expert)
    assert r["expert_linears"] == {"video": 80, "action": 60}
    assert r["expert_weights"]["video"] == 3_680_501_760  # FLUX.2-klein-4B blocks
    assert -0.06 < r["rel_diff"] < -0.05  # blocks alone: 8.62 GB vs 9.11 GB
    assert r["all_linear_gb"] / PAPER_BF16_GB["imagewam"] - 1 == pytest.approx(0.0, abs=0.01)


@pytest.mark.parametrize("family, ours_key", [("fastwam", "block_weights"), ("lingbot", "block_weights")])
def test_table1_rows_imply_our_quantized_set(family, ours_key, reports):
    """Solving the bf16 and W4A4 rows of Table 1 with the BPW gives the quantized weight count: our blocks."""
    q, e = implied_paper_split(family)
    assert q / reports[family][ours_key] - 1 == pytest.approx(0.0, abs=0.002)
    assert e > 0


def test_format_table_mentions_all(reports):
    text = W.format_memory_table(list(reports.values()))
    for fam, gb in PAPER_BF16_GB.items():
        assert fam in text and f"{gb:.2f}" in text


def test_report_on_allocated_tiny():
    r = W.block_memory_report(W.from_preset("fastwam", "tiny"))
    assert r["bf16_bytes"] == 2 * r["block_weights"]
    assert r["num_block_linears"] == 80
    assert sum(r["expert_weights"].values()) == r["block_weights"]
    assert r["num_params"] == sum(p.numel() for p in W.from_preset("fastwam", "tiny").parameters())

