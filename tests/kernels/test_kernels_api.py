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
    from qwam_hf._kernels import _gemm, _quant

    with pytest.raises(ValueError, match="gemm mode"):
        with K.gemm_mode("int4"):
            pass
    with pytest.raises(ValueError, match="quant mode"):
        with K.quant_mode("approx"):
            pass
    assert _gemm._forced_mode() == "auto" and _quant._forced_quant_mode() == "auto"
    with K.gemm_mode("exact"), K.quant_mode("exact"):
        assert _gemm._forced_mode() == "exact" and _quant._forced_quant_mode() == "exact"
        with K.gemm_mode("dequant"):
            assert _gemm._forced_mode() == "dequant"
        assert _gemm._forced_mode() == "exact"
    monkeypatch.setenv("QWAM_GEMM_MODE", "exact")
    monkeypatch.setenv("QWAM_QUANT_MODE", "fast")
    assert _gemm._forced_mode() == "exact" and _quant._forced_quant_mode() == "fast"
    monkeypatch.setenv("QWAM_GEMM_MODE", "bogus")
    with pytest.raises(ValueError, match="QWAM_GEMM_MODE"):
        _gemm._forced_mode()


def test_dequant_guard_and_config_resolution_on_cpu():
    from qwam_hf._kernels import _gemm, _quant, _tuning

    ws = torch.full((4, 8), 0.5, dtype=torch.float16)
    assert K.weight_scales_fit_fp16(ws)
    ws[1, 2] = 9000.0  # in place: version counter bumps, the cached answer is recomputed
    assert not K.weight_scales_fit_fp16(ws)
    assert not K.weight_scales_fit_fp16(torch.full((4, 8), 0.5, dtype=torch.bfloat16))
    cfg = _tuning.GemmConfig(mode="dequant", blocks_per_iter=4)
    assert _gemm._resolve_gemm_config(16, 8, 128, ws, cfg, 132).mode == "exact"  # guard -> exact path
    ok = torch.full((4, 8), 0.5, dtype=torch.float16)
    assert _gemm._resolve_gemm_config(16, 8, 128, ok, cfg, 132) == cfg
    with K.gemm_mode("exact"):
        assert _gemm._resolve_gemm_config(16, 8, 128, ok, cfg, 132).mode == "exact"
    # kernel 1: blocks the fast path cannot take run the exact kernel
    q = _tuning.QuantConfig(block_m=2, chunk=256, mode="fast")
    assert _quant._resolve_quant_config(16, 128, 128, True, q, 132).mode == "exact"
    assert _quant._resolve_quant_config(16, 1024, 1024, True, q, 132) == q


def test_tma_weights_only_where_the_descriptor_is_legal(monkeypatch):
    """GemmConfig.tma is taken only where asked, on Hopper or in the interpreter, for a 16-byte-aligned base and row
    stride (TMA's rule); anywhere else the pointer loads run (the same bits)."""
    from qwam_hf._kernels._runtime import tma_weights

    cpu = torch.device("cpu")
    w = torch.zeros(8, 64, dtype=torch.uint8)
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    assert not tma_weights(cpu, w, True)  # a CPU tensor outside the interpreter: no kernels at all
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    assert tma_weights(cpu, w, True) and not tma_weights(cpu, w, False)
    assert not tma_weights(cpu, w.view(-1)[1:449].view(8, 56), True)  # base off by one byte, row stride 56
    assert not tma_weights(cpu, torch.zeros(8, 72, dtype=torch.uint8)[:, :64], True)  # row stride 72


def test_folded_basis_is_cached_and_refreshed():
    from qwam_hf._kernels import _quant
    from qwam_hf.ops import block_hadamard

    v = torch.linalg.qr(torch.randn(256, 8, dtype=torch.float64))[0].half()
    s = torch.rand(256) + 0.5
    vp, vt = _quant.folded_basis(v, s, 256, 16)
    assert vp.shape == (256, 16) and vt.shape == (16, 256) and vt.dtype == torch.float16
    ref = block_hadamard(v.double().T, 256).T / s.double()[:, None]
    torch.testing.assert_close(vp[:, :8].double(), ref, rtol=1e-6, atol=1e-7)
    assert (vp[:, 8:] == 0).all() and (vt[8:] == 0).all() and torch.equal(vt[:8], v.T)
    assert _quant.folded_basis(v, s, 256, 16)[0] is vp  # cached
    s.mul_(2.0)
    assert _quant.folded_basis(v, s, 256, 16)[0] is not vp  # in-place change of smooth -> recomputed


def test_smooth_reciprocal_is_the_ieee_quotient_and_cached():
    """The tile kernel multiplies by ``smooth_reciprocal(s)`` where it computed ``div_rn(1, s)``: the float64
    quotient rounded once must be the IEEE fp32 quotient for every s (normal, subnormal, huge), and the cache must
    follow in-place changes."""
    from qwam_hf._kernels import _quant

    g = torch.Generator().manual_seed(3)
    s = torch.cat([torch.rand(4096, generator=g) * 4 + 1e-3, torch.exp(torch.randn(4096, generator=g) * 20),
                   torch.tensor([1e-40, 3e-39, 1.1754942e-38, 3.4e38, 1.0, 7.0, 0.1])]).float()
    rs = _quant.smooth_reciprocal(s)
    assert rs.dtype == torch.float32 and torch.equal(rs, torch.ones_like(s) / s)
    assert _quant.smooth_reciprocal(s) is rs  # cached
    s.mul_(3.0)
    rs2 = _quant.smooth_reciprocal(s)
    assert rs2 is not rs and torch.equal(rs2, torch.ones_like(s) / s)  # in-place change -> recomputed


