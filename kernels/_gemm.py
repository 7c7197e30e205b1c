"""Kernel 2's host side (Eq. 9): its mode switch, the dequant mode's fp16-scale guard, launch configuration, and the
launches of the exact and dequant kernels and of the materialize mode (the fp8 mode is in ``_fp8.py``)."""
from __future__ import annotations

import math
from typing import Any

import torch

from . import _tuning
from ._runtime import (GROUP_SIZE, _MISS, _cache_get, _cache_put, _inner_contiguous, _interpret, _mode_switch, _num_sms,
                       _packed_width, _rank_pad, _Workspace, pdl_enabled, tma_weights)


# ---------------------------------------------------------------------------------------------- mode switch and the dequant guard
_FP16_MAX = 65504.0
_scale_check: dict[int, tuple[Any, int, bool]] = {}
_capture_warned = [False]


gemm_mode, _forced_mode = _mode_switch("gemm", "QWAM_GEMM_MODE", _tuning.GEMM_MODES, """Force kernel 2's mode
    inside the block: ``"exact"`` (int8 dots, bit-exact W4A4 arithmetic), ``"dequant"`` (fp16 fast path where it
    is safe), ``"materialize"`` (bf16 workspaces + one cuBLAS GEMM, for many tokens), ``"fp8"`` (e4m3 workspaces +
    one fp8 tensor-core GEMM, for many tokens; a coarser bound, see :func:`w4a4_gemm`) or ``"auto"`` (the tuning
    table / heuristics). The environment variable ``QWAM_GEMM_MODE`` sets the
    same thing process-wide.""")


def weight_scales_fit_fp16(w_scales: torch.Tensor) -> bool:
    """Dequant-mode guard: fp16 weight scales with ``|scale|·8 <= 65504`` (every ``code·scale`` fits fp16).

    The answer is cached per tensor (and its in-place version counter), so only the first call on a weight
    synchronises; inside a CUDA-graph capture an unchecked tensor counts as unsafe (the exact path runs).
    """
    if w_scales.dtype != torch.float16:
        return False
    hit = _cache_get(_scale_check, w_scales)
    if hit is not _MISS:
        return hit
    if w_scales.is_cuda and torch.cuda.is_current_stream_capturing():
        if not _capture_warned[0]:
            _capture_warned[0] = True
            import warnings

            warnings.warn("w4a4_gemm: weight scales first seen inside a CUDA-graph capture cannot be checked for the "
                          "fp16 dequant path; using the exact path for them (warm up once before capturing)")
        return False
    ok = True
    if w_scales.numel():
        ok = bool((w_scales.float().abs().amax() * 8.0 <= _FP16_MAX).item())
    return _cache_put(_scale_check, w_scales, ok)


# ---------------------------------------------------------------------------------------------- configuration and launches
def _resolve_gemm_config(m: int, n: int, k: int, w_scales: torch.Tensor, config: _tuning.GemmConfig | None,
                         num_sms: int, out_dtype: torch.dtype | None = None) -> _tuning.GemmConfig:
    forced = _forced_mode()
    if config is None:
        config = _tuning.default_table().gemm_config(m, n, k, num_sms)
        if forced != "auto" and config.mode != forced:
            config = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode=forced)
    elif forced == "exact" and config.mode != "exact":
        config = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode="exact")
    cfg = config.validate()
    if cfg.mode == "materialize" and out_dtype == torch.float32:  # a bf16 GEMM has no fp32 output here
        cfg = _tuning.heuristic_gemm_config(m, n, k, num_sms)
    if cfg.mode == "dequant" and not weight_scales_fit_fp16(w_scales):
        cfg = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode="exact")
    return cfg


def _k_split(nblk: int, cfg: _tuning.GemmConfig, tiles: int) -> tuple[int, int]:
    """(programs along K, packed 32-byte blocks per split) of a kernel-2 launch over ``nblk`` blocks and ``tiles``
    output tiles: whole K tiles per split in dequant mode; no split past 65536 tiles (the counters' slots)."""
    split = max(1, min(cfg.split_k, nblk))
    bps = math.ceil(nblk / split)
    if cfg.mode == "dequant":
        bps = math.ceil(bps / cfg.blocks_per_iter) * cfg.blocks_per_iter
    split = math.ceil(nblk / bps)
    if split > 1 and tiles > 65536:
        split, bps = 1, nblk
    return split, bps


