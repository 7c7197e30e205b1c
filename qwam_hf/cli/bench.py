"""Time one quantized layer (QWAMLinear: W4A4 + the rank-r action-subspace branch, Eq. 9) against the same
layer in 16 bit, for a few layer shapes and token counts M.

On a CUDA GPU the quantized layer runs the Triton kernels (when triton is installed; `qwam env` says) and the
baseline is bf16 F.linear (cuBLAS), both timed in this run on this card: eager CUDA-event medians with warm
weights, or with --graph as a WAM runs them (CUDA-graph replays cycling over copies of the weights that
overflow L2: the method of docs/kernels.md). On a CPU it times the pure-PyTorch reference against fp32
F.linear: CPU numbers say nothing about kernel speed (the reference dequantizes in float to check
correctness, it is not a fast path).

--speed-table writes the --graph rows as a planner speed table for this card, which `qwam quantize
--keep-slower-than-bf16 --speed-table FILE` (or $QWAM_SPEED_TABLE) then judges the layers by.

Examples:
  qwam bench                                   # Fast-WAM action-expert + video-expert shapes, M = 16, 64, 256
  qwam bench --shapes 1024x3072,3072x12288 --tokens 16,32,64
  qwam bench --checkpoint ./fastwam-qwam-w4a4  # the distinct layer shapes (and ranks) of a checkpoint
  qwam bench --model lingbot:full --speed-table my_card.json   # one denoising step's layer calls, at their rows
  qwam bench --json bench.json
"""
from __future__ import annotations

import argparse
import statistics
import time

DEFAULT_SHAPES = "1024x3072,3072x1024,1024x4096,4096x1024,3072x12288"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shapes", default=DEFAULT_SHAPES, help=f"in_features x out_features, comma-separated (default {DEFAULT_SHAPES})")
    p.add_argument("--checkpoint", default=None, help="take the shapes and ranks from a Q-WAM checkpoint folder instead")
    p.add_argument("--model", default=None,
                   help="take the shapes and rows from the layer calls of one denoising step of this WAM (family:preset, "
                        "e.g. lingbot:full, or a saved folder; traced as `qwam quantize --keep-slower-than-bf16` traces it)")
    p.add_argument("--tokens", default=None,
                   help="token counts M (rows of the input), comma-separated (default 16,64,256; with --model: the "
                        "traced rows, plus these if given)")
    p.add_argument("--rank", type=int, default=32, help="rank r of the branch (default 32; 0 = plain W4A4)")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    p.add_argument("--kernel", default="auto", choices=("auto", "triton", "reference"),
                   help="backend of the quantized layer (default auto: triton on a CUDA GPU when available)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per point (default 50 on GPU, 5 on CPU)")
    p.add_argument("--graph", action="store_true",
                   help="time as a WAM runs the layers: CUDA-graph replays over cold weight copies (CUDA only)")
    p.add_argument("--speed-table", default=None,
                   help="write the rows as a planner speed table for this card (CUDA + Triton; implies --graph)")
    p.add_argument("--json", default=None, help="write the results as JSON here")


def _parse_shapes(text: str) -> list[tuple[int, int, int | None]]:
    out = []
    for item in [s.strip() for s in text.split(",") if s.strip()]:
        try:
            k, n = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise ValueError(f"--shapes: {item!r} is not in_features x out_features (e.g. 1024x3072)") from None
        if k < 32 or n < 1 or k % 32:
            raise ValueError(f"--shapes: {item!r}: in_features must be a multiple of the group size 32")
        out.append((k, n, None))
    if not out:
        raise ValueError("--shapes is empty")
    return out


def _checkpoint_shapes(folder: str) -> list[tuple[int, int, int | None]]:
    from qwam_hf.cli.inspect import describe

    seen = {}
    for r in describe(folder)["layers"]:
        seen.setdefault((r["in"], r["out"], r["rank"]), None)
    return list(seen)


