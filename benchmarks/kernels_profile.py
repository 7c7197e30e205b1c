"""Where the time of the two W4A4 kernels goes: one diagnostic GPU run that splits each kernel into its parts.

    python benchmarks/kernels_profile.py --deadline 150 --out $OUT        # GPU box, one device call
    TRITON_INTERPRET=1 python benchmarks/kernels_profile.py --dry-run      # CPU: same code paths, tiny shapes

Shapes K x N in {1024x3072, 3072x1024, 3072x12288}, M in {16, 64} (``--quick``: 1024x3072 and 3072x12288 at
M = 16, tiers 0-1). Every row is timed twice: ``graph_us`` (``qwam_hf.eval.timing.graph_time_us``: CUDA-graph replay of
>= 24 back-to-back calls, ``triton.testing.do_bench`` median, i.e. GPU time without Python) and ``eager_us``
(CUDA events around the same >= 24 calls launched from Python, median of >= 20 repeats: launch latency plus
GPU time). Weights rotate through cold copies (> 160 MB, like ``kernels_bench.py``); kernel 1 uses one copy of
its inputs (as the bench) plus one row rotating 64 copies.

Rows (``kernel`` field): ``floor`` (empty Triton launch, a Triton read / copy kernel over kernel 2's bytes,
cuBLAS bf16 ``F.linear``, the whole quantized layer); ``k1`` (the fast path through the API, each of its launches
replayed alone, constexpr / argument variants of the recorded launches, block_m / num_warps, Hadamard block 1,
exact mode; at video-token M (1024, 8192: tier 0) the table's configuration against ``QuantConfig.transposed``
and the whole layer / kernel 2 against ``GemmConfig(mode="materialize")`` and the opt-in ``mode="fp8"`` (each of its
GEMM back-ends), with cuBLAS bf16 and, from compute capability 8.9, cuBLAS's fp8 GEMM at the same M);
``k2`` (tuned and other configurations, split_k, blocks_per_iter, num_stages, kperm, block_m,
branch / bias off, exact mode, and two *diagnostic* replays with wrong numbers: one K iteration per program and
no split-K reduction). Launches are recorded from the real launch helpers (``qwam_hf._kernels._quant``, ``_gemm``, ``_fp8``) and
replayed with overrides, so nothing is re-implemented. Each row also keeps the compiled kernels' registers,
spills, shared memory and static PTX instruction counts.

Rows run in priority tiers (0: what the next decision needs, 1: attribution ladders, 2: sweeps) and the
``--deadline`` is checked between rows; JSON is rewritten as rows arrive. Output:
``kernels_profile_<card>.json`` / ``.md`` in ``--out`` (card = h100, h200, ... ; ``cpu`` for ``--dry-run``).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

if "--dry-run" in sys.argv:  # the interpreter flag must be set before Triton is imported
    os.environ.setdefault("TRITON_INTERPRET", "1")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import kernels_bench as KB  # noqa: E402  (timing helpers, Layer, cold_copies)
import kernels_candidates as KC  # noqa: E402  (the search's split rules)
from qwam_hf.eval.timing import device_info  # noqa: E402

try:
    import triton
    import triton.language as tl
except Exception:  # noqa: BLE001 - the script says so in main()
    triton = None

SHAPES = [(1024, 3072), (3072, 1024), (3072, 12288)]
MS = [16, 64]
DRY_SHAPES = [(256, 64), (768, 96)]  # K = one Hadamard block (p in the main launch) / three blocks (p launch)
DRY_MS = [2]
LARGE_M = [1024, 8192]  # video-token M: the opt-in large-M paths (tier 0)
DRY_LARGE_M = [20]
TIERS = (0, 1, 2)
PTX_PATTERNS = (  # static counts in the PTX (not dynamic: loop bodies count once)
    ("wgmma", "wgmma.mma_async"), ("wgmma_wait", "wgmma.wait_group"), ("mma_sync", "mma.sync"),
    ("ldmatrix", "ldmatrix"), ("ld_shared", "ld.shared"), ("st_shared", "st.shared"), ("bar_sync", "bar.sync"),
    ("barrier_sync", "barrier.sync"), ("fence_proxy", "fence.proxy.async"), ("cp_async", "cp.async."),
    ("ld_global", "ld.global"), ("st_global", "st.global"), ("atom", "atom."), ("shfl", "shfl.sync"),
)

log = KB.log


# ---------------------------------------------------------------------------------------------- floors
if triton is not None:
    @triton.jit
    def _empty_kernel(x_ptr):
        pass

    @triton.jit
    def _read_kernel(src_ptr, dst_ptr, n, BLOCK: tl.constexpr):
        """Reads BLOCK int32 per program, writes one sum per program (a read-bandwidth floor)."""
        offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        v = tl.load(src_ptr + offs, mask=offs < n, other=0)
        tl.store(dst_ptr + tl.program_id(0), tl.sum(v, axis=0))

    @triton.jit
    def _copy_kernel(src_ptr, dst_ptr, n, BLOCK: tl.constexpr):
        offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        m = offs < n
        tl.store(dst_ptr + offs, tl.load(src_ptr + offs, mask=m, other=0), mask=m)

FLOOR_BLOCK = 4096  # int32 per program: 16 KB


def k1_bytes(k, m):
    """Kernel 1's own traffic: x (bf16) in; packed codes, scales, p out; Vᵀ (fp16) and V' (fp32) read."""
    g = k // 32
    kp = (g + 1) // 2 * 32
    return m * k * 2 + m * kp + m * g * 4 + m * KB.RANK * 4 + KB.RANK * k * (2 + 4)


# ---------------------------------------------------------------------------------------------- setup
def _kernels():
    """``qwam_hf._kernels`` (installed, or ``kernels/`` of this checkout loaded under that name)."""
    try:
        import qwam_hf._kernels as K
    except ModuleNotFoundError:
        import importlib.util

        spec = importlib.util.spec_from_file_location(
            "qwam_hf._kernels", ROOT / "kernels" / "__init__.py", submodule_search_locations=[str(ROOT / "kernels")])
        K = importlib.util.module_from_spec(spec)
        sys.modules["qwam_hf._kernels"] = K
        spec.loader.exec_module(K)
    return K


def _patch_interpreter():
    """numpy >= 2.4 refuses int() of a 1-element array (the interpreter's scalars are (1,)); as in the tests."""
    import triton.runtime.interpreter as interp

    if getattr(interp, "_qwam_profile_patched", False):
        return
    orig = interp._patch_lang_tensor

    def patched(tensor, scope):
        orig(tensor, scope)
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.reshape(-1)[0]))

    interp._patch_lang_tensor = patched
    interp._qwam_profile_patched = True


