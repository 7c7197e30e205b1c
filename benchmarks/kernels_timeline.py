"""When each program of one quantized layer starts, waits and ends: the GPU's global timer per program.

    python benchmarks/kernels_timeline.py                                # 3072x12288, 3072x3072, 14336x3072 at M = 16
    python benchmarks/kernels_timeline.py --shapes 3072x12288 --ms 16,32 # K x N, as in kernels_bench.py
    python benchmarks/kernels_timeline.py --flip pdl                     # each table entry with one switch flipped
    python benchmarks/kernels_timeline.py --warm                         # no L2 flush between replays

The layer runs as ``QWAMLinear`` runs it (``quantized_linear`` with the shipped table: kernel 1's p launch
``quant_p_partial_kernel`` where it has one, its main launch ``quant_fast_kernel``, kernel 2's
``w4a4_dq_gemm_kernel``), captured in one CUDA graph and replayed with the L2 flushed before each replay (cold
weights, as in the action loop). Each launch is given a timestamp buffer (``ts_ptr``, :func:`_triton.common._stamp`):
every program writes ``%globaltimer`` at its start, when kernel 1's main launch has rotated x before its wait
(``ready``: a timer read that depends on the whole rotated tile), after its programmatic-dependent-launch wait
(``waited``), after kernel 2's K loop (``loop``) and at its end. Times are µs from the first program start of the replay, reported as the
min / median / max over a launch's programs, each the median over the replays. The timer advances in steps (256 ns
in single replays on an H100), so one replay resolves no phase shorter than that.

Each program also records the SM it ran on (``%smid``), so every row says where kernel 2's programs went
(``placement``): how many started only after kernel 1's first main-launch program had ended (no SM had room for them
before), how many of those ran on an SM that held a kernel-1 program, how many SMs kernel 1 used, and the most
kernel-2 programs any one SM ran.

Only dequant-mode kernel 2 launches are stamped (the table's mode at M ≤ 256); a layer whose table entry runs another
mode shows kernel 1 alone. The table goes to stdout and the JSON to ``--out``/``kernels_timeline_<card>.json``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("qwam_hf") is None:  # not installed: from the checkout (as kernels_bench.py does)
    sys.path.append(str(ROOT))

#: int64 slots per program in a stamp buffer, and the one that holds the program's SM (``_triton.common``)
SLOTS, SM_SLOT = 8, 7
#: the stamped launches and the slots each writes (``_stamp``'s slot numbers)
PHASES = {
    "quant_p_partial_kernel": {"start": 0, "end": 1},
    "quant_fast_kernel": {"start": 0, "ready": 2, "waited": 1, "end": 3},
    "w4a4_dq_gemm_kernel": {"start": 0, "waited": 1, "loop": 2, "end": 3},
}
SHAPES = [(3072, 12288), (3072, 3072), (14336, 3072)]


class _Stamped:
    """A Triton kernel whose launches (``kernel[grid](...)``) also get ``ts_ptr``: the buffer of this launch name."""

    def __init__(self, kernel, buf: torch.Tensor):
        self.kernel, self.buf = kernel, buf

    def __getitem__(self, grid):
        launcher = self.kernel[grid]

        def launch(*args, **kwargs):
            return launcher(*args, ts_ptr=self.buf, **kwargs)

        return launch


def flipped(cfg, field: str):
    """``cfg`` (a ``GemmConfig``) with its boolean switch ``field`` flipped (``GemmConfig.flipped``), or ``cfg`` itself
    where the switch does not apply to it (each row records the config it ran); a clear error for any other name."""
    try:
        return cfg.flipped(field) or cfg
    except ValueError as e:
        raise SystemExit(f"--flip: {e}") from None


def timeline(k: int, n: int, m: int, replays: int = 12, gemm_config=None, flip: str | None = None,
             warm: bool = False) -> dict:
    """The per-launch phase statistics of one layer (K = ``k``, N = ``n``, ``m`` tokens): ``{"span_us": first program
    start to last program end, "launches": {name: {"programs": count, phase: [min, median, max] µs}}}``, medians over
    ``replays`` replays. ``gemm_config``: kernel 2's ``GemmConfig`` instead of the table's; ``flip``: the name of one
    boolean switch flipped in the config the layer would run (:func:`flipped`). ``warm``: no L2 flush before the
    replays (weights, inputs and the kernels' code stay in L2 from the replay before)."""
    if str(Path(__file__).resolve().parent) not in sys.path:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
    from kernels_bench import Layer  # the benchmark's layer: random weights, rank-32 branch, smoothing, bias

    import qwam_hf._kernels as K
    from qwam_hf._kernels import _triton as tk

    layer = Layer(k, n, 1, 1)
    dev = torch.device("cuda")
    x = torch.randn(m, k, device=dev, dtype=torch.bfloat16)
    if flip:
        gemm_config = flipped(K._gemm._resolve_gemm_config(m, n, k, layer.ws[0], gemm_config, K._runtime._num_sms(dev),
                                                           torch.bfloat16), flip)
    l2 = torch.cuda.get_device_properties(dev).L2_cache_size
    flush = torch.empty(2 * l2, dtype=torch.uint8, device=dev)
    bufs = {name: torch.zeros(1 << 18, dtype=torch.int64, device=dev) for name in PHASES}
    kept = {name: getattr(tk, name) for name in PHASES}
    try:
        for name in PHASES:
            setattr(tk, name, _Stamped(kept[name], bufs[name]))

        def call():
            return K.quantized_linear(x, layer.s, layer.block, layer.v, True, layer.wp[0], layer.ws[0], layer.up[0],
                                      layer.b, torch.bfloat16, gemm_config=gemm_config)

        for _ in range(3):  # compile, and the cached operands (folded basis, scale guard) outside the capture
            call()
        torch.cuda.synchronize()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            call()
        per_replay, placed = [], []
        for _ in range(replays):
            if not warm:
                flush.add_(1)
            for b in bufs.values():
                b.zero_()
            graph.replay()
            torch.cuda.synchronize()
            stamps = _stamps(bufs)  # (one copy of the buffers to the host per replay)
            per_replay.append(_phases(stamps))
            placed.append(_placement(stamps))
    finally:
        for name in PHASES:
            setattr(tk, name, kept[name])
    launches = {}
    for name in per_replay[0]:
        st = {"programs": per_replay[0][name]["programs"]}
        for phase in PHASES[name]:
            st[phase] = [round(statistics.median(r[name][phase][i] for r in per_replay), 2) for i in range(3)]
        launches[name] = st
    span = statistics.median(max(st["end"][2] for st in r.values()) for r in per_replay)
    placement = None
    if all(p is not None for p in placed):  # medians over the replays
        placement = {key: statistics.median(p[key] for p in placed) for key in placed[0]}
    return {"k": k, "n": n, "m": m, "span_us": round(span, 2), "replays": replays, "placement": placement,
            "gemm_config": str(K._gemm._resolve_gemm_config(m, n, k, layer.ws[0], gemm_config, K._runtime._num_sms(dev),
                                                            torch.bfloat16)),  # (what the layer ran, as kernels_bench)
            "launches": launches}


def _stamps(bufs: dict) -> dict:
    """One replay's buffers as ``{name: [programs, SLOTS] int64}``, only the programs that stamped a start; launches
    with none are left out."""
    stamps = {}
    for name, buf in bufs.items():
        t = buf.view(-1, SLOTS).cpu()
        t = t[t[:, 0] > 0]
        if t.shape[0]:
            stamps[name] = t
    return stamps


def _phases(stamps: dict) -> dict:
    """One replay's stamps (:func:`_stamps`) as ``{name: {"programs": count, phase: (min, median, max) µs}}`` from the
    replay's first program start."""
    t0 = min(int(t[:, 0].min()) for t in stamps.values())
    out = {}
    for name, t in stamps.items():
        rel = (t - t0).double() / 1000.0
        out[name] = {"programs": t.shape[0]}
        for phase, slot in PHASES[name].items():
            if not bool(t[:, slot].any()):  # a phase this launch's variant does not stamp (no wait: no ``ready``)
                continue
            col = rel[:, slot]
            out[name][phase] = (float(col.min()), float(col.median()), float(col.max()))
    return out


def _placement(stamps: dict) -> dict | None:
    """Where one replay's kernel-2 programs ran (from :func:`_stamps`): ``late`` = how many started after the first
    program of kernel 1's main launch ended (they waited for an SM), ``late_beside_kernel1`` = how many of those on an
    SM that held a kernel-1 program (either launch), ``kernel1_sms`` = the SMs kernel 1 used, ``max_per_sm`` = most
    kernel-2 programs on one SM. None without both kernel 2 and kernel 1's main launch."""
    k2, main = stamps.get("w4a4_dq_gemm_kernel"), stamps.get("quant_fast_kernel")
    if k2 is None or main is None:
        return None
    k1_sms = set(main[:, SM_SLOT].tolist())
    if "quant_p_partial_kernel" in stamps:
        k1_sms |= set(stamps["quant_p_partial_kernel"][:, SM_SLOT].tolist())
    first_end = int(main[:, PHASES["quant_fast_kernel"]["end"]].min())
    late = k2[k2[:, 0] > first_end]
    return {"late": int(late.shape[0]), "late_beside_kernel1": sum(int(s) in k1_sms for s in late[:, SM_SLOT].tolist()),
            "kernel1_sms": len(k1_sms), "max_per_sm": int(torch.bincount(k2[:, SM_SLOT]).max())}


def markdown(res: dict) -> str:
    lines = [f"{res['card']} ({res['device']}); µs from the first program start, min / median / max over a launch's "
             f"programs, median of {res['rows'][0]['replays'] if res['rows'] else 0} "
             f"{'warm' if res.get('warm') else 'cold'} replays", "",
             "| K×N | M | span µs | launch | programs | start | ready | waited | loop | end |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def cell(st, phase):
        return " / ".join(f"{v:.2f}" for v in st[phase]) if phase in st else "--"

    notes = []
    for row in res["rows"]:
        for name, st in row["launches"].items():
            lines.append(f"| {row['k']}×{row['n']} | {row['m']} | {row['span_us']:.2f} | {name} | {st['programs']} | "
                         f"{cell(st, 'start')} | {cell(st, 'ready')} | {cell(st, 'waited')} | {cell(st, 'loop')} | "
                         f"{cell(st, 'end')} |")
        p = row.get("placement")
        if p:
            notes.append(f"{row['k']}×{row['n']}, M = {row['m']}: {p['late']:g} kernel-2 programs started after kernel 1's "
                         f"first main-launch program ended ({p['late_beside_kernel1']:g} of them on an SM that held a "
                         f"kernel-1 program); kernel 1 on {p['kernel1_sms']:g} SMs; at most {p['max_per_sm']:g} kernel-2 "
                         "programs on one SM (medians over the replays)")
    return "\n".join(lines + ([""] + notes if notes else []))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", default=None, help="layer shapes KxN (comma-separated), e.g. 3072x12288,3072x3072")
    ap.add_argument("--ms", default="16", help="token counts (comma-separated)")
    ap.add_argument("--replays", type=int, default=12)
    ap.add_argument("--flip", default=None, help="flip this GemmConfig switch of each table entry, e.g. pdl")
    ap.add_argument("--warm", action="store_true", help="keep the L2 between replays (no flush): what a cold L2 costs")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)
    if args.flip:  # a wrong name fails before any GPU work
        from qwam_hf._kernels._tuning import GemmConfig

        flipped(GemmConfig(), args.flip)
    if not torch.cuda.is_available():
        raise SystemExit("kernels_timeline.py needs a CUDA GPU (the timestamps are the GPU's global timer)")
    from qwam_hf.eval.timing import device_info

    shapes = SHAPES if args.shapes is None else [tuple(int(v) for v in s.split("x")) for s in args.shapes.split(",")]
    res = dict(**device_info(), command="python benchmarks/kernels_timeline.py " + " ".join(argv or sys.argv[1:]),
               flip=args.flip, warm=args.warm,
               rows=[timeline(k, n, int(m), args.replays, flip=args.flip, warm=args.warm) for k, n in shapes for m in args.ms.split(",")])
    print(markdown(res))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"kernels_timeline_{res['card']}{'_' + args.flip if args.flip else ''}{'_warm' if args.warm else ''}.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
