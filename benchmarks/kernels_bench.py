"""Benchmark of the Triton W4A4 kernels against cuBLAS bf16 on the same card, in the same run.

    python benchmarks/kernels_bench.py [--tune] [--out benchmarks/results] [--quick]

Every time is a ``triton.testing.do_bench`` median of CUDA-graph replays (a graph of many calls that
rotate through enough weight copies to exceed the 50 MB L2, divided by the number of calls), so weights
come from HBM ("cold") and Python launch costs are out, as in the graphed action loop. Reported:

- ``layer_x``: whole quantized layer (``quantized_linear``: kernel 1 + kernel 2 with the rank-32 branch and bias, as
  ``QWAMLinear`` runs it) vs bf16 ``F.linear``;
- ``k2_bw``: kernel 2's own bytes (packed weights + scales + branch + activations + output) / time, as a
  fraction of the measured device copy bandwidth;
- ``k1_us``: kernel 1 (smoothing, Hadamard, p, deflation, INT4, packing) alone (fast mode: two launches);
- the Fig. 5 block number of each ``full`` preset (``--fig5``): every quantized layer of one action chunk (the
  layer calls of one denoising step, traced on the meta device by ``qwam_hf.plan.action_step_calls``, x T steps)
  captured in one CUDA graph, vs the same in bf16, all quantized and as the planner mixes them.

Kernel-2 mode (``dequant`` fast path / ``exact`` int8) and kernel-1 mode (``fast`` / ``exact``) come from the
table or the heuristics; each row records the configurations used. ``--tune`` first searches launch
configurations (both modes are candidates; the search space is ``kernels_candidates.py``) for the benchmark shapes
within ``--tune-seconds`` and writes the table
(``kernels_tuning.json`` in ``--out``; copy it to ``kernels/tuning_h100.json`` to ship it). Results go to
``kernels_<card>.json`` and ``kernels_<card>.md`` in ``--out`` (card = h100, h200, ...).
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import importlib.util
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("qwam_hf") is None:  # not installed: from the checkout. Otherwise the repo root stays
    sys.path.append(str(ROOT))  # off sys.path: its kernels/ would shadow the HF `kernels` package transformers probes

from qwam_hf.eval.timing import cold_copies, device_info, graph_time_us  # noqa: E402  (CUDA-graph replays over cold weight copies)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling kernels_candidates.py, also when imported
from kernels_candidates import large_m_candidates, quant_candidates, small_m_candidates  # noqa: E402  (search space)

SHAPES = [(1024, 3072), (3072, 1024), (1024, 4096), (4096, 1024), (3072, 3072), (3072, 12288), (3072, 14336), (14336, 3072)]
MS = [16, 32, 64, 256, 1024, 8192]
RANK = 32
DEVICE = "cuda"  # (a smoke test on a CPU sets "cpu" with TRITON_INTERPRET=1 and a stub graph_time_us)


def log(*a):
    print(*a, flush=True)


def copy_bandwidth():
    import triton

    a = torch.empty(1 << 30, dtype=torch.uint8, device="cuda")
    b = torch.empty_like(a)
    t = triton.testing.do_bench(lambda: b.copy_(a), warmup=10, rep=200, return_mode="median")
    return 2 * a.numel() / (t * 1e-3)


class Layer:
    """n_copies of one quantized layer (random weights, ASP rank 32, smoothing, Hadamard, bias) + bf16 twins."""

    def __init__(self, k, n, n_bf16, n_q, gen_seed=0):
        from qwam_hf.ops import hadamard_block_size, pack_int4, quantize_groupwise

        self.k, self.n = k, n
        dev = DEVICE
        torch.manual_seed(gen_seed)
        self.w_bf16 = [torch.randn(n, k, device=dev, dtype=torch.bfloat16) * 0.02 for _ in range(n_bf16)]
        self.b = torch.randn(n, device=dev, dtype=torch.bfloat16)
        w = torch.randn(n, k, device=dev) * 0.02
        codes, scales = quantize_groupwise(w, scale_dtype=torch.float16)
        wp = pack_int4(codes)
        ws = scales.T.contiguous()
        # copies differ by a byte rotation (cheap; the kernel's time does not depend on the values)
        self.wp = [torch.roll(wp, i, 0).contiguous() for i in range(n_q)]
        self.ws = [torch.roll(ws, i, 1).contiguous() for i in range(n_q)]
        self.up = [(torch.randn(RANK, n, device=dev) * 0.02).half() for _ in range(n_q)]
        self.v = torch.linalg.qr(torch.randn(k, RANK, device=dev))[0].half()
        self.s = (torch.rand(k, device=dev) + 0.5).float()
        self.block = hadamard_block_size(k)

    def quantized(self, x, i, quant_config=None, gemm_config=None):
        """Copy ``i`` of the W4A4 layer on ``x`` as ``QWAMLinear`` runs it (``quantized_linear``; the table's configs
        unless given)."""
        import qwam_hf._kernels as K

        return K.quantized_linear(x, self.s, self.block, self.v, True, self.wp[i], self.ws[i], self.up[i], self.b,
                                  torch.bfloat16, quant_config=quant_config, gemm_config=gemm_config)

    def k2_bytes(self, m):
        g = self.k // 32
        kp = (g + 1) // 2 * 32
        w = self.n * kp + g * self.n * 2 + RANK * self.n * 2 + self.n * 2
        a = m * kp + m * g * 4 + m * RANK * 4 + m * self.n * 2
        return w + a


@contextlib.contextmanager
def _env(name, value):
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def bench_shape(k, n, ms, results, deadline=float("inf"), rep_ms=30):
    import qwam_hf._kernels as K

    n_bf16 = cold_copies(n * k * 2)
    n_q = cold_copies(n * k * 0.5625)
    L = Layer(k, n, n_bf16, n_q)
    for m in ms:
        if time.time() > deadline:
            log("  deadline reached; skipping the remaining M")
            break
        x = torch.randn(m, k, device=DEVICE, dtype=torch.bfloat16)
        mc = 24 if m <= 256 else 8
        t_bf16 = graph_time_us(lambda i: F.linear(x, L.w_bf16[i], L.b), n_bf16, min_calls=mc, rep_ms=rep_ms)

        def layer_call(i):  # the layer as QWAMLinear runs it on the GPU
            return L.quantized(x, i)

        t_layer = graph_time_us(layer_call, n_q, min_calls=mc, rep_ms=rep_ms)
        # the same layer with programmatic dependent launch (opt-in), and kernel 1 in one launch (split=True)
        with _env("QWAM_PDL", "1"):
            t_pdl = graph_time_us(layer_call, n_q, min_calls=mc, rep_ms=rep_ms)
        qcfg = K.default_table().quant_config(m, k, L.block, True)
        # the configuration the calls ran (the table's, or a forced QWAM_GEMM_MODE's heuristic)
        gcfg = K._gemm._resolve_gemm_config(m, n, k, L.ws[0], None, K._runtime._num_sms(x.device), torch.bfloat16)
        q1 = dataclasses.replace(qcfg, split=True) if qcfg.mode == "fast" else qcfg
        t_k1_1l = graph_time_us(lambda i: K.quantize_activation(x, L.s, L.block, L.v, True, config=q1), 1,
                             min_calls=mc, rep_ms=rep_ms)
        xp, xs, p = K.quantize_activation(x, L.s, L.block, L.v, True)
        t_k2 = graph_time_us(lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], p, L.up[i], L.b, torch.bfloat16), n_q,
                          min_calls=mc, rep_ms=rep_ms)
        t_k1 = graph_time_us(lambda i: K.quantize_activation(x, L.s, L.block, L.v, True), 1, min_calls=mc, rep_ms=rep_ms)
        row = dict(k=k, n=n, m=m, bf16_us=t_bf16, layer_us=t_layer, k1_us=t_k1, k2_us=t_k2,
                   layer_pdl_us=t_pdl, layer_pdl_x=t_bf16 / t_pdl, k1_one_launch_us=t_k1_1l,
                   layer_x=t_bf16 / t_layer, k2_bytes=L.k2_bytes(m), k2_tbps=L.k2_bytes(m) / (t_k2 * 1e-6) / 1e12,
                   bf16_cold_copies=n_bf16, q_cold_copies=n_q,
                   gemm_config=str(gcfg), fp8_backend=(K._fp8._backend_for(x.device, torch.bfloat16, n)
                                                       if gcfg.mode == "fp8" else None),
                   quant_config=str(K.default_table().quant_config(m, k, L.block, True)))
        results.append(row)
        log(f"  K={k:5d} N={n:5d} M={m:5d}  bf16 {t_bf16:8.2f} us  layer {t_layer:8.2f} us ({row['layer_x']:.2f}x; "
            f"PDL {t_pdl:.2f} us {row['layer_pdl_x']:.2f}x)  k1 {t_k1:6.2f} (one launch {t_k1_1l:.2f})  k2 {t_k2:8.2f} us  {row['k2_tbps']:.2f} TB/s  [{row['gemm_config']}]")
    L = None  # free the weight copies
    torch.cuda.empty_cache()


# ---------------------------------------------------------------------------------------------- tuning
def first_the_table(table_cfg, cands):
    """``cands`` with the table's current entry in front (once): a search cut short by its deadline then keeps the
    entry unless a candidate it did time beats it."""
    return [table_cfg] + [c for c in cands if c != table_cfg]


TUNE_SHAPES = [(3072, 12288), (3072, 3072), (4096, 1024), (1024, 3072), (3072, 1024), (1024, 4096), (3072, 14336), (14336, 3072)]
TUNE_MS = [16, 64, 1024, 32, 256, 8192]
TUNE_WHAT = ("quant", "quant_layer", "gemm")  # the searches --tune-what names (tune's ``what``)


def tune_order(shapes):
    """The layer shapes ``--tune`` searches: the issue's in ``TUNE_SHAPES`` priority order, then any others asked
    for with ``--shapes`` (your own WAM's layers), in their given order."""
    return [sh for sh in TUNE_SHAPES if sh in shapes] + [sh for sh in shapes if sh not in TUNE_SHAPES]


def capped(cfg, caps: str) -> list:
    """``cfg`` with each register cap of ``caps`` (``"128,168"``: ``GemmConfig.max_registers``); none for the
    materialize / fp8 modes, which take no cap."""
    if cfg.mode in ("materialize", "fp8"):
        return []
    return [dataclasses.replace(cfg, max_registers=int(c)).validate() for c in caps.split(",")]


def check_tune_only(only) -> None:
    """A ``flip:`` switch name or ``cap:`` list that cannot apply fails here, before any GPU work (ValueError)."""
    from qwam_hf._kernels._tuning import GemmConfig

    for o in only:
        if o.startswith("flip:"):
            GemmConfig().flipped(o[5:])
        elif o.startswith("cap:"):
            try:
                capped(GemmConfig(), o[4:])
            except ValueError as e:  # int() of a non-number, or a cap out of range
                raise ValueError(f"--tune-only {o!r}: give register caps 32-255 separated by commas ({e})") from None
        if o.startswith(("flip:", "cap:")) and len(only) > 1:
            raise ValueError(f"--tune-only {o!r} takes the table's entries as they are: give it alone")


FLIP_ROUNDS = 2  # the flip: / cap: modes time a table entry and its variants this many times, interleaved ...
FLIP_MIN_GAIN = 0.01  # ... and a variant replaces the entry only where it is this much faster (their fastest times)


def keep_unless_faster(entry, times, gain=FLIP_MIN_GAIN):
    """(µs, config) of the table's ``entry`` against its variants (``times``: config -> µs): the fastest variant
    where it beats the entry by more than ``gain``, else the entry (run-to-run noise does not flip a table). An
    entry that did not run leaves the fastest variant; nothing timed gives None."""
    if entry not in times:
        return min(((t, c) for c, t in times.items()), key=lambda tc: tc[0], default=None)
    t, c = min(((t, c) for c, t in times.items() if c != entry), key=lambda tc: tc[0], default=(None, None))
    return (t, c) if t is not None and t < (1 - gain) * times[entry] else (times[entry], entry)


QUANT_LAYER_TOP = 6  # kernel-1 candidates (by their time alone) that ``quant_layer`` times inside the layers
QUANT_LAYER_MIN_GAIN = 0.01  # ... and how much faster (geometric mean over the layers) a winner must be
QUANT_LAYER_ROUNDS = 2  # ... each timed this many times per layer, interleaved, its fastest time counting


def quant_layer_shortlist(alone, entry, top=QUANT_LAYER_TOP):
    """The kernel-1 candidates ``quant_layer`` times inside the layers: the table's ``entry`` first, then the
    ``top`` fastest of the others by their time alone (``alone``: config -> µs; a config that failed is absent),
    then the entry on the other warp counts among them, then the fastest alone of each footprint (tokens per
    program, warps, tile kernel or not) not yet in the list."""
    others = sorted((t, str(c), c) for c, t in alone.items() if c != entry)
    short = [entry] + [c for _, _, c in others[:top]]
    # and the entry on other warp counts, and the fastest of each footprint (tokens per program x warps): what a
    # program leaves of the SM for kernel 2's beside it counts in the layer (K = 14336, M = 32 / 64 on the H100)
    short += [c for c in alone if c not in short and dataclasses.replace(c, num_warps=entry.num_warps) == entry]
    for _, _, c in others:
        if all((c.block_m, c.num_warps, c.transposed) != (s.block_m, s.num_warps, s.transposed) for s in short):
            short.append(c)
    return short


def pick_by_layers(times, entry, min_gain=QUANT_LAYER_MIN_GAIN):
    """The kernel-1 config whose layers are fastest together: ``times`` maps config -> {layer: µs}; each config is
    scored by the geometric mean over the layers of its time / the ``entry``'s time there (every layer the entry
    was timed on counts alike; a config missing one of them is not scored). The best score wins only if it is at
    least ``min_gain`` below 1 (the entry's own score), else the entry stays. Returns ``(config, scores)``."""
    base = times.get(entry, {})
    scores = {}
    for cfg, row in times.items():
        if base and all(n in row for n in base):
            scores[cfg] = math.exp(sum(math.log(row[n] / base[n]) for n in base) / len(base))
    best = min((s, str(c), c) for c, s in scores.items()) if scores else None
    if best is None or best[0] > 1 - min_gain:
        return entry, scores
    return best[2], scores


def pdl_round(best, timed, time_one):
    """The kernel-2 search's winner ``best`` (µs, config) against itself with ``pdl`` flipped, where that switch
    applies and the flipped config was not among the ``timed`` candidates (they leave it as the heuristic sets it;
    twice on the H100 the winner was faster with PDL on: 3072x12288 and 14336x3072 at M = 64, 2026-12-25).
    ``time_one(config)`` -> (µs, config) or None (failed, or past the deadline). Returns the faster of the two (the
    winner on a tie)."""
    alt = best[1].flipped("pdl")
    if alt is None or alt in timed:
        return best
    other = time_one(alt)
    return other if other is not None and other[0] < best[0] else best


def tune(shapes, ms, deadline, table=None, what=("quant", "gemm"), only=(), fp8=False):
    """Greedy search under a wall-clock budget, M values in the given priority order, starting from ``table``.

    Kernel 1 first (cheap: no weight copies): every input width K of ``shapes`` at each M; then kernel 2, every
    shape at each M, timed inside the whole layer (after kernel 1 with its tuned config, so the PDL overlap of
    the two counts). Every candidate is a CUDA graph over cold weight copies (rep 8 ms); compiles are shared
    across shapes (same constexprs), so the first shape pays most of them. Entries that are not searched keep
    their value in ``table``; each search times the entry ``table`` already has first (:func:`first_the_table`), so
    one cut short keeps it unless a timed candidate beats it. Stops starting candidates at ``deadline``.
    ``only``: kernel-2 candidates whose text contains every one of these strings (each may list alternatives split
    by ``|``; e.g. ``act_prepass=True``), timed against the table's current entry;
    ``("flip:<field>",)``: the entry against itself with that switch flipped (``act_prepass``: at M <= 64 kernel 1
    then writes x̂ for kernel 2, see ``quantized_linear``; ``pdl``: programmatic dependent launch; ``reduce_launch``:
    the split-K sum as a second launch; ``tma``: the weight bytes through a TMA descriptor).
    ``("cap:128,168",)``: the entry against itself with each of these ``max_registers`` (exact / dequant entries).
    Both time the entry and its variants ``FLIP_ROUNDS`` times, interleaved, and keep the entry unless a variant is
    ``FLIP_MIN_GAIN`` faster (:func:`keep_unless_faster`).
    Otherwise the winner is then timed with ``pdl`` flipped too (:func:`pdl_round`) and the faster one kept.
    ``"quant_layer"`` in ``what``: kernel 1 chosen by the layers that run it instead of by its time alone. For
    each M and input width K, every candidate is timed alone, then the table's entry and the
    :func:`quant_layer_shortlist` inside the whole layer of every shape with that K (each with the table's
    kernel-2 entry: whether kernel 1 hands x̂ over, and the PDL overlap, count; ``QUANT_LAYER_ROUNDS``
    interleaved rounds, the fastest counting), and :func:`pick_by_layers` keeps the config those layers run
    fastest together.
    """
    import qwam_hf._kernels as K
    from qwam_hf._kernels import _tuning
    from qwam_hf._kernels._tuning import TuningTable

    check_tune_only(only)

    table = table if table is not None else TuningTable()
    table.device = torch.cuda.get_device_name() if DEVICE == "cuda" else DEVICE
    log_rows = []

    def time_each(cands, timer, label):
        """config -> µs for each of ``cands`` timed before the deadline (a config that fails is left out)."""
        times = {}
        for cfg in cands:
            if time.time() > deadline:
                break
            try:
                t = timer(cfg)
            except Exception as e:  # a config that does not compile (e.g. out of shared memory)
                log(f"    {cfg}: failed {type(e).__name__}: {str(e)[:120]}")
                continue
            log_rows.append(dict(label, config=str(cfg), us=t))
            times[cfg] = min(t, times.get(cfg, t))
        return times

    def best_of(cands, timer, label):
        times = time_each(cands, timer, label)
        return min(((t, c) for c, t in times.items()), key=lambda tc: tc[0], default=None)

    def k1_alone(L, x):
        """The timer of kernel 1 alone on ``x`` with ``L``'s branch and smoothing, config -> µs."""
        return lambda cfg: graph_time_us(lambda i: K.quantize_activation(x, L.s, L.block, L.v, True, config=cfg), 1,
                                         min_calls=8, rep_ms=8)

    if "quant" in what:
        for m, k in itertools.product(ms, dict.fromkeys(k for k, _ in shapes)):
            if time.time() > deadline:
                break
            L = Layer(k, 256, 1, 1)  # the activation path only needs the branch and the smoothing
            x = torch.randn(m, k, device=DEVICE, dtype=torch.bfloat16)
            best = best_of(first_the_table(table.quant_config(m, k, L.block, True), quant_candidates(m, k, L.block)),
                           k1_alone(L, x), dict(kernel=1, k=k, m=m))
            if best is not None:
                table.quant[(k, L.block, _tuning.m_bucket(m), True)] = best[1]
                log(f"  quant K={k} M={m}: best {best[0]:.2f} us {best[1]}")
        _tuning.default_table.cache_clear()
    if "quant_layer" in what:
        for m, k in itertools.product(ms, dict.fromkeys(k for k, _ in shapes)):
            if time.time() > deadline:
                break
            ns = [n for kk, n in shapes if kk == k]
            L0 = Layer(k, 256, 1, 1)
            x = torch.randn(m, k, device=DEVICE, dtype=torch.bfloat16)
            key = (k, L0.block, _tuning.m_bucket(m), True)
            entry = table.quant_config(m, k, L0.block, True)
            alone = time_each(first_the_table(entry, quant_candidates(m, k, L0.block)), k1_alone(L0, x),
                              dict(kernel=1, k=k, m=m))
            times = {}
            for n in ns:
                torch.cuda.empty_cache()
                L = Layer(k, n, 1, cold_copies(n * k * 0.5625))
                gcfg = table.gemm_config(m, n, k)
                # interleaved rounds, the fastest of each config's counting
                in_layer = time_each(quant_layer_shortlist(alone, entry) * QUANT_LAYER_ROUNDS,
                                     lambda cfg: graph_time_us(lambda i: L.quantized(x, i, cfg, gcfg), len(L.wp),
                                                               min_calls=16, rep_ms=8),
                                     dict(kernel="1-in-layer", k=k, n=n, m=m))
                for cfg, t in in_layer.items():
                    times.setdefault(cfg, {})[n] = t
                del L
            best, scores = pick_by_layers(times, entry)
            for cfg, sc in scores.items():
                log_rows.append(dict(kernel="1-in-layer-score", k=k, m=m, config=str(cfg), score=sc,
                                     entry=cfg == entry, chosen=cfg == best))
            table.quant[key] = best
            log(f"  quant K={k} M={m} by layers {ns}: {'kept' if best == entry else 'new'} {best} "
                f"(score {scores.get(best, 1.0):.3f})")
        _tuning.default_table.cache_clear()
    if "gemm" in what:
        layers = {}
        against_itself = len(only) == 1 and only[0].startswith(("flip:", "cap:"))  # the table's entries only
        for m, (k, n) in itertools.product(ms, shapes):
            if time.time() > deadline:
                log("  tuning deadline reached")
                break
            if (k, n) not in layers:
                layers.clear()
                torch.cuda.empty_cache()
                layers[(k, n)] = Layer(k, n, 1, cold_copies(n * k * 0.5625))
            L = layers[(k, n)]
            x = torch.randn(m, k, device=DEVICE, dtype=torch.bfloat16)
            qcfg = table.quant_config(m, k, L.block, True)
            cur = table.gemm_config(m, n, k)
            if against_itself and only[0].startswith("flip:"):  # the table's entry against itself, one switch flipped
                cands = [cur] + [c for c in [cur.flipped(only[0][5:])] if c is not None]
            elif against_itself:  # ... and with each register cap ("cap:")
                cands = [cur] + [c for c in capped(cur, only[0][4:]) if c != cur]
            else:
                triton_fp8 = K._fp8._backend_for(torch.device(DEVICE), torch.bfloat16, n) == "triton"
                cands = (small_m_candidates(m, n, k) if m <= 64 else large_m_candidates(m, n, k, fp8, triton_fp8))
                if only:
                    cands = [c for c in cands if all(any(a in str(c) for a in o.split("|")) for o in only)]
                cands = first_the_table(cur, cands)

            def timer(cfg):
                return graph_time_us(lambda i: L.quantized(x, i, qcfg, cfg), len(L.wp),
                                     min_calls=8 if m >= 1024 else 16, rep_ms=8)

            label = dict(kernel=2, k=k, n=n, m=m)
            if against_itself:  # interleaved rounds, and the entry kept unless a variant is clearly faster
                best = keep_unless_faster(cur, time_each(cands * FLIP_ROUNDS, timer, label))
            else:
                best = best_of(cands, timer, label)
                if best is not None:
                    best = pdl_round(best, cands, lambda cfg: best_of([cfg], timer, dict(label, round="pdl")))
            if best is not None:
                table.gemm[(n, k, _tuning.m_bucket(m))] = best[1]
                log(f"  gemm K={k} N={n} M={m}: best layer {best[0]:.2f} us {best[1]}")
        layers.clear()
        torch.cuda.empty_cache()
    return table, log_rows


# ---------------------------------------------------------------------------------------------- Fig. 5 block
FIG5_FAMILIES = ("fastwam", "imagewam", "lingbot")
PAPER_FIG5 = {"fastwam": 1.06, "imagewam": 1.56, "lingbot": 1.41}  # the paper's Fig. 5 speedups (L40S, Triton)


def fig5_plan(family, preset="full", speed_table=None):
    """What the Fig. 5 block of ``family`` runs: the quantized layers one denoising step of its action path
    calls (``qwam_hf.plan.action_step_calls``, traced on the meta device for ``full``: upstream shapes and
    token counts), the number of steps T, and the layers the planner keeps in bf16 at their own rows
    (``layers_slower_than_bf16`` with the shipped speed table of this card -- the H100's where none ships for it
    -- or ``speed_table`` / ``$QWAM_SPEED_TABLE``); ``table``: the path of the table used."""
    import qwam_hf.wams as W
    from qwam_hf.plan import action_step_calls, action_step_rows, layers_slower_than_bf16, load_speed_table

    model = W.from_preset(family, preset)
    calls = action_step_calls(model)
    table = speed_table if isinstance(speed_table, dict) else load_speed_table(speed_table)
    keep = set(layers_slower_than_bf16(model, tokens=action_step_rows(model, calls=calls), speed_table=table))
    bias = {c.name: model.get_submodule(c.name).bias is not None for c in calls}
    return dict(calls=calls, steps=int(model.config.num_inference_steps), keep=keep, bias=bias,
                table=str(table.get("path", "<dict>")))


def _replay_ms(g, min_reps=5, budget_s=1.0):
    """Median ms of >= min_reps replays of graph ``g`` (about ``budget_s`` of replays), CUDA events around each."""
    g.replay()
    torch.cuda.synchronize()
    times = []
    t_end = time.time() + budget_s
    while len(times) < min_reps or (time.time() < t_end and len(times) < 200):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        g.replay()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    times.sort()
    return times[len(times) // 2]


def _table_name(path):
    """``"shipped speed_h200.json"`` for a table that ships in ``kernels/``, else the path as given."""
    p = Path(path)
    return f"shipped {p.name}" if p.parent.name in ("kernels", "_kernels") else str(p)


def fig5_block(family="fastwam"):
    """The paper's Fig. 5 number for ``family``'s ``full`` preset: every quantized layer one action chunk calls
    (T steps of :func:`fig5_plan`'s layer calls, random weights, ASP rank 32, smoothing, Hadamard, the upstream
    bias), captured as one CUDA graph per precision, against the same calls in bf16 -- all quantized, and the
    planner's mix (the layers the speed table says are slower kept in bf16)."""
    import qwam_hf._kernels as K

    plan = fig5_plan(family)
    calls, steps, keep = plan["calls"], plan["steps"], plan["keep"]
    layers = {}  # one bf16 twin and one quantized copy per distinct layer: the block streams every weight once
    for i, c in enumerate(calls):
        if c.name not in layers:
            layers[c.name] = Layer(c.in_features, c.out_features, 1, 1, gen_seed=i)
    bias = {name: L.b if plan["bias"][name] else None for name, L in layers.items()}
    xs = {(c.in_features, c.rows): torch.randn(c.rows, c.in_features, device=DEVICE, dtype=torch.bfloat16)
          for c in calls}

    def run(quantized):
        for _ in range(steps):
            for c in calls:
                L, x, b = layers[c.name], xs[(c.in_features, c.rows)], bias[c.name]
                if quantized(c.name):
                    K.quantized_linear(x, L.s, L.block, L.v, True, L.wp[0], L.ws[0], L.up[0], b, torch.bfloat16)
                else:
                    F.linear(x, L.w_bf16[0], b)

    variants = (("bf16", lambda name: False), ("qwam", lambda name: True), ("planner", lambda name: name not in keep))
    out = {}
    for name, quantized in variants:
        run(quantized)  # compiles every configuration and runs the per-weight checks before the capture
        torch.cuda.synchronize()
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            run(quantized)
        out[name + "_ms"] = _replay_ms(g)
        del g
        torch.cuda.empty_cache()
    quantized_calls = [c for c in calls if c.name not in keep]

    def q_bytes(L):  # packed codes, fp16 group scales, the branch's V and U = V^T W~ in fp16
        return L.wp[0].numel() + L.ws[0].numel() * 2 + L.up[0].numel() * 2 + L.v.numel() * 2
    out.update(
        family=family, preset="full", steps=steps, layer_calls_per_step=len(calls),
        shapes={f"{k}x{n}@{m}": v for (k, n, m), v in sorted(collections.Counter(
            (c.in_features, c.out_features, c.rows) for c in calls).items())},
        speedup=out["bf16_ms"] / out["qwam_ms"], planner_speedup=out["bf16_ms"] / out["planner_ms"],
        planner_kept_bf16=len(keep), planner_speed_table=_table_name(plan["table"]),
        planner_quantized_weight_share=sum(c.in_features * c.out_features for c in quantized_calls)
        / sum(c.in_features * c.out_features for c in calls),
        bf16_weight_bytes=sum(L.w_bf16[0].numel() * 2 for L in layers.values()),
        qwam_weight_bytes=sum(map(q_bytes, layers.values())),
        planner_weight_bytes=sum(L.w_bf16[0].numel() * 2 if name in keep else q_bytes(L) for name, L in layers.items()),
        paper_speedup_l40s=PAPER_FIG5.get(family))
    log(f"  Fig.5 block ({family} full action path, {len(calls)} layer calls x T={steps}): bf16 {out['bf16_ms']:.3f} ms, "
        f"Q-WAM {out['qwam_ms']:.3f} ms ({out['speedup']:.2f}x), planner mix {out['planner_ms']:.3f} ms "
        f"({out['planner_speedup']:.2f}x, {len(keep)} of {len(layers)} layers kept in bf16)")
    layers = xs = None  # free the weights
    torch.cuda.empty_cache()
    return out


def plot_fig5(res, path):
    """The Fig. 5 bars of ``res["fig5"]`` as a PNG (skipped, with a note, where matplotlib is missing)."""
    try:
        from qwam_hf.eval.plots import plot_block_latency

        log(f"  Fig.5 plot: {plot_block_latency(res['fig5'], path, res['device'])}")
    except ImportError as e:
        log(f"  Fig.5 plot skipped: {e}")


def markdown(res):
    lines = [f"Card: {res['device']} (sm_{res['capability'][0]}{res['capability'][1]}, {res['num_sms']} SMs), "
             f"torch {res['torch']}, triton {res['triton']}; measured copy bandwidth {res['copy_tbps']:.2f} TB/s."]
    if res["rows"]:
        lines += ["", "| K x N | M | bf16 µs | Q layer µs | layer vs bf16 | with PDL vs bf16 | kernel 1 µs | k1, one launch | "
                  "kernel 2 µs | kernel 2 TB/s | % of copy BW | modes (k1/k2) |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]

    def mode(cfg):
        return cfg.split("mode='")[1].split("'")[0] if "mode='" in cfg else "?"

    for r in res["rows"]:
        pdl = f"{r['layer_pdl_x']:.2f}x" if r.get("layer_pdl_x") else "–"
        k1b = f"{r['k1_one_launch_us']:.2f}" if r.get("k1_one_launch_us") else "–"
        lines.append(f"| {r['k']}x{r['n']} | {r['m']} | {r['bf16_us']:.2f} | {r['layer_us']:.2f} | {r['layer_x']:.2f}x | "
                     f"{pdl} | {r['k1_us']:.2f} | {k1b} | {r['k2_us']:.2f} | {r['k2_tbps']:.2f} | {100 * r['k2_tbps'] / res['copy_tbps']:.0f}% | "
                     f"{mode(r['quant_config'])}/{mode(r['gemm_config'])} |")
    if res.get("fig5"):
        lines += ["", "Fig. 5 block: every quantized layer of one action chunk of each `full` preset (the layer calls of one "
                  "denoising step traced on the meta device, x T steps; random weights, one CUDA graph per precision). "
                  "Planner: the layers the speed table says are slower kept in bf16.", "",
                  "| preset | layer calls / step | T | bf16 ms | W4A4+ASP ms | vs bf16 | planner mix ms | vs bf16 | kept bf16 "
                  "| weights quantized | paper (L40S) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for fam, f in res["fig5"].items():
            lines.append(f"| {fam} | {f['layer_calls_per_step']} | {f['steps']} | {f['bf16_ms']:.3f} | {f['qwam_ms']:.3f} | "
                         f"{f['speedup']:.2f}x | {f['planner_ms']:.3f} | {f['planner_speedup']:.2f}x | "
                         f"{f['planner_kept_bf16']} | {100 * f['planner_quantized_weight_share']:.0f}% | "
                         f"{f['paper_speedup_l40s']:.2f}x |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--tune", action="store_true", help="search launch configs first and use/write the table")
    ap.add_argument("--tune-seconds", type=float, default=150)
    ap.add_argument("--tune-ms", default=",".join(map(str, TUNE_MS)), help="M values to search, in priority order")
    ap.add_argument("--tune-what", default="quant,gemm",
                    help="kernels to search: quant (kernel 1, timed alone), quant_layer (kernel 1, timed inside the "
                         "layers of each K: the table's kernel-2 entries stay), gemm (kernel 2)")
    ap.add_argument("--tune-only", default="",
                    help="kernel-2 candidates containing all these strings (';'-separated, '|' between alternatives), e.g. "
                         "act_prepass=True or 'num_stages=2|block_m=32'; "
                         "flip:act_prepass / flip:pdl / flip:reduce_launch / flip:kperm / flip:tma: each table entry "
                         "against itself with that switch flipped; cap:128,168: ... with each register cap (max_registers)")
    ap.add_argument("--tune-fp8", action="store_true",
                    help="also search kernel 2's opt-in fp8 mode at M > 64 (coarser error bound; docs/kernels_design.md)")
    ap.add_argument("--base-table", default=None,
                    help="start the search from this table (entries not searched are kept), e.g. kernels/tuning_h100.json")
    ap.add_argument("--quick", action="store_true", help="fewer shapes and M values")
    ap.add_argument("--ms", default=None, help="only these M values (comma-separated), e.g. 16,32,64")
    ap.add_argument("--shapes", default=None, help="only these layer shapes KxN (comma-separated), e.g. 3072x12288,3072x3072")
    ap.add_argument("--no-fig5", action="store_true")
    ap.add_argument("--fig5", default=",".join(FIG5_FAMILIES),
                    help="presets of the Fig. 5 block (comma-separated; default all three)")
    ap.add_argument("--fig5-only", action="store_true", help="only the Fig. 5 block, no layer rows")
    ap.add_argument("--deadline", type=float, default=1e9,
                    help="wall-clock budget in seconds for the whole run (tuning + benchmark + Fig. 5)")
    args = ap.parse_args(argv)
    t0 = time.time()
    try:
        check_tune_only(tuple(o for o in args.tune_only.split(";") if o))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    bad_what = sorted(set(args.tune_what.split(",")) - set(TUNE_WHAT))
    if bad_what:
        raise SystemExit(f"--tune-what: unknown {bad_what}; choose from {', '.join(TUNE_WHAT)} (comma-separated)")

    import qwam_hf._kernels as K
    from qwam_hf._kernels import _tuning

    if not torch.cuda.is_available() or not K.is_available():
        raise SystemExit(f"needs a supported CUDA GPU and Triton: {K.triton_import_error() or 'no CUDA GPU'}")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    shapes = SHAPES if not args.quick else [(3072, 3072), (4096, 1024), (3072, 12288)]
    ms = MS if not args.quick else [16, 64, 1024]
    if args.ms:
        ms = [int(v) for v in args.ms.split(",") if v]
    if args.shapes:
        shapes = [tuple(int(v) for v in t.lower().split("x")) for t in args.shapes.split(",") if t]
    res = dict(**device_info(),
               command="python benchmarks/kernels_bench.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               env={v: os.environ[v] for v in ("QWAM_GEMM_MODE", "QWAM_QUANT_MODE", "QWAM_FP8_BACKEND", "QWAM_PDL",
                                               "QWAM_KERNEL_TUNING") if v in os.environ},
               timing="triton.testing.do_bench median of CUDA-graph replays, rotating cold weight copies (3x the L2, qwam_hf.eval.timing)",
               rank=RANK, rows=[])
    card = res["card"]
    json_path, md_path = out_dir / f"kernels_{card}.json", out_dir / f"kernels_{card}.md"
    res["copy_tbps"] = copy_bandwidth() / 1e12
    log(f"{res['device']}  copy {res['copy_tbps']:.2f} TB/s")
    end = t0 + args.deadline
    if args.tune:
        tune_end = min(time.time() + args.tune_seconds, end - 20)  # the tuning stops starting candidates here
        base = _tuning.TuningTable.load(args.base_table) if args.base_table else None
        tune_ms = [int(v) for v in args.tune_ms.split(",") if v]
        table, tune_rows = tune(tune_order(shapes), tune_ms, tune_end, base,
                                tuple(args.tune_what.split(",")), tuple(o for o in args.tune_only.split(";") if o),
                                fp8=args.tune_fp8)
        table.save(out_dir / "kernels_tuning.json")
        (out_dir / "kernels_tuning_log.json").write_text(json.dumps(tune_rows, indent=1))
        _tuning.default_table.cache_clear()
        os.environ["QWAM_KERNEL_TUNING"] = str(out_dir / "kernels_tuning.json")
        res["tuning_table"] = "kernels_tuning.json (searched in this run)"
        log(f"  tuning done after {time.time() - t0:.0f} s: {len(table.gemm)} gemm / {len(table.quant)} quant entries")
    # priority order: the small-M rows of every shape first (the targets), then large M
    prio = [m for m in (16, 64, 1024, 32, 256, 8192) if m in ms] + [m for m in ms if m not in (16, 64, 1024, 32, 256, 8192)]
    groups = [prio[:2], prio[2:3], prio[3:]]
    fig5 = [] if args.no_fig5 else [f for f in args.fig5.split(",") if f]
    bad = sorted(set(fig5) - set(FIG5_FAMILIES))
    if bad:
        raise SystemExit(f"--fig5: unknown preset(s) {bad}; choose from {list(FIG5_FAMILIES)}")
    reserve = 60 * len(fig5)  # seconds kept for the Fig. 5 blocks (three graph captures each)
    if args.fig5_only:
        groups = []
    for group in groups:
        for k, n in shapes:
            if not group or time.time() > end - reserve:
                continue
            bench_shape(k, n, group, res["rows"], deadline=end - reserve)
            json_path.write_text(json.dumps(res, indent=1))
    res["rows"].sort(key=lambda r: (r["k"], r["n"], r["m"]))
    for i, fam in enumerate(fig5):
        if time.time() > end - 60 * (len(fig5) - i) + 20:
            log(f"  Fig.5 block {fam}: skipped, deadline")
            continue
        res.setdefault("fig5", {})[fam] = fig5_block(fam)
        json_path.write_text(json.dumps(res, indent=1))
    res["wall_s"] = time.time() - t0
    json_path.write_text(json.dumps(res, indent=1))
    if res.get("fig5"):
        plot_fig5(res, out_dir / f"kernels_{card}_fig5.png")
    md = markdown(res)
    md_path.write_text(md)
    log(md)


if __name__ == "__main__":
    main()
