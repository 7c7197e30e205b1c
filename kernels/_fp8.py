"""Kernel 2's fp8 mode (``GemmConfig(mode="fp8")``, opt-in, many tokens): e4m3 workspaces with one fp32 factor per
row, then one fp8 tensor-core GEMM from cuBLAS (``torch._scaled_mm``) or Triton (:func:`fp8_backend`), and the
pure-torch twin that defines the workspaces' bits. The error bound is in :func:`fp8_gemm` and docs/kernels_design.md
("Kernel 2 in fp8")."""
from __future__ import annotations

import math
from typing import Any

import torch

from ._gemm import _dequant_rows
from ._runtime import GROUP_SIZE, _MISS, _cache_get, _cache_put, _inner_contiguous, _mode_switch, _rank_pad, _Workspace

#: e4m3's largest finite value over the largest |code| (8): ``S = max scale / 56`` keeps every ``code·s/S`` in range
_FP8_CODE_RANGE = 448.0 / 8.0
_FP8_BK = 128  # the fp8 workspaces' columns are padded to a multiple of the largest K tile
_FP32_TINY = 2.0 ** -126  # the smallest normal fp32: the floor of an fp8 row factor


def fp8_row_factors(scales: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(S, 1/S)`` in fp32 per row of an operand of ``GemmConfig(mode="fp8")``: ``S = max_g |s_g| / 56`` over the
    group scales along ``dim``, at least the smallest normal fp32 (a row whose scales are all 0 is zero anyway).
    Four small launches (the activation side runs them every call; the weight side is cached,
    :func:`_weight_factors`)."""
    smax = torch.linalg.vector_norm(scales.float(), float("inf"), dim)
    s = smax.clamp_min_(_FP8_CODE_RANGE * _FP32_TINY).div_(_FP8_CODE_RANGE)
    return s, s.reciprocal()


_w_factors: dict[int, tuple[Any, int, tuple[torch.Tensor, torch.Tensor]]] = {}


def _weight_factors(w_scales: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fp8_row_factors` of a weight's ``(G, N)`` scales, cached per tensor and in-place version (weights do
    not change between calls; inside a CUDA-graph capture an unseen tensor is computed in the graph, not cached)."""
    hit = _cache_get(_w_factors, w_scales)
    if hit is not _MISS:
        return hit
    val = fp8_row_factors(w_scales, 0)
    if w_scales.is_cuda and torch.cuda.is_current_stream_capturing():
        return val
    return _cache_put(_w_factors, w_scales, val)


fp8_backend, _forced_backend = _mode_switch("fp8 backend", "QWAM_FP8_BACKEND", ("cublas", "triton"), """Choose
    the GEMM of kernel 2's fp8 mode inside the block: ``"cublas"`` (``torch._scaled_mm`` with row-wise factors, then
    the branch as one more cuBLAS GEMM into the output), ``"triton"`` (``fp8_gemm_kernel``, the branch and the bias
    in its epilogue, the config's tiles) or ``"auto"`` (cuBLAS where it takes the call: a CUDA GPU of compute
    capability 9.0 or newer, bf16 outputs, N a multiple of 16; else Triton). ``QWAM_FP8_BACKEND`` sets it
    process-wide.""")


def _backend_for(dev: torch.device, out_dtype: torch.dtype, n: int) -> str:
    """The fp8 mode's GEMM for this call (:func:`fp8_backend`); a forced ``"cublas"`` it cannot take raises."""
    forced = _forced_backend()
    if forced == "triton":
        return "triton"
    why = None
    if dev.type != "cuda":
        why = f"the operands are on {dev.type}, not a CUDA GPU"
    elif torch.cuda.get_device_capability(dev) < (9, 0):
        cap = torch.cuda.get_device_capability(dev)
        why = f"{torch.cuda.get_device_name(dev)} is compute capability {cap[0]}.{cap[1]} (row-wise fp8 needs 9.0)"
    elif out_dtype != torch.bfloat16:
        why = f"the output dtype is {out_dtype} (row-wise scaled fp8 GEMMs write bf16)"
    elif n % 16:
        why = f"N = {n} is not a multiple of 16"
    if why is None:
        return "cublas"
    if forced == "cublas":
        raise RuntimeError(f"fp8 backend 'cublas' was forced (fp8_backend / QWAM_FP8_BACKEND) but {why}; "
                           "use fp8_backend('auto') or 'triton'")
    return "triton"


def fp8_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, cfg, out):
    """Kernel 2, ``mode="fp8"`` (opt-in, many tokens): ``x̂ = e4m3(code·sx/S_x[m])`` and ``ŵ = e4m3(code·sw/S_w[n])``
    written once into workspaces (:func:`fp8_row_factors`), then one fp8 tensor-core GEMM (:func:`fp8_backend`):

    - ``"cublas"``: ``torch._scaled_mm`` with ``S_x`` per token and ``S_w`` per channel (row-wise scaling; cuBLAS
      promotes its tensor-core sums to fp32, ``use_fast_accum=False``), the bias in its epilogue, a bf16 output;
      then ``out += bf16(p) @ bf16(proj_up)`` (one cuBLAS GEMM, fp32 accumulation): the branch rounded to bf16 as in
      the materialize mode, at the price of one more read and write of the output.
    - ``"triton"`` (``fp8_gemm_kernel``): each K tile of 64 / 128 products summed in the tensor core's accumulator,
      then in fp32, with ``S_x[m]·S_w[n]``, the branch (tf32x3) and the bias in its epilogue; the config's tiles.

    Each operand is rounded once to e4m3 (3 mantissa bits: relative <= 2^-4 in e4m3's normal range, values down to
    2^-6 · S; below that an absolute <= 2^-10 · S), so ``|y − y_ref| <= (2^-3 + 2^-8 + accumulation) · Σ_k |x_k||w_k|
    + 2^-10 · (S_x[m] Σ_k |w_k| + S_w[n] Σ_k |x_k|)`` plus the output's rounding; with cuBLAS also ``2^-7 · Σ_j
    |p_j||u_j|`` and a second bf16 rounding, with Triton the branch and the bias as in the dequant mode. About 16x
    the materialize mode's bound per term; as noise it adds ~7 % to the W4A4 quantization noise power (0.3 dB SQNR,
    ``docs/kernels_design.md``). Workspaces: ``(M + N)·K`` bytes per device."""
    from . import _triton as tk

    m, g = x_scales.shape
    n = w_packed.shape[0]
    k = g * GROUP_SIZE
    kw = -(-k // _FP8_BK) * _FP8_BK
    dev = x_packed.device
    cap = torch.cuda.get_device_capability(dev) if dev.type == "cuda" else None
    if cap is not None and cap < (8, 9):
        raise RuntimeError(f"GemmConfig(mode='fp8') needs fp8 tensor cores (compute capability 8.9 or newer); "
                           f"{torch.cuda.get_device_name(dev)} is {cap[0]}.{cap[1]}: use mode 'materialize' or 'dequant'")
    backend = _backend_for(dev, out_dtype, n)
    ws = _Workspace.get(dev)
    f8 = torch.float8_e4m3fn
    xw = ws.buffer("fp8_x", m * kw, dev, f8)[: m * kw].view(m, kw)
    ww = ws.buffer("fp8_w", n * kw, dev, f8)[: n * kw].view(n, kw)
    sx, inv_x = fp8_row_factors(x_scales, 1)
    sw, inv_w = _weight_factors(w_scales)
    _dequant_rows(_inner_contiguous("x_packed", x_packed), x_scales, x_scales.stride(0), x_scales.stride(1), xw, k,
                  inv_x, kw)
    _dequant_rows(_inner_contiguous("w_packed", w_packed), w_scales, w_scales.stride(1), w_scales.stride(0), ww, k,
                  inv_w, kw)
    if backend == "cublas":
        return _scaled_mm(xw, ww, sx, sw, p, proj_up, bias, out)
    if out is None:
        out = torch.empty((m, n), dtype=out_dtype, device=dev)
    has_p = p is not None
    r = p.shape[1] if has_p else 0
    if has_p:
        p = _inner_contiguous("p", p)
        proj_up = _inner_contiguous("proj_up", proj_up)
    if bias is not None:
        bias = bias.contiguous()
    bk = 64 * cfg.blocks_per_iter
    grid = (math.ceil(m / cfg.block_m) * math.ceil(n / cfg.block_n),)
    tk.fp8_gemm_kernel[grid](
        xw, kw, ww, kw, sx, sw, p if has_p else sx, p.stride(0) if has_p else 0, proj_up if has_p else sw,
        proj_up.stride(0) if has_p else 0, bias if bias is not None else sw, out, out.stride(0), m, n, kw, r,
        BM=cfg.block_m, BN=cfg.block_n, BK=bk, GROUP_M=8, RP=_rank_pad(r), HAS_P=has_p, HAS_BIAS=bias is not None,
        num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    return out


def _scaled_mm(xw: torch.Tensor, ww: torch.Tensor, sx: torch.Tensor, sw: torch.Tensor, p: torch.Tensor | None,
                   proj_up: torch.Tensor | None, bias: torch.Tensor | None, out: torch.Tensor | None) -> torch.Tensor:
    """The fp8 mode's cuBLAS GEMM (:func:`fp8_gemm`) over ready workspaces: ``bf16(S_x S_wᵀ ⊙ (x̂ ŵᵀ) + b)``, then
    ``+= bf16(p) @ bf16(proj_up)`` in place. Runs on any device ``torch._scaled_mm`` supports (the CPU too)."""
    bf = torch.bfloat16
    b = bias.to(bf) if bias is not None else None
    args = (xw, ww.t(), sx[:, None], sw[None, :])
    direct = out is not None and out.dtype == bf and out.is_contiguous()
    y = (torch._scaled_mm(*args, bias=b, out_dtype=bf, out=out) if direct
         else torch._scaled_mm(*args, bias=b, out_dtype=bf))
    if p is not None:
        y.addmm_(p.to(bf), proj_up.to(bf))
    if out is not None and not direct:
        return out.copy_(y)
    return y


def fp8_operand_reference(packed: torch.Tensor, scales_rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pure-torch twin of the fp8 workspaces: ``(e4m3(code · s · (1/S)) as a float tensor, S)`` for a packed
    operand with its group scales as ``(rows, G)``."""
    from qwam_hf.ops import unpack_int4

    k = scales_rows.shape[1] * GROUP_SIZE
    s, inv = fp8_row_factors(scales_rows, 1)
    v = unpack_int4(packed, k).float() * scales_rows.float().repeat_interleave(GROUP_SIZE, 1)
    return (v * inv[:, None]).to(torch.float8_e4m3fn).float(), s


def fp8_gemm_reference(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype):
    """Pure-torch reference of ``GemmConfig(mode="fp8")``: the e4m3 operands of :func:`fp8_operand_reference`
    multiplied in float64, ``S_x[m]·S_w[n]`` restored, the branch and the bias added, one rounding."""
    xa, sx = fp8_operand_reference(x_packed, x_scales)
    wa, sw = fp8_operand_reference(w_packed, w_scales.t())
    y = (xa.double() @ wa.double().t()) * sx.double()[:, None] * sw.double()[None, :]
    if p is not None:
        y = y + p.double() @ proj_up.double()
    if bias is not None:
        y = y + bias.double()
    return y.to(out_dtype)
