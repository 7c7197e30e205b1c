"""Print what a Q-WAM checkpoint folder contains, without loading its weights: the method and settings, the
checkpoint format version and packing order, the converted layers with their branch ranks, bits per weight
and exact memory of the quantized blocks (vs bf16), and whether every packed tensor is present with the
right shape and dtype (the same check from_pretrained runs before loading).

Examples:
  qwam inspect ./fastwam-qwam-w4a4
  qwam inspect ./fastwam-qwam-w4a4 --layers          # one line per converted layer
  qwam inspect ./fastwam-qwam-w4a4 --json info.json  # the same as JSON
  huggingface-cli download org/fastwam-qwam-w4a4 --local-dir ./ckpt && qwam inspect ./ckpt   # a Hub repo
"""
from __future__ import annotations

import argparse
import os
from collections import Counter, defaultdict
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="folder written by save_pretrained of a Q-WAM model")
    p.add_argument("--layers", action="store_true", help="also list every converted layer")
    p.add_argument("--json", default=None, help="write the summary as JSON to this file")


_DTYPE_NAMES = {"F16": "float16", "BF16": "bfloat16", "F32": "float32", "F64": "float64"}


def describe(folder: str) -> dict[str, Any]:
    """The summary ``qwam inspect`` prints, as a dict (raises ValueError for a non-Q-WAM checkpoint)."""
    import torch

    from qwam_hf.cli._common import quant_method_of, read_config
    from qwam_hf.hf.format import (META_FORMAT_VERSION, META_PACKING_ORDER, checkpoint_files,
                                   read_safetensors_header, validate_checkpoint)
    from qwam_hf.hf.format import FORMAT_VERSION as READS
    from qwam_hf.layer import QWAMLinear

    if os.path.isdir(folder) and not os.path.isfile(os.path.join(folder, "config.json")):
        subs = sorted(d for d in os.listdir(folder) if os.path.isfile(os.path.join(folder, d, "config.json")))
        if subs:
            raise FileNotFoundError(f"{folder} has no config.json; it holds checkpoint folders: "
                                    + ", ".join(subs[:8]) + f" (run e.g. `qwam inspect {os.path.join(folder, subs[0])}`)")
    cfg = read_config(folder)
    method = quant_method_of(cfg)
    if method is None:
        raise ValueError(f"{folder} is a float checkpoint (config.json has no quantization_config): quantize it with "
                         f"`qwam quantize --model {folder} --calibration aog.safetensors --out <new folder>`")
    if method != "qwam":
        raise ValueError(f"{folder} was quantized with quant_method={method!r}, not Q-WAM ('qwam'); "
                         "qwam inspect reads Q-WAM checkpoints only")
    q = cfg["quantization_config"]
    version = q.get("format_version")
    if isinstance(version, int) and version > READS:
        raise ValueError(f"{folder} was written with Q-WAM checkpoint format version {version}, newer than the "
                         f"version this qwam_hf reads ({READS}); upgrade qwam_hf (pip install -U qwam_hf)")
    modules: dict[str, dict] = q.get("converted_modules") or {}
    if not modules:
        raise ValueError(f"{folder}: quantization_config lists no converted modules (a config saved before "
                         "quantization?); re-run `qwam quantize`")
    files = checkpoint_files(folder)
    tensors = validate_checkpoint(files, modules)
    metas = {os.path.basename(f): read_safetensors_header(f)[0] for f in files}
    weights = bits = nbytes = bf16 = 0.0
    layers = []
    for name, lc in modules.items():
        bias = tensors.get(f"{name}.bias")
        dtype = getattr(torch, _DTYPE_NAMES.get(bias.dtype, 'bfloat16')) if bias is not None else torch.bfloat16
        layer = QWAMLinear.from_layer_config(lc, dtype=dtype, device="meta", name=name)
        k, n = layer.in_features, layer.out_features
        weights += k * n
        bits += layer.bits_per_weight() * k * n
        b = layer.storage_bytes()
        nbytes += b
        bf16 += 2 * (k * n + (n if layer.has_bias else 0))
        layers.append({"name": name, "in": k, "out": n, "rank": layer.rank, "hadamard_block": layer.hadamard_block,
                       "smooth": layer.has_smooth, "bias": layer.has_bias, "bpw": layer.bits_per_weight(), "bytes": b})
    ranks_by_group: dict[str, Counter] = defaultdict(Counter)
    for r in layers:
        ranks_by_group[r["name"].split(".")[0]][r["rank"]] += 1
    return {
        "checkpoint": os.path.abspath(folder), "model_class": cfg.get("_class_name") or (cfg.get("architectures") or [None])[0],
        "library": "diffusers" if "_diffusers_version" in cfg else "transformers" if "transformers_version" in cfg else None,
        "method": q.get("method"), "bits": q.get("bits"), "group_size": q.get("group_size"), "rank": q.get("rank"),
        "alpha": q.get("alpha"), "hadamard_cap": q.get("hadamard_cap"), "asp_experts": q.get("asp_experts"),
        "modules_to_not_convert": q.get("modules_to_not_convert"), "format_version": version,
        "file_format_versions": sorted({m.get(META_FORMAT_VERSION) for m in metas.values() if m.get(META_FORMAT_VERSION)}),
        "packing_order": sorted({m.get(META_PACKING_ORDER) for m in metas.values() if m.get(META_PACKING_ORDER)}),
        "files": {os.path.basename(f): os.path.getsize(f) for f in files}, "num_tensors": len(tensors),
        "num_converted": len(layers), "bpw": bits / weights, "quantized_bytes": int(nbytes), "bf16_bytes": int(bf16),
        "ranks": {g: dict(sorted(c.items())) for g, c in ranks_by_group.items()}, "layers": layers,
    }


