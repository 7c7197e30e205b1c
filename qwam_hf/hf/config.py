"""``QWAMConfig``: the one quantization config of Q-WAM, for transformers *and* diffusers.

It subclasses both libraries' ``QuantizationConfigMixin`` so the same object can be passed to
``transformers.PreTrainedModel.from_pretrained``, ``diffusers.ModelMixin.from_pretrained`` and
``diffusers.PipelineQuantizationConfig(quant_backend="qwam", quant_kwargs=...)``, and it is what a
checkpoint's ``config.json`` carries under ``quantization_config`` (DESIGN.md §5).

The fields map onto the paper: ``bits`` / ``group_size`` are Eq. 2, ``alpha`` and ``hadamard_cap`` are the
transforms of Eq. 3 (App. B.1), ``rank`` / ``rank_per_layer`` size the action subspace of Eq. 7-9 and
``asp_experts`` chooses where it goes (Eq. 10, action mass). ``method`` selects a baseline with the same
serialization. ``converted_modules`` is filled at conversion with each converted layer's
``QWAMLinear.layer_config()`` so a pre-quantized checkpoint can be rebuilt exactly.
"""
from __future__ import annotations

import copy
import json
import os
from enum import Enum
from typing import Any

from transformers.utils.quantization_config import QuantizationConfigMixin as _TransformersQuantizationConfigMixin

try:  # diffusers is a dependency, but keep the config importable without it
    from diffusers.quantizers.quantization_config import QuantizationConfigMixin as _DiffusersQuantizationConfigMixin
except ImportError:  # pragma: no cover - diffusers missing

    class _DiffusersQuantizationConfigMixin:  # type: ignore[no-redef]
        pass


from qwam_hf.hf.format import FORMAT_VERSION

QUANT_METHOD = "qwam"
#: the paper's methods; ``qwam_all`` (ASP on every expert, Table 4) and ``qwam_svdquant`` (SVDQuant as the
#: weight quantizer under ASP, Table 5) are its ablations
METHODS = ("qwam", "rtn", "smoothquant", "smooth_rotate", "vidit_q", "svdquant", "qwam_all", "qwam_svdquant")
#: methods whose plan needs calibration statistics (activation maxima and/or the AOG)
METHODS_NEEDING_STATS = ("qwam", "smoothquant", "vidit_q", "svdquant", "qwam_all", "qwam_svdquant")
SUPPORTED_BITS = (4,)
KERNEL_PREFERENCES = ("auto", "triton", "reference")
MAX_RANK = 4096
MAX_HADAMARD_CAP = 32768

#: fields that decide the stored tensors (compared when a checkpoint is loaded with a user config)
QUANTIZATION_FIELDS = (
    "method", "bits", "group_size", "rank", "rank_per_layer", "alpha", "hadamard_cap", "hadamard_cap_per_layer",
    "targets", "modules_to_not_convert", "asp_experts",
)
#: fields a user may change when loading a pre-quantized checkpoint (they do not change stored tensors)
LOADING_FIELDS = ("kernel_preference",)


class QWAMQuantMethod(str, Enum):
    """``quant_method`` as both libraries want it: equal to (and hashing like) ``"qwam"``, with a ``.value``
    (diffusers reads ``quant_method.value``)."""

    qwam = QUANT_METHOD

    def __str__(self) -> str:  # json / f-strings show "qwam"
        return self.value


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _str_list(name: str, value: Any) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v for v in value):
        raise ValueError(f"QWAMConfig.{name} must be a list of module-name patterns (non-empty strings), got {value!r}")
    return list(value)


