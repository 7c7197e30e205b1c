"""Kernel 2, stream mode (``GemmConfig(stream=True)``, Eq. 9): every weight of a program's K slice is copied into
shared memory before the programmatic-dependent-launch wait, so the layer's whole weight stream runs while kernel 1
does, and after kernel 1 only the arithmetic is left.

Written in Gluon, Triton's dialect with explicit layouts and shared memory (``triton.experimental.gluon``): plain
Triton places a pipelined loop's first copies after any wait that precedes the loop, and holding a whole K slice in
registers does not fit (the dequant kernel peels two K steps that way, ``_gemm._peel``). At M ≤ 32 a split-K program
of the wide layers holds 6-8 K steps of 128 rows × 64 bytes (48-64 KB), so three programs share one SM's 227 KB.

Arithmetic (per output tile of ``BN`` columns × ``BM`` tokens, K split ``s`` of ``STEPS`` steps of ``NB`` packed
32-byte blocks):

    y[m, n] = 2^e[m] · Σ_g sw[g, n] · Σ_{k∈g} code_w[n, k] · x̂[m, k]   (+ p @ proj_up + bias on split 0)

with x̂ = fp16(code_x · sx / 2^e) as kernel 1 emits it (the dequant mode's activation operand, packed K order:
``kperm`` off). The weight codes enter the tensor core as exact fp16 integers and the weight scale is applied per
32-channel group to each group's fp32 dot, so unlike the dequant kernel's ŵ = fp16(code · sw) the weights are not
rounded: the only rounding before fp32 accumulation is x̂'s (relative ≤ 2^-11). The branch is two tf32 dots of the
fp16 / bf16 ``proj_up`` (exact in tf32) against p split into a tf32 high part and its remainder (fp32-accurate, as
the other kernels' tf32x3 branch); with an fp32 ``proj_up`` its remainder adds a third dot. Split K ends as in the
other kernels: fp32 partials, the last program of each tile sums them in split order (deterministic).

Layouts: the accumulator is ``mma.sync`` m16n8k16 over ``num_warps`` warps along the output columns. The weight
bytes are read from shared memory in the A operand's layout with ``k_width=8`` (each thread 8 consecutive bytes of a
row, one 64-bit load), dequantized in place, and x̂ in the B operand's layout with the same ``k_width`` (8
consecutive fp16 of a token): the tensor core then multiplies the two in one and the same permuted K order, so the
dot over K is unchanged. x̂ goes from global memory (one 16-byte load per thread and plane pair) through a two-slot
shared ring, read by every warp, so each program reads it from L2 once.
"""
from __future__ import annotations

from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.ampere import async_copy as cp
from triton.experimental.gluon.language.nvidia.ampere import mma_v2


@gluon.jit
def _weight_codes(b):
    """uint8 weight bytes -> (low-nibble codes, high-nibble codes) as exact fp16 integers in [-8, 7]: per 4 bytes one
    prmt puts bytes (0, 2, 1, 3) in place, then each lop3 ((t & mask) ^ magic) yields an fp16 pair 1024 + (n ^ 8)
    (low nibbles, minus 1032) or 1024 + 16·(n ^ 8) (high nibbles, times 1/16 minus 72): 10 instructions per 8 codes.
    Elementwise, so it holds in any register layout."""
    lo, hi = gl.inline_asm_elementwise(
        asm="""
        {
        .reg .b32 t, u, c, k, m, a;
        mov.b32 k, 0x64086408;
        mov.b32 m, 0x2c002c00;
        mov.b32 a, 0xd480d480;
        prmt.b32 t, $4, 0, 0x3120;
        shr.u32 u, t, 8;
        lop3.b32 c, t, 0x000f000f, 0x64086408, 0x6a;
        sub.rn.f16x2 $0, c, k;
        lop3.b32 c, u, 0x000f000f, 0x64086408, 0x6a;
        sub.rn.f16x2 $1, c, k;
        lop3.b32 c, t, 0x00f000f0, 0x64806480, 0x6a;
        fma.rn.f16x2 $2, c, m, a;
        lop3.b32 c, u, 0x00f000f0, 0x64806480, 0x6a;
        fma.rn.f16x2 $3, c, m, a;
        }
        """,
        constraints="=r,=r,=r,=r,r",
        args=[b],
        dtype=(gl.float16, gl.float16),
        is_pure=True,
        pack=4,
    )
    return lo, hi


