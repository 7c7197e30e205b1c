"""build_plan: smoothing, rotated AOG, top-r basis (Eq. 7), expert selection by action mass (Eq. 10)."""
from __future__ import annotations

import warnings
from types import SimpleNamespace

import pytest
import torch

import qwam_hf
from qwam_hf import ops
from qwam_hf.calib import calibrate
from qwam_hf.plan import PLAN_BUILDERS, LayerPlan, build_plan, register_plan_builder, select_experts

wams = pytest.importorskip("qwam_hf.wams")


def _samples(model, n, seed=0):
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    s = int(cfg.image_size)
    return [{"image": torch.rand(1, int(cfg.image_channels), s, s, generator=g),
             "proprio": torch.randn(1, int(cfg.proprio_dim), generator=g),
             "instruction": torch.randn(1, int(cfg.instruction_dim), generator=g)} for _ in range(n)]


def _calibrate(model, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return calibrate(model, None, _samples(model, 2), num_probes=2, progress=False, **kw)


@pytest.fixture(scope="module")
def fastwam():
    model = wams.from_preset("fastwam", "tiny")
    return model, _calibrate(model)


def _cfg(**kw):
    base = dict(method="qwam", rank=8, rank_per_layer={}, alpha=0.5, hadamard_cap=1024, hadamard_cap_per_layer={},
                group_size=32,
                asp_experts="auto", modules_to_not_convert=None, targets=None)
    base.update(kw)
    return SimpleNamespace(**base)


@pytest.mark.parametrize("family,protected", [("fastwam", ["action"]), ("imagewam", ["action"]),
                                              ("lingbot", ["backbone"])])
def test_auto_protects_action_expert_on_mot_and_everything_on_a_shared_backbone(family, protected):
    model = wams.from_preset(family, "tiny")
    plan = build_plan(model, qwam_hf.QWAMConfig(rank=8), _calibrate(model))
    assert plan.selection.protected == protected
    parts = model.qwam_adapter().partition(model)
    for expert, names in parts.items():
        for n in names:
            assert plan[n].protected == (expert in protected)
            assert plan[n].rank == (8 if expert in protected else 0)
            assert (plan[n].basis is not None) == (expert in protected)


def test_basis_is_the_top_r_eigenspace_of_the_rotated_aog(fastwam):
    model, stats = fastwam
    plan = build_plan(model, _cfg(rank=8), stats)
    checked = 0
    for n, p in plan.items():
        if not p.protected:
            continue
        lin = model.get_submodule(n)
        k = lin.in_features
        s = ops.smooth_factors(stats.act_absmax(n), lin.weight, 0.5)
        assert torch.equal(p.smooth, s)
        block = ops.hadamard_block_size(k, 1024)
        assert p.hadamard_block == block and p.rotate
        h = torch.block_diag(*[ops.hadamard_matrix(block)] * (k // block))
        sd = torch.diag(s.double())
        g_rot = h @ sd @ stats.gramian(n) @ sd @ h
        evals, evecs = torch.linalg.eigh(g_rot)
        ref = evecs[:, -8:]
        assert p.basis.shape == (k, 8) and p.basis.dtype == torch.float32
        v = p.basis.double()
        torch.testing.assert_close(v.T @ v, torch.eye(8, dtype=torch.float64), atol=1e-6, rtol=0)
        gap = float(evals[-8] - evals[-9]) / float(evals[-1])
        if gap > 1e-3:  # subspace well defined
            torch.testing.assert_close(v @ v.T, ref @ ref.T, atol=1e-4, rtol=0)
            checked += 1
        torch.testing.assert_close(p.eigenvalues, evals.flip(0).clamp_min(0), rtol=1e-8,
                                   atol=1e-12 * float(evals[-1]))
        assert 0 < p.captured_fraction() <= 1
        assert p.mass == pytest.approx(float(g_rot.trace()), rel=1e-6)  # fp32 products
    assert checked > 5


def test_unprotected_layers_get_smoothing_and_rotation_only(fastwam):
    model, stats = fastwam
    plan = build_plan(model, _cfg(), stats)
    video = [p for p in plan.values() if p.expert == "video"]
    assert video and all(p.rank == 0 and p.basis is None and p.rotate and p.smooth is not None for p in video)
    assert all(p.eigenvalues is None for p in video)


def test_alpha_and_hadamard_cap_are_honoured(fastwam):
    model, stats = fastwam
    n = "action_expert.blocks.0.ffn.2"
    a = build_plan(model, _cfg(alpha=0.3, hadamard_cap=16), stats)[n]
    lin = model.get_submodule(n)
    assert torch.equal(a.smooth, ops.smooth_factors(stats.act_absmax(n), lin.weight, 0.3))
    assert a.hadamard_block == 16


def test_explicit_experts_rank_per_layer_and_none(fastwam):
    model, stats = fastwam
    n = "video_expert.blocks.0.ffn.0"
    plan = build_plan(model, _cfg(asp_experts=["video"], rank_per_layer={n: 4}), stats)
    assert plan.selection.protected == ["video"] and plan.selection.rule == "explicit"
    assert plan[n].rank == 4 and plan[n].basis.shape[1] == 4
    assert all(p.rank == 0 for p in plan.values() if p.expert == "action")
    none = build_plan(model, _cfg(asp_experts=[]), stats)
    assert none.protected() == []
    with pytest.raises(ValueError, match=r"unknown experts \['vision'\]"):
        build_plan(model, _cfg(asp_experts=["vision"]), stats)


def test_hadamard_cap_per_layer_overrides_one_layer(fastwam):
    """A per-layer cap of 1 leaves that layer unrotated (Eq. 3) and its ASP basis in unrotated coordinates;
    the other layers keep the global cap."""
    model, stats = fastwam
    n = "action_expert.blocks.0.ffn.0"
    base = build_plan(model, _cfg(), stats)
    plan = build_plan(model, _cfg(hadamard_cap_per_layer={n: 1}), stats)
    assert base[n].hadamard_block > 1 and plan[n].hadamard_block == 1
    assert all(plan[m].hadamard_block == base[m].hadamard_block for m in plan if m != n)
    _, vecs = stats.eigen(n, plan[n].smooth, 1)
    assert torch.allclose(plan[n].basis, vecs[:, : plan[n].rank].float())


def test_modules_to_not_convert_and_targets_filter(fastwam):
    model, stats = fastwam
    plan = build_plan(model, _cfg(modules_to_not_convert=["video_expert"], targets=None), stats)
    assert plan and all(n.startswith("action_expert.") for n in plan)
    plan = build_plan(model, _cfg(targets=["*.ffn.*"]), stats)
    assert plan and all(".ffn." in n for n in plan)


@pytest.mark.parametrize("kw,match", [
    ({"rank": 10_000}, r"rank 10000 of layer .* must be in \[0, in_features="),
    ({"group_size": 96}, "not divisible by group_size=96"),
    ({"targets": ["nothing.*"]}, "no layer to plan"),
])
def test_bad_configs(fastwam, kw, match):
    model, stats = fastwam
    with pytest.raises(ValueError, match=match):
        build_plan(model, _cfg(**kw), stats)


def test_stats_of_another_model_are_refused(fastwam):
    _, stats = fastwam
    other = wams.from_preset("imagewam", "tiny")
    with pytest.raises(ValueError, match="different model"):
        build_plan(other, _cfg(), stats)
    with pytest.raises(ValueError, match="needs calibration statistics"):
        build_plan(other, _cfg(), None)


def test_trace_only_layers_can_be_planned_unless_protected():
    model = wams.from_preset("fastwam", "tiny")
    stats = _calibrate(model, gramian={"video_expert.*": "trace"})
    plan = build_plan(model, _cfg(), stats)  # auto protects the action expert: fine
    assert plan.selection.protected == ["action"]
    with pytest.raises(ValueError, match="calibrated with gramian='trace'"):
        build_plan(model, _cfg(asp_experts=["video"]), stats)


def test_sketched_layers_and_too_small_sketch():
    model = wams.from_preset("fastwam", "tiny")
    stats = _calibrate(model, gramian="sketch", sketch_rank=16)
    plan = build_plan(model, _cfg(rank=8), stats)
    assert all(p.basis.shape[1] == 8 for p in plan.values() if p.protected)
    with pytest.raises(ValueError, match="resolves only 16 directions"):
        build_plan(model, _cfg(rank=24), stats)


def test_quantize_model_protects_the_selected_experts(fastwam):
    model, stats = fastwam
    from qwam_hf.layer import QWAMLinear

    x = _samples(model, 1, seed=5)[0]
    noise = torch.randn(model.qwam_adapter().noise_shape(x), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = model.qwam_adapter().action_fn(model, x, noise)
    import copy

    q = qwam_hf.quantize_model(copy.deepcopy(model), qwam_hf.QWAMConfig(rank=8), stats)
    layers = {n: m for n, m in q.named_modules() if isinstance(m, QWAMLinear)}
    assert set(layers) == set(stats.names)
    assert all(m.rank == (8 if n.startswith("action_expert.") else 0) for n, m in layers.items())
    with torch.no_grad():
        out = q.qwam_adapter().action_fn(q, x, noise)
    assert torch.isfinite(out).all() and out.shape == ref.shape


def test_registry_dispatch():
    assert "qwam" in PLAN_BUILDERS
    with pytest.raises(ValueError, match="already registered"):
        register_plan_builder("qwam", lambda m, c, s: {})
    with pytest.raises(ValueError, match="no plan builder for method 'mystery'"):
        build_plan(torch.nn.Linear(32, 32), SimpleNamespace(method="mystery"), None)
    seen = []
    register_plan_builder("_test_method", lambda m, c, s: seen.append(1) or {"x": LayerPlan("x", "_test_method")})
    try:
        assert build_plan(None, SimpleNamespace(method="_test_method"), None)["x"].method == "_test_method"
    finally:
        PLAN_BUILDERS.pop("_test_method")


def test_baseline_methods_dispatch_through_the_registry(fastwam):
    model, stats = fastwam
    plan = build_plan(model, qwam_hf.QWAMConfig(method="smooth_rotate"), stats)
    assert plan and all(p.rank == 0 and p.rotate for p in plan.values())


@pytest.mark.parametrize("mass,cost,expected", [
    ({"video": 10.7, "action": 89.3}, {"video": 83.0, "action": 17.0}, ["action"]),   # Fast-WAM (§4.3)
    ({"video": 0.01, "action": 99.99}, {"video": 75.0, "action": 25.0}, ["action"]),   # ImageWAM
    ({"backbone": 1.0}, {"backbone": 5.0}, ["backbone"]),                              # LingBot-VA
    ({"a": 50.0, "b": 50.0}, {"a": 50.0, "b": 50.0}, ["a", "b"]),                      # balanced: both
])
def test_select_experts_by_mass_per_branch_value(mass, cost, expected):
    sel = select_experts(mass, cost, "auto")
    assert sel.protected == expected
    assert sum(sel.mass_share().values()) == pytest.approx(1.0)
    assert "density" in sel.summary()


def test_select_experts_with_zero_mass_is_an_error():
    with pytest.raises(ValueError, match="zero action mass"):
        select_experts({"a": 0.0, "b": 0.0}, {"a": 1.0, "b": 1.0}, "auto")


def test_explicit_target_subset(fastwam):
    model, stats = fastwam
    names = ["action_expert.blocks.0.ffn.2", "video_expert.blocks.0.ffn.0"]
    plan = build_plan(model, _cfg(), stats, targets={n: model.get_submodule(n) for n in names})
    assert list(plan) == names
    with pytest.raises(ValueError, match="no entry for layer"):
        build_plan(model, _cfg(), stats, targets=["action_in"])
