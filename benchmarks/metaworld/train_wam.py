"""Train a reference WAM on Meta-World demos (flow matching; resumable: re-run the same command to continue).

    python benchmarks/metaworld/train_wam.py --data /work/data/mw_demos --out runs/fastwam_tiny \\
        --family fastwam --preset tiny --steps 3000 --batch-size 64 --max-minutes 40
"""
from __future__ import annotations

import argparse
import json

from qwam_hf.eval.closed_loop.train import TrainConfig, train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--tasks", default=None, help="comma-separated subset of the dataset's tasks")
    p.add_argument("--family", default="fastwam", choices=["fastwam", "imagewam", "lingbot"])
    p.add_argument("--preset", default="tiny", choices=["tiny", "small"])
    p.add_argument("--pretrained", default=None, help="e.g. 'minilm'")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--ema", type=float, default=0.999)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--override", action="append", default=[], metavar="KEY=INT",
                   help="architecture override on top of the preset, e.g. --override num_layers=12 (repeatable)")
    p.add_argument("--log", default=None, help="also append the log lines to this file")
    a = p.parse_args()
    overrides = {}
    for kv in a.override:
        k, sep, v = kv.partition("=")
        if not sep or not v.lstrip("-").isdigit():
            p.error(f"--override expects KEY=INT (e.g. num_layers=12), got {kv!r}")
        overrides[k] = int(v)
    cfg = TrainConfig(family=a.family, preset=a.preset, pretrained=a.pretrained, steps=a.steps, batch_size=a.batch_size,
                      lr=a.lr, warmup=a.warmup, ema_decay=a.ema, save_every=a.save_every, log_every=a.log_every, seed=a.seed, device=a.device,
                      dtype=a.dtype, max_minutes=a.max_minutes, model_overrides=overrides)
    tasks = a.tasks.split(",") if a.tasks else None
    summary = train(a.data, a.out, cfg, tasks=tasks, log_file=a.log)
    summary.pop("history", None)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
