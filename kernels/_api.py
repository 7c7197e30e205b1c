"""The kernel seam's entry points: availability, argument checks, routing, and the primitives ``quantize_activation``
(kernel 1), ``w4a4_gemm`` (kernel 2) and ``quantized_linear`` (the whole layer).

Nothing here imports Triton at module level: validation (shapes, dtypes, devices, K a multiple of 32)
runs before anything is launched and is testable on a CPU; CPU tensors go to the reference
(:mod:`qwam_hf.ops.reference`), which defines the numbers the kernels reproduce. The launches live beside it:
``_quant.py`` (kernel 1), ``_gemm.py`` (kernel 2), ``_fp8.py`` (kernel 2's fp8 mode), ``_runtime.py`` (what they
share: workspaces, device facts, mode switches, caches).
"""
from __future__ import annotations

from typing import Any

import torch

from . import _tuning
from ._gemm import _gemm_launch, _resolve_gemm_config
from ._quant import _fast_chunk, _quant_fast_launch, _quant_launch, _resolve_quant_config
from ._runtime import GROUP_SIZE, _interpret, _num_sms, _packed_width, _Workspace

MIN_CAPABILITY = (8, 0)
_FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
_OUT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


# ---------------------------------------------------------------------------------------------- availability
def triton_import_error() -> str | None:
    """None when Triton imports, else what to install."""
    try:
        import triton  # noqa: F401
        import triton.language  # noqa: F401
    except Exception as e:  # ImportError, or a broken install
        return f"Triton is not importable ({type(e).__name__}: {e}); install it with: pip install 'qwam_hf[gpu]' (or pip install triton)"
    return None


def unsupported_reason(x: torch.Tensor) -> str | None:
    """None when the Triton kernels can take CUDA tensor ``x``; else why not (names the capability)."""
    if not isinstance(x, torch.Tensor):
        return f"expected a torch.Tensor, got {type(x).__name__}"
    if x.device.type != "cuda":
        return f"the input is on {x.device}, the Triton kernels need a CUDA tensor"
    err = triton_import_error()
    if err is not None:
        return err
    if torch.version.hip is not None:
        return "ROCm GPUs are not supported by the qwam_hf Triton kernels (they use NVIDIA int8 MMA and PTX)"
    cap = torch.cuda.get_device_capability(x.device)
    if cap < MIN_CAPABILITY:
        name = torch.cuda.get_device_name(x.device)
        return (
            f"GPU {name!r} has compute capability {cap[0]}.{cap[1]}; the qwam_hf W4A4 kernels need "
            f"{MIN_CAPABILITY[0]}.{MIN_CAPABILITY[1]} or newer (int8 tensor cores: Ampere, Ada, Hopper)"
        )
    return None


def _check_tensor(name: str, t: Any, ndim: int, dtypes: tuple[torch.dtype, ...] | None = None) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {tuple(t.shape)}")
    if dtypes is not None and t.dtype not in dtypes:
        raise TypeError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    return t


