"""Convert a ``kernels_bench.py`` results JSON into the compact speed table that ships with the package.

    python benchmarks/speed_table.py benchmarks/results/kernels_h100.json kernels/speed_h100.json \
        [--keep-from kernels/speed_h100.json]   # keep the rows of shapes a shorter run did not re-measure
    python benchmarks/speed_table.py --grid kernels/speed_h100.json   # print a table's ratios as a Markdown grid

The tables (``qwam_hf._kernels/speed_<card>.json`` once installed) are what
``qwam_hf.plan.layers_slower_than_bf16`` reads to keep layers whose W4A4 kernels are slower than cuBLAS bf16
in 16 bit (the format: :mod:`qwam_hf.plan.speed_table`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from qwam_hf.plan.speed_table import build_speed_table, dumps_speed_table, grid_markdown, keep_rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="?", help="kernels_<card>.json written by benchmarks/kernels_bench.py")
    ap.add_argument("out", nargs="?", help="the speed table to write (e.g. kernels/speed_h100.json)")
    ap.add_argument("--grid", metavar="TABLE", default=None,
                    help="instead: print this speed table's ratios as a Markdown grid (shapes x token counts)")
    ap.add_argument("--keep-from", metavar="TABLE", default=None,
                    help="an existing speed table of the same card: its rows for shapes the results lack are kept")
    ap.add_argument("--kept-label", default=None, help="what the kept rows' 'source' says (default: the --keep-from path)")
    args = ap.parse_args(argv)
    if args.grid:
        try:
            grid = json.loads(Path(args.grid).read_text())
            print(f"{grid.get('device', 'unknown card')}: bf16 time / W4A4 layer time (rank {grid.get('rank', '?')})\n")
            print(grid_markdown(grid))
        except (OSError, json.JSONDecodeError, ValueError, KeyError, TypeError) as e:
            print(f"error: --grid {args.grid}: {e}", file=sys.stderr)
            return 2
        return 0
    if not (args.results and args.out):
        ap.error("give RESULTS and OUT (or --grid TABLE)")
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
        table = build_speed_table(results, source=src.as_posix())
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
    out.write_text(dumps_speed_table(table))
    ratios = [r["ratio"] for r in table["rows"]]
    faster = sum(x >= 1 for x in ratios)
    origin = f"{len(ratios) - kept} from {src}, {kept} kept from {args.keep_from}" if args.keep_from else f"from {src}"
    print(f"{out}: {len(ratios)} rows ({origin}) ({table.get('device', 'unknown card')}); quantized/bf16 speed "
          f"{min(ratios):.2f}-{max(ratios):.2f}x, {faster} row(s) at least as fast as bf16")
    return 0


if __name__ == "__main__":
    sys.exit(main())
