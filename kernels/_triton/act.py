"""Kernel 1, the activation path (Eq. 2, 3, 8): smoothing, block Hadamard, ``p = Vᵀx̃``, deflation, INT4, packing.

Exact path, :func:`quant_act_kernel` — one pass over ``x``: ``x / s`` (IEEE division), the block Hadamard
of Eq. 3 as the same butterflies the reference uses (so ``x̃`` is bit-identical), ``p = Vᵀx̃`` and the
deflation ``x̃⊥ = x̃ − Vp`` of Eq. 8 (tf32x3 tensor-core dots, fp32-accurate), Eq. 2 per-token per-group INT4
(``absmax / 7`` with ``div_rn``, round-half-to-even ``rint``) and the group-pair-plane packing.

Fast paths (``QuantConfig(mode="fast")``, documented error): :func:`quant_p_partial_kernel` +
:func:`quant_fast_kernel` (few tokens: tensor-core Hadamard, no cross-program waits) and
:func:`quant_tile_kernel` (many tokens: one 2-D tensor-core tile per Hadamard block).
"""
from __future__ import annotations

import triton
import triton.language as tl

from .common import _nanmax, _stamp, _stamp_after, _stamp_start, gdc_launch_dependents, gdc_wait
from .gemm import _kperm, _pow2_at_or_below, _pow2_or_one


@triton.jit
def _arrive_wait(cnt_ptr, slot, n):
    """Counter barrier of the ``n`` programs sharing ``slot`` (all resident: the host sizes the grid), after
    this program's stores. Pairs with :func:`_depart`, which resets the counters for the next launch."""
    tl.debug_barrier()
    tl.atomic_add(cnt_ptr + slot, 1, sem="release", scope="gpu")
    while tl.atomic_add(cnt_ptr + slot, 0, sem="acquire", scope="gpu") < n:
        pass
    tl.debug_barrier()


@triton.jit
def _depart(cnt_ptr, slot, n):
    """After the reads that followed :func:`_arrive_wait`: the last program out resets both counters."""
    tl.debug_barrier()
    old = tl.atomic_add(cnt_ptr + 65536 + slot, 1, sem="acq_rel", scope="gpu")
    if old == n - 1:
        tl.atomic_xchg(cnt_ptr + slot, 0, sem="relaxed", scope="gpu")
        tl.atomic_xchg(cnt_ptr + 65536 + slot, 0, sem="relaxed", scope="gpu")