def _prepass_width(bps: int, cfg: _tuning.GemmConfig) -> int:
    """``GP`` of the dequant kernel: its exponent pre-pass as one load of the split's ``2·bps`` scales per token
    when they fit 64, else 0 (a loop; none with the running exponent)."""
    return _tuning._next_pow2(2 * bps) if 2 * bps <= 64 and not cfg.online_scale else 0


def _gemm_launch(
    x_packed: torch.Tensor, x_scales: torch.Tensor, w_packed: torch.Tensor, w_scales: torch.Tensor,
    p: torch.Tensor | None, proj_up: torch.Tensor | None, bias: torch.Tensor | None, out_dtype: torch.dtype,
    config: _tuning.GemmConfig | None = None, out: torch.Tensor | None = None,
    emitted: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """``emitted``: ``(xh, e2)`` written by kernel 1 (:func:`quantized_linear`); ``x_packed`` / ``x_scales`` then
    only carry the shapes, and ``config`` is a dequant-mode ``act_prepass`` one (:func:`_can_emit`)."""
    from . import _triton as tk

    m, g = x_scales.shape
    n = w_packed.shape[0]
    r = p.shape[1] if p is not None else 0
    dev = x_packed.device
    k = g * GROUP_SIZE
    nblk = _packed_width(k) // 32
    cfg = _resolve_gemm_config(m, n, k, w_scales, config, _num_sms(dev), out_dtype)
    if out is not None and (out.shape != (m, n) or out.dtype != out_dtype or out.stride(-1) != 1):
        raise ValueError(f"out must be a ({m}, {n}) {out_dtype} tensor with unit inner stride")
    if cfg.mode == "materialize":
        return _materialize_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, out)
    if cfg.mode == "fp8":
        from ._fp8 import fp8_gemm

        return fp8_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, cfg, out)
    dequant = cfg.mode == "dequant"
    if emitted is None:
        x_packed = _inner_contiguous("x_packed", x_packed)
        x_scales = _inner_contiguous("x_scales", x_scales)
    w_packed = _inner_contiguous("w_packed", w_packed)
    w_scales = w_scales.contiguous()
    n_tiles = math.ceil(n / cfg.block_n)
    m_tiles = math.ceil(m / cfg.block_m)
    split, bps = _k_split(nblk, cfg, n_tiles * m_tiles)
    if out is None:
        out = torch.empty((m, n), dtype=out_dtype, device=dev)
    ws = _Workspace.get(dev)
    part = ws.buffer("gemm_part", split * m * n, dev) if split > 1 else ws.cnt_gemm
    has_p = p is not None
    rp = _rank_pad(r)
    if has_p:
        p = _inner_contiguous("p", p)
        proj_up = _inner_contiguous("proj_up", proj_up)
    if bias is not None:
        bias = bias.contiguous()
    grid = (n_tiles * m_tiles, split)
    # programmatic dependent launch: the programs start while kernel 1 still runs and wait for it before their
    # first read of its outputs; the dequant kernel loads its first K steps' weights before that wait (_peel; a
    # prefetch of the whole weight slice into L2 instead was measured slower on the H100, docs/kernels_design.md)
    pdl = pdl_enabled(dev, cfg.pdl)
    pdl_kw = dict(PDL=True, launch_pdl=True) if pdl else {}
    # split K summed by split_sum_kernel instead of each tile's last program (bit-identical); with PDL it starts
    # while kernel 2 runs (kernel 2 triggers it) and waits for it in-kernel
    sum_launch = split > 1 and cfg.reduce_launch
    sum_kw = dict(SPLIT_SUM=False, TRIGGER=pdl) if sum_launch else {}
    args = (
        x_packed, x_packed.stride(0), x_scales, x_scales.stride(0), w_packed, w_packed.stride(0), w_scales,
        p if has_p else x_scales, p.stride(0) if has_p else 0, proj_up if has_p else w_scales,
        proj_up.stride(0) if has_p else 0, bias if bias is not None else w_scales, out, out.stride(0),
        part, ws.cnt_gemm,
        m, n, nblk, g, r, bps, m_tiles, split,
    )
    # p and the bias loaded before the main loop (proj_up prefetched into L2) at the tile heights of small and
    # mid M, where the epilogue's load latency is a visible part of each program's chain; taller tiles keep
    # their registers for the accumulator
    early = cfg.block_m <= 64
    regs_kw = {"maxnreg": cfg.max_registers} if cfg.max_registers and not _interpret() else {}
    if emitted is not None:  # x̂ planes and one 2^e per token from kernel 1
        args = (emitted[0], nblk * 32, emitted[1], 0) + args[4:]
    elif dequant and cfg.act_prepass:  # x̂ planes and each split's 2^e into workspaces, read by the main loop
        xh = ws.buffer("gemm_xhat", 2 * m * nblk * 32, dev, torch.float16)
        e2 = ws.buffer("gemm_e2", split * m, dev)
        bmp = min(16, _tuning._next_pow2(m))
        tk.act_prepass_kernel[(math.ceil(m / bmp), split)](
            x_packed, x_packed.stride(0), x_scales, x_scales.stride(0), xh, nblk * 32, e2, m, g, nblk, bps,
            BM=bmp, NB=2, KPERM=cfg.kperm, GP=_prepass_width(bps, cfg), num_warps=4)
        args = (xh, nblk * 32, e2, m) + args[4:]  # 2^e per (split, token)
    if dequant:
        tma_kw = {}
        if tma_weights(dev, w_packed, cfg.tma):  # the weight bytes as [N, blocks, 32] through a TMA descriptor
            from triton.tools.tensor_descriptor import TensorDescriptor

            tma_kw = dict(TMA=True, w_desc=TensorDescriptor(w_packed, [n, nblk, 32], [w_packed.stride(0), 32, 1],
                                                            [cfg.block_n, cfg.blocks_per_iter, 32]))
        tk.w4a4_dq_gemm_kernel[grid](
            *args, BN=cfg.block_n, BM=cfg.block_m, NB=cfg.blocks_per_iter, IS_SPLIT=split > 1, RP=rp, HAS_P=has_p,
            HAS_BIAS=bias is not None, USE_ASM=not _interpret(), KPERM=cfg.kperm, ONLINE_SCALE=cfg.online_scale,
            EARLY=early, GP=_prepass_width(bps, cfg), ACT_PREPASS=cfg.act_prepass, PEEL=_peel(bps, cfg),
            EVEN=_even(n, g, nblk, split, bps, cfg), num_warps=cfg.num_warps, num_stages=cfg.num_stages, **pdl_kw,
            **regs_kw, **sum_kw, **tma_kw,
        )
    else:
        tk.w4a4_gemm_kernel[grid](
            *args, BN=cfg.block_n, BM=cfg.block_m, IS_SPLIT=split > 1, RP=rp, HAS_P=has_p, HAS_BIAS=bias is not None,
            PREFETCH=cfg.prefetch, KB=cfg.blocks_per_iter, USE_ASM=not _interpret(), EARLY=early,
            num_warps=cfg.num_warps, num_stages=cfg.num_stages, **pdl_kw, **regs_kw, **sum_kw,
        )
    if sum_launch:
        bm = min(16, _tuning._next_pow2(m))
        tk.split_sum_kernel[(math.ceil(n / SUM_BLOCK_N), math.ceil(m / bm))](
            part, out, out.stride(0), m, n, split, BN=SUM_BLOCK_N, BM=bm, num_warps=4, **pdl_kw)
    return out


