"""Kernel 1's host side (Eq. 2, 3, 8): its mode switch, the offline-folded basis ``V′ = diag(s)⁻¹HV``, launch
configuration, and the launches of the fast kernels (few and many tokens) and the exact kernel."""
from __future__ import annotations

import math
import weakref
from typing import Any, Callable

import torch

from . import _tuning
from ._runtime import GROUP_SIZE, _interpret, _mode_switch, _num_sms, _packed_width, _rank_pad, _Workspace, pdl_enabled


def _sub_chunk(bm: int, chunk: int, rp: int) -> int:
    """Channels per re-read of the parked x̃ (a multiple of 64 for the pair packing); small for CUDA-core tiles."""
    if bm >= 16:
        return min(chunk, 128)
    return min(chunk, max(64, 8192 // (bm * rp)))


def _hscale(block: int) -> float:
    # the reference multiplies fp32 by the Python float 1/sqrt(b), which torch rounds to fp32
    return float(torch.tensor(1.0 / math.sqrt(block), dtype=torch.float32).item())


# ---------------------------------------------------------------------------------------------- mode switch and cached operands
quant_mode, _forced_quant_mode = _mode_switch("quant", "QWAM_QUANT_MODE", _tuning.QUANT_MODES, """Force kernel 1's
    mode inside the block: ``"exact"`` (bit-exact butterflies), ``"fast"`` (two-launch tensor-core path, codes
    may differ by one at near-ties) or ``"auto"``; ``QWAM_QUANT_MODE`` sets it process-wide.""")

#: operands derived once from a layer's tensors: key -> (weak references to the sources, their in-place versions,
#: the derived value)
_derived_cache: dict[tuple, tuple[tuple[Any, ...], tuple[int, ...], Any]] = {}


def _derived(key: tuple, sources: tuple[torch.Tensor, ...], compute: Callable[[], Any]) -> Any | None:
    """``compute()``, kept while every tensor of ``sources`` lives and is not modified in place. None inside a
    CUDA-graph capture when not cached yet (the caller then takes a path without it; warm up once before
    capturing)."""
    ent = _derived_cache.get(key)
    if (ent is not None and all(r() is t for r, t in zip(ent[0], sources))
            and ent[1] == tuple(t._version for t in sources)):
        return ent[2]
    if sources[0].is_cuda and torch.cuda.is_current_stream_capturing():
        return None
    value = compute()

    def _drop(ref: Any, key: tuple = key) -> None:
        cur = _derived_cache.get(key)
        if cur is not None and any(r is ref for r in cur[0]):
            del _derived_cache[key]

    _derived_cache[key] = (tuple(weakref.ref(t, _drop) for t in sources), tuple(t._version for t in sources), value)
    return value


def folded_basis(proj_down: torch.Tensor, smooth: torch.Tensor | None, block: int, rp: int,
                 transposed: bool = False) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(V' = diag(s)⁻¹ H V`` fp32 (K, rp) with ``p = x̃ V = x V'``, ``Vᵀ`` fp16 (rp, K)), rank zero-padded, cached.

    ``transposed`` (the ``quant_tile_kernel``'s order): within each Hadamard block, column ``c·A + a`` of
    ``Vᵀ`` holds channel ``32·a + c`` (A = block / 32).

    Computed once in float64 from the layer's ``proj_down`` / ``smooth`` (not checkpoint tensors) and kept
    while both tensors live and are not modified in place (:func:`_derived`: None inside a CUDA-graph capture
    when not cached yet, and the caller then uses the exact kernel).
    """
    from qwam_hf.ops import block_hadamard

    def compute() -> tuple[torch.Tensor, torch.Tensor]:
        k, r = proj_down.shape
        hv = block_hadamard(proj_down.detach().to(torch.float64).T, block).T  # (K, r)
        vp = hv / smooth.detach().to(torch.float64)[:, None] if smooth is not None else hv
        vp = torch.nn.functional.pad(vp, (0, rp - r)).to(torch.float32).contiguous()
        vt = torch.nn.functional.pad(proj_down.detach().T.to(torch.float16), (0, 0, 0, rp - r)).contiguous()
        if transposed:
            vt = vt.view(rp, k // block, block // 32, 32).transpose(2, 3).reshape(rp, k).contiguous()
        return vp, vt

    sources = (proj_down,) if smooth is None else (proj_down, smooth)
    return _derived(("folded", id(proj_down), id(smooth), block, rp, transposed), sources, compute)


def smooth_reciprocal(smooth: torch.Tensor) -> torch.Tensor | None:
    """``fp32(1 / s)`` per channel, cached like :func:`folded_basis`: the quotient in float64 rounded once to fp32,
    which is the IEEE fp32 quotient ``div_rn(1, s)`` (double rounding is exact for a division when the wider format
    has at least 2·24 + 2 bits), so a kernel multiplying by it computes what its in-kernel ``div_rn`` did."""
    return _derived(("recip", id(smooth)), (smooth,),
                    lambda: (1.0 / smooth.detach().to(torch.float64)).to(torch.float32).contiguous())


# ---------------------------------------------------------------------------------------------- configuration and launches
def _resolve_quant_config(m: int, k: int, block: int, has_p: bool, config: _tuning.QuantConfig | None,
                          num_sms: int) -> _tuning.QuantConfig:
    forced = _forced_quant_mode()
    if config is None:
        config = _tuning.default_table().quant_config(m, k, block, has_p, num_sms)
        if forced != "auto" and config.mode != forced:
            config = _tuning.heuristic_quant_config(m, k, block, has_p, num_sms, mode=forced)
    elif forced == "exact" and config.mode != "exact":
        config = _tuning.heuristic_quant_config(m, k, block, has_p, num_sms, mode="exact")
    cfg = config.validate()
    if cfg.mode == "fast" and block not in _tuning.FAST_QUANT_BLOCKS:
        cfg = _tuning.heuristic_quant_config(m, k, block, has_p, num_sms, mode="exact")
    return cfg


def _quant_outputs(m, kp, g, r, has_p, dev, outs):
    if outs is None:
        out = torch.empty((m, kp), dtype=torch.uint8, device=dev)
        scales = torch.empty((m, g), dtype=torch.float32, device=dev)
        p = torch.empty((m, r), dtype=torch.float32, device=dev) if has_p else None
        return out, scales, p
    out, scales, p = outs
    want = [("x_packed", out, (m, kp), torch.uint8), ("x_scales", scales, (m, g), torch.float32)]
    if has_p:
        want.append(("p", p, (m, r), torch.float32))
    for name, t, shape, dt in want:
        if t is None or tuple(t.shape) != shape or t.dtype != dt or not t.is_contiguous():
            raise ValueError(f"out {name} must be a contiguous {dt} tensor of shape {shape}")
    return out, scales, p


def _partials_tile(nca: int, bm: int, rp: int) -> int:
    """NCAP of quant_fast_kernel: the partials as one tile when it stays small (<= 4096 fp32), else 0 (loop)."""
    ncap = _tuning._next_pow2(nca)
    return ncap if ncap * bm * rp <= 4096 else 0


P_PARTIAL_CHANNELS = 128  # channels per step of quant_p_partial_kernel: [16, 128] x [128, RP] tf32x3, no spills (sm_90)


def p_partial_split(m: int, k: int, p_splits: int = 0) -> tuple[int, int, int]:
    """How ``quant_p_partial_kernel`` splits K: (tokens per program, 128-channel steps per program, number of
    partials NCA). K is split for parallelism at small M (about 128 programs in all; ``p_splits`` overrides the
    count per row block), once at large M (a small partial buffer), where 64-token tiles read V' a quarter as often
    and 128-token tiles from 4096 tokens on an eighth (each program reads V' [K, RP] in fp32 once: at 64 tokens
    that is as many bytes as x itself)."""
    chunks = math.ceil(k / P_PARTIAL_CHANNELS)
    bma = 16 if m <= 256 else 64 if m < 4096 else 128
    nsplit = max(1, min(chunks, p_splits or math.ceil(128 / math.ceil(m / bma))))
    cpp = math.ceil(chunks / nsplit)
    return bma, cpp, math.ceil(chunks / cpp)


def _fast_chunk(block: int) -> int:
    """Channels per program of the fast path's main launch: one Hadamard block (256 without a rotation)."""
    return block if block > 1 else 256


def _quant_fast_launch(x, smooth, block, proj_down, deflate, cfg, outs, emit=None, pdl_requested=False):
    """Kernel 1 fast path (two launches with a branch, one without); None when it cannot run here.

    ``pdl_requested``: the layer's ``GemmConfig.pdl`` (kernel 2 may start at the main launch's start).

    ``emit`` (``(xh, e2, kperm)``, from :func:`quantized_linear` where :func:`_can_emit` holds): the main launch
    writes kernel 2's activation operand into ``xh`` / ``e2`` instead of packed codes and scales; returns p."""
    from . import _triton as tk

    m, k = x.shape
    has_p = proj_down is not None
    r = proj_down.shape[1] if has_p else 0
    rp = _rank_pad(r)
    transposed = cfg.transposed and block in _tuning.TRANSPOSED_BLOCKS
    folded = folded_basis(proj_down, smooth, block, rp, transposed) if has_p else None
    if has_p and folded is None:
        return None
    g = k // GROUP_SIZE
    kp = _packed_width(k)
    dev = x.device
    if emit is None:
        out, scales, p = _quant_outputs(m, kp, g, r, has_p, dev, outs)
    else:
        p = torch.empty((m, r), dtype=torch.float32, device=dev) if has_p else None
        out = scales = emit[1]  # (not written: the x̂ planes go to emit[0])
    ch = _fast_chunk(block)
    a, c = {1: (1, 1), 256: (16, 16), 512: (16, 32), 1024: (32, 32)}[block]
    bma, cpp, nca = p_partial_split(m, k, cfg.p_splits)
    ws = _Workspace.get(dev)
    sm = smooth.to(torch.float32).contiguous() if smooth is not None else out
    pbuf = out
    vt = out
    nch = math.ceil(k / ch)
    bm = cfg.block_m
    # p from the rotated tiles: K in one program, or (split) one launch whose programs meet at a barrier,
    # block_m raised until every program of the launch is resident (one per SM at most); the transposed tile
    # kernel (many tokens) always takes p from the first launch and has no PDL wait
    barrier = False
    if has_p and nch > 1 and cfg.split and not transposed and not _interpret():
        while math.ceil(m / bm) * nch > _num_sms(dev) and bm < 8:  # 16-token tiles of 1024 channels spill
            bm *= 2
        barrier = math.ceil(m / bm) * nch <= _num_sms(dev)
        bm = bm if barrier else cfg.block_m
    self_p = has_p and not transposed and (nch == 1 or barrier)
    two_launches = has_p and not self_p  # p summed from quant_p_partial_kernel's partials
    pdl = pdl_enabled(dev, pdl_requested) and not transposed
    if has_p:
        vp, vt = folded
    if barrier:
        nca = nch  # one partial per chunk
    if barrier or two_launches:
        pbuf = ws.buffer("quant_fast_p", nca * m * rp, dev)
    norm = emit is not None and two_launches  # x̂'s 2^e from ||x/s||₂ (the p launch's partials)
    nbuf = ws.buffer("quant_fast_norm", nca * m, dev) if norm else pbuf
    if two_launches:
        tk.quant_p_partial_kernel[(math.ceil(m / bma), nca)](
            x, x.stride(0), x.stride(1), vp, pbuf, m, k, cpp, sm, nbuf, BM=bma, CA=P_PARTIAL_CHANNELS, RP=rp, PDL=pdl,
            X16=x.dtype in (torch.bfloat16, torch.float16), NORM=norm, HAS_SMOOTH=smooth is not None,
            STAGES=1 if cpp == 1 else None, num_warps=4 if bma == 16 else 8)
    if transposed:  # many tokens: 16- or 8-token tiles (cfg.block_m: no barrier here), every step a 2-D dot
        rs = smooth_reciprocal(smooth) if smooth is not None else None  # (None inside a capture if not cached)
        tk.quant_tile_kernel[(math.ceil(m / bm), nch)](
            x, x.stride(0), x.stride(1), rs if rs is not None else sm, vt, pbuf, out, scales, p if has_p else out,
            m, k, g, kp, r, nca, _hscale(block),
            BM=bm, A=block // 32, RP=rp, HAS_SMOOTH=smooth is not None, HAS_P=has_p,
            DEFLATE=bool(deflate) and has_p, USE_LIBDEVICE=not _interpret(), NCAP=_partials_tile(nca, bm, rp),
            RCP=True, SMOOTH_RECIP=rs is not None, num_warps=cfg.num_warps)
        return out, scales, (p if has_p else None)
    tk.quant_fast_kernel[(math.ceil(m / bm), nch)](
        x, x.stride(0), x.stride(1), sm, vt, pbuf, out, scales, p if has_p else out, ws.cnt_quant,
        m, k, g, kp, r, nca, _hscale(block),
        BM=bm, CH=ch, A=a, C=c, RP=rp, RC=min(cfg.rank_chunk, rp), HAS_SMOOTH=smooth is not None, HAS_P=has_p,
        DEFLATE=bool(deflate) and has_p, USE_LIBDEVICE=not _interpret(), SELF_P=self_p,
        NCAP=_partials_tile(nca, bm, rp), BARRIER=barrier, PDL=pdl,
        V_EARLY=cfg.v_before_wait and two_launches,
        LOG_HB=block.bit_length() - 1 if cfg.butterfly and block > 1 else 0,
        num_warps=max(cfg.num_warps, 8) if self_p else cfg.num_warps,  # (sm_90 SASS: 4 warps spill there)
        launch_pdl=pdl and two_launches,
        **({} if emit is None else dict(xh_ptr=emit[0], stride_xh=kp, e2_ptr=emit[1], nbuf_ptr=nbuf, EMIT=True,
                                        E_FROM_NORM=norm, KPERM=emit[2])),
    )
    if emit is not None:
        return p
    return out, scales, (p if has_p else None)


def _quant_launch(
    x: torch.Tensor, smooth: torch.Tensor | None, block: int, proj_down: torch.Tensor | None, deflate: bool,
    config: _tuning.QuantConfig | None,
    outs: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None,
    pdl_requested: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``pdl_requested``: the layer's launch choice (``GemmConfig.pdl``) for the fast path (the exact kernel has
    none)."""
    from . import _triton as tk

    m, k = x.shape
    r = proj_down.shape[1] if proj_down is not None else 0
    g = k // GROUP_SIZE
    kp = _packed_width(k)
    dev = x.device
    has_p = proj_down is not None
    cfg = _resolve_quant_config(m, k, block, has_p, config, _num_sms(dev))
    if cfg.mode == "fast":
        res = _quant_fast_launch(x, smooth, block, proj_down, deflate, cfg, outs, pdl_requested=pdl_requested)
        if res is not None:
            return res
        cfg = _tuning.heuristic_quant_config(m, k, block, has_p, _num_sms(dev), mode="exact")
    if cfg.chunk < block:
        raise ValueError(f"QuantConfig.chunk={cfg.chunk} must be at least the Hadamard block {block}")
    bm = cfg.block_m  # with a branch, block_m < 16 computes p on the CUDA cores (no tensor-core tile)
    nch = math.ceil(k / cfg.chunk)
    rows = math.ceil(m / bm)
    needs_barrier = has_p and nch > 1
    split = cfg.split and rows <= 65536 and (not needs_barrier or (rows * nch <= _num_sms(dev) and not _interpret()))
    out, scales, p = _quant_outputs(m, kp, g, r, has_p, dev, outs)
    ws = _Workspace.get(dev)
    rp = _rank_pad(r)
    pbuf = ws.buffer("quant_p", nch * m * rp, dev) if (has_p and split and nch > 1) else ws.cnt_quant
    sm = smooth.to(torch.float32).contiguous() if smooth is not None else out
    v = proj_down if has_p else out
    grid = (rows, nch if split else 1)
    scr = ws.buffer("quant_scratch", grid[0] * grid[1] * bm * cfg.chunk, dev) if has_p else ws.cnt_quant
    tk.quant_act_kernel[grid](
        x, x.stride(0), x.stride(1), sm, v, v.stride(0) if has_p else 0, v.stride(1) if has_p else 0,
        out, scales, p if has_p else out, pbuf, ws.cnt_quant, scr,
        m, k, g, kp, r, nch, _hscale(block),
        BM=bm, CH=cfg.chunk, SC=_sub_chunk(bm, cfg.chunk, rp), LOG_HB=int(math.log2(block)), RP=rp,
        HAS_SMOOTH=smooth is not None, HAS_P=has_p, DEFLATE=bool(deflate) and has_p, SPLIT=split,
        USE_LIBDEVICE=not _interpret(), num_warps=cfg.num_warps,
    )
    return out, scales, (p if has_p else None)