@triton.jit
def _v_rows(vt_ptr, ranks, offs_k, kmask, K):
    """Vᵀ[ranks, offs_k] (fp16 ``[RP, K]``, channels past K read as 0): the rows of V that p and the deflation use."""
    return tl.load(vt_ptr + ranks[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)


# ================================================================================================ kernel 1
@triton.jit
def _load_transform(
    x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
    BM: tl.constexpr, CH: tl.constexpr, LOG_HB: tl.constexpr, HAS_SMOOTH: tl.constexpr, RCP: tl.constexpr = False,
    SMOOTH_RECIP: tl.constexpr = False,
):
    """x̃ = H diag(s)⁻¹ x for a [BM, CH] tile (fp32), same operations in the same order as the reference
    (``RCP``: ``x · fp32(1/s)``, one IEEE division per channel instead of one per element; within 1 ulp;
    ``SMOOTH_RECIP``: ``smooth_ptr`` holds those reciprocals already, ``_quant.smooth_reciprocal``)."""
    kmask = offs_k < K
    mask = (rows[:, None] < M) & kmask[None, :]
    x = tl.load(x_ptr + rows[:, None].to(tl.int64) * stride_xm + offs_k[None, :] * stride_xk, mask=mask, other=0.0)
    x = x.to(tl.float32)
    if HAS_SMOOTH:
        s = tl.load(smooth_ptr + offs_k, mask=kmask, other=1.0)
        if SMOOTH_RECIP:
            x = x * s[None, :]
        elif RCP:
            x = x * tl.math.div_rn(tl.full(s.shape, 1.0, tl.float32), s)[None, :]
        else:
            x = tl.math.div_rn(x, s[None, :])
    if LOG_HB > 0:
        x = _butterflies(x, hscale, BM, CH, LOG_HB)
    return x


@triton.jit
def _butterflies(x, hscale, BM: tl.constexpr, CH: tl.constexpr, LOG_HB: tl.constexpr):
    """The block Hadamard of a [BM, CH] fp32 tile (blocks of 2^LOG_HB channels) as the reference computes it:
    butterflies of span h: (a, b) -> (a + b, a - b), h = 1, 2, 4, ..., then the 1/sqrt(block) scale."""
    y = x
    for i in tl.static_range(0, LOG_HB):
        y = tl.reshape(y, (BM * CH // (2 << i), 2, 1 << i))
        y = tl.permute(y, (0, 2, 1))
        a, b = tl.split(y)
        y = tl.join(a + b, a - b)
        y = tl.permute(y, (0, 2, 1))
    return tl.reshape(y, (BM, CH)) * hscale


@triton.jit
def _int4_codes(g, AXIS: tl.constexpr, USE_LIBDEVICE: tl.constexpr, RCP: tl.constexpr = False):
    """Eq. 2 over the groups of ``g`` along ``AXIS``: int32 codes and the fp32 scales (``absmax / 7`` with
    ``div_rn``, round half to even), as the reference computes them (``RCP``: ``g · fp32(1/scale)``, one IEEE
    division per group instead of one per element; the code differs only where g / scale is within ~1 ulp of a
    .5 tie; the scales are the same bits)."""
    amax = tl.reduce(tl.abs(g), AXIS, _nanmax)  # NaN propagates like torch.amax
    scale = tl.math.div_rn(amax, tl.full(amax.shape, 7.0, tl.float32))
    safe = tl.where(scale == 0.0, 1.0, scale)
    if RCP:
        t = g * tl.expand_dims(tl.math.div_rn(tl.full(safe.shape, 1.0, tl.float32), safe), AXIS)
    else:
        t = tl.math.div_rn(g, tl.expand_dims(safe, AXIS))
    if USE_LIBDEVICE:
        # GPU: round half to even and convert in one instruction (cvt.rni: NaN -> 0, as the reference's code for a
        # NaN; out-of-range values saturate), then the clamp in integers. Where the scale is 0 every |g| is at
        # most 3 * 2^-149 (the largest absmax whose / 7 rounds to 0), so g / 1 already rounds to 0: the same codes
        # as the reference's explicit zero (sm_90 SASS of the 8-token tile kernel: 288 of its 3,528 instructions per
        # thread fewer, 4.5 per element)
        q = tl.inline_asm_elementwise("cvt.rni.s32.f32 $0, $1;", "=r,r", [t], dtype=tl.int32, is_pure=True, pack=1)
        return tl.minimum(tl.maximum(q, -8), 7), scale
    q = (t + 12582912.0) - 12582912.0  # round half to even with the fp32 magic number (|t| < 2**22)
    # NaN -> 0 (the scale keeps the NaN) BEFORE the clamp: in the interpreter max(NaN, -8) is NaN; caught here it
    # gives code 0 as the reference does
    q = tl.where(q == q, q, 0.0)
    q = tl.minimum(tl.maximum(q, -8.0), 7.0)
    q = tl.where(tl.expand_dims(scale, AXIS) == 0.0, 0.0, q)
    return q.to(tl.int32), scale


@triton.jit
def _quantize_store(
    xt, rows, c, M, G, KP, out_ptr, scale_ptr,
    BM: tl.constexpr, CH: tl.constexpr, USE_LIBDEVICE: tl.constexpr, RCP: tl.constexpr = False,
):
    """Eq. 2 on a [BM, CH] fp32 tile (groups of 32) and the pair-plane packing, stored at chunk ``c``."""
    NG: tl.constexpr = CH // 32
    qi, scale = _int4_codes(tl.reshape(xt, (BM, NG, 32)), 2, USE_LIBDEVICE, RCP)  # [BM, NG, 32], [BM, NG]
    # pack: groups (2j, 2j+1) -> low / high nibble planes of 32-byte block j
    pr = tl.reshape(qi, (BM, NG // 2, 2, 32))
    pr = tl.permute(pr, (0, 1, 3, 2))
    lo, hi = tl.split(pr)
    byte = ((lo & 15) | ((hi & 15) << 4)).to(tl.uint8)
    byte = tl.reshape(byte, (BM, CH // 2))
    offs_b = c * (CH // 2) + tl.arange(0, CH // 2)
    rmask = rows < M
    rows64 = rows.to(tl.int64)
    tl.store(out_ptr + rows64[:, None] * KP + offs_b[None, :], byte, mask=rmask[:, None] & (offs_b[None, :] < KP))
    offs_g = c * NG + tl.arange(0, NG)
    tl.store(scale_ptr + rows64[:, None] * G + offs_g[None, :], scale, mask=rmask[:, None] & (offs_g[None, :] < G))


@triton.jit
def _load_v(v_ptr, stride_vk, stride_vr, offs_k, K, R, RP: tl.constexpr):
    offs_r = tl.arange(0, RP)
    vm = (offs_k[:, None] < K) & (offs_r[None, :] < R)
    return tl.load(v_ptr + offs_k[:, None] * stride_vk + offs_r[None, :] * stride_vr, mask=vm, other=0.0).to(tl.float32)


@triton.jit
def _stash(xt, scr, BM: tl.constexpr, CH: tl.constexpr):
    """Park a [BM, CH] tile in this program's scratch slot (L2) so it can be re-read in sub-chunks."""
    offs = tl.arange(0, BM)[:, None] * CH + tl.arange(0, CH)[None, :]
    tl.debug_barrier()  # earlier readers of the slot are done
    tl.store(scr + offs, xt)
    tl.debug_barrier()


@triton.jit
def _stash_load(scr, sub, BM: tl.constexpr, CH: tl.constexpr, SC: tl.constexpr):
    offs = tl.arange(0, BM)[:, None] * CH + sub * SC + tl.arange(0, SC)[None, :]
    return tl.load(scr + offs, cache_modifier=".cg")


@triton.jit
def _partial_p(scr, v_ptr, stride_vk, stride_vr, c, K, R,
               BM: tl.constexpr, CH: tl.constexpr, SC: tl.constexpr, RP: tl.constexpr):
    """Σ over the chunk's sub-chunks of x̃[:, sub] @ V[sub, :] (tf32x3: fp32-accurate on tensor cores)."""
    part = tl.zeros((BM, RP), tl.float32)
    for sub in range(0, CH // SC):
        offs_k = c * CH + sub * SC + tl.arange(0, SC)
        xs = _stash_load(scr, sub, BM, CH, SC)
        v = _load_v(v_ptr, stride_vk, stride_vr, offs_k, K, R, RP)
        if BM >= 16:
            part += tl.dot(xs, v, input_precision="tf32x3")
        else:  # too few tokens for a tensor-core tile: fp32 FMAs on the CUDA cores
            part += tl.sum(xs[:, :, None] * v[None, :, :], axis=1)
    return part


@triton.jit
def _deflate_quantize(scr, p, v_ptr, stride_vk, stride_vr, rows, c, M, K, G, KP, R, out_ptr, scale_ptr,
                      BM: tl.constexpr, CH: tl.constexpr, SC: tl.constexpr, RP: tl.constexpr,
                      DEFLATE: tl.constexpr, USE_LIBDEVICE: tl.constexpr):
    for sub in range(0, CH // SC):
        xs = _stash_load(scr, sub, BM, CH, SC)
        if DEFLATE:
            offs_k = c * CH + sub * SC + tl.arange(0, SC)
            v = _load_v(v_ptr, stride_vk, stride_vr, offs_k, K, R, RP)
            if BM >= 16:
                xs = xs - tl.dot(p, tl.trans(v), input_precision="tf32x3")
            else:
                xs = xs - tl.sum(p[:, None, :] * v[None, :, :], axis=2)
        _quantize_store(xs, rows, c * (CH // SC) + sub, M, G, KP, out_ptr, scale_ptr, BM, SC, USE_LIBDEVICE)


@triton.jit
def quant_act_kernel(
    x_ptr, stride_xm, stride_xk, smooth_ptr, v_ptr, stride_vk, stride_vr,
    out_ptr, scale_ptr, p_ptr, pbuf_ptr, cnt_ptr, scr_ptr,
    M, K, G, KP, R, NCH, hscale,
    BM: tl.constexpr, CH: tl.constexpr, SC: tl.constexpr, LOG_HB: tl.constexpr, RP: tl.constexpr,
    HAS_SMOOTH: tl.constexpr, HAS_P: tl.constexpr, DEFLATE: tl.constexpr, SPLIT: tl.constexpr,
    USE_LIBDEVICE: tl.constexpr,
):
    """Kernel 1. SPLIT: grid (row blocks, NCH), one chunk per program, a counter barrier per row block for p.
    Not SPLIT: grid (row blocks, 1), each program walks all chunks (twice when it has a branch).
    With a branch, x̃ of the chunk is parked in a per-program scratch slot and re-read in SC-wide pieces
    (keeps V out of registers)."""
    pid_m = tl.program_id(0)
    rows = pid_m * BM + tl.arange(0, BM)
    rows64 = rows.to(tl.int64)
    offs_r = tl.arange(0, RP)
    pmask = (rows[:, None] < M) & (offs_r[None, :] < R)
    if SPLIT:
        c = tl.program_id(1)
        offs_k = c * CH + tl.arange(0, CH)
        xt = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
                             BM, CH, LOG_HB, HAS_SMOOTH)
        if HAS_P:
            scr = scr_ptr + (pid_m * NCH + c).to(tl.int64) * (BM * CH)
            _stash(xt, scr, BM, CH)
            part = _partial_p(scr, v_ptr, stride_vk, stride_vr, c, K, R, BM, CH, SC, RP)
            if NCH > 1:
                # publish the partial, wait for the other chunks of these rows, sum in chunk order
                tl.store(pbuf_ptr + (c * M + rows64[:, None]) * RP + offs_r[None, :], part, mask=rows[:, None] < M)
                _arrive_wait(cnt_ptr, pid_m, NCH)
                p = _sum_partials(pbuf_ptr, rows64, rows < M, offs_r, M, NCH, BM, RP, RP, 0)
                _depart(cnt_ptr, pid_m, NCH)
            else:
                p = part
            if c == 0:
                tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], p, mask=pmask)
            _deflate_quantize(scr, p, v_ptr, stride_vk, stride_vr, rows, c, M, K, G, KP, R, out_ptr, scale_ptr,
                              BM, CH, SC, RP, DEFLATE, USE_LIBDEVICE)
        else:
            _quantize_store(xt, rows, c, M, G, KP, out_ptr, scale_ptr, BM, CH, USE_LIBDEVICE)
    else:
        if HAS_P:
            scr = scr_ptr + pid_m.to(tl.int64) * (BM * CH)
            p = tl.zeros((BM, RP), tl.float32)
            for c in range(0, NCH):
                offs_k = c * CH + tl.arange(0, CH)
                xt = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
                                     BM, CH, LOG_HB, HAS_SMOOTH)
                _stash(xt, scr, BM, CH)
                p += _partial_p(scr, v_ptr, stride_vk, stride_vr, c, K, R, BM, CH, SC, RP)
                if not DEFLATE:  # x̃ is quantized whole: no second pass
                    _deflate_quantize(scr, p, v_ptr, stride_vk, stride_vr, rows, c, M, K, G, KP, R, out_ptr,
                                      scale_ptr, BM, CH, SC, RP, False, USE_LIBDEVICE)
            tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], p, mask=pmask)
            if DEFLATE:
                for c in range(0, NCH):
                    offs_k = c * CH + tl.arange(0, CH)
                    xt = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
                                         BM, CH, LOG_HB, HAS_SMOOTH)
                    _stash(xt, scr, BM, CH)
                    _deflate_quantize(scr, p, v_ptr, stride_vk, stride_vr, rows, c, M, K, G, KP, R, out_ptr,
                                      scale_ptr, BM, CH, SC, RP, True, USE_LIBDEVICE)
        else:
            for c in range(0, NCH):
                offs_k = c * CH + tl.arange(0, CH)
                xt = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
                                     BM, CH, LOG_HB, HAS_SMOOTH)
                _quantize_store(xt, rows, c, M, G, KP, out_ptr, scale_ptr, BM, CH, USE_LIBDEVICE)


# ======================================================================================= kernel 1, fast path
# Small-M activation path without cross-program waits (QuantConfig(mode="fast")). Offline (Python side,
# cached per layer): V' = diag(s)⁻¹ H V (fp32, rank padded to RP) and Vᵀ (fp16, rank padded). Then
#   launch A  quant_p_partial_kernel: pbuf[c] = x[:, chunk c] @ V'[chunk c]           (p = x̃ V needs no Hadamard)
#   launch B  quant_fast_kernel:      p = Σ_c pbuf[c] (fixed order), x̃ = (x / s) H_b with H_b = H_A ⊗ H_C as
#             two tensor-core products (tf32x3, fp32-accurate), then the deflation x̃⊥ = x̃ − p Vᵀ of the
#             rotated tile, INT4 + packing — every program independent.
# Not bit-identical to the reference butterflies: codes can differ by one at near-ties (tests check it).
@triton.jit
def quant_p_partial_kernel(x_ptr, stride_xm, stride_xk, vp_ptr, pbuf_ptr, M, K, CPP, smooth_ptr, nbuf_ptr,
                           BM: tl.constexpr, CA: tl.constexpr, RP: tl.constexpr, PDL: tl.constexpr = False,
                           X16: tl.constexpr = False, NORM: tl.constexpr = False, HAS_SMOOTH: tl.constexpr = False,
                           ts_ptr=None, STAGES: tl.constexpr = None):
    """pbuf[s] = x[:, range s] @ V'[range s] for 16 tokens; range s = CPP chunks of CA channels (split-K at
    small M for parallelism, one split at large M so the partials stay small). fp32-accurate: tf32x3 dots, or
    with ``X16`` (x is bf16 / fp16, exact in tf32) two tf32 dots against V' split as hi + lo (the third product of
    tf32x3, x's own low part, is zero there). ``NORM``: also nbuf[s, m] = Σ_k (x[m, k] / s_k)² over the range, the
    partials of the bound ||x/s||₂ (= ||x̃||₂) that :func:`quant_fast_kernel` normalises its emitted x̂ by.
    ``STAGES``: the software pipeline's depth over the CPP chunks (None: the launch's; 1 where CPP is 1: plain
    loads, no pipeline prologue). ``ts_ptr``: :func:`common._stamp` at the start (0) and the end (1)."""
    _stamp_start(ts_ptr)
    if PDL:  # quant_fast_kernel may start loading and rotating x meanwhile
        gdc_launch_dependents()
    pid_m = tl.program_id(0)
    sp = tl.program_id(1)
    rows = pid_m * BM + tl.arange(0, BM)
    offs_r = tl.arange(0, RP)
    part = tl.zeros((BM, RP), tl.float32)
    nrm = tl.zeros((BM,), tl.float32)
    for cc in tl.range(0, CPP, num_stages=STAGES):
        offs_k = (sp * CPP + cc) * CA + tl.arange(0, CA)
        kmask = offs_k < K
        x = tl.load(x_ptr + rows.to(tl.int64)[:, None] * stride_xm + offs_k[None, :] * stride_xk,
                    mask=(rows[:, None] < M) & kmask[None, :], other=0.0).to(tl.float32)
        v = tl.load(vp_ptr + offs_k.to(tl.int64)[:, None] * RP + offs_r[None, :], mask=kmask[:, None], other=0.0)
        if X16:
            vh, vl = _split_tf32(v)
            part = tl.dot(x, vl, tl.dot(x, vh, part, input_precision="tf32"), input_precision="tf32")
        else:
            part += tl.dot(x, v, input_precision="tf32x3")
        if NORM:
            if HAS_SMOOTH:
                xs = x * (1.0 / tl.load(smooth_ptr + offs_k, mask=kmask, other=1.0))[None, :]  # a bound: ~1 ulp
            else:
                xs = x
            nrm += tl.sum(xs * xs, axis=1)
    tl.store(pbuf_ptr + (sp * M + rows.to(tl.int64))[:, None] * RP + offs_r[None, :], part, mask=rows[:, None] < M)
    if NORM:
        tl.store(nbuf_ptr + sp * M + rows, nrm, mask=rows < M)
    _stamp(ts_ptr, 1)


@triton.jit
def _sylvester(n: tl.constexpr):
    """Unnormalised Sylvester Hadamard H_n (n <= 32) in registers: (-1)^popcount(i & j)."""
    i = tl.arange(0, n)[:, None]
    j = tl.arange(0, n)[None, :]
    v = i & j
    par = (v ^ (v >> 1) ^ (v >> 2) ^ (v >> 3) ^ (v >> 4)) & 1
    return (1 - 2 * par).to(tl.float32)


@triton.jit
def _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM: tl.constexpr, W: tl.constexpr, RP: tl.constexpr,
                  NCAP: tl.constexpr):
    """Σ_c pbuf[c, rows, offs_r] over the NCA partials ([BM, W] fp32), in a fixed order."""
    if NCAP > 0:
        cc = tl.arange(0, NCAP)
        ptrs = pbuf_ptr + (cc[:, None, None] * M + rows64[None, :, None]) * RP + offs_r[None, None, :]
        v = tl.load(ptrs, mask=(cc[:, None, None] < NCA) & rmask[None, :, None], other=0.0, cache_modifier=".cg")
        return tl.sum(v, axis=0)
    else:
        acc = tl.zeros((BM, W), tl.float32)
        for c in range(0, NCA):
            acc += tl.load(pbuf_ptr + (c * M + rows64)[:, None] * RP + offs_r[None, :], mask=rmask[:, None], other=0.0,
                           cache_modifier=".cg")  # L2: written by other programs (barrier) or launches
        return acc


@triton.jit
def quant_fast_kernel(
    x_ptr, stride_xm, stride_xk, smooth_ptr, vt_ptr, pbuf_ptr, out_ptr, scale_ptr, p_ptr, cnt_ptr,
    M, K, G, KP, R, NCA, hscale,
    BM: tl.constexpr, CH: tl.constexpr, A: tl.constexpr, C: tl.constexpr, RP: tl.constexpr, RC: tl.constexpr,
    HAS_SMOOTH: tl.constexpr, HAS_P: tl.constexpr, DEFLATE: tl.constexpr, USE_LIBDEVICE: tl.constexpr,
    SELF_P: tl.constexpr, NCAP: tl.constexpr = 0, BARRIER: tl.constexpr = False, PDL: tl.constexpr = False,
    LOG_HB: tl.constexpr = 0, RCP: tl.constexpr = False,
    xh_ptr=None, stride_xh=0, e2_ptr=None, nbuf_ptr=None,
    EMIT: tl.constexpr = False, E_FROM_NORM: tl.constexpr = False, KPERM: tl.constexpr = True, ts_ptr=None,
    V_EARLY: tl.constexpr = False,
):
    """Kernel 1, fast path: one program per (BM tokens, CH = A·C channels); A == 1 means no Hadamard.

    x̃ = (x / s)·H_b with H_b = H_A ⊗ H_C: X[a, c] -> H_A · X · H_C, a [BM·A, C] x [C, C] dot then a batched
    [A, A] x [A, C] dot per token (tf32x3: the ±1 entries are exact, x is split into two tf32 parts); or,
    with LOG_HB > 0 (``QuantConfig.butterfly``), the reference's own butterflies (x̃ bit-identical; at one
    token per program about a seventh of the dots' instructions in the sm_90 SASS, measured faster at 1-4). The
    deflation x̃ − p Vᵀ uses the fp16 V itself (exact in tf32 / fp32), read as Vᵀ ([RP, K] fp16, rank padded
    with zeros): tensor-core dots at BM >= 16, rank-RC slices of CUDA-core FMAs below (no 16-row padding).

    SELF_P: p = x̃ V from the rotated tiles themselves (the reference's own formula, no first launch). With one
    chunk (K <= CH) each rank slice of p is final at once: stored and deflated in the same pass over V. With
    BARRIER (K > CH, every program of the launch resident: the host sizes the grid to the SMs) each program
    publishes its partial p to pbuf[c], the programs of a row block meet at a counter barrier and sum the NCA
    partials in chunk order (deterministic). Otherwise p comes from quant_p_partial_kernel's NCA partials
    (NCAP: a power of two >= NCA read as one [NCAP, BM, width] tile and summed by a fixed reduction tree; 0:
    a sequential loop, for very many partials).
    PDL (programmatic dependent launch): the next launch (kernel 2) may start at once and prefetch its weights;
    when this launch itself follows quant_p_partial_kernel, x is loaded and rotated before waiting for it, and with
    V_EARLY (``QuantConfig.v_before_wait``) the deflation's rows of V too.
    EMIT: instead of the packed codes and scales, kernel 2's activation operand itself (:func:`_emit_xhat`).
    ``ts_ptr``: :func:`common._stamp` at the start (0), once x is rotated before the wait for the first launch (2),
    after that wait (1; the start without one) and at the end (3)."""
    _stamp_start(ts_ptr)
    _stamp(ts_ptr, 1)
    if PDL:
        gdc_launch_dependents()
    pid_m = tl.program_id(0)
    c = tl.program_id(1)
    rows = pid_m * BM + tl.arange(0, BM)
    rows64 = rows.to(tl.int64)
    rmask = rows < M
    offs_k = c * CH + tl.arange(0, CH)
    kmask = offs_k < K
    # LOG_HB > 0 (few tokens per program): butterflies take far fewer instructions than the two dots
    x = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale, BM, CH, LOG_HB,
                        HAS_SMOOTH, RCP)
    if LOG_HB == 0 and A > 1:
        hc = _sylvester(C)
        y = tl.dot(tl.reshape(x, (BM * A, C)), hc, input_precision="tf32x3")  # along c (H symmetric)
        ha = tl.broadcast_to(_sylvester(A)[None, :, :], (BM, A, A))
        y = tl.dot(ha, tl.reshape(y, (BM, A, C)), input_precision="tf32x3")  # along a, batched over tokens
        x = tl.reshape(y, (BM, CH)) * hscale
    if HAS_P and SELF_P:
        if BM >= 16:
            offs_r = tl.arange(0, RP)
            vt = _v_rows(vt_ptr, offs_r, offs_k, kmask, K).to(tl.float32)
            p = tl.dot(x, tl.trans(vt), input_precision="tf32x3")
            if BARRIER:
                tl.store(pbuf_ptr + (c * M + rows64[:, None]) * RP + offs_r[None, :], p, mask=rmask[:, None])
                _arrive_wait(cnt_ptr, pid_m, NCA)
                p = _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM, RP, RP, NCAP)
                _depart(cnt_ptr, pid_m, NCA)
            if c == 0:
                tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], p, mask=rmask[:, None] & (offs_r[None, :] < R))
            if DEFLATE:
                x = x - tl.dot(p, vt, input_precision="tf32x3")
        else:
            if BARRIER:  # publish the partial slices, meet, then the final slices
                for r0 in tl.static_range(0, RP, RC):
                    offs_rc = r0 + tl.arange(0, RC)
                    vc = _v_rows(vt_ptr, offs_rc, offs_k, kmask, K)
                    pc = tl.sum(x[:, None, :] * vc.to(tl.float32)[None, :, :], axis=2)
                    tl.store(pbuf_ptr + (c * M + rows64[:, None]) * RP + offs_rc[None, :], pc, mask=rmask[:, None])
                _arrive_wait(cnt_ptr, pid_m, NCA)
            d = tl.zeros((BM, CH), tl.float32)
            for r0 in tl.static_range(0, RP, RC):
                offs_rc = r0 + tl.arange(0, RC)
                vc = _v_rows(vt_ptr, offs_rc, offs_k, kmask, K)
                vc = vc.to(tl.float32)
                if BARRIER:
                    pc = _sum_partials(pbuf_ptr, rows64, rmask, offs_rc, M, NCA, BM, RC, RP, NCAP)
                else:
                    pc = tl.sum(x[:, None, :] * vc[None, :, :], axis=2)  # p = Vᵀx̃ of the original x̃
                if c == 0:
                    tl.store(p_ptr + rows64[:, None] * R + offs_rc[None, :], pc,
                             mask=rmask[:, None] & (offs_rc[None, :] < R))
                if DEFLATE:
                    d += tl.sum(pc[:, :, None] * vc[None, :, :], axis=1)
            if BARRIER:
                _depart(cnt_ptr, pid_m, NCA)
            x = x - d
    elif HAS_P:
        # V_EARLY: V's rows for the deflation do not depend on the first launch, so they are loaded before its
        # wait and their latency (a cold read of V) overlaps it (one [RP, CH] tile at BM >= 16, else the first
        # two rank slices, held in registers across the wait)
        offs_r = tl.arange(0, RP)
        if DEFLATE and V_EARLY and BM >= 16:
            vt = _v_rows(vt_ptr, offs_r, offs_k, kmask, K)
        elif DEFLATE and V_EARLY:
            v0 = _v_rows(vt_ptr, tl.arange(0, RC), offs_k, kmask, K)
            if RP > RC:
                v1 = _v_rows(vt_ptr, RC + tl.arange(0, RC), offs_k, kmask, K)
        _stamp_after(ts_ptr, 2, x)  # (x loaded and rotated: the work before the wait done)
        if PDL:
            gdc_wait()  # the p partials of quant_p_partial_kernel
            _stamp(ts_ptr, 1)
        # p = Σ of the partials in chunk order (deterministic), summed once per program: stored by chunk 0,
        # used by every chunk for the deflation (element-wise sums: a rank slice equals that slice of the whole)
        if not DEFLATE:
            if c == 0:
                pf = _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM, RP, RP, NCAP)
                tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], pf,
                         mask=rmask[:, None] & (offs_r[None, :] < R))
        elif BM >= 16:
            pf = _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM, RP, RP, NCAP)
            if c == 0:
                tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], pf,
                         mask=rmask[:, None] & (offs_r[None, :] < R))
            if not V_EARLY:
                vt = _v_rows(vt_ptr, offs_r, offs_k, kmask, K)
            x = x - tl.dot(pf, vt.to(tl.float32), input_precision="tf32x3")
        else:
            for r0 in tl.static_range(0, RP, RC):
                offs_rc = r0 + tl.arange(0, RC)
                pc = _sum_partials(pbuf_ptr, rows64, rmask, offs_rc, M, NCA, BM, RC, RP, NCAP)
                if c == 0:
                    tl.store(p_ptr + rows64[:, None] * R + offs_rc[None, :], pc,
                             mask=rmask[:, None] & (offs_rc[None, :] < R))
                if V_EARLY and r0 == 0:
                    vc = v0
                elif V_EARLY and r0 == RC:
                    vc = v1
                else:
                    vc = _v_rows(vt_ptr, offs_rc, offs_k, kmask, K)
                x = x - tl.sum(pc[:, :, None] * vc.to(tl.float32)[None, :, :], axis=1)
    if EMIT:
        _emit_xhat(x, rows, c, M, KP, NCA, xh_ptr, stride_xh, e2_ptr, nbuf_ptr, BM, CH, NCAP, USE_LIBDEVICE, RCP,
                   E_FROM_NORM, KPERM)
    else:
        _quantize_store(x, rows, c, M, G, KP, out_ptr, scale_ptr, BM, CH, USE_LIBDEVICE, RCP)
    _stamp(ts_ptr, 3)


