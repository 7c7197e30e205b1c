"""Per layer, does Q-WAM's block Hadamard rotation (Eq. 3) help or hurt a trained Meta-World WAM?

Each targeted layer alone is quantized to W4A4 with smoothing, with and without the rotation, and the action
NRMSE against the float model is measured on calibration frames
(:func:`qwam_hf.eval.analyses.rotation_choice_study`). The AOG comes from the bundled calibration split.
Also writes ``metaworld_<name>_rotation_choice.json`` ``{layer: 1}`` for the layers where the rotation raised the
damage, for ``run_eval.py --hadamard-cap-per-layer`` (``QWAMConfig.hadamard_cap_per_layer``).

    python benchmarks/metaworld/rotation_study.py --model /work/data/runs/fastwam_small_gpu \\
        --name fastwam_small_gpu --out benchmarks/results
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="save_pretrained folder of a trained reference WAM")
    p.add_argument("--calib", default=None, help="calibration file or calib-split folder (default: bundled dev file)")
    p.add_argument("--calib-samples", type=int, default=None, help="calibrate on the first N samples (default all)")
    p.add_argument("--study-samples", type=int, default=16, help="frames (evenly spaced over the file) for the study")
    p.add_argument("--num-probes", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None)
    p.add_argument("--out", default="benchmarks/results")
    a = p.parse_args()

    from qwam_hf.calib import calibrate
    from qwam_hf.eval.analyses import rotation_choice_study
    from qwam_hf.eval.closed_loop.calib_data import load_calibration_samples
    from qwam_hf.hf.config import QWAMConfig
    from qwam_hf.wams import load_wam

    model = load_wam(a.model).float().eval()
    samples = load_calibration_samples(a.calib)
    calib = samples[: a.calib_samples] if a.calib_samples else samples
    t0 = time.perf_counter()
    stats = calibrate(model, None, calib, num_probes=a.num_probes, seed=a.seed, progress=False)
    t_cal = time.perf_counter() - t0
    idx = torch.linspace(0, len(samples) - 1, min(a.study_samples, len(samples))).round().long().unique().tolist()
    t0 = time.perf_counter()
    res = rotation_choice_study(model, [samples[i] for i in idx], stats, QWAMConfig(), seed=a.seed)
    t_study = time.perf_counter() - t0
    name = a.name or Path(a.model).name
    res["meta"] = {"model": a.model, "calibration": a.calib or "bundled dev calib file", "calib_samples": len(calib),
                   "study_samples": len(idx), "num_probes": a.num_probes, "seed": a.seed,
                   "device": f"cpu ({os.cpu_count()} cores)",
                   "calibration_seconds": round(t_cal, 1), "study_seconds": round(t_study, 1)}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"metaworld_{name}_rotation_study.json").write_text(json.dumps(res, indent=1) + "\n")
    lines = [f"## Rotation on / off per layer: {name}", "",
             f"{res['layers_compared']} layers compared; the rotation raises the single-layer action NRMSE in "
             f"**{res['rotation_hurts']}** of them ({len(idx)} calibration frames, AOG from {len(calib)} samples).", "",
             "| Expert | Layers | Rotation hurts | Median NRMSE ratio (rotate / smooth only) |", "|---|---:|---:|---:|"]
    lines += [f"| {e} | {v['layers']} | {v['rotation_hurts']} | {v['median_damage_ratio']:.3f} |"
              for e, v in res["experts"].items()]
    lines += ["", "| Layer | Block | NRMSE rotate | NRMSE smooth only | AOG rotate | AOG smooth only |",
              "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['name']} | {r['block']} | {r['damage_rotate']:.4f} | {r['damage_smooth']:.4f} | "
              f"{r['aog_rotate']:.3g} | {r['aog_smooth']:.3g} |" for r in res["layers"]]
    (out / f"metaworld_{name}_rotation_study.md").write_text("\n".join(lines) + "\n")
    # the per-layer choice: no rotation where it raised the damage (QWAMConfig.hadamard_cap_per_layer)
    choice = {r["name"]: 1 for r in res["layers"] if r["rotation_hurts"]}
    (out / f"metaworld_{name}_rotation_choice.json").write_text(json.dumps(choice, indent=1, sort_keys=True) + "\n")
    print("\n".join(lines[:8 + len(res["experts"])]))
    print(f"[rotation] calibration {t_cal:.0f} s, study {t_study:.0f} s; wrote {out}/metaworld_{name}_rotation_study.*")


if __name__ == "__main__":
    main()
