"""GPU tests: the Triton kernels against the reference arithmetic (qwam_hf.ops.reference) on fresh inputs.

The reference is evaluated on the CPU: on CUDA, torch computes ``amax / 7`` (a CPU-scalar divisor) as
``amax * (1/7)``, which can differ by one ulp from the IEEE division that the reference means (and that the
CPU and the kernel compute). Kernel 1 codes/scales are bit-identical to the reference when there is no branch (same fp32 operations in
the same order: IEEE ``x / s``, the reference's butterflies, ``div_rn``, ``rint``). With a branch, ``p`` is a
tf32x3 dot (fp32-accurate, another summation order), so a code may flip by one where the reference value
sits within rounding of a .5 tie: those flips are counted and checked to be ties. Kernel 2 is exact integer
arithmetic per group in ``gemm_mode("exact")``; only its fp32 accumulation order differs from the reference.
Kernel 2's dequant mode (the default fast path) rounds each dequantized operand once to fp16: its error is
bounded by 2^-10 of ``|x̂|·|ŵ|`` (+ fp16 subnormal spacing for groups far below the token's largest scale).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch

import qwam_hf._kernels as K
from qwam_hf.ops import reference, unpack_int4


pytestmark = pytest.mark.gpu
if not torch.cuda.is_available() or K.triton_import_error() is not None:
    pytest.skip("needs a CUDA GPU and Triton", allow_module_level=True)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _kernel_cases import activation_case, benchmark_module, gemm_case, xhat_planes  # noqa: E402

DEV = torch.device("cuda")
torch.backends.cuda.matmul.allow_tf32 = False
torch.backends.cudnn.allow_tf32 = False

Q_CASES = [(1, 1024), (3, 3072), (16, 4096), (17, 14336), (64, 3072), (1000, 4096), (8192, 3072),
           (3, 96), (17, 160), (64, 1056), (1000, 1056), (1000, 14336)]


def _poisoned_outputs(m, k, r, byte):
    g = k // 32
    kp = (g + 1) // 2 * 32
    return (torch.full((m, kp), byte, dtype=torch.uint8, device=DEV),
            torch.full((m, g), float("nan"), device=DEV),
            torch.full((m, r), float("nan"), device=DEV) if r else None)


def _cpu_reference(x, s, block, v, deflate):
    cpu = lambda t: None if t is None else t.cpu()
    return reference.quantize_activation(cpu(x), cpu(s), block, cpu(v), deflate)


def _tie_flips_ok(x, smooth, block, v, deflate, codes_got, codes_ref, scales_ref):
    """Every mismatching code differs by 1 and the reference's x/scale is within 1e-3 of a .5 tie."""
    bad = codes_got != codes_ref
    if not bad.any():
        return 0
    assert (codes_got.int() - codes_ref.int()).abs().max().item() == 1
    x, smooth, v = x.cpu(), None if smooth is None else smooth.cpu(), v.cpu()
    bad, scales_ref = bad.cpu(), scales_ref.cpu()
    xt = x.float() / smooth if smooth is not None else x.float()
    from qwam_hf.ops import block_hadamard

    xt = block_hadamard(xt, block)
    pv = xt @ v.float()
    if deflate:
        xt = xt - pv @ v.float().T
    q = xt / scales_ref.repeat_interleave(32, dim=1)
    frac = (q[bad].abs() - q[bad].abs().floor() - 0.5).abs()
    assert frac.max().item() < 1e-3, f"non-tie code flips: {frac.max().item()}"
    return int(bad.sum())


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("m, k", Q_CASES)
def test_quantize_activation_matches_reference(m, k, dtype):
    for i, variant in enumerate(("plain", "rotate", "asp", "svd")):
        x, s, block, v, deflate = activation_case(m, k, dtype, DEV, variant, seed=1000 * m + k + i)
        r = 0 if v is None else v.shape[1]
        ref_p, ref_s, ref_pp = (None if t is None else t.to(DEV) for t in _cpu_reference(x, s, block, v, deflate))
        for byte in (0x00, 0xFF):
            outs = _poisoned_outputs(m, k, r, byte)
            with K.quant_mode("exact"):
                got_p, got_s, got_pp = K.quantize_activation(x, s, block, v, deflate, out=outs)
            assert not torch.isnan(got_s).any()
            if v is None:
                assert torch.equal(got_p, ref_p), f"{variant}: packed codes differ"
                assert torch.equal(got_s, ref_s), f"{variant}: scales differ"
                assert got_pp is None
            else:
                torch.testing.assert_close(got_s, ref_s, rtol=2e-5, atol=0)
                torch.testing.assert_close(got_pp, ref_pp, rtol=1e-4, atol=1e-4 * ref_pp.abs().max().item())
                flips = _tie_flips_ok(x, s, block, v, deflate, unpack_int4(got_p, k), unpack_int4(ref_p, k), ref_s)
                assert flips <= max(2, 1e-4 * m * k), f"{flips} tie flips"
                # pad bytes of an odd group count are zero high nibbles
                if (k // 32) % 2:
                    assert (got_p[:, -32:] >> 4).eq(0).all()


@pytest.mark.parametrize("block_m, split", [(1, True), (2, True), (4, False), (8, True)])
@pytest.mark.parametrize("m, k", [(3, 3072), (33, 1024), (17, 1056)])
def test_quantize_activation_small_tiles(m, k, block_m, split):
    """block_m < 16 with a branch: p and the deflation on CUDA cores (the tuning search's small-M option)."""
    for i, variant in enumerate(("asp", "svd", "rotate")):
        x, s, block, v, deflate = activation_case(m, k, torch.bfloat16, DEV, variant, seed=31 * m + k + i)
        cfg = K.QuantConfig(block_m=block_m, chunk=max(64, block), split=split, num_warps=4)
        got_p, got_s, got_pp = K.quantize_activation(x, s, block, v, deflate, config=cfg)
        ref_p, ref_s, ref_pp = (None if t is None else t.to(DEV) for t in _cpu_reference(x, s, block, v, deflate))
        if v is None:
            assert torch.equal(got_p, ref_p) and torch.equal(got_s, ref_s)
            continue
        torch.testing.assert_close(got_s, ref_s, rtol=2e-5, atol=0)
        torch.testing.assert_close(got_pp, ref_pp, rtol=1e-4, atol=1e-4 * ref_pp.abs().max().item())
        flips = _tie_flips_ok(x, s, block, v, deflate, unpack_int4(got_p, k), unpack_int4(ref_p, k), ref_s)
        assert flips <= max(2, 1e-4 * m * k)


def test_quantize_activation_strided_input():
    base = torch.randn(64, 2 * 3072, device=DEV, dtype=torch.bfloat16)
    x = base[:, ::2]  # non-contiguous view, read through its strides
    s = torch.rand(3072, device=DEV) + 0.5
    with K.quant_mode("exact"):
        got = K.quantize_activation(x, s, 1024, None, False)
    ref = _cpu_reference(x.contiguous(), s, 1024, None, False)
    assert torch.equal(got[0].cpu(), ref[0]) and torch.equal(got[1].cpu(), ref[1])
    with K.quant_mode("fast"):
        got = K.quantize_activation(x, s, 1024, None, False)
    _check_fast(x.contiguous(), s, 1024, None, False, got, ref)


def test_quantize_activation_nan_and_zero_rows():
    x = torch.randn(4, 256, device=DEV)
    x[1] = 0
    x[2, 5] = float("nan")
    ref = _cpu_reference(x, None, 1, None, False)
    for mode in ("exact", "fast"):  # block 1 without a branch: the fast path does the same fp32 operations
        with K.quant_mode(mode):
            got = K.quantize_activation(x, None, 1, None, False)
        assert torch.equal(got[0].cpu(), ref[0])
        torch.testing.assert_close(got[1].cpu(), ref[1], equal_nan=True, rtol=0, atol=0)


def test_quantize_activation_extreme_groups_are_the_reference_codes():
    """Exact mode, bit for bit: groups whose scale is subnormal (codes past ±7 before the clamp), huge values, an
    inf (its group's codes 0) and NaN, through the GPU's one-instruction round-and-convert."""
    g = torch.Generator().manual_seed(11)
    x = torch.randn(6, 256, generator=g)
    x[0] = torch.randint(-40, 41, (256,), generator=g).float() * 2.0 ** -149  # subnormal multiples
    x[1] = torch.randint(-3, 4, (256,), generator=g).float() * 2.0 ** -149  # scale rounds to 0
    x[2] *= 1e37
    x[3, 40] = float("inf")
    x[4, 99] = float("-inf")
    x[5, 3] = float("nan")
    x = x.to(DEV)
    ref = _cpu_reference(x, None, 1, None, False)
    with K.quant_mode("exact"):
        got = K.quantize_activation(x, None, 1, None, False)
    assert torch.equal(got[0].cpu(), ref[0])
    torch.testing.assert_close(got[1].cpu(), ref[1], equal_nan=True, rtol=0, atol=0)


def _check_fast(x, s, block, v, deflate, got, ref, ref_input=None):
    """Kernel-1 fast path vs the CPU reference: scales to fp32 rounding (rtol 1e-5), p to fp32 accuracy, codes
    equal except ±1 flips where the reference value sits within 1e-3 of a .5 rounding boundary."""
    got_p, got_s, got_pp = (None if t is None else t.cpu() for t in got)
    ref_p, ref_s, ref_pp = ref
    k = x.shape[1]
    assert not torch.isnan(got_s).any()
    torch.testing.assert_close(got_s, ref_s, rtol=1e-5, atol=1e-30)
    if v is not None:
        torch.testing.assert_close(got_pp, ref_pp, rtol=1e-4, atol=1e-4 * ref_pp.abs().max().item())
    cg, cr = unpack_int4(got_p, k), unpack_int4(ref_p, k)
    bad = cg != cr
    if bad.any():
        assert (cg.int() - cr.int()).abs().max().item() == 1
        from qwam_hf.ops import block_hadamard

        xt = x.cpu().double() / s.cpu().double() if s is not None else x.cpu().double()
        xt = block_hadamard(xt, block)
        if v is not None:
            pv = xt @ v.cpu().double()
            if deflate:
                xt = xt - pv @ v.cpu().double().T
        q = xt / ref_s.double().repeat_interleave(32, dim=1)
        frac = (q[bad].abs() - q[bad].abs().floor() - 0.5).abs()
        assert frac.max().item() < 1e-3, f"non-tie code flips: {frac.max().item()}"
        assert int(bad.sum()) <= max(2, 1e-4 * x.shape[0] * k), f"{int(bad.sum())} tie flips"
    if (k // 32) % 2:  # pad bytes of an odd group count are zero high nibbles
        assert (got_p[:, -32:] >> 4).eq(0).all()


FAST_Q_CASES = [(1, 1024), (3, 3072), (16, 4096), (17, 14336), (64, 3072), (1000, 4096), (3, 96), (17, 160),
                (64, 1056), (5, 512 + 256), (33, 2048 + 512),
                (256, 3072), (200, 14336), (512, 1024)]  # the mid-token defaults: tile kernel, tile kernel, 4-token fast


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("m, k", FAST_Q_CASES)
def test_quantize_activation_fast_mode(m, k, dtype):
    """Kernel-1 fast path (two launches, tensor-core Hadamard, offline-folded V'); ineligible blocks fall back."""
    for i, variant in enumerate(("plain", "rotate", "asp", "svd")):
        x, s, block, v, deflate = activation_case(m, k, dtype, DEV, variant, seed=2000 * m + k + i)
        r = 0 if v is None else v.shape[1]
        ref = _cpu_reference(x, s, block, v, deflate)
        for byte in (0x00, 0xFF):
            outs = _poisoned_outputs(m, k, r, byte)
            with K.quant_mode("fast"):
                got = K.quantize_activation(x, s, block, v, deflate, out=outs)
            assert got[0].data_ptr() == outs[0].data_ptr()
            _check_fast(x, s, block, v, deflate, got, ref)


@pytest.mark.parametrize("split", [True, False])  # True: p at a counter barrier in one launch where it fits
@pytest.mark.parametrize("block_m, warps, rc, butterfly", [(1, 4, 8, False), (2, 4, 2, False), (4, 4, 16, False),
                                                        (8, 8, 1, False), (8, 8, 8, False), (16, 8, 8, False),
                                                        (1, 8, 8, True), (2, 8, 16, True), (8, 8, 8, True),
                                                        (1, 4, 16, True), (2, 4, 16, True)])  # 4-warp butterflies
@pytest.mark.parametrize("m, k, block", [(3, 3072, 1024), (17, 2048, 512), (40, 1024, 256), (9, 352, 1),
                                         (5, 1024, 1024), (70, 512, 512),  # these two: K in one program
                                         (64, 14336, 1024), (150, 3072, 1024)])  # barrier with block_m raised / none
def test_quantize_activation_fast_configs(m, k, block, block_m, warps, rc, butterfly, split):
    g = torch.Generator().manual_seed(m + k + block_m)
    x = (torch.randn(m, k, generator=g) * (1 + 20 * (torch.rand(k, generator=g) < 0.01))).to(torch.bfloat16).to(DEV)
    s = (torch.rand(k, generator=g) + 0.25).to(DEV)
    v = torch.linalg.qr(torch.randn(k, 24, generator=g, dtype=torch.float64))[0].half().to(DEV)
    cfg = K.QuantConfig(block_m=block_m, chunk=max(256, block), mode="fast", num_warps=warps, split=split,
                        rank_chunk=rc, butterfly=butterfly)
    for deflate in (True, False):
        got = K.quantize_activation(x, s, block, v, deflate, config=cfg)
        _check_fast(x, s, block, v, deflate, got, _cpu_reference(x, s, block, v, deflate))
    # the folded basis is cached per layer and refreshed after an in-place update
    v.mul_(-1.0)
    got = K.quantize_activation(x, s, block, v, True, config=cfg)
    _check_fast(x, s, block, v, True, got, _cpu_reference(x, s, block, v, True))


def _kernel1_entries() -> list[tuple[int, int, int, bool]]:
    """The (K, block, bucket, has_p) keys of the kernel-1 entries of the table in use, up to 1024 tokens."""
    return [key for key in sorted(K.default_table().quant) if key[2] <= 1024]


def test_the_table_has_kernel1_entries_to_check():
    assert len(_kernel1_entries()) >= 10, f"only {len(_kernel1_entries())} kernel-1 entries up to 1024 tokens"


@pytest.mark.parametrize("k, block, mb, has_p", _kernel1_entries(), ids=lambda v: str(v))
def test_every_kernel1_entry_of_the_table_matches_the_reference(k, block, mb, has_p):
    """Each kernel-1 entry of the tuning table in use (the shipped one, or ``QWAM_KERNEL_TUNING``: run this after a
    search) up to 1024 tokens, at its bucket's largest M and one token fewer, against the CPU reference: the
    entries the tuner picks (e.g. the 4-warp butterflies of ``--tune-what quant_layer``) are tested as shipped."""
    table = K.default_table()
    for m in sorted({mb, max(1, mb - 1)}):
        cfg = table.quant_config(m, k, block, has_p)  # as the layer runs it (a split grid that cannot fit is not)
        x, s, _, v, deflate = activation_case(m, k, torch.bfloat16, DEV, "asp" if has_p else "rotate", seed=k + m)
        got = K.quantize_activation(x, s, block, v, deflate, config=cfg)
        ref = _cpu_reference(x, s, block, v, deflate)
        if cfg.mode == "exact" and v is None:
            assert torch.equal(got[0].cpu(), ref[0]) and torch.equal(got[1].cpu(), ref[1]), (k, m, cfg)
        else:
            _check_fast(x, s, block, v, deflate, got, ref)


@pytest.mark.parametrize("bm, warps", [(16, 8), (16, 16), (8, 4), (8, 8)])
@pytest.mark.parametrize("m, k, block", [(17, 1024, 1024), (1000, 3072, 1024), (300, 1536, 512), (8192, 1024, 1024)])
def test_quantize_activation_transposed_tiles(m, k, block, bm, warps, monkeypatch):
    """QuantConfig.transposed (the 16- and 8-token tile kernel for many tokens) against the reference; with the
    host's cached smoothing reciprocals (the default) the same bits as with the in-kernel division."""
    from qwam_hf._kernels import _quant

    g = torch.Generator().manual_seed(m + k + warps + bm)
    x = (torch.randn(m, k, generator=g) * (1 + 20 * (torch.rand(k, generator=g) < 0.01))).to(torch.bfloat16).to(DEV)
    s = (torch.rand(k, generator=g) + 0.25).to(DEV)
    v = torch.linalg.qr(torch.randn(k, 24, generator=g, dtype=torch.float64))[0].half().to(DEV)
    cfg = K.QuantConfig(block_m=bm, chunk=1024, mode="fast", num_warps=warps, split=False, transposed=True)
    for deflate in (True, False):
        got = K.quantize_activation(x, s, block, v, deflate, config=cfg)
        _check_fast(x, s, block, v, deflate, got, _cpu_reference(x, s, block, v, deflate))
    with monkeypatch.context() as mp:
        mp.setattr(_quant, "smooth_reciprocal", lambda smooth: None)  # as inside a capture before any warm-up
        alt = K.quantize_activation(x, s, block, v, False, config=cfg)
    for a, b in zip(got, alt):
        assert torch.equal(a, b)
    got = K.quantize_activation(x, s, block, None, False, config=cfg)  # no branch
    _check_fast(x, s, block, None, False, got, _cpu_reference(x, s, block, None, False))


GEMM_M = [1, 3, 16, 17, 64, 1000, 8192]
GEMM_NK = [(3072, 1024), (1024, 4096), (3072, 3072), (14336, 3072), (3072, 14336), (160, 96), (1056, 1056)]


def _gemm_tol(xp, xs, wp, ws, p, up, b, k):
    xq = unpack_int4(xp, k).float() * xs.repeat_interleave(32, 1)
    wq = unpack_int4(wp, k).float() * ws.float().T.repeat_interleave(32, 1)
    bound = xq.abs() @ wq.abs().T
    if p is not None:
        bound += p.abs() @ up.float().abs()
    if b is not None:
        bound += b.float().abs()
    return bound


@pytest.mark.parametrize("m", GEMM_M)
@pytest.mark.parametrize("n, k", GEMM_NK)
def test_w4a4_gemm_matches_reference(m, n, k):
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048  # keep the float reference's memory and time bounded
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (16, False, torch.float32)]):
        args = gemm_case(m, n, k, DEV, seed=7 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        tol = 4e-6 * _gemm_tol(*args, k) + 1e-30
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.gemm_mode("exact"):
            got = K.w4a4_gemm(*args, out_dtype, out=out)
        assert got.data_ptr() == out.data_ptr()
        assert not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        if out_dtype == torch.float32:
            err = (got - ref32).abs()
            assert (err <= tol).all(), f"max err/tol {(err / tol).max().item():.3g}"
        else:
            ulp = ref32.abs() * (2.0 ** -7 if out_dtype == torch.bfloat16 else 2.0 ** -10)
            err = (got.float() - ref32).abs()
            assert (err <= tol + ulp).all(), f"max err {(err - tol - ulp).max().item():.3g}"


@pytest.mark.parametrize("split_k", [1, 2, 7])
def test_w4a4_gemm_split_k_is_deterministic(split_k):
    args = gemm_case(33, 3072, 3072, DEV, seed=split_k)
    cfg = K.GemmConfig(block_n=64, block_m=64, split_k=split_k)
    a = K.w4a4_gemm(*args, torch.float32, config=cfg)
    b = K.w4a4_gemm(*args, torch.float32, config=cfg)
    assert torch.equal(a, b)
    ref = reference.w4a4_gemm(*args, torch.float32)
    assert ((a - ref).abs() <= 4e-6 * _gemm_tol(*args, 3072)).all()


def _dequant_tol(xp, xs, wp, ws, p, up, b, k):
    """2^-10 |x̂||ŵ| (two fp16 roundings of 2^-11) + fp16 subnormal spacing + fp32 accumulation slack."""
    bound = _gemm_tol(xp, xs, wp, ws, p, up, b, k)
    wq = unpack_int4(wp, k).float() * ws.float().T.repeat_interleave(32, 1)
    sub = 2.0 ** -24 * xs.float().amax(1, keepdim=True) * wq.abs().sum(1)[None, :]
    return (2.0 ** -10 + 8e-6) * bound + sub + 1e-30


DQ_NK = [(3072, 1024), (1024, 4096), (3072, 3072), (12288, 3072), (3072, 14336), (160, 96), (1056, 1056), (200, 352)]


@pytest.mark.parametrize("m", [1, 3, 16, 17, 64, 1000])
@pytest.mark.parametrize("n, k", DQ_NK)
def test_w4a4_gemm_dequant_mode_matches_reference(m, n, k):
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (16, True, torch.float32)]):
        args = gemm_case(m, n, k, DEV, seed=11 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        tol = _dequant_tol(*args, k)
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.gemm_mode("dequant"):
            got = K.w4a4_gemm(*args, out_dtype, out=out)
        assert got.data_ptr() == out.data_ptr()
        assert not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        ulp = 0 if out_dtype == torch.float32 else ref32.abs() * (2.0 ** -7 if out_dtype == torch.bfloat16 else 2.0 ** -10)
        err = (got.float() - ref32).abs()
        assert (err <= tol + ulp).all(), f"max err/tol {(err / (tol + ulp)).max().item():.3g}"


@pytest.mark.parametrize("m", [1, 17, 1000, 8192])
@pytest.mark.parametrize("n, k", [(3072, 1024), (12288, 3072), (1056, 1056), (200, 352)])
def test_w4a4_gemm_materialize_mode_matches_reference(m, n, k):
    """mode="materialize": bf16 workspaces (one rounding each, <= 2^-8) + one cuBLAS GEMM, branch as K columns."""
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048  # keep the float reference bounded
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (5, True, torch.float16)]):
        args = gemm_case(m, n, k, DEV, seed=13 * m + n + k + i, r=r, bias=bias)
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        bound = _gemm_tol(*args, k)  # Σ|x||w| + Σ|p||u| + |b|
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        got = K.w4a4_gemm(*args, out_dtype, config=K.GemmConfig(mode="materialize"), out=out)
        assert got.data_ptr() == out.data_ptr() and not torch.isnan(got).any()
        ulp = ref32.abs() * (2.0 ** -8 if out_dtype == torch.bfloat16 else 2.0 ** -11)
        err = (got.float() - ref32).abs()
        assert (err <= (2.0 ** -7 + 1e-5) * bound + ulp + 1e-6).all(), f"max err/bound {(err / bound).max().item():.3g}"
    with K.gemm_mode("materialize"):  # the mode switch, and fp32 outputs (-> the dequant path)
        got = K.w4a4_gemm(*args, torch.float32)
    assert ((got - reference.w4a4_gemm(*args, torch.float32)).abs() <= _dequant_tol(*args, k)).all()


