"""The Triton kernels (imported only when Triton is there; see ``qwam_hf._kernels``).

Exact paths (bit-exact W4A4 arithmetic / bit-identical rotation): :func:`quant_act_kernel`,
:func:`w4a4_gemm_kernel`, described below. Fast paths (selected by ``_api`` + ``_tuning``, documented error):
:func:`w4a4_dq_gemm_kernel` (kernel 2, fp16 dequantize-then-dot) and :func:`quant_p_partial_kernel` +
:func:`quant_fast_kernel` (kernel 1, tensor-core Hadamard, no cross-program waits), at the end of this file.

Kernel 1, :func:`quant_act_kernel` — one pass over ``x``: ``x / s`` (IEEE division), the block Hadamard
of Eq. 3 as the same butterflies the reference uses (so ``x̃`` is bit-identical), ``p = Vᵀx̃`` and the
deflation ``x̃⊥ = x̃ − Vp`` of Eq. 8 (tf32x3 tensor-core dots, fp32-accurate), Eq. 2 per-token per-group INT4
(``absmax / 7`` with ``div_rn``, round-half-to-even ``rint``) and the group-pair-plane packing.

Kernel 2, :func:`w4a4_gemm_kernel` — ``Σ_g sx_g sw_g (x_g · w_g)`` with exact int8 tensor-core dots per
32-channel group (Hopper has no INT4 MMA; codes in [-8, 7] are exact in int8 and a 32-long dot fits int32),
then the rank-r branch ``p @ proj_up`` (tf32x3) and the bias in the epilogue (Eq. 9). It is written
"swapped" (weights are the MMA's M side, tokens its N side), so the tiny M of action tokens costs no
padding of the weight stream. Split-K programs write fp32 partials; the last one to arrive for a tile sums
them in split order (deterministic) and writes the output.
"""
from __future__ import annotations

import triton
import triton.language as tl
from triton.language.extra import libdevice

try:  # programmatic dependent launch (Hopper+): Triton >= 3.3
    from triton.language.extra.cuda import gdc_launch_dependents, gdc_wait
except ImportError:  # pragma: no cover - older Triton: PDL is never requested (see _api.pdl_enabled)
    gdc_launch_dependents = gdc_wait = None

_MAGIC_F = 12582912.0  # 1.5 * 2**23: x + M - M rounds fp32 x to an integer, half to even
_MAGIC_I = 0x4B400000  # bit pattern of 1.5 * 2**23


@triton.jit
def _rne(x, USE_LIBDEVICE: tl.constexpr):
    """Round half to even (|x| < 2**22); libdevice ``rint`` on the GPU, the fp32 magic number elsewhere."""
    if USE_LIBDEVICE:
        return libdevice.rint(x)
    else:
        return (x + 12582912.0) - 12582912.0


@triton.jit
def _nanmax(a, b):
    return tl.maximum(a, b, propagate_nan=tl.PropagateNan.ALL)


@triton.jit
def _prefetch_l2(ptrs):
    """Ask for the 128-byte lines at ``ptrs`` to be brought into L2 (no registers, no data dependence)."""
    tl.inline_asm_elementwise("prefetch.global.L2::evict_last [$1];\n\tmov.u32 $0, 0;", "=r,l", [ptrs],
                              dtype=tl.int32, is_pure=False, pack=1)


