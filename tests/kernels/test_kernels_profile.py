"""``benchmarks/kernels_profile.py --dry-run``: every row group of the GPU profile on tiny shapes in Triton's CPU
interpreter with the stub timer (skipped when Triton is not installed)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton")

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "kernels_profile.py"
COLUMNS = {"kernel", "k", "n", "m", "variant", "part", "graph_us", "eager_us", "launches", "compiled", "note"}


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    out = tmp_path_factory.mktemp("profile")
    env = dict(os.environ, TRITON_INTERPRET="1", OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--deadline", "280", "--out", str(out)], env=env,
                         cwd=str(ROOT), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    data = json.loads((out / "kernels_profile_cpu.json").read_text())
    return data, (out / "kernels_profile_cpu.md").read_text()


def test_dry_run_rows_and_columns(profile):
    data, _ = profile
    assert data["dry_run"] is True and data["card"] == "cpu" and not data["skipped"]
    rows = data["rows"]
    assert rows and all(COLUMNS <= set(r) for r in rows)
    errors = [(r["variant"], r.get("error")) for r in rows if r.get("error") or r["kernel"] == "error"]
    assert not errors, errors
    assert all(r["graph_us"] > 0 and r["eager_us"] > 0 for r in rows)
    kinds = {r["kernel"] for r in rows}
    assert kinds == {"floor", "k1", "k2"}
    variants = {r["variant"] for r in rows}
    for v in ("empty Triton kernel, 1 program", "cuBLAS bf16 F.linear (+bias)", "Q layer (k1 + k2, API, tuned)",
              "Triton read of k2 bytes (cold)", "Triton copy of k2 bytes (cold, r+w)",
              "p-partial launch alone", "main launch alone", "main: no Hadamard (A=1, same tiles)",
              "main: no smoothing (HAS_SMOOTH=0)", "main: no deflation (DEFLATE=0)",
              "main: no branch (HAS_P=0, DEFLATE=0)", "main: bare load+INT4+pack (A=1, no s, no p)",
              "tuned, no branch", "tuned, no bias", "tuned, no branch, no bias", "exact heuristic",
              "Q layer (k1 transposed + k2 fp8 triton, opt-in)", "fp8: e4m3 workspaces + Triton fp8 GEMM"):
        assert any(x.startswith(v) for x in variants), v
    assert any("[diagnostic]" in v and "NCA=" in v for v in variants)
    assert any("K iterations [diagnostic]" in v for v in variants)
    assert any("no split-K reduction" in v for v in variants)
    assert any("split_k=" in v for v in variants) and any("blocks_per_iter=" in v for v in variants)
    assert any(v.startswith("fast bm=16") for v in variants) and any(v.startswith("exact mode") for v in variants)
    # both kernel-1 paths ran: p inside the main launch (K = one block) and the separate p launch
    k1_launches = {tuple(L["kernel"] for L in r["launches"]) for r in rows if r["kernel"] == "k1" and "full" in r["part"]}
    assert ("quant_fast_kernel",) in k1_launches and ("quant_p_partial_kernel", "quant_fast_kernel") in k1_launches
    # the diagnostic replays really ran with their overrides
    nca = [r for r in rows if "NCA=2" in r["variant"]]
    assert nca and nca[0]["launches"][0]["NCA"] == 2
    k2 = [r for r in rows if r["kernel"] == "k2" and r["part"] == "full"]
    assert k2 and all("bytes" in r and r["tbps"] > 0 and r["launches"][0]["kernel"].startswith("w4a4") for r in k2)


def test_dry_run_markdown_has_one_table_per_kernel(profile):
    _, md = profile
    for title in ("## Floors", "## Kernel 1 (activation path)", "## Kernel 2 (packed W4A4 GEMM)"):
        assert title in md
    assert "DRY RUN" in md and sum(line.startswith("|---") for line in md.splitlines()) == 3
