"""The kernel seam: one place that picks a backend for the two layer primitives.

Backends implement :func:`qwam_hf.ops.reference.quantize_activation` and
:func:`qwam_hf.ops.reference.w4a4_gemm` with the same signatures. ``"reference"`` (the pure-torch float
reference, i.e. the *emulated* mode that doubles as the test oracle) is always there. ``"triton"`` is
registered lazily by ``qwam_hf._kernels`` the first time a CUDA tensor asks for it — never at import.

Preference (global, or per block with the :func:`kernel_preference` context manager):

- ``"auto"``: Triton for CUDA tensors when it imports and supports the GPU, else the reference;
- ``"triton"``: Triton or a clear error (no silent fallback);
- ``"reference"``: always the reference (also on GPU).
"""
from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from typing import Callable, Iterator

import torch

from . import reference

PREFERENCES = ("auto", "triton", "reference")


@dataclass(frozen=True)
class Backend:
    name: str
    quantize_activation: Callable
    w4a4_gemm: Callable
    #: returns None when it can take these tensors, else the reason it cannot
    unsupported_reason: Callable[[torch.Tensor], str | None] = lambda x: None
    #: optional: the whole layer with the arguments of both primitives, ``(x, smooth, block, proj_down, deflate,
    #: w_packed, w_scales, proj_up, bias, out_dtype, group_size) -> y`` (a backend that can fuse across the two);
    #: None: the layer calls the two primitives in turn
    linear: Callable | None = None


_BACKENDS: dict[str, Backend] = {
    "reference": Backend("reference", reference.quantize_activation, reference.w4a4_gemm),
}
_state = threading.local()
_global_preference = "auto"
_triton_import_error: str | None = None


def register_backend(
    name: str,
    *,
    quantize_activation: Callable,
    w4a4_gemm: Callable,
    unsupported_reason: Callable[[torch.Tensor], str | None] | None = None,
    linear: Callable | None = None,
) -> None:
    """Register a kernel backend (``kernels/`` calls this for ``"triton"``)."""
    _BACKENDS[name] = Backend(name, quantize_activation, w4a4_gemm, unsupported_reason or (lambda x: None), linear)


def _check_preference(pref: str) -> str:
    if pref not in PREFERENCES:
        raise ValueError(f"kernel preference {pref!r} is not one of {PREFERENCES}")
    return pref


def set_kernel_preference(pref: str) -> None:
    """Set the process-wide preference (``"auto" | "triton" | "reference"``)."""
    global _global_preference
    _global_preference = _check_preference(pref)


def get_kernel_preference() -> str:
    return getattr(_state, "pref", None) or _global_preference


@contextlib.contextmanager
def kernel_preference(pref: str) -> Iterator[None]:
    """Temporarily use ``pref`` in this thread."""
    old = getattr(_state, "pref", None)
    _state.pref = _check_preference(pref)
    try:
        yield
    finally:
        _state.pref = old


def _load_triton() -> Backend | None:
    global _triton_import_error
    if "triton" in _BACKENDS:
        return _BACKENDS["triton"]
    if _triton_import_error is not None:
        return None
    try:
        from qwam_hf._kernels import register as _register_kernels
    except ImportError as e:  # the kernels package or its registration hook is missing
        _triton_import_error = f"qwam_hf._kernels could not be imported ({e})"
        return None
    try:
        _register_kernels()
    except ImportError as e:
        _triton_import_error = f"{e}; install the GPU extra: pip install 'qwam_hf[gpu]'"
        return None
    return _BACKENDS.get("triton")


def select_backend(x: torch.Tensor, preference: str | None = None) -> Backend:
    """The backend that runs the layer on ``x`` under the current (or given) preference."""
    pref = _check_preference(preference or get_kernel_preference())
    if pref == "reference" or (pref == "auto" and x.device.type != "cuda"):
        return _BACKENDS["reference"]
    if x.device.type != "cuda":
        raise ValueError(
            f"kernel preference 'triton' needs a CUDA tensor, got one on {x.device}; "
            "use kernel_preference('auto') or 'reference' on CPU"
        )
    backend = _load_triton()
    reason = _triton_import_error if backend is None else backend.unsupported_reason(x)
    if reason is None:
        return backend
    if pref == "triton":
        raise RuntimeError(f"the Triton kernels cannot run here: {reason}")
    return _BACKENDS["reference"]