def test_fp8_backend_choice_and_errors(monkeypatch):
    """``fp8_backend``: cuBLAS only where it takes the call (CUDA, compute capability 9.0+, bf16 out, N % 16 == 0);
    a forced "cublas" it cannot take raises naming why; bad values name the options."""
    from qwam_hf._kernels import _fp8

    cpu = torch.device("cpu")
    assert _fp8._backend_for(cpu, torch.bfloat16, 3072) == "triton"  # auto: no CUDA -> Triton
    with K.fp8_backend("cublas"), pytest.raises(RuntimeError, match="operands are on cpu"):
        _fp8._backend_for(cpu, torch.bfloat16, 3072)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda dev=None: (9, 0))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda dev=None: "a Hopper")
    gpu = torch.device("cuda", 0)
    assert _fp8._backend_for(gpu, torch.bfloat16, 3072) == "cublas"
    assert _fp8._backend_for(gpu, torch.float16, 3072) == "triton"
    assert _fp8._backend_for(gpu, torch.bfloat16, 200) == "triton"
    with K.fp8_backend("cublas"):
        with pytest.raises(RuntimeError, match="output dtype is torch.float32"):
            _fp8._backend_for(gpu, torch.float32, 3072)
        with pytest.raises(RuntimeError, match="N = 200 is not a multiple of 16"):
            _fp8._backend_for(gpu, torch.bfloat16, 200)
    with K.fp8_backend("triton"):
        assert _fp8._backend_for(gpu, torch.bfloat16, 3072) == "triton"
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda dev=None: (8, 9))
    with K.fp8_backend("cublas"), pytest.raises(RuntimeError, match="compute capability 8.9"):
        _fp8._backend_for(gpu, torch.bfloat16, 3072)
    monkeypatch.setenv("QWAM_FP8_BACKEND", "cutlass")
    with pytest.raises(ValueError, match="QWAM_FP8_BACKEND='cutlass' must be 'auto', 'cublas' or 'triton'"):
        _fp8._forced_backend()


def test_fp8_weight_factors_are_cached_and_refreshed():
    from qwam_hf._kernels import _fp8

    ws = torch.rand(6, 48, dtype=torch.float16) + 0.1
    s1, inv1 = _fp8._weight_factors(ws)
    assert torch.equal(s1, ws.float().amax(0) / 56) and torch.equal(inv1, 1 / s1)
    assert _fp8._weight_factors(ws)[0] is s1  # cached
    ws[2, 5] = 100.0  # in place: recomputed
    s2, _ = _fp8._weight_factors(ws)
    assert s2[5] == 100.0 / 56 and s2 is not s1
    zero = torch.zeros(3, 4)
    s0, inv0 = _fp8.fp8_row_factors(zero, 1)
    assert (s0 > 0).all() and torch.isfinite(inv0).all()  # an all-zero row: a finite factor, zero codes


@pytest.mark.parametrize("m, n, k, r, bias", [(1, 48, 64, 0, False), (17, 64, 352, 5, True), (40, 32, 1024, 32, True)])
def test_fp8_cublas_gemm_matches_its_twin_on_cpu(m, n, k, r, bias):
    """The cuBLAS back-end's arithmetic (``_fp8._scaled_mm``; CPU ``torch._scaled_mm`` here, row-wise factors) over the
    fp8 twin's workspaces: the fp8 product + bias rounded to bf16, then the branch from bf16 operands, against the
    float64 twin within 2^-7 of the branch, two bf16 roundings and fp32 accumulation; ``out=`` written in place."""
    import sys
    from pathlib import Path

    from qwam_hf._kernels import _fp8

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _kernel_cases import gemm_case

    if not hasattr(torch, "_scaled_mm"):
        pytest.skip("this torch has no _scaled_mm")
    xp, xs, wp, ws, p, up, b = gemm_case(m, n, k, "cpu", seed=m + n + k, r=r, bias=bias)
    kw = -(-k // 128) * 128
    xa, sx = _fp8.fp8_operand_reference(xp, xs)
    wa, sw = _fp8.fp8_operand_reference(wp, ws.t())
    f8 = torch.float8_e4m3fn
    xw = torch.nn.functional.pad(xa, (0, kw - k)).to(f8)  # the workspaces (e4m3 values, zero pad columns)
    ww = torch.nn.functional.pad(wa, (0, kw - k)).to(f8)
    assert torch.equal(xw.float()[:, :k], xa) and torch.equal(ww.float()[:, :k], wa)
    twin = _fp8.fp8_gemm_reference(xp, xs, wp, ws, p, up, b, torch.float64)
    out = torch.full((m, n), float("nan"), dtype=torch.bfloat16)
    got = _fp8._scaled_mm(xw, ww, sx, sw, p, up, b, out)
    assert got.data_ptr() == out.data_ptr() and not torch.isnan(got).any()
    prod = (xa.double().abs() @ wa.double().abs().t()) * sx.double()[:, None] * sw.double()[None, :]
    branch = (p.double().abs() @ up.double().abs()) if r else 0.0
    tol = 2.0 ** -10 * prod + 2.0 ** -7 * branch + 2 * 2.0 ** -8 * twin.abs() + 1e-6
    assert ((got.double() - twin).abs() <= tol).all(), float(((got.double() - twin).abs() / tol).max())
    again = _fp8._scaled_mm(xw, ww, sx, sw, p, up, b, None)
    assert torch.equal(again, got)