@gluon.jit
def _tf32_hi(v):
    """``v`` (fp32) with its low 13 mantissa bits cleared: exact in tf32; ``v - hi`` is exact in fp32."""
    return (v.to(gl.int32, bitcast=True) & -8192).to(gl.float32, bitcast=True)


@gluon.jit
def _x_tile(xh_ptr, stride_xh, hi_off, col0, offs_r, offs_m, M):
    """One K step's x̂ as a [2·NB·32, BM] tile (tokens past M zero): rows 0..NB·32-1 the low plane's columns
    ``col0 + r``, then the high plane's (at ``hi_off``), each token a column."""
    half = offs_r.shape[0] // 2
    plane = (offs_r >= half).to(gl.int64) * hi_off
    ptrs = xh_ptr + plane[:, None] + offs_m.to(gl.int64)[None, :] * stride_xh + (col0 + offs_r % half)[:, None]
    return gl.load(ptrs, mask=(offs_m < M)[None, :], other=0.0)


@gluon.jit
def w4a4_stream_kernel(
    xh_ptr, stride_xh, e2_ptr, stride_e2, wq_ptr, stride_wqn, ws_ptr,
    p_ptr, stride_pm, up_ptr, stride_upr, bias_ptr, out_ptr, stride_om, part_ptr, cnt_ptr,
    M, N, R, NUM_M_TILES, SPLIT_K,
    BN: gl.constexpr, BM: gl.constexpr, NB: gl.constexpr, STEPS: gl.constexpr, RP: gl.constexpr,
    HAS_P: gl.constexpr, HAS_BIAS: gl.constexpr, IS_SPLIT: gl.constexpr, PDL: gl.constexpr,
    num_warps: gl.constexpr,
):
    """Kernel 2, stream mode (module docstring). ``xh_ptr``: kernel 1's x̂ planes ``[2, M, stride_xh]`` (packed K
    order), ``e2_ptr + s·stride_e2 + m``: 2^e; the rest as :func:`gemm.w4a4_dq_gemm_kernel`. Host side
    (``_gemm._stream_ok``): N a multiple of ``BN``, every split ``STEPS · NB`` whole blocks, K a multiple of 64."""
    pid = gl.program_id(0)
    s = gl.program_id(1)
    pid_n = pid // NUM_M_TILES
    pid_m = pid % NUM_M_TILES
    n0 = pid_n * BN
    m0 = pid_m * BM
    BPS: gl.constexpr = STEPS * NB
    j0 = s * BPS
    first = s == 0

    # ---- before the wait: the split's weights, their scales and (split 0) proj_up into shared memory
    flat: gl.constexpr = gl.SwizzledSharedLayout(vec=1, per_phase=1, max_phase=1, order=[1, 0])
    flat1: gl.constexpr = gl.SwizzledSharedLayout(vec=1, per_phase=1, max_phase=1, order=[0])
    CPW: gl.constexpr = gl.BlockedLayout([1, 16], [8, 4], [num_warps, 1], [1, 0])  # [BN, 64] bytes, 16 a thread
    CPS: gl.constexpr = gl.BlockedLayout([2], [32], [num_warps], [0])  # [BN] fp16 scales, 4 bytes a copy
    wsw: gl.constexpr = gl.SwizzledSharedLayout(vec=16, per_phase=2, max_phase=4, order=[1, 0])
    w_smem = gl.allocate_shared_memory(gl.uint8, [STEPS, BN, NB * 32], wsw)
    s_smem = gl.allocate_shared_memory(gl.float16, [2 * BPS, BN], flat1)
    wrows = n0 + gl.arange(0, BN, gl.SliceLayout(1, CPW))
    w_base = wq_ptr + wrows.to(gl.int64)[:, None] * stride_wqn + gl.arange(0, NB * 32, gl.SliceLayout(0, CPW))[None, :]
    s_base = ws_ptr + n0 + gl.arange(0, BN, CPS)
    for i in gl.static_range(STEPS):
        cp.async_copy_global_to_shared(w_smem.index(i), w_base + (j0 + i * NB) * 32)
        for b in gl.static_range(NB):
            j = j0 + i * NB + b
            cp.async_copy_global_to_shared(s_smem.index(2 * (i * NB + b)), s_base + (2 * j).to(gl.int64) * N)
            cp.async_copy_global_to_shared(s_smem.index(2 * (i * NB + b) + 1), s_base + (2 * j + 1).to(gl.int64) * N)
        cp.commit_group()
    # split 0's epilogue operands that do not depend on kernel 1: proj_up's [RP, BN] tile and the bias (masked
    # copies elsewhere: they move nothing and fill zeros)
    if HAS_P:
        CPU: gl.constexpr = gl.BlockedLayout([1, 8], [2, 16], [num_warps, 1], [1, 0])
        u_smem = gl.allocate_shared_memory(up_ptr.dtype.element_ty, [RP, BN], flat)
        ur = gl.arange(0, RP, gl.SliceLayout(1, CPU))
        uc = n0 + gl.arange(0, BN, gl.SliceLayout(0, CPU))
        cp.async_copy_global_to_shared(u_smem, up_ptr + ur.to(gl.int64)[:, None] * stride_upr + uc[None, :],
                                       mask=(ur < R)[:, None] & first)
    if HAS_BIAS:
        b_smem = gl.allocate_shared_memory(bias_ptr.dtype.element_ty, [BN], flat1)
        cp.async_copy_global_to_shared(b_smem, bias_ptr + n0 + gl.arange(0, BN, CPS), mask=first)
    if HAS_P or HAS_BIAS:
        cp.commit_group()
    if PDL:  # launched while kernel 1 runs: wait for it before reading x̂, 2^e and p
        gl.inline_asm_elementwise("griddepcontrol.wait; // dummy $0", "=r", [], dtype=gl.int32, is_pure=False, pack=1)
    if HAS_P:  # p^T [RP, BM], kernel 1's output (split 0)
        CPP: gl.constexpr = gl.BlockedLayout([1, 1], [32, 1], [1, num_warps], [0, 1])
        p_smem = gl.allocate_shared_memory(gl.float32, [RP, BM], gl.SwizzledSharedLayout(1, 1, 1, order=[0, 1]))
        pr = gl.arange(0, RP, gl.SliceLayout(1, CPP))
        pm = m0 + gl.arange(0, BM, gl.SliceLayout(0, CPP))
        cp.async_copy_global_to_shared(p_smem, p_ptr + pm.to(gl.int64)[None, :] * stride_pm + pr[:, None],
                                       mask=(pr < R)[:, None] & (pm < M)[None, :] & first)
        cp.commit_group()
    LATER: gl.constexpr = (1 if HAS_P or HAS_BIAS else 0) + (1 if HAS_P else 0)  # groups after the weights'

    mma: gl.constexpr = gl.NVMMADistributedLayout(version=[2, 0], warps_per_cta=[num_warps, 1], instr_shape=[16, 8])
    AL: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=mma, k_width=8)
    BL: gl.constexpr = gl.DotOperandLayout(operand_index=1, parent=mma, k_width=8)
    ROWS: gl.constexpr = gl.SliceLayout(1, mma)
    COLS: gl.constexpr = gl.SliceLayout(0, mma)
    om = m0 + gl.arange(0, BM, COLS)
    on = n0 + gl.arange(0, BN, ROWS)
    mmask = om < M
    p2 = gl.load(e2_ptr + s * stride_e2 + om, mask=mmask, other=1.0)  # (its latency hides behind the steps)

    # ---- x̂ through a two-slot shared ring: [2·NB·32, BM] per K step, every warp reads it, L2 sees it once
    XK: gl.constexpr = 2 * NB * 32
    XL: gl.constexpr = gl.BlockedLayout([8, 1], [4, 8], [num_warps, 1], [0, 1])
    x_smem = gl.allocate_shared_memory(gl.float16, [2, XK, BM], gl.SwizzledSharedLayout(1, 1, 1, order=[0, 1]))
    xr = gl.arange(0, XK, gl.SliceLayout(1, XL))
    xm = m0 + gl.arange(0, BM, gl.SliceLayout(0, XL))
    hi_off = stride_xh.to(gl.int64) * M
    # x̂ of the first four steps now (one L2 latency, not one per step), each later step's three steps ahead
    xa = _x_tile(xh_ptr, stride_xh, hi_off, j0 * 32, xr, xm, M)
    x_smem.index(0).store(xa)
    if STEPS > 1:
        xa = _x_tile(xh_ptr, stride_xh, hi_off, (j0 + NB) * 32, xr, xm, M)
    if STEPS > 2:
        xb = _x_tile(xh_ptr, stride_xh, hi_off, (j0 + 2 * NB) * 32, xr, xm, M)
    if STEPS > 3:
        xc = _x_tile(xh_ptr, stride_xh, hi_off, (j0 + 3 * NB) * 32, xr, xm, M)

    acc = gl.zeros([BN, BM], gl.float32, mma)
    for i in gl.static_range(STEPS):
        if i + 4 < STEPS:
            xd = _x_tile(xh_ptr, stride_xh, hi_off, (j0 + (i + 4) * NB) * 32, xr, xm, M)
        cp.wait_group(STEPS - 1 - i + LATER)  # this step's weights and scales are in
        gl.thread_barrier()  # (every thread's copies, and the ring slot stored in the step before)
        xs = x_smem.index(i % 2)
        for b in gl.static_range(NB):
            clo, chi = _weight_codes(w_smem.index(i).slice(b * 32, 32, dim=1).load(AL))
            dlo = mma_v2(clo, xs.slice(b * 32, 32).load(BL), gl.zeros([BN, BM], gl.float32, mma))
            dhi = mma_v2(chi, xs.slice(NB * 32 + b * 32, 32).load(BL), gl.zeros([BN, BM], gl.float32, mma))
            slo = s_smem.index(2 * (i * NB + b)).load(ROWS).to(gl.float32)
            shi = s_smem.index(2 * (i * NB + b) + 1).load(ROWS).to(gl.float32)
            acc = gl.fma(dlo, slo[:, None], acc)
            acc = gl.fma(dhi, shi[:, None], acc)
        if i + 1 < STEPS:  # step i + 1's x̂ into the ring slot step i - 1 used (every warp is past it)
            x_smem.index((i + 1) % 2).store(xa)
        if i + 2 < STEPS:
            xa = xb
        if i + 3 < STEPS:
            xb = xc
        if i + 4 < STEPS:
            xc = xd

    acc = acc * p2[None, :]
    if HAS_P or HAS_BIAS:
        cp.wait_group(0)
        gl.thread_barrier()
    if HAS_P:
        if first:
            PA: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=mma, k_width=1)
            PB: gl.constexpr = gl.DotOperandLayout(operand_index=1, parent=mma, k_width=1)
            ua = u_smem.permute([1, 0]).load(PA).to(gl.float32)  # [BN, RP]
            pt = p_smem.load(PB)
            ph = _tf32_hi(pt)
            acc = mma_v2(ua, pt - ph, acc, input_precision="tf32")
            if up_ptr.dtype.element_ty == gl.float32:  # (16-bit proj_up is exact in tf32: no remainder)
                uh = _tf32_hi(ua)
                acc = mma_v2(ua - uh, ph, acc, input_precision="tf32")
                ua = uh
            acc = mma_v2(ua, ph, acc, input_precision="tf32")
    if HAS_BIAS:
        acc = acc + b_smem.load(ROWS).to(gl.float32)[:, None]  # (zeros past split 0)

    omask = (on < N)[:, None] & mmask[None, :]
    o_ptrs = out_ptr + om.to(gl.int64)[None, :] * stride_om + on[:, None]
    if IS_SPLIT:
        MN = N.to(gl.int64) * M
        pp = part_ptr + om.to(gl.int64)[None, :] * N + on[:, None]
        gl.store(pp + s * MN, acc, mask=omask)
        gl.thread_barrier()
        old = gl.atomic_add(cnt_ptr + pid, 1, sem="acq_rel", scope="gpu")
        if old == SPLIT_K - 1:  # the tile's last program: splits 0..S-1 in order, from 0.0
            tot = gl.zeros([BN, BM], gl.float32, mma)
            for ss in range(0, SPLIT_K):
                tot = tot + gl.load(pp + ss * MN, mask=omask, other=0.0, cache_modifier=".cg")
            gl.store(o_ptrs, tot.to(out_ptr.dtype.element_ty), mask=omask)
            gl.atomic_xchg(cnt_ptr + pid, 0, sem="relaxed", scope="gpu")
    else:
        gl.store(o_ptrs, acc.to(out_ptr.dtype.element_ty), mask=omask)