# ---------------------------------------------------------------------------------------------- launches
class Launch:
    """One recorded kernel launch (grid, arguments, launch options), replayable with overrides by name."""

    def __init__(self, name, kern, grid, args, kwargs, compiled):
        self.name, self.kern, self.grid, self.args, self.kwargs, self.compiled = name, kern, grid, args, kwargs, compiled

    def arg(self, key):
        if key in self.kwargs:
            return self.kwargs[key]
        names = list(self.kern.arg_names)
        return self.args[names.index(key)] if key in names and names.index(key) < len(self.args) else None

    def replayer(self, **over):
        args, kw = list(self.args), dict(self.kwargs)
        names = list(self.kern.arg_names)
        for key, val in over.items():
            if key in names and names.index(key) < len(args):
                args[names.index(key)] = val
            else:  # a constexpr or a launch option (num_warps, num_stages)
                kw[key] = val
        name, grid = self.name, self.grid
        from qwam_hf._kernels import _triton as tk

        # looked up at call time, so that a replay inside ``recording()`` is recorded too
        return lambda: getattr(tk, name)[grid](*args, **kw)

    def programs(self):
        g = self.grid
        return int(math.prod(g)) if isinstance(g, (tuple, list)) else int(g)

    def info(self):
        keys = ("BM", "BN", "NB", "KB", "CH", "A", "C", "RC", "RP", "NCA", "CPP", "BLK_PER_SPLIT", "SPLIT_K",
                "HAS_SMOOTH", "HAS_P", "DEFLATE", "SELF_P", "HAS_BIAS", "IS_SPLIT", "KPERM", "PREFETCH", "SPLIT",
                "num_warps", "num_stages")
        d = {k: self.arg(k) for k in keys if self.arg(k) is not None}
        d = {k: (v if isinstance(v, (int, float, bool, str)) else str(v)) for k, v in d.items()}
        return dict(kernel=self.name, grid=list(self.grid), programs=self.programs(), **d)


class _Recorder:
    def __init__(self, name, kern, log_):
        self.name, self.kern, self.log = name, kern, log_
        self.arg_names = kern.arg_names

    def __getitem__(self, grid):
        def launch(*args, **kwargs):
            compiled = self.kern[grid](*args, **kwargs)
            self.log.append(Launch(self.name, self.kern, tuple(grid), args, kwargs, compiled))
            return compiled
        return launch


KERNEL_NAMES = ("quant_p_partial_kernel", "quant_fast_kernel", "quant_tile_kernel", "quant_act_kernel", "act_prepass_kernel",
                "w4a4_dq_gemm_kernel", "w4a4_gemm_kernel")


class _CompileOnly:
    """Stands in for a kernel: ``[grid](...)`` compiles (``warmup``) instead of launching; nothing in the
    interpreter (``dry``)."""

    def __init__(self, kern, dry):
        self.kern, self.dry = kern, dry
        self.arg_names = kern.arg_names

    def __getitem__(self, grid):
        def launch(*args, **kwargs):
            return None if self.dry else self.kern.warmup(*args, grid=grid, **kwargs)
        return launch


@contextlib.contextmanager
def _patched(wrap):
    from qwam_hf._kernels import _triton as tk

    saved = {nm: getattr(tk, nm) for nm in KERNEL_NAMES}
    for nm, k in saved.items():
        setattr(tk, nm, wrap(nm, k))
    try:
        yield
    finally:
        for nm, k in saved.items():
            setattr(tk, nm, k)


@contextlib.contextmanager
def recording():
    """Record every launch the API makes (the kernels still run)."""
    rec = []
    with _patched(lambda nm, k: _Recorder(nm, k, rec)):
        yield rec


@contextlib.contextmanager
def compile_only(dry):
    """The API's launches only compile (the outputs stay uninitialised)."""
    with _patched(lambda nm, k: _CompileOnly(k, dry)):
        yield


_STATS: dict[int, dict] = {}


def kernel_stats(ck):
    """Registers, spills, shared memory and static PTX counts of a CompiledKernel (None in the interpreter)."""
    if ck is None or not hasattr(ck, "asm"):
        return None
    if id(ck) in _STATS:
        return _STATS[id(ck)]
    out = {}
    try:
        if hasattr(ck, "_init_handles"):
            ck._init_handles()
        out.update(n_regs=getattr(ck, "n_regs", None), n_spills=getattr(ck, "n_spills", None))
        md = ck.metadata
        out.update(shared=getattr(md, "shared", None), num_warps=getattr(md, "num_warps", None),
                   num_stages=getattr(md, "num_stages", None))
        ptx = ck.asm.get("ptx", "") if hasattr(ck.asm, "get") else ""
        if isinstance(ptx, bytes):
            ptx = ptx.decode(errors="replace")
        out["ptx"] = {k: ptx.count(p) for k, p in PTX_PATTERNS}
        out["ptx_lines"] = ptx.count("\n")
    except Exception as e:  # noqa: BLE001 - stats are a bonus
        out["error"] = f"{type(e).__name__}: {e}"[:200]
    _STATS[id(ck)] = out
    return out


# ---------------------------------------------------------------------------------------------- timing
class Timer:
    """graph_us: qwam_hf.eval.timing.graph_time_us (CUDA-graph replay, do_bench median); eager_us: CUDA events around
    back-to-back Python launches, median of ``reps`` repeats. ``dry``: one call, its wall time as both numbers."""

    def __init__(self, dry, rep_ms=20.0, min_calls=24, reps=20):
        self.dry, self.rep_ms, self.min_calls, self.reps = dry, rep_ms, min_calls, max(20, reps)

    def eager(self, make_call, n_copies):
        n_calls = math.ceil(max(self.min_calls, n_copies) / n_copies) * n_copies
        for i in range(n_copies):
            make_call(i)
        torch.cuda.synchronize()
        ts = []
        for _ in range(self.reps):
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            for j in range(n_calls):
                make_call(j % n_copies)
            b.record()
            b.synchronize()
            ts.append(a.elapsed_time(b) * 1e3 / n_calls)
        return statistics.median(ts), n_calls

    def measure(self, make_call, n_copies):
        """(graph_us, eager_us, info) per call."""
        if self.dry:
            t0 = time.perf_counter()
            make_call(0)
            t = (time.perf_counter() - t0) * 1e6
            return t, t, dict(stub=True)
        eager, n_calls = self.eager(make_call, n_copies)
        # >= 20 do_bench repeats: rep_ms covers 25 replays of the graph at the eager estimate
        rep = max(self.rep_ms, 25 * n_calls * eager * 1e-3)
        graph = KB.graph_time_us(make_call, n_copies, min_calls=self.min_calls, rep_ms=rep)
        return graph, eager, dict(calls=n_calls, rep_ms=round(rep, 1))