class QWAMConfig(_TransformersQuantizationConfigMixin, _DiffusersQuantizationConfigMixin):
    """Configuration of Q-WAM W4A4 quantization (and of its baselines).

    Args:
        method: ``"qwam"`` (AOG subspace protection, Eq. 5-10), ``"rtn"`` (Eq. 2 only), ``"smoothquant"``,
            ``"smooth_rotate"`` (Eq. 3 without a branch), ``"vidit_q"``, ``"svdquant"``.
        bits: code width; only 4 (INT4, Eq. 2) is supported.
        group_size: input channels per weight/activation scale (Eq. 2); the packed format uses 32.
        rank: rank ``r`` of the 16-bit action-subspace branch (Eq. 9); 0 disables it.
        rank_per_layer: ``{module name: rank}`` overrides of ``rank``.
        alpha: SmoothQuant migration strength α in ``[0, 1]`` (App. B.1).
        hadamard_cap: largest block of the block Hadamard rotation (Eq. 3), a power of two.
        hadamard_cap_per_layer: ``{module name: cap}`` overrides of ``hadamard_cap`` (1: that layer is not
            rotated), e.g. from ``benchmarks/metaworld/rotation_study.py``.
        targets: ``fnmatch`` patterns of the ``nn.Linear`` names to quantize (``None``: the model's adapter
            targets, else every ``nn.Linear``).
        modules_to_not_convert: names / patterns kept in 16-bit (a name also skips its children).
        asp_experts: ``"auto"`` (experts chosen by action mass, Eq. 10) or the list of expert names that get
            the branch.
        calibration: path of an ``AOGStats`` file (``AOGStats.save``), needed for on-the-fly quantization
            with a method that uses statistics.
        kernel_preference: ``"auto" | "triton" | "reference"`` (a loading attribute).
        format_version: checkpoint format version (written by this library; checked on load).
        converted_modules: ``{module name: QWAMLinear.layer_config()}``, filled at conversion.
    """

    def __init__(
        self,
        method: str = "qwam",
        bits: int = 4,
        group_size: int = 32,
        rank: int = 32,
        rank_per_layer: dict[str, int] | None = None,
        alpha: float = 0.5,
        hadamard_cap: int = 1024,
        hadamard_cap_per_layer: dict[str, int] | None = None,
        targets: list[str] | None = None,
        modules_to_not_convert: list[str] | None = None,
        asp_experts: str | list[str] = "auto",
        calibration: str | os.PathLike | None = None,
        kernel_preference: str = "auto",
        format_version: int = FORMAT_VERSION,
        converted_modules: dict[str, dict[str, Any]] | None = None,
        **kwargs: Any,
    ) -> None:
        quant_method = kwargs.pop("quant_method", QUANT_METHOD)
        if str(getattr(quant_method, "value", quant_method)) != QUANT_METHOD:
            raise ValueError(f"QWAMConfig.quant_method must be {QUANT_METHOD!r}, got {quant_method!r}")
        # keys written by the libraries themselves; harmless
        for key in ("_pre_quantization_dtype",):
            kwargs.pop(key, None)
        if kwargs:
            if _is_int(format_version) and format_version > FORMAT_VERSION:
                # a newer writer: let post_init report the version, which is the real problem
                pass
            else:
                raise ValueError(
                    f"QWAMConfig got unknown fields {sorted(kwargs)}; known fields: {sorted(self._field_names())}"
                )
        self.quant_method = QWAMQuantMethod.qwam
        self.method = method
        self.bits = bits
        self.group_size = group_size
        self.rank = rank
        self.rank_per_layer = dict(rank_per_layer) if isinstance(rank_per_layer, dict) else (rank_per_layer or {})
        self.alpha = alpha
        self.hadamard_cap = hadamard_cap
        self.hadamard_cap_per_layer = (dict(hadamard_cap_per_layer) if isinstance(hadamard_cap_per_layer, dict)
                                       else (hadamard_cap_per_layer or {}))
        self.targets = targets
        self.modules_to_not_convert = modules_to_not_convert
        self.asp_experts = asp_experts
        self.calibration = os.fspath(calibration) if isinstance(calibration, os.PathLike) else calibration
        self.kernel_preference = kernel_preference
        self.format_version = format_version
        self.converted_modules = converted_modules
        self.post_init()

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _field_names() -> tuple[str, ...]:
        return (
            "quant_method", "method", "bits", "group_size", "rank", "rank_per_layer", "alpha", "hadamard_cap",
            "hadamard_cap_per_layer", "targets", "modules_to_not_convert", "asp_experts", "calibration", "kernel_preference",
            "format_version", "converted_modules",
        )

    def post_init(self) -> None:
        """Validate every field; messages name the field and the allowed values."""
        if not _is_int(self.format_version) or self.format_version < 1:
            raise ValueError(f"QWAMConfig.format_version must be an integer >= 1, got {self.format_version!r}")
        if self.format_version > FORMAT_VERSION:
            raise ValueError(
                f"This checkpoint was written with Q-WAM checkpoint format version {self.format_version}, newer than "
                f"the version this qwam_hf reads ({FORMAT_VERSION}); upgrade qwam_hf (pip install -U qwam_hf)"
            )
        if self.method not in METHODS:
            raise ValueError(f"QWAMConfig.method must be one of {list(METHODS)}, got {self.method!r}")
        if not _is_int(self.bits) or self.bits not in SUPPORTED_BITS:
            raise ValueError(f"QWAMConfig.bits must be one of {list(SUPPORTED_BITS)} (INT4, Eq. 2), got {self.bits!r}")
        if not _is_int(self.group_size) or self.group_size != 32:
            raise ValueError(
                f"QWAMConfig.group_size must be 32 (one 16-bit scale per 32 input channels, the packed format), "
                f"got {self.group_size!r}"
            )
        if not _is_int(self.rank) or not 0 <= self.rank <= MAX_RANK:
            raise ValueError(f"QWAMConfig.rank must be an integer in [0, {MAX_RANK}], got {self.rank!r}")
        if not isinstance(self.rank_per_layer, dict):
            raise ValueError(f"QWAMConfig.rank_per_layer must be a dict {{module name: rank}}, got {self.rank_per_layer!r}")
        for name, r in self.rank_per_layer.items():
            if not isinstance(name, str) or not _is_int(r) or not 0 <= r <= MAX_RANK:
                raise ValueError(
                    f"QWAMConfig.rank_per_layer[{name!r}] must be an integer rank in [0, {MAX_RANK}], got {r!r}"
                )
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)) or not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"QWAMConfig.alpha must be a number in [0, 1] (SmoothQuant, App. B.1), got {self.alpha!r}")
        self.alpha = float(self.alpha)
        cap = self.hadamard_cap
        if not _is_int(cap) or cap < 1 or cap > MAX_HADAMARD_CAP or cap & (cap - 1):
            raise ValueError(
                f"QWAMConfig.hadamard_cap must be a power of two in [1, {MAX_HADAMARD_CAP}] (1 disables the rotation), "
                f"got {cap!r}"
            )
        if not isinstance(self.hadamard_cap_per_layer, dict):
            raise ValueError("QWAMConfig.hadamard_cap_per_layer must be a dict {module name: cap}, "
                             f"got {self.hadamard_cap_per_layer!r}")
        for name, c in self.hadamard_cap_per_layer.items():
            if not isinstance(name, str) or not _is_int(c) or c < 1 or c > MAX_HADAMARD_CAP or c & (c - 1):
                raise ValueError(
                    f"QWAMConfig.hadamard_cap_per_layer[{name!r}] must be a power of two in [1, {MAX_HADAMARD_CAP}] "
                    f"(1: no rotation for that layer), got {c!r}"
                )
        self.targets = _str_list("targets", self.targets)
        self.modules_to_not_convert = _str_list("modules_to_not_convert", self.modules_to_not_convert)
        if self.asp_experts != "auto":
            experts = _str_list("asp_experts", self.asp_experts)
            if experts is None:
                raise ValueError("QWAMConfig.asp_experts must be 'auto' or a list of expert names, got None")
            self.asp_experts = experts
        if self.calibration is not None and not isinstance(self.calibration, str):
            raise ValueError(f"QWAMConfig.calibration must be the path of an AOGStats file, got {self.calibration!r}")
        if self.kernel_preference not in KERNEL_PREFERENCES:
            raise ValueError(
                f"QWAMConfig.kernel_preference must be one of {list(KERNEL_PREFERENCES)}, got {self.kernel_preference!r}"
            )
        if self.converted_modules is not None:
            if not isinstance(self.converted_modules, dict) or not all(
                isinstance(k, str) and isinstance(v, dict) for k, v in self.converted_modules.items()
            ):
                raise ValueError(
                    "QWAMConfig.converted_modules must be a dict {module name: layer config dict} "
                    "(it is filled by quantize_model; do not edit it by hand)"
                )

    @property
    def needs_stats(self) -> bool:
        """Whether ``method`` needs calibration statistics (``AOGStats``) to build its plan."""
        return self.method in METHODS_NEEDING_STATS

    @property
    def is_converted(self) -> bool:
        """True once ``converted_modules`` lists the converted layers (a pre-quantized checkpoint)."""
        return self.converted_modules is not None

    def rank_for(self, name: str) -> int:
        """Rank of the action-subspace branch for module ``name`` (``rank_per_layer`` overrides ``rank``)."""
        return self.rank_per_layer.get(name, self.rank)

    def hadamard_cap_for(self, name: str | None) -> int:
        """Largest Hadamard block for module ``name`` (``hadamard_cap_per_layer`` overrides ``hadamard_cap``)."""
        return int(self.hadamard_cap_per_layer.get(name, self.hadamard_cap)) if name else int(self.hadamard_cap)

    # ------------------------------------------------------------------ serialization
    def to_dict(self) -> dict[str, Any]:
        """All fields as plain JSON values (``quant_method`` is the string ``"qwam"``)."""
        d = {name: copy.deepcopy(getattr(self, name)) for name in self._field_names()}
        d["quant_method"] = QUANT_METHOD
        return d

    def to_diff_dict(self) -> dict[str, Any]:
        """Only the fields that differ from a default ``QWAMConfig()``, plus ``quant_method`` and
        ``format_version`` (always written so a reader can check them)."""
        default = QWAMConfig().to_dict()
        d = self.to_dict()
        out = {k: v for k, v in d.items() if v != default[k]}
        out["quant_method"] = QUANT_METHOD
        out["format_version"] = self.format_version
        return out

    @classmethod
    def from_dict(cls, config_dict: dict[str, Any], return_unused_kwargs: bool = False, **kwargs: Any):
        """Build from a dict (e.g. ``config.json``'s ``quantization_config``); ``kwargs`` override fields."""
        if not isinstance(config_dict, dict):
            raise TypeError(f"QWAMConfig.from_dict expects a dict, got {type(config_dict).__name__}")
        config = cls(**config_dict)
        unused = {}
        for key, value in kwargs.items():
            if key in cls._field_names() and key != "quant_method":
                setattr(config, key, value)
            else:
                unused[key] = value
        if kwargs:
            config.post_init()
        return (config, unused) if return_unused_kwargs else config

    def to_json_string(self, use_diff: bool = True) -> str:
        d = self.to_diff_dict() if use_diff else self.to_dict()
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, QWAMConfig) and self.to_dict() == other.to_dict()

    __hash__ = None  # mutable

    def update(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """Set known fields from ``kwargs`` (transformers style) or one dict (diffusers style); returns the unused
        ones. Re-validates."""
        if args:
            if len(args) != 1 or not isinstance(args[0], dict):
                raise TypeError("QWAMConfig.update takes keyword arguments or one dict")
            kwargs = {**args[0], **kwargs}
        unused = {}
        for key, value in kwargs.items():
            if key in self._field_names() and key != "quant_method":
                setattr(self, key, value)
            else:
                unused[key] = value
        self.post_init()
        return unused

    # ------------------------------------------------------------------ comparison with a checkpoint
    def conflicts_with(self, checkpoint_config: "QWAMConfig") -> list[str]:
        """Fields set in this (user) config that differ from a checkpoint's config, as ``field: ours != theirs``.

        Only fields the user changed from the defaults count, so ``QWAMConfig(kernel_preference="reference")``
        does not conflict with any checkpoint."""
        default = QWAMConfig()
        out = []
        for name in QUANTIZATION_FIELDS:
            mine = getattr(self, name)
            if mine == getattr(default, name):
                continue
            theirs = getattr(checkpoint_config, name)
            if mine != theirs:
                out.append(f"{name}: passed {mine!r}, checkpoint has {theirs!r}")
        return out


def _retry_registration() -> None:
    from qwam_hf.hf import register

    register.retry_deferred(ready=__name__)


_retry_registration()
