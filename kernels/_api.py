"""Python side of the two kernel-seam primitives: validation, routing, workspaces and launches.

Nothing here imports Triton at module level: validation (shapes, dtypes, devices, K a multiple of 32)
runs before anything is launched and is testable on a CPU; CPU tensors go to the reference
(:mod:`qwam_hf.ops.reference`), which defines the numbers the kernels reproduce.
"""
from __future__ import annotations

import contextlib
import math
import os
import threading
import weakref
from typing import Any

import torch

from . import _tuning

GROUP_SIZE = 32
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


# ---------------------------------------------------------------------------------------------- checks
def _packed_width(k: int) -> int:
    g = k // GROUP_SIZE
    return (g + 1) // 2 * GROUP_SIZE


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


def _inner_contiguous(name: str, t: torch.Tensor) -> torch.Tensor:
    """Row-strided views are used in place; anything else is copied once (with the cost made explicit here)."""
    if t.stride(-1) == 1 and (t.ndim == 1 or t.stride(0) >= t.shape[-1]):
        return t
    return t.contiguous()


# ---------------------------------------------------------------------------------------------- workspace
class _Workspace:
    """Per-device scratch: zeroed int32 counters (kernels reset them) and a growable fp32 buffer.

    Allocated on first use, so warm up once before capturing a CUDA graph (``qwam_hf._kernels.graph`` does).
    """

    _lock = threading.Lock()
    _spaces: dict[tuple[int, int], "_Workspace"] = {}

    def __init__(self, device: torch.device) -> None:
        self.cnt_quant = torch.zeros(2 * 65536, dtype=torch.int32, device=device)
        self.cnt_gemm = torch.zeros(65536, dtype=torch.int32, device=device)
        self.buffers: dict[str, torch.Tensor] = {}

    @classmethod
    def get(cls, device: torch.device) -> "_Workspace":
        # one workspace per device: launches on one device are assumed stream-ordered (one stream at a time)
        if device.type != "cuda":  # the Triton interpreter (tests on a CPU)
            key = (-1, 0)
        else:
            key = (device.index if device.index is not None else torch.cuda.current_device(), 0)
        with cls._lock:
            ws = cls._spaces.get(key)
            if ws is None:
                ws = cls._spaces[key] = _Workspace(device)
        return ws

    def buffer(self, name: str, numel: int, device: torch.device, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        buf = self.buffers.get(name)
        if buf is None or buf.numel() < numel or buf.dtype != dtype:
            buf = torch.empty(max(numel, 1 << 16), dtype=dtype, device=device)
            self.buffers[name] = buf
        return buf


_NUM_SMS: dict[int, int] = {}


def _num_sms(device: torch.device) -> int:
    if device.type != "cuda":
        return 132
    idx = device.index if device.index is not None else torch.cuda.current_device()
    if idx not in _NUM_SMS:
        _NUM_SMS[idx] = torch.cuda.get_device_properties(idx).multi_processor_count
    return _NUM_SMS[idx]


def _interpret() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


_PDL: dict[int, bool] = {}


def pdl_enabled(device: torch.device, requested: bool = False) -> bool:
    """Programmatic dependent launch between the kernels of one layer (Hopper and newer, Triton with GDC): the next
    kernel starts while this one runs and waits for it in-kernel. ``requested``: the layer's tuned choice
    (``GemmConfig.pdl``); ``QWAM_PDL=1`` / ``0`` forces it on / off everywhere. Never in the interpreter."""
    env = os.environ.get("QWAM_PDL", "")
    if device.type != "cuda" or _interpret() or env == "0" or (env != "1" and not requested):
        return False
    idx = device.index if device.index is not None else torch.cuda.current_device()
    if idx not in _PDL:
        from . import _triton as tk

        _PDL[idx] = tk.gdc_wait is not None and torch.cuda.get_device_capability(idx) >= (9, 0)
    return _PDL[idx]


def _sub_chunk(bm: int, chunk: int, rp: int) -> int:
    """Channels per re-read of the parked x̃ (a multiple of 64 for the pair packing); small for CUDA-core tiles."""
    if bm >= 16:
        return min(chunk, 128)
    return min(chunk, max(64, 8192 // (bm * rp)))


def _hscale(block: int) -> float:
    # the reference multiplies fp32 by the Python float 1/sqrt(b), which torch rounds to fp32
    return float(torch.tensor(1.0 / math.sqrt(block), dtype=torch.float32).item())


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


# ---------------------------------------------------------------------------------------------- kernel 1 mode
_fold_cache: dict[tuple[int, int, int, int], tuple[Any, Any, int, int, torch.Tensor, torch.Tensor]] = {}


def _options(modes: tuple[str, ...]) -> str:
    names = [repr(m) for m in ("auto",) + modes]
    return ", ".join(names[:-1]) + " or " + names[-1]


def _mode_switch(kernel: str, env_var: str, modes: tuple[str, ...], doc: str):
    """A kernel's mode switch: a context manager (innermost wins) and the resolver of the forced mode
    (the context, else ``env_var``, else ``"auto"``); bad values raise naming the source and the options."""
    stack: list[str] = []

    @contextlib.contextmanager
    def switch(mode: str):
        if mode not in ("auto",) + modes:
            raise ValueError(f"{kernel} mode must be {_options(modes)}, got {mode!r}")
        stack.append(mode)
        try:
            yield
        finally:
            stack.pop()

    def forced() -> str:
        if stack:
            return stack[-1]
        env = os.environ.get(env_var, "auto").strip().lower() or "auto"
        if env not in ("auto",) + modes:
            raise ValueError(f"{env_var}={env!r} must be {_options(modes)}")
        return env

    switch.__doc__ = doc
    return switch, forced


quant_mode, _forced_quant_mode = _mode_switch("quant", "QWAM_QUANT_MODE", _tuning.QUANT_MODES, """Force kernel 1's
    mode inside the block: ``"exact"`` (bit-exact butterflies), ``"fast"`` (two-launch tensor-core path, codes
    may differ by one at near-ties) or ``"auto"``; ``QWAM_QUANT_MODE`` sets it process-wide.""")


def folded_basis(proj_down: torch.Tensor, smooth: torch.Tensor | None, block: int, rp: int,
                 transposed: bool = False) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(V' = diag(s)⁻¹ H V`` fp32 (K, rp) with ``p = x̃ V = x V'``, ``Vᵀ`` fp16 (rp, K)), rank zero-padded, cached.

    ``transposed`` (the ``quant_tile_kernel``'s order): within each Hadamard block, column ``c·A + a`` of
    ``Vᵀ`` holds channel ``32·a + c`` (A = block / 32).

    Computed once in float64 from the layer's ``proj_down`` / ``smooth`` (not checkpoint tensors) and kept
    while both tensors live and are not modified in place. Returns None inside a CUDA-graph capture when
    not cached yet (the caller then uses the exact kernel; warm up once before capturing).
    """
    from qwam_hf.ops import block_hadamard

    key = (id(proj_down), id(smooth) if smooth is not None else 0, block, rp, transposed)
    ent = _fold_cache.get(key)
    sver = smooth._version if smooth is not None else 0
    if (ent is not None and ent[0]() is proj_down and (ent[1] is None if smooth is None else ent[1]() is smooth)
            and ent[2] == proj_down._version and ent[3] == sver):
        return ent[4], ent[5]
    if proj_down.is_cuda and torch.cuda.is_current_stream_capturing():
        return None
    k, r = proj_down.shape
    hv = block_hadamard(proj_down.detach().to(torch.float64).T, block).T  # (K, r)
    vp = hv / smooth.detach().to(torch.float64)[:, None] if smooth is not None else hv
    pad = lambda t: torch.nn.functional.pad(t, (0, rp - r)).to(torch.float32).contiguous()  # noqa: E731
    vp = pad(vp)
    vt = torch.nn.functional.pad(proj_down.detach().T.to(torch.float16), (0, 0, 0, rp - r)).contiguous()
    if transposed:
        vt = vt.view(rp, k // block, block // 32, 32).transpose(2, 3).reshape(rp, k).contiguous()

    def _drop(ref: Any, key: tuple = key) -> None:
        cur = _fold_cache.get(key)
        if cur is not None and (cur[0] is ref or cur[1] is ref):
            del _fold_cache[key]

    _fold_cache[key] = (weakref.ref(proj_down, _drop), weakref.ref(smooth, _drop) if smooth is not None else None,
                        proj_down._version, sver, vp, vt)
    return vp, vt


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


def _rank_pad(r: int) -> int:
    """The branch rank padded for the kernels' tiles: a power of two, at least 16."""
    return max(16, _tuning._next_pow2(max(r, 1)))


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
    pdl = pdl_enabled(dev, pdl_requested) and not transposed
    if has_p:
        vp, vt = folded
    if barrier:
        nca = nch  # one partial per chunk
    if barrier or (has_p and not self_p):
        pbuf = ws.buffer("quant_fast_p", nca * m * rp, dev)
    norm = emit is not None and has_p and not self_p  # x̂'s 2^e from ||x/s||₂ (the p launch's partials)
    nbuf = ws.buffer("quant_fast_norm", nca * m, dev) if norm else pbuf
    if has_p and not self_p:
        tk.quant_p_partial_kernel[(math.ceil(m / bma), nca)](
            x, x.stride(0), x.stride(1), vp, pbuf, m, k, cpp, sm, nbuf, BM=bma, CA=P_PARTIAL_CHANNELS, RP=rp, PDL=pdl,
            X16=x.dtype in (torch.bfloat16, torch.float16), NORM=norm, HAS_SMOOTH=smooth is not None,
            num_warps=4 if bma == 16 else 8)
    if transposed:  # many tokens: 16- or 8-token tiles, every step a 2-D dot
        bmt = cfg.block_m
        tk.quant_tile_kernel[(math.ceil(m / bmt), nch)](
            x, x.stride(0), x.stride(1), sm, vt, pbuf, out, scales, p if has_p else out,
            m, k, g, kp, r, nca, _hscale(block),
            BM=bmt, A=block // 32, RP=rp, HAS_SMOOTH=smooth is not None, HAS_P=has_p,
            DEFLATE=bool(deflate) and has_p, USE_LIBDEVICE=not _interpret(), NCAP=_partials_tile(nca, bmt, rp),
            RCP=True, num_warps=cfg.num_warps)
        return out, scales, (p if has_p else None)
    tk.quant_fast_kernel[(math.ceil(m / bm), nch)](
        x, x.stride(0), x.stride(1), sm, vt, pbuf, out, scales, p if has_p else out, ws.cnt_quant,
        m, k, g, kp, r, nca, _hscale(block),
        BM=bm, CH=ch, A=a, C=c, RP=rp, RC=min(cfg.rank_chunk, rp), HAS_SMOOTH=smooth is not None, HAS_P=has_p,
        DEFLATE=bool(deflate) and has_p, USE_LIBDEVICE=not _interpret(), SELF_P=self_p,
        NCAP=_partials_tile(nca, bm, rp), BARRIER=barrier, PDL=pdl,
        LOG_HB=block.bit_length() - 1 if cfg.butterfly and block > 1 else 0,
        num_warps=max(cfg.num_warps, 8) if self_p else cfg.num_warps,  # (sm_90 SASS: 4 warps spill there)
        launch_pdl=pdl and has_p and not self_p,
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
    - ``"materialize"`` (the default from 513 tokens): both operands dequantized to bf16 in workspaces, one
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


# ---------------------------------------------------------------------------------------------- kernel 2 mode
_FP16_MAX = 65504.0
_scale_check: dict[int, tuple[Any, int, bool]] = {}
_capture_warned = [False]


gemm_mode, _forced_mode = _mode_switch("gemm", "QWAM_GEMM_MODE", _tuning.GEMM_MODES, """Force kernel 2's mode
    inside the block: ``"exact"`` (int8 dots, bit-exact W4A4 arithmetic), ``"dequant"`` (fp16 fast path where it
    is safe), ``"materialize"`` (bf16 workspaces + one cuBLAS GEMM, for many tokens), ``"fp8"`` (e4m3 workspaces +
    one fp8 tensor-core GEMM, for many tokens; a coarser bound, see :func:`w4a4_gemm`) or ``"auto"`` (the tuning
    table / heuristics). The environment variable ``QWAM_GEMM_MODE`` sets the
    same thing process-wide.""")


_MISS = object()


def _cache_get(cache: dict, t: torch.Tensor) -> Any:
    """The value cached for tensor ``t`` (:func:`_cache_put`) while it is alive and unchanged in place, else _MISS."""
    ent = cache.get(id(t))
    if ent is not None and ent[0]() is t and ent[1] == t._version:
        return ent[2]
    return _MISS


def _cache_put(cache: dict, t: torch.Tensor, value: Any) -> Any:
    """Cache ``value`` for ``t`` and its in-place version counter; the entry goes when the tensor does."""
    key = id(t)

    def _drop(ref: Any, key: int = key) -> None:
        cur = cache.get(key)
        if cur is not None and cur[0] is ref:
            del cache[key]

    cache[key] = (weakref.ref(t, _drop), t._version, value)
    return value


def weight_scales_fit_fp16(w_scales: torch.Tensor) -> bool:
    """Dequant-mode guard: fp16 weight scales with ``|scale|·8 <= 65504`` (every ``code·scale`` fits fp16).

    The answer is cached per tensor (and its in-place version counter), so only the first call on a weight
    synchronises; inside a CUDA-graph capture an unchecked tensor counts as unsafe (the exact path runs).
    """
    if w_scales.dtype != torch.float16:
        return False
    hit = _cache_get(_scale_check, w_scales)
    if hit is not _MISS:
        return hit
    if w_scales.is_cuda and torch.cuda.is_current_stream_capturing():
        if not _capture_warned[0]:
            _capture_warned[0] = True
            import warnings

            warnings.warn("w4a4_gemm: weight scales first seen inside a CUDA-graph capture cannot be checked for the "
                          "fp16 dequant path; using the exact path for them (warm up once before capturing)")
        return False
    ok = True
    if w_scales.numel():
        ok = bool((w_scales.float().abs().amax() * 8.0 <= _FP16_MAX).item())
    return _cache_put(_scale_check, w_scales, ok)


def _resolve_gemm_config(m: int, n: int, k: int, w_scales: torch.Tensor, config: _tuning.GemmConfig | None,
                         num_sms: int, out_dtype: torch.dtype | None = None) -> _tuning.GemmConfig:
    forced = _forced_mode()
    if config is None:
        config = _tuning.default_table().gemm_config(m, n, k, num_sms)
        if forced != "auto" and config.mode != forced:
            config = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode=forced)
    elif forced == "exact" and config.mode != "exact":
        config = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode="exact")
    cfg = config.validate()
    if cfg.mode == "materialize" and out_dtype == torch.float32:  # a bf16 GEMM has no fp32 output here
        cfg = _tuning.heuristic_gemm_config(m, n, k, num_sms)
    if cfg.mode == "dequant" and not weight_scales_fit_fp16(w_scales):
        cfg = _tuning.heuristic_gemm_config(m, n, k, num_sms, mode="exact")
    return cfg


def _k_split(nblk: int, cfg: _tuning.GemmConfig, tiles: int) -> tuple[int, int]:
    """(programs along K, packed 32-byte blocks per split) of a kernel-2 launch over ``nblk`` blocks and ``tiles``
    output tiles: whole K tiles per split in dequant mode; no split past 65536 tiles (the counters' slots)."""
    split = max(1, min(cfg.split_k, nblk))
    bps = math.ceil(nblk / split)
    if cfg.mode == "dequant":
        bps = math.ceil(bps / cfg.blocks_per_iter) * cfg.blocks_per_iter
    split = math.ceil(nblk / bps)
    if split > 1 and tiles > 65536:
        split, bps = 1, nblk
    return split, bps


def _prepass_width(bps: int, cfg: _tuning.GemmConfig) -> int:
    """``GP`` of the dequant kernel: its exponent pre-pass as one load of the split's ``2·bps`` scales per token
    when they fit 64, else 0 (a loop; none with the running exponent)."""
    return _tuning._next_pow2(2 * bps) if 2 * bps <= 64 and not cfg.online_scale else 0


def _gemm_launch(
    x_packed: torch.Tensor, x_scales: torch.Tensor, w_packed: torch.Tensor, w_scales: torch.Tensor,
    p: torch.Tensor | None, proj_up: torch.Tensor | None, bias: torch.Tensor | None, out_dtype: torch.dtype,
    config: _tuning.GemmConfig | None = None, out: torch.Tensor | None = None,
    emitted: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """``emitted``: ``(xh, e2)`` written by kernel 1 (:func:`quantized_linear`); ``x_packed`` / ``x_scales`` then
    only carry the shapes, and ``config`` is a dequant-mode ``act_prepass`` one (:func:`_can_emit`)."""
    from . import _triton as tk

    m, g = x_scales.shape
    n = w_packed.shape[0]
    r = p.shape[1] if p is not None else 0
    dev = x_packed.device
    k = g * GROUP_SIZE
    nblk = _packed_width(k) // 32
    cfg = _resolve_gemm_config(m, n, k, w_scales, config, _num_sms(dev), out_dtype)
    if out is not None and (out.shape != (m, n) or out.dtype != out_dtype or out.stride(-1) != 1):
        raise ValueError(f"out must be a ({m}, {n}) {out_dtype} tensor with unit inner stride")
    if cfg.mode == "materialize":
        return _materialize_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, out)
    if cfg.mode == "fp8":
        from ._fp8 import fp8_gemm

        return fp8_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, cfg, out)
    dequant = cfg.mode == "dequant"
    if emitted is None:
        x_packed = _inner_contiguous("x_packed", x_packed)
        x_scales = _inner_contiguous("x_scales", x_scales)
    w_packed = _inner_contiguous("w_packed", w_packed)
    w_scales = w_scales.contiguous()
    n_tiles = math.ceil(n / cfg.block_n)
    m_tiles = math.ceil(m / cfg.block_m)
    split, bps = _k_split(nblk, cfg, n_tiles * m_tiles)
    if out is None:
        out = torch.empty((m, n), dtype=out_dtype, device=dev)
    ws = _Workspace.get(dev)
    part = ws.buffer("gemm_part", split * m * n, dev) if split > 1 else ws.cnt_gemm
    has_p = p is not None
    rp = _rank_pad(r)
    if has_p:
        p = _inner_contiguous("p", p)
        proj_up = _inner_contiguous("proj_up", proj_up)
    if bias is not None:
        bias = bias.contiguous()
    grid = (n_tiles * m_tiles, split)
    # programmatic dependent launch: the programs start while kernel 1 still runs and wait for it before their
    # first read of its outputs (no L2 prefetch of the weights before the wait: measured slower on the H100,
    # docs/kernels.md)
    pdl = pdl_enabled(dev, cfg.pdl)
    pdl_kw = dict(PDL=True, launch_pdl=True) if pdl else {}
    args = (
        x_packed, x_packed.stride(0), x_scales, x_scales.stride(0), w_packed, w_packed.stride(0), w_scales,
        p if has_p else x_scales, p.stride(0) if has_p else 0, proj_up if has_p else w_scales,
        proj_up.stride(0) if has_p else 0, bias if bias is not None else w_scales, out, out.stride(0),
        part, ws.cnt_gemm,
        m, n, nblk, g, r, bps, m_tiles, split,
    )
    # p and the bias loaded before the main loop (proj_up prefetched into L2) at the tile heights of small and
    # mid M, where the epilogue's load latency is a visible part of each program's chain; taller tiles keep
    # their registers for the accumulator
    early = cfg.block_m <= 64
    regs_kw = {"maxnreg": cfg.max_registers} if cfg.max_registers and not _interpret() else {}
    if emitted is not None:  # x̂ planes and one 2^e per token from kernel 1
        args = (emitted[0], nblk * 32, emitted[1], 0) + args[4:]
    elif dequant and cfg.act_prepass:  # x̂ planes and each split's 2^e into workspaces, read by the main loop
        xh = ws.buffer("gemm_xhat", 2 * m * nblk * 32, dev, torch.float16)
        e2 = ws.buffer("gemm_e2", split * m, dev)
        bmp = min(16, _tuning._next_pow2(m))
        tk.act_prepass_kernel[(math.ceil(m / bmp), split)](
            x_packed, x_packed.stride(0), x_scales, x_scales.stride(0), xh, nblk * 32, e2, m, g, nblk, bps,
            BM=bmp, NB=2, KPERM=cfg.kperm, GP=_prepass_width(bps, cfg), num_warps=4)
        args = (xh, nblk * 32, e2, m) + args[4:]  # 2^e per (split, token)
    if dequant:
        tk.w4a4_dq_gemm_kernel[grid](
            *args, BN=cfg.block_n, BM=cfg.block_m, NB=cfg.blocks_per_iter, IS_SPLIT=split > 1, RP=rp, HAS_P=has_p,
            HAS_BIAS=bias is not None, USE_ASM=not _interpret(), KPERM=cfg.kperm, ONLINE_SCALE=cfg.online_scale,
            EARLY=early, GP=_prepass_width(bps, cfg), ACT_PREPASS=cfg.act_prepass,
            num_warps=cfg.num_warps, num_stages=cfg.num_stages, **pdl_kw, **regs_kw,
        )
    else:
        tk.w4a4_gemm_kernel[grid](
            *args, BN=cfg.block_n, BM=cfg.block_m, IS_SPLIT=split > 1, RP=rp, HAS_P=has_p, HAS_BIAS=bias is not None,
            PREFETCH=cfg.prefetch, KB=cfg.blocks_per_iter, USE_ASM=not _interpret(), EARLY=early,
            num_warps=cfg.num_warps, num_stages=cfg.num_stages, **pdl_kw, **regs_kw,
        )
    return out


def _dequant_rows(q: torch.Tensor, s: torch.Tensor, stride_sr: int, stride_sg: int, out: torch.Tensor, k: int,
                  inv: torch.Tensor | None = None, kw: int | None = None) -> None:
    """out[:, :k] = bf16(code · scale) of a packed operand (kernel ``dequant_rows_kernel``); with ``inv`` (one fp32
    factor per row) ``e4m3(code · scale · inv)`` into an fp8 ``out``, and zeros in its columns ``k..kw``."""
    from . import _triton as tk

    rows = q.shape[0]
    kw = k if kw is None else kw
    br, bj = 16, 4
    tk.dequant_rows_kernel[(math.ceil(rows / br), math.ceil(kw / (64 * bj)))](
        q, q.stride(0), s, stride_sr, stride_sg, out, out.stride(0), inv if inv is not None else s, rows, k, kw,
        math.ceil(k / GROUP_SIZE), BR=br, BJ=bj, FP8=inv is not None, USE_ASM=not _interpret(), num_warps=4)


def _materialize_gemm(x_packed, x_scales, w_packed, w_scales, p, proj_up, bias, out_dtype, out):
    """Kernel 2, ``mode="materialize"`` (many tokens): ``x̂ = bf16(code·sx)`` and ``ŵ = bf16(code·sw)`` written
    once into workspaces, then one cuBLAS bf16 GEMM (fp32 accumulation) over ``[x̂ | p] · [ŵ | Uᵀ]ᵀ`` -- the
    rank-r branch as r extra K columns, both rounded to bf16 -- with the bias added by cuBLAS.

    Each operand is rounded once to bf16 (relative <= 2^-8), so ``|y − y_ref| <= (2^-7 + fp32 accumulation)
    · (Σ_k |x_k||w_k| + Σ_j |p_j||u_j|)`` before the output's own rounding. Workspaces: ``M·(K+r)`` and
    ``N·(K+r)`` bf16 per device, reused by every layer (they grow to the largest layer seen)."""
    m, g = x_scales.shape
    n = w_packed.shape[0]
    k = g * GROUP_SIZE
    r = p.shape[1] if p is not None else 0
    kk = -(-(k + r) // 8) * 8  # 16-byte rows for cuBLAS; the pad columns are zero in both operands
    dev = x_packed.device
    ws = _Workspace.get(dev)
    xw = ws.buffer("mat_x", m * kk, dev, torch.bfloat16)[: m * kk].view(m, kk)
    ww = ws.buffer("mat_w", n * kk, dev, torch.bfloat16)[: n * kk].view(n, kk)
    x_packed = _inner_contiguous("x_packed", x_packed)
    w_packed = _inner_contiguous("w_packed", w_packed)
    _dequant_rows(x_packed, x_scales, x_scales.stride(0), x_scales.stride(1), xw, k)
    _dequant_rows(w_packed, w_scales, w_scales.stride(1), w_scales.stride(0), ww, k)
    if r:
        xw[:, k:k + r].copy_(p)
        ww[:, k:k + r].copy_(proj_up.t())
    if kk > k + r:
        xw[:, k + r:].zero_()
        ww[:, k + r:].zero_()
    b = bias.to(torch.bfloat16) if bias is not None else None
    if out_dtype == torch.bfloat16:
        if out is None:
            return torch.nn.functional.linear(xw, ww, b)
        return torch.addmm(b, xw, ww.t(), out=out) if b is not None else torch.mm(xw, ww.t(), out=out)
    y = torch.nn.functional.linear(xw, ww, b)
    return y.to(out_dtype) if out is None else out.copy_(y)
