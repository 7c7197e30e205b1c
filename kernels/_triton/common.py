"""Pieces both Triton kernels use: programmatic dependent launch (PDL) and a NaN-propagating max."""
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

