"""GPU tests of kernel 2 (``w4a4_gemm``) against the reference arithmetic (qwam_hf.ops.reference), in each mode.

Kernel 2 is exact integer arithmetic per group in ``gemm_mode("exact")``; only its fp32 accumulation order differs
from the reference. Its dequant mode (the default fast path) rounds each dequantized operand once to fp16: its error
is bounded by 2^-10 of ``|x̂|·|ŵ|`` (+ fp16 subnormal spacing for groups far below the token's largest scale;
``_gpu.dequant_tol``). The materialize and fp8 modes have their own bounds, stated in their tests.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch

import qwam_hf._kernels as K
from qwam_hf.ops import reference, unpack_int4

pytestmark = pytest.mark.gpu
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _gpu import dequant_tol, gemm_tol, require_cuda_and_triton  # noqa: E402
from _kernel_cases import gemm_case  # noqa: E402

DEV = require_cuda_and_triton()

GEMM_M = [1, 3, 16, 17, 64, 1000, 8192]
GEMM_NK = [(3072, 1024), (1024, 4096), (3072, 3072), (14336, 3072), (3072, 14336), (160, 96), (1056, 1056)]


@pytest.mark.parametrize("m", GEMM_M)
@pytest.mark.parametrize("n, k", GEMM_NK)
def test_w4a4_gemm_matches_reference(m, n, k):
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048  # keep the float reference's memory and time bounded
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (16, False, torch.float32)]):
        args = gemm_case(m, n, k, DEV, seed=7 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        tol = 4e-6 * gemm_tol(*args, k) + 1e-30
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.gemm_mode("exact"):
            got = K.w4a4_gemm(*args, out_dtype, out=out)
        assert got.data_ptr() == out.data_ptr()
        assert not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        if out_dtype == torch.float32:
            err = (got - ref32).abs()
            assert (err <= tol).all(), f"max err/tol {(err / tol).max().item():.3g}"
        else:
            ulp = ref32.abs() * (2.0 ** -7 if out_dtype == torch.bfloat16 else 2.0 ** -10)
            err = (got.float() - ref32).abs()
            assert (err <= tol + ulp).all(), f"max err {(err - tol - ulp).max().item():.3g}"


@pytest.mark.parametrize("split_k", [1, 2, 7])
def test_w4a4_gemm_split_k_is_deterministic(split_k):
    args = gemm_case(33, 3072, 3072, DEV, seed=split_k)
    cfg = K.GemmConfig(block_n=64, block_m=64, split_k=split_k)
    a = K.w4a4_gemm(*args, torch.float32, config=cfg)
    b = K.w4a4_gemm(*args, torch.float32, config=cfg)
    assert torch.equal(a, b)
    ref = reference.w4a4_gemm(*args, torch.float32)
    assert ((a - ref).abs() <= 4e-6 * gemm_tol(*args, 3072)).all()


DQ_NK = [(3072, 1024), (1024, 4096), (3072, 3072), (12288, 3072), (3072, 14336), (160, 96), (1056, 1056), (200, 352)]


@pytest.mark.parametrize("m", [1, 3, 16, 17, 64, 1000])
@pytest.mark.parametrize("n, k", DQ_NK)
def test_w4a4_gemm_dequant_mode_matches_reference(m, n, k):
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (16, True, torch.float32)]):
        args = gemm_case(m, n, k, DEV, seed=11 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        tol = dequant_tol(*args, k)
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.gemm_mode("dequant"):
            got = K.w4a4_gemm(*args, out_dtype, out=out)
        assert got.data_ptr() == out.data_ptr()
        assert not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        ulp = 0 if out_dtype == torch.float32 else ref32.abs() * (2.0 ** -7 if out_dtype == torch.bfloat16 else 2.0 ** -10)
        err = (got.float() - ref32).abs()
        assert (err <= tol + ulp).all(), f"max err/tol {(err / (tol + ulp)).max().item():.3g}"


@pytest.mark.parametrize("m", [1, 17, 1000, 8192])
@pytest.mark.parametrize("n, k", [(3072, 1024), (12288, 3072), (1056, 1056), (200, 352)])
def test_w4a4_gemm_materialize_mode_matches_reference(m, n, k):
    """mode="materialize": bf16 workspaces (one rounding each, <= 2^-8) + one cuBLAS GEMM, branch as K columns."""
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048  # keep the float reference bounded
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (5, True, torch.float16)]):
        args = gemm_case(m, n, k, DEV, seed=13 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        bound = gemm_tol(*args, k)  # Σ|x||w| + Σ|p||u| + |b|
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        got = K.w4a4_gemm(*args, out_dtype, config=K.GemmConfig(mode="materialize"), out=out)
        assert got.data_ptr() == out.data_ptr() and not torch.isnan(got).any()
        ulp = ref32.abs() * (2.0 ** -8 if out_dtype == torch.bfloat16 else 2.0 ** -11)
        err = (got.float() - ref32).abs()
        assert (err <= (2.0 ** -7 + 1e-5) * bound + ulp + 1e-6).all(), f"max err/bound {(err / bound).max().item():.3g}"
    with K.gemm_mode("materialize"):  # the mode switch, and fp32 outputs (-> the dequant path)
        got = K.w4a4_gemm(*args, torch.float32)
    assert ((got - reference.w4a4_gemm(*args, torch.float32)).abs() <= dequant_tol(*args, k)).all()


@pytest.mark.parametrize("rows, k, r, kw", [(8192, 3072, 32, 3104), (3072, 1024, 32, 1056), (17, 352, 5, 360),
                                             (200, 1056, 8, 1064)])
def test_materialize_workspace_tail_is_the_torch_copy(rows, k, r, kw):
    """dequant_rows_kernel's branch columns (p / Uᵀ, strided like Uᵀ) and zero padding, written in the dequantize
    launch, are bit for bit what the dequantize + torch copy_ / zero_ they replace wrote."""
    from qwam_hf._kernels import _gemm
    from qwam_hf.ops import pack_int4, quantize_groupwise

    g = torch.Generator().manual_seed(rows + k + r)
    codes, sc = quantize_groupwise(torch.randn(rows, k, generator=g).to(DEV), scale_dtype=torch.float16)
    q = pack_int4(codes)
    for tail in ((torch.randn(rows, r, generator=g) * 3).to(DEV),  # p: fp32 [rows, r]
                 (torch.randn(r, rows, generator=g) * 0.02).half().to(DEV).t()):  # Uᵀ: fp16, strided
        want = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16, device=DEV)
        _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), want, k)
        want[:, k:k + r].copy_(tail)
        want[:, k + r:].zero_()
        got = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16, device=DEV)
        _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), got, k, kw=kw, tail=tail)
        assert torch.equal(got.view(torch.int16), want.view(torch.int16))


FP8_CONFIGS = [None, dict(block_m=64, block_n=128, blocks_per_iter=1, num_warps=4, num_stages=4),
               dict(block_m=128, block_n=256, blocks_per_iter=2, num_warps=8, num_stages=3)]


@pytest.mark.parametrize("m", [1, 17, 1000, 8192])
@pytest.mark.parametrize("n, k", [(3072, 1024), (12288, 3072), (1056, 1056), (200, 352)])
@pytest.mark.parametrize("cfg", range(len(FP8_CONFIGS)))
@pytest.mark.parametrize("backend", ["auto", "triton"])
def test_w4a4_gemm_fp8_mode_matches_reference(m, n, k, cfg, backend):
    """mode="fp8": e4m3 workspaces bit-identical to their torch twin (scales over 6 decades: subnormals included),
    the GEMM equal to a float64 product of them up to the fp8 tensor core's accumulation (cuBLAS: also the bf16
    branch and a second bf16 rounding), and the documented bound against the W4A4 reference; outputs poisoned
    first. ``backend="auto"`` takes cuBLAS for the bf16 outputs with N % 16 == 0 (sm_90), Triton otherwise."""
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048
    config = K.GemmConfig(mode="fp8", **FP8_CONFIGS[cfg]) if FP8_CONFIGS[cfg] else None
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (5, True, torch.float32)]):
        args = list(gemm_case(m, n, k, DEV, seed=17 * m + n + k + i, r=r, bias=bias))
        args[1] = args[1] * torch.logspace(-3, 3, k // 32, device=DEV)[None, :]  # activation scales over 6 decades
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        bound = gemm_tol(*args, k)
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.fp8_backend(backend):
            used = K._fp8._backend_for(DEV, out_dtype, n)
            if config is None:
                with K.gemm_mode("fp8"):  # the mode switch: the heuristic's fp8 tiles
                    got = K.w4a4_gemm(*args, out_dtype, out=out)
            else:
                got = K.w4a4_gemm(*args, out_dtype, config=config, out=out)
        assert used == ("triton" if backend == "triton" or out_dtype != torch.bfloat16 or n % 16 else "cublas")
        assert got.data_ptr() == out.data_ptr() and not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        kw = -(-k // 128) * 128
        bufs = K._runtime._Workspace.get(DEV).buffers
        xa, sx = K._fp8.fp8_operand_reference(args[0], args[1])
        wa, sw = K._fp8.fp8_operand_reference(args[2], args[3].t())
        assert torch.equal(bufs["fp8_x"][: m * kw].view(m, kw)[:, :k].float(), xa)
        assert torch.equal(bufs["fp8_w"][: n * kw].view(n, kw)[:, :k].float(), wa)
        twin = K._fp8.fp8_gemm_reference(*args, torch.float64)
        ulp = {torch.bfloat16: 2.0 ** -8, torch.float16: 2.0 ** -11, torch.float32: 0.0}[out_dtype]
        extra = 0.0
        if used == "cublas":  # the branch from bf16 operands and a second rounding of the output
            extra = ulp * twin.abs() + (2.0 ** -7 * (args[4].double().abs() @ args[5].double().abs()) if r else 0.0)
        err = (got.double() - twin).abs()
        tol = 2.0 ** -10 * bound + ulp * twin.abs() + extra + 1e-6
        assert (err <= tol).all(), f"{used} vs twin: {(err / tol).max().item():.3g}"
        xq = unpack_int4(args[0], k).float() * args[1].repeat_interleave(32, 1)
        wq = unpack_int4(args[2], k).float() * args[3].float().T.repeat_interleave(32, 1)
        sub = 2.0 ** -10 * (sx[:, None] * wq.abs().sum(1)[None, :] + xq.abs().sum(1)[:, None] * sw[None, :])
        err = (got.float() - ref32).abs()
        tol = (2.0 ** -3 + 2.0 ** -8 + 2.0 ** -10) * bound + sub + (2 if used == "cublas" else 1) * ulp * ref32.abs() + 1e-6
        assert (err <= tol).all(), f"{used} vs reference: max err/bound {(err / bound).max().item():.3g}"


DQ_CONFIGS = [
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4, kperm=True),
    dict(block_n=256, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=4, kperm=True),
    dict(block_n=64, block_m=16, split_k=8, blocks_per_iter=2, num_warps=4, num_stages=4),
    dict(block_n=256, block_m=16, split_k=3, blocks_per_iter=4, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4),
    dict(block_n=128, block_m=32, split_k=2, blocks_per_iter=8, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=64, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=128, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=256, block_m=128, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=64, block_m=16, split_k=1, blocks_per_iter=1, num_warps=2, num_stages=4),
    dict(block_n=128, block_m=16, split_k=5, blocks_per_iter=2, num_warps=2, num_stages=4),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=4, max_registers=128),
    dict(block_n=128, block_m=32, split_k=3, blocks_per_iter=2, num_warps=2, num_stages=3, kperm=False),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4, online_scale=True),
    dict(block_n=128, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3, online_scale=True),
    dict(block_n=64, block_m=16, split_k=1, blocks_per_iter=1, num_warps=2, num_stages=4, online_scale=True),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=4, act_prepass=True),
    dict(block_n=128, block_m=32, split_k=3, blocks_per_iter=2, num_warps=2, num_stages=3, kperm=False,
         act_prepass=True),
    dict(block_n=128, block_m=64, split_k=1, blocks_per_iter=4, num_warps=8, num_stages=3, act_prepass=True),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=3, act_prepass=True,
         max_registers=128),
    dict(block_n=128, block_m=32, split_k=5, blocks_per_iter=2, num_warps=4, num_stages=3, act_prepass=True,
         max_registers=168),
    # the 129-1024-token candidates (kernels_candidates.mid_m_candidates): large tiles with x̂ ready
    dict(block_n=128, block_m=128, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=2, act_prepass=True),
    dict(block_n=256, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3, act_prepass=True),
]


@pytest.mark.parametrize("cap", [0, 128])
@pytest.mark.parametrize("kperm, warps", [(True, 4), (False, 2)])
@pytest.mark.parametrize("m, n, k", [(3, 3072, 3072), (17, 1000, 4128), (64, 1024, 1024)])
def test_w4a4_gemm_act_prepass_bit_identical(kperm, warps, m, n, k, cap):
    """x̂ dequantized by a first launch: the same values and dot order as the fused loop, so the same bits; a
    register cap (``max_registers``, the tuner's candidates) changes only the machine code."""
    args = gemm_case(m, n, k, DEV, seed=3 * m + k, r=32, bias=True)
    base = dict(mode="dequant", block_n=128, block_m=16 if m <= 16 else 32, split_k=3, blocks_per_iter=2,
                num_warps=warps, num_stages=4, kperm=kperm)
    fused = K.w4a4_gemm(*args, torch.float16, config=K.GemmConfig(**base))
    out = torch.full_like(fused, float("nan"))
    got = K.w4a4_gemm(*args, torch.float16, config=K.GemmConfig(**base, act_prepass=True, max_registers=cap), out=out)
    assert torch.equal(got, fused)


@pytest.mark.parametrize("m, n, k, cfg", [
    (16, 12288, 3072, dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=3,
                           act_prepass=True, pdl=True)),  # the shipped entry at M = 16
    (17, 1000, 4128, dict(block_n=128, block_m=32, split_k=3, blocks_per_iter=2, num_warps=4, num_stages=4)),
    (64, 3072, 14336, dict(block_n=128, block_m=32, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=3,
                           act_prepass=True)),
    (1, 200, 352, dict(block_n=64, block_m=16, split_k=2, blocks_per_iter=4, num_warps=2, num_stages=2)),
    (300, 1000, 4096, dict(block_n=128, block_m=64, split_k=1, blocks_per_iter=8, num_warps=8, num_stages=3,
                           act_prepass=True)),
])
def test_w4a4_gemm_tma_weights_bit_identical(m, n, k, cfg):
    """``GemmConfig.tma``: the weight bytes through a TMA descriptor (zeros past the tensor, where the pointer path
    masks) give the same bits as the pointer loads, on a NaN-poisoned output, eagerly and replayed in a CUDA graph
    (the descriptor is a launch argument the graph keeps)."""
    from qwam_hf._kernels import _runtime, graph

    args = gemm_case(m, n, k, DEV, seed=m + n + k, r=32, bias=True)
    base = K.GemmConfig(mode="dequant", **cfg)
    ref = K.w4a4_gemm(*args, torch.float32, config=base)
    tma = dataclasses.replace(base, tma=True)
    assert _runtime.tma_weights(DEV, args[2], True) == (torch.cuda.get_device_capability() >= (9, 0))
    out = torch.full_like(ref, float("nan"))
    assert torch.equal(K.w4a4_gemm(*args, torch.float32, config=tma, out=out), ref)
    g = graph.capture(lambda *a: K.w4a4_gemm(*a, *args[4:], torch.float32, config=tma), *args[:4])
    assert torch.equal(g.replay(), ref)


