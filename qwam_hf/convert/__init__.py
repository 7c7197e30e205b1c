"""``quantize_model``: swap a model's ``nn.Linear`` layers for ``QWAMLinear`` by name, following a plan.

The plan of each layer (smoothing ``s``, rotation, the ASP basis ``V`` of Eq. 7-9 or an SVD branch) comes
from :func:`qwam_hf.plan.build_plan` (every method registers its builder in ``qwam_hf.plan.PLAN_BUILDERS``).
Every method goes through the same layer and serializes the same way.
"""
from __future__ import annotations

import fnmatch
from typing import Any, Mapping

import torch
from torch import nn

from qwam_hf.wams.adapter import find_adapter, skip_matches

__all__ = ["apply_plans", "quantize_model", "select_targets"]


def _config(config: Any):
    from qwam_hf.hf.config import QWAMConfig

    if config is None:
        return QWAMConfig()
    if isinstance(config, dict):
        return QWAMConfig.from_dict(config)
    if not isinstance(config, QWAMConfig):
        raise TypeError(f"quantize_model expects a QWAMConfig (or its dict), got {type(config).__name__}")
    return config


def _shared_weight_modules(model: nn.Module) -> set[str]:
    """Names of linears whose weight is also used by another module (tied embeddings): never converted,
    because a packed copy would silently untie them."""
    owners: dict[int, list[str]] = {}
    for name, mod in model.named_modules(remove_duplicate=False):
        w = getattr(mod, "weight", None)
        if isinstance(w, torch.Tensor):
            owners.setdefault(id(w), []).append(name)
    return {n for names in owners.values() if len(names) > 1 for n in names}


def select_targets(model: nn.Module, config: Any) -> dict[str, nn.Linear]:
    """The ``nn.Linear`` layers ``quantize_model`` converts, in ``named_modules`` order.

    ``config.targets`` (fnmatch patterns) if set, else the targets of the model's ``WAMAdapter`` if it has
    one, else every ``nn.Linear``; minus ``config.modules_to_not_convert``, the adapter's
    ``modules_to_not_convert``, and linears that share their weight with another module (tied heads).
    """
    config = _config(config)
    targets, skip = config.targets, list(config.modules_to_not_convert or [])
    if targets is None:
        adapter = find_adapter(model)
        if adapter is not None:
            targets = adapter.targets
            skip += list(adapter.modules_to_not_convert)
    shared = _shared_weight_modules(model)
    out = {}
    for name, mod in model.named_modules():
        if type(mod) is not nn.Linear and not (isinstance(mod, nn.Linear) and targets is not None):
            continue
        if targets is not None and not any(fnmatch.fnmatchcase(name, p) for p in targets):
            continue
        if skip_matches(name, skip) or name in shared:
            continue
        out[name] = mod
    return out


def _validate(targets: Mapping[str, nn.Linear], config: Any, stats: Any) -> None:
    if not targets:
        raise ValueError(
            "quantize_model found no nn.Linear to convert: check QWAMConfig.targets / modules_to_not_convert "
            "(or the model's adapter targets)"
        )
    bad_group = [n for n, m in targets.items() if m.in_features % config.group_size]
    if bad_group:
        raise ValueError(
            f"{len(bad_group)} layer(s) have in_features not divisible by group_size={config.group_size}: "
            + ", ".join(f"{n} (in_features={targets[n].in_features})" for n in bad_group[:10])
            + f". Skip them with QWAMConfig(modules_to_not_convert={bad_group!r})"
        )
    uses_rank = config.method in ("qwam", "svdquant", "qwam_all", "qwam_svdquant")
    bad_rank = [n for n, m in targets.items() if uses_rank and config.rank_for(n) >= m.in_features]
    if bad_rank:
        raise ValueError(
            "rank must be smaller than in_features: "
            + ", ".join(f"{n} (rank={config.rank_for(n)}, in_features={targets[n].in_features})" for n in bad_rank[:10])
            + ". Lower QWAMConfig.rank, set QWAMConfig.rank_per_layer for these layers, or skip them"
        )
    for field in ("rank_per_layer", "hadamard_cap_per_layer"):
        unknown = [n for n in getattr(config, field) if n not in targets]
        if unknown:
            raise ValueError(f"QWAMConfig.{field} names layers that are not quantization targets: {unknown[:10]}")
    for n, m in targets.items():
        if m.weight.device.type == "meta":
            raise ValueError(f"layer {n!r} has its weight on the meta device; load real weights before quantizing")
    if config.needs_stats and stats is None:
        raise ValueError(
            f"QWAMConfig.method={config.method!r} needs calibration statistics: pass stats=AOGStats "
            "(qwam_hf.calibrate(...)) or QWAMConfig(calibration='aog.safetensors'); data-free methods are "
            "'rtn' and 'smooth_rotate'"
        )
    if stats is not None:
        for n, m in targets.items():
            if n not in stats:
                raise ValueError(
                    f"the calibration statistics have no entry for layer {n!r}: they were computed for another "
                    "model or other targets (first missing layer shown); recalibrate, or skip the layer with "
                    "modules_to_not_convert"
                )
            k = stats.in_features(n) if hasattr(stats, "in_features") else m.in_features
            if k != m.in_features:
                raise ValueError(
                    f"layer {n!r} has in_features={m.in_features} but its calibration statistics are {k} wide: "
                    "they were computed for another model"
                )