@pytest.mark.parametrize("rows, k, r, kw", [(8192, 3072, 32, 3104), (3072, 1024, 32, 1056), (17, 352, 5, 360),
                                             (200, 1056, 8, 1064)])
def test_materialize_workspace_tail_is_the_torch_copy(rows, k, r, kw):
    """dequant_rows_kernel's branch columns (p / Uᵀ, strided like Uᵀ) and zero padding, written in the dequantize
    launch, are bit for bit what the dequantize + torch copy_ / zero_ they replace wrote."""
    from qwam_hf._kernels import _gemm
    from qwam_hf.ops import pack_int4, quantize_groupwise

    g = torch.Generator().manual_seed(rows + k + r)
    codes, sc = quantize_groupwise(torch.randn(rows, k, generator=g).to(DEV), scale_dtype=torch.float16)
    q = pack_int4(codes)
    for tail in ((torch.randn(rows, r, generator=g) * 3).to(DEV),  # p: fp32 [rows, r]
                 (torch.randn(r, rows, generator=g) * 0.02).half().to(DEV).t()):  # Uᵀ: fp16, strided
        want = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16, device=DEV)
        _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), want, k)
        want[:, k:k + r].copy_(tail)
        want[:, k + r:].zero_()
        got = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16, device=DEV)
        _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), got, k, kw=kw, tail=tail)
        assert torch.equal(got.view(torch.int16), want.view(torch.int16))


