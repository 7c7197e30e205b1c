"""The closed-loop benchmark run: float + W4A4 methods x clean/randomized -> Table 1 JSON + markdown.

``add_arguments(parser)`` declares the options and ``run(args)`` runs them; ``qwam eval --closed-loop`` and
``benchmarks/metaworld/run_eval.py`` are thin wrappers. Every method is evaluated on the same episodes.
Quantized methods are calibrated on the calibration split (one expert episode per task, never an evaluation
episode): ``--calib`` is a calib-split demo folder, default the bundled sample file.
"""
from __future__ import annotations

import argparse
import copy
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from qwam_hf.eval.closed_loop import rollout as E
from qwam_hf.eval.closed_loop.calib_data import load_calibration_samples
from qwam_hf.eval.closed_loop.results import write_results
from qwam_hf.eval.closed_loop.tasks import resolve_tasks
from qwam_hf.wams import load_wam


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Declare the closed-loop benchmark options on ``p``."""
    p.add_argument("--model", default=None, help="save_pretrained folder of a trained reference WAM")
    p.add_argument("--tasks", default="dev")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task and condition")
    p.add_argument("--methods", default="bf16,rtn,qwam")
    p.add_argument("--conditions", default="clean,randomized")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--execute-steps", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=250)
    p.add_argument("--num-inference-steps", type=int, default=None)
    p.add_argument("--calib", default=None, help="calibration demo folder (default: the bundled sample file)")
    p.add_argument("--calib-tasks", default=None,
                   help="tasks whose calib episodes calibrate (default: the evaluated tasks); e.g. dev to evaluate a "
                        "few tasks with the calibration of the whole dev tier")
    p.add_argument("--calib-seed", type=int, default=None, help="seed of the AOG probes (default: --seed)")
    p.add_argument("--num-probes", type=int, default=12)
    p.add_argument("--rank", type=int, default=None, help="ASP rank r (default: QWAMConfig's)")
    p.add_argument("--hadamard-cap", type=int, default=None,
                   help="largest block of the Hadamard rotation, a power of two (QWAMConfig.hadamard_cap; 1 = no rotation)")
    p.add_argument("--hadamard-cap-per-layer", default=None, metavar="JSON",
                   help="file {layer name: cap} (QWAMConfig.hadamard_cap_per_layer), e.g. the rotation choice written "
                        "by benchmarks/metaworld/rotation_study.py")
    p.add_argument("--float-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--device", default="cpu", help="where the worker processes run the model (cpu | cuda)")
    p.add_argument("--calib-device", default=None,
                   help="where the AOG calibration runs (default: --device); e.g. cuda with --device cpu to "
                        "calibrate on the GPU and roll out on many CPU cores")
    p.add_argument("--kernels", default="auto", choices=["auto", "triton", "reference"],
                   help="kernel preference of quantized layers in the workers (reference = emulated W4A4)")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--name", default=None)
    return p


def _device_name(device: str) -> str:
    """Where the rollouts' model ran, for the results' meta: the GPU's name, or the CPU's core count."""
    import os

    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.get_device_name(dev)
    return f"cpu ({os.cpu_count()} cores)"


def _calib_device(a: argparse.Namespace, rollout) -> torch.device:
    """``--calib-device``, or the rollouts' device; a GPU that is not there is an error before anything runs."""
    name = getattr(a, "calib_device", None) or rollout.device
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--calib-device {name}: no CUDA device is visible here; calibrate on cpu or run where "
                         "the GPU is")
    return dev


