"""The search space of ``kernels_bench.py --tune``: the launch configurations the ahead-of-time search times for
kernel 2 (:func:`small_m_candidates` up to 64 tokens, :func:`large_m_candidates` above, with
:func:`mid_m_candidates`, kernel 2 with x̂ ready, up to 1024 tokens) and for kernel 1 (:func:`quant_candidates`).
Pure functions of the layer shape and the token count: no GPU, no timing (the search itself, its timers and the
table it writes are in ``kernels_bench.py``). Each comment says why a candidate is offered, with the measurement or
the sm_90 machine code (``kernels_sass.py``) behind it.
"""
from __future__ import annotations

import dataclasses
import math


def _split_for(n, k, bn, mult, nb=1, sms=132):
    tiles = math.ceil(n / bn)
    return max(1, min(max(1, (k // 64) // nb), math.ceil(mult * sms / tiles)))


def _one_wave_splits(m, n, k, bn, bm, nb, per_sm=(2, 3, 4), sms=132):
    """The largest K splits whose grid of (N tiles x M tiles x split) programs fits one wave at ``per_sm`` programs
    per SM (whole K tiles of ``nb`` blocks per split). 2: 32-token tiles at 4 warps and 3-4 stages fit only two
    programs per SM (189 registers; ``kernels_sass.py``), and the shipped M = 32 entries of 3072x12288 / 3072x14336
    run 1.82 / 1.70 waves (untimed against one wave)."""
    tiles = math.ceil(n / bn) * math.ceil(m / bm)
    kblk = max(1, (k // 64) // nb)
    return {max(1, min(kblk, p * sms // tiles)) for p in per_sm}


def small_m_candidates(m, n, k):
    """M <= 64: the dequant fast path around its heuristic (tile width, K tile, split) + the exact path. From 32
    tokens also 2 pipeline stages and tiles of half the heuristic's tokens: the x̂ stages of a 64-token tile fill the
    shared memory of one program per SM (135 KB at 128x64, 4 blocks, 3 stages), a 32-token tile's fit three (H100,
    3072x12288, M = 64: 38.0 µs with 32-token tiles, 2 stages, split 2 against 43.1 µs with 64-token tiles)."""
    from qwam_hf._kernels._tuning import heuristic_gemm_config

    h = heuristic_gemm_config(m, n, k)
    out = {h, heuristic_gemm_config(m, n, k, mode="exact")}
    for bm in sorted({h.block_m} | ({h.block_m // 2} if h.block_m >= 32 else set())):
        out |= _dequant_candidates(m, n, k, bm, extra=bm != h.block_m)
    return sorted(out, key=str)


#: registers per thread at which 4 / 3 programs of 4 warps fit one SM (sm_90: 64K registers, allocated per warp
#: in steps of 8 per thread): the caps tried on kernel 2's x̂-from-kernel-1 tiles (128 wide, 16 / 32 tokens, whose
#: compiler choice is 137 / 168-218 registers: 3 / 2 programs; sm_90 SASS: spill-free at 128 on the 16-token tiles
#: of K = 3072 / 14336 and at 168 on most 32-token ones, ``benchmarks/kernels_sass.py --config max_registers=...``)
REGISTER_CAPS = (128, 168)


def _dequant_candidates(m, n, k, bm, extra=False):
    """The dequant-mode configs of :func:`small_m_candidates` with ``bm``-token tiles (``extra``: a tile other than
    the heuristic's, only the x̂-from-kernel-1 variants)."""
    from qwam_hf._kernels._tuning import GemmConfig

    out = set()
    # (128, 2) / (64, 2): 2 warps, mma.sync from registers (no per-K-step shared-memory fence as with wgmma)
    for bn, w in ((128, 4), (256, 8), (64, 4), (128, 2), (64, 2)):
        if bn == 64 and n >= 2048 and w == 4:
            continue
        if w == 2 and bm > 32:
            continue
        for nb in (2, 4):
            if bm >= 64 and w == 4:
                w = 8  # 4 warps x BM=64 spills
            # (stages, running exponent): 4 stages (3 at 4 blocks) with and without it, + 3 stages at 2 blocks (the
            # running exponent won at M = 64 on 1024x3072 / 3072x1024), + 2 stages from 32 tokens (shared memory)
            variants = [(4 if nb <= 2 else 3, online) for online in (False, True)] + ([(3, False)] if nb <= 2 else [])
            variants += [(2, False)] if m >= 32 else []
            if extra:
                variants = [v for v in variants if not v[1]]
            # about 2-4 programs per SM, and the largest splits whose grid is one wave at 3 / 4 programs per SM
            # (H100, 3072x12288, M = 16: split 4 = 384 programs 17.7 µs against 20.5 / 22.3 µs at 5 / 6)
            for split in sorted({_split_for(n, k, bn, mult, nb) for mult in (2, 3, 4)} | _one_wave_splits(m, n, k, bn, bm, nb)):
                for stages, online in variants:
                    # 2 warps: the packed K order (kperm off), read with ldmatrix; the fragment order costs byte
                    # permutes there (sm_90 SASS, 128x16 tile: 4.6 vs 5.6 loop instructions per weight)
                    if not extra:
                        out.add(GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=w, num_stages=stages,
                                           blocks_per_iter=nb, mode="dequant", online_scale=online, kperm=w != 2))
                    if not online:  # x̂ from a first launch (128x16, 4 warps: 3.7 loop instructions per weight)
                        # and, split, the partials summed by the last program of a tile or, at 32+ token tiles,
                        # by a second launch (H200, 3072x12288: 14 % slower at M = 16, 2 % faster at 32)
                        ready = GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=w, num_stages=stages,
                                           blocks_per_iter=nb, mode="dequant", kperm=w != 2, act_prepass=True)
                        for rl in (False, True) if split > 1 and bm >= 32 else (False,):
                            out.add(dataclasses.replace(ready, reduce_launch=rl))
                        # the register caps at which one more program shares an SM (beside kernel 1's, which
                        # hold SMs while kernel 2 starts under PDL)
                        for cap in REGISTER_CAPS if (bn, w) == (128, 4) and bm <= 32 else ():
                            out.add(dataclasses.replace(ready, max_registers=cap))
                if (bn, w, nb) == (128, 4, 2) and bm <= 16:  # 128 registers: 4 programs per SM instead of 3
                    out.add(GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=w, num_stages=4,
                                       blocks_per_iter=nb, mode="dequant", max_registers=128))
    return out


#: fp8-mode tiles (block_m, block_n, blocks_per_iter = K tile / 64, warps, stages), searched only with --tune-fp8
FP8_TILES = [(128, 128, 2, 8, 4), (128, 256, 2, 8, 3), (128, 128, 2, 4, 4), (64, 128, 2, 4, 4), (128, 256, 1, 8, 4),
             (256, 128, 2, 8, 3), (64, 256, 2, 8, 3)]


def large_m_candidates(m, n, k, fp8=False, fp8_tiles=True):
    """M > 64: tensor-core dequant tiles, the exact path, the materialize mode and
    :func:`mid_m_candidates` (x̂ ready, up to 1024 tokens); with ``fp8`` also the opt-in fp8
    mode (a coarser error bound: a table with fp8 entries makes them that layer's default): its Triton tiles, or
    with ``fp8_tiles=False`` (its cuBLAS back-end takes the layer; the tiles do not matter) one config."""
    from qwam_hf._kernels._tuning import GemmConfig, heuristic_gemm_config

    out = {heuristic_gemm_config(m, n, k), heuristic_gemm_config(m, n, k, mode="exact")}
    if fp8:
        out |= {GemmConfig(mode="fp8", block_m=bm, block_n=bn, blocks_per_iter=nb, num_warps=w, num_stages=st)
                for bm, bn, nb, w, st in (FP8_TILES if fp8_tiles else FP8_TILES[:1])}
    for bn, bm, nb in ((128, 64, 2), (128, 128, 2), (256, 64, 2), (256, 128, 2), (256, 128, 1)):
        tiles = math.ceil(n / bn) * math.ceil(m / bm)
        split = 1 if tiles >= 132 else max(1, min(k // 256, 132 // tiles))
        out.add(GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=8, num_stages=3, blocks_per_iter=nb,
                           mode="dequant"))
    out.add(GemmConfig(mode="materialize"))  # bf16 workspaces + one cuBLAS GEMM
    out |= mid_m_candidates(m, n, k)
    return sorted(out, key=str)


def mid_m_candidates(m, n, k):
    """Kernel 2 with x̂ ready (``act_prepass``) above 64 tokens, where the table's entries are the materialize mode on
    most layers (which writes and rereads the whole dequantized weight every call: 3072x12288 at M = 128 takes 86.5 µs
    against 32.4 µs at M = 64 on the x̂-ready 32-token tile; H100, 2026-12-25).

    65-128 tokens (the M = 128 bucket): the tile that won every M = 64 search of the three widest layers on the H100
    (128 weight rows x 32 tokens, 4 warps, 2 packed blocks per K step) over twice the token tiles, and the same with
    64 tokens on 8 warps (each weight tile dequantized for half as many token tiles: sm_90 SASS at 3072x12288, 3.8
    loop instructions per weight code against 3.0, so 7.6 against 11.9 per code over M = 128; 127 registers, 2
    programs per SM), with the splits whose grid is one wave (at 2-4 programs per SM for the 32-token tile, as at
    M = 64; at 1-2 for the 64-token one).

    129-1024 tokens: the large tiles with x̂ ready, which were candidates there only dequantizing x themselves (sm_90
    SASS at 3072x12288, M = 256, ``kernels_sass.py``: 128 x 128 on 8 warps 4.0 loop instructions per weight code
    with x̂ ready against 9.9 without; 128 x 64 3.8 at 127 registers, 2 programs per SM; 256 x 64 3.0 at 213
    registers; no spills; 256 x 128 spills and is left out), split 1 and the one-wave splits at 1-2 programs per SM;
    the 128 x 64 tile also at splits 2-4. At 3072x12288, M = 256 it was 99.0 µs against 53.5 µs at M = 128 (H100,
    2026-12-25): its 384 programs at 2 per SM are 1.45 waves, so two rounds where M = 128 has one; split 2 makes
    2.9 waves of half the work each (three rounds of half length). Searched on an H200 (2026-12-25), no split of it
    won at 256 or 512 tokens, where the materialize mode stays ahead on most layers.

    Stages: 2-4 up to 128 tokens, 3-4 above (H100, 2026-12-25: three beat two on every x̂-ready tile searched at
    128-512 tokens, by 8-20 %; four keep the programs per SM of three on the 128 x 32 and 128 x 64 tiles, sm_90
    SASS; on an H200 four won by < 1 % on the two 1024 x N layers at M = 128 and 1.5 % on 3072x14336 at 256)."""
    from qwam_hf._kernels._tuning import GemmConfig

    extra = {1}
    if m <= 128:
        tiles, stage_counts = ((128, 32, 4, (2, 3, 4)), (128, 64, 8, (1, 2))), (2, 3, 4)
    elif m <= 1024:
        tiles, stage_counts = ((128, 64, 8, (1, 2)), (128, 128, 8, (1,)), (256, 64, 8, (1,))), (3, 4)
        extra = {1, 2, 3, 4}  # (128 x 64 only) the last wave's fill: 384 programs at 2 per SM are 1.45 waves
    else:
        return set()
    return {GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=w, num_stages=stages, blocks_per_iter=2,
                       mode="dequant", act_prepass=True)
            for bn, bm, w, per_sm in tiles
            for split in _one_wave_splits(m, n, k, bn, bm, 2, per_sm) | (extra if bm == 64 and bn == 128 else {1})
            for stages in stage_counts}


def quant_candidates(m, k, block):
    """Kernel 1: the fast path at 1..16 tokens per program x rank slice x (one launch / p first) x rotation (tensor-core
    products / butterflies at <= 4 tokens) + the exact kernel."""
    from qwam_hf._kernels import _tuning
    from qwam_hf._kernels._tuning import QuantConfig

    qc = {_tuning.heuristic_quant_config(m, k, block, True), _tuning.heuristic_quant_config(m, k, block, True, mode="exact")}
    if block in _tuning.FAST_QUANT_BLOCKS:
        ch = max(256, block)
        for bm in ((1, 2, 4, 8) if m <= 64 else (2, 4, 8, 16)):
            for split in (False, True):
                for rc in ((2, 8, 16) if bm < 16 else (8,)):  # bm = 16: tensor-core dots, no rank slices
                    for w in ((4, 8) if bm == 1 else (8,)):
                        qc.add(QuantConfig(block_m=bm, chunk=ch, split=split, num_warps=w, mode="fast", rank_chunk=rc))
                    if block > 1 and bm <= 4 and rc >= 8:  # butterfly rotation: fewest instructions at 1-4 tokens
                        # 16 warps at 1-2 tokens: a shorter instruction stream per warp (sm_90 SASS, K = 1024, one
                        # token: 1,296 per thread at 16 warps vs 1,792 at 8; 1,240 with rank slices of 32); 4 warps:
                        # half the SM footprint beside kernel 2's programs (timed inside the layer: quant_layer)
                        for w in ((4, 8, 16) if bm <= 2 else (8,)):
                            qc.add(QuantConfig(block_m=bm, chunk=ch, split=split, num_warps=w, mode="fast",
                                               rank_chunk=rc, butterfly=True))
                            if not split and k > block and bm <= 2:  # two launches: V's rows before the wait
                                qc.add(QuantConfig(block_m=bm, chunk=ch, split=False, num_warps=w, mode="fast",
                                                   rank_chunk=rc, butterfly=True, v_before_wait=True))
                            if rc == 16 and w == 16:
                                qc.add(QuantConfig(block_m=bm, chunk=ch, split=split, num_warps=w, mode="fast",
                                                   rank_chunk=32, butterfly=True))
        if m > 64 and block in _tuning.TRANSPOSED_BLOCKS:  # many tokens: the tile kernel (2-D dots only)
            # 16-token tiles at 8 / 16 warps (one program per SM), 8-token tiles at 4 warps (two per SM: sm_90 SASS,
            # block 1024, benchmarks/kernels_sass.py --kernel tile)
            for bm, w in ((16, 8), (16, 16), (8, 4)):
                qc.add(QuantConfig(block_m=bm, chunk=ch, split=False, num_warps=w, mode="fast", transposed=True))
    # the likely winners first, so that a search cut short by its deadline has timed them: the tile kernel at many
    # tokens (every measured winner there), then the rest in a fixed order
    return sorted(qc, key=lambda c: (not c.transposed, str(c)))