def check_quantize_activation_args(
    x: torch.Tensor, smooth: torch.Tensor | None, block: int, proj_down: torch.Tensor | None,
    deflate: bool, group_size: int,
) -> tuple[int, int, int]:
    """Validate kernel 1's arguments before any launch; returns ``(M, K, r)``."""
    _check_tensor("x", x, 2, _FLOAT_DTYPES)
    m, k = x.shape
    if group_size != GROUP_SIZE:
        raise ValueError(
            f"the Triton kernels support group_size={GROUP_SIZE} only, got {group_size}; "
            "use qwam_hf.ops.kernel_preference('reference') for other group sizes"
        )
    if k % GROUP_SIZE:
        raise ValueError(
            f"x has K={k} input channels, not a multiple of the group size {GROUP_SIZE}; "
            "such layers cannot be W4A4-quantized (keep them in 16 bit or pad the channels)"
        )
    if m == 0:
        raise ValueError("x has no rows (M=0)")
    if not isinstance(block, int) or block < 1 or block & (block - 1) or k % block or block > 1024:
        raise ValueError(f"Hadamard block {block!r} must be a power of two <= 1024 dividing K={k}")
    if block > 1 and block < GROUP_SIZE:
        raise ValueError(f"Hadamard block {block} is smaller than the group size {GROUP_SIZE}; not supported by the kernels")
    if smooth is not None:
        _check_tensor("smooth", smooth, 1, _FLOAT_DTYPES)
        if smooth.shape[0] != k:
            raise ValueError(f"smooth has {smooth.shape[0]} entries, expected K={k}")
    r = 0
    if proj_down is not None:
        _check_tensor("proj_down", proj_down, 2, _FLOAT_DTYPES)
        if proj_down.shape[0] != k:
            raise ValueError(f"proj_down must have shape (K={k}, r), got {tuple(proj_down.shape)}")
        r = proj_down.shape[1]
        if not 0 < r <= 256:
            raise ValueError(f"proj_down rank r={r} must be in 1..256 for the kernels")
    elif deflate not in (True, False):
        raise TypeError(f"deflate must be a bool, got {deflate!r}")
    for name, t in (("smooth", smooth), ("proj_down", proj_down)):
        if t is not None and t.device != x.device:
            raise ValueError(f"{name} is on {t.device} but x is on {x.device}; move the layer to the input's device")
    return m, k, r


def check_w4a4_gemm_args(
    x_packed: torch.Tensor, x_scales: torch.Tensor, w_packed: torch.Tensor, w_scales: torch.Tensor,
    p: torch.Tensor | None, proj_up: torch.Tensor | None, bias: torch.Tensor | None, out_dtype: torch.dtype,
    group_size: int,
) -> tuple[int, int, int, int]:
    """Validate kernel 2's arguments before any launch; returns ``(M, N, G, r)``."""
    if group_size != GROUP_SIZE:
        raise ValueError(
            f"the Triton kernels support group_size={GROUP_SIZE} only, got {group_size}; "
            "use qwam_hf.ops.kernel_preference('reference') for other group sizes"
        )
    _check_tensor("x_packed", x_packed, 2, (torch.uint8,))
    _check_tensor("x_scales", x_scales, 2, (torch.float32,))
    _check_tensor("w_packed", w_packed, 2, (torch.uint8,))
    _check_tensor("w_scales", w_scales, 2, _FLOAT_DTYPES)
    if out_dtype not in _OUT_DTYPES:
        raise TypeError(f"out_dtype must be one of {[str(d) for d in _OUT_DTYPES]}, got {out_dtype}")
    m, g = x_scales.shape
    n = w_packed.shape[0]
    kp = _packed_width(g * GROUP_SIZE)
    if x_packed.shape != (m, kp):
        raise ValueError(f"x_packed must have shape (M={m}, {kp}) for G={g} groups, got {tuple(x_packed.shape)}")
    if w_packed.shape[1] != kp:
        raise ValueError(
            f"w_packed has {w_packed.shape[1]} bytes per row but the activations have G={g} groups ({kp} bytes); "
            "the layer's in_features do not match the input"
        )
    if w_scales.shape != (g, n):
        raise ValueError(f"w_scales must be group-major (G={g}, N={n}), got {tuple(w_scales.shape)}")
    r = 0
    if (p is None) != (proj_up is None):
        raise ValueError("p and proj_up must both be given (rank-r branch) or both be None")
    if p is not None:
        _check_tensor("p", p, 2, _FLOAT_DTYPES)
        _check_tensor("proj_up", proj_up, 2, _FLOAT_DTYPES)
        r = p.shape[1]
        if p.shape[0] != m or proj_up.shape != (r, n):
            raise ValueError(f"p must be (M={m}, r) and proj_up (r, N={n}); got {tuple(p.shape)} and {tuple(proj_up.shape)}")
        if not 0 < r <= 256:
            raise ValueError(f"branch rank r={r} must be in 1..256 for the kernels")
    if bias is not None:
        _check_tensor("bias", bias, 1, _FLOAT_DTYPES)
        if bias.shape[0] != n:
            raise ValueError(f"bias has {bias.shape[0]} entries, expected N={n}")
    dev = x_packed.device
    for name, t in (("x_scales", x_scales), ("w_packed", w_packed), ("w_scales", w_scales), ("p", p),
                    ("proj_up", proj_up), ("bias", bias)):
        if t is not None and t.device != dev:
            raise ValueError(f"{name} is on {t.device} but x_packed is on {dev}; keep the layer and its input on one device")
    return m, n, g, r