def run(a: argparse.Namespace) -> list[dict[str, Any]]:
    """Run the benchmark described by ``a`` (see :func:`add_arguments`); returns the table rows."""
    if not a.model:
        from qwam_hf.eval.closed_loop.tasks import ASSETS

        a.model = str(ASSETS / "fastwam_tiny_metaworld")

    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    conditions = [c.strip() for c in a.conditions.split(",") if c.strip()]
    if not methods or not conditions:
        raise ValueError(f"--methods {a.methods!r} / --conditions {a.conditions!r}: name at least one method (e.g. "
                         "bf16,rtn,qwam) and one condition (clean, randomized)")
    tasks = resolve_tasks(a.tasks)
    dtype = getattr(torch, a.float_dtype)
    float_model = load_wam(a.model).to(dtype).eval()
    rollout = E.RolloutConfig(execute_steps=a.execute_steps, max_episode_steps=a.max_steps,
                              num_inference_steps=a.num_inference_steps,
                              device=getattr(a, "device", "cpu"), kernel_preference=getattr(a, "kernels", "auto"))
    E.check_policy(float_model, rollout)  # fail before calibration / rollouts
    E.check_rollout_device(rollout)
    calib_device = _calib_device(a, rollout)  # checked before calibration / rollouts
    name = a.name or f"{Path(a.model).name}_{a.tasks}"
    calib_seed = a.seed if a.calib_seed is None else a.calib_seed
    stats = None
    config = None
    if any(m != "bf16" for m in methods):
        from qwam_hf.hf.config import QWAMConfig

        overrides = {k: v for k, v in (("rank", a.rank), ("hadamard_cap", a.hadamard_cap)) if v is not None}
        if a.hadamard_cap_per_layer:
            import json

            try:
                overrides["hadamard_cap_per_layer"] = json.loads(Path(a.hadamard_cap_per_layer).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ValueError(f"--hadamard-cap-per-layer {a.hadamard_cap_per_layer}: cannot read a JSON "
                                 f"{{layer name: cap}} file ({e})") from None
        config = QWAMConfig(**overrides)  # validates before calibration / rollouts
        if any(m not in ("bf16", "rtn", "smooth_rotate") for m in methods):
            from qwam_hf.calib import calibrate
            from qwam_hf.calib.cli import move_sample

            calib = load_calibration_samples(a.calib, tasks=resolve_tasks(a.calib_tasks) if a.calib_tasks else tasks)
            t0 = time.perf_counter()
            # calibrate on --calib-device (default: where the rollouts run); the statistics come back on the CPU
            calib_model = copy.deepcopy(float_model).float().to(calib_device)
            calib = [move_sample(sample, calib_device) for sample in calib]
            stats = calibrate(calib_model, None, calib, num_probes=a.num_probes, seed=calib_seed, progress=True)
            print(f"[eval] calibrated on {len(calib)} samples in {time.perf_counter() - t0:.0f} s ({calib_device})")
            if "vidit_q" in methods:
                from qwam_hf.plan import baselines as B

                # ViDiT-Q's own layer selection: its metric-decoupled sensitivity on the calibration samples
                t0 = time.perf_counter()
                stats.metadata[B.VIDIT_Q_METADATA_KEY] = B.vidit_q_sensitivity(
                    calib_model, calib, stats, config, seed=calib_seed + 1,
                    num_inference_steps=a.num_inference_steps)
                print(f"[eval] ViDiT-Q sensitivity of {len(stats.metadata[B.VIDIT_Q_METADATA_KEY])} layers "
                      f"in {time.perf_counter() - t0:.0f} s")
    from qwam_hf.eval.fidelity import block_footprint, quantize_method
    from qwam_hf.eval.table import METHOD_LABELS, PRECISION
    from qwam_hf.wams.adapter import get_adapter

    names = list(get_adapter(float_model).resolve(float_model))
    rows = []
    for method in methods:
        model = float_model if method == "bf16" else copy.deepcopy(float_model).float()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            model, _ = quantize_method(model, method, stats, config)
        model.eval()
        fp = block_footprint(model, names)
        label = METHOD_LABELS.get(method, method)
        precision = PRECISION.get(method, "W4A4")
        if method == "bf16":
            precision = "W16A16 (bf16)" if dtype == torch.bfloat16 else "float (fp32 compute)"
            label = "float (upper bound)"
        row = {"method": method, "label": label, "precision": precision, "bpw": fp["bpw"] if method != "bf16" else 16.0,
               "memory_mb": fp["bytes"] / 1e6, "bf16_memory_mb": fp["bf16_bytes"] / 1e6}
        rows.append(row)
        for cond in conditions:
            ref = None if method == "bf16" or cond != "clean" else float_model
            res = E.evaluate(model, tasks, a.episodes, cond, a.seed, a.workers, rollout=rollout, reference=ref,
                             name=method)
            row[cond] = res
            print(f"[eval] {method} {cond}: {100 * res['average']['success_rate']:.1f}% "
                  f"[{100 * res['average']['ci95'][0]:.1f}, {100 * res['average']['ci95'][1]:.1f}] "
                  f"({res['average']['episodes']} episodes, {res['seconds']:.0f} s)"
                  + (f", action NRMSE {res['average']['action_nrmse']:.4f}" if "action_nrmse" in res["average"] else ""),
                  flush=True)
            # after every cell, so that a run stopped part-way keeps the cells it finished
            paths = write_results(rows, a.out, name, title=f"Meta-World v3 closed loop: {Path(a.model).name}",
                                  meta=_meta(a, tasks, rollout))
    print(f"[eval] wrote {paths['json']} and {paths['md']}")
    return rows


def _meta(a: argparse.Namespace, tasks: list[str], rollout) -> dict[str, Any]:
    """The results' ``meta``: what was evaluated, how, and where."""
    return {"model": a.model, "tasks": ",".join(tasks), "episodes_per_task": a.episodes,
            "seed": a.seed, "execute_steps": a.execute_steps, "max_steps": a.max_steps,
            "device": _device_name(rollout.device), "workers": a.workers,
            **({"calib_device": _device_name(a.calib_device)} if getattr(a, "calib_device", None) else {}),
            "calibration": a.calib or "bundled sample (calib split, 1 episode/task)",
            **({"calib_tasks": a.calib_tasks} if a.calib_tasks else {}),
            **({"calib_seed": a.calib_seed} if a.calib_seed is not None else {}),
            **({"hadamard_cap": a.hadamard_cap} if a.hadamard_cap is not None else {}),
            **({"hadamard_cap_per_layer": a.hadamard_cap_per_layer} if a.hadamard_cap_per_layer else {})}


