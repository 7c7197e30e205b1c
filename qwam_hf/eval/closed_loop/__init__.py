"""Closed-loop benchmark of World Action Models on Meta-World v3 (see docs/benchmark.md).

``evaluate(model, tasks, episodes_per_task, condition, seed, workers) -> results`` runs any model with the
WAM inference contract (float or quantized) in the simulator; ``MetaWorldEnv`` is the environment wrapper,
``collect_demos`` / ``DemoDataset`` the demonstrations, ``train`` the flow-matching trainer and
``write_results`` the Table 1 writer. The simulator (``pip install qwam_hf[sim]``) is imported only when an
environment is built. Submodules load lazily.
"""
from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "evaluate": "qwam_hf.eval.closed_loop.rollout",
    "RolloutConfig": "qwam_hf.eval.closed_loop.rollout",
    "check_policy": "qwam_hf.eval.closed_loop.rollout",
    "check_rollout_device": "qwam_hf.eval.closed_loop.rollout",
    "MetaWorldEnv": "qwam_hf.eval.closed_loop.env",
    "RandomizationConfig": "qwam_hf.eval.closed_loop.env",
    "collect_demos": "qwam_hf.eval.closed_loop.demos",
    "load_shard": "qwam_hf.eval.closed_loop.demos",
    "DemoDataset": "qwam_hf.eval.closed_loop.data",
    "TrainConfig": "qwam_hf.eval.closed_loop.train",
    "train": "qwam_hf.eval.closed_loop.train",
    "load_wam": "qwam_hf.wams",
    "load_calibration_samples": "qwam_hf.eval.closed_loop.calib_data",
    "wilson_interval": "qwam_hf.eval.closed_loop.stats",
    "write_results": "qwam_hf.eval.closed_loop.results",
    "paired_comparison": "qwam_hf.eval.closed_loop.results",
    "episode_seed": "qwam_hf.eval.closed_loop.seeds",
    "resolve_tasks": "qwam_hf.eval.closed_loop.tasks",
    "task_embedding": "qwam_hf.eval.closed_loop.tasks",
    "DEV_TASKS": "qwam_hf.eval.closed_loop.tasks",
    "ALL_TASKS": "qwam_hf.eval.closed_loop.tasks",
    "sim_available": "qwam_hf.eval.closed_loop._sim",
    "add_arguments": "qwam_hf.eval.closed_loop.benchmark",
    "run": "qwam_hf.eval.closed_loop.benchmark",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'qwam_hf.eval.closed_loop' has no attribute {name!r}")
