"""Run the Triton kernels in the Triton CPU interpreter (TRITON_INTERPRET=1) on small shapes vs the reference.

Executed by test_kernels_interpreter.py in a subprocess (the interpreter flag must be set before Triton loads).
The interpreter has no libdevice, inline PTX or fused fma, so it exercises the portable twins of those
three spots (magic-number rounding, shift/mask unpack, plain int->float); the GPU tests cover the rest.
"""
import dataclasses
import os
import sys

os.environ["TRITON_INTERPRET"] = "1"
import torch  # noqa: E402
import triton.runtime.interpreter as _interp  # noqa: E402

_orig = _interp._patch_lang_tensor


def _patched(tensor, scope):  # numpy >= 2.4 refuses int() of a 1-element array (scalars are (1,) here)
    _orig(tensor, scope)
    scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.reshape(-1)[0]))


_interp._patch_lang_tensor = _patched

from qwam_hf._kernels import _api as A  # noqa: E402
from qwam_hf._kernels import _gemm, _quant, _runtime  # noqa: E402
from qwam_hf._kernels import _fp8  # noqa: E402
from qwam_hf._kernels._tuning import GemmConfig, QuantConfig  # noqa: E402
from qwam_hf.ops import pack_int4, quantize_groupwise, unpack_int4, reference as R  # noqa: E402

torch.manual_seed(0)
fails = []
for m, k, block, use_s, r, deflate, split in [
    (3, 96, 32, False, 0, False, True), (5, 160, 32, True, 0, False, False), (17, 128, 64, True, 16, True, False),
    (4, 256, 256, True, 0, False, True), (2, 128, 128, True, 8, False, False), (16, 64, 64, False, 16, True, True),
    (7, 1056, 32, True, 0, False, True), (5, 256, 128, True, 32, True, False), (3, 128, 64, True, 8, False, False),
]:
    x = torch.randn(m, k) * 3
    x[0, 0] = 0.0
    s = torch.rand(k) + 0.5 if use_s else None
    v = torch.linalg.qr(torch.randn(k, r))[0].half() if r else None
    cfg = QuantConfig(block_m=16 if r and m > 8 else 4, chunk=max(64, block), split=split, num_warps=4)
    xp, xs, p = _quant._quant_launch(x, s, block, v, deflate, cfg)
    rp, rs, rpp = R.quantize_activation(x, s, block, v, deflate)
    if r == 0 and not (torch.equal(xp, rp) and torch.equal(xs, rs)):
        fails.append(("quant", m, k, block))
    if r and ((xs - rs).abs().max() > 1e-5 * rs.abs().max() or (p - rpp).abs().max() > 1e-4):
        fails.append(("quant-p", m, k, block))
for m, n, k, r, bias, split, bm, bn, pf in [
    (3, 48, 96, 0, False, 1, 16, 32, True), (17, 64, 160, 8, True, 3, 16, 16, True),
    (5, 40, 128, 16, True, 2, 16, 32, False), (33, 32, 64, 0, True, 1, 32, 16, True),
    (6, 16, 128, 8, True, 2, 128, 16, False),  # block_m 128: epilogue operands loaded after the loop
]:
    x = torch.randn(m, k)
    w = torch.randn(n, k)
    xc, xsc = quantize_groupwise(x)
    wc, wsc = quantize_groupwise(w, scale_dtype=torch.float16)
    xp, wp, wsg = pack_int4(xc), pack_int4(wc), wsc.T.contiguous()
    p = torch.randn(m, r) if r else None
    up = torch.randn(r, n).half() if r else None
    b = torch.randn(n).to(torch.bfloat16) if bias else None
    cfg = GemmConfig(block_n=bn, block_m=bm, split_k=split, prefetch=pf, num_warps=4)
    y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32, cfg)
    yr = R.w4a4_gemm(xp, xsc, wp, wsg, p, up, b, torch.float32)
    if not ((y - yr).abs().max() <= 1e-5 * yr.abs().max()):
        fails.append(("gemm", m, n, k))
    # the split-K partials summed by a second launch: the same bits (in every output dtype)
    for od in (torch.float32, torch.bfloat16) if split > 1 else ():
        y1 = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, od, cfg)
        y2 = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, od, dataclasses.replace(cfg, reduce_launch=True))
        if not torch.equal(y1, y2):
            fails.append(("gemm-reduce-launch-not-bit-identical", m, n, k, str(od)))



