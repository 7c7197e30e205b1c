"""Print versions, the GPU and whether the Triton kernels can run here — paste it into bug reports."""
from __future__ import annotations

import argparse
import importlib
import json
import platform


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def collect() -> dict:
    import torch

    import qwam_hf

    info: dict = {"qwam_hf": qwam_hf.__version__, "format_version": qwam_hf.FORMAT_VERSION,
                  "python": platform.python_version(), "platform": platform.platform()}
    for mod in ("torch", "transformers", "diffusers", "accelerate", "safetensors", "huggingface_hub", "triton", "metaworld", "mujoco"):
        try:
            info[mod] = importlib.import_module(mod).__version__
        except Exception:  # not installed or broken: report, never crash
            info[mod] = None
    info["cuda_available"] = torch.cuda.is_available()
    if info["cuda_available"]:
        cap = torch.cuda.get_device_capability()
        info["gpu"] = torch.cuda.get_device_name()
        info["gpu_capability"] = f"sm_{cap[0]}{cap[1]}"
    from qwam_hf.ops import dispatch

    backend = None
    if info["cuda_available"]:
        backend = dispatch.select_backend(torch.empty(1, 32, device="cuda")).name
    info["kernel_backend"] = backend or "reference (no CUDA GPU)"
    info["kernel_preference"] = dispatch.get_kernel_preference()
    try:  # what `qwam quantize --keep-slower-than-bf16` would judge the layers by here
        from qwam_hf.plan import load_speed_table, shipped_cards

        table = load_speed_table()
        info["speed_table"] = f"{table['path']} ({table.get('device') or table.get('card') or 'unknown card'})"
        info["speed_tables_shipped"] = ", ".join(shipped_cards())
    except (OSError, ValueError) as e:
        info["speed_table"] = f"unreadable: {e}"
    return info


def run(args: argparse.Namespace) -> int:
    info = collect()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        width = max(map(len, info))
        for k, v in info.items():
            print(f"{k:<{width}}  {v if v is not None else 'not installed'}")
    return 0