def _model_calls(spec: str) -> dict[tuple[int, int], list[int]]:
    """``{(in_features, out_features): sorted rows}`` of the layer calls of one denoising step of ``spec``."""
    from qwam_hf import wams
    from qwam_hf.plan import action_step_calls

    family, _, preset = str(spec).partition(":")
    if preset == "full" and family in wams.FAMILIES:  # upstream shapes on the meta device: nothing allocated
        model = wams.from_preset(family, "full")
    else:
        from qwam_hf.cli import _common as C

        model, _ = C.load_wam(spec)
    try:
        calls = action_step_calls(model)
    except TypeError as e:
        raise TypeError(f"--model {spec}: {e}; pass --shapes and --tokens instead") from None
    out: dict[tuple[int, int], set] = {}
    for c in calls:
        out.setdefault((c.in_features, c.out_features), set()).add(c.rows)
    return {shape: sorted(rows) for shape, rows in out.items()}


def _parse_tokens(text: str) -> list[int]:
    try:
        tokens = [int(m) for m in str(text).split(",") if m.strip()]
    except ValueError:
        raise ValueError(f"--tokens {text!r}: expected comma-separated integers") from None
    if not tokens or min(tokens) < 1:
        raise ValueError(f"--tokens {text!r}: expected positive integers")
    return tokens


def _timer(device):
    import torch

    if device.type == "cuda":
        def t(fn, reps):
            fn()
            torch.cuda.synchronize()
            times = []
            for _ in range(reps):
                a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                a.record()
                fn()
                b.record()
                torch.cuda.synchronize()
                times.append(a.elapsed_time(b) * 1e3)
            return statistics.median(times)
    else:
        def t(fn, reps):
            fn()
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                times.append((time.perf_counter() - t0) * 1e6)
            return statistics.median(times)
    return t


def _speed_table(rows: list[dict], device, command: str) -> dict:
    from qwam_hf.eval.timing import device_info
    from qwam_hf.plan import build_speed_table

    results = {
        **device_info(device),
        "timing": "qwam bench --graph: triton.testing.do_bench median of CUDA-graph replays, cold weight copies "
                  "(qwam_hf.eval.timing)",
        "command": command,
        "rows": [{"k": r["in"], "n": r["out"], "m": r["tokens"], "bf16_us": r["float_us"], "layer_us": r["qwam_us"]}
                 for r in rows]}
    ranks = {r["rank"] for r in rows}
    if len(ranks) == 1:  # the branch rank every row was timed with (a checkpoint's layers may differ)
        results["rank"] = ranks.pop()
    return build_speed_table(results, source="qwam bench")