def dequant_case(m, n, k, r, bias, far_token=True):
    """Packed operands with activation scales spread over 6 decades (the per-token power-of-two
    normalisation), the reference output and Σ|x||w| of the dequantized operands (xq, wq)."""
    x = torch.randn(m, k) * torch.logspace(-3, 3, k // 32).repeat_interleave(32)
    if far_token:
        x[0] *= 1e4  # a token far outside the fp16 range before normalisation
    w = torch.randn(n, k)
    xc, xsc = quantize_groupwise(x)
    wc, wsc = quantize_groupwise(w, scale_dtype=torch.float16)
    xp, wp, wsg = pack_int4(xc), pack_int4(wc), wsc.T.contiguous()
    p = torch.randn(m, r) if r else None
    up = torch.randn(r, n).half() if r else None
    b = torch.randn(n).to(torch.bfloat16) if bias else None
    yr = R.w4a4_gemm(xp, xsc, wp, wsg, p, up, b, torch.float32)
    xq = unpack_int4(xp, k).float() * xsc.repeat_interleave(32, 1)
    wq = unpack_int4(wp, k).float() * wsg.float().T.repeat_interleave(32, 1)
    return (xp, xsc, wp, wsg, p, up, b), yr, xq, wq


# kernel 2, dequant mode: fp16 operands (one rounding each, <= 2^-11 relative) -> error <= ~2^-10 of |x||w|
def dequant_tol(xq, wq, xsc):
    """The dequant-mode bound (docs/kernels.md) per output element, and Σ|x||w| itself."""
    bound = xq.abs() @ wq.abs().T
    sub = 2.0 ** -24 * xsc.amax(1, keepdim=True) * wq.abs().sum(1)[None, :]  # fp16 subnormal spacing
    return 2.0 ** -10 * bound + sub + 1e-6 * bound, bound


def launch_with(name, fn, xp, xsc, wp, wsg, p, up, b, cfg):
    """Kernel 2's fp32 launch with the launch helper ``_gemm.<name>`` replaced by ``fn`` (restored after)."""
    orig = getattr(_gemm, name)
    setattr(_gemm, name, fn)
    try:
        return _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32, cfg)
    finally:
        setattr(_gemm, name, orig)


