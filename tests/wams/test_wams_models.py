"""Reference WAMs: shapes, the inference contract, gradients through all T steps, save/load, bad input."""

import pytest
import torch

import qwam_hf.wams as W
from qwam_hf.ops import hadamard_block_size

FAMILIES = ("fastwam", "imagewam", "lingbot")


@pytest.mark.parametrize("shapes, h, d", [("metaworld", 16, 4), ("robotwin", None, 14)])
@pytest.mark.parametrize("family", FAMILIES)
def test_shapes(family, shapes, h, d, make_sample):
    model = W.from_preset(family, "tiny", shapes=shapes, seed=0)
    h = h or (16 if family == "imagewam" else 32)
    assert (model.action_horizon, model.action_dim) == (h, d)
    sample = make_sample(model, batch_size=3)
    cache = model.encode_conditioning(**sample)
    assert cache["batch_size"] == 3
    noise = torch.randn(model.qwam_adapter().noise_shape(sample))
    actions = model.generate_actions(cache, noise, num_inference_steps=4)
    assert actions.shape == (3, h, d) and torch.isfinite(actions).all()
    batch = W.synthetic_batch(model, 3, torch.Generator().manual_seed(0))
    loss = model.training_loss(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    parts = model.training_loss(batch, return_dict=True)
    assert set(parts) == {"loss", "loss_video", "loss_action"}


@pytest.mark.parametrize("family", FAMILIES)
def test_instruction_tokens_and_determinism(family, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    sample, noise = make_sample(model), make_noise(model)
    a1 = model.action_fn(sample, noise)
    a2 = W.default_action_fn(model, sample, noise)
    assert torch.equal(a1, a2)  # deterministic (LingBot's video noise comes from a seeded generator)
    tokens = dict(sample, instruction=sample["instruction"][:, None, :])
    assert torch.equal(model.action_fn(tokens, noise), a1)  # (B, E) == (B, 1, E)
    assert not torch.allclose(model.action_fn(sample, make_noise(model, seed=7)), a1)
    assert not torch.allclose(
        model.generate_actions(model.encode_conditioning(**sample), noise, num_inference_steps=2), a1
    )


@pytest.mark.parametrize("family", FAMILIES)
def test_cache_is_reusable_and_untouched(family, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    cache = model.encode_conditioning(**make_sample(model))
    snapshot = {
        k: [t.clone() for t in v] if isinstance(v, tuple) else v.clone()
        for k, v in cache.items()
        if isinstance(v, (tuple, torch.Tensor))
    }
    a1 = model.generate_actions(cache, make_noise(model))
    a2 = model.generate_actions(cache, make_noise(model))
    assert torch.equal(a1, a2)
    for k, v in snapshot.items():
        now = cache[k]
        assert all(torch.equal(x, y) for x, y in zip(now, v)) if isinstance(v, list) else torch.equal(now, v)


def _dead_targets(family, model):
    """Linears whose output cannot reach the actions: the post-attention part of the video expert's last
    layer in a MoT (only its K/V are read by the action expert), exactly as upstream's prefill."""
    if family == "fastwam":
        last = len(model.video_expert.blocks) - 1
        roles = ["self_attn.q", "self_attn.o"] + [f"cross_attn.{r}" for r in "qkvo"] + ["ffn.0", "ffn.2"]
        return {f"video_expert.blocks.{last}.{r}" for r in roles}
    if family == "imagewam":
        return {f"video_expert.single_blocks.{len(model.video_expert.single_blocks) - 1}.linear2"}
    return set()


@pytest.mark.parametrize("family", FAMILIES)
def test_gradient_reaches_every_target_at_every_step(family, make_tiny, make_sample, make_noise):
    """One backward pass of <a, u> gives J^T u at every target and every call (paper Eq. 6, App. A.4):
    each linear's input is cloned so q/k/v sharing one input get their own gradient."""
    model = make_tiny(family)
    steps = 3
    targets = model.qwam_adapter().resolve(model)
    calls = {n: [] for n in targets}
    phase = ["encode"]

    def pre_hook(name):
        def hook(mod, args):
            x = args[0].clone()
            rec = {"phase": phase[0], "grad": 0.0}
            calls[name].append(rec)
            x.register_hook(lambda g: rec.__setitem__("grad", float(g.abs().sum())))
            return (x,) + tuple(args[1:])

        return hook

    handles = [lin.register_forward_pre_hook(pre_hook(n)) for n, lin in targets.items()]
    try:
        sample, noise = make_sample(model), make_noise(model)
        cache = model.encode_conditioning(**sample)
        phase[0] = "generate"
        a = model.generate_actions(cache, noise, num_inference_steps=steps)
        (a * torch.randn_like(a)).sum().backward()
    finally:
        for h in handles:
            h.remove()
    dead = _dead_targets(family, model)
    action_side = {n for n in targets if family == "lingbot" or n.startswith("action_expert.")}
    for name, recs in calls.items():
        gen = [r["grad"] for r in recs if r["phase"] == "generate"]
        if name in action_side:
            assert len(gen) == steps, f"{name} ran {len(gen)} times in {steps} denoising steps"
            assert all(g > 0 for g in gen), f"{name}: no gradient at some step: {gen}"
        else:
            assert gen == [] and len(recs) == 1, f"{name} should run once, in the cached prefill"
        if name in dead:
            assert all(r["grad"] == 0 for r in recs), name
        else:
            assert any(r["grad"] > 0 for r in recs), f"{name} receives no gradient from the actions"


@pytest.mark.parametrize("family", FAMILIES)
def test_differentiable_wrt_noise_and_observation(family, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    sample = {k: v.requires_grad_(True) for k, v in make_sample(model).items()}
    noise = make_noise(model).requires_grad_(True)
    a = model.action_fn(sample, noise)
    a.sum().backward()
    for name, t in [("noise", noise)] + list(sample.items()):
        assert t.grad is not None and t.grad.abs().sum() > 0, name


@pytest.mark.parametrize("family", FAMILIES)
def test_save_pretrained_from_pretrained_bit_identical(family, tmp_path, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    model.save_pretrained(tmp_path / family)
    assert (tmp_path / family / "diffusion_pytorch_model.safetensors").is_file()
    loaded = W.load_wam(tmp_path / family)
    assert type(loaded) is type(model)
    public = lambda cfg: {k: v for k, v in dict(cfg).items() if not k.startswith("_")}  # noqa: E731
    assert public(loaded.config) == public(model.config)
    sd0, sd1 = model.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys() and all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    sample, noise = make_sample(model), make_noise(model)
    with torch.no_grad():
        assert torch.equal(model.action_fn(sample, noise), loaded.action_fn(sample, noise))
        batch = W.synthetic_batch(model, 2, torch.Generator().manual_seed(0))
        torch.manual_seed(3)
        l0 = model.training_loss(batch)
        torch.manual_seed(3)
        assert torch.equal(l0, loaded.training_loss(batch))


@pytest.mark.parametrize("preset", ["tiny", "small", "full"])
@pytest.mark.parametrize("family", FAMILIES)
def test_targets_are_quantizable(family, preset):
    """Every target's d_in is a multiple of 32 with a power-of-two Hadamard block >= 32 (Eq. 2/3)."""
    model = W.from_preset(family, preset, device="meta")
    adapter = model.qwam_adapter()
    targets = adapter.resolve(model)
    parts = adapter.partition(model)
    assert sum(len(v) for v in parts.values()) == len(targets)
    assert set(parts) == ({"backbone"} if family == "lingbot" else {"video", "action"})
    for name, lin in targets.items():
        assert lin.in_features % 32 == 0, name
        assert hadamard_block_size(lin.in_features) >= 32, name
    n = {"fastwam": 80, "imagewam": 32, "lingbot": 40}
    if preset == "tiny":
        assert len(targets) == n[family]


@pytest.mark.parametrize("family, lo, hi", [("fastwam", 2e6, 6e6), ("imagewam", 2e6, 6e6), ("lingbot", 2e6, 6e6)])
def test_tiny_is_few_million_and_runs(family, lo, hi, make_sample, make_noise):
    model = W.from_preset(family, "tiny", seed=0)
    assert lo < sum(p.numel() for p in model.parameters()) < hi
    sample, noise = make_sample(model), make_noise(model)
    assert torch.isfinite(model.action_fn(sample, noise)).all()
    model.training_loss(W.synthetic_batch(model, 4, torch.Generator().manual_seed(0))).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("family", FAMILIES)
def test_small_is_about_20M(family):
    model = W.from_preset(family, "small", device="meta")
    assert 15e6 < sum(p.numel() for p in model.parameters()) < 25e6


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize(
    "key, bad, exc, msg",
    [
        (
            "image",
            torch.rand(2, 3, 32, 32),
            ValueError,
            r"input 'image' has shape \(2, 3, 32, 32\), expected \(\*, 3, 64, 64\)",
        ),
        ("image", torch.rand(2, 64, 64), ValueError, "input 'image'"),
        ("image", torch.zeros(2, 3, 64, 64, dtype=torch.uint8), TypeError, "'image' must be a floating-point"),
        ("proprio", torch.randn(2, 38), ValueError, r"input 'proprio' has shape \(2, 38\), expected \(2, 39\)"),
        ("proprio", torch.randn(3, 39), ValueError, "input 'proprio'"),
        ("instruction", torch.randn(2, 100), ValueError, r"input 'instruction' has shape \(2, 1, 100\)"),
        ("instruction", [0.0] * 384, TypeError, "'instruction' must be a torch.Tensor"),
    ],
)
def test_bad_observation(family, key, bad, exc, msg, make_tiny, make_sample):
    model = make_tiny(family)
    sample = make_sample(model)
    sample[key] = bad
    with pytest.raises(exc, match=msg):
        model.encode_conditioning(**sample)


@pytest.mark.parametrize("family", FAMILIES)
def test_bad_noise_cache_and_batch(family, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    cache = model.encode_conditioning(**make_sample(model))
    with pytest.raises(ValueError, match=r"input 'noise' has shape \(2, 16, 3\)"):
        model.generate_actions(cache, torch.randn(2, 16, 3))
    with pytest.raises(ValueError, match="input 'noise'"):
        model.generate_actions(cache, torch.randn(5, 16, 4))
    with pytest.raises(TypeError, match="cache returned by this model's encode_conditioning"):
        model.generate_actions({"k": 1}, make_noise(model))
    with pytest.raises(ValueError, match="num_inference_steps must be >= 1"):
        model.generate_actions(cache, make_noise(model), num_inference_steps=-1)
    batch = W.synthetic_batch(model, 2)
    with pytest.raises(ValueError, match=r"missing \['future_image'\]"):
        model.training_loss({k: v for k, v in batch.items() if k != "future_image"})
    with pytest.raises(ValueError, match="input 'actions'"):
        model.training_loss(dict(batch, actions=batch["actions"][:, :5]))
    with pytest.raises(TypeError, match="training_loss expects a dict"):
        model.training_loss([batch])


@pytest.mark.parametrize(
    "family, overrides, exc, msg",
    [
        ("fastwam", dict(num_heads=5), ValueError, "the heads do not divide it"),
        ("lingbot", dict(num_heads=4), ValueError, r"4 \* 32 = 128 must equal the attention width 192"),
        ("imagewam", dict(attention_head_dim=33, num_heads=6), ValueError, "must be even"),
        ("fastwam", dict(ffn_dim=700), ValueError, "ffn_dim=700 must be a positive multiple of 32"),
        ("fastwam", dict(action_hidden_dim=48), ValueError, "action_hidden_dim=48 must be a positive multiple of 32"),
        ("lingbot", dict(hidden_dim=200, num_heads=5, attention_head_dim=40), ValueError, "hidden_dim=200 must be"),
        ("imagewam", dict(mlp_ratio=2.9), ValueError, r"hidden_dim \* mlp_ratio=557"),
        (
            "fastwam",
            dict(action_num_layers=3),
            ValueError,
            "mismatched expert depths.*num_layers=4.*action_num_layers=3",
        ),
        ("imagewam", dict(action_num_single_layers=1), ValueError, "mismatched expert depths"),
        ("fastwam", dict(patch_size=12), ValueError, "divisible by patch_size"),
        ("lingbot", dict(num_video_steps=0), ValueError, "num_video_steps=0 must be a positive integer"),
        ("fastwam", dict(hidden_size=3), TypeError, r"no config field\(s\) \['hidden_size'\]"),
    ],
)
def test_config_validation(family, overrides, exc, msg):
    with pytest.raises(exc, match=msg):
        W.from_preset(family, "tiny", **overrides)


@pytest.mark.parametrize(
    "args, msg", [(("wan", "tiny"), "unknown WAM family 'wan'"), (("fastwam", "huge"), "unknown preset 'huge'")]
)
def test_unknown_family_or_preset(args, msg):
    with pytest.raises(ValueError, match=msg):
        W.from_preset(*args)


@pytest.mark.parametrize("family", FAMILIES)
def test_cached_inference_equals_training_graph(family, make_tiny, make_sample):
    """The action velocity from the KV cache equals the action part of the joint training pass
    (the block mask keeps actions from seeing the noisy target frame in the MoTs; for LingBot the
    joint pass is given the generated frame at sigma = 0, exactly what the cache holds)."""
    model = make_tiny(family).double()
    sample = {k: v.double() for k, v in make_sample(model).items()}
    cache = model.encode_conditioning(**sample)
    b, cfg = 2, model.config
    n = (int(cfg.image_size) // int(cfg.patch_size)) ** 2
    pd = int(cfg.image_channels) * int(cfg.patch_size) ** 2
    a = torch.randn(b, int(cfg.action_horizon), int(cfg.action_dim), dtype=torch.float64)
    sig_a = torch.tensor([0.7, 0.2], dtype=torch.float64)
    if family == "lingbot":
        video, sig_v = cache["video"], torch.zeros(b, dtype=torch.float64)
    else:
        video, sig_v = torch.randn(b, n, pd, dtype=torch.float64), torch.tensor([0.5, 0.9], dtype=torch.float64)
    obs = (sample["image"], sample["proprio"], sample["instruction"][:, None])
    _, joint = model.joint_forward(*obs, video, sig_v, a, sig_a)
    cached = model.action_velocity(a, sig_a, cache)
    torch.testing.assert_close(cached, joint, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("family", FAMILIES)
def test_no_shared_submodules_no_buffers(family, make_tiny):
    """One name per module (safetensors refuses shared tensors) and no derived buffers in the checkpoint."""
    model = make_tiny(family)
    assert len(list(model.named_modules(remove_duplicate=False))) == len(list(model.named_modules()))
    assert list(model.buffers()) == []


@pytest.mark.parametrize("family", FAMILIES)
def test_bf16(family, make_tiny, make_sample, make_noise):
    model = make_tiny(family)
    sample, noise = make_sample(model), make_noise(model)
    with torch.no_grad():
        ref = model.action_fn(sample, noise)
        out = model.to(torch.bfloat16).action_fn(sample, noise)
    assert out.dtype == torch.bfloat16
    assert float((out.float() - ref).norm() / ref.norm()) < 0.05


@pytest.mark.parametrize("family", FAMILIES)
def test_adapter_pickles_without_the_model(family, make_tiny, make_sample):
    import pickle

    model = make_tiny(family)
    adapter = model.qwam_adapter()
    blob = pickle.dumps(adapter)
    assert len(blob) < 4096  # the adapter does not drag the weights along to worker processes
    again = pickle.loads(blob)
    assert again.noise_shape(make_sample(model, batch_size=5)) == (5, model.action_horizon, model.action_dim)
    assert list(again.resolve(model)) == list(adapter.resolve(model))
    steps = W.default_action_fn(model, make_sample(model), torch.randn(2, 16, 4), num_inference_steps=2)
    assert steps.shape == (2, 16, 4)


def test_load_wam_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a saved WAM folder"):
        W.load_wam(tmp_path)
    (tmp_path / "config.json").write_text('{"_class_name": "UNet2DModel"}')
    with pytest.raises(ValueError, match="_class_name='UNet2DModel'"):
        W.load_wam(tmp_path)