#: output columns per program of split_sum_kernel (x up to 16 tokens: 2048 sums, 16 a thread at 4 warps)
SUM_BLOCK_N = 128


def _peel(bps: int, cfg: _tuning.GemmConfig) -> int:
    """How many K steps the dequant kernel takes out of its loop, their weights loaded before the PDL wait and the
    exponent pass (``PEEL``): all of a one-step split (then there is no loop left: 1024-wide layers at small M);
    two at 16-token tiles of 4+ warps (one at 2 warps), measured 4.8-9.6 % faster than one at M = 16 (the layer) on the three
    widest layers (H200, 2026-12-24); none at taller tiles with several steps, where the peeled step's registers
    add to the loop's (32-token tile at 3072x12288, M = 64: 167 -> 206, three programs per SM -> two)."""
    steps = math.ceil(bps / cfg.blocks_per_iter)
    if steps == 1:
        return 1
    if cfg.block_m <= 16:
        return min(2 if cfg.num_warps >= 4 else 1, steps)
    return 0


def _even(n: int, g: int, nblk: int, split: int, bps: int, cfg: _tuning.GemmConfig) -> bool:
    """Whether the dequant kernel's K loop drops its masks (``EVEN``): where it takes x̂ ready (``act_prepass``),
    every tile's weight rows exist (``n`` a multiple of ``block_n``), every split has all its ``bps`` packed blocks
    (``split · bps == nblk``) and every block both its groups (``g == 2 · nblk``, K a multiple of 64). Same loads,
    same values: bit-identical. Not in the fused loop, which dequantizes x itself: there the unmasked loads were
    measured slower (H200, 3072x3072 at M = 32: 18.9 vs 16.7 µs, docs/kernels_log.md)."""
    return cfg.act_prepass and n % cfg.block_n == 0 and split * bps == nblk and g == 2 * nblk


