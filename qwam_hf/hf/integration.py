"""Attach a Q-WAM quantization to a transformers / diffusers model, and save / push it safely.

:func:`attach_quantization` (called by ``quantize_model`` and by the quantizers after loading) makes the
model behave like any quantized Hugging Face model: ``model.hf_quantizer``, ``is_quantized``,
``quantization_method``, the config under ``model.config.quantization_config`` (transformers) or registered
in the diffusers config, ``model.dequantize()``. It also guards the instance:

- ``save_pretrained`` writes into a temporary folder next to the target, adds the model card, re-validates
  what was written, then moves it into place (never a partial checkpoint);
- ``push_to_hub`` uploads exactly that folder (card included) with the unmodified ``huggingface_hub`` client;
- ``.to(dtype)`` / ``.half()`` / ``.float()`` / ``.bfloat16()`` / ``.double()`` are refused (they would cast
  the fp16 scales and the fp32 smoothing vectors); ``.to(device)`` works.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import types
from typing import Any

import torch
from torch import nn

_GUARDED = ("save_pretrained", "push_to_hub", "to", "half", "float", "bfloat16", "double")
CARD_TAGS = ["qwam", "quantized", "w4a4", "int4", "world-action-model", "robotics"]


def _library(model: nn.Module) -> str | None:
    try:
        from transformers import PreTrainedModel

        if isinstance(model, PreTrainedModel):
            return "transformers"
    except ImportError:  # pragma: no cover
        pass
    try:
        from diffusers import ModelMixin

        if isinstance(model, ModelMixin):
            return "diffusers"
    except ImportError:  # pragma: no cover
        pass
    return None


def _name_or_path(model: nn.Module) -> str | None:
    cfg = getattr(model, "config", None)
    for key in ("_name_or_path", "name_or_path"):
        value = cfg.get(key) if isinstance(cfg, dict) else getattr(cfg, key, None)
        if value:
            return str(value)
    return None


def calibration_summary(stats: Any, config: Any) -> dict[str, Any] | None:
    """A JSON-able summary of the calibration statistics used (for the model card)."""
    if stats is None:
        return None
    meta = dict(getattr(stats, "metadata", {}) or {})
    out = {
        "file": os.path.basename(config.calibration) if config.calibration else None,
        "layers": len(stats) if hasattr(stats, "__len__") else None,
    }
    for key in ("num_inputs", "num_probes", "seed", "mode", "num_steps", "gramian"):
        if key in meta and isinstance(meta[key], (int, float, str, bool)):
            out[key] = meta[key]
    return out


def attach_quantization(model: nn.Module, config: Any, *, quantizer: Any = None, stats: Any = None) -> nn.Module:
    """Mark ``model`` as quantized with ``config`` for its library (see the module docstring)."""
    lib = _library(model)
    if stats is not None:
        model._qwam_calibration = calibration_summary(stats, config)
    if quantizer is None or not quantizer.pre_quantized:  # quantized here: the loaded checkpoint is the base
        model._qwam_base_model = _name_or_path(model)  # None if the library sets it later (diffusers)
    if lib == "transformers":
        from transformers.modeling_utils import PreTrainedModel

        from qwam_hf.hf.quantizer import QWAMHfQuantizer

        model.hf_quantizer = quantizer if isinstance(quantizer, QWAMHfQuantizer) else QWAMHfQuantizer(config, pre_quantized=True)
        model.config.quantization_config = config
        model.is_quantized = True
        model.quantization_method = config.quant_method
        for module in model.modules():
            if isinstance(module, PreTrainedModel):
                module.config._is_quantized = True
    elif lib == "diffusers":
        from qwam_hf.hf.quantizer import QWAMDiffusersQuantizer

        model.hf_quantizer = (
            quantizer if isinstance(quantizer, QWAMDiffusersQuantizer) else QWAMDiffusersQuantizer(config, pre_quantized=True)
        )
        model.is_quantized = True
        model.quantization_method = config.quant_method
        model.register_to_config(quantization_config=config)
    _install_guards(model)
    _install_kernel_preference(model, config.kernel_preference)
    return model


def detach_quantization(model: nn.Module) -> None:
    """Undo :func:`attach_quantization` after ``model.dequantize()`` (the libraries remove their own fields)."""
    for name in _GUARDED:
        if name in model.__dict__:
            del model.__dict__[name]
    for handle in model.__dict__.pop("_qwam_pref_hooks", []):
        handle.remove()
    if _library(model) == "diffusers" and "quantization_config" in getattr(model, "_internal_dict", {}):
        from diffusers.configuration_utils import FrozenDict

        cfg = dict(model._internal_dict)
        cfg.pop("quantization_config", None)
        model._internal_dict = FrozenDict(cfg)


# ---------------------------------------------------------------------------------------------- guards
def _dtype_in(args: tuple, kwargs: dict) -> bool:
    return "dtype" in kwargs and kwargs["dtype"] is not None or any(isinstance(a, torch.dtype) for a in args)


_CAST_MSG = (
    "Casting a Q-WAM quantized model to another dtype is not supported: it would cast the packed layers' fp16 "
    "scales and fp32 smoothing vectors. Choose the dtype of the unquantized layers with "
    "from_pretrained(..., dtype=...) (torch_dtype for diffusers), or call model.dequantize() first."
)


# Module-level functions bound to the instance (a closure would not pickle: a bound method pickles as
# ``getattr(model, name)``, so after ``torch.load`` of a whole model the class methods come back, unguarded).
def _guard_to(self, *args, **kwargs):
    """``nn.Module.to`` that refuses a dtype (the packed layers keep their dtypes); devices are fine."""
    if _dtype_in(args, kwargs):
        raise ValueError(_CAST_MSG)
    return type(self).to(self, *args, **kwargs)


def _guard_half(self, *args, **kwargs):
    raise ValueError("`.half()`: " + _CAST_MSG)


def _guard_float(self, *args, **kwargs):
    raise ValueError("`.float()`: " + _CAST_MSG)


def _guard_bfloat16(self, *args, **kwargs):
    raise ValueError("`.bfloat16()`: " + _CAST_MSG)


def _guard_double(self, *args, **kwargs):
    raise ValueError("`.double()`: " + _CAST_MSG)


def _guard_save_pretrained(self, save_directory, *args, **kwargs):
    """``save_pretrained`` of a Q-WAM model: see :func:`save_quantized`."""
    return save_quantized(self, save_directory, *args, **kwargs)


def _guard_push_to_hub(self, repo_id, *args, **kwargs):
    """``push_to_hub`` of a Q-WAM model: see :func:`push_quantized`."""
    return push_quantized(self, repo_id, *args, **kwargs)


_GUARD_FUNCS = {name: globals()[f"_guard_{name}"] for name in _GUARDED}
for _name, _fn in _GUARD_FUNCS.items():
    _fn.__name__ = _name  # a bound method pickles as getattr(model, __name__)


def _install_guards(model: nn.Module) -> None:
    cls = type(model)
    for name, fn in _GUARD_FUNCS.items():
        if not hasattr(cls, name):
            continue
        model.__dict__[name] = types.MethodType(fn, model)


def _install_kernel_preference(model: nn.Module, pref: str) -> None:
    for handle in model.__dict__.pop("_qwam_pref_hooks", []):
        handle.remove()
    if pref == "auto":
        return
    from qwam_hf.ops import kernel_preference

    def pre(module, args):
        module._qwam_pref_ctx = kernel_preference(pref)
        module._qwam_pref_ctx.__enter__()

    def post(module, args, output):
        ctx = module.__dict__.pop("_qwam_pref_ctx", None)
        if ctx is not None:
            ctx.__exit__(None, None, None)
        return output

    model._qwam_pref_hooks = [model.register_forward_pre_hook(pre), model.register_forward_hook(post, always_call=True)]


# ---------------------------------------------------------------------------------------------- saving
def _config_of(model: nn.Module):
    q = getattr(model, "hf_quantizer", None)
    cfg = getattr(q, "quantization_config", None)
    if cfg is None:
        raise ValueError("the model is not quantized with Q-WAM (no hf_quantizer); call qwam_hf.quantize_model first")
    return cfg


def _commit_folder(tmp: str, target: str) -> None:
    """Move a fully written folder into place: a rename when the target does not exist, else file by file
    (each an atomic ``os.replace``; weights first, configs and indexes last), removing stale weight files."""
    if not os.path.exists(target):
        os.rename(tmp, target)
        return
    new_files = []
    for root, _, files in os.walk(tmp):
        for f in files:
            new_files.append(os.path.relpath(os.path.join(root, f), tmp))
    new_set = set(new_files)
    for root, _, files in os.walk(target):
        for f in files:
            rel = os.path.relpath(os.path.join(root, f), target)
            is_weights = f.endswith((".safetensors", ".safetensors.index.json", ".bin", ".bin.index.json"))
            if is_weights and rel not in new_set and os.path.dirname(rel) in {os.path.dirname(n) for n in new_set}:
                os.remove(os.path.join(target, rel))

    def order(rel: str) -> int:
        return 1 if rel.endswith(".json") else 0

    for rel in sorted(new_files, key=order):
        dst = os.path.join(target, rel)
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        os.replace(os.path.join(tmp, rel), dst)


def save_quantized(model: nn.Module, save_directory: str | os.PathLike, *args: Any, fidelity: dict | None = None,
                   repo_id: str | None = None, **kwargs: Any) -> None:
    """``save_pretrained`` for a Q-WAM model: safetensors only, sharded as the library shards
    (``max_shard_size``), Q-WAM header metadata in every file, a model card, written atomically.

    ``fidelity`` (optional) is a ``{metric: value}`` table added to the model card.
    """
    from qwam_hf.hf.format import checkpoint_files, validate_checkpoint

    config = _config_of(model)
    push = kwargs.pop("push_to_hub", False)
    if kwargs.get("safe_serialization") is False:
        raise ValueError("Q-WAM checkpoints are safetensors only: save with safe_serialization=True")
    target = os.path.abspath(os.fspath(save_directory))
    if os.path.isfile(target):
        raise ValueError(f"save_directory {target!r} is a file, not a folder")
    parent = os.path.dirname(target)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(target)}.qwam-tmp-", dir=parent)
    try:
        type(model).save_pretrained(model, tmp, *args, **kwargs)
        validate_checkpoint(checkpoint_files(tmp), config.converted_modules)
        write_model_card(model, tmp, fidelity=fidelity, repo_id=repo_id)
        _commit_folder(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if push:
        push_quantized(model, repo_id or os.path.basename(target), token=kwargs.get("token"), fidelity=fidelity)


def push_quantized(model: nn.Module, repo_id: str, *, commit_message: str | None = None, private: bool | None = None,
                   token: Any = None, revision: str | None = None, create_pr: bool = False,
                   max_shard_size: Any = None, fidelity: dict | None = None, **kwargs: Any) -> str:
    """``push_to_hub`` for a Q-WAM model: the folder :func:`save_quantized` writes (weights, config, model
    card) is uploaded in one commit with ``huggingface_hub.HfApi`` (endpoint from ``HF_ENDPOINT``)."""
    from huggingface_hub import HfApi

    kwargs.pop("tags", None)
    kwargs.pop("safe_serialization", None)
    api = HfApi(token=token) if token not in (None, True) else HfApi()
    repo_id = api.create_repo(repo_id, private=private, exist_ok=True).repo_id
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "checkpoint")
        save_kw = {"max_shard_size": max_shard_size} if max_shard_size is not None else {}
        save_quantized(model, folder, fidelity=fidelity, repo_id=repo_id, **save_kw)
        info = api.upload_folder(
            repo_id=repo_id, folder_path=folder, commit_message=commit_message or "Upload Q-WAM W4A4 checkpoint",
            revision=revision, create_pr=create_pr,
        )
    return getattr(info, "commit_url", None) or str(info)


# ---------------------------------------------------------------------------------------------- memory + card
def memory_report(model: nn.Module) -> dict[str, Any]:
    """Exact storage of the converted layers vs their bf16 size, BPW as the paper counts it (Table 1; both
    from :func:`qwam_hf.eval.block_footprint`), and the whole-model footprint vs an all-bf16 model."""
    from qwam_hf.eval.fidelity import block_footprint
    from qwam_hf.layer import QWAMLinear

    fp = block_footprint(model, [n for n, m in model.named_modules() if isinstance(m, QWAMLinear)])
    n_layers, q_bytes, bf16_bytes = fp["num_quantized"], fp["bytes"], fp["bf16_bytes"]
    total = sum(t.numel() * t.element_size() for t in model.parameters()) + sum(
        b.numel() * b.element_size() for b in model.buffers()
    )
    other = total - q_bytes
    other_bf16 = sum(t.numel() * 2 for t in model.parameters() if t.is_floating_point())
    return {
        "converted_layers": n_layers,
        "quantized_blocks_bytes": q_bytes,
        "quantized_blocks_bf16_bytes": bf16_bytes,
        "quantized_blocks_ratio": bf16_bytes / q_bytes if q_bytes else None,
        "bits_per_weight": fp["bpw"] if fp["weights"] else None,
        "model_bytes": total,
        "model_bf16_bytes": bf16_bytes + other_bf16,
        "model_ratio": (bf16_bytes + other_bf16) / total if total else None,
        "unconverted_bytes": other,
    }


def _yaml_value(v: Any) -> str:
    return json.dumps(v)


def write_model_card(model: nn.Module, folder: str | os.PathLike, *, fidelity: dict | None = None,
                     repo_id: str | None = None) -> str:
    """Write ``README.md``: YAML front matter (``base_model``, ``base_model_relation: quantized``, tags,
    library) and sections with the config, the calibration summary, memory and (if given) fidelity."""
    config = _config_of(model)
    lib = _library(model) or "pytorch"
    base = getattr(model, "_qwam_base_model", None)
    if base is None and not getattr(getattr(model, "hf_quantizer", None), "pre_quantized", True):
        base = _name_or_path(model)  # quantized on the fly: the float checkpoint it was loaded from
    mem = memory_report(model)
    fidelity = fidelity if fidelity is not None else getattr(model, "_qwam_fidelity", None)
    calib = getattr(model, "_qwam_calibration", None)
    lines = ["---"]
    if base and not os.path.isabs(base) and not os.path.exists(base):  # a Hub repo id
        lines.append(f"base_model: {_yaml_value(base)}")
    lines.append("base_model_relation: quantized")
    lines += [f"library_name: {lib}", "tags:"] + [f"- {t}" for t in CARD_TAGS + [f"qwam-{config.method}"]]
    lines += ["---", ""]
    title = type(model).__name__
    lines += [f"# {title} — Q-WAM W4A4 ({config.method})", ""]
    lines += [
        "Quantized with qwam_hf (Q-WAM: action-aware W4A4 quantization of World Action "
        "Models). Packed INT4 codes (two per byte), one fp16 scale per 32 input channels, "
        f"{'a rank-' + str(config.rank) + ' 16-bit action-subspace branch (ASP), ' if config.method == 'qwam' else ''}"
        "online block-Hadamard rotation of the activations.",
        "",
    ]
    if base:
        lines += [f"Base model: `{base}`", ""]
    lines += ["## Load", "", "```python", "import qwam_hf  # registers quant_method 'qwam'",
              f"model = {title}.from_pretrained({json.dumps(repo_id or '<this repo>')})", "```", ""]
    lines += ["## Quantization config", "", "| field | value |", "|:--|:--|"]
    for key in ("method", "bits", "group_size", "rank", "alpha", "hadamard_cap", "asp_experts", "targets",
                "modules_to_not_convert", "kernel_preference", "format_version"):
        lines.append(f"| {key} | `{json.dumps(getattr(config, key))}` |")
    converted = config.converted_modules or {}
    with_branch = sum(1 for c in converted.values() if c.get("rank", 0) > 0)
    lines.append(f"| converted modules | {len(converted)} ({with_branch} with a 16-bit branch) |")
    if config.rank_per_layer:
        lines.append(f"| rank_per_layer | {len(config.rank_per_layer)} overrides |")
    if config.hadamard_cap_per_layer:
        lines.append(f"| hadamard_cap_per_layer | {len(config.hadamard_cap_per_layer)} overrides |")
    lines += ["", "## Calibration", ""]
    if calib:
        lines += ["| field | value |", "|:--|:--|"] + [f"| {k} | `{json.dumps(v)}` |" for k, v in calib.items()]
    else:
        lines.append("Data-free (no calibration statistics)." if not config.needs_stats else "Calibration summary not recorded.")
    lines += ["", "## Memory", "", "| | bf16 | Q-WAM | ratio |", "|:--|--:|--:|--:|"]
    if mem["quantized_blocks_bytes"]:
        lines.append(
            f"| quantized blocks ({mem['converted_layers']} linears) | {mem['quantized_blocks_bf16_bytes'] / 2**20:.2f} MiB "
            f"| {mem['quantized_blocks_bytes'] / 2**20:.2f} MiB | {mem['quantized_blocks_ratio']:.2f}x |"
        )
        lines.append(
            f"| whole model | {mem['model_bf16_bytes'] / 2**20:.2f} MiB | {mem['model_bytes'] / 2**20:.2f} MiB "
            f"| {mem['model_ratio']:.2f}x |"
        )
        lines += ["", f"Bits per weight over the quantized blocks (paper Table 1 convention): "
                      f"**{mem['bits_per_weight']:.3f}**"]
    if fidelity:
        lines += ["", "## Fidelity", "", "| metric | value |", "|:--|--:|"]
        lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in fidelity.items()]
    lines.append("")
    path = os.path.join(os.fspath(folder), "README.md")
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    return path
