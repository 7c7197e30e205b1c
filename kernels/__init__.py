"""Triton kernels for qwam_hf (installed as ``qwam_hf._kernels``). Import-safe without a GPU or Triton.

Two primitives with the exact signatures and numerics of :mod:`qwam_hf.ops.reference`:

- :func:`quantize_activation` — kernel 1: smoothing, block Hadamard, ``p = Vᵀx̃``, deflation (Eq. 3, 8),
  per-token per-group INT4 (Eq. 2) and packing; two modes (:func:`quant_mode`): ``"fast"`` (a tiny ``p``
  launch with the offline-folded ``V' = diag(s)⁻¹HV``, then independent programs with a tensor-core
  Hadamard; codes may differ by one at near-ties) and ``"exact"`` (bit-identical butterflies, one kernel);
- :func:`w4a4_gemm` — kernel 2: packed W4A4 GEMM, the rank-r branch and the bias in its epilogue (Eq. 9);
  two modes (:func:`gemm_mode`): ``"dequant"`` (fp16 dequantize-then-dot fast path, documented error
  bound) and ``"exact"`` (int8 tensor-core dots per group, bit-exact W4A4 arithmetic);
- :func:`quantized_linear` — the whole layer (the dispatcher's ``linear``): the two in turn, or, where kernel 2
  takes its activations dequantized, kernel 1 writing them for it (one launch fewer).

:func:`register` is what :mod:`qwam_hf.ops.dispatch` calls the first time a CUDA tensor asks for the
``"triton"`` backend; it raises ``ImportError`` (saying what to install) when Triton is missing, and the
dispatcher then falls back to the reference under ``"auto"``. CUDA-graph replay of the action loop:
:mod:`qwam_hf._kernels.graph`. Tuning tables: :mod:`qwam_hf._kernels._tuning`.
"""
from __future__ import annotations

if __name__ == "kernels":  # found as top-level `kernels` from the repo root: see _shadow.py
    from ._shadow import hand_over_to_installed_kernels

    hand_over_to_installed_kernels()
else:
    from ._api import (
        MIN_CAPABILITY,
        check_quantize_activation_args,
        check_w4a4_gemm_args,
        quantize_activation,
        quantized_linear,
        triton_import_error,
        unsupported_reason,
        w4a4_gemm,
    )
    from ._gemm import gemm_mode, weight_scales_fit_fp16
    from ._quant import quant_mode
    from ._fp8 import fp8_backend
    from ._tuning import GemmConfig, QuantConfig, TuningTable, default_table

__all__ = [
    "GemmConfig", "MIN_CAPABILITY", "QuantConfig", "TuningTable", "check_quantize_activation_args",
    "check_w4a4_gemm_args", "default_table", "fp8_backend", "gemm_mode", "quant_mode", "is_available", "quantize_activation", "quantized_linear", "register",
    "triton_import_error", "unsupported_reason", "w4a4_gemm", "weight_scales_fit_fp16",
]


def is_available() -> bool:
    """True when Triton imports and a supported CUDA GPU is visible."""
    import torch

    if triton_import_error() is not None or not torch.cuda.is_available():
        return False
    return unsupported_reason(torch.empty(0, device="cuda")) is None


def register() -> None:
    """Register the ``"triton"`` backend with :mod:`qwam_hf.ops.dispatch` (raises ImportError without Triton)."""
    err = triton_import_error()
    if err is not None:
        raise ImportError(err)
    from qwam_hf.ops.dispatch import register_backend

    register_backend(
        "triton",
        quantize_activation=quantize_activation,
        w4a4_gemm=w4a4_gemm,
        unsupported_reason=unsupported_reason,
        linear=quantized_linear,
    )
