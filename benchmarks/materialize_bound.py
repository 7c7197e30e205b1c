"""How fast the many-token layer could be at best: the materialize design's byte floor against measured bf16.

At many tokens kernel 2 runs in materialize mode (docs/kernels_design.md, "Many tokens"): both operands dequantized to
bf16 workspaces, then one cuBLAS bf16 GEMM over ``[x̂ | p] · [ŵ | Uᵀ]ᵀ``. That GEMM alone costs about the bf16 layer's
time (``bf16_us · (K + r) / K``: r extra K columns), and on top of it come passes that bf16 does not make. Even if each
ran at the measured copy bandwidth they would move at least

- the activations: kernel 1 reads ``x`` (``M·K`` bf16) and the GEMM's operand ``x̂`` is written (``M·(K + r)`` bf16);
- the weights: the packed codes and fp16 group scales are read (``N·K / 2 + N·K / 32 · 2`` bytes) and ``ŵ`` is
  written (``N·(K + r)`` bf16).

So ``bf16_us / (bf16_us · (K + r) / K + bytes / copy_bandwidth)`` bounds the ratio any implementation of this design
reaches, however fast its kernel 1 and dequantize passes (``copy_tbps`` counts bytes read plus written, as these
passes do). Read from a ``benchmarks/kernels_bench.py`` results JSON (its measured bf16 times, copy bandwidth and
rank); prints a Markdown table and writes JSON::

    python benchmarks/materialize_bound.py benchmarks/results/kernels_h100_big_20261225.json
    python benchmarks/materialize_bound.py RESULTS --ms 8192 --out benchmarks/results/materialize_bound_h100.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

GROUP = 32  # channels per INT4 group (one fp16 weight scale each)
ROW_KEYS = ("k", "n", "m", "bf16_us", "layer_us", "layer_x")  # the bench's columns this reads


def extra_bytes(m: int, k: int, n: int, rank: int) -> dict:
    """Bytes of the passes the materialize design adds to the bf16 GEMM, each read or written once."""
    act = m * k * 2 + m * (k + rank) * 2
    weight = n * k // 2 + n * (k // GROUP) * 2 + n * (k + rank) * 2
    return {"activation_bytes": act, "weight_bytes": weight}


def bound_row(row: dict, copy_tbps: float, rank: int) -> dict:
    """One results row's floor: the GEMM at bf16 speed over K + r columns plus the extra bytes at the copy bandwidth."""
    k, n, m = row["k"], row["n"], row["m"]
    b = extra_bytes(m, k, n, rank)
    passes_us = (b["activation_bytes"] + b["weight_bytes"]) / (copy_tbps * 1e12) * 1e6
    floor_us = row["bf16_us"] * (k + rank) / k + passes_us
    return dict(k=k, n=n, m=m, bf16_us=row["bf16_us"], layer_us=row["layer_us"], ratio=row["layer_x"], **b,
                passes_floor_us=round(passes_us, 2), layer_floor_us=round(floor_us, 2),
                best_ratio=round(row["bf16_us"] / floor_us, 4))


def bounds(results: dict, ms=None) -> list[dict]:
    """:func:`bound_row` for every row of a kernels_bench results dict (at the token counts ``ms`` if given)."""
    for key in ("rows", "copy_tbps", "rank"):
        if key not in results:
            raise ValueError(f"not a kernels_bench.py results file: no {key!r}")
    for i, r in enumerate(results["rows"]):
        for key in ROW_KEYS:
            if key not in r:
                raise ValueError(f"row {i} has no {key!r}: give the results JSON of benchmarks/kernels_bench.py (a "
                                 "speed table such as kernels/speed_h100.json does not carry the bench's columns)")
    return [bound_row(r, results["copy_tbps"], results["rank"]) for r in results["rows"] if ms is None or r["m"] in ms]


def markdown(rows: list[dict], results: dict) -> str:
    lines = [f"{results.get('device', '?')}, copy bandwidth {results['copy_tbps']:.2f} TB/s, rank {results['rank']}: "
             "the materialize design's best ratio (bf16 GEMM over K + r columns + its passes at the copy bandwidth)",
             "", "| K×N | M | bf16 µs | layer µs (measured) | measured vs bf16 | passes at copy bandwidth µs | best possible vs bf16 |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['k']}×{r['n']} | {r['m']} | {r['bf16_us']:.1f} | {r['layer_us']:.1f} | {r['ratio']:.2f}× | "
              f"{r['passes_floor_us']:.1f} | {r['best_ratio']:.2f}× |" for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", help="kernels_<card>.json written by benchmarks/kernels_bench.py")
    ap.add_argument("--ms", default=None, help="only these token counts (comma-separated), e.g. 1024,8192")
    ap.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    try:
        results = json.loads(Path(args.results).read_text())
        rows = bounds(results, {int(v) for v in args.ms.split(",") if v} if args.ms else None)
    except (OSError, ValueError) as e:
        print(f"error: {args.results}: {e}", file=sys.stderr)
        return 2
    if not rows:
        print(f"error: {args.results}: no rows at M in {args.ms}", file=sys.stderr)
        return 2
    print(markdown(rows, results))
    if args.out:
        out = dict(source=Path(args.results).as_posix(), device=results.get("device"), copy_tbps=results["copy_tbps"],
                   rank=results["rank"], command="python benchmarks/materialize_bound.py "
                   + " ".join(argv if argv is not None else sys.argv[1:]), rows=rows)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