@triton.jit
def _prefetch_weights(wq_ptr, stride_wqn, ws_ptr, n0, N, j0, j1, PF: tl.constexpr, GPF: tl.constexpr,
                      BN: tl.constexpr):
    """Before ``gdc_wait`` (programmatic dependent launch): prefetch this program's packed weight rows (bytes
    32·j0 .. 32·j1 of rows n0 .. n0 + BN) and their weight scales (groups 2·j0 .. 2·j1) into L2, so that the weight
    stream overlaps kernel 1. Read-only parameters only: the values are read again after the wait."""
    rows = tl.minimum(n0 + tl.arange(0, BN), N - 1).to(tl.int64)
    last = j1 * 32 - 1
    offs = tl.minimum(j0 * 32 + tl.arange(0, PF) * 128, last)
    _prefetch_l2(wq_ptr + rows[:, None] * stride_wqn + offs[None, :])
    g = tl.minimum(2 * j0 + tl.arange(0, GPF), 2 * j1 - 1).to(tl.int64)
    SPF: tl.constexpr = BN // 64 if BN >= 64 else 1
    cols = tl.minimum(n0 + tl.arange(0, SPF) * 64, N - 1)
    _prefetch_l2(ws_ptr + g[:, None] * N + cols[None, :])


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
def _unpack(b, USE_ASM: tl.constexpr):
    """uint8 tile -> (low-nibble codes, high-nibble codes) as int8 in [-8, 7]; 4 bytes per 32-bit op."""
    if USE_ASM:
        lo, hi = tl.inline_asm_elementwise(
            asm="""
            {
            .reg .b32 t;
            and.b32 t, $2, 0x0f0f0f0f;
            xor.b32 t, t, 0x08080808;
            add.u32 t, t, 0x78787878;
            xor.b32 $0, t, 0x80808080;
            shr.u32 t, $2, 4;
            and.b32 t, t, 0x0f0f0f0f;
            xor.b32 t, t, 0x08080808;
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


# ================================================================================================ kernel 1
@triton.jit
def _load_transform(
    x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale,
    BM: tl.constexpr, CH: tl.constexpr, LOG_HB: tl.constexpr, HAS_SMOOTH: tl.constexpr,
):
    """x̃ = H diag(s)⁻¹ x for a [BM, CH] tile (fp32), same operations in the same order as the reference."""
    kmask = offs_k < K
    mask = (rows[:, None] < M) & kmask[None, :]
    x = tl.load(x_ptr + rows[:, None].to(tl.int64) * stride_xm + offs_k[None, :] * stride_xk, mask=mask, other=0.0)
    x = x.to(tl.float32)
    if HAS_SMOOTH:
        s = tl.load(smooth_ptr + offs_k, mask=kmask, other=1.0)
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
def _int4_codes(g, AXIS: tl.constexpr, USE_LIBDEVICE: tl.constexpr):
    """Eq. 2 over the groups of ``g`` along ``AXIS``: int32 codes and the fp32 scales (``absmax / 7`` with
    ``div_rn``, round half to even), as the reference computes them."""
    amax = tl.reduce(tl.abs(g), AXIS, _nanmax)  # NaN propagates like torch.amax
    scale = tl.math.div_rn(amax, tl.full(amax.shape, 7.0, tl.float32))
    safe = tl.where(scale == 0.0, 1.0, scale)
    q = _rne(tl.math.div_rn(g, tl.expand_dims(safe, AXIS)), USE_LIBDEVICE)
    # NaN -> 0 (the scale keeps the NaN) BEFORE the clamp: on the GPU max(NaN, -8) is -8 (IEEE maxNum), in
    # the interpreter it is NaN; caught here both give code 0 as the reference does
    q = tl.where(q == q, q, 0.0)
    q = tl.minimum(tl.maximum(q, -8.0), 7.0)
    q = tl.where(tl.expand_dims(scale, AXIS) == 0.0, 0.0, q)
    return q.to(tl.int32), scale


@triton.jit
def _quantize_store(
    xt, rows, c, M, G, KP, out_ptr, scale_ptr,
    BM: tl.constexpr, CH: tl.constexpr, USE_LIBDEVICE: tl.constexpr,
):
    """Eq. 2 on a [BM, CH] fp32 tile (groups of 32) and the pair-plane packing, stored at chunk ``c``."""
    NG: tl.constexpr = CH // 32
    qi, scale = _int4_codes(tl.reshape(xt, (BM, NG, 32)), 2, USE_LIBDEVICE)  # [BM, NG, 32], [BM, NG]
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
    PDL: tl.constexpr = False, PF: tl.constexpr = 0, GPF: tl.constexpr = 1, EARLY: tl.constexpr = False,
):
    """Kernel 2: y[m, n] = Σ_g sx[m,g] sw[g,n] Σ_{k∈g} cx[m,k] cw[n,k] + (p @ proj_up)[m, n] + bias[n]."""
    pid = tl.program_id(0)
    s = tl.program_id(1)
    pid_n = pid // NUM_M_TILES
    pid_m = pid % NUM_M_TILES
    offs_n = pid_n * BN + tl.arange(0, BN)
    offs_m = pid_m * BM + tl.arange(0, BM)
    offs_b = tl.arange(0, 32)
    nmask = offs_n < N
    mmask = offs_m < M
    w_rows = wq_ptr + offs_n.to(tl.int64)[:, None] * stride_wqn + offs_b[None, :]
    x_rows = xq_ptr + offs_m.to(tl.int64)[:, None] * stride_xqm + offs_b[None, :]
    j0 = s * BLK_PER_SPLIT
    j1 = tl.minimum(j0 + BLK_PER_SPLIT, NBLK)
    if PDL:  # launched before kernel 1 finished: stream the weights into L2 meanwhile, then wait for it
        if PF > 0:
            _prefetch_weights(wq_ptr, stride_wqn, ws_ptr, pid_n * BN, N, j0, j1, PF, GPF, BN)
        gdc_wait()
    if EARLY:  # the epilogue's loads first (after kernel 1 is done: p is its output)
        pt, bias = _epilogue_loads(s, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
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
        pt, bias = _epilogue_loads(s, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    _split_epilogue(acc, s, pid, offs_n, offs_m, nmask, mmask, M, N, R, pt, bias, up_ptr, stride_upr,
                    out_ptr, stride_om, part_ptr, cnt_ptr, SPLIT_K, BN, BM, IS_SPLIT, RP, HAS_P, HAS_BIAS)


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

    GPU: per 4 bytes (8 codes) one prmt puts bytes (0, 2, 1, 3) in place so that each 32-bit lop3 yields an
    fp16 pair (elements 2i, 2i+1): low nibbles as 1024 + (n ^ 8) = 1032 + code (minus 1032: exact), high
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
            and.b32 c, t, 0x000f000f;
            xor.b32 c, c, 0x64086408;
            sub.rn.f16x2 c, c, k;
            mul.rn.f16x2 $0, c, $5;
            and.b32 c, u, 0x000f000f;
            xor.b32 c, c, 0x64086408;
            sub.rn.f16x2 c, c, k;
            mul.rn.f16x2 $1, c, $6;
            and.b32 c, t, 0x00f000f0;
            xor.b32 c, c, 0x64806480;
            fma.rn.f16x2 c, c, m, a;
            mul.rn.f16x2 $2, c, $7;
            and.b32 c, u, 0x00f000f0;
            xor.b32 c, c, 0x64806480;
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
def _epilogue_loads(s, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr,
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
                cols = tl.minimum(tl.min(offs_n, axis=0) + tl.arange(0, UPL) * 64, N - 1)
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
                    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr):
    """Rank-r branch + bias (split 0 only; p and the bias from :func:`_epilogue_loads`), then the store or
    the deterministic last-arriver split-K sum."""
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
        tl.debug_barrier()
        old = tl.atomic_add(cnt_ptr + pid, 1, sem="acq_rel", scope="gpu")
        if old == SPLIT_K - 1:
            tot = tl.zeros((BN, BM), tl.float32)
            for ss in range(0, SPLIT_K):
                tot += tl.load(pp + ss * MN, mask=omask, other=0.0, cache_modifier=".cg")
            tl.store(o_ptrs, tot.to(out_ptr.dtype.element_ty), mask=omask)
            tl.atomic_xchg(cnt_ptr + pid, 0, sem="relaxed", scope="gpu")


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
    e = smax.to(tl.int32, bitcast=True) & 0x7F800000
    ok = (e != 0) & (e != 0x7F800000)
    inv = tl.where(ok, (0x7F000000 - e).to(tl.float32, bitcast=True), 1.0)
    return e, inv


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
def w4a4_dq_gemm_kernel(
    xq_ptr, stride_xqm, xs_ptr, stride_xsm, wq_ptr, stride_wqn, ws_ptr,
    p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr, out_ptr, stride_om,
    part_ptr, cnt_ptr,
    M, N, NBLK, G, R, BLK_PER_SPLIT, NUM_M_TILES, SPLIT_K,
    BN: tl.constexpr, BM: tl.constexpr, NB: tl.constexpr, IS_SPLIT: tl.constexpr, RP: tl.constexpr,
    HAS_P: tl.constexpr, HAS_BIAS: tl.constexpr, USE_ASM: tl.constexpr, KPERM: tl.constexpr,
    PDL: tl.constexpr = False, PF: tl.constexpr = 0, GPF: tl.constexpr = 1, ONLINE_SCALE: tl.constexpr = False,
    EARLY: tl.constexpr = False, GP: tl.constexpr = 0, ACT_PREPASS: tl.constexpr = False,
):
    """Kernel 2, dequant mode: y ≈ Σ_k ŵ[n,k] x̂[m,k] · 2^e[m] + (p @ proj_up)[m, n] + bias[n].

    Each iteration loads NB packed 32-byte blocks (64·NB codes) of BN weight rows and BM tokens, dequantizes
    both to fp16 in registers (identical K order for both operands: the pair-plane layout needs no permute)
    and issues one fp16 dot with fp32 accumulation. BLK_PER_SPLIT is a multiple of NB (host side).

    ``ACT_PREPASS``: x̂ and 2^e come ready from :func:`act_prepass_kernel` — ``xq_ptr`` is then its fp16
    ``[2, M, stride_xqm]`` plane workspace and ``xs_ptr`` its fp32 ``[SPLIT_K, M]`` powers of two — so the
    activation tile goes from memory through shared memory into the tensor core as it is (no dequantize, store
    and fence per step); same x̂ values and dot order, so the result is bit-identical to the fused path.
    """
    pid = tl.program_id(0)
    s = tl.program_id(1)
    pid_n = pid // NUM_M_TILES
    pid_m = pid % NUM_M_TILES
    offs_n = pid_n * BN + tl.arange(0, BN)
    offs_m = pid_m * BM + tl.arange(0, BM)
    nmask = offs_n < N
    mmask = offs_m < M
    offs_m64 = offs_m.to(tl.int64)
    j0 = s * BLK_PER_SPLIT
    j1 = tl.minimum(j0 + BLK_PER_SPLIT, NBLK)
    if PDL:  # launched before kernel 1 finished: stream the weights into L2 meanwhile, then wait for it
        if PF > 0:
            _prefetch_weights(wq_ptr, stride_wqn, ws_ptr, pid_n * BN, N, j0, j1, PF, GPF, BN)
        gdc_wait()
    if EARLY:  # the epilogue's loads first (after kernel 1 is done: p is its output)
        pt, bias = _epilogue_loads(s, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    # per-token power of two 2^e at or below the largest activation scale of this split's groups, divided out of
    # x̂ (|x̂| < 16: never overflows fp16) and restored on the accumulator (exact). ONLINE_SCALE: a running
    # exponent, raised as larger scales appear, the accumulator rescaled by the exact power of two then
    # (flash-attention style; no pre-pass). Otherwise a first pass over the split's scales finds it: one [BM, GP]
    # load when the split's groups fit GP (host side), else a loop in the main loop's [BM, NB] tile shape.
    offs_j = tl.arange(0, NB)
    xs_row = xs_ptr + offs_m64[:, None] * stride_xsm
    if ONLINE_SCALE:
        e = tl.zeros((BM,), tl.int32)  # exponent bits of 2^e (0: none yet)
    elif not ACT_PREPASS:
        e, inv = _split_exponent(xs_row, mmask, j0, j1, G, BLK_PER_SPLIT, BM, NB, GP)

    offs_i = tl.arange(0, 32)
    w_base = wq_ptr + offs_n.to(tl.int64)[:, None, None] * stride_wqn + offs_i[None, None, :]
    x_base = xq_ptr + offs_m64[:, None, None] * stride_xqm + offs_i[None, None, :]
    xh_row = xq_ptr + offs_m64[:, None] * stride_xqm  # ACT_PREPASS: the lo plane's rows (hi: + M·stride)
    offs_c = tl.arange(0, NB * 32)
    acc = tl.zeros((BN, BM), tl.float32)
    for it in range(0, tl.cdiv(BLK_PER_SPLIT, NB)):
        jb = j0 + it * NB + offs_j
        jv = jb < j1
        wb = tl.load(w_base + (jb * 32)[None, :, None], mask=nmask[:, None, None] & jv[None, :, None], other=0)
        glo = 2 * jb
        vlo = jv & (glo < G)
        vhi = jv & (glo + 1 < G)
        ws_g = ws_ptr + glo.to(tl.int64)[None, :] * N + offs_n[:, None]
        swlo = tl.load(ws_g, mask=nmask[:, None] & vlo[None, :], other=0.0)
        swhi = tl.load(ws_g + N, mask=nmask[:, None] & vhi[None, :], other=0.0)
        if ACT_PREPASS:  # x̂ planes as stored by act_prepass_kernel (already in the dot's K order)
            wlo, whi = _dq_weight_tile(wb, swlo, swhi, BN, NB, KPERM, USE_ASM)
            cols = (j0 + it * NB) * 32 + offs_c
            cm = mmask[:, None] & (cols < j1 * 32)[None, :]
            xlo = tl.load(xh_row + cols[None, :], mask=cm, other=0.0)
            xhi = tl.load(xh_row + tl.cast(M, tl.int64) * stride_xqm + cols[None, :], mask=cm, other=0.0)
            acc = tl.dot(wlo, tl.trans(xlo), acc)
            acc = tl.dot(whi, tl.trans(xhi), acc)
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
    if ACT_PREPASS:
        p2 = tl.load(xs_ptr + s * M + offs_m, mask=mmask, other=1.0)
    else:
        p2 = _pow2_or_one(e)
    acc = acc * p2[None, :]
    if not EARLY:
        pt, bias = _epilogue_loads(s, offs_n, offs_m, nmask, mmask, N, R, p_ptr, stride_pm, up_ptr, stride_upr,
                                   bias_ptr, EARLY, USE_ASM, BN, BM, RP, HAS_P, HAS_BIAS)
    _split_epilogue(acc, s, pid, offs_n, offs_m, nmask, mmask, M, N, R, pt, bias, up_ptr, stride_upr,
                    out_ptr, stride_om, part_ptr, cnt_ptr, SPLIT_K, BN, BM, IS_SPLIT, RP, HAS_P, HAS_BIAS)


# ======================================================================================= kernel 1, fast path
# Small-M activation path without cross-program waits (QuantConfig(mode="fast")). Offline (Python side,
# cached per layer): V' = diag(s)⁻¹ H V (fp32, rank padded to RP) and Vᵀ (fp16, rank padded). Then
#   launch A  quant_p_partial_kernel: pbuf[c] = x[:, chunk c] @ V'[chunk c]           (p = x̃ V needs no Hadamard)
#   launch B  quant_fast_kernel:      p = Σ_c pbuf[c] (fixed order), x̃ = (x / s) H_b with H_b = H_A ⊗ H_C as
#             two tensor-core products (tf32x3, fp32-accurate), then the deflation x̃⊥ = x̃ − p Vᵀ of the
#             rotated tile, INT4 + packing — every program independent.
# Not bit-identical to the reference butterflies: codes can differ by one at near-ties (tests check it).
@triton.jit
def quant_p_partial_kernel(x_ptr, stride_xm, stride_xk, vp_ptr, pbuf_ptr, M, K, CPP,
                           BM: tl.constexpr, CA: tl.constexpr, RP: tl.constexpr, PDL: tl.constexpr = False):
    """pbuf[s] = x[:, range s] @ V'[range s] for 16 tokens; range s = CPP chunks of CA channels (split-K at
    small M for parallelism, one split at large M so the partials stay small)."""
    if PDL:  # quant_fast_kernel may start loading and rotating x meanwhile
        gdc_launch_dependents()
    pid_m = tl.program_id(0)
    sp = tl.program_id(1)
    rows = pid_m * BM + tl.arange(0, BM)
    offs_r = tl.arange(0, RP)
    part = tl.zeros((BM, RP), tl.float32)
    for cc in range(0, CPP):
        offs_k = (sp * CPP + cc) * CA + tl.arange(0, CA)
        kmask = offs_k < K
        x = tl.load(x_ptr + rows.to(tl.int64)[:, None] * stride_xm + offs_k[None, :] * stride_xk,
                    mask=(rows[:, None] < M) & kmask[None, :], other=0.0).to(tl.float32)
        v = tl.load(vp_ptr + offs_k.to(tl.int64)[:, None] * RP + offs_r[None, :], mask=kmask[:, None], other=0.0)
        part += tl.dot(x, v, input_precision="tf32x3")
    tl.store(pbuf_ptr + (sp * M + rows.to(tl.int64))[:, None] * RP + offs_r[None, :], part, mask=rows[:, None] < M)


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
    LOG_HB: tl.constexpr = 0,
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
    when this launch itself follows quant_p_partial_kernel, x is loaded and rotated before waiting for it."""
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
                        HAS_SMOOTH)
    if LOG_HB == 0 and A > 1:
        hc = _sylvester(C)
        y = tl.dot(tl.reshape(x, (BM * A, C)), hc, input_precision="tf32x3")  # along c (H symmetric)
        ha = tl.broadcast_to(_sylvester(A)[None, :, :], (BM, A, A))
        y = tl.dot(ha, tl.reshape(y, (BM, A, C)), input_precision="tf32x3")  # along a, batched over tokens
        x = tl.reshape(y, (BM, CH)) * hscale
    if HAS_P and SELF_P:
        if BM >= 16:
            offs_r = tl.arange(0, RP)
            vt = tl.load(vt_ptr + offs_r[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0).to(tl.float32)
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
                    vc = tl.load(vt_ptr + offs_rc[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)
                    pc = tl.sum(x[:, None, :] * vc.to(tl.float32)[None, :, :], axis=2)
                    tl.store(pbuf_ptr + (c * M + rows64[:, None]) * RP + offs_rc[None, :], pc, mask=rmask[:, None])
                _arrive_wait(cnt_ptr, pid_m, NCA)
            d = tl.zeros((BM, CH), tl.float32)
            for r0 in tl.static_range(0, RP, RC):
                offs_rc = r0 + tl.arange(0, RC)
                vc = tl.load(vt_ptr + offs_rc[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)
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
        if PDL:
            gdc_wait()  # the p partials of quant_p_partial_kernel
        # p = Σ of the partials in chunk order (deterministic), summed once per program: stored by chunk 0,
        # used by every chunk for the deflation (element-wise sums: a rank slice equals that slice of the whole)
        offs_r = tl.arange(0, RP)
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
            vt = tl.load(vt_ptr + offs_r[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)
            x = x - tl.dot(pf, vt.to(tl.float32), input_precision="tf32x3")
        else:
            for r0 in tl.static_range(0, RP, RC):
                offs_rc = r0 + tl.arange(0, RC)
                pc = _sum_partials(pbuf_ptr, rows64, rmask, offs_rc, M, NCA, BM, RC, RP, NCAP)
                if c == 0:
                    tl.store(p_ptr + rows64[:, None] * R + offs_rc[None, :], pc,
                             mask=rmask[:, None] & (offs_rc[None, :] < R))
                vc = tl.load(vt_ptr + offs_rc[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)
                x = x - tl.sum(pc[:, :, None] * vc.to(tl.float32)[None, :, :], axis=1)
    _quantize_store(x, rows, c, M, G, KP, out_ptr, scale_ptr, BM, CH, USE_LIBDEVICE)


@triton.jit
def _split_tf32(x):
    """x = hi + lo with hi its tf32 truncation: two tf32 dots against an exactly representable operand (±1,
    fp16) are then fp32-accurate (the third dot of tf32x3, hi·lo of the other operand, is zero)."""
    hi = (x.to(tl.int32, bitcast=True) & -8192).to(tl.float32, bitcast=True)
    return hi, x - hi


@triton.jit
def quant_tile_kernel(
    x_ptr, stride_xm, stride_xk, smooth_ptr, vt_ptr, pbuf_ptr, out_ptr, scale_ptr, p_ptr,
    M, K, G, KP, R, NCA, hscale,
    BM: tl.constexpr, A: tl.constexpr, RP: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_P: tl.constexpr,
    DEFLATE: tl.constexpr, USE_LIBDEVICE: tl.constexpr, NCAP: tl.constexpr = 0,
):
    """Kernel 1 for many tokens (``QuantConfig.transposed``): one program per (BM >= 16 tokens, one Hadamard
    block of A·32 channels, A in {16, 32}), every step a 2-D tensor-core dot.

    Channel k = 32·a + c of the block is held at tile position (c, a). x̃ = (x / s)·(H_A ⊗ H_32) is
    X·H_32 on the [BM·A, 32] view (along c), then the per-token transpose and ·H_A on the [BM·32, A] view
    (along a) -- no batched dot -- and the tile stays transposed: a 32-channel group (fixed a) is a column of
    each token's [32, A] tile, quantized there (Eq. 2) and transposed back only as packed bytes. The
    deflation x̃ − p·Vᵀ (Eq. 8) reads Vᵀ stored in the same (c, a) order. p = Σ of quant_p_partial_kernel's NCA
    partials (x V', V' offline-folded) in a fixed order; stored by chunk 0. The dots are two tf32 products
    (x split as hi + lo; ±1 and fp16 operands are exact in tf32): fp32-accurate, like quant_fast_kernel.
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
    x = _load_transform(x_ptr, stride_xm, stride_xk, smooth_ptr, rows, offs_k, M, K, hscale, BM, CH, 0, HAS_SMOOTH)
    hc = _sylvester(C)
    hi, lo = _split_tf32(tl.reshape(x, (BM * A, C)))
    y = tl.dot(hi, hc, input_precision="tf32") + tl.dot(lo, hc, input_precision="tf32")  # along c
    y = tl.reshape(tl.permute(tl.reshape(y, (BM, A, C)), (0, 2, 1)), (BM * C, A))  # rows (t, c), cols a
    ha = _sylvester(A)
    hi, lo = _split_tf32(y)
    y = (tl.dot(hi, ha, input_precision="tf32") + tl.dot(lo, ha, input_precision="tf32")) * hscale  # along a
    y = tl.reshape(y, (BM, CH))  # column c·A + a holds channel 32·a + c
    if HAS_P:
        offs_r = tl.arange(0, RP)
        pf = _sum_partials(pbuf_ptr, rows64, rmask, offs_r, M, NCA, BM, RP, RP, NCAP)
        if ch == 0:
            tl.store(p_ptr + rows64[:, None] * R + offs_r[None, :], pf, mask=rmask[:, None] & (offs_r[None, :] < R))
        if DEFLATE:
            vt = tl.load(vt_ptr + offs_r[:, None] * K + offs_k[None, :], mask=kmask[None, :], other=0.0)
            vt = vt.to(tl.float32)  # Vᵀ stored in the tile's (c, a) order (see _api.transposed_vt)
            hi, lo = _split_tf32(pf)
            y = y - (tl.dot(hi, vt, input_precision="tf32") + tl.dot(lo, vt, input_precision="tf32"))
    # Eq. 2 per (token, a): the group is the C = 32 entries of column a of the token's [C, A] tile
    qi, scale = _int4_codes(tl.reshape(y, (BM, C, A)), 1, USE_LIBDEVICE)  # [BM, C, A], [BM, A]
    # pack: groups (2j, 2j+1) = columns (2j, 2j+1) -> the low / high nibbles of bytes 32j + c
    lo, hi = tl.split(tl.reshape(qi, (BM, C, A // 2, 2)))
    byte = ((lo & 15) | ((hi & 15) << 4)).to(tl.uint8)  # [BM, C, A/2]
    byte = tl.reshape(tl.permute(byte, (0, 2, 1)), (BM, CH // 2))
    offs_b = ch * (CH // 2) + tl.arange(0, CH // 2)
    tl.store(out_ptr + rows64[:, None] * KP + offs_b[None, :], byte, mask=rmask[:, None] & (offs_b[None, :] < KP))
    offs_g = ch * A + tl.arange(0, A)
    tl.store(scale_ptr + rows64[:, None] * G + offs_g[None, :], scale, mask=rmask[:, None] & (offs_g[None, :] < G))


# ======================================================================================= kernel 2, materialize
# Many tokens (GemmConfig(mode="materialize")): the packed operands are dequantized once into bf16 workspaces
# and one cuBLAS bf16 GEMM runs over [x̂ | p] · [ŵ | U]ᵀ (the branch as r extra K columns), bias in the GEMM.
@triton.jit
def dequant_rows_kernel(q_ptr, stride_q, s_ptr, stride_sr, stride_sg, out_ptr, stride_o, ROWS, K, G,
                        BR: tl.constexpr, BJ: tl.constexpr):
    """out[r, k] = bf16(code[r, k] · s[r, k // 32]) for BR rows x BJ packed 32-byte blocks (64 channels each):
    block j's byte i holds channel 64j + i (low nibble, group 2j) and 64j + 32 + i (high nibble, group 2j+1).
    Scales at ``s_ptr + r·stride_sr + g·stride_sg`` in their stored dtype (fp32 activation / fp16 weight
    scales), the product in fp32 (exact for fp16 scales), rounded once to bf16."""
    pid_r = tl.program_id(0)
    pid_j = tl.program_id(1)
    rows = pid_r * BR + tl.arange(0, BR)
    rows64 = rows.to(tl.int64)
    rmask = rows < ROWS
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
    tl.store(out_ptr + rows64[:, None] * stride_o + offs_k[None, :], v.to(tl.bfloat16),
             mask=rmask[:, None] & (offs_k < K)[None, :])
