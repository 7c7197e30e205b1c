"""``benchmarks/kernels_ncu.py --summarize`` on an excerpt of a real Nsight Compute raw page (H200, 2026-12-24):
launches matched to their case and part by the markers, counters in base units, the per-case sums."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from _kernel_cases import benchmark_module

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "kernels_ncu.py"
EXCERPT = Path(__file__).with_name("data") / "ncu_raw_excerpt.csv"


def _module():
    return benchmark_module("kernels_ncu")


def test_summary_of_a_real_report(tmp_path):
    manifest = tmp_path / "driver.log"
    manifest.write_text('==PROF== Connected\n{"cases": [{"case": 1, "k": 3072, "n": 12288, "m": 16}, '
                        '{"case": 2, "k": 3072, "n": 12288, "m": 64}]}\n==PROF== Disconnected\n')
    res = subprocess.run([sys.executable, str(SCRIPT), "--summarize", str(EXCERPT), "--cases", str(manifest),
                          "--out", str(tmp_path), "--name", "t"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads((tmp_path / "kernels_ncu_t.json").read_text())
    rows = data["launches"]
    # case 1: the legacy markers (no part): bf16 up to the first quant_ kernel; case 2: the part markers
    assert [(r["case"], r["part"], r["kernel"][:14]) for r in rows] == [
        (1, "bf16", "nvjet_sm90_tst"), (1, "w4a4", "quant_p_partia"), (1, "w4a4", "quant_fast_ker"),
        (1, "w4a4", "w4a4_dq_gemm_k"), (2, "bf16", "nvjet_sm90_tst"), (2, "w4a4", "quant_fast_ker")]
    gemm = rows[3]
    assert gemm["time_ns"] == 15584 and gemm["dram_read_bytes"] == 22174464  # base units, "15,584" as written
    assert gemm["registers"] == 128 and gemm["grid"] == "(96, 4, 1)"
    assert gemm["dram_tbps"] == pytest.approx((gemm["dram_read_bytes"] + gemm["dram_write_bytes"]) / gemm["time_ns"] / 1e3)
    assert gemm["dram_pct"] == pytest.approx(gemm["dram_read_pct"] + gemm["dram_write_pct"])
    # the floors at the clocks it ran at: 4 issues per SM per cycle, the peak DRAM bytes per cycle
    assert gemm["issue_floor_us"] == pytest.approx(gemm["warp_instructions"] / (4 * gemm["sms"] * gemm["sm_hz"]) * 1e6)
    bw = gemm["dram_peak_bytes_per_cycle"] * gemm["dram_hz"]
    assert gemm["bytes_floor_us"] == pytest.approx((gemm["dram_read_bytes"] + gemm["dram_write_bytes"]) / bw * 1e6)
    assert gemm["bound"] == "issue" and gemm["of_floor"] == pytest.approx(gemm["issue_floor_us"] / 15.584)
    assert rows[0]["bound"] == "bytes"  # cuBLAS bf16 at M = 16 streams its weights
    assert 0 < len(gemm["stalls"]) <= 5 and list(gemm["stalls"].values()) == sorted(gemm["stalls"].values(), reverse=True)
    assert all(c.startswith("smsp__average_warps_issue_stalled_") for c in data["stall_columns"])
    md = (tmp_path / "kernels_ncu_t.md").read_text()
    assert "| 3072x12288 M=16 | 23.87 | 26.24 (3) | 0.91x |" in md


def test_reports_not_from_the_driver_are_refused(tmp_path):
    kn = _module()
    bad = tmp_path / "details.csv"
    bad.write_text('"ID","Section Name","Metric Name"\n"0","SpeedOfLight","Duration"\n')
    with pytest.raises(ValueError, match="not the raw page"):
        kn.read_raw_csv(bad)
    lines = EXCERPT.read_text().splitlines()
    no_marker = tmp_path / "no_marker.csv"
    no_marker.write_text("\n".join(lines[:3] + lines[4:]) + "\n")  # the first marker dropped
    with pytest.raises(ValueError, match="comes before any ncu_case_marker"):
        kn.summarize(kn.read_raw_csv(no_marker))