FP8_CONFIGS = [None, dict(block_m=64, block_n=128, blocks_per_iter=1, num_warps=4, num_stages=4),
               dict(block_m=128, block_n=256, blocks_per_iter=2, num_warps=8, num_stages=3)]


@pytest.mark.parametrize("m", [1, 17, 1000, 8192])
@pytest.mark.parametrize("n, k", [(3072, 1024), (12288, 3072), (1056, 1056), (200, 352)])
@pytest.mark.parametrize("cfg", range(len(FP8_CONFIGS)))
@pytest.mark.parametrize("backend", ["auto", "triton"])
def test_w4a4_gemm_fp8_mode_matches_reference(m, n, k, cfg, backend):
    """mode="fp8": e4m3 workspaces bit-identical to their torch twin (scales over 6 decades: subnormals included),
    the GEMM equal to a float64 product of them up to the fp8 tensor core's accumulation (cuBLAS: also the bf16
    branch and a second bf16 rounding), and the documented bound against the W4A4 reference; outputs poisoned
    first. ``backend="auto"`` takes cuBLAS for the bf16 outputs with N % 16 == 0 (sm_90), Triton otherwise."""
    if m == 8192 and n * k > 3072 * 3072:
        m = 2048
    config = K.GemmConfig(mode="fp8", **FP8_CONFIGS[cfg]) if FP8_CONFIGS[cfg] else None
    for i, (r, bias, out_dtype) in enumerate([(32, True, torch.bfloat16), (0, False, torch.float16), (5, True, torch.float32)]):
        args = list(gemm_case(m, n, k, DEV, seed=17 * m + n + k + i, r=r, bias=bias))
        args[1] = args[1] * torch.logspace(-3, 3, k // 32, device=DEV)[None, :]  # activation scales over 6 decades
        ref32 = reference.w4a4_gemm(*args, torch.float32)
        bound = _gemm_tol(*args, k)
        out = torch.full((m, n), float("nan"), dtype=out_dtype, device=DEV)
        with K.fp8_backend(backend):
            used = K._fp8._backend_for(DEV, out_dtype, n)
            if config is None:
                with K.gemm_mode("fp8"):  # the mode switch: the heuristic's fp8 tiles
                    got = K.w4a4_gemm(*args, out_dtype, out=out)
            else:
                got = K.w4a4_gemm(*args, out_dtype, config=config, out=out)
        assert used == ("triton" if backend == "triton" or out_dtype != torch.bfloat16 or n % 16 else "cublas")
        assert got.data_ptr() == out.data_ptr() and not torch.isnan(got).any(), "unwritten (poisoned) outputs"
        kw = -(-k // 128) * 128
        bufs = K._runtime._Workspace.get(DEV).buffers
        xa, sx = K._fp8.fp8_operand_reference(args[0], args[1])
        wa, sw = K._fp8.fp8_operand_reference(args[2], args[3].t())
        assert torch.equal(bufs["fp8_x"][: m * kw].view(m, kw)[:, :k].float(), xa)
        assert torch.equal(bufs["fp8_w"][: n * kw].view(n, kw)[:, :k].float(), wa)
        twin = K._fp8.fp8_gemm_reference(*args, torch.float64)
        ulp = {torch.bfloat16: 2.0 ** -8, torch.float16: 2.0 ** -11, torch.float32: 0.0}[out_dtype]
        extra = 0.0
        if used == "cublas":  # the branch from bf16 operands and a second rounding of the output
            extra = ulp * twin.abs() + (2.0 ** -7 * (args[4].double().abs() @ args[5].double().abs()) if r else 0.0)
        err = (got.double() - twin).abs()
        tol = 2.0 ** -10 * bound + ulp * twin.abs() + extra + 1e-6
        assert (err <= tol).all(), f"{used} vs twin: {(err / tol).max().item():.3g}"
        xq = unpack_int4(args[0], k).float() * args[1].repeat_interleave(32, 1)
        wq = unpack_int4(args[2], k).float() * args[3].float().T.repeat_interleave(32, 1)
        sub = 2.0 ** -10 * (sx[:, None] * wq.abs().sum(1)[None, :] + xq.abs().sum(1)[:, None] * sw[None, :])
        err = (got.float() - ref32).abs()
        tol = (2.0 ** -3 + 2.0 ** -8 + 2.0 ** -10) * bound + sub + (2 if used == "cublas" else 1) * ulp * ref32.abs() + 1e-6
        assert (err <= tol).all(), f"{used} vs reference: max err/bound {(err / bound).max().item():.3g}"


DQ_CONFIGS = [
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4, kperm=True),
    dict(block_n=256, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=4, kperm=True),
    dict(block_n=64, block_m=16, split_k=8, blocks_per_iter=2, num_warps=4, num_stages=4),
    dict(block_n=256, block_m=16, split_k=3, blocks_per_iter=4, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4),
    dict(block_n=128, block_m=32, split_k=2, blocks_per_iter=8, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=64, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=128, block_m=128, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=256, block_m=128, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3),
    dict(block_n=64, block_m=16, split_k=1, blocks_per_iter=1, num_warps=2, num_stages=4),
    dict(block_n=128, block_m=16, split_k=5, blocks_per_iter=2, num_warps=2, num_stages=4),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=4, max_registers=128),
    dict(block_n=128, block_m=32, split_k=3, blocks_per_iter=2, num_warps=2, num_stages=3, kperm=False),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=4, num_warps=4, num_stages=4, online_scale=True),
    dict(block_n=128, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3, online_scale=True),
    dict(block_n=64, block_m=16, split_k=1, blocks_per_iter=1, num_warps=2, num_stages=4, online_scale=True),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=4, act_prepass=True),
    dict(block_n=128, block_m=32, split_k=3, blocks_per_iter=2, num_warps=2, num_stages=3, kperm=False,
         act_prepass=True),
    dict(block_n=128, block_m=64, split_k=1, blocks_per_iter=4, num_warps=8, num_stages=3, act_prepass=True),
    dict(block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_warps=4, num_stages=3, act_prepass=True,
         max_registers=128),
    dict(block_n=128, block_m=32, split_k=5, blocks_per_iter=2, num_warps=4, num_stages=3, act_prepass=True,
         max_registers=168),
    # the 129-1024-token candidates (kernels_candidates.mid_m_candidates): large tiles with x̂ ready
    dict(block_n=128, block_m=128, split_k=1, blocks_per_iter=2, num_warps=8, num_stages=2, act_prepass=True),
    dict(block_n=256, block_m=64, split_k=2, blocks_per_iter=2, num_warps=8, num_stages=3, act_prepass=True),
]


