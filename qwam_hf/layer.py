"""``QWAMLinear``: the deployed Q-WAM layer (packed W4A4 + the 16-bit action-subspace branch).

Forward (Eq. 9 with the transforms of Eq. 3 and the quantizer of Eq. 2)::

    x̃ = H diag(s)⁻¹ x,   p = Vᵀx̃,   x̃⊥ = x̃ − V p
    y  = Q4(W̃⊥)ᵀ Q4(x̃⊥) + (VᵀW̃)ᵀ p + b

Weights are quantized once at conversion; activations per token at run time. ``rank == 0`` gives plain
smoothed + rotated W4A4; ``hadamard_block == 1`` disables the rotation and no ``smooth`` buffer disables
smoothing, so the baselines (RTN, SmoothQuant, smoothing + rotation) are the same layer. With
``deflate=False`` the branch is an SVDQuant-style low-rank branch that reads ``x̃`` without removing it.

Stored tensors are exactly what a checkpoint holds (DESIGN.md §5); nothing derived (no Hadamard matrix) is
kept as a buffer:

============== ============================ =======================================================
buffer         shape / dtype                meaning
============== ============================ =======================================================
qweight        (N, ceil(G/2)·32) uint8      codes of W̃⊥, packed two per byte (ops.pack_int4)
weight_scales  (G, N) float16               one scale per 32 input channels, group-major
smooth         (K,) float32                 SmoothQuant factor s (only when smoothing)
proj_down      (K, r) float16               V (ASP) or the SVD down factor (only when r > 0)
proj_up        (r, N) float16               VᵀW̃ (ASP) or the SVD up factor (only when r > 0)
bias           (N,) model dtype             bias (only when the linear has one)
============== ============================ =======================================================
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from . import ops
from .ops.dispatch import select_backend

SCALE_DTYPE = torch.float16
BRANCH_DTYPE = torch.float16
SUPPORTED_INPUT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def _cfg(config: Any, key: str, default: Any) -> Any:
    if config is None:
        return default
    if isinstance(config, dict):
        return config.get(key, default)
    return getattr(config, key, default)


class QWAMLinear(nn.Module):
    """A W4A4 linear layer with an optional 16-bit low-rank branch (Q-WAM's ASP, Eq. 9).

    Build it from a float layer with :meth:`from_linear`, or as an empty skeleton for loading a packed
    checkpoint with :meth:`from_layer_config`.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        bias: bool = True,
        rank: int = 0,
        group_size: int = 32,
        hadamard_block: int = 1,
        has_smooth: bool = False,
        deflate: bool = True,
        bits: int = 4,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        name: str = "QWAMLinear",
    ) -> None:
        super().__init__()
        if bits not in ops.SUPPORTED_BITS:
            raise ValueError(f"{name}: bits={bits} is not supported; supported: {list(ops.SUPPORTED_BITS)}")
        if group_size != 32:
            raise ValueError(f"{name}: group_size={group_size} is not supported; the packed format uses 32")
        if in_features % group_size:
            raise ValueError(
                f"{name}: in_features={in_features} is not divisible by group_size={group_size}; "
                "leave this layer unquantized (add it to modules_to_not_convert)"
            )
        if not 0 <= rank < in_features:
            raise ValueError(f"{name}: rank={rank} must satisfy 0 <= rank < in_features={in_features}")
        if hadamard_block < 1 or hadamard_block & (hadamard_block - 1) or in_features % hadamard_block:
            raise ValueError(f"{name}: hadamard_block={hadamard_block} must be a power of two dividing {in_features}")
        self.in_features, self.out_features = in_features, out_features
        self.rank, self.group_size, self.bits = rank, group_size, bits
        self.hadamard_block, self.has_smooth, self.deflate = hadamard_block, has_smooth, deflate
        self.has_bias = bias
        self.name = name
        #: per-layer kernel preference (``None`` = the global one, see :mod:`qwam_hf.ops.dispatch`); a loading option
        self.kernel_preference: str | None = None
        groups = in_features // group_size
        kw = {"device": device}
        self.register_buffer("qweight", torch.zeros(out_features, ops.packed_width(in_features), dtype=torch.uint8, **kw))
        self.register_buffer("weight_scales", torch.zeros(groups, out_features, dtype=SCALE_DTYPE, **kw))
        self.register_buffer("smooth", torch.ones(in_features, dtype=torch.float32, **kw) if has_smooth else None)
        self.register_buffer("proj_down", torch.zeros(in_features, rank, dtype=BRANCH_DTYPE, **kw) if rank else None)
        self.register_buffer("proj_up", torch.zeros(rank, out_features, dtype=BRANCH_DTYPE, **kw) if rank else None)
        self.register_buffer("bias", torch.zeros(out_features, dtype=dtype or torch.float32, **kw) if bias else None)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_linear(
        cls,
        linear: nn.Linear,
        *,
        basis: torch.Tensor | None = None,
        smooth: torch.Tensor | None = None,
        config: Any = None,
        rotate: bool = True,
        lowrank: tuple[torch.Tensor, torch.Tensor] | None = None,
        deflate: bool = True,
        name: str | None = None,
    ) -> "QWAMLinear":
        """Quantize a float ``nn.Linear``.

        Args:
            basis: ``V`` (``in × r``, orthonormal columns, in the rotated coordinates x̃) — the ASP branch.
            smooth: the SmoothQuant factor ``s`` (``in``,), positive; ``None`` disables smoothing.
            config: a ``QWAMConfig`` (or dict) for ``group_size`` / ``bits`` / ``hadamard_cap`` (or this
                layer's entry of ``hadamard_cap_per_layer``, by ``name``).
            rotate: apply the block Hadamard rotation (block = largest power of two dividing ``in``, ≤ cap).
            lowrank: ``(down (in, r), up (r, out))`` in rotated coordinates for an SVDQuant-style branch;
                the 4-bit path then quantizes ``W̃ − down @ up`` (exclusive with ``basis``).
            deflate: remove the branch input from the 4-bit activation (ASP: True; SVDQuant: False).
        """
        name = name or "QWAMLinear"
        if not isinstance(linear, nn.Linear):
            raise TypeError(f"{name}: from_linear expects an nn.Linear, got {type(linear).__name__}")
        w = linear.weight
        if w.dtype not in SUPPORTED_INPUT_DTYPES:
            raise TypeError(f"{name}: weight dtype {w.dtype} is not supported; use one of {SUPPORTED_INPUT_DTYPES}")
        if w.device.type == "meta":
            raise ValueError(f"{name}: the weight is on the meta device; load real weights before quantizing")
        n, k = w.shape
        group_size = _cfg(config, "group_size", 32)
        bits = _cfg(config, "bits", 4)
        cap = (_cfg(config, "hadamard_cap_per_layer", None) or {}).get(name, _cfg(config, "hadamard_cap", 1024))
        if k % group_size:
            raise ValueError(
                f"{name}: in_features={k} is not divisible by group_size={group_size}; "
                "leave this layer unquantized (add it to modules_to_not_convert)"
            )
        if basis is not None and lowrank is not None:
            raise ValueError(f"{name}: pass either basis (ASP) or lowrank (SVD branch), not both")
        if smooth is not None:
            smooth = smooth.detach().to(device=w.device, dtype=torch.float32)
            if smooth.shape != (k,):
                raise ValueError(f"{name}: smooth has shape {tuple(smooth.shape)}, expected ({k},)")
            if not (torch.isfinite(smooth).all() and (smooth > 0).all()):
                raise ValueError(f"{name}: smooth must be finite and > 0 in every channel (zeros/negatives found)")
        block = ops.hadamard_block_size(k, cap) if rotate else 1
        rank = 0
        if basis is not None:
            ops.check_basis(basis, k, name)
            rank = basis.shape[1]
        if lowrank is not None:
            down, up = lowrank
            if down.ndim != 2 or up.ndim != 2 or down.shape[0] != k or up.shape[1] != n or down.shape[1] != up.shape[0]:
                raise ValueError(f"{name}: lowrank factors must be (in={k}, r) and (r, out={n})")
            rank = down.shape[1]
            if not 0 < rank < k:
                raise ValueError(f"{name}: rank r={rank} must satisfy 0 < r < in_features={k}")
        layer = cls(
            k, n, bias=linear.bias is not None, rank=rank, group_size=group_size, hadamard_block=block,
            has_smooth=smooth is not None, deflate=deflate if rank else True, bits=bits,
            dtype=w.dtype, device=w.device, name=name,
        )
        w_rot = ops.transform_weight(w, smooth, block)
        if basis is not None:
            v = basis.detach().to(device=w.device, dtype=BRANCH_DTYPE)
            # split with the stored (16-bit) V so the layer is consistent with what it keeps
            proj_up, residual = ops.asp_split(w_rot, v.to(torch.float32))
            layer.proj_down.copy_(v)
            layer.proj_up.copy_(proj_up.to(BRANCH_DTYPE))
        elif lowrank is not None:
            down = lowrank[0].detach().to(device=w.device, dtype=BRANCH_DTYPE)
            up = lowrank[1].detach().to(device=w.device, dtype=BRANCH_DTYPE)
            residual = w_rot - (down.float() @ up.float()).T
            layer.proj_down.copy_(down)
            layer.proj_up.copy_(up)
        else:
            residual = w_rot
        codes, scales = ops.quantize_groupwise(residual, bits=bits, group_size=group_size, scale_dtype=SCALE_DTYPE)
        layer.qweight.copy_(ops.pack_int4(codes))
        layer.weight_scales.copy_(scales.T)
        if smooth is not None:
            layer.smooth.copy_(smooth)
        if linear.bias is not None:
            layer.bias.copy_(linear.bias.detach())
        return layer

    def layer_config(self) -> dict[str, Any]:
        """What the checkpoint's module list records for this layer (enough to rebuild the skeleton)."""
        return {
            "in_features": self.in_features, "out_features": self.out_features, "bias": self.has_bias,
            "rank": self.rank, "group_size": self.group_size, "bits": self.bits,
            "hadamard_block": self.hadamard_block, "smooth": self.has_smooth, "deflate": self.deflate,
        }

    @classmethod
    def from_layer_config(
        cls, cfg: dict[str, Any], dtype: torch.dtype | None = None, device: torch.device | str | None = None,
        name: str = "QWAMLinear",
    ) -> "QWAMLinear":
        """An empty skeleton with the buffers a checkpoint of this layer holds (for pre-quantized loading)."""
        try:
            return cls(
                cfg["in_features"], cfg["out_features"], bias=cfg["bias"], rank=cfg["rank"],
                group_size=cfg["group_size"], bits=cfg.get("bits", 4), hadamard_block=cfg["hadamard_block"],
                has_smooth=cfg["smooth"], deflate=cfg["deflate"], dtype=dtype, device=device, name=name,
            )
        except KeyError as e:
            raise ValueError(f"{name}: layer config is missing the field {e.args[0]!r}: {cfg}") from None

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype not in SUPPORTED_INPUT_DTYPES:
            raise TypeError(f"{self.name}: input dtype {x.dtype} is not supported; use one of {SUPPORTED_INPUT_DTYPES}")
        if x.shape[-1] != self.in_features:
            raise ValueError(f"{self.name}: input has {x.shape[-1]} features, expected {self.in_features}")
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)
        backend = select_backend(x2, self.kernel_preference)
        if backend.linear is not None:  # the backend's whole-layer path (the Triton kernels: one launch fewer)
            y = backend.linear(
                x2, self.smooth, self.hadamard_block, self.proj_down, self.deflate, self.qweight, self.weight_scales,
                self.proj_up, self.bias, x.dtype, self.group_size
            )
            return y.reshape(*lead, self.out_features)
        x_packed, x_scales, p = backend.quantize_activation(
            x2, self.smooth, self.hadamard_block, self.proj_down, self.deflate, self.group_size
        )
        y = backend.w4a4_gemm(
            x_packed, x_scales, self.qweight, self.weight_scales, p, self.proj_up, self.bias, x.dtype, self.group_size
        )
        return y.reshape(*lead, self.out_features)

    def _apply(self, fn, recurse: bool = True):  # noqa: D401 - nn.Module hook
        """Device moves apply to every buffer; dtype casts (``.half()``, ``.to(torch.bfloat16)``) apply only to the
        bias. The packed codes, scales, smoothing vector and branch keep their storage dtypes, so casting a model
        never re-rounds the quantized tensors."""
        for key, buf in self._buffers.items():
            if buf is None:
                continue
            out = fn(buf)
            if key != "bias" and out.dtype != buf.dtype:
                out = buf.to(device=out.device)
            self._buffers[key] = out
        return self

    # ------------------------------------------------------------------ inspection
    def dequantized_weight(self) -> torch.Tensor:
        """The float weight (``(out, in)``, fp32) that the stored codes and branch represent, in original coordinates."""
        codes = ops.unpack_int4(self.qweight, self.in_features)
        w_rot = ops.dequantize_groupwise(codes, self.weight_scales.float().T, self.group_size)
        if self.rank:
            w_rot = w_rot + (self.proj_down.float() @ self.proj_up.float()).T
        w = ops.block_hadamard(w_rot, self.hadamard_block)  # H is its own inverse
        if self.has_smooth:
            w = w / self.smooth
        return w

    def dequantize(self) -> nn.Linear:
        """An equivalent float ``nn.Linear`` carrying the function of the stored codes (weights only; the
        activation quantization of the forward is not part of it). For debugging and LoRA merging."""
        dtype = self.bias.dtype if self.has_bias else torch.float32
        lin = nn.Linear(self.in_features, self.out_features, bias=self.has_bias, device=self.qweight.device, dtype=dtype)
        with torch.no_grad():
            lin.weight.copy_(self.dequantized_weight())
            if self.has_bias:
                lin.bias.copy_(self.bias)
        return lin

    def bits_per_weight(self) -> float:
        """BPW as the paper's Table 1 counts it: 4-bit codes + a 16-bit scale per 32 weights (= 4.5) plus the
        16-bit rank-r branch ``r·(in + out)`` values, over the ``in·out`` weights of the layer."""
        k, n = self.in_features, self.out_features
        bits = self.bits * k * n + 16 * (k // self.group_size) * n + 16 * self.rank * (k + n)
        return bits / (k * n)

    def storage_bytes(self) -> int:
        """Exact bytes of every stored tensor (codes incl. pad group, scales, smoothing, branch, bias)."""
        return sum(t.numel() * t.element_size() for t in self.buffers())

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, rank={self.rank}, "
            f"hadamard_block={self.hadamard_block}, smooth={self.has_smooth}, deflate={self.deflate}, "
            f"bias={self.has_bias}, bpw={self.bits_per_weight():.3f}"
        )
