"""GPU tests of kernel 1 (``quantize_activation``) against the reference arithmetic (qwam_hf.ops.reference).

The reference is evaluated on the CPU: on CUDA, torch computes ``amax / 7`` (a CPU-scalar divisor) as
``amax * (1/7)``, which can differ by one ulp from the IEEE division that the reference means (and that the
CPU and the kernel compute). Kernel 1 codes/scales are bit-identical to the reference when there is no branch (same
fp32 operations in the same order: IEEE ``x / s``, the reference's butterflies, ``div_rn``, ``rint``). With a branch,
``p`` is a tf32x3 dot (fp32-accurate, another summation order), so a code may flip by one where the reference value
sits within rounding of a .5 tie: those flips are counted and checked to be ties.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

import qwam_hf._kernels as K
from qwam_hf.ops import reference, unpack_int4

pytestmark = pytest.mark.gpu
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _gpu import require_cuda_and_triton  # noqa: E402
from _kernel_cases import activation_case  # noqa: E402

DEV = require_cuda_and_triton()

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
    n = len(_kernel1_entries())
    assert n >= 10, f"only {n} kernel-1 entries up to 1024 tokens"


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
