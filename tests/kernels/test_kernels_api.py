"""CPU tests of the kernel entry points: validation before launch, routing to the reference, registration."""
from __future__ import annotations

import pytest
import torch

import qwam_hf._kernels as K
from qwam_hf.ops import pack_int4, quantize_groupwise, reference
from qwam_hf.ops import dispatch


def _layer(m=3, n=40, k=96, r=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(m, k, generator=g)
    w = torch.randn(n, k, generator=g)
    xc, xs = quantize_groupwise(x)
    wc, wsc = quantize_groupwise(w, scale_dtype=torch.float16)
    p = torch.randn(m, r, generator=g)
    up = torch.randn(r, n, generator=g).half()
    return pack_int4(xc), xs, pack_int4(wc), wsc.T.contiguous(), p, up, torch.randn(n, generator=g)


def test_import_without_triton_or_gpu_is_safe():
    assert callable(K.quantize_activation) and callable(K.w4a4_gemm)
    assert isinstance(K.is_available(), bool)


@pytest.mark.parametrize("k", [33, 100, 1000])
def test_k_not_multiple_of_32_is_refused(k):
    with pytest.raises(ValueError, match="multiple of the group size 32"):
        K.quantize_activation(torch.randn(4, k), None, 1, None, False)


def test_bad_arguments_are_refused_before_launch():
    x = torch.randn(4, 64)
    with pytest.raises(ValueError, match="Hadamard block 48"):
        K.quantize_activation(x, None, 48, None, False)
    with pytest.raises(ValueError, match="smooth has 32 entries"):
        K.quantize_activation(x, torch.ones(32), 1, None, False)
    with pytest.raises(ValueError, match="group_size=32 only"):
        K.quantize_activation(x, None, 1, None, False, group_size=64)
    with pytest.raises(TypeError, match="dtype"):
        K.quantize_activation(x.to(torch.int32), None, 1, None, False)
    xp, xs, wp, ws, p, up, b = _layer()
    with pytest.raises(ValueError, match="group-major"):
        K.w4a4_gemm(xp, xs, wp, ws.T.contiguous(), p, up, b, torch.float32)
    with pytest.raises(ValueError, match="both be given"):
        K.w4a4_gemm(xp, xs, wp, ws, p, None, b, torch.float32)
    with pytest.raises(ValueError, match="in_features do not match"):
        K.w4a4_gemm(xp, xs, wp[:, :32].contiguous(), ws, p, up, b, torch.float32)
    with pytest.raises(TypeError, match="out_dtype"):
        K.w4a4_gemm(xp, xs, wp, ws, p, up, b, torch.int8)
    with pytest.raises(ValueError, match="bias has"):
        K.w4a4_gemm(xp, xs, wp, ws, p, up, b[:-1], torch.float32)


@pytest.mark.parametrize("deflate", [False, True])
def test_cpu_tensors_go_to_the_reference(deflate):
    x = torch.randn(5, 128)
    s = torch.rand(128) + 0.5
    v = torch.linalg.qr(torch.randn(128, 8))[0].half()
    got = K.quantize_activation(x, s, 128, v, deflate)
    ref = reference.quantize_activation(x, s, 128, v, deflate)
    for a, b in zip(got, ref):
        assert torch.equal(a, b)
    xp, xs, wp, ws, p, up, b = _layer()
    assert torch.equal(K.w4a4_gemm(xp, xs, wp, ws, p, up, b, torch.bfloat16),
                       reference.w4a4_gemm(xp, xs, wp, ws, p, up, b, torch.bfloat16))


def test_unsupported_reason_names_the_problem():
    assert "CUDA tensor" in K.unsupported_reason(torch.zeros(1))
    assert "torch.Tensor" in K.unsupported_reason([1])


def test_dispatch_uses_reference_on_cpu_and_registration_is_clean():
    x = torch.randn(2, 64)
    assert dispatch.select_backend(x).name == "reference"
    with pytest.raises(ValueError, match="needs a CUDA tensor"):
        dispatch.select_backend(x, "triton")
    if K.triton_import_error() is None:
        K.register()
        assert dispatch._BACKENDS["triton"].unsupported_reason(x) is not None
    else:
        with pytest.raises(ImportError, match="pip install"):
            K.register()


def test_mode_switches_validate_and_nest(monkeypatch):
    from qwam_hf._kernels import _api

    with pytest.raises(ValueError, match="gemm mode"):
        with K.gemm_mode("int4"):
            pass
    with pytest.raises(ValueError, match="quant mode"):
        with K.quant_mode("approx"):
            pass
    assert _api._forced_mode() == "auto" and _api._forced_quant_mode() == "auto"
    with K.gemm_mode("exact"), K.quant_mode("exact"):
        assert _api._forced_mode() == "exact" and _api._forced_quant_mode() == "exact"
        with K.gemm_mode("dequant"):
            assert _api._forced_mode() == "dequant"
        assert _api._forced_mode() == "exact"
    monkeypatch.setenv("QWAM_GEMM_MODE", "exact")
    monkeypatch.setenv("QWAM_QUANT_MODE", "fast")
    assert _api._forced_mode() == "exact" and _api._forced_quant_mode() == "fast"
    monkeypatch.setenv("QWAM_GEMM_MODE", "bogus")
    with pytest.raises(ValueError, match="QWAM_GEMM_MODE"):
        _api._forced_mode()


def test_dequant_guard_and_config_resolution_on_cpu():
    from qwam_hf._kernels import _api, _tuning

    ws = torch.full((4, 8), 0.5, dtype=torch.float16)
    assert K.weight_scales_fit_fp16(ws)
    ws[1, 2] = 9000.0  # in place: version counter bumps, the cached answer is recomputed
    assert not K.weight_scales_fit_fp16(ws)
    assert not K.weight_scales_fit_fp16(torch.full((4, 8), 0.5, dtype=torch.bfloat16))
    cfg = _tuning.GemmConfig(mode="dequant", blocks_per_iter=4)
    assert _api._resolve_gemm_config(16, 8, 128, ws, cfg, 132).mode == "exact"  # guard -> exact path
    ok = torch.full((4, 8), 0.5, dtype=torch.float16)
    assert _api._resolve_gemm_config(16, 8, 128, ok, cfg, 132) == cfg
    with K.gemm_mode("exact"):
        assert _api._resolve_gemm_config(16, 8, 128, ok, cfg, 132).mode == "exact"
    # kernel 1: blocks the fast path cannot take run the exact kernel
    q = _tuning.QuantConfig(block_m=2, chunk=256, mode="fast")
    assert _api._resolve_quant_config(16, 128, 128, True, q, 132).mode == "exact"
    assert _api._resolve_quant_config(16, 1024, 1024, True, q, 132) == q


def test_folded_basis_is_cached_and_refreshed():
    from qwam_hf._kernels import _api
    from qwam_hf.ops import block_hadamard

    v = torch.linalg.qr(torch.randn(256, 8, dtype=torch.float64))[0].half()
    s = torch.rand(256) + 0.5
    vp, vt = _api.folded_basis(v, s, 256, 16)
    assert vp.shape == (256, 16) and vt.shape == (16, 256) and vt.dtype == torch.float16
    ref = block_hadamard(v.double().T, 256).T / s.double()[:, None]
    torch.testing.assert_close(vp[:, :8].double(), ref, rtol=1e-6, atol=1e-7)
    assert (vp[:, 8:] == 0).all() and (vt[8:] == 0).all() and torch.equal(vt[:8], v.T)
    assert _api.folded_basis(v, s, 256, 16)[0] is vp  # cached
    s.mul_(2.0)
    assert _api.folded_basis(v, s, 256, 16)[0] is not vp  # in-place change of smooth -> recomputed
