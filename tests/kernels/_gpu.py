"""Shared by the GPU test modules (``test_kernels_gpu_*.py``): the skip where there is no GPU, and kernel 2's error
bounds against the reference arithmetic."""
from __future__ import annotations

import pytest
import torch

from qwam_hf.ops import unpack_int4


def require_cuda_and_triton() -> torch.device:
    """Skip the calling test module (at collection) where there is no CUDA GPU or no Triton; else switch TF32 off
    in torch's own matmuls, so that the references computed on the GPU are true fp32, and return the device."""
    import qwam_hf._kernels as K

    if not torch.cuda.is_available() or K.triton_import_error() is not None:
        pytest.skip("needs a CUDA GPU and Triton", allow_module_level=True)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    return torch.device("cuda")


def gemm_tol(xp, xs, wp, ws, p, up, b, k):
    """Σ_k |x_k w_k| of the dequantized operands (+ the branch and the bias): what fp32 accumulation error scales
    with."""
    xq = unpack_int4(xp, k).float() * xs.repeat_interleave(32, 1)
    wq = unpack_int4(wp, k).float() * ws.float().T.repeat_interleave(32, 1)
    bound = xq.abs() @ wq.abs().T
    if p is not None:
        bound += p.abs() @ up.float().abs()
    if b is not None:
        bound += b.float().abs()
    return bound


def dequant_tol(xp, xs, wp, ws, p, up, b, k):
    """2^-10 |x̂||ŵ| (two fp16 roundings of 2^-11) + fp16 subnormal spacing + fp32 accumulation slack."""
    bound = gemm_tol(xp, xs, wp, ws, p, up, b, k)
    wq = unpack_int4(wp, k).float() * ws.float().T.repeat_interleave(32, 1)
    sub = 2.0 ** -24 * xs.float().amax(1, keepdim=True) * wq.abs().sum(1)[None, :]
    return (2.0 ** -10 + 8e-6) * bound + sub + 1e-30