# ---------------------------------------------------------------------------------------------- the run
class Profile:
    def __init__(self, args, K, device, dry):
        self.args, self.K, self.dev, self.dry = args, K, device, dry
        self.timer = Timer(dry, rep_ms=args.rep_ms, reps=args.reps)
        self.rows, self.skipped = [], []
        self.copy_tbps = None
        self.sms = K._runtime._num_sms(device)
        self.table = K.default_table()
        self._layers, self._inputs = {}, {}
        self.warm = False
        self.end = float("inf")  # rows after this time are skipped (main sets the deadline)

    def prepare(self, shapes, ms):
        """Weights and kernel-2 inputs of every shape (real kernel-1 launches, before any precompile pass)."""
        for m in ms:
            for k, n in shapes:
                self.inputs(k, n, m)

    def precompile(self, group, workers, stop=float("inf")):
        """Run a tier's row groups once with every API launch turned into a compile, in parallel threads
        (Triton's AsyncCompileMode), so the measure pass finds the kernels compiled. No new group after ``stop``
        (the compiles already submitted finish)."""
        t0 = time.time()
        self.warm = True
        try:
            with compile_only(self.dry), contextlib.ExitStack() as stack:
                if not self.dry and workers > 1:
                    from concurrent.futures import ThreadPoolExecutor

                    from triton.runtime._async_compile import AsyncCompileMode

                    ex = stack.enter_context(ThreadPoolExecutor(max_workers=workers))
                    stack.enter_context(AsyncCompileMode(ex, ignore_errors=True))
                for _, _, label, fn in group:
                    if time.time() > stop:
                        break
                    try:
                        fn()
                    except Exception as e:  # noqa: BLE001 - the measure pass records it
                        log(f"  precompile {label}: {type(e).__name__}: {str(e)[:120]}")
        except Exception as e:  # noqa: BLE001 - then the measure pass compiles one by one
            log(f"  precompile pass failed ({type(e).__name__}: {str(e)[:200]}); compiling while measuring")
        finally:
            self.warm = False
        if not self.dry:
            torch.cuda.synchronize()
        return time.time() - t0

    # one measured row
    def row(self, kernel, k, n, m, variant, make_call, n_copies=1, nbytes=None, part="", note="", config=None):
        if self.warm:  # precompile pass: the call only compiles its kernels
            try:
                make_call(0)
            except Exception as ex:  # noqa: BLE001 - the measure pass records it
                log(f"  precompile {variant}: {type(ex).__name__}: {str(ex)[:120]}")
            return None
        if time.time() > self.end:  # the deadline is checked before every row
            self.skipped.append(f"{kernel} K={k} N={n} M={m}: {variant}")
            return None
        t0 = time.time()
        r = dict(kernel=kernel, k=k, n=n, m=m, variant=variant, part=part, note=note, copies=n_copies,
                 config=str(config) if config is not None else "", launches=[], compiled=[])
        try:
            t1 = time.perf_counter()
            with recording() as rec:
                make_call(0)  # compiles; records the launches this call makes
            t_first = (time.perf_counter() - t1) * 1e6
            r["launches"] = [L.info() for L in rec]
            r["compiled"] = [kernel_stats(L.compiled) for L in rec]
            if self.dry:  # stub timer: the wall time of that one interpreted call
                g, e, info = t_first, t_first, dict(stub=True)
            else:
                g, e, info = self.timer.measure(make_call, n_copies)
            r.update(graph_us=g, eager_us=e, timing=info)
            if nbytes:
                r.update(bytes=int(nbytes), tbps=nbytes / (g * 1e-6) / 1e12)
                if self.copy_tbps:
                    r["pct_copy"] = 100 * r["tbps"] / self.copy_tbps
        except Exception as ex:  # noqa: BLE001 - a config that does not compile: recorded, the run goes on
            r.update(graph_us=None, eager_us=None, error=f"{type(ex).__name__}: {str(ex)[:300]}")
        r["wall_s"] = round(time.time() - t0, 3)
        self.rows.append(r)
        gs = f"{r['graph_us']:8.2f}" if r.get("graph_us") is not None else "   error"
        es = f"{r['eager_us']:8.2f}" if r.get("eager_us") is not None else "   error"
        extra = f"  {r['tbps']:.2f} TB/s" if r.get("tbps") else ""
        log(f"  [{kernel}] K={k} N={n} M={m} {variant:<44s} graph {gs} us  eager {es} us{extra}"
            + (f"  ({r['error'][:100]})" if r.get("error") else ""))
        return r

    # ------------------------------------------------------------------ tasks
    def tasks(self, shapes, ms, tiers):
        """(tier, order, label, fn) for every row group; run by tier, then in order."""
        out = []
        seq = [0]

        def add(tier, label, fn):
            if tier in tiers:
                out.append((tier, seq[0], label, fn))
                seq[0] += 1

        add(0, "empty launch", self.floor_empty)
        k1_done = set()
        for m in ms:
            for k, n in shapes:
                ctx = dict(k=k, n=n, m=m)
                add(0, f"floors {k}x{n} M={m}", lambda c=ctx: self.floors(**c, tier=0))
                add(0, f"k2 tuned {k}x{n} M={m}", lambda c=ctx: self.k2(**c, tier=0))
                if (k, m) not in k1_done:
                    k1_done.add((k, m))
                    add(0, f"k1 tuned K={k} M={m}", lambda c=ctx: self.k1(**c, tier=0))
        for tier in (1, 2):
            for m in ms:
                for k, n in shapes:
                    ctx = dict(k=k, n=n, m=m)
                    if tier == 1:
                        add(1, f"floors {k}x{n} M={m}", lambda c=ctx: self.floors(**c, tier=1))
                    add(tier, f"k2 {k}x{n} M={m}", lambda c=ctx, t=tier: self.k2(**c, tier=t))
                    if (k, m, tier) not in k1_done:
                        k1_done.add((k, m, tier))
                        add(tier, f"k1 K={k} M={m}", lambda c=ctx, t=tier: self.k1(**c, tier=t))
        for m in (DRY_LARGE_M if self.dry else LARGE_M):  # video-token M: the opt-in large-M paths A/B
            for k in sorted({k for k, _ in shapes}):
                add(0, f"k1 large M K={k} M={m}", lambda k=k, m=m: self.k1_large(k, m))
            for k, n in shapes:
                add(0, f"layer large M {k}x{n} M={m}", lambda k=k, n=n, m=m: self.layer_large(k, n, m))
        out.sort(key=lambda t: (t[0], t[1]))
        return out

    # ------------------------------------------------------------------ inputs (cached per shape)
    def layer(self, k, n):
        if (k, n) not in self._layers:
            nq = 2 if self.dry else KB.cold_copies(n * k * 0.5625)
            nb = 1 if self.dry else KB.cold_copies(n * k * 2)
            self._layers[(k, n)] = KB.Layer(k, n, nb, nq)
        return self._layers[(k, n)]

    def inputs(self, k, n, m):
        key = (k, n, m)
        if key not in self._inputs:
            L = self.layer(k, n)
            g = torch.Generator(device="cpu").manual_seed(1000 + m)
            x = torch.randn(m, k, generator=g).to(self.dev, torch.bfloat16)
            qc = self.table.quant_config(m, k, L.block, True, self.sms)
            xp, xs, p = self.K.quantize_activation(x, L.s, L.block, L.v, True, config=qc)
            self._inputs[key] = (x, xp, xs, p, qc)
        return self._inputs[key]

    # ------------------------------------------------------------------ floors
    def floor_empty(self):
        buf = torch.zeros(16, dtype=torch.int32, device=self.dev)
        self.row("floor", 0, 0, 0, "empty Triton kernel, 1 program", lambda i: _empty_kernel[(1,)](buf), part="launch")

    def floors(self, k, n, m, tier):
        K, L = self.K, self.layer(k, n)
        x, xp, xs, p, qc = self.inputs(k, n, m)
        kb = L.k2_bytes(m)
        if tier == 0:
            self.row("floor", k, n, m, "cuBLAS bf16 F.linear (+bias)", lambda i: F.linear(x, L.w_bf16[i], L.b),
                     n_copies=len(L.w_bf16), nbytes=n * k * 2 + m * k * 2 + m * n * 2 + n * 2, part="bf16")

            def layer_call(i):
                return K.quantized_linear(x, L.s, L.block, L.v, True, L.wp[i], L.ws[i], L.up[i], L.b, torch.bfloat16,
                                          quant_config=qc)

            self.row("floor", k, n, m, "Q layer (quantized_linear, tuned)", layer_call, n_copies=len(L.wp), part="layer")
            return
        # tier 1: a read / copy kernel over kernel 2's bytes (cold copies), an empty kernel on kernel 2's grid
        n32 = math.ceil(kb / 4)
        ncp = 2 if self.dry else KB.cold_copies(kb)
        srcs = [torch.randint(0, 16, (n32,), dtype=torch.int32, device=self.dev) for _ in range(ncp)]
        progs = math.ceil(n32 / FLOOR_BLOCK)
        dst_r = torch.empty(progs, dtype=torch.int32, device=self.dev)
        dst_c = torch.empty(n32, dtype=torch.int32, device=self.dev)
        self.row("floor", k, n, m, "Triton read of k2 bytes (cold)",
                 lambda i: _read_kernel[(progs,)](srcs[i], dst_r, n32, BLOCK=FLOOR_BLOCK, num_warps=4),
                 n_copies=ncp, nbytes=kb, part="read")
        self.row("floor", k, n, m, "Triton copy of k2 bytes (cold, r+w)",
                 lambda i: _copy_kernel[(progs,)](srcs[i], dst_c, n32, BLOCK=FLOOR_BLOCK, num_warps=4),
                 n_copies=ncp, nbytes=2 * kb, part="copy")
        k1b = k1_bytes(k, m)
        n32k = math.ceil(k1b / 4)
        pk = math.ceil(n32k / FLOOR_BLOCK)
        dst_k = torch.empty(pk, dtype=torch.int32, device=self.dev)
        src_k = torch.randint(0, 16, (n32k,), dtype=torch.int32, device=self.dev)
        self.row("floor", k, n, m, "Triton read of k1 bytes (1 copy)",
                 lambda i: _read_kernel[(pk,)](src_k, dst_k, n32k, BLOCK=FLOOR_BLOCK, num_warps=4),
                 nbytes=k1b, part="read")
        cfg = self.table.gemm_config(m, n, k, self.sms)
        grid = math.ceil(n / cfg.block_n) * math.ceil(m / cfg.block_m) * max(1, cfg.split_k)
        buf = torch.zeros(16, dtype=torch.int32, device=self.dev)
        self.row("floor", k, n, m, f"empty Triton kernel, k2 tuned grid ({grid})",
                 lambda i: _empty_kernel[(grid,)](buf), part="launch")

    # ------------------------------------------------------------------ kernel 1
    def k1(self, k, n, m, tier):
        K = self.K
        L = self.layer(k, n)
        x, _, _, _, qc = self.inputs(k, n, m)
        block = L.block
        kb1 = k1_bytes(k, m)
        row = self.row

        def api(cfg, blk=block, smooth=L.s, v=L.v, deflate=True):
            return lambda i: K.quantize_activation(x, smooth, blk, v, deflate, config=cfg)

        with recording() as rec:
            K.quantize_activation(x, L.s, block, L.v, True, config=qc)
        main = [r for r in rec if r.name in ("quant_fast_kernel", "quant_act_kernel")][-1]
        part = [r for r in rec if r.name == "quant_p_partial_kernel"]
        base = "tuned " + (f"bm={qc.block_m} w={qc.num_warps} {qc.mode}")
        if tier == 0:
            row("k1", k, n, m, f"{base}: full (API)", api(qc), nbytes=kb1, part="full", config=qc)
            if part:
                rp = part[0].replayer()
                row("k1", k, n, m, "p-partial launch alone", lambda i: rp(), part="p-partial", config=qc)
            rm = main.replayer()
            row("k1", k, n, m, "main launch alone", lambda i: rm(), part="main", config=qc)
            return
        if main.name != "quant_fast_kernel":
            return  # the tuned config is exact mode: no fast-path ladder
        if tier == 1:
            # attribution ladder on the recorded main launch (same grid, constexpr switches)
            ladder = [
                ("main: no Hadamard (A=1, same tiles)", dict(A=1)),
                ("main: no smoothing (HAS_SMOOTH=0)", dict(HAS_SMOOTH=False)),
                ("main: no deflation (DEFLATE=0)", dict(DEFLATE=False)),
                ("main: no branch (HAS_P=0, DEFLATE=0)", dict(HAS_P=False, DEFLATE=False)),
                ("main: bare load+INT4+pack (A=1, no s, no p)", dict(A=1, HAS_SMOOTH=False, HAS_P=False, DEFLATE=False)),
                ("main: Hadamard only (no s, no p)", dict(HAS_SMOOTH=False, HAS_P=False, DEFLATE=False)),
            ]
            # per-element IEEE divisions (x / s, g / scale) as multiplies by per-channel / per-group reciprocals
            ladder.append(("main: reciprocal multiplies (RCP=1)", dict(RCP=True)))
            if main.arg("A") > 1 and not main.arg("LOG_HB"):  # the other rotation (QuantConfig.butterfly)
                ladder.append(("main: butterfly rotation (LOG_HB)", dict(LOG_HB=(main.arg("A") * main.arg("C")).bit_length() - 1)))
            nca = main.arg("NCA")
            if not main.arg("SELF_P") and nca and nca > 2:
                for v in sorted({0, 2, min(8, nca - 1)}):
                    ladder.append((f"main: NCA={v} of {nca} partials [diagnostic]", dict(NCA=v)))
            for name, ov in ladder:
                rp = main.replayer(**ov)
                row("k1", k, n, m, name, lambda i, f=rp: f(), part="main", config=ov,
                    note="diagnostic: wrong numbers" if "NCA" in ov else "products within 1 ulp" if "RCP" in ov
                    else "timing only (other numbers)")
            rc0, rpad = main.arg("RC"), main.arg("RP")
            for rc in sorted({4, 8, 16, 32} - {rc0}):
                if rc <= rpad:
                    rp = main.replayer(RC=rc)
                    row("k1", k, n, m, f"main: rank slice RC={rc} (tuned {rc0})", lambda i, f=rp: f(), part="main",
                        config=dict(RC=rc))
            if main.arg("BM") <= 2 and main.kwargs.get("num_warps") != 16:
                # a shorter instruction stream per warp (sm_90 SASS at one token, K = 1024: 1,296 vs 1,792)
                for ov in (dict(num_warps=16), dict(num_warps=16, RC=min(32, rpad))):
                    rp = main.replayer(**ov)
                    row("k1", k, n, m, "main: " + ", ".join(f"{a}={b}" for a, b in ov.items())
                        + f" (tuned w={main.kwargs.get('num_warps')}, RC={rc0})", lambda i, f=rp: f(), part="main",
                        config=ov)
            return
        # tier 2: block_m / warps through the API, Hadamard block 1, exact mode, cold inputs
        ch = block if block > 1 else 256
        for bm, w in ((1, 4), (1, 8), (2, 8), (4, 8), (8, 8), (16, 4), (16, 8)):
            cfg = K.QuantConfig(block_m=bm, chunk=max(256, ch), split=True, num_warps=w, mode="fast")
            if (bm, w) == (qc.block_m, qc.num_warps):
                continue
            row("k1", k, n, m, f"fast bm={bm} w={w}: full (API)", api(cfg), nbytes=kb1, part="full", config=cfg)
        cfg1 = K.QuantConfig(block_m=qc.block_m, chunk=256, split=True, num_warps=qc.num_warps, mode="fast")
        row("k1", k, n, m, "hadamard_block=1 (CH=256): full (API)", api(cfg1, blk=1), nbytes=kb1, part="full",
            config=cfg1, note="other numbers (no rotation)")
        cfg_e = K._tuning.heuristic_quant_config(m, k, block, True, self.sms, mode="exact")
        row("k1", k, n, m, f"exact mode bm={cfg_e.block_m} ch={cfg_e.chunk}: full (API)", api(cfg_e), nbytes=kb1,
            part="full", config=cfg_e)
        ncold = 2 if self.dry else 64
        xs_ = [torch.randn_like(x) for _ in range(ncold)]
        ss_ = [L.s.clone() for _ in range(ncold)]
        vs_ = [L.v.clone() for _ in range(ncold)]
        row("k1", k, n, m, f"{base}: full, {ncold} rotating input/V copies",
            lambda i: K.quantize_activation(xs_[i], ss_[i], block, vs_[i], True, config=qc), n_copies=ncold,
            nbytes=kb1, part="full", config=qc)

    def k1_large(self, k, m):
        """Kernel 1 at many tokens: the table's configuration against ``QuantConfig.transposed`` (16- and 8-token
        tiles, 2-D dots only) at two warp counts each, through the API (both launches)."""
        K = self.K
        L = self.layer(k, 3072)
        g = torch.Generator(device="cpu").manual_seed(2000 + m)
        x = torch.randn(m, k, generator=g).to(self.dev, torch.bfloat16)
        qc = self.table.quant_config(m, k, L.block, True, self.sms)
        cfgs = [(f"tuned bm={qc.block_m} w={qc.num_warps} {qc.mode}" + (" transposed" if qc.transposed else ""), qc),
                ("fast bm=8 w=8 (the tiled kernel)", K.QuantConfig(block_m=8, chunk=max(256, L.block), mode="fast",
                                                                    num_warps=8, split=False))]
        if qc.mode == "fast" and L.block in K._tuning.TRANSPOSED_BLOCKS:
            # 16-token tiles at 8 / 16 warps (one program per SM), 8-token tiles at 4 / 8 warps (two per SM at 4
            # warps, sm_90 SASS, block 1024; fastest at M = 8192 on an H200), each unless it is the tuned row
            for bm, w in ((16, 8), (16, 16), (8, 4), (8, 8)):
                c = K.QuantConfig(block_m=bm, chunk=1024, mode="fast", num_warps=w, split=False, transposed=True)
                if c != qc:
                    cfgs.append((f"transposed bm={bm} w={w}", c))
            for ps in (2, 4, 8, 24):  # the p launch's K split (auto: ~128 programs; 24: one 128-channel chunk each at K = 3072)
                cfgs.append((f"transposed bm=16 w=8 p_splits={ps}", K.QuantConfig(
                    block_m=16, chunk=1024, mode="fast", num_warps=8, split=False, transposed=True, p_splits=ps)))
        for label, cfg in cfgs:
            self.row("k1", k, 0, m, f"{label}: full (API)",
                     lambda i, c=cfg: K.quantize_activation(x, L.s, L.block, L.v, True, config=c),
                     nbytes=k1_bytes(k, m), part="full", config=cfg)
        # each launch of the tuned path alone (where the time goes: the p partials or the rotation tiles)
        with recording() as rec:
            K.quantize_activation(x, L.s, L.block, L.v, True, config=qc)
        for r in rec:
            variants = [("", {})]
            if r.name == "quant_tile_kernel":  # against its per-element IEEE divisions (the launch multiplies by
                # reciprocals, RCP=1), and at 16 warps
                variants += [(", IEEE divisions (RCP=0)", dict(RCP=False)), (", 16 warps", dict(num_warps=16))]
            for tag, ov in variants:
                rp = r.replayer(**ov)
                self.row("k1", k, 0, m, f"tuned: {r.name} alone{tag}", lambda i, f=rp: f(), part="launch",
                         config=ov or qc)

    def layer_large(self, k, n, m):
        """The whole layer at many tokens against cuBLAS bf16 in the same run: the table's configurations, and
        the opt-in pair ``QuantConfig.transposed`` + ``GemmConfig(mode="materialize")``; kernel 2 alone both ways."""
        K, L = self.K, self.layer(k, n)
        g = torch.Generator(device="cpu").manual_seed(3000 + m)
        x = torch.randn(m, k, generator=g).to(self.dev, torch.bfloat16)
        qc = self.table.quant_config(m, k, L.block, True, self.sms)
        qt = qc
        if qc.mode == "fast" and L.block in K._tuning.TRANSPOSED_BLOCKS and not qc.transposed:
            qt = K.QuantConfig(block_m=16, chunk=1024, mode="fast", num_warps=8, split=False, transposed=True)
        mat = K.GemmConfig(mode="materialize")
        # the tiled paths (the defaults at M <= 512): 8-token kernel 1, dequant-mode kernel 2 tiles
        q8 = K.QuantConfig(block_m=8, chunk=max(256, L.block), mode="fast", num_warps=8, split=False)
        tiled = K._tuning.heuristic_gemm_config(m, n, k, self.sms)
        self.row("floor", k, n, m, "cuBLAS bf16 F.linear (+bias)", lambda i: F.linear(x, L.w_bf16[i], L.b),
                 n_copies=len(L.w_bf16), nbytes=n * k * 2 + m * k * 2 + m * n * 2 + n * 2, part="bf16")

        def layer_call(qcfg, gcfg):
            def call(i):
                xp_, xs_, p_ = K.quantize_activation(x, L.s, L.block, L.v, True, config=qcfg)
                return K.w4a4_gemm(xp_, xs_, L.wp[i], L.ws[i], p_, L.up[i], L.b, torch.bfloat16, config=gcfg)
            return call

        self.row("floor", k, n, m, "Q layer (k1 + k2, API, tuned)", layer_call(qc, None), n_copies=len(L.wp),
                 part="layer")
        self.row("floor", k, n, m, "Q layer (k1 transposed + k2 materialize)", layer_call(qt, mat),
                 n_copies=len(L.wp), part="layer", config=(qt, mat))
        self.row("floor", k, n, m, "Q layer (tiled: k1 bm=8 + k2 dequant heuristic)", layer_call(q8, tiled),
                 n_copies=len(L.wp), part="layer", config=(q8, tiled))
        xp, xs, p = K.quantize_activation(x, L.s, L.block, L.v, True, config=qc)
        self.row("k2", k, n, m, "tuned (API)", lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], p, L.up[i], L.b,
                                                                      torch.bfloat16), n_copies=len(L.wp),
                 nbytes=L.k2_bytes(m), part="k2")
        self.row("k2", k, n, m, "materialize: bf16 workspaces + cuBLAS (API)",
                 lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], p, L.up[i], L.b, torch.bfloat16, config=mat),
                 n_copies=len(L.wp), nbytes=L.k2_bytes(m), part="k2", config=mat)
        self.row("k2", k, n, m, f"tiled: {tiled.mode} bn={tiled.block_n} bm={tiled.block_m} (heuristic)",
                 lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], p, L.up[i], L.b, torch.bfloat16, config=tiled),
                 n_copies=len(L.wp), nbytes=L.k2_bytes(m), part="k2", config=tiled)
        self.fp8_large(k, n, m, x, xp, xs, p, qt, layer_call)

    def fp8_large(self, k, n, m, x, xp, xs, p, qt, layer_call):
        """Kernel 2's opt-in fp8 mode at many tokens, in the layer and alone, with each GEMM back-end
        (``fp8_backend``: Triton's ``fp8_gemm_kernel`` with the heuristic tiles, and on sm_90 cuBLAS's
        ``torch._scaled_mm`` + the branch GEMM), and on the GPU cuBLAS's fp8 GEMM alone (per-row / per-column
        scales, no branch, no dequantize passes) as its floor."""
        K, L = self.K, self.layer(k, n)
        f8 = K._tuning.heuristic_gemm_config(m, n, k, self.sms, mode="fp8")

        def under(backend, fn):
            def call(i):
                with K.fp8_backend(backend):
                    return fn(i)
            return call

        backends = [("triton", "Triton fp8 GEMM")]
        if not self.dry and K._fp8._backend_for(self.dev, torch.bfloat16, n) == "cublas":
            backends.append(("cublas", "cuBLAS fp8 GEMM + branch GEMM"))
        for b, what in backends:
            self.row("floor", k, n, m, f"Q layer (k1 transposed + k2 fp8 {b}, opt-in)", under(b, layer_call(qt, f8)),
                     n_copies=len(L.wp), part="layer", config=(qt, f8))
            self.row("k2", k, n, m, f"fp8: e4m3 workspaces + {what} (API, opt-in)",
                     under(b, lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], p, L.up[i], L.b, torch.bfloat16,
                                                    config=f8)),
                     n_copies=len(L.wp), nbytes=L.k2_bytes(m), part="k2", config=f8)
        if self.dry or torch.cuda.get_device_capability(self.dev) < (8, 9):
            return
        x8 = x.to(torch.float8_e4m3fn)
        w8 = [w.to(torch.float8_e4m3fn) for w in L.w_bf16]
        sa = torch.ones(m, 1, device=self.dev)
        sb = torch.ones(1, n, device=self.dev)
        self.row("floor", k, n, m, "cuBLAS fp8 rowwise (torch._scaled_mm, no branch)",
                 lambda i: torch._scaled_mm(x8, w8[i].t(), scale_a=sa, scale_b=sb, bias=L.b, out_dtype=torch.bfloat16),
                 n_copies=len(w8), nbytes=n * k + m * k + m * n * 2 + n * 2, part="fp8 floor")

    # ------------------------------------------------------------------ kernel 2
    def k2(self, k, n, m, tier):
        K = self.K
        L = self.layer(k, n)
        _, xp, xs, p, _ = self.inputs(k, n, m)
        nq = len(L.wp)
        kb = L.k2_bytes(m)
        tuned = self.table.gemm_config(m, n, k, self.sms)
        dq = tuned if tuned.mode == "dequant" else K._tuning.heuristic_gemm_config(m, n, k, self.sms)
        row = self.row

        def api(cfg, branch=True, bias=True):
            pp, bb = (p, True) if branch else (None, False)
            return lambda i: K.w4a4_gemm(xp, xs, L.wp[i], L.ws[i], pp, L.up[i] if bb else None,
                                         L.b if bias else None, torch.bfloat16, config=cfg)

        def desc(c):
            return (f"{c.mode} bn={c.block_n} bm={c.block_m} split={c.split_k} nb={c.blocks_per_iter} "
                    f"w={c.num_warps} st={c.num_stages}" + (" kperm" if c.kperm else "") + (" pf" if c.prefetch else "")
                    + (f" maxnreg={c.max_registers}" if c.max_registers else "")
                    + (" act_prepass" if c.act_prepass else ""))

        bases = [("tuned", tuned)] + ([("dequant heuristic", dq)] if dq != tuned else [])
        if tier == 0:
            for name, c in bases:
                row("k2", k, n, m, f"{name}: {desc(c)}", api(c), n_copies=nq, nbytes=kb, part="full", config=c)
            if dq.block_m <= 64:
                # the activation pre-pass as both launches, and its main launch alone (x̂ already in the workspace):
                # what kernel 2 costs once kernel 1 hands it x̂ ready
                pre = dataclasses.replace(dq, act_prepass=True, online_scale=False)
                row("k2", k, n, m, f"activation pre-pass, both launches: {desc(pre)}", api(pre), n_copies=nq,
                    nbytes=kb, part="act-prepass", config=pre)
                with recording() as rec:
                    for i in range(nq):
                        api(pre)(i)
                main = [r for r in rec if r.name.startswith("w4a4_dq")]
                if len(main) == nq:
                    fm = [L_.replayer() for L_ in main]
                    row("k2", k, n, m, f"activation pre-pass, main launch alone (x̂ ready): {desc(pre)}",
                        lambda i, f=fm: f[i](), n_copies=nq, nbytes=kb, part="act-prepass-main", config=pre)
            return
        if tier == 1:
            for name, c in bases:
                row("k2", k, n, m, f"{name}, no branch", api(c, branch=False), n_copies=nq, nbytes=kb, part="no-p", config=c)
                row("k2", k, n, m, f"{name}, no bias", api(c, bias=False), n_copies=nq, nbytes=kb, part="no-bias", config=c)
                row("k2", k, n, m, f"{name}, no branch, no bias", api(c, branch=False, bias=False), n_copies=nq,
                    nbytes=kb, part="bare", config=c)
                # diagnostic replays of the recorded launches (one per weight copy): wrong numbers, same grid
                launches = []
                with recording() as rec:
                    for i in range(nq):
                        api(c)(i)
                launches = [r for r in rec if r.name.startswith("w4a4")]
                if len(launches) == nq:
                    l0 = launches[0]
                    nb = l0.arg("NB") or l0.arg("KB") or 1
                    bps = l0.arg("BLK_PER_SPLIT")
                    split = l0.arg("SPLIT_K")
                    iters = math.ceil(bps / nb) if bps else None
                    if iters:
                        f0 = [L_.replayer(BLK_PER_SPLIT=0) for L_ in launches]
                        row("k2", k, n, m, f"{name}: 0 of {iters} K iterations [diagnostic]", lambda i, f=f0: f[i](),
                            n_copies=nq, part="fixed", config=c,
                            note="diagnostic: wrong numbers; launch + epilogue + split-K reduction only")
                    if iters and (iters > 1 or self.dry):
                        f1 = [L_.replayer(BLK_PER_SPLIT=nb) for L_ in launches]
                        row("k2", k, n, m, f"{name}: 1 of {iters} K iterations [diagnostic]", lambda i, f=f1: f[i](),
                            n_copies=nq, part="fixed", config=c, note="diagnostic: wrong numbers; one loop iteration")
                    if split and split > 1:
                        fr = [L_.replayer(SPLIT_K=(1 << 20) + 1) for L_ in launches]
                        cnt = K._runtime._Workspace.get(self.dev).cnt_gemm
                        try:
                            row("k2", k, n, m, f"{name}: no split-K reduction [diagnostic]", lambda i, f=fr: f[i](),
                                n_copies=nq, nbytes=kb, part="no-reduce", config=c,
                                note="diagnostic: partials written, last-arriver sum skipped")
                        finally:
                            cnt.zero_()  # the skipped last arriver leaves the counters dirty
            for s in sorted({1, 2, max(1, dq.split_k // 2), dq.split_k * 2} - {dq.split_k}):
                c = dataclasses.replace(dq, split_k=s)
                row("k2", k, n, m, f"dequant split_k={s} (base {dq.split_k})", api(c), n_copies=nq, nbytes=kb,
                    part="split", config=c)
            c = dataclasses.replace(dq, num_stages=1)
            row("k2", k, n, m, f"dequant num_stages=1 (base {dq.num_stages})", api(c), n_copies=nq, nbytes=kb,
                part="stages", config=c)
            if dq.block_m <= 32:
                # splits sized to one wave, and 2 warps: mma.sync with both operands in registers instead of wgmma,
                # whose x̂ tile goes through shared memory behind a fence and a barrier in every K step
                def splits(bn, per_sm):  # the largest splits whose grid fits one wave at per_sm programs / SM
                    return KC._one_wave_splits(m, n, k, bn, dq.block_m, dq.blocks_per_iter, per_sm, self.sms)

                done = {1, 2, max(1, dq.split_k // 2), dq.split_k, dq.split_k * 2}
                rows2 = [(f"dequant split_k={s} (one wave at 3-4 programs/SM; base {dq.split_k})", "split",
                          dataclasses.replace(dq, split_k=s)) for s in sorted(splits(dq.block_n, (3, 4)) - done)]
                # 4 warps: registers capped at 128 so that 4 programs fit each SM instead of 3 (no spills in the SASS)
                if dq.num_warps == 4:
                    rows2 += [(f"dequant register cap (base: compiler's choice): {desc(c)}", "regs", c)
                              for c in dict.fromkeys(dataclasses.replace(dq, max_registers=128, split_k=s) for s in
                                                     sorted({dq.split_k} | splits(dq.block_n, (4,))))]
                mma = [dataclasses.replace(dq, num_warps=2, block_n=bn, split_k=s, kperm=kp)
                       for bn, kp in ((128, True), (128, False), (64, True), (64, False))
                       for s in sorted(splits(bn, (4, 6)) | {dq.split_k})]
                rows2 += [(f"dequant 2 warps (mma.sync): {desc(c)}", "mma-sync", c) for c in dict.fromkeys(mma)]
                # x̂ dequantized once by a first launch: the main loop has no per-step store + fence of it (and at
                # the 128x16 tile needs 125 registers: 4 programs per SM); timed as both launches; first, as the
                # option with the shortest loop in the SASS
                rows2 = [(f"dequant activation pre-pass (base: fused): {desc(c)}", "act-prepass", c)
                         for c in dict.fromkeys(dataclasses.replace(dq, act_prepass=True, online_scale=False, split_k=s)
                                                for s in sorted({dq.split_k} | splits(dq.block_n, (4,))))] + rows2
                for label, part, c in [] if self.dry else rows2:  # (listed, not run, in the dry run)
                    row("k2", k, n, m, label, api(c), n_copies=nq, nbytes=kb, part=part, config=c)
            with recording() as rec:
                for i in range(nq):
                    api(dq)(i)
            launches = [r for r in rec if r.name.startswith("w4a4_dq")]
            if len(launches) == nq:
                fe = [L_.replayer(EARLY=not L_.arg("EARLY")) for L_ in launches]
                early = bool(launches[0].arg("EARLY"))
                row("k2", k, n, m, f"dequant base, EARLY={int(not early)} (epilogue loads "
                    f"{'after' if early else 'before'} the main loop; default {int(early)})", lambda i, f=fe: f[i](),
                    n_copies=nq, nbytes=kb, part="stages", config=dq)
                if launches[0].arg("GP"):
                    fg = [L_.replayer(GP=0) for L_ in launches]
                    row("k2", k, n, m, f"dequant base, GP=0 (exponent pre-pass as a loop; default one "
                        f"[BM, {launches[0].arg('GP')}] load)", lambda i, f=fg: f[i](),
                        n_copies=nq, nbytes=kb, part="stages", config=dq)
                kp = bool(launches[0].arg("KPERM"))
                fk = [L_.replayer(KPERM=not kp) for L_ in launches]
                row("k2", k, n, m, f"dequant base, KPERM={int(not kp)} ({'packed K order: 16-bit' if kp else 'fragment K order: 64-bit'} "
                    f"shared-memory reads of the weights; default {int(kp)})", lambda i, f=fk: f[i](),
                    n_copies=nq, nbytes=kb, part="stages", config=dq)
                flip = not dq.online_scale
                fo = [L_.replayer(ONLINE_SCALE=flip) for L_ in launches]
                row("k2", k, n, m, f"dequant base, ONLINE_SCALE={int(flip)} "
                    f"({'running exponent' if flip else 'exponent pre-pass'})", lambda i, f=fo: f[i](),
                    n_copies=nq, nbytes=kb, part="stages", config=dq)
            return
        # tier 2: sweeps around the dequant base, other tiles, exact mode
        cands = []
        for nb in (1, 2, 4, 8):
            if nb != dq.blocks_per_iter:
                cands.append((f"dequant blocks_per_iter={nb}", dataclasses.replace(
                    dq, blocks_per_iter=nb, num_stages=4 if nb <= 2 else 3)))
        for st in (2, 3, 4):
            if st != dq.num_stages:
                cands.append((f"dequant num_stages={st}", dataclasses.replace(dq, num_stages=st)))
        if m <= 32:
            cands.append(("dequant block_m=64 (tile padding)", dataclasses.replace(dq, block_m=64, num_warps=8)))
        for bn, w in ((64, 4), (128, 4), (256, 8), (128, 8)):
            if (bn, w) != (dq.block_n, dq.num_warps):
                nb = dq.blocks_per_iter
                split = KC._split_for(n, k, bn, 2, nb)
                cands.append((f"dequant bn={bn} w={w}", dataclasses.replace(
                    dq, block_n=bn, num_warps=w if dq.block_m < 64 else 8, split_k=split)))
        ex = K._tuning.heuristic_gemm_config(m, n, k, self.sms, mode="exact")
        cands.append(("exact heuristic", ex))
        cands.append(("exact prefetch", dataclasses.replace(ex, prefetch=True)))
        cands.append(("exact 2 warps (mma.sync)", dataclasses.replace(ex, num_warps=2)))
        seen = {tuned, dq}
        for name, c in cands:
            if c in seen:
                continue
            seen.add(c)
            row("k2", k, n, m, f"{name}: {desc(c)}", api(c), n_copies=nq, nbytes=kb, part="sweep", config=c)
        # portable (no inline PTX) dequant: the instruction count of the unpack
        with recording() as rec:
            for i in range(nq):
                api(dq)(i)
        launches = [r for r in rec if r.name.startswith("w4a4")]
        if len(launches) == nq and not self.dry:
            fa = [L_.replayer(USE_ASM=False) for L_ in launches]
            row("k2", k, n, m, "dequant base, USE_ASM=0 (portable unpack)", lambda i, f=fa: f[i](), n_copies=nq,
                nbytes=kb, part="sweep", config=dq)


# ---------------------------------------------------------------------------------------------- output
def _f(v, fmt="{:.2f}"):
    return "–" if v is None else fmt.format(v)


def _regs(r):
    out = []
    for c in r.get("compiled") or []:
        if c and c.get("n_regs") is not None:
            out.append(f"{c['n_regs']}/{c.get('n_spills', 0)}")
    return " + ".join(out) or "–"


def _grid(r):
    out = []
    for L in r.get("launches") or []:
        s = f"{L['programs']}"
        if L.get("BLK_PER_SPLIT") is not None:
            nb = L.get("NB") or L.get("KB") or 1
            s += f"×{math.ceil(L['BLK_PER_SPLIT'] / nb)}it"
        out.append(s)
    return " + ".join(out) or "–"


def markdown(res):
    dev = res["device"]
    lines = [f"# Kernel profile — {dev} ({res['card']})", "",
             f"Card: {dev} (sm_{res['capability'][0]}{res['capability'][1]}, {res['num_sms']} SMs), torch {res['torch']}, "
             f"triton {res['triton']}; copy bandwidth {_f(res.get('copy_tbps'))} TB/s; wall {res.get('wall_s', 0):.0f} s"
             + (" (deadline reached: " + str(len(res.get("skipped", []))) + " rows / row groups skipped)" if res.get("skipped") else "")
             + (" — DRY RUN (interpreter, stub timer: the numbers are wall times of one interpreted call)" if res["dry_run"] else ""),
             "", f"Timing: {res['timing']}", ""]
    rows = res["rows"]
    lines += ["## Floors", "", "| K x N | M | floor | graph µs | eager µs | TB/s | note |", "|---|---:|---|---:|---:|---:|---|"]
    for r in rows:
        if r["kernel"] == "floor":
            shape = f"{r['k']}x{r['n']}" if r["k"] else "any"
            lines.append(f"| {shape} | {r['m'] or 'any'} | {r['variant']} | {_f(r.get('graph_us'))} | {_f(r.get('eager_us'))} | "
                         f"{_f(r.get('tbps'))} | {r.get('error', r['note'])[:80]} |")
    lines += ["", "## Kernel 1 (activation path)", "",
              "| K | M | variant | programs | graph µs | eager µs | regs/spills | note |", "|---:|---:|---|---:|---:|---:|---|---|"]
    for r in rows:
        if r["kernel"] == "k1":
            lines.append(f"| {r['k']} | {r['m']} | {r['variant']} | {_grid(r)} | {_f(r.get('graph_us'))} | "
                         f"{_f(r.get('eager_us'))} | {_regs(r)} | {r.get('error', r['note'])[:80]} |")
    lines += ["", "## Kernel 2 (packed W4A4 GEMM)", "",
              "| K x N | M | variant | programs×iters | graph µs | eager µs | TB/s | % copy | regs/spills | note |",
              "|---|---:|---|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        if r["kernel"] == "k2":
            lines.append(f"| {r['k']}x{r['n']} | {r['m']} | {r['variant']} | {_grid(r)} | {_f(r.get('graph_us'))} | "
                         f"{_f(r.get('eager_us'))} | {_f(r.get('tbps'))} | {_f(r.get('pct_copy'), '{:.0f}%')} | {_regs(r)} | "
                         f"{r.get('error', r['note'])[:80]} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="output folder")
    ap.add_argument("--deadline", type=float, default=150.0, help="wall-clock budget (s), checked between rows")
    ap.add_argument("--quick", action="store_true", help="1024x3072 and 3072x12288 at M=16, tiers 0-1")
    ap.add_argument("--shape", action="append", default=[], metavar="K,N",
                    help="only this layer shape (repeatable; e.g. --quick --shape 3072,12288)")
    ap.add_argument("--tiers", default="0,1,2", help="priority tiers to run (0 = essentials, 1 = ladders, 2 = sweeps)")
    ap.add_argument("--rep-ms", type=float, default=20.0, help="do_bench rep (ms) at least")
    ap.add_argument("--reps", type=int, default=20, help="eager repeats (>= 20)")
    ap.add_argument("--compile-workers", type=int, default=12,
                    help="threads compiling each tier's kernels before it is measured (0: no precompile pass)")
    ap.add_argument("--dry-run", action="store_true",
                    help="CPU, TRITON_INTERPRET=1: tiny shapes, stub timer (for CI)")
    args = ap.parse_args(argv)
    t0 = time.time()
    end = t0 + args.deadline
    if triton is None:
        raise SystemExit("needs Triton (pip install triton); for --dry-run with TRITON_INTERPRET=1 too")
    dry = args.dry_run
    if dry:
        if os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
            raise SystemExit("--dry-run needs TRITON_INTERPRET=1 set before Python starts")
        _patch_interpreter()
        KB.DEVICE = "cpu"
        device = torch.device("cpu")
    K = _kernels()
    if not dry:
        if not torch.cuda.is_available() or not K.is_available():
            raise SystemExit(f"needs a supported CUDA GPU and Triton: {K.triton_import_error() or 'no CUDA GPU'}")
        device = torch.device("cuda")
    tiers = tuple(int(t) for t in args.tiers.split(",") if t.strip())
    shapes, ms = (DRY_SHAPES, DRY_MS) if dry else (SHAPES, MS)
    if args.quick and not dry:
        shapes, ms, tiers = [(1024, 3072), (3072, 12288)], [16], tuple(t for t in tiers if t <= 1)
    if args.shape and not dry:
        shapes = [tuple(int(v) for v in t.split(",")) for t in args.shape]
    if dry:
        res = dict(device="CPU (Triton interpreter)", capability=[0, 0], num_sms=K._runtime._num_sms(device), l2_bytes=None,
                   card="cpu", torch=torch.__version__, triton=triton.__version__)
    else:
        res = device_info(device)  # card, device, capability, num_sms, l2_bytes, torch, triton
    res.update(dry_run=dry, command="python benchmarks/kernels_profile.py " + " ".join(
                   argv if argv is not None else sys.argv[1:]),
               timing=("graph_us: qwam_hf.eval.timing.graph_time_us (do_bench median of CUDA-graph replays of >= 24 calls, "
                       "per call); eager_us: CUDA events around >= 24 back-to-back Python calls, median of "
                       f">= {max(20, args.reps)} repeats; cold weight copies (> 160 MB) for kernel 2 / bf16"),
               shapes=[list(s) for s in shapes], ms=ms, tiers=list(tiers), rank=KB.RANK,
               tuning_table=str(K.default_table().source), rows=[], skipped=[])
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / f"kernels_profile_{res['card']}.json"
    md_path = out_dir / f"kernels_profile_{res['card']}.md"
    prof = Profile(args, K, device, dry)
    prof.rows, prof.skipped = res["rows"], res["skipped"]
    if not dry:
        res["copy_tbps"] = prof.copy_tbps = KB.copy_bandwidth() / 1e12
        log(f"{res['device']}  copy {res['copy_tbps']:.2f} TB/s")
    reserve = 3.0
    prof.end = end - reserve
    last_write = time.time()
    prof.prepare(shapes, ms)
    tasks = prof.tasks(shapes, ms, tiers)
    res["precompile_s"] = {}
    for tier, _, label, fn in tasks:
        if time.time() > end - reserve:
            res["skipped"].append(f"tier {tier}: {label}")
            continue
        if str(tier) not in res["precompile_s"] and args.compile_workers > 0 and end - time.time() > 25:
            dt = prof.precompile([t for t in tasks if t[0] == tier], args.compile_workers, stop=end - 20)
            res["precompile_s"][str(tier)] = round(dt, 1)
            log(f"tier {tier}: precompiled in {dt:.1f} s  (t = {time.time() - t0:.0f} s)")
            if time.time() > end - reserve:
                res["skipped"].append(f"tier {tier}: {label}")
                continue
        log(f"tier {tier}: {label}  (t = {time.time() - t0:.0f} s)")
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - a whole group failed (e.g. out of memory): recorded
            res["rows"].append(dict(kernel="error", k=0, n=0, m=0, variant=label, part="", note="",
                                    graph_us=None, eager_us=None, error=f"{type(e).__name__}: {str(e)[:300]}"))
            log(f"  {label} failed: {type(e).__name__}: {e}")
        if time.time() - last_write > 10:
            json_path.write_text(json.dumps(res, indent=1, default=str))
            last_write = time.time()
    if res["skipped"]:
        log(f"deadline reached: skipped {len(res['skipped'])} rows / row groups")
    res["wall_s"] = time.time() - t0
    json_path.write_text(json.dumps(res, indent=1, default=str))
    md = markdown(res)
    md_path.write_text(md)
    log(md)
    log(f"wrote {json_path} and {md_path}")
    return res


if __name__ == "__main__":
    main()
