"""The trained tiny checkpoints shipped in ``qwam_hf/assets``: one per reference-WAM family, each the model behind its
published Meta-World table (``benchmarks/results/metaworld_<family>_tiny_dev50*.md``)."""
from __future__ import annotations

import json

import pytest
from safetensors import safe_open

from qwam_hf.eval.closed_loop._sim import sim_available
from qwam_hf.eval.closed_loop.tasks import ASSETS, DEV_TASKS

BUNDLED = {"fastwam": "fastwam_tiny_metaworld", "imagewam": "imagewam_tiny_metaworld", "lingbot": "lingbot_tiny_metaworld"}


@pytest.mark.parametrize("family", sorted(BUNDLED))
def test_bundled_checkpoint_loads_with_its_contract(family):
    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, check_policy
    from qwam_hf.wams import load_wam
    from qwam_hf.wams.adapter import get_adapter

    folder = ASSETS / BUNDLED[family]
    meta = json.loads((folder / "closed_loop.json").read_text())
    assert meta["benchmark"] == "metaworld-v3" and meta["action_dim"] == 4 and meta["image_size"] == 64
    assert set(DEV_TASKS) <= set(meta["tasks"])  # trained on the development tier (two also on peg-insert-side)
    # stored in bf16 (a few MB): the table's "float" rows compute in fp32 from these weights
    with safe_open(str(folder / "diffusion_pytorch_model.safetensors"), "pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()} == {"BF16"}
    model = load_wam(folder)
    assert type(model).__module__.split(".")[2] == family
    dims = check_policy(model.eval(), RolloutConfig())
    assert dims["action_dim"] == 4
    assert len(get_adapter(model).resolve(model)) > 0  # the quantizable layers the benchmark's methods swap


@pytest.mark.skipif(not sim_available(), reason="needs the Meta-World simulator: pip install qwam_hf[sim]")
@pytest.mark.parametrize("family", sorted(BUNDLED))
def test_bundled_checkpoint_solves_an_easy_task(family):
    """drawer-open succeeded in every published float episode of all three; an untrained model never opens it."""
    from qwam_hf.eval.closed_loop.rollout import RolloutConfig, evaluate
    from qwam_hf.wams import load_wam

    model = load_wam(ASSETS / BUNDLED[family]).float().eval()
    res = evaluate(model, "drawer-open", 2, "clean", seed=0, workers=1,
                   rollout=RolloutConfig(execute_steps=8, max_episode_steps=150), progress=False)
    assert [e["success"] for e in res["episodes"]] == [True, True]
