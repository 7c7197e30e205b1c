"""Flow-matching training on demo shards: loss goes down, checkpoints resume bit-identically."""
from __future__ import annotations

import json

import pytest
import torch

from qwam_hf.eval.closed_loop.train import POLICY_FILE, TrainConfig, train
from qwam_hf.wams import load_wam


def _cfg(steps, **kw):
    return TrainConfig(family="fastwam", preset="tiny", steps=steps, batch_size=4, warmup=2, save_every=2,
                       log_every=1, seed=0, **kw)


def _state(path):
    from safetensors.torch import load_file

    return load_file(str(path / "diffusion_pytorch_model.safetensors"))


def test_resume_equals_uninterrupted_run(synthetic_demos, tmp_path):
    straight = train(synthetic_demos, tmp_path / "a", _cfg(4))
    train(synthetic_demos, tmp_path / "b", _cfg(2))  # "interrupted" after 2 steps
    resumed = train(synthetic_demos, tmp_path / "b", _cfg(4))
    assert straight["step"] == resumed["step"] == 4
    a, b = _state(tmp_path / "a" / "final"), _state(tmp_path / "b" / "final")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    info = json.loads((tmp_path / "a" / "final" / POLICY_FILE).read_text())
    assert info["action_dim"] == 4 and info["action_horizon"] == 16 and info["tasks"] == ["push-v3", "reach-v3"]
    model = load_wam(tmp_path / "a" / "final")
    assert type(model).__name__ == "FastWAM" and not model.training


def test_resume_refuses_another_family(synthetic_demos, tmp_path):
    train(synthetic_demos, tmp_path / "r", _cfg(2))
    with pytest.raises(ValueError, match="fastwam/tiny run"):
        train(synthetic_demos, tmp_path / "r", TrainConfig(family="lingbot", preset="tiny", steps=3, batch_size=2))
