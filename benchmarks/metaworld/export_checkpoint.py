"""Re-save a trained WAM (e.g. ``<run>/final``) in another dtype / shard size, keeping closed_loop.json.

    python benchmarks/metaworld/export_checkpoint.py --src runs/fastwam_small/final --dst out/fastwam_small \\
        --dtype bfloat16 --max-shard-size 14MB
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch

from qwam_hf.eval.closed_loop.train import POLICY_FILE
from qwam_hf.wams import load_wam


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", required=True)
    p.add_argument("--dst", required=True)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--max-shard-size", default="10GB")
    a = p.parse_args()
    model = load_wam(a.src).to(getattr(torch, a.dtype))
    model.save_pretrained(a.dst, safe_serialization=True, max_shard_size=a.max_shard_size)
    if (Path(a.src) / POLICY_FILE).exists():
        shutil.copy(Path(a.src) / POLICY_FILE, Path(a.dst) / POLICY_FILE)
    print(f"exported {a.src} -> {a.dst} ({a.dtype})")


if __name__ == "__main__":
    main()