@pytest.mark.parametrize("cap", [0, 128])
@pytest.mark.parametrize("kperm, warps", [(True, 4), (False, 2)])
@pytest.mark.parametrize("m, n, k", [(3, 3072, 3072), (17, 1000, 4128), (64, 1024, 1024)])
def test_w4a4_gemm_act_prepass_bit_identical(kperm, warps, m, n, k, cap):
    """x̂ dequantized by a first launch: the same values and dot order as the fused loop, so the same bits; a
    register cap (``max_registers``, the tuner's candidates) changes only the machine code."""
    args = gemm_case(m, n, k, DEV, seed=3 * m + k, r=32, bias=True)
    base = dict(mode="dequant", block_n=128, block_m=16 if m <= 16 else 32, split_k=3, blocks_per_iter=2,
                num_warps=warps, num_stages=4, kperm=kperm)
    fused = K.w4a4_gemm(*args, torch.float16, config=K.GemmConfig(**base))
    out = torch.full_like(fused, float("nan"))
    got = K.w4a4_gemm(*args, torch.float16, config=K.GemmConfig(**base, act_prepass=True, max_registers=cap), out=out)
    assert torch.equal(got, fused)


def _dequant_entries() -> list[tuple[int, int, int]]:
    """The (N, K, bucket) keys of the table in use whose kernel-2 entry is in dequant mode, up to 1024 tokens."""
    table = K.default_table()
    return [key for key in sorted(table.gemm) if key[2] <= 1024 and table.gemm[key].mode == "dequant"]


