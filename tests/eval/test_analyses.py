"""The analyses of qwam_hf.eval.analyses on toy models with known answers."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from qwam_hf import ops
from qwam_hf.calib import AOGStats
from qwam_hf.eval import analyses as A
from qwam_hf.hf.config import QWAMConfig
from qwam_hf.wams.adapter import WAMAdapter, register_adapter, unregister_adapter

H = 5  # action tokens per input


class Block(nn.Module):
    def __init__(self):
        super().__init__()
        self.q = nn.Linear(64, 64)
        self.o = nn.Linear(64, 32, bias=False)


class Linear1(nn.Module):
    """action = o(q(x)) per token: linear in the input of every layer, so Eq. 4 is exact."""

    def __init__(self, blocks: int = 1):
        super().__init__()
        self.blocks = nn.ModuleList([Block() for _ in range(blocks)])

    def forward(self, x):
        b = self.blocks[0]
        return b.o(b.q(x))


def _action(model, sample, noise):
    return model(sample["obs"]) + 0.0 * noise


ADAPTER = WAMAdapter(targets=["blocks.*.q", "blocks.*.o"], experts={"first": ["blocks.0.*"], "rest": ["blocks.1.*"]},
                     action_fn=_action, noise_shape=lambda s: (s["obs"].shape[0], H, 32))


@pytest.fixture()
def lin():
    torch.manual_seed(0)
    register_adapter(Linear1, ADAPTER)
    model = Linear1(blocks=2).eval()
    yield model
    unregister_adapter(Linear1)


def _samples(n=3, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [{"obs": torch.randn(b, H, 64, generator=g) * (1 + 4 * (torch.arange(64) == 5))} for _ in range(n)]


def _exact_stats(model: Linear1, samples, extra: dict | None = None) -> AOGStats:
    """The exact AOG of this linear model: per input, G_q = h·(W_o W_q)ᵀ(W_o W_q), G_o = h·W_oᵀW_o."""
    b = model.blocks[0]
    wo, wq = b.o.weight.double(), b.q.weight.double()
    xs = torch.cat([s["obs"].reshape(-1, 64) for s in samples])
    hq = b.q(xs).detach()
    layers = {
        "blocks.0.q": {"gramian": H * (wo @ wq).T @ (wo @ wq), "absmax": xs.abs().amax(0)},
        "blocks.0.o": {"gramian": H * wo.T @ wo, "absmax": hq.abs().amax(0)},
    }
    for name in ("blocks.1.q", "blocks.1.o"):  # never called: zero mass
        k = model.get_submodule(name).in_features
        layers[name] = {"gramian": torch.zeros(k, k, dtype=torch.float64), "absmax": torch.ones(k)}
    layers.update(extra or {})
    for f in layers.values():
        f["diag"] = f["gramian"].diagonal().clone()
    targets = [{"name": n, "in_features": f["diag"].numel(), "gramian": "dense"} for n, f in layers.items()]
    return AOGStats(layers, {"targets": targets})


# ------------------------------------------------------------------------------------------ correlation
def test_pearson_spearman_known_values():
    x = [1.0, 2.0, 3.0, 4.0]
    assert A.pearson(x, [2 * v + 1 for v in x]) == pytest.approx(1.0)
    assert A.pearson(x, [-v for v in x]) == pytest.approx(-1.0)
    assert math.isnan(A.pearson(x, [1.0] * 4))
    assert A.spearman(x, [v ** 3 for v in x]) == pytest.approx(1.0)
    assert A.spearman([1, 2, 2, 3], [1, 2, 2, 3]) == pytest.approx(1.0)
    assert A.pearson([1, 0, 0], [0, 1, 0]) == pytest.approx(-0.5)


# ------------------------------------------------------------------------------------------ subspaces
def test_subspace_overlap_known_values():
    eye = torch.eye(8, dtype=torch.float64)
    assert A.subspace_overlap(eye[:, :3], eye[:, :3]) == pytest.approx(1.0)
    assert A.subspace_overlap(eye[:, :3], eye[:, 3:6]) == pytest.approx(0.0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    assert A.subspace_overlap(eye[:, :3], eye[:, :3] @ q) == pytest.approx(1.0)  # same span, other basis
    half = torch.zeros(8, 1, dtype=torch.float64)
    half[0] = half[4] = 1 / math.sqrt(2)
    assert A.subspace_overlap(eye[:, :1], half) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="same shape"):
        A.subspace_overlap(eye[:, :3], eye[:, :2])


def test_random_subspace_overlap_is_r_over_d():
    assert A.random_subspace_overlap(64, 4, seed=0, trials=64) == pytest.approx(4 / 64, rel=0.15)


def test_rotated_residual_is_eq2_in_float64():
    x = torch.randn(7, 64)
    s = torch.rand(64) + 0.5
    xt, d = A.rotated_residual(x, s, 32)
    ref = ops.block_hadamard(x.double() / s.double(), 32)
    torch.testing.assert_close(xt, ref)
    g = ref.reshape(7, 2, 32)
    sc = g.abs().amax(-1, keepdim=True) / 7
    torch.testing.assert_close(d, ((torch.round(g / sc).clamp(-8, 7) * sc) - g).reshape(7, 64))


# ------------------------------------------------------------------------------------------ Fig. 3a
def test_single_layer_aog_prediction_is_exact_on_a_linear_model(lin):
    """With an exact AOG of a linear model, the AOG prediction equals the activation-only damage exactly."""
    samples = _samples()
    stats = _exact_stats(lin, samples)
    res = A.single_layer_study(lin, samples, stats, QWAMConfig(), names=["blocks.0.q", "blocks.0.o"], max_rows=None)
    for row in res["layers"]:
        assert row["aog_nrmse"] == pytest.approx(row["damage_a4"], rel=1e-4), row["name"]
        assert row["damage"] > 0 and row["local"] > 0 and row["expert"] == "first"
    assert {"pearson_aog", "pearson_local", "spearman_aog"} <= set(res)
    assert isinstance(lin.blocks[0].q, nn.Linear) and type(lin.blocks[0].q) is nn.Linear  # restored


def test_rotation_choice_study_pairs_the_two_single_layer_studies(lin):
    """Each layer's damage with and without the rotation is single_layer_study's at cap 1024 and at cap 1; an
    input outlier that smoothing only halves (in log scale) is what the rotation is for, so there it must help."""
    g = torch.Generator().manual_seed(1)
    samples = [{"obs": torch.randn(2, H, 64, generator=g) * (1 + 99 * (torch.arange(64) == 5))} for _ in range(3)]
    stats = _exact_stats(lin, samples)
    names = ["blocks.0.q", "blocks.0.o"]
    res = A.rotation_choice_study(lin, samples, stats, QWAMConfig(), names=names, max_rows=None)
    kw = dict(names=names, max_rows=None, activation_only=False)
    rot = A.single_layer_study(lin, samples, stats, QWAMConfig(), **kw)["layers"]
    flat = A.single_layer_study(lin, samples, stats, QWAMConfig(hadamard_cap=1), **kw)["layers"]
    for row, a, b in zip(res["layers"], rot, flat):
        assert row["damage_rotate"] == pytest.approx(a["damage"]) and row["damage_smooth"] == pytest.approx(b["damage"])
        assert row["aog_rotate"] == pytest.approx(a["aog"]) and row["aog_smooth"] == pytest.approx(b["aog"])
        assert row["block"] == 64 and row["rotation_hurts"] == (a["damage"] > b["damage"])
    q = res["layers"][0]
    assert q["damage_rotate"] < q["damage_smooth"] and q["aog_rotate"] < q["aog_smooth"]
    assert res["layers_compared"] == 2 and res["experts"]["first"]["layers"] == 2
    assert res["rotation_hurts"] == sum(r["rotation_hurts"] for r in res["layers"])
    assert type(lin.blocks[0].q) is nn.Linear  # restored
    with pytest.raises(ValueError, match="hadamard_cap must be > 1"):
        A.rotation_choice_study(lin, samples, stats, QWAMConfig(hadamard_cap=1), names=names)


def test_capture_inputs_names_a_layer_never_called(lin):
    with pytest.raises(ValueError, match="blocks.1.q"):
        A.capture_inputs(lin, _samples(1), [torch.zeros(2, H, 32)], ["blocks.1.q"])


# ------------------------------------------------------------------------------------------ Fig. 3b / 3c / 8
def test_spectra_mass_and_map(lin):
    samples = _samples()
    stats = _exact_stats(lin, samples)
    cfg = QWAMConfig(rank=4)
    sp = A.aog_spectra(lin, stats, ["blocks.0.q"], cfg, k=16)["blocks.0.q"]
    ev = torch.tensor(sp["eigenvalues"])
    assert len(ev) == 16 and bool((ev[:-1] >= ev[1:]).all()) and sp["normalized"][0] == pytest.approx(1.0)
    s, block = A.layer_transforms("blocks.0.q", lin.blocks[0].q, stats, cfg)
    full = torch.linalg.eigvalsh(stats.rotated_gramian("blocks.0.q", s, block)).flip(0)
    assert sp["captured"] == pytest.approx(float(full[:4].sum() / full.sum()), rel=1e-9)
    mass = A.expert_mass(lin, stats, cfg)
    m_q = float((s.double() ** 2 * stats.diag("blocks.0.q")).sum())
    s_o, _ = A.layer_transforms("blocks.0.o", lin.blocks[0].o, stats, cfg)
    m_o = float((s_o.double() ** 2 * stats.diag("blocks.0.o")).sum())
    assert mass["first"]["mass"] == pytest.approx(m_q + m_o, rel=1e-9)
    assert mass["first"]["mass_share"] == pytest.approx(1.0) and mass["rest"]["mass_share"] == 0.0
    assert mass["first"]["param_share"] == pytest.approx(0.5)
    mp = A.layer_mass_map(lin, stats, cfg)
    grid = mp["experts"]["first"]["grid"]
    assert set(grid) == {"blocks:q", "blocks:o"} and grid["blocks:q"][0] == pytest.approx(m_q / (m_q + m_o))
    assert mp["experts"]["first"]["type_share"]["blocks:o"] == pytest.approx(m_o / (m_q + m_o))
    assert sorted(mp["zero_mass_layers"]) == ["blocks.1.o", "blocks.1.q"]


# ------------------------------------------------------------------------------------------ App. A.5
def test_isotropy_check_known_answer(lin):
    """If G̃ is the projector onto span(V), span(V) carries all of the damage; a random subspace ~r/d of it."""
    samples = _samples(n=4, b=4)
    cfg = QWAMConfig(rank=4)
    stats0 = _exact_stats(lin, samples)
    s, block = A.layer_transforms("blocks.0.q", lin.blocks[0].q, stats0, cfg)
    g = torch.Generator().manual_seed(99)
    v, _ = torch.linalg.qr(torch.randn(64, 4, generator=g, dtype=torch.float64))
    # G̃ = V Vᵀ  <=>  G = diag(s)⁻¹ H V Vᵀ H diag(s)⁻¹ (H symmetric, orthonormal, block-diagonal)
    hv = ops.block_hadamard(v.T.contiguous(), block).T
    gram = (hv / s.double()[:, None]) @ (hv / s.double()[:, None]).T
    stats = _exact_stats(lin, samples, {"blocks.0.q": {"gramian": gram, "absmax": stats0.act_absmax("blocks.0.q")}})
    torch.testing.assert_close(stats.rotated_gramian("blocks.0.q", s, block), v @ v.T, atol=1e-10, rtol=0)
    res = A.isotropy_check(lin, samples, stats, ["blocks.0.q"], cfg, max_rows=None)
    row = res["layers"][0]
    assert row["r_over_d"] == pytest.approx(4 / 64)
    assert row["damage_share_V"] == pytest.approx(1.0, abs=1e-9)
    assert row["norm_share_V"] == pytest.approx(4 / 64, rel=0.5)  # isotropic residual: about r/d
    assert row["damage_share_R"] < 0.3
    assert 0.0 < row["range_shrink_V"] <= 1.0 + 1e-9 and 0.0 < row["range_shrink_R"] <= 1.0 + 1e-9
    assert res["median"]["damage_share_V"] == pytest.approx(1.0, abs=1e-9)


def test_calibration_overlap_same_stats_is_one(lin):
    samples = _samples()
    stats = _exact_stats(lin, samples)
    ov = A.calibration_overlap(lin, [stats, stats], ["blocks.0.q", "blocks.0.o"], QWAMConfig(rank=4))
    assert ov["mean_overlap"] == pytest.approx(1.0, abs=1e-9) and len(ov["pairs"]) == 1
    assert ov["chance_r_over_d"] == pytest.approx(4 / 64)


# ------------------------------------------------------------------------------------------ error sources
@pytest.mark.parametrize("with_basis", [False, True])
def test_simulated_linear_matches_float_and_qwam_linear(with_basis):
    from qwam_hf.layer import QWAMLinear
    from qwam_hf.plan.baselines import layer_plan

    torch.manual_seed(0)
    lin = nn.Linear(64, 48)
    s = torch.rand(64) + 0.5
    basis = torch.linalg.qr(torch.randn(64, 4))[0] if with_basis else None
    plan = layer_plan("l", "qwam", in_features=64, smooth=s, basis=basis)
    x = torch.randn(9, 64)
    off = A.SimulatedLinear(lin, plan, quantize_activations=False, quantize_weights=False)
    torch.testing.assert_close(off(x), lin(x), atol=1e-5, rtol=1e-5)  # Eq. 3 / Eq. 9 are exact in float
    on = A.SimulatedLinear(lin, plan, quantize_activations=True, quantize_weights=True)
    q = QWAMLinear.from_linear(lin, smooth=s, basis=basis)
    ref = lin(x)
    # same arithmetic up to the 16-bit storage of scales / branch: far closer to each other than to float
    assert float((on(x) - q(x)).norm()) < 0.05 * float((q(x) - ref).norm())


def test_error_decomposition_on_a_linear_model(lin):
    from qwam_hf.plan.baselines import build_rtn

    samples = _samples()
    res = A.error_decomposition(lin, {"rtn": dict(build_rtn(lin, QWAMConfig()))}, samples)["rtn"]
    assert 0 < res["a4"] and 0 < res["w4"] and res["w4a4"] > 0
    # errors of the two sources are nearly uncorrelated: the joint one is about their root-sum-square
    assert res["w4a4"] == pytest.approx(math.hypot(res["a4"], res["w4"]), rel=0.25)


def test_simulated_linear_weight_rounding_variant_is_exact_in_float():
    from qwam_hf.plan.baselines import layer_plan

    torch.manual_seed(1)
    lin = nn.Linear(64, 32)
    plan = layer_plan("l", "qwam", in_features=64, smooth=torch.rand(64) + 0.5,
                      basis=torch.linalg.qr(torch.randn(64, 4))[0])
    plan.extra["deflate_weight"] = False
    x = torch.randn(5, 64)
    off = A.SimulatedLinear(lin, plan, quantize_activations=False, quantize_weights=False)
    torch.testing.assert_close(off(x), lin(x), atol=1e-5, rtol=1e-5)
    on = A.SimulatedLinear(lin, plan, quantize_activations=False, quantize_weights=True)
    assert not torch.allclose(on.w, A.SimulatedLinear(lin, layer_plan(
        "l", "qwam", in_features=64, smooth=plan.smooth, basis=plan.basis), quantize_activations=False,
        quantize_weights=True).w)


def test_rotation_study_script_on_the_bundled_model(tmp_path):
    """benchmarks/metaworld/rotation_study.py end to end on the bundled tiny Fast-WAM (no simulator needed)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, str(root / "benchmarks" / "metaworld" / "rotation_study.py"), "--model",
           str(root / "qwam_hf" / "assets" / "fastwam_tiny_metaworld"), "--calib-samples", "4", "--study-samples", "2",
           "--num-probes", "2", "--name", "tiny", "--out", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads((tmp_path / "metaworld_tiny_rotation_study.json").read_text())
    assert res["layers_compared"] == len(res["layers"]) > 0 and set(res["experts"]) == {"video", "action"}
    assert res["meta"]["study_samples"] == 2 and res["meta"]["calib_samples"] == 4
    # (layers whose output never reaches the action, e.g. the video expert's last block, have zero damage)
    assert all(r["damage_rotate"] >= 0 and r["damage_smooth"] >= 0 and r["block"] > 1 for r in res["layers"])
    assert sum(r["damage_rotate"] > 0 for r in res["layers"]) > len(res["layers"]) // 2
    assert "Rotation hurts" in (tmp_path / "metaworld_tiny_rotation_study.md").read_text()
    choice = json.loads((tmp_path / "metaworld_tiny_rotation_choice.json").read_text())
    assert choice == {r["name"]: 1 for r in res["layers"] if r["rotation_hurts"]}
    assert QWAMConfig(hadamard_cap_per_layer=choice).hadamard_cap_for(next(iter(choice), "x")) == (1 if choice else 1024)
