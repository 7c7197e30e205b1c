"""GPU tests of the whole layer: kernel 1 handing kernel 2 its operand (``quantized_linear``), ``QWAMLinear`` on the
Triton backend, CUDA-graph replay, and the launch options (PDL, V before the wait, the summing launch) that must not
change a bit; plus the timeline bench's ordering of the launches.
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
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _gpu import dequant_tol, gemm_tol, require_cuda_and_triton  # noqa: E402
from _kernel_cases import activation_case, benchmark_module, gemm_case, xhat_planes  # noqa: E402

DEV = require_cuda_and_triton()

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
    bound = gemm_tol(xp, xs, wp, ws, p, up, b, k)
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
    assert ((got - ref32).abs() <= dequant_tol(*args, k)).all()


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
