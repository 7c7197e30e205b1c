"""Host-side pieces both kernels share: the packed width, row-strided views, per-device workspaces and facts (SM
count, programmatic dependent launch), the factory of the mode switches and the per-tensor caches."""
from __future__ import annotations

import contextlib
import os
import threading
import weakref
from typing import Any

import torch

from . import _tuning

GROUP_SIZE = 32


# ---------------------------------------------------------------------------------------------- shapes and views
def _packed_width(k: int) -> int:
    g = k // GROUP_SIZE
    return (g + 1) // 2 * GROUP_SIZE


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


_HOPPER: dict[int, bool] = {}


def _hopper(device: torch.device) -> bool:
    """Compute capability 9.0 or newer (cached per device): what programmatic dependent launch and TMA need."""
    idx = device.index if device.index is not None else torch.cuda.current_device()
    if idx not in _HOPPER:
        _HOPPER[idx] = torch.cuda.get_device_capability(idx) >= (9, 0)
    return _HOPPER[idx]


def pdl_enabled(device: torch.device, requested: bool = False) -> bool:
    """Programmatic dependent launch between the kernels of one layer (Hopper and newer, Triton with GDC): the next
    kernel starts while this one runs and waits for it in-kernel. ``requested``: the layer's tuned choice
    (``GemmConfig.pdl``); ``QWAM_PDL=1`` / ``0`` forces it on / off everywhere. Never in the interpreter."""
    env = os.environ.get("QWAM_PDL", "")
    if device.type != "cuda" or _interpret() or env == "0" or (env != "1" and not requested):
        return False
    from . import _triton as tk

    return tk.gdc_wait is not None and _hopper(device)


def tma_weights(device: torch.device, w_packed: torch.Tensor, requested: bool = False) -> bool:
    """Whether kernel 2's dequant loop loads ``w_packed`` through a TMA tensor descriptor (``GemmConfig.tma``):
    requested by the layer's entry, on Hopper and newer (or in the interpreter, which emulates the descriptor), with
    a 16-byte-aligned base and row stride (TMA's rule). Otherwise the same kernel loads through pointers: the same
    bytes, so the same bits either way."""
    if not requested or w_packed.data_ptr() % 16 or w_packed.stride(0) % 16 or w_packed.stride(-1) != 1:
        return False
    if _interpret():
        return True
    return device.type == "cuda" and _hopper(device)


# ---------------------------------------------------------------------------------------------- mode switches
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


# ---------------------------------------------------------------------------------------------- branch rank and per-tensor caches
def _rank_pad(r: int) -> int:
    """The branch rank padded for the kernels' tiles: a power of two, at least 16."""
    return max(16, _tuning._next_pow2(max(r, 1)))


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
