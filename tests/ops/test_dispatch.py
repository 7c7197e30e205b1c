"""The kernel seam: preference switch, explicit reference mode, CPU routing."""
import pytest
import torch
from torch import nn

from qwam_hf import QWAMLinear, ops
from qwam_hf.ops import dispatch


def test_cpu_auto_uses_reference():
    assert dispatch.select_backend(torch.randn(2, 32)).name == "reference"


def test_preference_context_and_validation():
    assert ops.get_kernel_preference() == "auto"
    with ops.kernel_preference("reference"):
        assert ops.get_kernel_preference() == "reference"
    assert ops.get_kernel_preference() == "auto"
    with pytest.raises(ValueError, match="not one of"):
        ops.set_kernel_preference("fast")


def test_triton_preference_on_cpu_tensor_is_refused_clearly():
    with pytest.raises(ValueError, match="needs a CUDA tensor"):
        dispatch.select_backend(torch.randn(2, 32), "triton")


def _recording_primitives(calls):
    """The reference primitives, recording their calls."""

    def qa(*a):
        calls.append("qa")
        return ops.reference.quantize_activation(*a)

    def gemm(*a):
        calls.append("gemm")
        return ops.reference.w4a4_gemm(*a)

    return qa, gemm


def _route_layers_to(monkeypatch, name):
    import qwam_hf.layer as layer_mod

    monkeypatch.setattr(layer_mod, "select_backend", lambda x, preference=None: dispatch._BACKENDS[name])


def test_registered_backend_is_used_on_cuda_like_selection(monkeypatch):
    calls = []
    monkeypatch.setitem(dispatch._BACKENDS, "fake", dispatch.Backend("fake", *_recording_primitives(calls)))
    _route_layers_to(monkeypatch, "fake")
    q = QWAMLinear.from_linear(nn.Linear(64, 8))
    q(torch.randn(3, 64))
    assert calls == ["qa", "gemm"]


def test_backend_linear_replaces_the_two_primitives(monkeypatch):
    """A backend that registers ``linear`` gets the whole layer in one call, with the arguments of both primitives."""
    calls = []
    qa, gemm = _recording_primitives(calls)

    def linear(x, smooth, block, proj_down, deflate, w_packed, w_scales, proj_up, bias, out_dtype, group_size):
        calls.append("linear")
        xp, xs, p = ops.reference.quantize_activation(x, smooth, block, proj_down, deflate, group_size)
        return ops.reference.w4a4_gemm(xp, xs, w_packed, w_scales, p, proj_up, bias, out_dtype, group_size)

    dispatch.register_backend("fake_linear", quantize_activation=qa, w4a4_gemm=gemm, linear=linear)
    try:
        torch.manual_seed(0)
        q = QWAMLinear.from_linear(nn.Linear(64, 8), basis=torch.linalg.qr(torch.randn(64, 4))[0])
        x = torch.randn(2, 3, 64)
        _route_layers_to(monkeypatch, "fake_linear")
        got = q(x)
        assert calls == ["linear"]
        _route_layers_to(monkeypatch, "reference")
        assert torch.equal(got, q(x))
    finally:
        dispatch._BACKENDS.pop("fake_linear", None)
