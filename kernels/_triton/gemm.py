"""Kernel 2, the packed W4A4 GEMM with the rank-r branch and the bias in its epilogue (Eq. 9).

Exact path, :func:`w4a4_gemm_kernel` — ``Σ_g sx_g sw_g (x_g · w_g)`` with exact int8 tensor-core dots per
32-channel group (Hopper has no INT4 MMA; codes in [-8, 7] are exact in int8 and a 32-long dot fits int32),
then the rank-r branch ``p @ proj_up`` (tf32x3) and the bias in the epilogue. It is written "swapped"
(weights are the MMA's M side, tokens its N side), so the tiny M of action tokens costs no padding of the
weight stream. Split-K programs write fp32 partials; the last one to arrive for a tile sums them in split
order (deterministic) and writes the output.

Fast paths (selected by ``_api`` + ``_tuning``, documented error): :func:`w4a4_dq_gemm_kernel` (fp16
dequantize-then-dot, with :func:`act_prepass_kernel` as its optional activation pre-pass) and
:func:`dequant_rows_kernel` (many tokens: dequantize once, then one cuBLAS GEMM).
"""
from __future__ import annotations

import triton
import triton.language as tl

from .common import _nanmax, _stamp, _stamp_start, gdc_launch_dependents, gdc_wait


@triton.jit
def _prefetch_l2(ptrs):
    """Ask for the 128-byte lines at ``ptrs`` to be brought into L2 (no registers, no data dependence)."""
    tl.inline_asm_elementwise("prefetch.global.L2::evict_last [$1];\n\tmov.u32 $0, 0;", "=r,l", [ptrs],
                              dtype=tl.int32, is_pure=False, pack=1)


@triton.jit
def _unpack(b, USE_ASM: tl.constexpr):
    """uint8 tile -> (low-nibble codes, high-nibble codes) as int8 in [-8, 7]; 4 bytes per 32-bit op (the nibble
    mask and the xor with 8 as one lop3, LUT 0x6a = (a & b) ^ c)."""
    if USE_ASM:
        lo, hi = tl.inline_asm_elementwise(
            asm="""
            {
            .reg .b32 t;
            lop3.b32 t, $2, 0x0f0f0f0f, 0x08080808, 0x6a;
            add.u32 t, t, 0x78787878;
            xor.b32 $0, t, 0x80808080;
            shr.u32 t, $2, 4;
            lop3.b32 t, t, 0x0f0f0f0f, 0x08080808, 0x6a;
            add.u32 t, t, 0x78787878;
            xor.b32 $1, t, 0x80808080;
            }
            """,
            constraints="=r,=r,r",
            args=[b],
            dtype=(tl.int8, tl.int8),
            is_pure=True,
            pack=4,
        )
    else:
        bi = b.to(tl.int32)
        lo = bi & 15
        lo = tl.where(lo >= 8, lo - 16, lo).to(tl.int8)
        hi = (bi >> 4) & 15
        hi = tl.where(hi >= 8, hi - 16, hi).to(tl.int8)
    return lo, hi


# ================================================================================================ kernel 2
@triton.jit
def _block_acc(acc, wb, xb, j, jvalid, offs_n, offs_m, ws_ptr, xs_ptr, N, M, G, stride_xsm, USE_ASM: tl.constexpr):
    """acc[n, m] += Σ over the two groups of 32-byte block j: sw[g, n] · sx[m, g] · (w_g · x_g) (int8 MMA)."""
    wlo, whi = _unpack(wb, USE_ASM)
    xlo, xhi = _unpack(xb, USE_ASM)
    g0 = 2 * j
    g1 = 2 * j + 1
    nmask = offs_n < N
    mmask = offs_m < M
    v0 = jvalid & (g0 < G)
    v1 = jvalid & (g1 < G)
    sw0 = tl.load(ws_ptr + g0.to(tl.int64) * N + offs_n, mask=nmask & v0, other=0.0).to(tl.float32)
    sw1 = tl.load(ws_ptr + g1.to(tl.int64) * N + offs_n, mask=nmask & v1, other=0.0).to(tl.float32)
    sx0 = tl.load(xs_ptr + offs_m.to(tl.int64) * stride_xsm + g0, mask=mmask & v0, other=0.0)
    sx1 = tl.load(xs_ptr + offs_m.to(tl.int64) * stride_xsm + g1, mask=mmask & v1, other=0.0)
    d0 = tl.dot(wlo, tl.trans(xlo), out_dtype=tl.int32)
    d1 = tl.dot(whi, tl.trans(xhi), out_dtype=tl.int32)
    # int32 -> fp32 with one integer add (|d| <= 2048 < 2**22), folded into an fma with the weight scale:
    # fma(d + 1.5*2**23, sw, -1.5*2**23*sw) == round(d * sw) exactly
    if USE_ASM:
        f0 = (d0 + 0x4B400000).to(tl.float32, bitcast=True)
        f1 = (d1 + 0x4B400000).to(tl.float32, bitcast=True)
        t0 = tl.fma(f0, sw0[:, None], (sw0 * -12582912.0)[:, None])
        t1 = tl.fma(f1, sw1[:, None], (sw1 * -12582912.0)[:, None])
    else:  # the interpreter has no fused fma: plain conversion
        t0 = d0.to(tl.float32) * sw0[:, None]
        t1 = d1.to(tl.float32) * sw1[:, None]
    acc = tl.fma(t0, sx0[None, :], acc)
    acc = tl.fma(t1, sx1[None, :], acc)
    return acc


