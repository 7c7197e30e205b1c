"""What kernel 2's opt-in fp8 mode costs in fidelity, on the CPU (no GPU): output SQNR of one W4A4 + ASP layer
against the unquantized product, with the reference arithmetic (fp32), with the bf16 workspaces of the
materialize mode, and with the e4m3 workspaces of the fp8 mode (their pure-torch twin,
``qwam_hf._kernels._fp8.fp8_gemm_reference``, which the GPU tests hold the kernel to bit for bit).

Random layers: weights N(0, 0.02²), inputs N(0, 1) with 1 % of the channels 6x larger, a random orthonormal rank-32
ASP basis, the block Hadamard of the layer's width.

    python benchmarks/fp8_sqnr.py [--tokens 512]
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from qwam_hf.ops import (block_hadamard, dequantize_groupwise, hadamard_block_size, pack_int4, quantize_groupwise,
                         reference, unpack_int4)

ROOT = Path(__file__).resolve().parents[1]
SHAPES = [(3072, 3072), (1024, 4096), (3072, 12288), (14336, 1024)]  # (K, N)


def sqnr_db(ref: torch.Tensor, y: torch.Tensor) -> float:
    return 10 * math.log10((ref.double().norm() ** 2 / (y.double() - ref.double()).norm() ** 2).item())


def run(k: int, n: int, m: int, rank: int = 32, seed: int = 0) -> dict:
    from qwam_hf._kernels import _fp8

    g = torch.Generator().manual_seed(seed)
    x = torch.randn(m, k, generator=g) * (1 + 5 * (torch.rand(k, generator=g) < 0.01))
    w = torch.randn(n, k, generator=g) * 0.02
    v = torch.linalg.qr(torch.randn(k, rank, generator=g))[0]
    block = hadamard_block_size(k)
    wr = block_hadamard(w, block)
    up = (wr @ v).T.contiguous()  # V^T W~, (r, N)
    codes, sc = quantize_groupwise(wr - (wr @ v) @ v.T, scale_dtype=torch.float16)
    wp, ws = pack_int4(codes), sc.T.contiguous()
    xp, xs, p = reference.quantize_activation(x, None, block, v, True)
    y_true = x @ w.T
    y_ref = reference.w4a4_gemm(xp, xs, wp, ws, p, up, None, torch.float32)
    xq = dequantize_groupwise(unpack_int4(xp, k), xs, 32).bfloat16().float()
    wq = dequantize_groupwise(unpack_int4(wp, k), ws.float().T, 32).bfloat16().float()
    y_bf16 = xq @ wq.T + p.bfloat16().float() @ up.bfloat16().float()  # the materialize mode's workspaces
    y_fp8 = _fp8.fp8_gemm_reference(xp, xs, wp, ws, p, up.half(), None, torch.float64)
    return dict(k=k, n=n, m=m, rank=rank, w4a4_db=sqnr_db(y_true, y_ref), materialize_bf16_db=sqnr_db(y_true, y_bf16),
                fp8_db=sqnr_db(y_true, y_fp8), fp8_vs_reference_db=sqnr_db(y_ref, y_fp8))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tokens", type=int, default=512)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fp8_sqnr.json"))
    args = ap.parse_args(argv)
    rows = [run(k, n, args.tokens) for k, n in SHAPES]
    print("| K×N | W4A4 (reference) dB | bf16 workspaces dB | fp8 workspaces dB | fp8 vs reference dB |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['k']}×{r['n']} | {r['w4a4_db']:.2f} | {r['materialize_bf16_db']:.2f} | {r['fp8_db']:.2f} | "
              f"{r['fp8_vs_reference_db']:.1f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(command="python benchmarks/fp8_sqnr.py " + " ".join(argv or []),
                                              device="cpu (float emulation)", rows=rows), indent=1) + "\n")


if __name__ == "__main__":
    main()