@triton.jit
def _emit_xhat(xt, rows, c, M, KP, NCA, xh_ptr, stride_xh, e2_ptr, nbuf_ptr, BM: tl.constexpr, CH: tl.constexpr,
               NCAP: tl.constexpr, USE_LIBDEVICE: tl.constexpr, RCP: tl.constexpr, E_FROM_NORM: tl.constexpr,
               KPERM: tl.constexpr):
    """Eq. 2 on a [BM, CH] tile, stored as kernel 2's dequant-mode activation operand instead of packed bytes:
    ``x̂ = fp16(code · sx / 2^e[m])`` in the two nibble planes of :func:`act_prepass_kernel`
    (``xh[plane, m, 32·j + i]``, plane 0 = group 2j, plane 1 = group 2j + 1, each block in the dot's K order when
    ``KPERM``) and ``2^e[m]`` (1 where none) at ``e2[m]``. 2^e[m] is the power of two at or below a per-token bound
    on every scale: the largest scale of the row when the program holds all of K (one chunk), else
    ``||x/s||₂ = ||x̃||₂`` from the NORM partials of :func:`quant_p_partial_kernel` (summed in a fixed order, so every
    chunk of a token gets the same bits), which bounds every rotated, deflated value for orthonormal H and V: so
    ``|x̂| < 16`` never overflows fp16 and the bound of kernel 2's dequant mode holds with this 2^e[m]."""
    NG: tl.constexpr = CH // 32
    NB: tl.constexpr = CH // 64
    qi, scale = _int4_codes(tl.reshape(xt, (BM, NG, 32)), 2, USE_LIBDEVICE, RCP)  # [BM, NG, 32], [BM, NG]
    rmask = rows < M
    rows64 = rows.to(tl.int64)
    if E_FROM_NORM:  # the NORM partials nbuf[c, m]: the p partials' layout with one column
        nsum = _sum_partials(nbuf_ptr, rows64, rmask, tl.arange(0, 1), M, NCA, BM, 1, 1, NCAP)
        bound = tl.sqrt(tl.reshape(nsum, (BM,)))
    else:
        bound = tl.reduce(scale, 1, _nanmax)
    e, inv = _pow2_at_or_below(bound)
    xv = (qi.to(tl.float32) * (scale * inv[:, None])[:, :, None]).to(tl.float16)  # as kernel 2's _dq_act rounds
    t = tl.permute(tl.reshape(xv, (BM, NB, 2, 32)), (0, 1, 3, 2))  # [BM, NB, 32, plane]
    lo, hi = tl.split(t)
    if KPERM:
        lo = _kperm(lo, BM, NB)
        hi = _kperm(hi, BM, NB)
    else:
        lo = tl.reshape(lo, (BM, NB * 32))
        hi = tl.reshape(hi, (BM, NB * 32))
    offs = c * (CH // 2) + tl.arange(0, CH // 2)
    ptrs = xh_ptr + rows64[:, None] * stride_xh + offs[None, :]
    smask = rmask[:, None] & (offs[None, :] < KP)
    tl.store(ptrs, lo, mask=smask)
    tl.store(ptrs + tl.cast(M, tl.int64) * stride_xh, hi, mask=smask)
    if c == 0:
        tl.store(e2_ptr + rows, _pow2_or_one(e), mask=rmask)


@triton.jit
def _split_tf32(x):
    """x = hi + lo with hi its tf32 truncation: two tf32 dots against an exactly representable operand (±1,
    fp16) are then fp32-accurate (the third dot of tf32x3, hi·lo of the other operand, is zero)."""
    hi = (x.to(tl.int32, bitcast=True) & -8192).to(tl.float32, bitcast=True)
    return hi, x - hi


@triton.jit
def _dot_exact_rhs(x, b):
    """x @ b fp32-accurate where ``b`` is exact in tf32 (±1, fp16 values): x split by :func:`_split_tf32`, two
    tf32 dots."""
    hi, lo = _split_tf32(x)
    return tl.dot(hi, b, input_precision="tf32") + tl.dot(lo, b, input_precision="tf32")


@triton.jit
def _pad_rows(t, BM: tl.constexpr, W: tl.constexpr):
    """[BM, W] -> [2·BM, W]: ``t`` over BM zero rows (exact)."""
    return tl.reshape(tl.permute(tl.join(t, tl.zeros((BM, W), t.dtype)), (2, 0, 1)), (2 * BM, W))


@triton.jit
def _top_rows(t, BM: tl.constexpr, W: tl.constexpr):
    """[2·BM, W] -> its first BM rows."""
    top, _ = tl.split(tl.permute(tl.reshape(t, (2, BM, W)), (1, 2, 0)))
    return top


@triton.jit
def quant_tile_kernel(
    x_ptr, stride_xm, stride_xk, smooth_ptr, vt_ptr, pbuf_ptr, out_ptr, scale_ptr, p_ptr,
    M, K, G, KP, R, NCA, hscale,
    BM: tl.constexpr, A: tl.constexpr, RP: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_P: tl.constexpr,
    DEFLATE: tl.constexpr, USE_LIBDEVICE: tl.constexpr, NCAP: tl.constexpr = 0, RCP: tl.constexpr = False,
    SMOOTH_RECIP: tl.constexpr = False,
):
    """Kernel 1 for many tokens (``QuantConfig.transposed``): one program per (BM = 8 or 16 tokens, one Hadamard
    block of A·32 channels, A in {16, 32}), every step a 2-D tensor-core dot (the deflation's at BM = 8 over p
    padded with 8 zero rows: a dot takes at least 16).

    Channel k = 32·a + c of the block is held at tile position (c, a). x̃ = (x / s)·(H_A ⊗ H_32) is
    X·H_32 on the [BM·A, 32] view (along c), then the per-token transpose and ·H_A on the [BM·32, A] view
    (along a) -- no batched dot -- and the tile stays transposed: a 32-channel group (fixed a) is a column of
    each token's [32, A] tile, quantized there (Eq. 2) and transposed back only as packed bytes. The
    deflation x̃ − p·Vᵀ (Eq. 8) reads Vᵀ stored in the same (c, a) order. p = Σ of quant_p_partial_kernel's NCA
    partials (x V', V' offline-folded) in a fixed order; stored by chunk 0. The dots are two tf32 products
    (x split as hi + lo; ±1 and fp16 operands are exact in tf32): fp32-accurate, like quant_fast_kernel.
    ``RCP`` (the launch's choice): ``x / s`` and Eq. 2's ``g / scale`` as multiplies by per-channel / per-group
    IEEE reciprocals, which drops the per-element division (and its slow-path call) from the instruction stream
    (sm_90 SASS at 8 warps: 3,520 instead of 4,936 per thread; H100, K = 3072: 143 vs 175 µs at M = 8192, 23.7
    vs 29.3 µs at M = 1024); a code can then differ only where g / scale is within ~1 ulp of a .5 tie.
    ``SMOOTH_RECIP`` (whenever the host has them cached, :func:`_quant.smooth_reciprocal`): those per-channel
    reciprocals come ready, the same bits (sm_90 SASS at 8 tokens: 280 instructions per thread fewer).
    """
    C: tl.constexpr = 32
    CH: tl.constexpr = A * C
    pid_m = tl.program_id(0)
    ch = tl.program_id(1)
    rows = pid_m * BM + tl.arange(0, BM)
    rows64 = rows.to(tl.int64)
    rmask = rows < M
    offs_k = ch * CH + tl.arange(0, CH)
    kmask = offs_k < K
    x = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale, BM, CH, 0, HAS_SMOOTH,
                        RCP, SMOOTH_RECIP)
    hc = _sylvester(C)
    y = _dot_exact_rhs(tl.reshape(x, (BM * A, C)), hc)  # along c
    y = tl.reshape(tl.permute(tl.reshape(y, (BM, A, C)), (0, 2, 1)), (BM * C, A))  # rows (t, c), cols a
    ha = _sylvester(A)
    if A == 32:  # block 1024: hscale = 1/32 exactly, folded into H_A (a power-of-two scale commutes with the
        # dot's fp32 roundings: the same values; sm_90 SASS at 8 tokens: 104 instructions per thread fewer)
        y = _dot_exact_rhs(y, ha * 0.03125)  # along a
    else:
        y = _dot_exact_rhs(y, ha) * hscale  # along a
    y = tl.reshape(y, (BM, CH))  # column c·A + a holds channel 32·a + c
    if HAS_P:
        offs_r = tl.arange(0, RP)
        pf = _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM, RP, RP, NCAP)
        if ch == 0:
            tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], pf, mask=rmask[:, None] & (offs_r[None, :] < R))
        if DEFLATE:
            vt = _v_rows(vt_ptr, offs_r, offs_k, kmask, K)
            vt = vt.to(tl.float32)  # Vᵀ stored in the tile's (c, a) order (see _quant.folded_basis, transposed=True)
            if BM < 16:  # a dot takes >= 16 rows: p over zero rows, then the product's first BM rows
                y = y - _top_rows(_dot_exact_rhs(_pad_rows(pf, BM, RP), vt), BM, CH)
            else:
                y = y - _dot_exact_rhs(pf, vt)
    # Eq. 2 per (token, a): the group is the C = 32 entries of column a of the token's [C, A] tile
    qi, scale = _int4_codes(tl.reshape(y, (BM, C, A)), 1, USE_LIBDEVICE, RCP)  # [BM, C, A], [BM, A]
    # pack: groups (2j, 2j+1) = columns (2j, 2j+1) -> the low / high nibbles of bytes 32j + c
    lo, hi = tl.split(tl.reshape(qi, (BM, C, A // 2, 2)))
    byte = ((lo & 15) | ((hi & 15) << 4)).to(tl.uint8)  # [BM, C, A/2]
    byte = tl.reshape(tl.permute(byte, (0, 2, 1)), (BM, CH // 2))
    offs_b = ch * (CH // 2) + tl.arange(0, CH // 2)
    tl.store(out_ptr + rows64[:, None] * KP + offs_b[None, :], byte, mask=rmask[:, None] & (offs_b[None, :] < KP))
    offs_g = ch * A + tl.arange(0, A)
    tl.store(scale_ptr + rows64[:, None] * G + offs_g[None, :], scale, mask=rmask[:, None] & (offs_g[None, :] < G))


