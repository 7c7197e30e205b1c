"""Writing the planner's speed tables (``qwam_speed_table`` JSON; read by :func:`qwam_hf.plan.load_speed_table`).

A table keeps the card, the torch / triton versions, the measured copy bandwidth and, per measured shape,
``{k, n, m, bf16_us, layer_us, ratio}`` with ``ratio = bf16_us / layer_us`` (> 1: the whole quantized layer,
kernel 1 + kernel 2, is faster than bf16 ``F.linear``; < 1: slower). Two ways to make one:

    python benchmarks/speed_table.py benchmarks/results/kernels_<card>.json kernels/speed_<card>.json
    qwam bench --model <your WAM> --speed-table my_card.json     # the layer calls of your model, on your GPU

and one way to read it (the grid of ratios in docs/kernels.md, "Speeds at a glance"):

    python benchmarks/speed_table.py --grid kernels/speed_h100.json

Only the standard library is used here.
"""
from __future__ import annotations

import json
import math

__all__ = ["FORMAT", "build_speed_table", "dumps_speed_table", "grid_markdown", "keep_rows"]

FORMAT = "qwam_speed_table"
VERSION = 1
COLUMNS = ("k = in_features, n = out_features, m = tokens per layer call; bf16_us = F.linear in bf16, layer_us = "
           "the whole W4A4 layer (kernel 1 + kernel 2); ratio = bf16_us / layer_us (< 1: quantized is slower)")
#: metadata copied from the results JSON when present
META_KEYS = ("card", "device", "capability", "num_sms", "torch", "triton", "copy_tbps", "rank", "timing", "command")


def _positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def build_speed_table(results: dict, source: str = "") -> dict:
    """The speed table of one results dict (``benchmarks/kernels_bench.py``'s JSON, or ``qwam bench``'s rows) (raises ``ValueError`` if it has no usable row)."""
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


def dumps_speed_table(table: dict) -> str:
    """JSON text of ``table``: one line per metadata key and per row (diff-friendly, small)."""
    lines = [f" {json.dumps(k)}: {json.dumps(v)}" for k, v in table.items() if k != "rows"]
    rows = ",\n".join(f"  {json.dumps(r)}" for r in table["rows"])
    return "{\n" + ",\n".join(lines + [f' "rows": [\n{rows}\n ]']) + "\n}\n"


def grid_markdown(table: dict) -> str:
    """The table's ratios as a Markdown grid: one line per layer shape ``K×N`` (in the table's order), one column per
    token count M measured for any shape; a ratio at least 1 (quantized at least as fast as bf16) in bold, ``--``
    where that shape was not measured at that M."""
    rows = table.get("rows")
    if not isinstance(rows, list) or not rows:
        raise ValueError("a speed table with rows is needed")
    ms = sorted({r["m"] for r in rows})
    shapes = list(dict.fromkeys((r["k"], r["n"]) for r in rows))
    cell = {(r["k"], r["n"], r["m"]): r["ratio"] for r in rows}

    def fmt(v):
        return "--" if v is None else (f"**{v:.2f}×**" if v >= 1 else f"{v:.2f}×")

    lines = ["| K×N | " + " | ".join(f"M = {m}" for m in ms) + " |", "|---|" + "---:|" * len(ms)]
    lines += [f"| {k}×{n} | " + " | ".join(fmt(cell.get((k, n, m))) for m in ms) + " |" for k, n in shapes]
    return "\n".join(lines)