@triton.jit
def w4a4_gemm_kernel(
    xq_ptr, stride_xqm, xs_ptr, stride_xsm, wq_ptr, stride_wqn, ws_ptr,
    p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr, out_ptr, stride_om,
    part_ptr, cnt_ptr,
    M, N, NBLK, G, R, BLK_PER_SPLIT, NUM_M_TILES, SPLIT_K,
    BN: tl.constexpr, BM: tl.constexpr, IS_SPLIT: tl.constexpr, RP: tl.constexpr,
    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr, PREFETCH: tl.constexpr, KB: tl.constexpr, USE_ASM: tl.constexpr,
    PDL: tl.constexpr = False, EARLY: tl.constexpr = False, SPLIT_SUM: tl.constexpr = True,
    TRIGGER: tl.constexpr = False,
):
    """Kernel 2: y[m, n] = Σ_g sx[m,g] sw[g,n] Σ_{k∈g} cx[m,k] cw[n,k] + (p @ proj_up)[m, n] + bias[n]."""
    if TRIGGER:  # split_sum_kernel, launched as a programmatic dependent, may start now (it waits for this grid)
        gdc_launch_dependents()
    pid = tl.program_id(0)
    s = tl.program_id(1)
    pid_n = pid // NUM_M_TILES
    pid_m = pid % NUM_M_TILES
    n0 = pid_n * BN  # the tile's first output column
    offs_n = n0 + tl.arange(0, BN)
    offs_m = pid_m * BM + tl.arange(0, BM)
    offs_b = tl.arange(0, 32)
    nmask = offs_n < N
    mmask = offs_m < M
    w_rows = wq_ptr + offs_n.to(tl.int64)[:, None] * stride_wqn + offs_b[None, :]
    x_rows = xq_ptr + offs_m.to(tl.int64)[:, None] * stride_xqm + offs_b[None, :]
    j0 = s * BLK_PER_SPLIT
    j1 = tl.minimum(j0 + BLK_PER_SPLIT, NBLK)
    if PDL:  # launched before kernel 1 finished: wait for it before reading its outputs
        gdc_wait()
    if EARLY:  # the epilogue's loads first (after kernel 1 is done: p is its output)
        pt, bias = _epilogue_loads(s, n0, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    acc = tl.zeros((BN, BM), tl.float32)
    if PREFETCH:
        # two packed blocks in flight in registers while the current one is unpacked and multiplied
        wa = tl.load(w_rows + j0 * 32, mask=nmask[:, None] & (j0 < j1), other=0)
        xa = tl.load(x_rows + j0 * 32, mask=mmask[:, None] & (j0 < j1), other=0)
        wb = tl.load(w_rows + (j0 + 1) * 32, mask=nmask[:, None] & (j0 + 1 < j1), other=0)
        xb = tl.load(x_rows + (j0 + 1) * 32, mask=mmask[:, None] & (j0 + 1 < j1), other=0)
        for jj in range(0, BLK_PER_SPLIT):
            j = j0 + jj
            wn = tl.load(w_rows + (j + 2) * 32, mask=nmask[:, None] & (j + 2 < j1), other=0)
            xn = tl.load(x_rows + (j + 2) * 32, mask=mmask[:, None] & (j + 2 < j1), other=0)
            acc = _block_acc(acc, wa, xa, j, j < j1, offs_n, offs_m, ws_ptr, xs_ptr, N, M, G, stride_xsm, USE_ASM)
            wa = wb
            xa = xb
            wb = wn
            xb = xn
    else:
        # KB packed blocks per iteration; Triton's pipeliner (num_stages) streams them through shared memory
        for jj in range(0, tl.cdiv(BLK_PER_SPLIT, KB)):
            for kb in tl.static_range(0, KB):
                j = j0 + jj * KB + kb
                wa = tl.load(w_rows + j * 32, mask=nmask[:, None] & (j < j1), other=0)
                xa = tl.load(x_rows + j * 32, mask=mmask[:, None] & (j < j1), other=0)
                acc = _block_acc(acc, wa, xa, j, j < j1, offs_n, offs_m, ws_ptr, xs_ptr, N, M, G, stride_xsm, USE_ASM)

    if not EARLY:
        pt, bias = _epilogue_loads(s, n0, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    _split_epilogue(acc, s, pid, offs_n, offs_m, nmask, mmask, M, N, R, pt, bias, up_ptr, stride_upr,
                    out_ptr, stride_om, part_ptr, cnt_ptr, SPLIT_K, BN, BM, IS_SPLIT, RP, HAS_P, HAS_BIAS, SPLIT_SUM)


# ======================================================================================= kernel 2, dequant mode
# Fast path for small and mid M (selected by GemmConfig(mode="dequant")): big packed tiles per iteration, the
# nibbles dequantized to fp16 in registers and ONE fp16 tensor-core dot (fp32 accumulation) per K tile, no
# per-group epilogue. Numerics (bound documented in docs/kernels.md and _api.w4a4_gemm):
#   ŵ[n,k] = fp16(code_w · sw[g,n])                         (one rounding, rel. <= 2^-11; sw must be fp16)
#   x̂[m,k] = fp16(code_x · sx[m,g] / 2^e[m])                (one rounding, rel. <= 2^-11)
# where 2^e[m] is the power of two at or below the largest activation scale of token m within this split, so
# |x̂| < 16 never overflows fp16 (the products ŵ·x̂ are exact in fp32); acc·2^e[m] restores the scale exactly.
@triton.jit
def _dq_weight(b, s_lo, s_hi, USE_ASM: tl.constexpr):
    """uint8 weight bytes + fp16 scales (per element, broadcast) of the two groups -> fp16(code · s).

    GPU: per 4 bytes (8 codes) one prmt puts bytes (0, 2, 1, 3) in place so that each 32-bit lop3 ((t & mask) ^
    magic, LUT 0x6a: ptxas does not fuse the and / xor pair itself) yields an fp16 pair (elements 2i, 2i+1): low
    nibbles as 1024 + (n ^ 8) = 1032 + code (minus 1032: exact), high
    nibbles as 1024 + 16·(n ^ 8) (times 1/16 minus 72: exact, one fma); then one rounding multiply by the
    pair's scales. Triton packs the operands per element (4 elements per call, fp16 two to a register), so
    this holds for any register layout (elements of one call may come from different rows)."""
    if USE_ASM:
        lo, hi = tl.inline_asm_elementwise(
            asm="""
            {
            .reg .b32 t, u, c, k, m, a;
            mov.b32 k, 0x64086408;
            mov.b32 m, 0x2c002c00;
            mov.b32 a, 0xd480d480;
            prmt.b32 t, $4, 0, 0x3120;
            shr.u32 u, t, 8;
            lop3.b32 c, t, 0x000f000f, 0x64086408, 0x6a;
            sub.rn.f16x2 c, c, k;
            mul.rn.f16x2 $0, c, $5;
            lop3.b32 c, u, 0x000f000f, 0x64086408, 0x6a;
            sub.rn.f16x2 c, c, k;
            mul.rn.f16x2 $1, c, $6;
            lop3.b32 c, t, 0x00f000f0, 0x64806480, 0x6a;
            fma.rn.f16x2 c, c, m, a;
            mul.rn.f16x2 $2, c, $7;
            lop3.b32 c, u, 0x00f000f0, 0x64806480, 0x6a;
            fma.rn.f16x2 c, c, m, a;
            mul.rn.f16x2 $3, c, $8;
            }
            """,
            constraints="=r,=r,=r,=r,r,r,r,r,r",
            args=[b, s_lo, s_hi],
            dtype=(tl.float16, tl.float16),
            is_pure=True,
            pack=4,
        )
    else:
        bi = b.to(tl.int32)
        lo = ((bi & 15) ^ 8) - 8  # two's-complement nibble -> code in [-8, 7]
        hi = (((bi >> 4) & 15) ^ 8) - 8
        lo = lo.to(tl.float16) * s_lo  # exact product rounded once to fp16 (interpreter: numpy half)
        hi = hi.to(tl.float16) * s_hi
    return lo, hi


@triton.jit
def _kperm(t, R: tl.constexpr, NB: tl.constexpr):
    """[R, NB, 32] -> [R, NB·32] with each 32-byte block's K order permuted (physical byte 8c + 4s + 2h + p ->
    dot index 16s + 8h + 2c + p): the elements one thread holds in the fp16 tensor-core A fragment (columns
    2c, 2c+1, 2c+8, 2c+9 of each k16 step, c = lane % 4) are then 8 contiguous bytes of a row, read from shared
    memory in one 64-bit load instead of four 16-bit ones. Both operands get the same permutation, so the
    dot product over K is unchanged."""
    t = tl.reshape(t, (R, NB, 4, 2, 2, 2))
    t = tl.permute(t, (0, 1, 3, 4, 2, 5))
    return tl.reshape(t, (R, NB * 32))


@triton.jit
def _dq_weight_tile(wb, swlo, swhi, BN: tl.constexpr, NB: tl.constexpr, KPERM: tl.constexpr, USE_ASM: tl.constexpr):
    """[BN, NB, 32] weight bytes + [BN, NB] fp16 scales -> the two nibble planes as fp16 [BN, NB·32] dot operands,
    in the fragment's K order when ``KPERM`` (:func:`_kperm`), else the packed order."""
    wlo, whi = _dq_weight(wb, tl.broadcast_to(swlo[:, :, None], (BN, NB, 32)),
                          tl.broadcast_to(swhi[:, :, None], (BN, NB, 32)), USE_ASM)
    if KPERM:
        return _kperm(wlo, BN, NB), _kperm(whi, BN, NB)
    return tl.reshape(wlo, (BN, NB * 32)), tl.reshape(whi, (BN, NB * 32))


@triton.jit
def _dq_act(b, s_lo, s_hi):
    """uint8 activation bytes + fp32 (normalised) scales -> fp16 values, one rounding (fp32 math)."""
    bi = b.to(tl.int32)
    # (nibble ^ 8) | 0x4B400000 is the fp32 1.5·2^23 + code + 8: integer -> float without I2F
    lo = ((bi & 15) ^ 0x4B400008).to(tl.float32, bitcast=True) - 12582920.0
    hi = (((bi >> 4) & 15) ^ 0x4B400008).to(tl.float32, bitcast=True) - 12582920.0
    return (lo * s_lo).to(tl.float16), (hi * s_hi).to(tl.float16)


@triton.jit
def _load_act_block(x_base, xs_row, jb, jv, vlo, vhi, mmask):
    """Packed activation blocks ``jb`` of BM tokens ([BM, NB, 32] bytes) and their two groups' fp32 scales
    (low nibbles: group 2j, high: 2j + 1; ``vlo`` / ``vhi`` say which exist)."""
    xb = tl.load(x_base + (jb * 32)[None, :, None], mask=mmask[:, None, None] & jv[None, :, None], other=0)
    xs_g = xs_row + 2 * jb[None, :]
    sxlo = tl.load(xs_g, mask=mmask[:, None] & vlo[None, :], other=0.0)
    sxhi = tl.load(xs_g + 1, mask=mmask[:, None] & vhi[None, :], other=0.0)
    return xb, sxlo, sxhi


@triton.jit
def _dq_act_tile(xb, sxlo, sxhi, inv, BM: tl.constexpr, NB: tl.constexpr, KPERM: tl.constexpr):
    """x̂ = fp16(code · sx / 2^e[m]) of :func:`_load_act_block`'s tile (``inv`` = 1 / 2^e per token), as the two
    nibble planes [BM, NB·32] in the dot's K order (:func:`_kperm` when ``KPERM``): the one activation dequantize
    of kernel 2's fused loop and of :func:`act_prepass_kernel`, so both give the same bits."""
    xlo, xhi = _dq_act(xb, (sxlo * inv[:, None])[:, :, None], (sxhi * inv[:, None])[:, :, None])
    if KPERM:
        return _kperm(xlo, BM, NB), _kperm(xhi, BM, NB)
    return tl.reshape(xlo, (BM, NB * 32)), tl.reshape(xhi, (BM, NB * 32))


@triton.jit
def _pow2_or_one(e):
    """2^e from its fp32 exponent bits ``e``; 1 where there is none (0, inf / NaN)."""
    return tl.where((e != 0) & (e != 0x7F800000), e.to(tl.float32, bitcast=True), 1.0)


@triton.jit
def _epilogue_loads(s, n0, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr,
                    EARLY: tl.constexpr, USE_ASM: tl.constexpr, BN: tl.constexpr, BM: tl.constexpr,
                    RP: tl.constexpr, HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr):
    """The small epilogue operands of split 0, p [BM, RP] and the bias [BN], in their stored dtypes (other
    splits: every lane masked off, no memory traffic). ``EARLY`` (issued before the main loop): their latency
    hides behind the weight stream instead of adding to the program's chain, and proj_up's lines (the large
    operand, kept out of registers) are prefetched into L2 for the epilogue's load."""
    first = s == 0
    if HAS_P:
        offs_r = tl.arange(0, RP)
        pt = tl.load(p_ptr + offs_m.to(tl.int64)[:, None] * stride_pm + offs_r[None, :],
                     mask=mmask[:, None] & (offs_r[None, :] < R) & first, other=0.0)
        if EARLY and USE_ASM:  # (the interpreter has no inline asm: no prefetch there)
            if first:
                UPL: tl.constexpr = BN // 64 if BN >= 64 else 1  # 128-byte lines of one fp16 row
                rr = tl.minimum(tl.arange(0, RP), R - 1).to(tl.int64)
                cols = tl.minimum(n0 + tl.arange(0, UPL) * 64, N - 1)
                _prefetch_l2(up_ptr + rr[:, None] * stride_upr + cols[None, :])
    else:
        pt = tl.zeros((BM, RP), tl.float32)
    if HAS_BIAS:
        bias = tl.load(bias_ptr + offs_n, mask=nmask & first, other=0.0)
    else:
        bias = tl.zeros((BN,), tl.float32)
    return pt, bias


@triton.jit
def _split_epilogue(acc, s, pid, offs_n, offs_m, nmask, mmask, M, N, R, pt, bias, up_ptr, stride_upr,
                    out_ptr, stride_om, part_ptr, cnt_ptr, SPLIT_K,
                    BN: tl.constexpr, BM: tl.constexpr, IS_SPLIT: tl.constexpr, RP: tl.constexpr,
                    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr, SPLIT_SUM: tl.constexpr = True):
    """Rank-r branch + bias (split 0 only; p and the bias from :func:`_epilogue_loads`), then the store or, split, the
    fp32 partial and the deterministic last-arriver sum (``SPLIT_SUM``; else :func:`split_sum_kernel` sums)."""
    if s == 0:
        if HAS_P:
            offs_r = tl.arange(0, RP)
            up = tl.load(up_ptr + offs_r[:, None].to(tl.int64) * stride_upr + offs_n[None, :],
                         mask=(offs_r[:, None] < R) & nmask[None, :], other=0.0).to(tl.float32)
            acc += tl.dot(tl.trans(up), tl.trans(pt.to(tl.float32)), input_precision="tf32x3")
        if HAS_BIAS:
            acc += bias.to(tl.float32)[:, None]
    omask = nmask[:, None] & mmask[None, :]
    o_ptrs = out_ptr + offs_m.to(tl.int64)[None, :] * stride_om + offs_n[:, None]
    if not IS_SPLIT:
        tl.store(o_ptrs, acc.to(out_ptr.dtype.element_ty), mask=omask)
    else:
        # fp32 partial of split s at part[s, m, n]; the last program to arrive sums splits 0..S-1 in order
        pp = part_ptr + offs_m.to(tl.int64)[None, :] * N + offs_n[:, None]
        MN = tl.cast(M, tl.int64) * N
        tl.store(pp + s * MN, acc, mask=omask)
        if SPLIT_SUM:
            _last_arriver_sum(pp, o_ptrs, omask, cnt_ptr + pid, MN, SPLIT_K, out_ptr.dtype.element_ty, BN, BM)


@triton.jit
def _last_arriver_sum(pp, o_ptrs, omask, cnt, MN, SPLIT_K, out_ty: tl.constexpr, BN: tl.constexpr, BM: tl.constexpr):
    """After every split stored its partial at ``pp + s·MN``: the last program of the tile to count itself in sums
    splits 0..S-1 in order, stores the output and resets the counter."""
    tl.debug_barrier()
    old = tl.atomic_add(cnt, 1, sem="acq_rel", scope="gpu")
    if old == SPLIT_K - 1:
        tl.store(o_ptrs, _sum_splits(pp, omask, MN, SPLIT_K, BN, BM).to(out_ty), mask=omask)
        tl.atomic_xchg(cnt, 0, sem="relaxed", scope="gpu")


@triton.jit
def _sum_splits(pp, mask, MN, SPLIT_K, R: tl.constexpr, C: tl.constexpr):
    """Σ_{s=0..S-1} pp[s·MN] ([R, C] fp32 partials, read from L2) added in split order from 0.0, four loads in flight
    per round: the one order both split-K sums use, so that they give the same bits."""
    tot = tl.zeros((R, C), tl.float32)
    for ss0 in range(0, SPLIT_K, 4):
        for q in tl.static_range(4):
            ss = ss0 + q
            live = ss < SPLIT_K
            v = tl.load(pp + ss * MN, mask=mask & live, other=0.0, cache_modifier=".cg")
            tot = tl.where(live, tot + v, tot)
    return tot


@triton.jit
def split_sum_kernel(part_ptr, out_ptr, stride_om, M, N, SPLIT_K, BN: tl.constexpr, BM: tl.constexpr,
                     PDL: tl.constexpr = False):
    """out[m, n] = Σ_{s=0..S-1} part[s, m, n] (:func:`_sum_splits`, as the last-arriver sum: the same bits), for
    ``GemmConfig(reduce_launch=True)``; ``PDL``: launched while kernel 2 runs, waiting for it here."""
    offs_n = tl.program_id(0) * BN + tl.arange(0, BN)
    offs_m = tl.program_id(1) * BM + tl.arange(0, BM)
    mask = (offs_m < M)[:, None] & (offs_n < N)[None, :]
    pp = part_ptr + offs_m.to(tl.int64)[:, None] * N + offs_n[None, :]
    MN = tl.cast(M, tl.int64) * N
    if PDL:
        gdc_wait()
    tot = _sum_splits(pp, mask, MN, SPLIT_K, BM, BN)
    tl.store(out_ptr + offs_m.to(tl.int64)[:, None] * stride_om + offs_n[None, :], tot.to(out_ptr.dtype.element_ty),
             mask=mask)


@triton.jit
def _split_exponent(xs_row, mmask, j0, j1, G, BLK_PER_SPLIT, BM: tl.constexpr, NB: tl.constexpr, GP: tl.constexpr):
    """(exponent bits of 2^e, 1 / 2^e) per token: the power of two at or below the largest activation scale of the
    split's groups [2·j0, 2·j1) (inf / NaN / 0: none, 1). One [BM, GP] load when the split's scales fit GP
    (host side), else a loop in the main loop's [BM, NB] tile shape."""
    if GP > 0:  # the split's 2·BLK_PER_SPLIT <= GP scales per token in one load (no loop in the chain)
        gg = 2 * j0 + tl.arange(0, GP)
        sg = tl.load(xs_row + gg[None, :], mask=mmask[:, None] & ((gg < 2 * j1) & (gg < G))[None, :], other=0.0)
        smax = tl.reduce(sg, 1, _nanmax)
    else:
        offs_j = tl.arange(0, NB)
        smax2 = tl.zeros((BM, NB), tl.float32)
        for it in range(0, tl.cdiv(BLK_PER_SPLIT, NB)):
            jb = j0 + it * NB + offs_j
            glo = 2 * jb
            sa = tl.load(xs_row + glo[None, :], mask=mmask[:, None] & ((jb < j1) & (glo < G))[None, :], other=0.0)
            sb = tl.load(xs_row + glo[None, :] + 1, mask=mmask[:, None] & ((jb < j1) & (glo + 1 < G))[None, :],
                         other=0.0)
            smax2 = _nanmax(smax2, _nanmax(sa, sb))
        smax = tl.reduce(smax2, 1, _nanmax)
    return _pow2_at_or_below(smax)


@triton.jit
def _pow2_at_or_below(v):
    """(exponent bits ``e`` of the power of two at or below ``v`` >= 0, 1 / 2^e); 1 / 2^e = 1 where there is none
    (0, inf / NaN: see :func:`_pow2_or_one`)."""
    e = v.to(tl.int32, bitcast=True) & 0x7F800000
    ok = (e != 0) & (e != 0x7F800000)
    return e, tl.where(ok, (0x7F000000 - e).to(tl.float32, bitcast=True), 1.0)


@triton.jit
def act_prepass_kernel(xq_ptr, stride_xqm, xs_ptr, stride_xsm, xh_ptr, stride_xh, e2_ptr, M, G, NBLK, BLK_PER_SPLIT,
                       BM: tl.constexpr, NB: tl.constexpr, KPERM: tl.constexpr, GP: tl.constexpr):
    """Kernel 2's activation operand, once per launch (``GemmConfig(act_prepass=True)``): for BM tokens and one K
    split, x̂ = fp16(code · sx / 2^e[m]) exactly as the fused dequant loop computes it, stored as two fp16 planes
    ``xh[plane, m, 32·j + i]`` (plane 0: the low nibbles (group 2j) of packed block j, plane 1: the high
    nibbles), each block's 32 values in the dot's K order (:func:`_kperm` when ``KPERM``), and 2^e[m] (1 where
    none) at ``e2[split, m]`` in fp32. Walks the split NB blocks at a time."""
    pid_m = tl.program_id(0)
    s = tl.program_id(1)
    offs_m = pid_m * BM + tl.arange(0, BM)
    mmask = offs_m < M
    offs_m64 = offs_m.to(tl.int64)
    j0 = s * BLK_PER_SPLIT
    j1 = tl.minimum(j0 + BLK_PER_SPLIT, NBLK)
    xs_row = xs_ptr + offs_m64[:, None] * stride_xsm
    e, inv = _split_exponent(xs_row, mmask, j0, j1, G, BLK_PER_SPLIT, BM, NB, GP)
    p2 = _pow2_or_one(e)
    tl.store(e2_ptr + s * M + offs_m, p2, mask=mmask)
    offs_j = tl.arange(0, NB)
    offs_i = tl.arange(0, 32)
    offs_c = tl.arange(0, NB * 32)
    x_base = xq_ptr + offs_m64[:, None, None] * stride_xqm + offs_i[None, None, :]
    lo_row = xh_ptr + offs_m64[:, None] * stride_xh
    hi_row = lo_row + tl.cast(M, tl.int64) * stride_xh
    for it in range(0, tl.cdiv(BLK_PER_SPLIT, NB)):
        jb = j0 + it * NB + offs_j
        jv = jb < j1
        xb, sxlo, sxhi = _load_act_block(x_base, xs_row, jb, jv, jv & (2 * jb < G), jv & (2 * jb + 1 < G), mmask)
        xlo, xhi = _dq_act_tile(xb, sxlo, sxhi, inv, BM, NB, KPERM)
        cols = (j0 + it * NB) * 32 + offs_c
        cm = mmask[:, None] & (cols < j1 * 32)[None, :]
        tl.store(lo_row + cols[None, :], xlo, mask=cm)
        tl.store(hi_row + cols[None, :], xhi, mask=cm)


@triton.jit
def _mma_done(acc):
    """``acc`` as it is, through an op that is not a dot, so that Triton waits for the dots that wrote it here, at the
    end of the K step. Without it Triton 3.6 leaves the step's last dot in flight across the loop's back edge, and
    the next step's dequantize rewrites that dot's A-operand registers before the tensor core has read them
    (undefined in PTX; on the GPU 8 weight rows of one warp came out wrong on one to three tiles a launch;
    triton-lang/triton#9433). ``benchmarks/kernels_sass.py`` finds such writes in the machine code. The move costs
    nothing (ptxas drops it); the wait costs the overlap of that dot with the next step's loads."""
    return tl.inline_asm_elementwise("mov.b32 $0, $1;", "=r,r", [acc], dtype=tl.float32, is_pure=True, pack=1)


@triton.jit
def _dq_load_weights(w_base, ws_ptr, it, j0, j1, offs_j, offs_n, nmask, N, G, NB: tl.constexpr,
                     EVEN: tl.constexpr = False, w_desc=None, n0=0, TMA: tl.constexpr = False):
    """K step ``it`` of the split's weights: the [BN, NB, 32] packed bytes and the two groups' fp16 scales
    [BN, NB] (low nibbles: group 2j, high: 2j + 1), and which blocks / groups exist. ``EVEN`` (host side: the
    tile's rows and every split's blocks and groups all exist): no masks. ``TMA``: the bytes through the tensor
    descriptor ``w_desc`` over the packed weights as [N, blocks, 32] (one bulk copy per step instead of 16-byte
    copies per thread); rows and blocks past the tensor come as zeros, which is what the masked load gives (a step
    never crosses a split: ``BLK_PER_SPLIT`` is a multiple of ``NB``)."""
    jb = j0 + it * NB + offs_j
    glo = 2 * jb
    ws_g = ws_ptr + glo.to(tl.int64)[None, :] * N + offs_n[:, None]
    if TMA:
        wb = w_desc.load([n0, j0 + it * NB, 0])
    if EVEN:
        jv = jb >= 0  # all true (the shape of the masks the callers take)
        vlo = jv
        vhi = jv
        if not TMA:
            wb = tl.load(w_base + (jb * 32)[None, :, None])
        swlo = tl.load(ws_g)
        swhi = tl.load(ws_g + N)
    else:
        jv = jb < j1
        vlo = jv & (glo < G)
        vhi = jv & (glo + 1 < G)
        if not TMA:
            wb = tl.load(w_base + (jb * 32)[None, :, None], mask=nmask[:, None, None] & jv[None, :, None], other=0)
        swlo = tl.load(ws_g, mask=nmask[:, None] & vlo[None, :], other=0.0)
        swhi = tl.load(ws_g + N, mask=nmask[:, None] & vhi[None, :], other=0.0)
    return wb, swlo, swhi, jb, jv, vlo, vhi


@triton.jit
def _dq_step(acc, e, inv, wb, swlo, swhi, jb, jv, vlo, vhi, it, j0, j1, x_base, xs_row, xh_row, offs_c, mmask, M,
             stride_xqm, BN: tl.constexpr, BM: tl.constexpr, NB: tl.constexpr, USE_ASM: tl.constexpr,
             KPERM: tl.constexpr, ONLINE_SCALE: tl.constexpr, ACT_PREPASS: tl.constexpr, EVEN: tl.constexpr = False):
    """One K step of the dequant loop on weights from :func:`_dq_load_weights`: the activation tile (x̂ planes as
    stored by the pre-pass / kernel 1, or packed codes dequantized here, the running exponent raised first with
    ``ONLINE_SCALE``), both operands in the dot's K order, and the two nibble planes' fp16 dots into ``acc``."""
    if ACT_PREPASS:  # x̂ planes as stored by act_prepass_kernel (already in the dot's K order)
        wlo, whi = _dq_weight_tile(wb, swlo, swhi, BN, NB, KPERM, USE_ASM)
        cols = (j0 + it * NB) * 32 + offs_c
        if EVEN:
            cm = mmask[:, None] & (cols >= 0)[None, :]  # every column in range: the token mask only
        else:
            cm = mmask[:, None] & (cols < j1 * 32)[None, :]
        xlo = tl.load(xh_row + cols[None, :], mask=cm, other=0.0)
        xhi = tl.load(xh_row + tl.cast(M, tl.int64) * stride_xqm + cols[None, :], mask=cm, other=0.0)
    else:
        xb, sxlo, sxhi = _load_act_block(x_base, xs_row, jb, jv, vlo, vhi, mmask)
        if ONLINE_SCALE:
            # scales are >= 0 or NaN: their bit patterns order like their values (NaN above inf)
            bits = tl.maximum(sxlo.to(tl.int32, bitcast=True), sxhi.to(tl.int32, bitcast=True)) & 0x7F800000
            e_new = tl.maximum(e, tl.max(bits, axis=1))
            grow = (e != 0) & (e_new != e) & (e_new != 0x7F800000)
            if tl.max(grow.to(tl.int32), axis=0) > 0:  # rare after the first tiles: acc * 2^(e - e_new), exact
                d = e_new - e  # > 0, a multiple of 2^23
                f = tl.where(d < 0x3F800000, (0x3F800000 - d).to(tl.float32, bitcast=True), 0.0)
                acc = acc * tl.where(grow, f, 1.0)[None, :]
            e = tl.where(e_new == 0x7F800000, e, e_new)  # inf / NaN scales: keep e, the NaN propagates
            ok = e != 0
            inv = tl.where(ok, (0x7F000000 - e).to(tl.float32, bitcast=True), 1.0)
        wlo, whi = _dq_weight_tile(wb, swlo, swhi, BN, NB, KPERM, USE_ASM)
        xlo, xhi = _dq_act_tile(xb, sxlo, sxhi, inv, BM, NB, KPERM)  # the weights' K order
    acc = tl.dot(wlo, tl.trans(xlo), acc)  # lo and hi nibble planes in two dots
    acc = tl.dot(whi, tl.trans(xhi), acc)
    if USE_ASM:  # (the interpreter has no inline asm, and no asynchronous dots)
        acc = _mma_done(acc)
    return acc, e, inv


@triton.jit
def w4a4_dq_gemm_kernel(
    xq_ptr, stride_xqm, xs_ptr, stride_xsm, wq_ptr, stride_wqn, ws_ptr,
    p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr, out_ptr, stride_om,
    part_ptr, cnt_ptr,
    M, N, NBLK, G, R, BLK_PER_SPLIT, NUM_M_TILES, SPLIT_K,
    BN: tl.constexpr, BM: tl.constexpr, NB: tl.constexpr, IS_SPLIT: tl.constexpr, RP: tl.constexpr,
    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr, USE_ASM: tl.constexpr, KPERM: tl.constexpr,
    PDL: tl.constexpr = False, ONLINE_SCALE: tl.constexpr = False,
    EARLY: tl.constexpr = False, GP: tl.constexpr = 0, ACT_PREPASS: tl.constexpr = False,
    PEEL: tl.constexpr = 0, EVEN: tl.constexpr = False, SPLIT_SUM: tl.constexpr = True,
    TRIGGER: tl.constexpr = False, ts_ptr=None, w_desc=None, TMA: tl.constexpr = False,
):
    """Kernel 2, dequant mode: y ≈ Σ_k ŵ[n,k] x̂[m,k] · 2^e[m] + (p @ proj_up)[m, n] + bias[n].

    Each iteration loads NB packed 32-byte blocks (64·NB codes) of BN weight rows and BM tokens, dequantizes
    both to fp16 in registers (identical K order for both operands: the pair-plane layout needs no permute)
    and issues one fp16 dot with fp32 accumulation. BLK_PER_SPLIT is a multiple of NB (host side).

    ``ACT_PREPASS``: x̂ and 2^e come ready from :func:`act_prepass_kernel` — ``xq_ptr`` is then its fp16
    ``[2, M, stride_xqm]`` plane workspace and ``xs_ptr`` its fp32 ``[SPLIT_K, M]`` powers of two — so the
    activation tile goes from memory through shared memory into the tensor core as it is (no dequantize, store
    and fence per step); same x̂ values and dot order, so the result is bit-identical to the fused path. The
    split's 2^e is at ``xs_ptr + s·stride_xsm + m``: ``stride_xsm = M`` after the pre-pass, 0 when kernel 1
    emitted x̂ with one 2^e per token (``quant_fast_kernel(EMIT=True)``).

    ``PEEL`` (0-2, at most the split's K steps, host side): the first ``PEEL`` K steps are taken out of the loop and
    their weights (which do not depend on kernel 1) are loaded first, before the ``PDL`` wait and the exponent pass,
    so that their HBM latency overlaps kernel 1 (and that pass) instead of following it; a one-step split streams
    all its weights that way. Same values, same dot order: bit-identical.

    ``SPLIT_SUM`` (split K): the last program of each tile sums the splits' fp32 partials; off, the programs only
    store them and :func:`split_sum_kernel` sums (``GemmConfig.reduce_launch``; ``TRIGGER`` lets it launch early,
    as a programmatic dependent). Both paths of both kernels.

    ``TMA`` (``GemmConfig.tma``): the weight bytes through the tensor descriptor ``w_desc`` ([N, blocks, 32] over
    ``wq_ptr``'s bytes, block [BN, NB, 32]), the scales and activations as before: the same bytes, bit-identical.

    ``ts_ptr``: :func:`common._stamp` at the start (0), after the PDL wait (1), after the K loop (2) and at the end (3).
    """
    _stamp_start(ts_ptr)
    if TRIGGER:  # split_sum_kernel, launched as a programmatic dependent, may start now (it waits for this grid)
        gdc_launch_dependents()
    pid = tl.program_id(0)
    s = tl.program_id(1)
    pid_n = pid // NUM_M_TILES
    pid_m = pid % NUM_M_TILES
    n0 = pid_n * BN  # the tile's first output column
    offs_n = n0 + tl.arange(0, BN)
    offs_m = pid_m * BM + tl.arange(0, BM)
    nmask = offs_n < N
    mmask = offs_m < M
    offs_m64 = offs_m.to(tl.int64)
    j0 = s * BLK_PER_SPLIT
    j1 = tl.minimum(j0 + BLK_PER_SPLIT, NBLK)
    offs_j = tl.arange(0, NB)
    offs_i = tl.arange(0, 32)
    w_base = wq_ptr + offs_n.to(tl.int64)[:, None, None] * stride_wqn + offs_i[None, None, :]
    if PEEL >= 1:  # the first steps' weights: independent of kernel 1, so before the wait
        wb0, swlo0, swhi0, jb0, jv0, vlo0, vhi0 = _dq_load_weights(w_base, ws_ptr, 0, j0, j1, offs_j, offs_n, nmask,
                                                                   N, G, NB, EVEN, w_desc, n0, TMA)
    if PEEL >= 2:
        wb1, swlo1, swhi1, jb1, jv1, vlo1, vhi1 = _dq_load_weights(w_base, ws_ptr, 1, j0, j1, offs_j, offs_n, nmask,
                                                                   N, G, NB, EVEN, w_desc, n0, TMA)
    if PDL:  # launched before kernel 1 finished: wait for it before reading its outputs
        gdc_wait()
    _stamp(ts_ptr, 1)
    if EARLY:  # the epilogue's loads first (after kernel 1 is done: p is its output)
        pt, bias = _epilogue_loads(s, n0, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    # per-token power of two 2^e at or below the largest activation scale of this split's groups, divided out of
    # x̂ (|x̂| < 16: never overflows fp16) and restored on the accumulator (exact). ONLINE_SCALE: a running
    # exponent, raised as larger scales appear, the accumulator rescaled by the exact power of two then
    # (flash-attention style; no pre-pass). Otherwise a first pass over the split's scales finds it: one [BM, GP]
    # load when the split's groups fit GP (host side), else a loop in the main loop's [BM, NB] tile shape.
    xs_row = xs_ptr + offs_m64[:, None] * stride_xsm
    e = tl.zeros((BM,), tl.int32)  # exponent bits of 2^e (ONLINE_SCALE: 0 = none yet)
    inv = tl.full((BM,), 1.0, tl.float32)
    if not ONLINE_SCALE and not ACT_PREPASS:
        e, inv = _split_exponent(xs_row, mmask, j0, j1, G, BLK_PER_SPLIT, BM, NB, GP)

    x_base = xq_ptr + offs_m64[:, None, None] * stride_xqm + offs_i[None, None, :]
    xh_row = xq_ptr + offs_m64[:, None] * stride_xqm  # ACT_PREPASS: the lo plane's rows (hi: + M·stride)
    offs_c = tl.arange(0, NB * 32)
    acc = tl.zeros((BN, BM), tl.float32)
    if PEEL >= 1:
        acc, e, inv = _dq_step(acc, e, inv, wb0, swlo0, swhi0, jb0, jv0, vlo0, vhi0, 0, j0, j1, x_base, xs_row,
                               xh_row, offs_c, mmask, M, stride_xqm, BN, BM, NB, USE_ASM, KPERM, ONLINE_SCALE,
                               ACT_PREPASS, EVEN)
    if PEEL >= 2:
        acc, e, inv = _dq_step(acc, e, inv, wb1, swlo1, swhi1, jb1, jv1, vlo1, vhi1, 1, j0, j1, x_base, xs_row,
                               xh_row, offs_c, mmask, M, stride_xqm, BN, BM, NB, USE_ASM, KPERM, ONLINE_SCALE,
                               ACT_PREPASS, EVEN)
    for it in range(PEEL, tl.cdiv(BLK_PER_SPLIT, NB)):
        wb, swlo, swhi, jb, jv, vlo, vhi = _dq_load_weights(w_base, ws_ptr, it, j0, j1, offs_j, offs_n, nmask, N, G, NB,
                                                              EVEN, w_desc, n0, TMA)
        acc, e, inv = _dq_step(acc, e, inv, wb, swlo, swhi, jb, jv, vlo, vhi, it, j0, j1, x_base, xs_row, xh_row,
                               offs_c, mmask, M, stride_xqm, BN, BM, NB, USE_ASM, KPERM, ONLINE_SCALE, ACT_PREPASS,
                               EVEN)
    _stamp(ts_ptr, 2)
    if ACT_PREPASS:
        p2 = tl.load(xs_ptr + s * stride_xsm + offs_m, mask=mmask, other=1.0)  # per split, or per token (stride 0)
    else:
        p2 = _pow2_or_one(e)
    acc = acc * p2[None, :]
    if not EARLY:
        pt, bias = _epilogue_loads(s, n0, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    _split_epilogue(acc, s, pid, offs_n, offs_m, nmask, mmask, M, N, R, pt, bias, up_ptr, stride_upr,
                    out_ptr, stride_om, part_ptr, cnt_ptr, SPLIT_K, BN, BM, IS_SPLIT, RP, HAS_P, HAS_BIAS, SPLIT_SUM)
    _stamp(ts_ptr, 3)


@triton.jit
def _e4m3_rne(v):
    """``v`` (|v| <= 448) rounded to nearest even on the e4m3 grid, in fp32: 3 mantissa bits down to 2^-6, then the
    subnormal spacing 2^-9. ``v / ulp`` and back are exact (powers of two); the rounding is the magic number's."""
    e = (v.to(tl.int32, bitcast=True) >> 23) & 0xFF
    ulp_e = tl.maximum(e, 127 - 6) - 3
    ulp = (ulp_e << 23).to(tl.float32, bitcast=True)
    inv_ulp = ((254 - ulp_e) << 23).to(tl.float32, bitcast=True)
    return ((v * inv_ulp + 12582912.0) - 12582912.0) * ulp


# Many tokens (GemmConfig(mode="materialize")): the packed operands are dequantized once into bf16 workspaces
# and one cuBLAS bf16 GEMM runs over [x̂ | p] · [ŵ | U]ᵀ (the branch as r extra K columns), bias in the GEMM.
@triton.jit
def dequant_rows_kernel(q_ptr, stride_q, s_ptr, stride_sr, stride_sg, out_ptr, stride_o, inv_ptr, ROWS, K, KW, G,
                        BR: tl.constexpr, BJ: tl.constexpr, FP8: tl.constexpr = False, USE_ASM: tl.constexpr = True,
                        tail_ptr=None, stride_tr=0, stride_tc=0, R=0, NJ=0, HAS_TAIL: tl.constexpr = False):
    """out[r, k] = bf16(code[r, k] · s[r, k // 32]) for BR rows x BJ packed 32-byte blocks (64 channels each):
    block j's byte i holds channel 64j + i (low nibble, group 2j) and 64j + 32 + i (high nibble, group 2j+1).
    Scales at ``s_ptr + r·stride_sr + g·stride_sg`` in their stored dtype (fp32 activation / fp16 weight
    scales), the product in fp32 (exact for fp16 scales), rounded once to bf16. ``FP8``: instead
    ``e4m3(code · s · inv[r])`` (``inv[r]`` the row's fp32 factor, ``GemmConfig(mode="fp8")``). Columns ``K..KW``
    (the workspace's padding) are written as zeros. ``HAS_TAIL`` (bf16 only): the first ``NJ`` column programs
    write the columns below K, the others columns ``K..KW``: ``bf16(tail[r, c])`` for ``c < R`` (at ``tail_ptr +
    r·stride_tr + c·stride_tc``; the materialize mode's branch columns ``p`` / ``Uᵀ``, rounded as a torch copy
    rounds them), zeros after, 64 a program -- separate programs, so the dequantizing ones keep their registers.
    ``USE_ASM`` off (the interpreter, whose own fp32 -> e4m3 cast is off by a binade where rounding carries): the
    round-to-nearest-even onto the e4m3 grid in fp32 arithmetic first (:func:`_e4m3_rne`), so the cast only meets
    representable values."""
    pid_r = tl.program_id(0)
    pid_j = tl.program_id(1)
    rows = pid_r * BR + tl.arange(0, BR)
    rows64 = rows.to(tl.int64)
    rmask = rows < ROWS
    if HAS_TAIL and pid_j >= NJ:  # the branch columns and the padding: a copy
        offs_t = (pid_j - NJ) * 64 + tl.arange(0, 64)  # 64 columns a program (few registers)
        t = tl.load(tail_ptr + rows64[:, None] * stride_tr + offs_t[None, :] * stride_tc,
                    mask=rmask[:, None] & (offs_t < R)[None, :], other=0.0)
        tl.store(out_ptr + rows64[:, None] * stride_o + (K + offs_t)[None, :], t.to(tl.bfloat16),
                 mask=rmask[:, None] & (K + offs_t < KW)[None, :])
    else:
        offs_j = pid_j * BJ + tl.arange(0, BJ)
        offs_i = tl.arange(0, 32)
        b = tl.load(q_ptr + rows64[:, None, None] * stride_q + (offs_j * 32)[None, :, None] + offs_i[None, None, :],
                    mask=rmask[:, None, None] & (offs_j * 64 < K)[None, :, None], other=0).to(tl.int32)
        g0 = 2 * offs_j
        s_row = s_ptr + rows64[:, None] * stride_sr
        slo = tl.load(s_row + g0[None, :] * stride_sg, mask=rmask[:, None] & (g0 < G)[None, :], other=0.0)
        shi = tl.load(s_row + (g0 + 1)[None, :] * stride_sg, mask=rmask[:, None] & (g0 + 1 < G)[None, :], other=0.0)
        lo = (((b & 15) ^ 8) - 8).to(tl.float32) * slo.to(tl.float32)[:, :, None]
        hi = ((((b >> 4) & 15) ^ 8) - 8).to(tl.float32) * shi.to(tl.float32)[:, :, None]
        v = tl.reshape(tl.permute(tl.join(lo, hi), (0, 1, 3, 2)), (BR, BJ * 64))  # [r, j, plane, i]
        offs_k = pid_j * BJ * 64 + tl.arange(0, BJ * 64)
        omask = rmask[:, None] & (offs_k < (K if HAS_TAIL else KW))[None, :]
        if FP8:
            inv = tl.load(inv_ptr + rows, mask=rmask, other=0.0)
            v = v * inv[:, None]
            if not USE_ASM:
                v = _e4m3_rne(v)
            tl.store(out_ptr + rows64[:, None] * stride_o + offs_k[None, :], v.to(tl.float8e4nv), mask=omask)
        else:
            tl.store(out_ptr + rows64[:, None] * stride_o + offs_k[None, :], v.to(tl.bfloat16), mask=omask)
