"""The Triton kernels (imported only when Triton is there; see ``qwam_hf._kernels``).

:mod:`.act` holds kernel 1 (the activation path), :mod:`.gemm` kernel 2 (the packed W4A4 GEMM), :mod:`.gemm_fp8`
kernel 2's fp8 mode, :mod:`.common` what both use. The launch helpers in ``_api`` reach every kernel through this package's attributes
(``tk.quant_fast_kernel[grid](...)``), which is also where ``benchmarks/kernels_profile.py`` records them.
"""
from .act import quant_act_kernel, quant_fast_kernel, quant_p_partial_kernel, quant_tile_kernel
from .common import gdc_wait
from .gemm import act_prepass_kernel, dequant_rows_kernel, split_sum_kernel, w4a4_dq_gemm_kernel, w4a4_gemm_kernel
from .gemm_fp8 import fp8_gemm_kernel

__all__ = [
    "act_prepass_kernel", "dequant_rows_kernel", "fp8_gemm_kernel", "gdc_wait", "quant_act_kernel",
    "quant_fast_kernel", "quant_p_partial_kernel", "quant_tile_kernel", "split_sum_kernel", "w4a4_dq_gemm_kernel",
    "w4a4_gemm_kernel",
]