def _mb(b: float) -> str:
    return f"{b / 1e9:.3f} GB" if b >= 1e9 else f"{b / 1e6:.3f} MB"


def run(args: argparse.Namespace) -> int:
    info = describe(args.checkpoint)
    ranks = "; ".join(f"{g}: " + ", ".join(f"{n} x rank {r}" for r, n in c.items()) for g, c in info["ranks"].items())
    print(f"{info['checkpoint']}")
    print(f"  Q-WAM checkpoint, format version {info['format_version']} "
          f"(safetensors headers: {', '.join(info['file_format_versions']) or '?'}; packing {', '.join(info['packing_order']) or '?'})")
    print(f"  model     {info['model_class']} ({info['library'] or 'unknown library'})")
    print(f"  method    {info['method']}: W{info['bits']}A{info['bits']}, group {info['group_size']}, rank {info['rank']}, "
          f"alpha {info['alpha']}, Hadamard cap {info['hadamard_cap']}, ASP experts {info['asp_experts']}")
    if info["modules_to_not_convert"]:
        print(f"  kept 16-bit  {info['modules_to_not_convert']}")
    print(f"  layers    {info['num_converted']} converted; ranks per module group: {ranks}")
    print(f"  size      {info['bpw']:.2f} bits per weight; quantized blocks {_mb(info['quantized_bytes'])} "
          f"(bf16 {_mb(info['bf16_bytes'])}, {info['bf16_bytes'] / info['quantized_bytes']:.2f}x smaller)")
    print("  files     " + ", ".join(f"{f} ({_mb(s)})" for f, s in info["files"].items())
          + f"; {info['num_tensors']} tensors, every packed tensor present with the expected shape and dtype")
    if args.layers:
        print(f"  {'layer':<48} {'in':>6} {'out':>6} {'rank':>5} {'H':>5} {'smooth':>6} {'BPW':>6} {'bytes':>10}")
        for r in info["layers"]:
            print(f"  {r['name']:<48} {r['in']:>6} {r['out']:>6} {r['rank']:>5} {r['hadamard_block']:>5} "
                  f"{'yes' if r['smooth'] else 'no':>6} {r['bpw']:>6.2f} {r['bytes']:>10}")
    if args.json:
        from qwam_hf.eval.table import write_json

        write_json(args.json, info)
    return 0