evens = set()
for case, (m, n, k, r, bias, split, bm, bn, nb, kperm) in enumerate([
    (3, 48, 96, 0, False, 1, 16, 32, 2, True), (17, 64, 160, 8, True, 3, 16, 16, 1, False),
    (5, 40, 128, 16, True, 2, 16, 32, 2, True), (33, 32, 64, 0, True, 1, 32, 16, 4, False),
    (20, 70, 352, 4, True, 2, 32, 64, 4, True), (2, 16, 544, 0, False, 2, 16, 16, 8, False),
    (3, 16, 2112, 4, True, 1, 16, 16, 2, False),  # 68 groups in one split: the pre-pass loop (GP = 0)
    (5, 24, 192, 8, True, 2, 128, 16, 2, False),  # block_m 128: epilogue operands loaded after the loop
    (5, 64, 256, 8, True, 2, 16, 32, 2, True),  # all in range, x̂ ready: the mask-free loop (EVEN)
    (17, 32, 512, 0, False, 2, 32, 16, 2, False),  # EVEN with a loop of two steps per split
]):
    (xp, xsc, wp, wsg, p, up, b), yr, xq, wq = dequant_case(m, n, k, r, bias)
    tol, bound = dequant_tol(xq, wq, xsc)
    fused = None
    # exponent pre-pass / running exponent (scales rise along K here) / activations dequantized by a first launch
    # (the pre-pass on three cases: split K with and without kperm, and the looped exponent pre-pass)
    for online, prepass in ((False, False), (True, False)) + (((False, True),) if case in (1, 4, 6, 8, 9) else ()):
        cfg = GemmConfig(block_n=bn, block_m=bm, split_k=split, num_warps=4, mode="dequant", blocks_per_iter=nb,
                         kperm=kperm, online_scale=online, act_prepass=prepass)
        y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32, cfg)
        if not ((y - yr).abs() <= tol).all():
            fails.append(("gemm-dequant", m, n, k, online, float(((y - yr).abs() / (bound + 1e-30)).max())))
        if not online and not prepass:
            fused = y
        if prepass and not torch.equal(y, fused):  # same x̂ and 2^e, same dot order
            fails.append(("gemm-dequant-act-prepass-not-bit-identical", m, n, k, float((y - fused).abs().max())))
        if split > 1 and not torch.equal(y, _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32,
                                                                dataclasses.replace(cfg, reduce_launch=True))):
            fails.append(("gemm-dequant-reduce-launch-not-bit-identical", m, n, k, online, prepass))
        # 0-2 K steps peeled out of the loop (weights loaded before the PDL wait), up to the split's steps: the
        # same bits
        nblk = _runtime._packed_width(k) // 32
        split_, bps_ = _gemm._k_split(nblk, cfg, -(-n // bn) * -(-m // bm))
        steps = -(-bps_ // nb)
        for alt in sorted({min(a, steps) for a in range(3)} - {_gemm._peel(bps_, cfg)}):
            y_alt = launch_with("_peel", lambda bps, c, a=alt: a, xp, xsc, wp, wsg, p, up, b, cfg)
            if not torch.equal(y, y_alt):
                fails.append(("gemm-dequant-peel-not-bit-identical", m, n, k, online, prepass, alt))
        # the weight bytes through a TMA tensor descriptor (zeros past the tensor, as the masked loads): the same bits
        if not _runtime.tma_weights(wp.device, wp, True):
            fails.append(("gemm-dequant-tma-not-taken", m, n, k))
        elif not torch.equal(y, _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32,
                                                    dataclasses.replace(cfg, tma=True))):
            fails.append(("gemm-dequant-tma-not-bit-identical", m, n, k, online, prepass))
        # the mask-free loop where every load is in range, or the masked one: the same bits
        if _gemm._even(n, k // 32, nblk, split_, bps_, cfg):
            evens.add(case)
            if not torch.equal(y, launch_with("_even", lambda *a: False, xp, xsc, wp, wsg, p, up, b, cfg)):
                fails.append(("gemm-dequant-even-not-bit-identical", m, n, k, online, prepass))
if evens != {8, 9}:  # the two EVEN cases above, and only they
    fails.append(("gemm-dequant-even-cases", sorted(evens)))
# kernel 2, materialize mode: bf16 workspaces (one rounding each, <= 2^-8 on the GPU; the interpreter truncates:
# <= 2^-7) + one bf16 GEMM, the branch as r extra K columns; bf16 / fp16 outputs (fp32: the dequant path)
for m, n, k, r, bias, out_dtype in [(3, 48, 96, 0, False, torch.bfloat16), (17, 70, 352, 8, True, torch.bfloat16),
                                     (40, 33, 2112, 5, True, torch.float16), (1, 16, 64, 32, False, torch.float16)]:
    (xp, xsc, wp, wsg, p, up, b), yr, xq, wq = dequant_case(m, n, k, r, bias, far_token=False)
    bound = xq.abs() @ wq.abs().T + (p.abs() @ up.float().abs() if r else 0)
    for out in (None, torch.full((m, n), float("nan"), dtype=out_dtype)):
        y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, out_dtype, GemmConfig(mode="materialize"), out)
        if not (y.dtype == out_dtype and (out is None or y.data_ptr() == out.data_ptr())
                and ((y.float() - yr).abs() <= 2.0 ** -6 * bound + 2.0 ** -8 * yr.abs() + 1e-6).all()):
            fails.append(("gemm-materialize", m, n, k, r, float(((y.float() - yr).abs() / (bound + 1e-30)).max())))
    y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32, GemmConfig(mode="materialize"))  # -> dequant
    if not ((y - yr).abs() <= 2.0 ** -9 * bound + 1e-6).all():
        fails.append(("gemm-materialize-fp32", m, n, k))
# the materialize workspaces: codes, the branch columns (p / Uᵀ, here strided like Uᵀ) and the zero padding in one
# launch per operand; the interpreter rounds fp32 -> bf16 by truncation, the GPU to nearest (the GPU test checks that)
for rows, k, r, kw in [(5, 96, 3, 104), (17, 352, 8, 360), (3, 64, 32, 96)]:
    codes, sc = quantize_groupwise(torch.randn(rows, k), scale_dtype=torch.float16)
    q = pack_int4(codes)
    tail = torch.randn(r, rows).t() * 3
    want = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16)
    _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), want, k, kw=kw)  # codes, zeros from k on
    got = torch.full((rows, kw), float("nan"), dtype=torch.bfloat16)
    _gemm._dequant_rows(q, sc, sc.stride(0), sc.stride(1), got, k, kw=kw, tail=tail)
    t = got[:, k:k + r].float()
    trunc = (tail.contiguous().view(torch.int32) & -65536).view(torch.float32)
    if not (torch.equal(got[:, :k], want[:, :k]) and torch.equal(got[:, k + r:], want[:, k + r:])
            and not got[:, k + r:].float().abs().sum() and ((t == tail.to(torch.bfloat16).float()) | (t == trunc)).all()):
        fails.append(("materialize-workspace-tail", rows, k, r, kw))