# ---------------------------------------------------------------------------------------------- kernel 1
def quantize_activation(
    x: torch.Tensor,
    smooth: torch.Tensor | None,
    block: int,
    proj_down: torch.Tensor | None,
    deflate: bool,
    group_size: int = 32,
    *,
    config: _tuning.QuantConfig | None = None,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Kernel 1 (Eq. 3, 8, 2 + packing): same signature as :func:`qwam_hf.ops.reference.quantize_activation`.

    Returns ``(x_packed uint8 (M, ceil(G/2)·32), x_scales fp32 (M, G), p fp32 (M, r) | None)``. Non-contiguous
    ``x`` is read through its strides. Modes (``config.mode``, the table, :func:`quant_mode` / ``QWAM_QUANT_MODE``):
    ``"fast"`` (Hadamard block 1, 256, 512 or 1024): ``p = x V'`` with ``V' = diag(s)⁻¹HV`` folded once per
    layer (:func:`folded_basis`) in a small first launch, then independent programs doing the smoothing, the
    rotation as tensor-core products (tf32x3), the deflation and INT4 — scales equal the reference to fp32
    rounding and a code can differ by one where the reference value is within rounding of a .5 tie.
    ``"exact"``: one kernel with the reference's butterflies (bit-identical without a branch). CPU tensors are
    computed by the reference (by the kernels in Triton's interpreter when ``TRITON_INTERPRET=1``).
    """
    m, k, r = check_quantize_activation_args(x, smooth, block, proj_down, deflate, group_size)
    if not _runs_kernels("quantize_activation", x):
        from qwam_hf.ops import reference

        return reference.quantize_activation(x, smooth, block, proj_down, deflate, group_size)
    return _quant_launch(x, smooth, block, proj_down, deflate, config, out)


def _runs_kernels(name: str, x: torch.Tensor) -> bool:
    """Where the public entry ``name`` computes ``x``: True — the Triton kernels (a supported GPU, or Triton's CPU
    interpreter under ``TRITON_INTERPRET=1``); False — the reference (other CPU tensors). A GPU the kernels do not
    support raises, naming the entry and the reason."""
    if x.device.type != "cuda":
        return _interpret()
    reason = unsupported_reason(x)
    if reason is not None:
        raise RuntimeError(f"{name}: the Triton kernels cannot run here: {reason}")
    return True


# ---------------------------------------------------------------------------------------------- kernel 2
def w4a4_gemm(
    x_packed: torch.Tensor,
    x_scales: torch.Tensor,
    w_packed: torch.Tensor,
    w_scales: torch.Tensor,
    p: torch.Tensor | None,
    proj_up: torch.Tensor | None,
    bias: torch.Tensor | None,
    out_dtype: torch.dtype,
    group_size: int = 32,
    *,
    config: _tuning.GemmConfig | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Kernel 2 (Eq. 9): same signature as :func:`qwam_hf.ops.reference.w4a4_gemm`.

    Three modes (``config.mode``, the tuning table, or :func:`gemm_mode` / ``QWAM_GEMM_MODE``):

    - ``"dequant"`` (the default up to 512 tokens): both operands dequantized to fp16 in registers, one fp16 tensor-core
      dot per K tile with fp32 accumulation. ``ŵ = fp16(code·sw)`` and ``x̂ = fp16(code·sx/2^e[m])`` are each
      rounded once (relative <= 2^-11; 2^e[m] a power of two at or below the token's largest scale in the
      split, restored exactly in the epilogue; their products are exact in fp32), so
      ``|y − y_ref| <= (2^-10 + fp32 accumulation) · Σ_k |x_k||w_k| + 2^-25 · 2^e[m] · Σ_k |w_k|`` (+ the same
      ``2^-25 Σ_k |x_k|`` for dequantized weights below 2^-14). The 2^-25 terms are the fp16 subnormal spacing
      and matter only for groups ~2^14 below the token's largest scale (or tiny weight scales). Needs fp16 weight
      scales with ``|scale|·8 <= 65504`` (checked once per weight tensor, :func:`weight_scales_fit_fp16`);
      other weights run the exact path.
    - ``"exact"``: int8 tensor-core dots per 32-channel group (integers, no rounding), the group scales applied
      in fp32 — differs from the reference only in fp32 accumulation order.
    - ``"materialize"`` (the default from 129 tokens where the tuning table has no entry): both operands dequantized to bf16 in workspaces, one
      cuBLAS GEMM with the branch as extra K columns; bound in :func:`_materialize_gemm`. fp32 outputs run the
      dequant path instead.
    - ``"fp8"`` (opt-in: :func:`gemm_mode`, ``QWAM_GEMM_MODE=fp8`` or a table entry; never a default): both
      operands dequantized to e4m3 in workspaces with one factor per row, one fp8 tensor-core GEMM with the
      branch and the bias in its epilogue; bound in :func:`qwam_hf._kernels._fp8.fp8_gemm` (coarser than the other modes).

    Dequant and exact modes add the rank-r branch (tf32x3) and the bias in fp32 in the epilogue; one rounding to
    ``out_dtype``.
    """
    m, n, g, r = check_w4a4_gemm_args(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, group_size)
    if not _runs_kernels("w4a4_gemm", x_packed):
        from qwam_hf.ops import reference

        return reference.w4a4_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, group_size)
    return _gemm_launch(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, config, out)


# ---------------------------------------------------------------------------------------------- the whole layer
def quantized_linear(
    x: torch.Tensor,
    smooth: torch.Tensor | None,
    block: int,
    proj_down: torch.Tensor | None,
    deflate: bool,
    w_packed: torch.Tensor,
    w_scales: torch.Tensor,
    proj_up: torch.Tensor | None,
    bias: torch.Tensor | None,
    out_dtype: torch.dtype,
    group_size: int = 32,
    *,
    quant_config: _tuning.QuantConfig | None = None,
    gemm_config: _tuning.GemmConfig | None = None,
) -> torch.Tensor:
    """One W4A4 layer, Eq. 9 with Eq. 2, 3 and 8: :func:`quantize_activation` then :func:`w4a4_gemm`, the same
    arguments as the two (``QWAMLinear.forward`` calls this through the dispatcher).

    Where kernel 2 runs in dequant mode with its activation operand ready (``GemmConfig.act_prepass``) and kernel 1
    in its fast mode with independent programs (:func:`_can_emit`), kernel 1 writes that operand itself:
    ``x̂ = fp16(code · sx / 2^e[m])`` in kernel 2's K order, with one ``2^e[m]`` per token instead of one per K
    split — the power of two at or below the row's largest scale when K is one chunk (≤ 1024 channels), else at
    or below ``||x/s||₂`` (which bounds every rotated, deflated value, so ``|x̂| < 16``). No packed codes, no
    pre-pass launch, no exponent pass in kernel 2. Codes and scales are those of the two-call path; only the
    power of two differs, so kernel 2's dequant bound holds with this ``2^e[m]`` (the ``2^-25 · 2^e[m]`` subnormal
    term, at most ~√K times the two-call one). Everything else runs the two calls. The layer's launch choice
    ``GemmConfig.pdl`` (programmatic dependent launch, :func:`pdl_enabled`) applies to both kernels here."""
    m, k, r = check_quantize_activation_args(x, smooth, block, proj_down, deflate, group_size)
    dev = x.device
    # stand-ins with the shapes of kernel 1's outputs (no memory): kernel 2's checks before any launch
    xq_shape = _stand_in(dev, torch.uint8, m, _packed_width(k))
    xs_shape = _stand_in(dev, torch.float32, m, k // GROUP_SIZE)
    p_shape = _stand_in(dev, torch.float32, m, r) if proj_down is not None else None
    n = check_w4a4_gemm_args(xq_shape, xs_shape, w_packed, w_scales, p_shape, proj_up, bias, out_dtype, group_size)[1]
    if not _runs_kernels("quantized_linear", x):
        from qwam_hf.ops import reference

        xp, xs, p = reference.quantize_activation(x, smooth, block, proj_down, deflate, group_size)
        return reference.w4a4_gemm(xp, xs, w_packed, w_scales, p, proj_up, bias, out_dtype, group_size)
    sms = _num_sms(dev)
    qcfg = _resolve_quant_config(m, k, block, proj_down is not None, quant_config, sms)
    gcfg = _resolve_gemm_config(m, n, k, w_scales, gemm_config, sms, out_dtype)
    if _can_emit(m, k, block, proj_down is not None, qcfg, gcfg):
        ws = _Workspace.get(dev)
        xh = ws.buffer("gemm_xhat", 2 * m * xq_shape.shape[1], dev, torch.float16)
        e2 = ws.buffer("emit_e2", m, dev)
        p = _quant_fast_launch(x, smooth, block, proj_down, deflate, qcfg, None, emit=(xh, e2, gcfg.kperm),
                               pdl_requested=gcfg.pdl)
        if p is not None or proj_down is None:
            return _gemm_launch(xq_shape, xs_shape, w_packed, w_scales, p, proj_up, bias, out_dtype, gcfg,
                                emitted=(xh, e2))
    # everything else (and no folded V' yet inside a capture): the two kernels in turn, with the layer's PDL choice
    xp, xs, p = _quant_launch(x, smooth, block, proj_down, deflate, qcfg, pdl_requested=gcfg.pdl)
    return _gemm_launch(xp, xs, w_packed, w_scales, p, proj_up, bias, out_dtype, gcfg)


_STAND_INS: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}


def _stand_in(device: torch.device, dtype: torch.dtype, *shape: int) -> torch.Tensor:
    """A ``shape`` view of one cached element on ``device``: a tensor for the argument checks, no allocation."""
    one = _STAND_INS.get((device, dtype))
    if one is None:
        one = _STAND_INS[(device, dtype)] = torch.empty(1, dtype=dtype, device=device)
    return one.expand(*shape)


def _can_emit(m: int, k: int, block: int, has_p: bool, qcfg: _tuning.QuantConfig, gcfg: _tuning.GemmConfig) -> bool:
    """Kernel 1 can write kernel 2's x̂ itself: kernel 2 takes it ready (dequant mode, ``act_prepass``) and kernel 1
    runs the fast path's independent programs (no tile kernel, no barrier), with a per-token bound for 2^e at hand
    (K in one chunk, or the p launch's partials)."""
    if gcfg.mode != "dequant" or not gcfg.act_prepass or qcfg.mode != "fast":
        return False
    if block not in _tuning.FAST_QUANT_BLOCKS or (qcfg.transposed and block in _tuning.TRANSPOSED_BLOCKS):
        return False
    one_chunk = k <= _fast_chunk(block)
    if has_p and not one_chunk and qcfg.split and not _interpret():  # (_quant_fast_launch's barrier mode)
        return False
    return has_p or one_chunk
