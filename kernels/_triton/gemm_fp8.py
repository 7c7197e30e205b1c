"""Kernel 2 in fp8 (``GemmConfig(mode="fp8")``, opt-in, many tokens): Eq. 9 from operands dequantized once to e4m3.

``dequant_rows_kernel`` (``FP8=True``) writes ``x̂ = e4m3(code · sx / S_x[m])`` and ``ŵ = e4m3(code · sw / S_w[n])``
with one fp32 factor per token and per output channel (``S = max scale / 56``: ``|code| ≤ 8`` stays inside e4m3's
448). :func:`fp8_gemm_kernel` multiplies them on the fp8 tensor cores (Hopper: twice the bf16 rate) and restores
``S_x[m] · S_w[n]`` in its epilogue, where it also adds the rank-r branch ``p @ proj_up`` (tf32x3, fp32-accurate,
as in the other modes) and the bias: one rounding to the output dtype. Error bound in ``_fp8.fp8_gemm``.
"""
from __future__ import annotations

import triton
import triton.language as tl


@triton.jit
def fp8_gemm_kernel(
    a_ptr, stride_am, b_ptr, stride_bn, sa_ptr, sb_ptr, p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr,
    out_ptr, stride_om, M, N, KW, R,
    BM: tl.constexpr, BN: tl.constexpr, BK: tl.constexpr, GROUP_M: tl.constexpr, RP: tl.constexpr,
    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr,
):
    """One [BM tokens, BN channels] output tile: ``Σ_k a[m, k] b[n, k]`` over the e4m3 workspaces (``KW`` columns,
    a multiple of ``BK``, zero past K), times ``sa[m] · sb[n]``, + ``p[m] @ proj_up[:, n]`` + ``bias[n]``.
    Each K tile's products are summed in the fp8 tensor core's own accumulator and then added in fp32 (Triton's
    ``max_num_imprecise_acc``; its sm_90 default would keep the whole K sum in the tensor core's accumulator).
    Tiles are visited GROUP_M token tiles at a time per column of output tiles (the weight tile stays in L2).
    Rows past M / N read a valid row again (index modulo M / N; their results are never stored), so the main
    loop has no masks."""
    pid = tl.program_id(0)
    tiles_m = tl.cdiv(M, BM)
    tiles_n = tl.cdiv(N, BN)
    per_group = GROUP_M * tiles_n
    first_m = (pid // per_group) * GROUP_M
    rows_in_group = tl.minimum(tiles_m - first_m, GROUP_M)
    pid_m = first_m + (pid % per_group) % rows_in_group
    pid_n = (pid % per_group) // rows_in_group
    offs_m = pid_m * BM + tl.arange(0, BM)
    offs_n = pid_n * BN + tl.arange(0, BN)
    offs_k = tl.arange(0, BK)
    a_ptrs = a_ptr + (offs_m % M).to(tl.int64)[:, None] * stride_am + offs_k[None, :]
    b_ptrs = b_ptr + (offs_n % N).to(tl.int64)[:, None] * stride_bn + offs_k[None, :]
    acc = tl.zeros((BM, BN), tl.float32)
    for _ in range(0, KW // BK):
        a = tl.load(a_ptrs)
        b = tl.load(b_ptrs)
        # the tensor core's fp8 accumulator (reported at ~14 bits on sm_90) spans one K tile: then fp32
        acc = tl.dot(a, tl.trans(b), acc, max_num_imprecise_acc=BK)
        a_ptrs += BK
        b_ptrs += BK
    mmask = offs_m < M
    nmask = offs_n < N
    sa = tl.load(sa_ptr + offs_m, mask=mmask, other=0.0)
    sb = tl.load(sb_ptr + offs_n, mask=nmask, other=0.0)
    acc = acc * sa[:, None] * sb[None, :]
    if HAS_P:  # the 16-bit branch, fp32-accurate on the tensor cores
        offs_r = tl.arange(0, RP)
        rmask = offs_r < R
        pt = tl.load(p_ptr + offs_m.to(tl.int64)[:, None] * stride_pm + offs_r[None, :],
                     mask=mmask[:, None] & rmask[None, :], other=0.0)
        ut = tl.load(up_ptr + offs_r[:, None] * stride_upr + offs_n[None, :], mask=rmask[:, None] & nmask[None, :],
                     other=0.0).to(tl.float32)
        acc = tl.dot(pt, ut, acc, input_precision="tf32x3")
    if HAS_BIAS:
        acc += tl.load(bias_ptr + offs_n, mask=nmask, other=0.0).to(tl.float32)[None, :]
    out = out_ptr + offs_m.to(tl.int64)[:, None] * stride_om + offs_n[None, :]
    tl.store(out, acc.to(out_ptr.dtype.element_ty), mask=mmask[:, None] & nmask[None, :])
