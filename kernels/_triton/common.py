"""Pieces both Triton kernels use: programmatic dependent launch (PDL), a NaN-propagating max, and the timestamps (and
SM ids) of ``benchmarks/kernels_timeline.py``."""
from __future__ import annotations

import triton
import triton.language as tl

try:  # programmatic dependent launch (Hopper+): Triton >= 3.3
    from triton.language.extra.cuda import gdc_launch_dependents, gdc_wait
except ImportError:  # pragma: no cover - older Triton: PDL is never requested (see _runtime.pdl_enabled)
    gdc_launch_dependents = gdc_wait = None


@triton.jit
def _nanmax(a, b):
    return tl.maximum(a, b, propagate_nan=tl.PropagateNan.ALL)


#: int64 slots per program in a timestamp buffer: the phases 0-3, then (slot ``STAMP_SM``) the SM it ran on
STAMP_SLOTS = tl.constexpr(8)
STAMP_SM = tl.constexpr(7)


@triton.jit
def _stamp(ts_ptr, slot):
    """The GPU's global timer (``%globaltimer``, ns) at ``ts_ptr[STAMP_SLOTS · program + slot]`` (program
    ``program_id(1) · num_programs(0) + program_id(0)``), for ``benchmarks/kernels_timeline.py``. Where ``ts_ptr`` is
    None (every launch but the tool's) it compiles to nothing."""
    if ts_ptr is not None:
        t = tl.inline_asm_elementwise("mov.u64 $0, %globaltimer;", "=l", [], dtype=tl.int64, is_pure=False, pack=1)
        _stamp_store(ts_ptr, slot, t)


@triton.jit
def _stamp_start(ts_ptr):
    """:func:`_stamp` of the program's start (slot 0), and the SM it runs on (``%smid``) at slot ``STAMP_SM``."""
    if ts_ptr is not None:
        _stamp(ts_ptr, 0)
        sm = tl.inline_asm_elementwise("mov.u32 $0, %smid;", "=r", [], dtype=tl.int32, is_pure=True, pack=1)
        _stamp_store(ts_ptr, STAMP_SM, sm.to(tl.int64))


@triton.jit
def _stamp_after(ts_ptr, slot, x):
    """:func:`_stamp` once every thread of the program holds tensor ``x``: x's sum over the program is an input of
    the timer read (a cross-warp reduction, in the tool's launches only)."""
    if ts_ptr is not None:
        dep = tl.sum(tl.reshape(x, (x.numel,)), axis=0).to(tl.float32).to(tl.int32, bitcast=True)
        t = tl.inline_asm_elementwise("mov.u64 $0, %globaltimer;", "=l,r", [dep], dtype=tl.int64, is_pure=False,
                                      pack=1)
        _stamp_store(ts_ptr, slot, t)


@triton.jit
def _stamp_store(ts_ptr, slot, t):
    """The program's stamp ``t`` at ``ts_ptr[STAMP_SLOTS · program + slot]``."""
    tl.store(ts_ptr + (tl.program_id(1) * tl.num_programs(0) + tl.program_id(0)) * STAMP_SLOTS + slot, t)
