"""Calibration samples for Q-WAM from the demonstrations' ``calib`` split (never evaluation episodes).

The paper calibrates on one episode per task. ``qwam_hf/assets/metaworld_calib_dev.safetensors`` bundles
8 evenly spaced frames of the one ``calib``-split expert episode (``seeds.episode_seed("calib", task, 0, 0)``)
of each dev task, so calibration needs no simulator; :func:`make_calibration_file` rebuilds it.
``metaworld_calib_all.safetensors`` (``--calib`` for the headline tier) has 2 frames of each of the 50 tasks'
calib episodes (``per_task=2``; the 47 the expert solved).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from qwam_hf.eval.closed_loop.tasks import ALL_TASKS, ASSETS, resolve_tasks, task_embedding

CALIB_FILE = ASSETS / "metaworld_calib_dev.safetensors"


def make_calibration_file(calib_root: str | os.PathLike, path: str | os.PathLike = CALIB_FILE, *,
                          tasks: Iterable[str] | None = None, per_task: int = 8) -> Path:
    """Write ``per_task`` frames of the first episode of each task of a calib-split demo folder."""
    from safetensors.numpy import save_file

    from qwam_hf.eval.closed_loop.data import DemoDataset

    data = DemoDataset(calib_root, tasks, horizon=16)
    images, proprio, task_ids = [], [], []
    for task in data.tasks:
        e = data.episode_task.index(task)
        start, L = int(data.episode_start[e]), int(data.episode_length[e])
        ts = np.unique(np.linspace(0, L - 1, per_task).round().astype(np.int64))
        images.append(data.image[start + ts])
        proprio.append(data.proprio[start + ts])
        task_ids.append(np.full(len(ts), ALL_TASKS.index(task), dtype=np.int32))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({"image": np.concatenate(images), "proprio": np.concatenate(proprio),
               "task_id": np.concatenate(task_ids)}, str(path),
              metadata={"format": "qwam-metaworld-calib", "format_version": "1", "split": "calib",
                        "per_task": str(per_task), "camera": data.camera, "image_size": str(data.image_size)})
    return path


def load_calibration_samples(source: str | os.PathLike | None = None, tasks: Iterable[str] | None = None,
                             ) -> list[dict[str, torch.Tensor]]:
    """Calibration samples (batch size 1, keys image/proprio/instruction) from the bundled file, another file
    written by :func:`make_calibration_file`, or a calib-split demo folder."""
    from safetensors.numpy import load_file

    src = Path(source) if source is not None else CALIB_FILE
    if src.is_dir():
        tmp = src / ".calib_samples.safetensors"
        make_calibration_file(src, tmp, tasks=tasks)
        src = tmp
    if not src.exists():
        raise ValueError(f"Calibration file {src} not found; build it with make_calibration_file(<calib demos>).")
    arr = load_file(str(src))
    want = set(resolve_tasks(list(tasks))) if tasks is not None else None
    out = []
    for img, prop, tid in zip(arr["image"], arr["proprio"], arr["task_id"]):
        task = ALL_TASKS[int(tid)]
        if want is not None and task not in want:
            continue
        out.append({"image": torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0,
                    "proprio": torch.from_numpy(prop)[None].float(),
                    "instruction": torch.from_numpy(task_embedding(task))[None]})
    if not out:
        raise ValueError(f"No calibration samples in {src} for tasks {sorted(want) if want else 'any'}.")
    return out