# kernel 2, fp8 mode: e4m3 workspaces bit-identical to their torch twin (the interpreter's fp32 -> e4m3 cast is
# bypassed by the kernel's portable rounding), the GEMM equal to a float64 product of them up to fp32
# accumulation, and within the documented bound of the reference
for m, n, k, r, bias, out_dtype, bm, bn, nb in [(5, 40, 96, 8, True, torch.float32, 16, 32, 1),
                                                  (33, 70, 352, 0, False, torch.bfloat16, 32, 64, 2)]:
    (xp, xsc, wp, wsg, p, up, b), yr, xq, wq = dequant_case(m, n, k, r, bias, far_token=False)
    xsc[1] = 0.0  # an all-zero token: S = 1, a zero row
    xsc[2, ::3] *= 2.0 ** -12  # groups deep in e4m3's subnormal range
    yr = R.w4a4_gemm(xp, xsc, wp, wsg, p, up, b, torch.float32)
    xq = unpack_int4(xp, k).float() * xsc.repeat_interleave(32, 1)
    bound = xq.abs() @ wq.abs().T
    cfg = GemmConfig(mode="fp8", block_m=bm, block_n=bn, blocks_per_iter=nb, num_warps=4, num_stages=2)
    out = torch.full((m, n), float("nan"), dtype=out_dtype)
    y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, out_dtype, cfg, out)
    ye = _fp8.fp8_gemm_reference(xp, xsc, wp, wsg, p, up, b, torch.float64)
    kw = -(-k // 128) * 128
    bufs = _runtime._Workspace.get(xp.device).buffers
    xw, ww = bufs["fp8_x"][: m * kw].view(m, kw), bufs["fp8_w"][: n * kw].view(n, kw)
    xa, sx = _fp8.fp8_operand_reference(xp, xsc)
    wa, sw = _fp8.fp8_operand_reference(wp, wsg.t())
    ulp = 2.0 ** -7 if out_dtype == torch.bfloat16 else 2.0 ** -10 if out_dtype == torch.float16 else 0.0  # (truncating)
    sub = 2.0 ** -10 * (sx[:, None] * wq.abs().sum(1)[None, :] + xq.abs().sum(1)[:, None] * sw[None, :])
    if not (torch.equal(xw[:, :k].float(), xa) and torch.equal(ww[:, :k].float(), wa)
            and (xw[:, k:].float() == 0).all() and (ww[:, k:].float() == 0).all()):
        fails.append(("gemm-fp8-workspaces", m, n, k))
    if not (y.data_ptr() == out.data_ptr() and ((y.double() - ye).abs() <= 1e-5 * bound + ulp * ye.abs() + 1e-6).all()):
        fails.append(("gemm-fp8-vs-twin", m, n, k, float(((y.double() - ye).abs() / (bound + 1e-30)).max())))
    if not ((y.float() - yr).abs() <= (2.0 ** -3 + 2.0 ** -8) * bound + sub + ulp * yr.abs() + 1e-5).all():
        fails.append(("gemm-fp8-bound", m, n, k, float(((y.float() - yr).abs() / (bound + 1e-30)).max())))
# dequant-mode guard: weight scales whose code*scale could overflow fp16 go to the exact path
x = torch.randn(4, 128)
w = torch.randn(24, 128) * 1e5
xc, xsc = quantize_groupwise(x)
wc, wsc = quantize_groupwise(w, scale_dtype=torch.float16)
assert wsc.float().abs().max() * 8 > 65504
xp, wp, wsg = pack_int4(xc), pack_int4(wc), wsc.T.contiguous()
cfg = GemmConfig(block_n=16, block_m=16, split_k=1, mode="dequant", blocks_per_iter=2)
assert not _gemm.weight_scales_fit_fp16(wsg)
y = _gemm._gemm_launch(xp, xsc, wp, wsg, None, None, None, torch.float32, cfg)
yr = R.w4a4_gemm(xp, xsc, wp, wsg, None, None, None, torch.float32)
if not ((y - yr).abs().max() <= 1e-5 * yr.abs().max() and torch.isfinite(y).all()):
    fails.append(("guard", float((y - yr).abs().max())))
# kernel 1, fast mode: two launches, tensor-core Hadamard (H_A ⊗ H_C), offline-folded V' = diag(s)^-1 H V;
# codes may differ from the reference by one only at near-ties, scales to fp32 rounding
from qwam_hf.ops import block_hadamard  # noqa: E402

FAST_CASES = [  # rc: rank slice of the CUDA-core p / deflation (block_m < 16); bf: butterfly rotation
    (3, 1024, 1024, True, 32, True, 1, 8, False), (17, 2048, 1024, True, 32, True, 4, 2, False),
    (5, 512, 512, True, 16, False, 2, 16, False), (16, 256, 256, False, 8, True, 16, 8, False),
    (7, 352, 1, True, 32, True, 2, 32, False), (4, 1024, 1024, True, 0, False, 8, 8, False),
    (9, 96, 1, False, 0, False, 8, 1, False), (300, 1024, 1024, True, 16, True, 8, 8, False),  # p over 2-chunk ranges
    (20, 2048, 1024, True, 32, True, 16, 8, False),  # 16-token tiles: partials as one tile, tensor-core deflation
    (6, 3072, 1024, True, 32, True, 8, 1, False),  # one-token rank slices over three chunks' partials
    (3, 1024, 1024, True, 32, True, 1, 8, True), (6, 3072, 1024, True, 32, True, 2, 8, True),
    (5, 512, 512, True, 16, False, 2, 16, True), (16, 256, 256, False, 8, True, 16, 8, True),
]
FAST_CASES = [c + (False,) for c in FAST_CASES] + [  # tr: the transposed tile kernel (16 or 8 tokens)
    (20, 2048, 1024, True, 32, True, 16, 8, False, True), (33, 1024, 1024, True, 24, True, 16, 8, False, True),
    (5, 1536, 512, False, 16, False, 16, 8, False, True), (17, 1024, 1024, True, 0, False, 16, 8, False, True),
    # 8-token tiles: the deflation's dot over p padded with zero rows
    (20, 2048, 1024, True, 32, True, 8, 8, False, True), (13, 1536, 512, True, 16, True, 8, 8, False, True),
    (9, 1024, 1024, False, 0, False, 8, 8, False, True),
]
for m, k, block, use_s, r, deflate, bm, rc, bf, tr in FAST_CASES:
    g = torch.Generator().manual_seed(m * k)
    x = torch.randn(m, k, generator=g) * (1 + 20 * (torch.rand(k, generator=g) < 0.01))
    s = torch.rand(k, generator=g) + 0.25 if use_s else None
    v = torch.linalg.qr(torch.randn(k, r, generator=g, dtype=torch.float64))[0].half() if r else None
    cfg = QuantConfig(block_m=bm, chunk=max(256, block), mode="fast", num_warps=4, rank_chunk=rc, butterfly=bf,
                      transposed=tr)
    xp, xs, p = _quant._quant_launch(x, s, block, v, deflate, cfg)
    rp_, rs, rpp = R.quantize_activation(x, s, block, v, deflate)
    cg, cr = unpack_int4(xp, k), unpack_int4(rp_, k)
    ok = ((xs - rs).abs() <= 1e-5 * rs.abs()).all() and (not r or (p - rpp).abs().max() <= 1e-5 * rpp.abs().max())
    bad = cg != cr
    if bad.any():
        xt = block_hadamard(x.double() / s.double() if s is not None else x.double(), block)
        if r:
            pv = xt @ v.double()
            xt = xt - pv @ v.double().T if deflate else xt
        q = (xt / rs.double().repeat_interleave(32, 1))[bad]
        ok = ok and (cg.int() - cr.int()).abs().max() == 1 and ((q.abs() - q.abs().floor() - 0.5).abs() < 1e-3).all()
    if not ok:
        fails.append(("quant-fast", m, k, block, r, bf, tr))
# QuantConfig.v_before_wait (V's deflation rows loaded before the main launch's wait for the p launch): the same bits
# as without, at one tile (16 tokens) and at one, two and four rank slices (the first two loaded early)
for m, k, block, bm, rc in [(3, 3072, 1024, 1, 32), (5, 2048, 1024, 1, 16), (4, 1536, 512, 2, 8), (17, 2048, 1024, 16, 8)]:
    g = torch.Generator().manual_seed(m + k)
    x = torch.randn(m, k, generator=g)
    s = torch.rand(k, generator=g) + 0.25
    v = torch.linalg.qr(torch.randn(k, 32, generator=g, dtype=torch.float64))[0].half()
    cfg = QuantConfig(block_m=bm, chunk=block, mode="fast", num_warps=4, rank_chunk=rc, butterfly=bm <= 4, split=False)
    got = _quant._quant_launch(x, s, block, v, True, dataclasses.replace(cfg, v_before_wait=True))
    if not all(torch.equal(a, c) for a, c in zip(got, _quant._quant_launch(x, s, block, v, True, cfg))):
        fails.append(("v-before-wait", m, k, block, bm, rc))
# the whole layer with kernel 1 writing kernel 2's x̂ (quantized_linear, act_prepass): x̂ planes bit for bit against
# the packed codes of the two-call path with one 2^e per token (the row's largest scale when K is one chunk, else
# the power of two at or below ||x/s||₂), and the output within the dequant bound of the reference on those codes
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _kernel_cases import xhat_planes  # noqa: E402

EMIT_CASES = [  # m, n, k, block, smooth, r, deflate, block_m, rank slice, butterfly, kperm
    (3, 48, 1024, 1024, True, 32, True, 1, 8, False, True),  # K in one chunk: 2^e from the row's largest scale
    (5, 40, 3072, 1024, True, 32, True, 2, 16, False, False),  # three chunks: 2^e from the p launch's ||x/s||₂
    (4, 24, 512, 512, False, 16, False, 4, 16, True, True), (6, 32, 768, 256, True, 8, True, 2, 8, True, False),
    (2, 16, 256, 256, True, 0, False, 1, 8, False, True),  # no branch
    (17, 40, 2048, 1024, True, 16, True, 16, 8, False, True),  # 16-token tiles: tensor-core deflation
    # more than 64 tokens (kernel 2's search offers x̂-ready 32-token tiles up to 128): three token tiles, the last partial
    (70, 40, 2048, 1024, True, 32, True, 4, 16, True, True),
]
for m, n, k, block, use_s, r, deflate, bm, rc, bf, kperm in EMIT_CASES:
    g = torch.Generator().manual_seed(7 * m + k)
    x = torch.randn(m, k, generator=g) * (1 + 20 * (torch.rand(k, generator=g) < 0.01))
    x[0] *= 1e3  # one token far outside the fp16 range before its normalisation
    s = torch.rand(k, generator=g) + 0.25 if use_s else None
    v = torch.linalg.qr(torch.randn(k, r, generator=g, dtype=torch.float64))[0].half() if r else None
    w = torch.randn(n, k, generator=g)
    wc, wsc = quantize_groupwise(w, scale_dtype=torch.float16)
    wp, wsg = pack_int4(wc), wsc.T.contiguous()
    up = (torch.randn(r, n, generator=g) * 0.1).half() if r else None
    b = torch.randn(n, generator=g).to(torch.bfloat16)
    qcfg = QuantConfig(block_m=bm, chunk=max(256, block), mode="fast", num_warps=4, rank_chunk=rc, butterfly=bf)
    gcfg = GemmConfig(block_n=16, block_m=32 if m > 32 else 16, split_k=2, num_warps=4, mode="dequant",
                      blocks_per_iter=2, kperm=kperm, act_prepass=True)
    if not A._can_emit(m, k, block, r > 0, qcfg, gcfg):
        fails.append(("emit-not-taken", m, k, block))
        continue
    y = A.quantized_linear(x, s, block, v, deflate, wp, wsg, up, b, torch.float32, quant_config=qcfg, gemm_config=gcfg)
    ws = _runtime._Workspace.get(torch.device("cpu"))
    xh, e2 = ws.buffers["gemm_xhat"][: 2 * m * (k // 64 + (k % 64 > 0)) * 32].clone(), ws.buffers["emit_e2"][:m].clone()
    xp, xs, p = _quant._quant_launch(x, s, block, v, deflate, qcfg)  # the two-call path's codes (same kernel-1 config)
    one_chunk = k <= max(256, block)
    bnd = xs.amax(1) if one_chunk else ((x.double() / s.double()) if use_s else x.double()).norm(dim=1).float()
    want_e2 = torch.exp2(torch.floor(torch.log2(bnd.double()))).float()
    if not torch.equal(e2, want_e2):
        fails.append(("emit-e2", m, k, block, e2.tolist(), want_e2.tolist()))
    if not torch.equal(xh.view(2, m, -1), xhat_planes(unpack_int4(xp, k), xs, e2, kperm)):
        fails.append(("emit-xhat", m, k, block))
    yr = R.w4a4_gemm(xp, xs, wp, wsg, p, up, b, torch.float32)
    xq = unpack_int4(xp, k).float() * xs.repeat_interleave(32, 1)
    wq = unpack_int4(wp, k).float() * wsg.float().T.repeat_interleave(32, 1)
    bound = xq.abs() @ wq.abs().T
    tol = 2.0 ** -10 * bound + 2.0 ** -24 * e2[:, None] * wq.abs().sum(1)[None, :] + 1e-6 * bound + 1e-6
    if not ((y - yr).abs() <= tol).all():
        fails.append(("emit-layer", m, n, k, block, float(((y - yr).abs() / (bound + 1e-30)).max())))
    # the weight bytes through a TMA descriptor in the layer a model runs: the same bits
    yt = A.quantized_linear(x, s, block, v, deflate, wp, wsg, up, b, torch.float32, quant_config=qcfg,
                            gemm_config=dataclasses.replace(gcfg, tma=True))
    if not torch.equal(yt, y):
        fails.append(("emit-layer-tma-not-bit-identical", m, n, k, block))
    # without act_prepass: the two kernels in turn, the same bits as calling them one after the other
    g2 = dataclasses.replace(gcfg, act_prepass=False)
    y2 = A.quantized_linear(x, s, block, v, deflate, wp, wsg, up, b, torch.float32, quant_config=qcfg, gemm_config=g2)
    if not torch.equal(y2, _gemm._gemm_launch(xp, xs, wp, wsg, p, up, b, torch.float32, g2)):
        fails.append(("layer-two-calls", m, n, k, block))
# every kernel-2 entry of the shipped H100 tuning table (split-K / tile / blocks-per-iteration combinations that
# the GPU tests' parametrisation may not hold), at its own K, a token count inside its M bucket and two N tiles
# minus a few rows: the same bounds as above (dequant: 2^-10 of |x||w|; exact: fp32 accumulation)
from qwam_hf._kernels import _tuning  # noqa: E402

_tuning.default_table.cache_clear()
for (n, k, m), cfg in sorted(_tuning.default_table().gemm.items()):
    if cfg.mode == "materialize":  # cuBLAS after a dequantize: covered by the materialize cases above
        continue
    torch.manual_seed(n + k + m)
    (xp, xsc, wp, wsg, p, up, b), yr, xq, wq = dequant_case(m - 1, 2 * cfg.block_n - 5, k, 32, True, far_token=False)
    y = _gemm._gemm_launch(xp, xsc, wp, wsg, p, up, b, torch.float32, cfg)
    if cfg.mode == "dequant":
        ok = ((y - yr).abs() <= dequant_tol(xq, wq, xsc)[0]).all()
    else:
        ok = (y - yr).abs().max() <= 1e-5 * yr.abs().max()
    if not ok:
        fails.append(("shipped-table", n, k, m, cfg.mode, cfg.split_k))
# benchmarks/kernels_readpat.py's load-only kernel: each pattern reads every weight byte once (strided as kernel 2,
# tile-contiguous, the empty grid reads none)
import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "kernels_readpat_for_test", Path(__file__).resolve().parents[2] / "benchmarks" / "kernels_readpat.py")
_rp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_rp)
w = torch.randint(0, 256, (64, 192), dtype=torch.uint8)
for case in (dict(bn=32, bw=32, steps=3, split=2), dict(bn=16, bw=64, steps=3, split=1)):
    for contig, empty in ((False, False), (True, False), (False, True)):
        out = torch.full((64 * 8,), -1, dtype=torch.int32)
        _rp.launch(dict(case, contig=contig, empty=empty, stages=2), w, out)
        got = int(out[: (64 // case["bn"]) * case["split"]].to(torch.int64).sum())
        if got != (0 if empty else int(w.to(torch.int64).sum())):
            fails.append(("readpat", case["bn"], contig, empty, got))
print("FAILS", fails)
sys.exit(1 if fails else 0)