def run(args: argparse.Namespace) -> int:
    import copy

    import torch
    import torch.nn.functional as F

    from qwam_hf.layer import QWAMLinear
    from qwam_hf.ops import dispatch

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA GPU is visible here (check `qwam env`)")
    if args.model and args.checkpoint:
        raise ValueError("pass --model or --checkpoint, not both")
    graph = bool(args.graph or args.speed_table)
    flag = "--speed-table" if args.speed_table else "--graph"
    if graph and device.type != "cuda":
        raise ValueError(f"{flag} times the kernels on a CUDA GPU; here "
                         "it would time the CPU reference, which says nothing about kernel speed (check `qwam env`)")
    extra = _parse_tokens(args.tokens) if args.tokens is not None else []
    if args.model:
        plan = [(k, n, None, sorted(set(rows) | set(extra))) for (k, n), rows in _model_calls(args.model).items()]
    else:
        shapes = _checkpoint_shapes(args.checkpoint) if args.checkpoint else _parse_shapes(args.shapes)
        tokens = extra or [16, 64, 256]
        plan = [(k, n, r, tokens) for k, n, r in shapes]
    reps = args.repeats or (50 if device.type == "cuda" else 5)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    timer = _timer(device)
    g = torch.Generator().manual_seed(0)
    dispatch.set_kernel_preference(args.kernel)
    backend_name = dispatch.select_backend(torch.empty(1, 32, device=device, dtype=dtype)).name
    if graph and backend_name != "triton":
        raise ValueError(f"{flag}: the quantized layer would run the {backend_name!r} backend, not the Triton kernels "
                         "(`pip install qwam_hf[gpu]`, and --kernel auto or triton); its timings would not judge the "
                         "kernels")
    if device.type == "cpu":
        print("CPU: timing the pure-PyTorch reference of the W4A4 layer against fp32 F.linear. These are NOT kernel "
              "numbers (the reference dequantizes in float to check correctness); run `qwam bench` on a CUDA GPU "
              "with triton installed for kernel timings.")
    else:
        how = ("CUDA-graph replays over cold weight copies" if graph else "CUDA-event medians, warm weights")
        print(f"{torch.cuda.get_device_name(device)}: quantized layer via the {backend_name!r} backend vs bf16 F.linear "
              f"({how})")
    rows = []
    head = f"{'in x out':>12} {'rank':>5} {'M':>6} {'16-bit (us)':>12} {'W4A4 (us)':>11} {'speed-up':>9}"
    print(head)
    print("-" * len(head))
    for k, n, r, tokens in plan:
        rank = args.rank if r is None else r
        if rank >= k:
            raise ValueError(f"--rank {rank} must be smaller than in_features {k}")
        lin = torch.nn.Linear(k, n, bias=True)
        with torch.no_grad():
            lin.weight.copy_(torch.randn(n, k, generator=g) / k ** 0.5)
        basis = torch.linalg.qr(torch.randn(k, rank, generator=g, dtype=torch.float64))[0].float() if rank else None
        q = QWAMLinear.from_linear(lin, basis=basis, smooth=torch.rand(k, generator=g) + 0.5, name=f"{k}x{n}")
        q = q.to(device)
        w, b = lin.weight.to(device, dtype), lin.bias.to(device, dtype)
        if graph:  # copies that overflow L2, so that every call streams its weights from HBM
            from qwam_hf.eval.timing import cold_copies, graph_time_us

            ws = [w] + [w.clone() for _ in range(cold_copies(w.numel() * w.element_size(), device) - 1)]
            qs = [q] + [copy.deepcopy(q) for _ in range(cold_copies(q.storage_bytes(), device) - 1)]
        for m in tokens:
            x = torch.randn(m, k, generator=g).to(device, dtype)
            with torch.no_grad():
                if graph:
                    t16 = graph_time_us(lambda i: F.linear(x, ws[i], b), len(ws))
                    tq = graph_time_us(lambda i: qs[i](x), len(qs))
                else:
                    t16 = timer(lambda: F.linear(x, w, b), reps)
                    tq = timer(lambda: q(x), reps)
            rows.append({"in": k, "out": n, "rank": rank, "tokens": m, "float_us": t16, "qwam_us": tq,
                         "speedup": t16 / tq, "device": str(device), "backend": backend_name,
                         "float_dtype": str(dtype).replace("torch.", ""), "graph": graph})
            print(f"{f'{k}x{n}':>12} {rank:>5} {m:>6} {t16:>12.1f} {tq:>11.1f} {t16 / tq:>8.2f}x")
        ws = qs = None
    if args.json:
        from qwam_hf.eval.table import write_json

        write_json(args.json, {"device": str(device), "backend": backend_name, "kernel_numbers": device.type == "cuda",
                               "rows": rows})
        print(f"wrote {args.json}")
    if args.speed_table:
        from qwam_hf.eval.table import write_text
        from qwam_hf.plan.speed_table import dumps_speed_table

        what = (f"--model {args.model}" if args.model else f"--checkpoint {args.checkpoint}" if args.checkpoint
                else f"--shapes {args.shapes}")
        command = f"qwam bench {what}" + (f" --tokens {args.tokens}" if args.tokens else "") + f" --rank {args.rank}"
        table = _speed_table(rows, device, command + f" --speed-table {args.speed_table}")
        out = write_text(args.speed_table, dumps_speed_table(table))  # whole or not at all
        faster = sum(r["ratio"] >= 1 for r in table["rows"])
        print(f"wrote the speed table {out} ({table['card']}, {len(table['rows'])} rows, {faster} at least as fast as "
              f"bf16): qwam quantize --keep-slower-than-bf16 --speed-table {out}")
    return 0