def test_the_table_has_dequant_entries_to_check():
    assert len(_dequant_entries()) >= 10, f"only {len(_dequant_entries())} dequant-mode kernel-2 entries up to 1024 tokens"


@pytest.mark.parametrize("n, k, mb", _dequant_entries(), ids=lambda v: str(v))
def test_every_kernel2_dequant_entry_of_the_table_matches_the_reference(n, k, mb):
    """Each dequant-mode kernel-2 entry of the tuning table in use (the shipped one, or ``QWAM_KERNEL_TUNING``: run
    this after a search) up to 1024 tokens, at its bucket's largest M and one token fewer, against the reference
    arithmetic within the dequant bound, on a NaN-poisoned output: the tiles a search picks (e.g. the x̂-ready
    large tiles of ``kernels_candidates.mid_m_candidates``) are tested as shipped, x̂ from the pre-pass where the entry
    takes it ready. One test per entry, so that each compiles under its own timeout and xdist spreads them."""
    cfg = K.default_table().gemm[(n, k, mb)]
    for m in sorted({mb, max(1, mb - 1)}):
        args = gemm_case(m, n, k, DEV, seed=n + k + m, r=32, bias=True)
        out = torch.full((m, n), float("nan"), dtype=torch.float32, device=DEV)
        got = K.w4a4_gemm(*args, torch.float32, config=cfg, out=out)
        err = (got - reference.w4a4_gemm(*args, torch.float32)).abs()
        assert not torch.isnan(got).any() and (err <= _dequant_tol(*args, k)).all(), (n, k, m, cfg)


@pytest.mark.parametrize("cfg", DQ_CONFIGS, ids=lambda c: "-".join(f"{k[:3]}{int(v)}" for k, v in c.items()))
@pytest.mark.parametrize("m, n, k", [(17, 1056, 1056), (64, 3072, 3072), (300, 1000, 4096)])
def test_w4a4_gemm_dequant_configs(cfg, m, n, k):
    args = gemm_case(m, n, k, DEV, seed=m + n + k, r=32, bias=True)
    ref32 = reference.w4a4_gemm(*args, torch.float32)
    config = K.GemmConfig(mode="dequant", **cfg)
    out = torch.full((m, n), float("nan"), dtype=torch.float32, device=DEV)
    got = K.w4a4_gemm(*args, torch.float32, config=config, out=out)
    assert not torch.isnan(got).any()
    assert ((got - ref32).abs() <= _dequant_tol(*args, k)).all()
    if cfg["split_k"] > 1:  # deterministic split-K reduction
        assert torch.equal(got, K.w4a4_gemm(*args, torch.float32, config=config))


