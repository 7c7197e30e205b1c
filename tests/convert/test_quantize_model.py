"""quantize_model: target selection, validation messages, converted_modules, the reference WAMs."""
from __future__ import annotations

import os
import sys

import pytest
import torch
from torch import nn

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "hf"))

import qwam_hf  # noqa: E402
from qwam_hf import QWAMConfig, QWAMLinear  # noqa: E402
from qwam_hf.convert import select_targets  # noqa: E402


class Net(nn.Module):
    def __init__(self, d_in: int = 64, hidden: int = 96, tie: bool = False) -> None:
        super().__init__()
        self.emb = nn.Embedding(10, d_in)
        self.a = nn.Linear(d_in, hidden)
        self.b = nn.Linear(hidden, d_in)
        self.odd = nn.Linear(14, d_in)
        self.head = nn.Linear(d_in, 10, bias=False)
        self.mha = nn.MultiheadAttention(d_in, 2, batch_first=True)
        if tie:
            self.head.weight = self.emb.weight

    def forward(self, x):
        return self.head(self.b(torch.relu(self.a(x))))


def _stats(model, names):
    from tiny_models import synthetic_stats

    return synthetic_stats(model, names)


def test_default_targets_skip_tied_and_mha_linears():
    names = list(select_targets(Net(tie=True), QWAMConfig(method="rtn", modules_to_not_convert=["odd"])))
    assert names == ["a", "b"]  # head shares its weight with emb; mha.out_proj is used functionally


@pytest.mark.parametrize(
    "cfg, expected",
    [
        ({"targets": ["a", "b"]}, ["a", "b"]),
        ({"targets": ["*"], "modules_to_not_convert": ["odd", "mha"]}, ["a", "b", "head"]),
        ({"modules_to_not_convert": ["od*", "head"]}, ["a", "b"]),
    ],
)
def test_targets_and_skips(cfg, expected):
    assert list(select_targets(Net(), QWAMConfig(method="rtn", **cfg))) == expected


def test_group_size_error_names_layers_and_offers_the_skip():
    with pytest.raises(ValueError) as e:
        qwam_hf.quantize_model(Net(), QWAMConfig(method="rtn"))
    msg = str(e.value)
    assert "odd (in_features=14)" in msg and "modules_to_not_convert=['odd']" in msg


def test_rank_not_below_d_in():
    net = Net(d_in=32)
    with pytest.raises(ValueError, match=r"rank must be smaller than in_features: a \(rank=32, in_features=32\)"):
        qwam_hf.quantize_model(net, QWAMConfig(rank=32, modules_to_not_convert=["odd", "head"]), _stats(net, ["a", "b"]))


@pytest.mark.parametrize("field,value", [("rank_per_layer", 4), ("hadamard_cap_per_layer", 1)])
def test_per_layer_override_for_unknown_layer(field, value):
    with pytest.raises(ValueError, match=f"{field} names layers that are not quantization targets"):
        qwam_hf.quantize_model(Net(), QWAMConfig(method="rtn", **{field: {"nope": value}}, modules_to_not_convert=["odd"]))


def test_hadamard_cap_per_layer_reaches_the_quantized_layer():
    net = Net()
    q = qwam_hf.quantize_model(net, QWAMConfig(method="smooth_rotate", hadamard_cap_per_layer={"a": 1},
                                               modules_to_not_convert=["odd"]), _stats(net, ["a", "b", "head"]))
    assert q.a.hadamard_block == 1 and q.b.hadamard_block > 1


@pytest.mark.parametrize("method", ["qwam", "smoothquant", "vidit_q", "svdquant"])
def test_method_needing_stats_without_them(method):
    with pytest.raises(ValueError, match=f"method='{method}' needs calibration statistics.*'rtn' and 'smooth_rotate'"):
        qwam_hf.quantize_model(Net(), QWAMConfig(method=method, modules_to_not_convert=["odd"]))


def test_stats_of_another_model_name_the_first_missing_layer():
    net = Net()
    stats = _stats(net, ["a"])
    with pytest.raises(ValueError, match="no entry for layer 'b'"):
        qwam_hf.quantize_model(net, QWAMConfig(method="smoothquant", modules_to_not_convert=["odd", "head"]), stats)


def test_no_targets_and_meta_weights():
    with pytest.raises(ValueError, match="found no nn.Linear"):
        qwam_hf.quantize_model(Net(), QWAMConfig(method="rtn", targets=["nothing*"]))
    with torch.device("meta"):
        net = Net()
    with pytest.raises(ValueError, match="'a' has its weight on the meta device"):
        qwam_hf.quantize_model(net, QWAMConfig(method="rtn", modules_to_not_convert=["odd"]))


def test_converted_modules_and_second_quantization():
    net = Net()
    cfg = QWAMConfig(method="smooth_rotate", modules_to_not_convert=["odd"])
    qwam_hf.quantize_model(net, cfg)
    assert list(cfg.converted_modules) == ["a", "b", "head"]
    assert cfg.converted_modules["a"] == net.a.layer_config()
    assert cfg.converted_modules["b"]["hadamard_block"] == 32  # largest power of two dividing 96
    with pytest.raises(ValueError, match="already contains QWAMLinear"):
        qwam_hf.quantize_model(net, QWAMConfig(method="rtn"))


def test_plain_module_output_matches_layer_reference():
    torch.manual_seed(0)
    net = Net()
    x = torch.randn(5, 64)
    ref_a = QWAMLinear.from_linear(net.a, config=QWAMConfig(method="rtn"), rotate=False)
    qwam_hf.quantize_model(net, QWAMConfig(method="rtn", targets=["a"]))
    assert torch.equal(net.a(x), ref_a(x))


@pytest.mark.parametrize("family", ["fastwam", "imagewam", "lingbot"])
def test_reference_wam_round_trip(family, tmp_path):
    wams = pytest.importorskip("qwam_hf.wams")
    model = wams.from_preset(family, "tiny", seed=0, dtype=torch.bfloat16)
    adapter = wams.get_adapter(model)
    names = list(adapter.resolve(model))
    stats = _stats(model, names)
    q = qwam_hf.quantize_model(model, QWAMConfig(rank=8), stats)
    assert set(q.hf_quantizer.quantization_config.converted_modules) == set(names)
    q.save_pretrained(tmp_path / "q")
    loaded = type(model).from_pretrained(tmp_path / "q", torch_dtype=torch.bfloat16)
    a, b = q.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    batch = wams.synthetic_batch(loaded, batch_size=1)
    obs = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in batch.items() if k in wams.OBS_KEYS}
    noise = torch.randn(adapter.noise_shape(obs), generator=torch.Generator().manual_seed(0)).to(torch.bfloat16)
    with torch.no_grad():
        ya = adapter.action_fn(q, obs, noise)
        yb = adapter.action_fn(loaded, obs, noise)
    assert torch.equal(ya, yb)
