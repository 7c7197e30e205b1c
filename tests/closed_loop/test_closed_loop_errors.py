"""Errors a user can hit before any rollout: missing simulator, bad model, bad arguments (no simulator needed)."""
from __future__ import annotations

import pytest
import torch


def test_missing_simulator_message(monkeypatch):
    import importlib.util

    from qwam_hf.eval.closed_loop import _sim

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "metaworld" else real(name, *a))
    with pytest.raises(ImportError, match=r"pip install qwam_hf\[sim\]"):
        _sim.require_sim()


def test_sim_available_is_cheap_and_boolean():
    from qwam_hf.eval.closed_loop._sim import sim_available

    assert isinstance(sim_available(), bool)


class _NoContract:
    config = {"action_dim": 4}


def _tiny(**kw):
    from qwam_hf.wams import from_preset

    return from_preset("fastwam", "tiny", seed=0, **kw).eval()


def test_model_without_contract_is_refused():
    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, check_policy

    with pytest.raises(TypeError, match="encode_conditioning"):
        check_policy(_NoContract(), RolloutConfig())


@pytest.mark.parametrize("field,value,match", [
    ("action_dim", 7, "action_dim=7"), ("proprio_dim", 14, "proprio_dim=14"), ("image_size", 32, "image_size=32"),
])
def test_suite_mismatch_is_refused_before_rollouts(field, value, match):
    from qwam_hf.eval.closed_loop.rollout import evaluate

    kw = {field: value}
    if field == "image_size":
        kw["patch_size"] = 16
    with pytest.raises(ValueError, match=match):
        evaluate(_tiny(**kw), "reach", 1, "clean", 0, 1, progress=False)


@pytest.mark.parametrize("kwargs,match", [
    ({"condition": "night"}, "condition"), ({"episodes_per_task": 0}, "episodes_per_task"),
    ({"workers": 0}, "workers"), ({"tasks": "reach-v7"}, "Unknown Meta-World task"),
])
def test_bad_evaluate_arguments(kwargs, match):
    from qwam_hf.eval.closed_loop.rollout import evaluate

    args = {"tasks": "reach", "episodes_per_task": 1, "condition": "clean", "seed": 0, "workers": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        evaluate(_tiny(), progress=False, **args)


def test_execute_steps_beyond_horizon():
    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, check_policy

    with pytest.raises(ValueError, match="execute_steps"):
        check_policy(_tiny(), RolloutConfig(execute_steps=17))


def test_bad_rollout_device_or_kernel_preference_is_refused():
    import torch

    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, check_rollout_device

    check_rollout_device(RolloutConfig(device="cpu", kernel_preference="reference"))
    with pytest.raises(ValueError, match="kernel_preference='fastest' is not one of"):
        check_rollout_device(RolloutConfig(kernel_preference="fastest"))
    with pytest.raises(ValueError, match="is not a torch device"):
        check_rollout_device(RolloutConfig(device="gpu0"))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA GPU"):
            check_rollout_device(RolloutConfig(device="cuda"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without a GPU")
def test_benchmark_refuses_a_calib_device_that_is_not_there(tmp_path):
    """No simulator needed: the benchmark refuses before any rollout starts."""
    import argparse

    from qwam_hf.eval.closed_loop.benchmark import add_arguments, run
    from qwam_hf.wams import from_preset

    from_preset("fastwam", "tiny", seed=0).save_pretrained(tmp_path / "m")
    args = add_arguments(argparse.ArgumentParser()).parse_args(
        ["--model", str(tmp_path / "m"), "--tasks", "reach", "--episodes", "1", "--methods", "bf16,qwam",
         "--conditions", "clean", "--workers", "1", "--max-steps", "4", "--out", str(tmp_path / "res"), "--name", "x",
         "--calib-device", "cuda"])
    with pytest.raises(ValueError, match="--calib-device cuda: no CUDA device"):
        run(args)
    assert not (tmp_path / "res").exists()  # refused before any rollout, even the float cell