def _dequant_entries() -> list[tuple[int, int, int]]:
    """The (N, K, bucket) keys of the table in use whose kernel-2 entry is in dequant mode, up to 1024 tokens."""
    table = K.default_table()
    return [key for key in sorted(table.gemm) if key[2] <= 1024 and table.gemm[key].mode == "dequant"]


def test_the_table_has_dequant_entries_to_check():
    n = len(_dequant_entries())
    assert n >= 10, f"only {n} dequant-mode kernel-2 entries up to 1024 tokens"


@pytest.mark.parametrize("n, k, mb", _dequant_entries(), ids=lambda v: str(v))
def test_every_kernel2_dequant_entry_of_the_table_matches_the_reference(n, k, mb):
    """Each dequant-mode kernel-2 entry of the tuning table in use (the shipped one, or ``QWAM_KERNEL_TUNING``: run
    this after a search) up to 1024 tokens, at its bucket's largest M and one token fewer, against the reference
    arithmetic within the dequant bound, on a NaN-poisoned output: the tiles a search picks (e.g. the x̂-ready
    large tiles of ``kernels_candidates.mid_m_candidates``) are tested as shipped, x̂ from the pre-pass where the entry
    takes it ready. One test per entry, so that each compiles under its own timeout and xdist spreads them."""
    cfg = K.default_table().gemm[(n, k, mb)]
    for m in sorted({mb, max(1, mb - 1)}):
        args = gemm_case(m, n, k, DEV, seed=n + k + m, r=32, bias=True)
        out = torch.full((m, n), float("nan"), dtype=torch.float32, device=DEV)
        got = K.w4a4_gemm(*args, torch.float32, config=cfg, out=out)
        err = (got - reference.w4a4_gemm(*args, torch.float32)).abs()
        assert not torch.isnan(got).any() and (err <= dequant_tol(*args, k)).all(), (n, k, m, cfg)