def test_w4a4_gemm_dequant_wide_activation_range():
    """Token scales over 12 decades and a token far outside fp16: the per-token power-of-two normalisation."""
    from qwam_hf.ops import pack_int4, quantize_groupwise

    g = torch.Generator().manual_seed(5)
    k, n, m = 3072, 1024, 20
    x = torch.randn(m, k, generator=g) * torch.logspace(-6, 6, k // 32).repeat_interleave(32)
    x[3] *= 1e6
    w = torch.randn(n, k, generator=g) * 0.05
    xc, xs = quantize_groupwise(x)
    wc, ws = quantize_groupwise(w, scale_dtype=torch.float16)
    args = tuple(t.to(DEV) for t in (pack_int4(xc), xs, pack_int4(wc), ws.T.contiguous())) + (None, None, None)
    ref32 = reference.w4a4_gemm(*args, torch.float32)
    with K.gemm_mode("dequant"):
        got = K.w4a4_gemm(*args, torch.float32)
    assert torch.isfinite(got).all()
    assert ((got - ref32).abs() <= _dequant_tol(*args, k)).all()
    for online in (False, True):  # rising scales along K: the running exponent rescales at every tile
        cfg = K.GemmConfig(mode="dequant", block_n=128, block_m=32, split_k=2, blocks_per_iter=4, num_warps=4,
                           num_stages=3, online_scale=online)
        got = K.w4a4_gemm(*args, torch.float32, config=cfg)
        assert torch.isfinite(got).all() and ((got - ref32).abs() <= _dequant_tol(*args, k)).all(), online


def test_w4a4_gemm_dequant_guard_routes_to_exact():
    """fp16 weight scales with |s|·8 > 65504 (code·s would overflow fp16) and non-fp16 scales: exact path."""
    m, n, k = 16, 256, 512
    xp, xs, wp, ws, p, up, b = gemm_case(m, n, k, DEV, seed=9)
    big = ws.clone()
    big[3, 7] = 9000.0
    assert not K.weight_scales_fit_fp16(big)
    assert K.weight_scales_fit_fp16(ws)
    for scales in (big, ws.float(), ws.to(torch.bfloat16)):
        args = (xp, xs, wp, scales, p, up, b)
        with K.gemm_mode("dequant"):
            got = K.w4a4_gemm(*args, torch.float32)
        ref = reference.w4a4_gemm(*args, torch.float32)
        assert torch.isfinite(got).all()
        assert ((got - ref).abs() <= 4e-6 * _gemm_tol(*args, k) + 1e-30).all()  # exact-path agreement
    ws.mul_(2.0)  # in-place change: the cached guard answer is recomputed (version counter)
    assert K.weight_scales_fit_fp16(ws)
    ws[0, 0] = 10000.0
    assert not K.weight_scales_fit_fp16(ws)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("m, k, n, variant", [(1, 1024, 3072, "asp"), (3, 3072, 1000, "asp"), (16, 3072, 12288, "asp"),
                                              (17, 4096, 1024, "svd"), (64, 14336, 3072, "asp"), (5, 256, 200, "plain"),
                                              (32, 14336, 3072, "asp"), (128, 3072, 12288, "asp")])
def test_quantized_linear_kernel1_emits_xhat(m, k, n, variant, dtype):
    """Kernel 1 writing kernel 2's x̂ (act_prepass): the emitted x̂ equals fp16(code · sx / 2^e[m]) of the two-call
    path's codes with one 2^e per token (the row's largest scale for one chunk, else the power of two at or below
    ||x/s||₂), and the layer output stays within the dequant bound of the reference on those codes. At M = 32 kernel 1
    runs the shipped table's configuration (2-token butterfly programs at K = 14336), at M = 64 kernel 2 two
    32-token tiles, at M = 128 both the shipped table's (kernel 2 on four 32-token tiles, since 2026-12-25)."""
    x, s, block, v, deflate = activation_case(m, k, dtype, DEV, variant, seed=5 * m + k)
    x[0] *= 300  # one token with a much larger range
    args = gemm_case(m, n, k, DEV, seed=m + n, r=v.shape[1] if v is not None else 0, bias=True)
    wp, ws, up, b = args[2], args[3], args[5], args[6]
    qcfg = K.QuantConfig(block_m=1 if m < 16 else 16, chunk=max(256, block), split=False, mode="fast", num_warps=8)
    if m == 32:
        qcfg = K.default_table().quant_config(m, k, block, True)
    gcfg = K.GemmConfig(mode="dequant", block_n=128, block_m=16 if m <= 16 else 64, split_k=4, blocks_per_iter=2,
                        num_warps=4 if m <= 16 else 8, num_stages=3, act_prepass=True)
    if m == 64:  # two token tiles of 32 reading the one x̂ (the shipped H100 entries at M = 64), 2 stages
        gcfg = K.GemmConfig(mode="dequant", block_n=128, block_m=32, split_k=8, blocks_per_iter=2, num_warps=4,
                            num_stages=2, act_prepass=True)
    if m == 128:
        qcfg, gcfg = K.default_table().quant_config(m, k, block, True), K.default_table().gemm_config(m, n, k)
    assert K._api._can_emit(m, k, block, v is not None, qcfg, gcfg)
    got = K.quantized_linear(x, s, block, v, deflate, wp, ws, up, b, torch.float32, quant_config=qcfg, gemm_config=gcfg)
    wsp = K._runtime._Workspace.get(DEV)
    kp = (k // 32 + 1) // 2 * 32
    xh, e2 = wsp.buffers["gemm_xhat"][: 2 * m * kp].clone(), wsp.buffers["emit_e2"][:m].clone()
    xp, xs, p = K.quantize_activation(x, s, block, v, deflate, config=qcfg)
    one_chunk = k <= max(256, block)
    xd = x.double() / s.double() if s is not None else x.double()
    bnd = xs.amax(1).double() if one_chunk else xd.norm(dim=1)
    want = torch.exp2(torch.floor(torch.log2(bnd)))
    assert torch.equal(e2.double(), want)
    assert torch.equal(xh.view(2, m, kp), xhat_planes(unpack_int4(xp, k), xs, e2, kperm=True))
    ref32 = reference.w4a4_gemm(xp, xs, wp, ws, p, up, b, torch.float32)
    bound = _gemm_tol(xp, xs, wp, ws, p, up, b, k)
    wq = unpack_int4(wp, k).float() * ws.float().T.repeat_interleave(32, 1)
    tol = (2.0 ** -10 + 8e-6) * bound + 2.0 ** -24 * e2[:, None] * wq.abs().sum(1)[None, :] + 1e-30
    err = (got - ref32).abs()
    assert not torch.isnan(got).any() and (err <= tol).all(), f"max err/tol {(err / tol).max().item():.3g}"


@pytest.mark.parametrize("m, k, n", [(16, 3072, 12288), (32, 3072, 14336), (64, 3072, 3072), (16, 14336, 3072)])
def test_repeated_launches_bit_identical(m, k, n):
    """Forty launches of the shipped configurations on the same inputs give the same bits, through ``w4a4_gemm`` and
    through ``quantized_linear`` (kernel 1 handing x̂ to kernel 2, what a model runs). A race between the warps of a
    program shows as a few wrong programs in some launches, not in all (two peeled K steps did that:
    docs/kernels_log.md, 2026-12-24), so one comparison of two launches can miss it."""
    x, s, block, v, deflate = activation_case(m, k, torch.bfloat16, DEV, "asp", seed=m + k)
    args = gemm_case(m, n, k, DEV, seed=7 * m + n, r=v.shape[1], bias=True)
    wp, ws, up, b = args[2], args[3], args[5], args[6]

    def same_bits(name, launch):
        first = launch()
        outs = torch.stack([launch() for _ in range(40)])
        bad = (outs != first).flatten(1).any(1)
        assert not bad.any(), f"{name}: {int(bad.sum())} of 40 launches differ from the first"
        return first

    got = same_bits("w4a4_gemm", lambda: K.w4a4_gemm(*args, torch.float32))
    same_bits("quantized_linear", lambda: K.quantized_linear(x, s, block, v, deflate, wp, ws, up, b, torch.float32))
    ref32 = reference.w4a4_gemm(*args, torch.float32)
    assert ((got - ref32).abs() <= _dequant_tol(*args, k)).all()


@pytest.mark.parametrize("k, n, tokens", [(1024, 3072, 16), (3072, 3072, 150), (1024, 3072, 256)])
def test_qwamlinear_triton_matches_reference_backend(k, n, tokens):
    """The whole layer with the shipped table / heuristics; 2 x 150 and 2 x 256 rows: the mid-token defaults
    (kernel 1's tile kernel or 4-token fast kernel, kernel 2's materialize mode)."""
    from qwam_hf import QWAMLinear
    from qwam_hf.ops import kernel_preference

    torch.manual_seed(0)
    lin = torch.nn.Linear(k, n, bias=True)
    v = torch.linalg.qr(torch.randn(k, 32, dtype=torch.float64))[0].float()
    layer = QWAMLinear.from_linear(lin, basis=v, smooth=torch.rand(k) + 0.5).to(DEV)
    x = torch.randn(2, tokens, k, device=DEV, dtype=torch.bfloat16)
    with kernel_preference("reference"):
        ref = layer(x)
    with kernel_preference("triton"):
        got = layer(x)
    assert got.dtype == torch.bfloat16 and got.shape == ref.shape
    torch.testing.assert_close(got.float(), ref.float(), rtol=2e-2, atol=2e-2 * ref.float().abs().max().item())


def test_cuda_graph_action_loop():
    from qwam_hf._kernels.graph import capture_action_loop

    args = gemm_case(32, 1024, 1024, DEV, seed=3, r=32)
    _, _, wp, ws, _, up, b = args
    K.weight_scales_fit_fp16(ws)  # (the warm-up below would do this too)
    v = torch.linalg.qr(torch.randn(1024, 32, device=DEV, dtype=torch.float64))[0].half()

    def step(x, t):
        xp, xs, p = K.quantize_activation(x, None, 1024, v, True)
        return x + 0.1 * K.w4a4_gemm(xp, xs, wp, ws, p, up, b, x.dtype)

    x0 = torch.randn(32, 1024, device=DEV, dtype=torch.bfloat16)
    loop = capture_action_loop(step, x0, num_steps=10)
    eager = x0
    for t in range(10):
        eager = step(eager, t)
    got = loop(x0)
    assert torch.equal(got, eager)
    assert torch.equal(loop(x0), eager)  # replay is repeatable (counters reset by the kernels)


@pytest.mark.parametrize("mode, backend", [("materialize", "auto"), ("fp8", "cublas"), ("fp8", "triton")])
def test_many_token_modes_replay_in_a_cuda_graph(mode, backend):
    """The workspace modes (materialize, fp8 with either GEMM back-end) captured in a CUDA graph: replays give the
    eager bits, also for a weight whose fp8 factors are first computed inside the capture (not cached there)."""
    from qwam_hf._kernels import _fp8, _runtime
    from qwam_hf._kernels.graph import capture

    m, n, k = 1000, 3072, 1024
    xp, xs, wp, ws, p, up, b = gemm_case(m, n, k, DEV, seed=77, r=32)
    fresh = ws.clone()  # never seen before the capture
    cfg = K.GemmConfig(mode=mode)
    with K.fp8_backend(backend):
        eager = K.w4a4_gemm(xp, xs, wp, ws, p, up, b, torch.bfloat16, config=cfg)
        g = capture(lambda x: K.w4a4_gemm(x, xs, wp, ws, p, up, b, torch.bfloat16, config=cfg), xp)
        graph, static_x = torch.cuda.CUDAGraph(), xp.clone()
        with torch.cuda.graph(graph):  # no warm-up with `fresh`: its factors are first computed in the capture
            out_fresh = K.w4a4_gemm(static_x, xs, wp, fresh, p, up, b, torch.bfloat16, config=cfg)
    assert torch.equal(g(xp), eager) and torch.equal(g(xp), eager)
    graph.replay()
    assert torch.equal(out_fresh, eager)
    if mode == "fp8":
        assert _runtime._cache_get(_fp8._w_factors, fresh) is _runtime._MISS  # computed in the graph, not cached


def test_programmatic_dependent_launch_changes_nothing(monkeypatch):
    """PDL (kernel 2 launched while kernel 1 runs, waiting before its first read) gives bit-identical layers, eager and in a
    CUDA graph, for one-launch (barrier / one block) and two-launch kernel-1 paths and split-K GEMMs."""
    from qwam_hf._kernels import _runtime
    from qwam_hf._kernels.graph import capture_action_loop

    for m, k, n, qsplit in [(16, 3072, 12288, True), (16, 3072, 3072, False), (64, 1024, 3072, True),
                            (1000, 3072, 1024, True)]:
        _, _, wp, ws, _, up, b = gemm_case(m, n, k, DEV, seed=k + n, r=32)
        v = torch.linalg.qr(torch.randn(k, 32, device=DEV, dtype=torch.float64))[0].half()
        s = torch.rand(k, device=DEV) + 0.5
        qcfg = K.QuantConfig(block_m=1 if m <= 64 else 16, chunk=1024, mode="fast", num_warps=4, split=qsplit)

        def step(x, t, qcfg=qcfg, v=v, s=s, wp=wp, ws=ws, up=up, b=b, n=n, k=k):
            xp, xs, p = K.quantize_activation(x, s, 1024, v, True, config=qcfg)
            y = K.w4a4_gemm(xp, xs, wp, ws, p, up, b, x.dtype)
            return x + 0.1 * y.repeat(1, -(-k // n))[:, :k]  # the next step's input: same shape as x

        x0 = torch.randn(m, k, device=DEV, dtype=torch.bfloat16)
        results = {}
        for flag in ("1", "0"):
            monkeypatch.setenv("QWAM_PDL", flag)
            assert _runtime.pdl_enabled(torch.device(DEV)) == (flag == "1" and torch.cuda.get_device_capability() >= (9, 0))
            eager = x0
            for t in range(3):
                eager = step(eager, t)
            loop = capture_action_loop(step, x0, num_steps=3)
            results[flag] = (eager, loop(x0), loop(x0))
        for a, c in zip(results["1"], results["0"]):
            assert torch.equal(a, c), (m, k, n)
        assert torch.equal(results["1"][0], results["1"][1])


@pytest.mark.parametrize("act_prepass", [False, True])
def test_layer_pdl_choice_changes_nothing(monkeypatch, act_prepass):
    """GemmConfig.pdl (the tuned per-layer choice) through quantized_linear: the same bits as without, eager and in a
    CUDA graph, with kernel 1 packing or writing x̂; QWAM_PDL=0 / 1 override it."""
    from qwam_hf._kernels import _runtime
    from qwam_hf._kernels.graph import capture_action_loop

    monkeypatch.delenv("QWAM_PDL", raising=False)
    m, k, n = 16, 3072, 12288
    _, _, wp, ws, _, up, b = gemm_case(m, n, k, DEV, seed=5, r=32)
    v = torch.linalg.qr(torch.randn(k, 32, device=DEV, dtype=torch.float64))[0].half()
    s = torch.rand(k, device=DEV) + 0.5
    qcfg = K.QuantConfig(block_m=1, chunk=1024, mode="fast", num_warps=8, split=False, butterfly=True, rank_chunk=32)
    x0 = torch.randn(m, k, device=DEV, dtype=torch.bfloat16)
    results = {}
    for pdl in (False, True):
        gcfg = K.GemmConfig(mode="dequant", block_n=128, block_m=16, split_k=4, blocks_per_iter=2, num_stages=3,
                            act_prepass=act_prepass, pdl=pdl)

        def step(x, t, gcfg=gcfg):
            y = K.quantized_linear(x, s, 1024, v, True, wp, ws, up, b, x.dtype, quant_config=qcfg, gemm_config=gcfg)
            return x + 0.1 * y[:, :k]

        assert _runtime.pdl_enabled(torch.device(DEV), pdl) == (pdl and torch.cuda.get_device_capability() >= (9, 0))
        eager = x0
        for t in range(3):
            eager = step(eager, t)
        loop = capture_action_loop(step, x0, num_steps=3)
        results[pdl] = (eager, loop(x0))
    for a, c in zip(results[True], results[False]):
        assert torch.equal(a, c)
    monkeypatch.setenv("QWAM_PDL", "0")
    assert not _runtime.pdl_enabled(torch.device(DEV), True)


@pytest.mark.parametrize("m, k, bm, rc", [(16, 3072, 1, 32), (16, 14336, 1, 16), (32, 14336, 2, 16), (5, 4096, 1, 8),
                                          (17, 2048, 16, 8)])
def test_v_before_wait_changes_nothing(monkeypatch, m, k, bm, rc):
    """QuantConfig.v_before_wait (kernel 1's main launch loads V's deflation rows before its wait for the p launch:
    one tile at 16 tokens, else the first two rank slices of one, two or four): the same bits as without, through
    quantize_activation and through quantized_linear with kernel 1 writing x̂, PDL on, eager and in a CUDA graph."""
    from qwam_hf._kernels.graph import capture_action_loop

    monkeypatch.delenv("QWAM_PDL", raising=False)
    n = 3072
    _, _, wp, ws, _, up, b = gemm_case(m, n, k, DEV, seed=k + bm, r=32)
    v = torch.linalg.qr(torch.randn(k, 32, device=DEV, dtype=torch.float64))[0].half()
    s = torch.rand(k, device=DEV) + 0.5
    gcfg = K.GemmConfig(mode="dequant", block_n=128, block_m=16 if m <= 16 else 32, split_k=4, blocks_per_iter=2,
                        num_stages=3, act_prepass=True, pdl=True)
    x0 = torch.randn(m, k, device=DEV, dtype=torch.bfloat16)
    results = {}
    for early in (False, True):
        qcfg = K.QuantConfig(block_m=bm, chunk=1024, mode="fast", num_warps=8, split=False, butterfly=bm <= 4,
                             rank_chunk=rc, v_before_wait=early)

        def step(x, t, qcfg=qcfg):
            y = K.quantized_linear(x, s, 1024, v, True, wp, ws, up, b, x.dtype, quant_config=qcfg, gemm_config=gcfg)
            return x + 0.1 * y.repeat(1, -(-k // n))[:, :k]

        eager = x0
        for t in range(3):
            eager = step(eager, t)
        results[early] = (K.quantize_activation(x0, s, 1024, v, True, config=qcfg), eager,
                          capture_action_loop(step, x0, num_steps=3)(x0))
    for a, c in zip(results[True][0], results[False][0]):
        assert torch.equal(a, c)
    assert torch.equal(results[True][1], results[False][1]) and torch.equal(results[True][2], results[False][2])


@pytest.mark.parametrize("mode, m, k, n, split", [("dequant", 16, 3072, 12288, 4), ("dequant", 32, 3072, 12288, 5),
                                                  ("dequant", 17, 1056, 1056, 3), ("exact", 3, 3072, 3072, 7)])
def test_reduce_launch_changes_nothing(monkeypatch, mode, m, k, n, split):
    """GemmConfig.reduce_launch (the split-K partials summed by split_sum_kernel instead of each tile's last program):
    the same bits, through w4a4_gemm and quantized_linear, with and without PDL, eager (40 launches, each the first
    one's bits, into a poisoned output) and in a CUDA graph."""
    from qwam_hf._kernels.graph import capture_action_loop

    x, sm, block, v, deflate = activation_case(m, k, torch.bfloat16, DEV, "asp", seed=m + k)
    args = gemm_case(m, n, k, DEV, seed=3 * m + n, r=v.shape[1], bias=True)
    wp, ws, up, b = args[2], args[3], args[5], args[6]
    base = K.GemmConfig(mode=mode, block_n=128 if mode == "dequant" else 64, block_m=16 if m <= 16 else 32,
                        split_k=split, blocks_per_iter=2, num_stages=3, act_prepass=mode == "dequant")
    want = K.w4a4_gemm(*args, torch.bfloat16, config=base)
    want_ql = K.quantized_linear(x, sm, block, v, deflate, wp, ws, up, b, torch.bfloat16, gemm_config=base)
    for pdl in ("0", "1"):
        monkeypatch.setenv("QWAM_PDL", pdl)
        cfg = dataclasses.replace(base, reduce_launch=True, pdl=pdl == "1")
        out = torch.full((m, n), float("nan"), device=DEV, dtype=torch.bfloat16)
        for i in range(40):
            got = K.w4a4_gemm(*args, torch.bfloat16, config=cfg, out=out)
            assert torch.equal(got, want), f"PDL {pdl}: launch {i} differs"
        got = K.quantized_linear(x, sm, block, v, deflate, wp, ws, up, b, torch.bfloat16, gemm_config=cfg)
        assert torch.equal(got, want_ql), f"PDL {pdl}: quantized_linear differs"

        def step_with(gcfg):
            def step(xx, t):
                y = K.quantized_linear(xx, sm, block, v, deflate, wp, ws, up, b, xx.dtype, gemm_config=gcfg)
                return xx + 0.1 * y.repeat(1, -(-k // n))[:, :k]
            return step

        loop = capture_action_loop(step_with(cfg), x, num_steps=3)
        eager = x
        for t in range(3):
            eager = step_with(base)(eager, t)
        assert torch.equal(loop(x), eager), f"PDL {pdl}: CUDA graph differs"


def test_backend_registration_and_dispatch():
    from qwam_hf.ops import dispatch

    x = torch.randn(4, 64, device=DEV)
    assert dispatch.select_backend(x, "auto").name == "triton"
    assert dispatch.select_backend(x, "triton").name == "triton"
    assert K.unsupported_reason(x) is None


def test_timeline_orders_the_launches():
    """benchmarks/kernels_timeline.py on the shipped 3072x12288 layer at M = 16 (kernel 1 in two launches, kernel 2 with
    PDL): every launch's programs stamped, each program's phases in order, and each programmatic-dependent wait
    returning only after the last program of the launch before it ended (same global timer)."""
    mod = benchmark_module("kernels_timeline")
    row = mod.timeline(3072, 12288, 16, replays=3)
    got = row["launches"]
    assert set(got) == set(mod.PHASES), got.keys()
    cfg = K.default_table().gemm_config(16, 12288, 3072, K._runtime._num_sms(DEV))
    split, _ = K._gemm._k_split(48, cfg, 12288 // cfg.block_n)
    assert got["w4a4_dq_gemm_kernel"]["programs"] == 12288 // cfg.block_n * split
    for name, st in got.items():
        phases = list(mod.PHASES[name])
        for a, b in zip(phases, phases[1:]):
            assert all(x <= y for x, y in zip(st[a], st[b])), (name, a, b, st)
    assert got["quant_fast_kernel"]["waited"][0] >= got["quant_p_partial_kernel"]["end"][2]
    assert got["w4a4_dq_gemm_kernel"]["waited"][0] >= got["quant_fast_kernel"]["end"][2]
    # where kernel 2's programs ran (%smid): counts within the launch and the GPU's SMs
    place, sms = row["placement"], K._runtime._num_sms(DEV)
    assert 0 <= place["late_beside_kernel1"] <= place["late"] <= got["w4a4_dq_gemm_kernel"]["programs"]
    assert 1 <= place["kernel1_sms"] <= sms and place["max_per_sm"] >= got["w4a4_dq_gemm_kernel"]["programs"] / sms
    if cfg.pdl and K._runtime.pdl_enabled(DEV, True):  # launched while kernel 1 runs
        assert got["w4a4_dq_gemm_kernel"]["start"][0] < got["quant_fast_kernel"]["end"][2]
