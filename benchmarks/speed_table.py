"""Convert a ``kernels_bench.py`` results JSON into the compact speed table that ships with the package.

    python benchmarks/speed_table.py benchmarks/results/kernels_h100.json kernels/speed_h100.json \
        [--keep-from kernels/speed_h100.json]   # keep the rows of shapes a shorter run did not re-measure

The table (``qwam_hf._kernels/speed_h100.json`` once installed) is what
``qwam_hf.plan.layers_slower_than_bf16`` reads to keep layers whose W4A4 kernels are slower than cuBLAS bf16
in 16 bit. It keeps the card, the torch / triton versions, the measured copy bandwidth and, per measured
shape, ``{k, n, m, bf16_us, layer_us, ratio}`` with ``ratio = bf16_us / layer_us`` (> 1: the whole quantized
layer, kernel 1 + kernel 2, is faster than bf16 ``F.linear``; < 1: slower). Only the standard library is used.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

FORMAT = "qwam_speed_table"
VERSION = 1
COLUMNS = ("k = in_features, n = out_features, m = tokens per layer call; bf16_us = F.linear in bf16, layer_us = "
           "the whole W4A4 layer (kernel 1 + kernel 2); ratio = bf16_us / layer_us (< 1: quantized is slower)")
#: metadata copied from the results JSON when present
META_KEYS = ("card", "device", "capability", "num_sms", "torch", "triton", "copy_tbps", "rank", "timing", "command")


def _positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def build_table(results: dict, source: str = "") -> dict:
    """The speed table of one ``kernels_bench.py`` results dict (raises ``ValueError`` if it has no usable row)."""
    if not isinstance(results, dict) or not isinstance(results.get("rows"), list):
        raise ValueError(f"{source or 'results'}: not a kernels_bench.py results JSON (no 'rows' list)")
    table = {"format": FORMAT, "version": VERSION, "columns": COLUMNS}
    for key in META_KEYS:
        if key in results:
            table[key] = results[key]
    if "copy_tbps" in table:
        table["copy_tbps"] = round(float(table["copy_tbps"]), 4)
    if source:
        table["source"] = source
    rows, skipped = [], 0
    for r in results["rows"]:
        try:
            k, n, m = int(r["k"]), int(r["n"]), int(r["m"])
            bf16, layer = r["bf16_us"], r["layer_us"]
        except (KeyError, TypeError, ValueError):
            skipped += 1
            continue
        if not (_positive(bf16) and _positive(layer)) or min(k, n, m) < 1:
            skipped += 1
            continue
        rows.append({"k": k, "n": n, "m": m, "bf16_us": round(float(bf16), 3), "layer_us": round(float(layer), 3),
                     "ratio": round(float(bf16) / float(layer), 4)})
    if not rows:
        raise ValueError(f"{source or 'results'}: no row with k, n, m, bf16_us and layer_us")
    rows.sort(key=lambda r: (r["k"], r["n"], r["m"]))
    table["rows"] = rows
    if skipped:
        table["skipped_rows"] = skipped
    return table


def keep_rows(table: dict, older: dict, older_source: str) -> int:
    """Add to ``table`` the rows of the ``older`` speed table whose (k, n, m) it lacks (a bench cut short by its
    deadline re-measures only some shapes); each kept row names its source. Returns how many were kept."""
    if older.get("format") != FORMAT or not isinstance(older.get("rows"), list):
        raise ValueError(f"{older_source}: not a {FORMAT} file")
    if older.get("device") != table.get("device"):
        raise ValueError(f"{older_source}: measured on {older.get('device')!r}, the new results on "
                         f"{table.get('device')!r}; rows of different cards cannot be mixed")
    have = {(r["k"], r["n"], r["m"]) for r in table["rows"]}
    kept = [dict(r, source=r.get("source", older_source)) for r in older["rows"]
            if (r["k"], r["n"], r["m"]) not in have]
    table["rows"] = sorted(table["rows"] + kept, key=lambda r: (r["k"], r["n"], r["m"]))
    return len(kept)


def dumps(table: dict) -> str:
    """JSON text of ``table``: one line per metadata key and per row (diff-friendly, small)."""
    lines = [f" {json.dumps(k)}: {json.dumps(v)}" for k, v in table.items() if k != "rows"]
    rows = ",\n".join(f"  {json.dumps(r)}" for r in table["rows"])
    return "{\n" + ",\n".join(lines + [f' "rows": [\n{rows}\n ]']) + "\n}\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", help="kernels_<card>.json written by benchmarks/kernels_bench.py")
    ap.add_argument("out", help="the speed table to write (e.g. kernels/speed_h100.json)")
    ap.add_argument("--keep-from", metavar="TABLE", default=None,
                    help="an existing speed table of the same card: its rows for shapes the results lack are kept")
    ap.add_argument("--kept-label", default=None, help="what the kept rows' 'source' says (default: the --keep-from path)")
    args = ap.parse_args(argv)
    src = Path(args.results)
    try:
        results = json.loads(src.read_text())
    except FileNotFoundError:
        print(f"error: {src} not found", file=sys.stderr)
        return 2
    except json.JSONDecodeError as e:
        print(f"error: {src} is not valid JSON: {e}", file=sys.stderr)
        return 2
    try:
        table = build_table(results, source=src.as_posix())
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    kept = 0
    if args.keep_from:
        try:
            kept = keep_rows(table, json.loads(Path(args.keep_from).read_text()), args.kept_label or args.keep_from)
        except (OSError, json.JSONDecodeError, ValueError) as e:
            print(f"error: --keep-from {args.keep_from}: {e}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dumps(table))
    ratios = [r["ratio"] for r in table["rows"]]
    faster = sum(x >= 1 for x in ratios)
    origin = f"{len(ratios) - kept} from {src}, {kept} kept from {args.keep_from}" if args.keep_from else f"from {src}"
    print(f"{out}: {len(ratios)} rows ({origin}) ({table.get('device', 'unknown card')}); quantized/bf16 speed "
          f"{min(ratios):.2f}-{max(ratios):.2f}x, {faster} row(s) at least as fast as bf16")
    return 0


if __name__ == "__main__":
    sys.exit(main())
