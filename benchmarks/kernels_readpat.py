"""Kernel 2's weight reads alone: how fast its per-program read pattern streams a layer's packed weights, with no
dequantize, no tensor-core dot and no split-K round -- the memory floor of the shipped launch, against the copy
bandwidth measured in the same run.

A Triton kernel loads and sums the packed weights ``[N, K/2]`` (uint8) the way kernel 2's programs do: a tile of
``block_n`` rows x ``32 · blocks_per_iter`` bytes per K step, ``steps`` steps per program, ``split`` programs along
K, Triton's pipeliner at ``num_stages`` (the shipped table's M = 16 entry of the shape), and the same bytes in other
patterns: laid out tile by tile (every program's steps contiguous, as a repacked weight format would be), one more
stage, twice the bytes per row and step, and the empty grid. Each time is a median of CUDA-graph replays over cold
weight copies (``qwam_hf.eval.timing``), like ``kernels_bench.py``. Results in docs/kernels_log.md (2026-12-24: 67 %
of the copy bandwidth for the shipped 3072x12288 pattern on an H100, 72 % tile-contiguous).

    python benchmarks/kernels_readpat.py --shape 3072x12288        # K x N, as in kernels_bench.py
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

import torch
import triton
import triton.language as tl

ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("qwam_hf") is None:  # not installed: from the checkout (as kernels_bench.py does)
    sys.path.append(str(ROOT))


@triton.jit
def read_tiles_kernel(w_ptr, out_ptr, stride, NSPLIT, STEPS: tl.constexpr, BN: tl.constexpr, BW: tl.constexpr,
                      CONTIG: tl.constexpr, STAGES: tl.constexpr, EMPTY: tl.constexpr):
    """Program (n tile, split): the sum of its ``STEPS`` tiles of ``BN`` rows x ``BW`` bytes, stored at
    ``out[pid · NSPLIT + split]``. ``CONTIG``: each program's tiles are one contiguous run (tile-major layout)."""
    pid = tl.program_id(0)
    s = tl.program_id(1)
    r = tl.arange(0, BN)
    c = tl.arange(0, BW)
    if CONTIG:
        base = w_ptr + (pid * NSPLIT + s).to(tl.int64) * (STEPS * BN * BW) + r[:, None] * BW + c[None, :]
        step = BN * BW
    else:
        base = w_ptr + (pid * BN + r).to(tl.int64)[:, None] * stride + s * (STEPS * BW) + c[None, :]
        step = BW
    acc = tl.zeros((BN, BW), tl.int32)
    if not EMPTY:
        for it in tl.range(0, STEPS, num_stages=STAGES):
            acc += tl.load(base + it * step).to(tl.int32)
    tl.store(out_ptr + pid * NSPLIT + s, tl.sum(tl.sum(acc, 1), 0))


def read_cases(k: int, n: int) -> list[dict]:
    """The patterns timed for a K x N layer, from the shipped table's M = 16 entry (dequant mode): each reads the
    whole ``[n, k/2]`` once (``bn · bw · steps · split == k/2`` bytes per ``bn`` rows)."""
    from qwam_hf._kernels import _gemm, _tuning

    cfg = _tuning.default_table().gemm_config(16, n, k)
    if cfg.mode != "dequant":
        cfg = _tuning.heuristic_gemm_config(16, n, k)
    nblk = k // 64
    split, bps = _gemm._k_split(nblk, cfg, math.ceil(n / cfg.block_n))
    bw, steps = 32 * cfg.blocks_per_iter, bps // cfg.blocks_per_iter
    if n % cfg.block_n or split * bps != nblk:
        raise SystemExit(f"{k}x{n}: the shipped tile ({cfg.block_n} rows, split {split} x {bps} blocks) does not "
                         "divide the layer; pick a shape whose K is a multiple of 64 per split and N of the tile")
    base = dict(bn=cfg.block_n, bw=bw, steps=steps, split=split, stages=cfg.num_stages, contig=False, empty=False)
    cases = [dict(base, name="kernel 2's pattern (shipped M = 16 entry)"),
             dict(base, name="  the same bytes tile-contiguous", contig=True),
             dict(base, name="  one more stage", stages=cfg.num_stages + 1)]
    if steps % 2 == 0:
        cases.append(dict(base, name="  twice the bytes per row and step", bw=2 * bw, steps=steps // 2))
    cases.append(dict(base, name="  whole K per program (split 1)", steps=steps * split, split=1))
    cases.append(dict(base, name="empty grid (launch + store)", empty=True))
    for c in cases:
        assert c["bw"] * c["steps"] * c["split"] == k // 2, c
    return cases


def launch(case: dict, w: torch.Tensor, out: torch.Tensor) -> None:
    n, kb = w.shape
    read_tiles_kernel[(n // case["bn"], case["split"])](
        w, out, kb, case["split"], case["steps"], case["bn"], case["bw"], case["contig"], case["stages"],
        case["empty"], num_warps=4)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", default="3072x12288", help="K x N of the layer")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU")
    from kernels_bench import copy_bandwidth  # the same 1 GiB copy as the layer bench (benchmarks/ is on sys.path)
    from qwam_hf.eval.timing import cold_copies, device_info, graph_time_us

    k, n = (int(v) for v in args.shape.lower().split("x"))
    cases = read_cases(k, n)
    nbytes = n * k // 2
    copies = cold_copies(nbytes)
    ws = [torch.randint(0, 256, (n, k // 2), dtype=torch.uint8, device="cuda") for _ in range(copies)]
    out = torch.empty(n * 64, dtype=torch.int32, device="cuda")
    copy_tbps = copy_bandwidth() / 1e12
    res = dict(**device_info(), command="python benchmarks/kernels_readpat.py " + " ".join(
        argv if argv is not None else sys.argv[1:]), k=k, n=n, bytes=nbytes, copy_tbps=copy_tbps, rows=[])
    print(f"{res['device']}: copy {copy_tbps:.2f} TB/s; {k}x{n} packed weights {nbytes / 1e6:.1f} MB, "
          f"floor {nbytes / copy_tbps / 1e6:.2f} µs at the copy bandwidth")
    print("| pattern | programs | rows x bytes x steps, stages | µs | TB/s | % of copy |\n|---|---|---|---:|---:|---:|")
    for c in cases:
        us = graph_time_us(lambda i, c=c: launch(c, ws[i], out), copies, min_calls=32, rep_ms=40)
        tbps = nbytes / (us * 1e-6) / 1e12
        res["rows"].append(dict(c, us=us, tbps=tbps))
        print(f"| {c['name']} | {n // c['bn']}x{c['split']} | {c['bn']} x {c['bw']} x {c['steps']}, {c['stages']} | "
              f"{us:.2f} | {tbps:.2f} | {100 * tbps / copy_tbps:.0f}% |")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"kernels_readpat_{res['card']}_{k}x{n}.json"
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