def _load_stats(config: Any, stats: Any):
    if stats is None and config.calibration is not None:
        from qwam_hf.calib import AOGStats

        return AOGStats.load(config.calibration)
    return stats


def _build_plans(model: nn.Module, config: Any, stats: Any, targets: Mapping[str, nn.Linear],
                 plan_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    from qwam_hf.plan import build_plan

    plans = build_plan(model, config, stats, targets=dict(targets), **plan_kwargs)
    missing = [n for n in targets if n not in plans]
    if missing:
        raise ValueError(f"qwam_hf.plan.build_plan returned no plan for layers {missing[:10]}")
    return {n: plans[n] for n in targets}


def quantize_model(model: nn.Module, config: Any = None, stats: Any = None, **plan_kwargs: Any) -> nn.Module:
    """Quantize ``model`` in place to W4A4 (+ the ASP branch for ``method="qwam"``) and return it.

    Each target ``nn.Linear`` is replaced (by name) with a :class:`qwam_hf.QWAMLinear` built from its plan:
    Eq. 2 quantizer, Eq. 3 smoothing + block Hadamard, Eq. 7-9 action-subspace branch. Afterwards
    ``config.converted_modules`` lists every converted layer with its ``layer_config()``, and the config is
    attached to the model (``model.config.quantization_config`` for transformers, the registered config for
    diffusers) so ``save_pretrained`` / ``push_to_hub`` write a Q-WAM checkpoint.

    Args:
        model: any ``nn.Module`` (transformers ``PreTrainedModel`` and diffusers ``ModelMixin`` get the full
            Hugging Face integration).
        config: a ``QWAMConfig`` (default ``QWAMConfig()``) or its dict.
        stats: ``AOGStats`` from :func:`qwam_hf.calibrate`; ``None`` only for data-free methods (or when
            ``config.calibration`` names a stats file).
        plan_kwargs: passed to the method's plan builder (e.g. ViDiT-Q's ``sensitivity``).

    Raises:
        ValueError: no targets; ``in_features`` not divisible by the group size (names the layers and the
            ``modules_to_not_convert`` to skip them); ``rank >= in_features``; a method that needs statistics
            without them; statistics of another model (names the first missing layer).
    """
    from qwam_hf.layer import QWAMLinear

    config = _config(config)
    if any(isinstance(m, QWAMLinear) for m in model.modules()):
        raise ValueError(
            "the model already contains QWAMLinear layers (it is quantized); load the float model to quantize again"
        )
    stats = _load_stats(config, stats)
    targets = select_targets(model, config)
    _validate(targets, config, stats)
    plans = _build_plans(model, config, stats, targets, plan_kwargs)
    return apply_plans(model, plans, config, stats=stats)


def apply_plans(model: nn.Module, plans: Mapping[str, Any], config: Any, stats: Any = None) -> nn.Module:
    """Swap every planned ``nn.Linear`` of ``model`` (in place, by name) for ``QWAMLinear.from_linear(**plan)``.

    Layers whose plan has ``keep_float`` stay float (ViDiT-Q's mixed precision). ``config.converted_modules``
    is set to the converted layers' ``layer_config()`` and the config is attached to the model, so the result
    saves and reloads as a Q-WAM checkpoint.
    """
    from qwam_hf.hf.integration import attach_quantization
    from qwam_hf.layer import QWAMLinear

    modules = dict(model.named_modules())
    converted: dict[str, dict[str, Any]] = {}
    with torch.no_grad():
        for name, plan in plans.items():
            linear = modules.get(name)
            if not isinstance(linear, nn.Linear):
                raise ValueError(f"the plan names layer {name!r}, which is not an nn.Linear of the model")
            if _plan_field(plan, "keep_float", False):
                continue  # the plan keeps this layer in 16 bit (ViDiT-Q's mixed precision)
            layer = QWAMLinear.from_linear(
                linear, basis=_plan_field(plan, "basis"), smooth=_plan_field(plan, "smooth"), config=config,
                rotate=bool(_plan_field(plan, "rotate", True)), lowrank=_plan_field(plan, "lowrank"),
                deflate=bool(_plan_field(plan, "deflate", True)), name=name,
            )
            parent_name, _, child = name.rpartition(".")
            setattr(model.get_submodule(parent_name) if parent_name else model, child, layer)
            converted[name] = layer.layer_config()
    config.converted_modules = converted
    attach_quantization(model, config, stats=stats)
    return model


def _plan_field(plan: Any, name: str, default: Any = None) -> Any:
    """A field of a :class:`qwam_hf.plan.LayerPlan` (or of a plain dict plan, as tests and users write them)."""
    return plan.get(name, default) if isinstance(plan, Mapping) else getattr(plan, name, default)
