"""Ahead-of-time tuning tables for the two kernels (pure Python: no GPU, no Triton needed).

The shipped table (``tuning_h100.json`` beside this file) was measured with
``python benchmarks/kernels_bench.py --tune`` on one H100 and maps a layer shape ``(N, K)`` and an M bucket
to a launch configuration, so the first robot step never waits for an autotuner. Shapes that are not in
the table get :func:`heuristic_gemm_config` / :func:`heuristic_quant_config`, which follow the same rules
the table was searched around (split-K to fill the GPU at small M, tensor-core tiles at large M).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

#: M buckets (upper bounds, inclusive) the tables are keyed by
M_BUCKETS = (1, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192)
TABLE_VERSION = 1
#: kernel-2 modes: the exact int8 path, the fp16 dequantize-then-dot fast path, bf16 workspaces + cuBLAS, and the
#: opt-in e4m3 workspaces + fp8 tensor-core GEMM
GEMM_MODES = ("exact", "dequant", "materialize", "fp8")
#: kernel-1 modes: the bit-exact butterfly kernel and the two-launch tensor-core fast path
QUANT_MODES = ("exact", "fast")
#: Hadamard blocks the kernel-1 fast path takes (H_A ⊗ H_C with A, C in {16, 32}; 1 = no rotation)
FAST_QUANT_BLOCKS = (1, 256, 512, 1024)
#: Hadamard blocks that QuantConfig.transposed applies to (32-channel rows: A·32 with A in {16, 32})
TRANSPOSED_BLOCKS = (512, 1024)
#: from this many tokens on, kernel 2's default (where the table has no entry) is the materialize mode: faster than
#: the tuned dequant tiles at M = 1024 and 8192 (H100, 2026-12-14), and than the dequant tiles at M = 256 on 7 of the
#: 8 layer shapes and at M = 512 on all 8, by up to 1.7x (H100, 2026-12-25, docs/kernels_log.md)
MATERIALIZE_FROM_M = 129
#: from this many tokens on, kernel 1's default is the transposed tile kernel at every K; from 65 tokens on it is
#: where tokens x Hadamard blocks reach TILE_FROM_TOKEN_BLOCKS (H100, 2026-12-25: the tile kernel won at K = 3072 /
#: 4096 from M = 256 and at K = 14336 from M = 128, the fast kernel at K = 1024 up to M = 512 and at K = 3072 /
#: 4096 at M = 128)
TILE_FROM_M = 513
TILE_FROM_TOKEN_BLOCKS = 768
_HERE = Path(__file__).resolve().parent


def m_bucket(m: int) -> int:
    """The smallest bucket >= ``m`` (the largest bucket for anything bigger)."""
    if m <= 0:
        raise ValueError(f"M must be positive, got {m}")
    for b in M_BUCKETS:
        if m <= b:
            return b
    return M_BUCKETS[-1]


def _next_pow2(v: int) -> int:
    return 1 << max(0, (int(v) - 1).bit_length())


@dataclass(frozen=True)
class GemmConfig:
    """Launch configuration of kernel 2 (the packed W4A4 GEMM).

    ``block_n`` output channels x ``block_m`` tokens per program, ``split_k`` programs along K (reduced
    by the last-arriving program, deterministic order), ``prefetch`` register double-buffering of the
    packed tiles, ``num_warps`` / ``num_stages`` as in Triton.

    ``mode="exact"``: one int8 tensor-core dot per 32-channel group, scales in an fp32 epilogue (bit-exact
    W4A4 arithmetic). ``mode="dequant"``: ``blocks_per_iter`` packed 32-byte blocks (64 codes each) per
    iteration are dequantized to fp16 in registers and multiplied with one fp16 dot (fp32 accumulation);
    each operand is rounded once to fp16 (relative <= 2^-11 per term), see ``docs/kernels.md``. ``kperm``
    (dequant only): both operands' K order inside each 32-byte block follows the tensor-core fragment, so that a
    thread reads its weight bytes from shared memory 8 at a time (sm_90 SASS at 128x16, 2 blocks: 8 LDS.64
    instead of 32 LDS.U16 and a third of the byte permutes per iteration; H100, tuned launches at M = 16:
    22.58 vs 23.94 µs at 3072x12288, 8.48 vs 8.59 µs at 1024x3072: the default); off: the packed order. ``online_scale`` (dequant
    only): the per-token power of two that normalises the activations is a running exponent (accumulator
    rescaled exactly as it rises) instead of a pre-pass over the split's scales; same error bound.
    ``max_registers`` (exact / dequant): a cap on registers per thread handed to ptxas (Triton's ``maxnreg``;
    0 = the compiler's choice). At 128x16 tiles and 4 warps the dequant kernel uses 136 registers, 3 programs per
    SM; capped at 128 (no spills in the sm_90 SASS, 566 instead of 561 loop instructions) 4 programs fit.
    ``act_prepass`` (dequant only, not with ``online_scale``): a small first launch dequantizes the activations
    once into an fp16 workspace (``_triton.gemm.act_prepass_kernel``, the same x̂ and 2^e), so the main loop
    takes its activation tile from memory through shared memory straight into the tensor core instead of
    dequantizing, storing and fencing it at every K step; bit-identical results, one more launch (slower than the
    fused loop in every H100 profile, 3072x12288 at M = 16). Through ``_api.quantized_linear`` (what a model
    runs) kernel 1 writes that operand itself where it can, and there is no first launch: the tuner keeps it per
    entry where the layer measured faster.
    ``pdl`` (exact / dequant, Hopper and newer): programmatic dependent launch for this layer, chosen per entry by
    the tuner (``QWAM_PDL=1`` / ``0`` forces it on / off everywhere): kernel 2 is launched while kernel 1 runs and
    waits for it in-kernel; bit-identical results.
    ``reduce_launch`` (exact / dequant, where ``split_k`` > 1): the split-K partials are summed by a second, small
    launch (``_triton.gemm.split_sum_kernel``; with ``pdl`` a programmatic dependent of kernel 2, waiting for it
    in-kernel) instead of by the last program to reach each output tile, which needs a GPU-wide fence, a counter
    round trip and then reads every partial of its tile alone (2.8-6 µs of the layer on an H100 at M = 16-32,
    docs/kernels_log.md). Same splits summed in the same order: bit-identical results. H200, 3072x12288: 14 % slower
    at M = 16, 2.1 % faster at M = 32; a tuner candidate at tiles of 32+ tokens, in no shipped entry.
    ``tma`` (dequant only, Hopper and newer): the weight bytes of each K step come through a TMA tensor descriptor
    (one bulk copy a step, zeros past the tensor) instead of per-thread 16-byte copies; the scales and the
    activations as before, so bit-identical results. Built 2026-12-25, not yet timed on a GPU: in no shipped entry,
    a switch of the tuner's ``--tune-only flip:tma``. Where the GPU or the weight's alignment does not allow TMA
    (``_runtime.tma_weights``) the entry runs without it. Each eager launch encodes the descriptor on the host
    (Triton's launcher, a few µs of Python); a CUDA-graph replay, as the tuner times and a WAM runs, does not.
    ``mode="materialize"`` (many tokens, bf16 / fp16 outputs; fp32 outputs run the dequant heuristic): both
    operands dequantized once to bf16 workspaces and one cuBLAS bf16 GEMM (``_gemm._materialize_gemm``; each
    operand rounded once to bf16, relative <= 2^-8); the other fields are unused. The default from
    ``MATERIALIZE_FROM_M`` tokens on where the table has no entry (H100, kernel 2 at M = 1024 / 8192: 1.7-2.3x
    faster than the tuned dequant tiles at 1024x3072 and 3072x12288; the whole layer at M = 256 / 512 up to 1.5x /
    1.7x faster than the dequant tiles).
    ``mode="fp8"`` (opt-in, many tokens; never a default): both operands dequantized once to e4m3 workspaces
    with one fp32 factor per token / output channel and one fp8 tensor-core GEMM, ``block_m`` x ``block_n`` tiles
    and K tiles of ``64 · blocks_per_iter`` channels (``_fp8.fp8_gemm``; about 16x the materialize bound per
    term, 0.3 dB SQNR on random layers, ``docs/kernels_design.md``).
    """

    block_n: int = 128
    block_m: int = 16
    split_k: int = 1
    prefetch: bool = False
    num_warps: int = 4
    num_stages: int = 4
    blocks_per_iter: int = 2
    mode: str = "exact"
    kperm: bool = True
    online_scale: bool = False
    max_registers: int = 0
    act_prepass: bool = False
    pdl: bool = False
    reduce_launch: bool = False
    tma: bool = False

    def flipped(self, field: str) -> "GemmConfig | None":
        """This config with its boolean switch ``field`` flipped (turning ``act_prepass`` on also clears
        ``online_scale``, which it excludes), or None where the switch does not apply to it: ``act_prepass`` and
        ``tma`` only in dequant mode, none in the materialize / fp8 modes. Any other name: a ValueError that lists
        the switches.
        (``kernels_bench.py --tune-only flip:<field>``, ``kernels_timeline.py --flip``.)"""
        switches = [f.name for f in fields(self) if isinstance(getattr(self, f.name), bool)]
        if field not in switches:
            raise ValueError(f"{field!r} is not a switch of GemmConfig; choose from {switches}")
        applies = self.mode == "dequant" if field in ("act_prepass", "tma") else self.mode not in ("materialize", "fp8")
        if not applies:
            return None
        return replace(self, **{field: not getattr(self, field)}, **({"online_scale": False} if field == "act_prepass"
                                                                        else {}))

    def validate(self) -> "GemmConfig":
        for name in ("block_n", "block_m"):
            v = getattr(self, name)
            if v < 16 or v & (v - 1):
                raise ValueError(f"GemmConfig.{name}={v} must be a power of two >= 16")
        if self.split_k < 1:
            raise ValueError(f"GemmConfig.split_k={self.split_k} must be >= 1")
        if self.num_warps not in (1, 2, 4, 8, 16):
            raise ValueError(f"GemmConfig.num_warps={self.num_warps} must be a power of two <= 16")
        if self.num_stages < 1:
            raise ValueError(f"GemmConfig.num_stages={self.num_stages} must be >= 1")
        if self.max_registers and not 32 <= self.max_registers <= 255:
            raise ValueError(f"GemmConfig.max_registers={self.max_registers} must be 0 (the compiler's choice) or "
                             "32-255 registers per thread")
        if self.mode not in GEMM_MODES:
            raise ValueError(f"GemmConfig.mode={self.mode!r} must be one of {GEMM_MODES}")
        allowed = (1, 2, 4) if self.mode == "exact" else (1, 2) if self.mode == "fp8" else (1, 2, 4, 8)
        if self.blocks_per_iter not in allowed:
            raise ValueError(f"GemmConfig.blocks_per_iter={self.blocks_per_iter} must be in {allowed} for mode {self.mode!r}")
        if self.mode == "dequant" and self.prefetch:
            raise ValueError("GemmConfig.prefetch is an exact-mode option (dequant mode uses num_stages)")
        if self.act_prepass and (self.mode != "dequant" or self.online_scale):
            raise ValueError("GemmConfig.act_prepass is a dequant-mode option without online_scale (the pre-pass "
                             "fixes each split's power of two before the main loop)")
        if self.mode == "fp8" and (self.split_k != 1 or self.prefetch or self.online_scale or self.act_prepass or self.pdl
                                   or self.max_registers or self.reduce_launch):
            raise ValueError("GemmConfig(mode='fp8') takes only block_m, block_n, blocks_per_iter (K tile / 64), "
                             "num_warps and num_stages")
        if self.tma and self.mode != "dequant":
            raise ValueError("GemmConfig.tma is a dequant-mode option (the weight loads of its K loop)")
        if self.mode == "exact" and self.online_scale:
            raise ValueError("GemmConfig.online_scale is a dequant-mode option (the exact path has no fp16 operands)")
        return self


@dataclass(frozen=True)
class QuantConfig:
    """Launch configuration of kernel 1 (the activation path).

    ``mode="fast"`` (Hadamard blocks 1, 256, 512, 1024): one program per (``block_m`` <= 16 tokens, one Hadamard
    block) doing the rotation (butterflies or two tensor-core products), ``p``, the deflation and INT4
    (``chunk`` unused);
    codes may differ from the reference by one at near-ties. ``p = Vᵀx̃`` comes from the rotated tiles
    themselves when K is one block, or when ``split`` and the grid fits the GPU (one launch: the programs of
    a row block meet at a counter barrier; ``block_m`` is raised until the grid fits); otherwise from a tiny
    first launch with the offline-folded ``V' = diag(s)⁻¹HV``. ``mode="exact"``: the bit-exact butterfly
    kernel below.

    ``block_m`` tokens x ``chunk`` channels per program (``chunk`` a power of two that the Hadamard block
    divides). With a branch, ``block_m >= 16`` computes ``p`` and the deflation with tensor-core dots and
    ``block_m < 16`` with CUDA-core FMAs in rank slices of ``rank_chunk`` (more, smaller programs at tiny M).
    ``split`` runs one program per chunk with an in-kernel barrier for ``p`` (small M); otherwise each program
    loops over the chunks of its rows (large M). ``butterfly`` (fast mode): the rotation as the reference's
    butterflies instead of the two tensor-core products (x̃ bit-identical to the reference; about a seventh of
    the rotation's instructions at one token per program, faster at 1-4 tokens in every H100 measurement: the default there).
    ``transposed`` (fast mode, ``block_m`` 16 or 8, Hadamard blocks 512 / 1024; others ignore it): many tokens --
    ``quant_tile_kernel``, the tile held in a transposed channel order so that every step is a 2-D tensor-core
    dot (sm_90 SASS at 16 warps: 90k thread-instructions per token-block against 337k and 246 spills for the
    8-token kernel), ``p`` from the first launch. ``block_m=8`` halves the tile (block 1024 at 4 warps: 68 KB of
    shared memory and 255 registers, two programs per SM where the 16-token tile at 8 warps fits one, about the
    same instructions per token; H200, M = 8192: 2-11 % faster: the default past 4096 tokens). The default
    from ``TILE_FROM_M`` tokens on (H100, M = 8192: 82 vs 379 µs at K = 1024, 248 vs 423 µs at K = 3072), and from
    65 tokens where tokens x Hadamard blocks reach ``TILE_FROM_TOKEN_BLOCKS`` (H100, M = 512: 19.4 vs 25.9 µs at
    K = 3072, 63.8 vs 92.8 µs at K = 14336).
    ``p_splits`` (fast mode, where ``p`` comes from the first launch): how many programs split K in that launch
    per row block (0: about 128 programs in all; capped at one per 128 channels).
    ``v_before_wait`` (fast mode, where ``p`` comes from the first launch and the deflation follows): the main
    launch loads the deflation's rows of ``V`` before it waits for that launch (one tile at ``block_m`` 16, else
    the first two rank slices, held in registers), so that their cold read overlaps the wait; bit-identical. H100,
    2026-12-25, the layer at M = 16 (two A/B pairs each): 3072x12288 21.27 → 20.20 µs, 14336x3072 27.50 → 26.52,
    3072x3072 14.98 → 14.46; at two tokens per program it costs registers (K = 14336, M = 32: 103 → 151 per
    thread, one program per SM instead of two) and kernel 1 alone slowed 11.8 → 13.7 µs; on 4 warps, chosen inside
    the layer (``kernels_bench.py --tune-what quant_layer``), it is the H100 entry there since 2026-12-25. The
    heuristic's choice at one token per program; per entry in the shipped table.
    """

    block_m: int = 16
    chunk: int = 1024
    split: bool = True
    num_warps: int = 8
    mode: str = "exact"
    rank_chunk: int = 8
    butterfly: bool = False
    transposed: bool = False
    p_splits: int = 0
    v_before_wait: bool = False

    def validate(self) -> "QuantConfig":
        if self.block_m < 1 or self.block_m & (self.block_m - 1):
            raise ValueError(f"QuantConfig.block_m={self.block_m} must be a power of two")
        if self.chunk < 64 or self.chunk & (self.chunk - 1):
            raise ValueError(f"QuantConfig.chunk={self.chunk} must be a power of two >= 64")
        if self.num_warps not in (1, 2, 4, 8, 16):
            raise ValueError(f"QuantConfig.num_warps={self.num_warps} must be a power of two <= 16")
        if self.mode not in QUANT_MODES:
            raise ValueError(f"QuantConfig.mode={self.mode!r} must be one of {QUANT_MODES}")
        if self.rank_chunk not in (1, 2, 4, 8, 16, 32):
            raise ValueError(f"QuantConfig.rank_chunk={self.rank_chunk} must be a power of two <= 32")
        if not isinstance(self.butterfly, bool):
            raise ValueError(f"QuantConfig.butterfly={self.butterfly!r} must be True or False")
        if not isinstance(self.p_splits, int) or self.p_splits < 0:
            raise ValueError(f"QuantConfig.p_splits={self.p_splits!r} must be an int >= 0 (0: automatic)")
        for name in ("transposed", "v_before_wait"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"QuantConfig.{name}={getattr(self, name)!r} must be True or False")
        if self.transposed and (self.mode != "fast" or self.block_m not in (8, 16)):
            raise ValueError("QuantConfig.transposed is a fast-mode option for block_m=8 or 16 "
                             f"(got mode={self.mode!r}, block_m={self.block_m})")
        if self.mode == "fast" and self.block_m > 16:
            raise ValueError(f"QuantConfig.block_m={self.block_m} must be <= 16 in fast mode")
        return self


#: fields of earlier releases' tables that were removed, with the only value they may still carry
#: (``GemmConfig.l2_prefetch``: the weight slice prefetched into L2 at each program's start, measured slower than
#: none at every split on the H100; ``late_release`` / ``ready_release``: kernel 1's main launch releasing kernel 2
#: after its wait for the p launch / once x is rotated instead of at its start, measured no faster on the H100 and
#: the H200 and in no table entry, removed after commit 348a67b; docs/kernels_design.md)
_REMOVED_FIELDS = {"GemmConfig": {"l2_prefetch": False, "late_release": False, "ready_release": False}}


def _from_dict(cls: type, d: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    for name, default in _REMOVED_FIELDS.get(cls.__name__, {}).items():
        if name in d and d[name] != default:
            raise ValueError(f"{cls.__name__}.{name}={d[name]!r} in the tuning table is no longer supported (the "
                             "option was removed); delete the field or re-run benchmarks/kernels_bench.py --tune")
        d = {key: val for key, val in d.items() if key != name}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)} in tuning table")
    return cls(**d).validate()


# ---------------------------------------------------------------------------------------------- heuristics
def heuristic_gemm_config(m: int, n: int, k: int, num_sms: int = 132, mode: str = "dequant") -> GemmConfig:
    """Rules of thumb for shapes missing from the table (``mode`` picks the kernel-2 path).

    Small M (<= 64): the weights are the traffic, so every SM must stream them: 64/128-row weight tiles and a
    split-K that gives about two programs per SM. Large M: tensor-core tiles, split-K only when the tiles
    alone do not fill the GPU.
    """
    if mode == "exact":
        return _heuristic_exact(m, n, k, num_sms)
    if mode == "materialize":
        return GemmConfig(mode="materialize")
    if mode == "fp8":
        # the fastest of the tuner's fp8 tiles on an H200 at M = 1024 / 8192 (benchmarks/results/kernels_tuning_log_fp8_triton_h200_20261224.json)
        return GemmConfig(mode="fp8", block_m=128, block_n=128, blocks_per_iter=2, num_warps=8, num_stages=4)
    if mode != "dequant":
        raise ValueError(f"unknown kernel-2 mode {mode!r}")
    nblk = max(1, math.ceil(k / 64))  # 32-byte packed blocks (2 groups of 32 channels)
    if m <= 64:
        # SASS (sm_90, no spills): ~0.30 instructions per weight byte and warp at BN=256/8 warps, 0.32 at
        # BN=128/4 warps (BM=16); BM=64 needs 8 warps
        bm = max(16, _next_pow2(m))
        bn = 256 if n >= 8192 else 128 if n >= 2048 else 64
        warps = 8 if (bn == 256 or bm >= 64) else 4
        tiles = math.ceil(n / bn)
        split = max(1, min(nblk, math.ceil(2 * num_sms / tiles)))
        bps = math.ceil(nblk / split)
        nb = 4 if (bps >= 8 and bm < 64) else 2 if bps >= 2 else 1  # BM=64 with NB=4 spills
        bps = math.ceil(bps / nb) * nb
        split = math.ceil(nblk / bps)
        return GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=warps, num_stages=4 if nb <= 2 else 3,
                          blocks_per_iter=nb, mode="dequant")
    # SASS: 128x128 tiles issue ~1.5x their MMA time in dequant work, 256x128 about 1x (activation dequant
    # amortised over twice the weight rows), so large M takes 256-wide weight tiles
    bm = 64 if m <= 256 else 128
    bn = 128 if m <= 256 else 256
    tiles = math.ceil(n / bn) * math.ceil(m / bm)
    split = 1
    if tiles < num_sms:
        split = max(1, min(nblk // 4, num_sms // tiles))
    return GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=8, num_stages=3, blocks_per_iter=2,
                      mode="dequant")


def _heuristic_exact(m: int, n: int, k: int, num_sms: int = 132) -> GemmConfig:
    """The exact int8 path's rules (kept for ``mode="exact"`` and the dequant-mode guard's fallback)."""
    blocks = max(1, math.ceil(k / 64))
    if m <= 64:
        bm = max(16, _next_pow2(m))
        bn = 128 if n >= 2048 else 64
        tiles = math.ceil(n / bn)
        target = 2 * num_sms
        split = max(1, min(blocks // 2, math.ceil(target / tiles)))
        return GemmConfig(block_n=bn, block_m=bm, split_k=split, prefetch=False, num_warps=8 if bm >= 64 else 4,
                          num_stages=4, blocks_per_iter=2)
    bm = 64
    bn = 128
    tiles = math.ceil(n / bn) * math.ceil(m / bm)
    split = 1
    if tiles < num_sms:
        split = max(1, min(blocks // 4, num_sms // tiles))
    return GemmConfig(block_n=bn, block_m=bm, split_k=split, prefetch=False, num_warps=8, num_stages=3, blocks_per_iter=2)


def heuristic_quant_config(m: int, k: int, hadamard_block: int, has_p: bool, num_sms: int = 132,
                           mode: str = "fast") -> QuantConfig:
    """Rules of thumb for kernel 1 (``mode="fast"`` where the Hadamard block allows it).

    Fast mode: about 64+ independent programs (tokens per program 1..16 by M), one Hadamard block each.
    Exact mode: one Hadamard block (at least 64 channels) per chunk; with a branch (``p`` needs a dot, i.e. 16
    rows) programs take 16 rows; without one, small M uses fewer rows per program for more parallelism. Split
    mode needs every program resident at once (it waits for the other chunks of its rows), so it is used only
    while the grid fits the GPU.
    """
    if mode == "fast" and hadamard_block in TRANSPOSED_BLOCKS and (
            m >= TILE_FROM_M or (m > 64 and m * math.ceil(k / hadamard_block) >= TILE_FROM_TOKEN_BLOCKS)):
        # many tokens: tiles, 2-D dots only (H100, M = 8192: 82 vs 379 µs at K = 1024); past 4096 tokens
        # 8-token tiles at 4 warps (H200, M = 8192: 2-11 % faster than 16-token tiles at 8 warps at every K measured;
        # at M = 1024 / 4096 the two are within 0-12 % either way, the 16-token tile ahead more often)
        bm, warps = (8, 4) if m > 4096 else (16, 8)
        return QuantConfig(block_m=bm, chunk=hadamard_block, split=False, num_warps=warps, mode="fast", transposed=True)
    if mode == "fast" and hadamard_block in FAST_QUANT_BLOCKS:
        ch = hadamard_block if hadamard_block > 1 else 256
        nch = math.ceil(k / ch)
        # SASS (sm_90): spill-free up to block_m = 8 at 8 warps (16 spills); 8 warps also shorten the
        # per-warp instruction stream, i.e. the latency of these tiny programs (1 token: 3.6k vs 4.1k at 4 warps)
        # above 64 tokens at most 4 per program, so that the rotation stays butterflies (H100, K = 1024, M = 512:
        # 12.5 µs at 4 tokens with butterflies, 42 µs at 8 tokens with the dots)
        bm, cap = 1, 4 if m > 64 else 8
        while bm < cap and math.ceil(m / (2 * bm)) * nch >= 64:
            bm *= 2
        warps = 8
        # split=False: p from a first launch (the one-launch barrier variant measured slower at M <= 64 on the H100);
        # butterflies at <= 4 tokens and rank slices of 16: faster in every measured H100 pair (K = 3072 / 4096,
        # M = 16: 8.3 vs 12.2 µs at 1 token, 8 warps; rank slice 16 vs 8 at 1-8 tokens: 8.3 vs 9.3 ... 21.8 vs 25.4)
        # V's deflation rows before the wait for the p launch at one token per program (H100, M = 16: the layer
        # 4-5 % faster; at two tokens the registers held cost occupancy, see QuantConfig)
        return QuantConfig(block_m=bm, chunk=ch, split=False, num_warps=warps, mode="fast", rank_chunk=16,
                           butterfly=hadamard_block > 1 and bm <= 4, v_before_wait=bm == 1)
    if hadamard_block > 1:
        chunk = max(64, hadamard_block)
    else:
        chunk = min(512, max(64, _next_pow2(k)))
    nch = math.ceil(k / chunk)
    bm = 16 if has_p else min(16, max(1, _next_pow2(m)))
    rows = math.ceil(m / bm)
    split = rows * nch <= num_sms
    warps = 8 if bm * chunk >= 8192 else 4
    return QuantConfig(block_m=bm, chunk=chunk, split=split, num_warps=warps)


# ---------------------------------------------------------------------------------------------- table
class TuningTable:
    """A table of configurations keyed by ``(N, K)`` and the M bucket (``gemm``) or ``K`` (``quant``)."""

    def __init__(self, data: dict[str, Any] | None = None, source: str = "<memory>") -> None:
        data = data or {"version": TABLE_VERSION, "gemm": {}, "quant": {}}
        if data.get("version") != TABLE_VERSION:
            raise ValueError(f"tuning table {source} has version {data.get('version')!r}, expected {TABLE_VERSION}")
        self.source = source
        self.device = data.get("device")
        self.gemm: dict[tuple[int, int, int], GemmConfig] = {}
        self.quant: dict[tuple[int, int, int, bool], QuantConfig] = {}
        for key, cfg in data.get("gemm", {}).items():
            n, k, mb = (int(v) for v in key.split(","))
            self.gemm[(n, k, mb)] = _from_dict(GemmConfig, cfg)
        for key, cfg in data.get("quant", {}).items():
            k, block, mb, has_p = key.split(",")
            self.quant[(int(k), int(block), int(mb), has_p == "1")] = _from_dict(QuantConfig, cfg)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TuningTable":
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read the kernel tuning table {p}: {e}") from e
        return cls(data, source=str(p))

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": TABLE_VERSION,
            "device": self.device,
            "gemm": {f"{n},{k},{mb}": asdict(c) for (n, k, mb), c in sorted(self.gemm.items())},
            "quant": {f"{k},{b},{mb},{int(hp)}": asdict(c) for (k, b, mb, hp), c in sorted(self.quant.items())},
        }

    def save(self, path: str | os.PathLike) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1, sort_keys=True) + "\n")

    def gemm_config(self, m: int, n: int, k: int, num_sms: int = 132) -> GemmConfig:
        cfg = self.gemm.get((n, k, m_bucket(m)))
        if cfg is not None:
            return cfg
        if m >= MATERIALIZE_FROM_M:
            return GemmConfig(mode="materialize")
        return heuristic_gemm_config(m, n, k, num_sms)

    def quant_config(self, m: int, k: int, hadamard_block: int, has_p: bool, num_sms: int = 132) -> QuantConfig:
        cfg = self.quant.get((k, hadamard_block, m_bucket(m), has_p))
        if cfg is None:
            return heuristic_quant_config(m, k, hadamard_block, has_p, num_sms)
        if cfg.mode == "exact" and cfg.split and math.ceil(m / cfg.block_m) * math.ceil(k / cfg.chunk) > num_sms:
            cfg = replace(cfg, split=False)  # grid must be co-resident
        return cfg


@lru_cache(maxsize=None)
def default_table() -> TuningTable:
    """The shipped table (``QWAM_KERNEL_TUNING`` overrides the path); an empty table if none is shipped."""
    path = os.environ.get("QWAM_KERNEL_TUNING") or str(_HERE / "tuning_h100.json")
    if not Path(path).exists():
        return TuningTable(source="<heuristics>")
    return TuningTable.load(path)