def _dequant_rows(q: torch.Tensor, s: torch.Tensor, stride_sr: int, stride_sg: int, out: torch.Tensor, k: int,
                  inv: torch.Tensor | None = None, kw: int | None = None, tail: torch.Tensor | None = None) -> None:
    """out[:, :k] = bf16(code · scale) of a packed operand (kernel ``dequant_rows_kernel``); with ``inv`` (one fp32
    factor per row) ``e4m3(code · scale · inv)`` into an fp8 ``out``; zeros in its columns ``k..kw``, except that
    a ``tail`` ([rows, r], bf16 ``out`` only) fills columns ``k..k+r`` in the same launch."""
    from . import _triton as tk

    rows = q.shape[0]
    kw = k if kw is None else kw
    r = tail.shape[1] if tail is not None else 0
    if r and (inv is not None or r > kw - k):
        raise ValueError(f"dequant_rows: a tail of {r} columns needs a bf16 output with {r} columns past k={k} (kw={kw})")
    br, bj = 16, 4
    nj = math.ceil((k if r else kw) / (64 * bj))  # the dequantizing column programs; then the tail's
    tk.dequant_rows_kernel[(math.ceil(rows / br), nj + (math.ceil((kw - k) / 64) if r else 0))](
        q, q.stride(0), s, stride_sr, stride_sg, out, out.stride(0), inv if inv is not None else s, rows, k, kw,
        math.ceil(k / GROUP_SIZE), BR=br, BJ=bj, FP8=inv is not None, USE_ASM=not _interpret(), num_warps=4,
        tail_ptr=tail if r else s, stride_tr=tail.stride(0) if r else 0, stride_tc=tail.stride(1) if r else 0,
        R=r, NJ=nj, HAS_TAIL=r > 0)


def _materialize_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, out):
    """Kernel 2, ``mode="materialize"`` (many tokens): ``x̂ = bf16(code·sx)`` and ``ŵ = bf16(code·sw)`` written
    once into workspaces, then one cuBLAS bf16 GEMM (fp32 accumulation) over ``[x̂ | p] · [ŵ | Uᵀ]ᵀ`` -- the
    rank-r branch as r extra K columns, both rounded to bf16 -- with the bias added by cuBLAS.

    Each operand is rounded once to bf16 (relative <= 2^-8), so ``|y − y_ref| <= (2^-7 + fp32 accumulation)
    · (Σ_k |x_k||w_k| + Σ_j |p_j||u_j|)`` before the output's own rounding. Workspaces: ``M·(K+r)`` and
    ``N·(K+r)`` bf16 per device, reused by every layer (they grow to the largest layer seen)."""
    m, g = x_scales.shape
    n = w_packed.shape[0]
    k = g * GROUP_SIZE
    r = p.shape[1] if p is not None else 0
    kk = -(-(k + r) // 8) * 8  # 16-byte rows for cuBLAS; the pad columns are zero in both operands
    dev = x_packed.device
    ws = _Workspace.get(dev)
    xw = ws.buffer("mat_x", m * kk, dev, torch.bfloat16)[: m * kk].view(m, kk)
    ww = ws.buffer("mat_w", n * kk, dev, torch.bfloat16)[: n * kk].view(n, kk)
    x_packed = _inner_contiguous("x_packed", x_packed)
    w_packed = _inner_contiguous("w_packed", w_packed)
    # one launch per operand: the dequantized codes, the branch columns (p / Uᵀ) and the zero padding up to kk
    _dequant_rows(x_packed, x_scales, x_scales.stride(0), x_scales.stride(1), xw, k, kw=kk, tail=p if r else None)
    _dequant_rows(w_packed, w_scales, w_scales.stride(1), w_scales.stride(0), ww, k, kw=kk,
                  tail=proj_up.t() if r else None)
    b = bias.to(torch.bfloat16) if bias is not None else None
    if out_dtype == torch.bfloat16:
        if out is None:
            return torch.nn.functional.linear(xw, ww, b)
        return torch.addmm(b, xw, ww.t(), out=out) if b is not None else torch.mm(xw, ww.t(), out=out)
    y = torch.nn.functional.linear(xw, ww, b)
    return y.to(out_dtype) if out is None else out.copy_(y)