@pytest.mark.parametrize("cfg", DQ_CONFIGS, ids=lambda c: "-".join(f"{k[:3]}{int(v)}" for k, v in c.items()))
@pytest.mark.parametrize("m, n, k", [(17, 1056, 1056), (64, 3072, 3072), (300, 1000, 4096)])
def test_w4a4_gemm_dequant_configs(cfg, m, n, k):
    args = gemm_case(m, n, k, DEV, seed=m + n + k, r=32, bias=True)
    ref32 = reference.w4a4_gemm(*args, torch.float32)
    config = K.GemmConfig(mode="dequant", **cfg)
    out = torch.full((m, n), float("nan"), dtype=torch.float32, device=DEV)
    got = K.w4a4_gemm(*args, torch.float32, config=config, out=out)
    assert not torch.isnan(got).any()
    assert ((got - ref32).abs() <= dequant_tol(*args, k)).all()
    if cfg["split_k"] > 1:  # deterministic split-K reduction
        assert torch.equal(got, K.w4a4_gemm(*args, torch.float32, config=config))


def test_w4a4_gemm_dequant_wide_activation_range():
    """Token scales over 12 decades and a token far outside fp16: the per-token power-of-two normalisation."""
    from qwam_hf.ops import pack_int4, quantize_groupwise

    g = torch.Generator().manual_seed(5)
    k, n, m = 3072, 1024, 20
    x = torch.randn(m, k, generator=g) * torch.logspace(-6, 6, k // 32).repeat_interleave(32)
    x[3] *= 1e6
    w = torch.randn(n, k, generator=g) * 0.05
    xc, xs = quantize_groupwise(x)
    wc, ws = quantize_groupwise(w, scale_dtype=torch.float16)
    args = tuple(t.to(DEV) for t in (pack_int4(xc), xs, pack_int4(wc), ws.T.contiguous())) + (None, None, None)
    ref32 = reference.w4a4_gemm(*args, torch.float32)
    with K.gemm_mode("dequant"):
        got = K.w4a4_gemm(*args, torch.float32)
    assert torch.isfinite(got).all()
    assert ((got - ref32).abs() <= dequant_tol(*args, k)).all()
    for online in (False, True):  # rising scales along K: the running exponent rescales at every tile
        cfg = K.GemmConfig(mode="dequant", block_n=128, block_m=32, split_k=2, blocks_per_iter=4, num_warps=4,
                           num_stages=3, online_scale=online)
        got = K.w4a4_gemm(*args, torch.float32, config=cfg)
        assert torch.isfinite(got).all() and ((got - ref32).abs() <= dequant_tol(*args, k)).all(), online


def test_w4a4_gemm_dequant_guard_routes_to_exact():
    """fp16 weight scales with |s|·8 > 65504 (code·s would overflow fp16) and non-fp16 scales: exact path."""
    m, n, k = 16, 256, 512
    xp, xs, wp, ws, p, up, b = gemm_case(m, n, k, DEV, seed=9)
    big = ws.clone()
    big[3, 7] = 9000.0
    assert not K.weight_scales_fit_fp16(big)
    assert K.weight_scales_fit_fp16(ws)
    for scales in (big, ws.float(), ws.to(torch.bfloat16)):
        args = (xp, xs, wp, scales, p, up, b)
        with K.gemm_mode("dequant"):
            got = K.w4a4_gemm(*args, torch.float32)
        ref = reference.w4a4_gemm(*args, torch.float32)
        assert torch.isfinite(got).all()
        assert ((got - ref).abs() <= 4e-6 * gemm_tol(*args, k) + 1e-30).all()  # exact-path agreement
    ws.mul_(2.0)  # in-place change: the cached guard answer is recomputed (version counter)
    assert K.weight_scales_fit_fp16(ws)
    ws[0, 0] = 10000.0
    assert not K.weight_scales_fit_fp16(ws)
