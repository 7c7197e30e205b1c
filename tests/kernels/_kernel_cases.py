"""Shared random inputs for the kernel tests (fresh draws per seed, never zeros), and the benchmark module."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from qwam_hf.ops import hadamard_block_size, pack_int4, quantize_groupwise


def activation_case(m, k, dtype, device, variant, seed, r=32):
    """x with outlier channels; variant in {"plain", "rotate", "asp", "svd"}."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    x = torch.randn(m, k, generator=g) * (1 + 20 * (torch.rand(k, generator=g) < 0.01))
    smooth = block = v = None
    deflate = False
    block = 1
    if variant in ("rotate", "asp", "svd"):
        smooth = (torch.rand(k, generator=g) + 0.25).float()
        block = hadamard_block_size(k)
    if variant in ("asp", "svd"):
        v = torch.linalg.qr(torch.randn(k, r, generator=g, dtype=torch.float64))[0].to(torch.float16)
        deflate = variant == "asp"
    to = lambda t: None if t is None else t.to(device)
    return x.to(dtype).to(device), to(smooth), block, to(v), deflate


def gemm_case(m, n, k, device, seed, r=32, bias=True, bias_dtype=torch.bfloat16):
    g = torch.Generator(device="cpu").manual_seed(seed)
    x = torch.randn(m, k, generator=g)
    w = torch.randn(n, k, generator=g) * 0.05
    xc, xs = quantize_groupwise(x)
    wc, ws = quantize_groupwise(w, scale_dtype=torch.float16)
    p = torch.randn(m, r, generator=g) * 3 if r else None
    up = (torch.randn(r, n, generator=g) * 0.05).half() if r else None
    b = torch.randn(n, generator=g).to(bias_dtype) if bias else None
    to = lambda t: None if t is None else t.to(device)
    return to(pack_int4(xc)), to(xs), to(pack_int4(wc)), to(ws.T.contiguous()), to(p), to(up), to(b)


# kernel 2's K order inside each 32-byte block (_triton.gemm._kperm): element i goes to position _KPERM[i]
_KPERM = [16 * ((i >> 2) & 1) + 8 * ((i >> 1) & 1) + 2 * (i >> 3) + (i & 1) for i in range(32)]


def xhat_planes(codes, xs, e2, kperm):
    """Kernel 2's ready activation operand for these codes ([M, K] int), scales ([M, G]) and per-token 2^e ([M]):
    ``fp16(code · sx / 2^e)`` as ``[2, M, 32·blocks]``, plane 0 the low nibbles (group 2j) of packed block j, plane 1
    the high ones, each block in the dot's K order when ``kperm``."""
    v = (codes.float() * (xs / e2[:, None]).repeat_interleave(32, 1)).half()
    m, k = v.shape
    nb = -(-k // 64)
    v = torch.nn.functional.pad(v, (0, nb * 64 - k)).view(m, nb, 2, 32)
    if kperm:
        v = v[..., torch.argsort(torch.tensor(_KPERM)).to(v.device)]
    return v.permute(2, 0, 1, 3).reshape(2, m, nb * 32)


def benchmark_module(name: str):
    """``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not a package)."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_for_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def kernels_bench_module():
    """benchmarks/kernels_bench.py as a module (the tuner, the Fig. 5 plan)."""
    return benchmark_module("kernels_bench")


def kernels_candidates_module():
    """benchmarks/kernels_candidates.py as a module (the tuner's candidate lists)."""
    return benchmark_module("kernels_candidates")
