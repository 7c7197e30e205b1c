"""``qwam calibrate``: estimate the AOG and activation statistics of a WAM and save them (Eq. 6, App. A.4).

Runs single-process, or distributed with one process per device under ``accelerate launch`` /
``torchrun`` (each process calibrates a disjoint shard of the samples; rank 0 writes the file). On CPU
use ``accelerate launch --multi_gpu --num_processes 2`` or ``torchrun --nproc-per-node 2``
(``accelerate launch --cpu --num_processes 2`` silently starts one process).

Examples:
    qwam calibrate --model fastwam:tiny --samples synthetic:64 --out aog.safetensors
    accelerate launch --num_processes 8 -m qwam_hf.calib.cli --model ./fastwam-bf16 \\
        --samples calib.safetensors --num-probes 12 --out aog.safetensors --cache-dir ~/.cache/qwam

``--model`` is ``family:preset`` of the reference WAMs (``fastwam:tiny``, ``lingbot:small``, ...) or a folder
saved with ``save_pretrained`` by one of them. ``--samples`` is a ``.safetensors`` file whose tensors share a
leading dim ``N`` (one key per observation field: image, proprio, instruction, ...; split into samples of
``--batch-size`` rows), a ``.pt`` file holding a list of such dicts (loaded with ``weights_only=True``), or
``synthetic:N`` (synthetic observations for the model's shapes; for trying things out).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:  # torch is imported inside the functions: `qwam --help` stays fast
    import torch


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``qwam calibrate``."""
    p.add_argument("--model", required=True, help="family:preset (e.g. fastwam:tiny) or a save_pretrained folder")
    p.add_argument("--samples", required=True, help="samples file (.safetensors / .pt) or synthetic:N")
    p.add_argument("--out", required=True, help="output AOG statistics file (.safetensors)")
    p.add_argument("--num-probes", type=int, default=12, help="Gaussian probes per sample (P, default 12)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial noise and the probes")
    p.add_argument("--init-seed", type=int, default=0, help="seed of the random weights of a family:preset model")
    p.add_argument("--cache-dir", default=None, help="checkpoint folder: a killed run resumes from it")
    p.add_argument("--checkpoint-every", type=int, default=25, help="checkpoint every N samples per process")
    p.add_argument("--batch-size", type=int, default=1, help="rows per sample when splitting a .safetensors file")
    p.add_argument("--mode", choices=("probe", "exact"), default="probe")
    p.add_argument("--gramian", default="dense",
                   help="dense | trace | sketch | auto, or JSON {pattern: kind} (per-layer accumulator)")
    p.add_argument("--sketch-rank", type=int, default=128)
    p.add_argument("--dtype", choices=("float32", "bfloat16", "float16"), default=None,
                   help="cast the model to this dtype before calibrating (default: as loaded)")
    p.add_argument("--device", default=None, help="device (default: the accelerator's, else cuda if available)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar / memory plan")
    p.add_argument("--report", default=None,
                   help="write a per-process JSON report (rank, samples, wall time, phases, peak memory, whether it "
                        "wrote the output) to REPORT.rank<r>.json")


def load_samples(spec: str, model: torch.nn.Module, batch_size: int = 1, seed: int = 0) -> list[dict]:
    """Calibration samples from ``spec`` (see the module docstring)."""
    import torch

    if batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {batch_size}")
    if spec.startswith("synthetic:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"--samples {spec!r}: expected synthetic:N with an integer N") from None
        from qwam_hf.wams.data import synthetic_batch

        g = torch.Generator().manual_seed(seed)
        out = []
        for _ in range(n):
            b = synthetic_batch(model, batch_size=batch_size, generator=g)
            out.append({k: b[k] for k in ("image", "proprio", "instruction")})
        return out
    if not os.path.isfile(spec):
        raise FileNotFoundError(f"--samples {spec!r}: no such file")
    if spec.endswith(".safetensors"):
        from safetensors.torch import load_file

        fields = load_file(spec)
        if not fields:
            raise ValueError(f"--samples {spec!r} holds no tensors")
        lens = {k: v.shape[0] if v.ndim else None for k, v in fields.items()}
        n = set(lens.values())
        if len(n) != 1 or None in n:
            raise ValueError(f"--samples {spec!r}: every tensor needs the same leading dim N, got {lens}")
        total = n.pop()
        return [{k: v[i:i + batch_size] for k, v in fields.items()} for i in range(0, total, batch_size)]
    if spec.endswith(".pt") or spec.endswith(".pth"):
        data = torch.load(spec, map_location="cpu", weights_only=True)
        if isinstance(data, dict):
            data = [data]
        if not isinstance(data, (list, tuple)) or not all(isinstance(s, dict) for s in data):
            raise ValueError(f"--samples {spec!r}: expected a list of dicts of tensors")
        return list(data)
    raise ValueError(f"--samples {spec!r}: use a .safetensors or .pt file, or synthetic:N")


def _gramian_policy(text: str) -> Any:
    text = text.strip()
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"--gramian: invalid JSON ({e})") from None
    return text


def move_sample(sample: dict, device: torch.device, dtype: torch.dtype | None = None) -> dict:
    """A calibration sample's tensors on ``device`` (floating ones also cast to ``dtype`` when given)."""
    import torch

    return {k: (v.to(device=device, dtype=dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() and dtype
                else v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in sample.items()}


def run(args: argparse.Namespace) -> int:
    """Run ``qwam calibrate`` with parsed ``args`` (see :func:`add_arguments`); returns the exit code."""
    import torch

    from qwam_hf.calib import calibrate

    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise FileNotFoundError(f"--out {args.out!r}: folder {out_dir!r} does not exist")

    accelerator = None
    launched = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if launched:
        from accelerate import Accelerator

        accelerator = Accelerator(cpu=not torch.cuda.is_available())
    if args.device:
        device = torch.device(args.device)
    elif accelerator is not None:
        device = accelerator.device
    else:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    from qwam_hf.wams import load_wam

    model = load_wam(args.model, seed=args.init_seed)
    dtype = getattr(torch, args.dtype) if args.dtype else None
    model = model.to(device=device, dtype=dtype) if dtype else model.to(device)
    model.eval()
    samples = load_samples(args.samples, model, args.batch_size, args.seed)
    samples = [move_sample(s, device, dtype) for s in samples]
    is_main = accelerator is None or accelerator.is_main_process
    timings: dict = {}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    stats = calibrate(
        model, None, samples, num_probes=args.num_probes, seed=args.seed, accelerator=accelerator, mode=args.mode,
        gramian=_gramian_policy(args.gramian), sketch_rank=args.sketch_rank, cache_dir=args.cache_dir,
        checkpoint_every=args.checkpoint_every, progress=not args.no_progress and is_main, timings=timings,
    )
    wall = time.perf_counter() - start
    if is_main:
        stats.save(args.out)
        print(f"wrote {args.out}: {stats}", file=sys.stderr)
    if args.report:
        _write_report(args, accelerator, device, len(samples), wall, timings, wrote=is_main)
    if accelerator is not None:
        accelerator.wait_for_everyone()
    return 0


def _write_report(args, accelerator, device, num_samples, wall, timings, wrote: bool) -> None:
    import resource

    import torch

    rank = accelerator.process_index if accelerator is not None else 0
    world = accelerator.num_processes if accelerator is not None else 1
    rep = {
        "rank": rank, "world_size": world, "device": str(device),
        "card": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "samples_total": num_samples, "wall_s": wall, "phases_s": {k: float(v) for k, v in timings.items()},
        "peak_gpu_bytes": torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None,
        "peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "wrote_output": wrote,
    }
    with open(f"{args.report}.rank{rank}.json", "w") as f:
        json.dump(rep, f, indent=2)


def calibrate_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``qwam calibrate`` (and ``python -m qwam_hf.calib.cli``)."""
    parser = argparse.ArgumentParser(prog="qwam calibrate", description=(__doc__ or "").strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(calibrate_main())
